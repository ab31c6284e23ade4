"""The ICVP network: feature extraction, correlation, 2D/3D propagation, regression."""

from __future__ import annotations

import torch
from torch import nn

from icvp_infer.config import GraphOptions, ICVPConfig, check_max_disp, get_preset

from .correlation import groupwise_correlation
from .feature import FeatureExtractor
from .propagation2d import Propagation2D
from .propagation3d import Propagation3D
from .regression import authors_regression, regress_disparity


class ICVP(Propagation2D, Propagation3D):
    """Image-Coupled Volume Propagation (Kwon & Zell), one class for all presets.

    ``forward(left, right)``: float32 (N, 3, H, W) RGB images in 0..255, any H and W
    (multiples of ``cfg.pad_multiple`` are the cleanest). Returns (N, 1, H, W) disparity
    in pixels of the input resolution, in [0, max_disp - 1]. The state-dict keys are those
    of the authors' ``ICVP`` (``paper``) and ``ICVP_wo_1x1`` (``general``) checkpoints.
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
        if cfg.use_2d_propagation:
            self._build_propagation_2d(cfg, options)
        self._build_propagation_3d(cfg, options)

    def with_options(self, options: GraphOptions) -> ICVP:
        """The same weights in a network built with other ``options`` (eval mode)."""
        other = ICVP(self.cfg, self.max_disp, options)
        other.load_state_dict(self.state_dict(), strict=True)
        return other.eval()

    @property
    def num_planes(self) -> int:
        """Disparity planes of the cost volume (at 1/3 resolution)."""
        return self.max_disp // 3

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        height, width = left.shape[-2:]
        left = 2 * (left / 255) - 1
        right = 2 * (right / 255) - 1
        features = self.feature(torch.cat([left, right], dim=0))
        feat_left, feat_right = features.chunk(2, dim=0)
        groups = self.cfg.correlation_channels
        volume = groupwise_correlation(feat_left, feat_right, self.num_planes, groups)

        if self.cfg.use_2d_propagation:
            encoder_gates, decoder_gates = self._propagate_2d(left)
        else:
            encoder_gates = decoder_gates = None
        cost = self._propagate_3d(volume, encoder_gates, decoder_gates)
        if self.options.authors_regression:
            return authors_regression(cost, height, width, self.max_disp)
        return regress_disparity(cost, height, width, self.max_disp, self.options.regression_chunk,
                                 self.options.regression_window)


def build_model(variant: str | ICVPConfig, max_disp: int = 192, options: GraphOptions = GraphOptions()) -> ICVP:
    """A randomly initialised model in eval mode; no I/O."""
    cfg = get_preset(variant) if isinstance(variant, str) else variant
    return ICVP(cfg, max_disp, options).eval()


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
