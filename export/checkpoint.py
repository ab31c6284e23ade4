"""Loading the authors' checkpoints: read -> filter -> infer config -> strict load.

Accepted files: the authors' ``{"model_state_dict": ..., "epoch": ..., "optimizer": ...}``,
a ``{"state_dict": ...}`` wrapper, or a bare state dict; keys may carry DataParallel's
``module.`` prefix.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path

import torch

from icvp_infer.config import PRESETS, GraphOptions, ICVPConfig, check_max_disp, get_preset

from .model import ICVP

_WRAPPER_KEYS = ("model_state_dict", "state_dict", "model")


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the model; the message is one line."""


def read_checkpoint(path: str | os.PathLike[str], *, trusted: bool = False) -> object:
    """torch.load with ``weights_only=True`` unless ``trusted``: an untrusted file cannot run code."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=not trusted)
    except pickle.UnpicklingError as exc:
        # Safe loading names what it refused: "Unsupported global: GLOBAL x.Y ..." for a class,
        # "Trying to load unsupported GLOBAL posix.system ..." for a blocked module.
        refused = [line.strip() for line in str(exc).splitlines() if "GLOBAL" in line or "Unsupported global" in line]
        if refused and not trusted:
            raise CheckpointError(
                f"{path} holds objects that safe loading refuses ({refused[0][:120]}); loading them can run "
                "code: only if you trust the file, load it with trusted=True (CLI: --trust-checkpoint)"
            ) from exc
        raise _unreadable(path, "") from exc
    except Exception as exc:  # zip/pickle/EOF errors of a corrupt file
        raise _unreadable(path, f" ({type(exc).__name__})") from exc


def _unreadable(path: Path, reason: str) -> CheckpointError:
    if path.suffix.lower() == ".onnx":
        return CheckpointError(f"{path} is an ONNX graph, not a PyTorch checkpoint: icvp-export reads the authors' "
                               "checkpoints (ft.pt, general.pt); run the .onnx with icvp-infer")
    return CheckpointError(f"cannot read checkpoint {path}: not a valid PyTorch file{reason}")


def extract_state_dict(obj: object) -> dict[str, torch.Tensor]:
    """Unwrap the known containers and strip ``module.`` prefixes (pure; no I/O)."""
    if isinstance(obj, Mapping):
        for key in _WRAPPER_KEYS:
            if key in obj and isinstance(obj[key], Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError("checkpoint holds no state dict (expected tensors under 'model_state_dict', "
                              "'state_dict', or at the top level)")
    out = {}
    for key, value in obj.items():
        while key.startswith("module."):
            key = key[len("module."):]
        out[key] = value
    return out


def _shape(sd: Mapping[str, torch.Tensor], key: str) -> tuple[int, ...]:
    if key not in sd:
        raise CheckpointError(f"not an ICVP checkpoint: key {key!r} is missing")
    return tuple(sd[key].shape)


def infer_config(sd: Mapping[str, torch.Tensor]) -> ICVPConfig:
    """Recover the topology from key shapes; a known preset is returned by its name."""
    channels = tuple(_shape(sd, f"encoder3d_downs.{i}.0.conv.weight")[0] for i in range(4))
    groups = _shape(sd, "encoder3d_downs.0.0.conv.weight")[1]
    feature_channels = tuple(_shape(sd, f"feature.encoders.{i}.0.conv.weight")[0] for i in range(3))
    cfg = ICVPConfig(
        name="custom",
        channels_3d=channels,  # type: ignore[arg-type]
        channel_3d_last=_shape(sd, "decoder3d_fusions.3.weight")[0],
        feature_channels=feature_channels,  # type: ignore[arg-type]
        feature_out_channels=_shape(sd, "feature.decoder_completes.0.0.conv.weight")[0],
        gwc_groups=groups if groups > 1 else 16,
        use_1x1="encoder3d_downs.0.3.weight" in sd,
        use_2d_propagation="stem2d.0.conv.weight" in sd,
        use_groupwise_correlation=groups > 1,
        use_atrous="encoder3d_downs.0.1.convs.1.weight" in sd,
    )
    for preset in PRESETS.values():
        if preset.replace(name="custom") == cfg:
            return preset
    return cfg


def _format_mismatch(missing: list[str], unexpected: list[str], mis_shaped: list[str]) -> str:
    def part(label: str, keys: list[str]) -> str:
        shown = ", ".join(keys[:5]) + (f" (+{len(keys) - 5} more)" if len(keys) > 5 else "")
        return f"{len(keys)} {label}: {shown}"

    parts = [part(label, keys) for label, keys in
             (("missing", missing), ("unexpected", unexpected), ("mis-shaped", mis_shaped)) if keys]
    return "; ".join(parts)


def load_state_dict(model: ICVP, sd: Mapping[str, torch.Tensor], note: str = "") -> None:
    """Strict load with one readable error listing missing, unexpected and mis-shaped keys
    (after ``note``, e.g. which preset the file is)."""
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    mis_shaped = [f"{k} {tuple(sd[k].shape)} vs {tuple(own[k].shape)}"
                  for k in own if k in sd and sd[k].shape != own[k].shape]
    if missing or unexpected or mis_shaped:
        raise CheckpointError(f"checkpoint does not fit ICVP '{model.cfg.name}'{note}: "
                              + _format_mismatch(missing, unexpected, mis_shaped))
    model.load_state_dict(sd, strict=True)


def float16_state_dict(sd: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``sd`` with its floating-point tensors rounded to float16 (half the storage; loading it
    into a float32 model casts them back, so the model computes with the rounded weights)."""
    return {k: v.half() if v.is_floating_point() else v for k, v in sd.items()}


def load_checkpoint(path: str | os.PathLike[str], *, variant: str = "auto", max_disp: int = 192,
                    trusted: bool = False, options: GraphOptions = GraphOptions()) -> ICVP:
    """Load an ICVP checkpoint into a model in eval mode.

    ``variant``: ``"auto"`` (recognised from the key shapes; non-preset configurations are
    inferred) or a preset name (see ``PRESETS``) that the file must match; a mismatch names the
    preset the file is, when it is one.
    ``trusted=True`` allows full unpickling for files whose extra entries need it.
    ``options``: how the network computes (see ``GraphOptions``), e.g. the regression window.
    """
    try:
        check_max_disp(max_disp)
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None
    sd = extract_state_dict(read_checkpoint(path, trusted=trusted))
    if variant == "auto":
        cfg = infer_config(sd)
    else:
        try:
            cfg = get_preset(variant)
        except ValueError as exc:
            raise CheckpointError(str(exc)) from None
    try:
        model = ICVP(cfg, max_disp, options)
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None
    load_state_dict(model, sd, "" if variant == "auto" else _what_it_is(sd))
    return model.eval()


def _what_it_is(sd: Mapping[str, torch.Tensor]) -> str:
    """For a mismatch with a named preset: which preset the file is, or that it is none
    (shape lookups only)."""
    try:
        name = infer_config(sd).name
    except CheckpointError:
        return ""
    return " (the file is no preset; variant auto infers its configuration)" if name == "custom" else \
        f" (the file is the '{name}' preset)"
