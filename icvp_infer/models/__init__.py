"""Model files shipped inside the package (the default model)."""

from __future__ import annotations

import os
from pathlib import Path

BUNDLED_DIR = Path(__file__).parent
DEFAULT_MODEL_NAME = "icvp_small_synthetic.onnx"
#: Its weights in the authors' checkpoint format, beside it (what training/package.py exported).
DEFAULT_CHECKPOINT_NAME = Path(DEFAULT_MODEL_NAME).stem + ".pt"
#: Its card (how it was trained, its regression, its statement), beside it.
DEFAULT_CARD_NAME = Path(DEFAULT_MODEL_NAME).stem + ".json"
ENV_VAR = "ICVP_MODEL"


def bundled_model() -> Path | None:
    path = BUNDLED_DIR / DEFAULT_MODEL_NAME
    return path if path.is_file() else None


def default_model() -> tuple[Path | None, str]:
    """The model to use without --model: ``$ICVP_MODEL``, else the bundled one.
    Returns (path or None, where it came from)."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env), f"${ENV_VAR}"
    path = bundled_model()
    return (path, "bundled default") if path else (None, "none")


#: First bytes of what ``torch.save`` writes: a zip archive (since torch 1.6) or a bare pickle.
TORCH_CHECKPOINT_MAGIC = (b"PK\x03\x04", b"\x80\x02", b"\x80\x03", b"\x80\x04", b"\x80\x05")


def check_model_file(path: Path) -> None:
    """ModelError unless ``path`` is a readable file that may be an ONNX graph: one line for a
    missing path, a folder, an unreadable file, or a PyTorch checkpoint (with how to export it)."""
    from ..errors import ModelError

    if not path.exists():
        raise ModelError(f"model not found: {path}")
    if not path.is_file():
        raise ModelError(f"model is not a file: {path}")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as exc:
        raise ModelError(f"cannot read model {path}: {exc.strerror}") from None
    if head.startswith(TORCH_CHECKPOINT_MAGIC):
        raise ModelError(f"{path} is a PyTorch checkpoint, not an ONNX graph: export it first with "
                         f"`icvp-export {path} -o MODEL.onnx`")


def resolve_model(path: str | os.PathLike[str] | None) -> tuple[Path, str]:
    """``path`` if given, else ``default_model()``; (path, where it came from), checked by
    ``check_model_file``. ModelError when there is none, or naming ``$ICVP_MODEL`` when the
    file it names is no model."""
    from ..errors import ModelError

    found, source = (Path(path), "--model") if path is not None else default_model()
    if found is None:
        raise ModelError(f"no model: pass --model M.onnx, set ${ENV_VAR}, or export one with "
                         "`icvp-export CHECKPOINT -o M.onnx`")
    try:
        check_model_file(found)
    except ModelError as exc:
        raise ModelError(f"{exc} (from ${ENV_VAR})" if source == f"${ENV_VAR}" else str(exc)) from None
    return found, source
