"""The ICVP network: feature extraction, correlation, 2D/3D propagation, regression."""

from __future__ import annotations

import torch
from torch import nn

from .config import ICVPConfig, check_max_disp, get_preset
from .correlation import groupwise_correlation
from .feature import FeatureExtractor
from .propagation2d import Propagation2D
from .propagation3d import Propagation3D
from .regression import regress_disparity


class ICVP(Propagation2D, Propagation3D):
    """Image-Coupled Volume Propagation (Kwon & Zell), one class for all presets.

    ``forward(left, right)``: float32 (N, 3, H, W) RGB images in 0..255, any H and W
    (multiples of ``cfg.pad_multiple`` are the cleanest). Returns (N, 1, H, W) disparity
    in pixels of the input resolution, in [0, max_disp - 1]. The state-dict keys are those
    of the authors' ``ICVP`` (``paper``) and ``ICVP_wo_1x1`` (``general``) checkpoints.
    """

    def __init__(self, cfg: ICVPConfig, max_disp: int = 192) -> None:
        super().__init__()
        self.cfg = cfg
        self.max_disp = check_max_disp(max_disp)
        #: Disparity planes regressed at a time (0 = all); the exported graph uses 48.
        self.regression_chunk = 0
        #: 0: the authors' soft-argmax over all planes; r > 0: over the planes within r px of
        #: the argmax (an inference-time option, see ``regress_disparity``; the export records it).
        self.regression_window = 0
        self.feature = FeatureExtractor(cfg)
        if cfg.use_2d_propagation:
            self._build_propagation_2d(cfg)
        self._build_propagation_3d(cfg)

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
        return regress_disparity(cost, height, width, self.max_disp, self.regression_chunk, self.regression_window)


def build_model(variant: str | ICVPConfig, max_disp: int = 192) -> ICVP:
    """A randomly initialised model in eval mode; no I/O."""
    cfg = get_preset(variant) if isinstance(variant, str) else variant
    return ICVP(cfg, max_disp).eval()


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
