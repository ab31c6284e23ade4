"""Feature extractor: a 3-level UNet at 1/3 resolution, shared by the left and right image."""

from __future__ import annotations

import torch
from torch import nn

from icvp_infer.config import GraphOptions, ICVPConfig

from .blocks import CNA

STEM_CHANNELS = (16, 32, 32)


def stem(out_channels: tuple[int, int, int]) -> nn.Sequential:
    """Three 3x3 CNA with strides 1, 3, 1: (N, 3, H, W) -> (N, C, ceil(H/3), ceil(W/3))."""
    c0, c1, c2 = out_channels
    return nn.Sequential(CNA(3, c0), CNA(c0, c1, stride=3), CNA(c1, c2))


class FeatureExtractor(nn.Module):
    """(N, 3, H, W) normalised image -> (N, feature_out_channels, ceil(H/3), ceil(W/3))."""

    def __init__(self, cfg: ICVPConfig, options: GraphOptions) -> None:
        super().__init__()
        self.down = stem(STEM_CHANNELS)
        in_channels = [STEM_CHANNELS[-1], *cfg.feature_channels[:-1]]
        self.encoders = nn.ModuleList(
            nn.Sequential(CNA(cin, cout, stride=2), CNA(cout, cout), CNA(cout, cout))
            for cin, cout in zip(in_channels, cfg.feature_channels)
        )
        # Each decoder level concatenates an upsampled map with the encoder input of that
        # level; the upsampled part is sized so that the concatenation has `out` channels.
        out = cfg.feature_out_channels
        skips = in_channels[::-1]
        ups_in = [cfg.feature_channels[-1]] + [out] * (len(skips) - 1)
        self.decoder_ups = nn.ModuleList(
            CNA(cin, out - skip, deconv=True, crop=not options.exact_sizes) for cin, skip in zip(ups_in, skips)
        )
        self.decoder_completes = nn.ModuleList(
            nn.Sequential(CNA(out, out), CNA(out, out)) for _ in skips
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)
        skips = []
        for encoder in self.encoders:
            skips.append(x)
            x = encoder(x)
        for up, complete, skip in zip(self.decoder_ups, self.decoder_completes, reversed(skips)):
            x = complete(torch.cat([up(x, like=skip), skip], dim=1))
        return x
