"""The ICVP network: feature extraction, correlation, 2D/3D propagation, regression."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from icvp_infer.config import GraphOptions, ICVPConfig, check_max_disp, get_preset

from .correlation import groupwise_correlation
from .feature import FeatureExtractor
from .propagation2d import Propagation2D
from .propagation3d import Propagation3D
from .regression import DisparityRegression

#: Our module tree -> the authors' flat state-dict keys: the 2D and 3D propagation parts are
#: modules here, their keys sit at the top of the authors' state dict.
AUTHORS_KEY_MAP = {"propagation_2d.": ("stem2d.", "encoder2d", "decoder2d"),
                   "propagation_3d.": ("encoder3d", "decoder3d")}


def to_authors_keys(keys: Iterable[str]) -> dict[str, str]:
    """{our key: the authors' key} (prefixes dropped; order kept)."""
    out = {}
    for key in keys:
        prefix = next((p for p in AUTHORS_KEY_MAP if key.startswith(p)), "")
        out[key] = key[len(prefix):]
    return out


def from_authors_keys(keys: Iterable[str]) -> dict[str, str]:
    """{the authors' key: our key} (the inverse of ``to_authors_keys``)."""
    out = {}
    for key in keys:
        prefix = next((p for p, starts in AUTHORS_KEY_MAP.items() if key.startswith(starts)), "")
        out[key] = prefix + key
    return out


class ICVP(nn.Module):
    """Image-Coupled Volume Propagation (Kwon & Zell), one class for all presets: feature
    extraction, group-wise correlation, 2D propagation over the left image, 3D propagation over
    the cost volume fused with it, regression.

    ``forward(left, right)``: float32 (N, 3, H, W) RGB images in 0..255, any H and W
    (multiples of ``cfg.pad_multiple`` are the cleanest). Returns (N, 1, H, W) disparity
    in pixels of the input resolution, in [0, max_disp - 1]; with ``options.confidence``,
    (disparity, confidence), the confidence (N, 1, H, W) in (0, 1]. ``state_dict()`` and
    ``load_state_dict()`` use the keys of the authors' ``ICVP`` (``paper``) and
    ``ICVP_wo_1x1`` (``general``) checkpoints (``AUTHORS_KEY_MAP``).
    """

    def __init__(self, cfg: ICVPConfig, max_disp: int = 192, options: GraphOptions = GraphOptions()) -> None:
        super().__init__()
        self.cfg = cfg
        self.max_disp = check_max_disp(max_disp)
        if not 0 <= options.regression_window < self.max_disp:
            raise ValueError(f"regression window must be in [0, {self.max_disp}), got {options.regression_window}")
        if options.authors_regression and options.regression_window:
            raise ValueError("the authors' regression has no window")
        self.options = options
        self.feature = FeatureExtractor(cfg, options)
        self.propagation_2d = Propagation2D(cfg, options) if cfg.use_2d_propagation else None
        self.propagation_3d = Propagation3D(cfg, options)
        self.regression = DisparityRegression(self.max_disp, options)
        self.register_state_dict_post_hook(_to_authors_layout)
        self.register_load_state_dict_pre_hook(_from_authors_layout)

    def with_options(self, options: GraphOptions) -> ICVP:
        """The same weights in a network built with other ``options`` (eval mode)."""
        other = ICVP(self.cfg, self.max_disp, options)
        other.load_state_dict(self.state_dict(), strict=True)
        return other.eval()

    @property
    def num_planes(self) -> int:
        """Disparity planes of the cost volume (at 1/3 resolution)."""
        return self.max_disp // 3

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        height, width = left.shape[-2:]
        left = 2 * (left / 255) - 1
        right = 2 * (right / 255) - 1
        features = self.feature(torch.cat([left, right], dim=0))
        feat_left, feat_right = features.chunk(2, dim=0)
        volume = groupwise_correlation(feat_left, feat_right, self.num_planes, self.cfg.correlation_channels)
        gates = self.propagation_2d(left) if self.propagation_2d is not None else (None, None)
        cost = self.propagation_3d(volume, *gates)
        return self.regression(cost, height, width)


def _rename(state_dict: dict, prefix: str, mapping) -> None:
    """Rename the keys under ``prefix`` in place, keeping their order."""
    items = list(state_dict.items())
    names = mapping(k[len(prefix):] for k, _ in items if k.startswith(prefix))
    state_dict.clear()
    for key, value in items:
        state_dict[prefix + names[key[len(prefix):]] if key.startswith(prefix) else key] = value


def _to_authors_layout(module, state_dict, prefix, local_metadata) -> None:
    _rename(state_dict, prefix, to_authors_keys)


def _from_authors_layout(module, state_dict, prefix, *args) -> None:
    _rename(state_dict, prefix, from_authors_keys)


def build_model(variant: str | ICVPConfig, max_disp: int = 192, options: GraphOptions = GraphOptions()) -> ICVP:
    """A randomly initialised model in eval mode; no I/O."""
    cfg = get_preset(variant) if isinstance(variant, str) else variant
    return ICVP(cfg, max_disp, options).eval()


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
