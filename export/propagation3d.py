"""3D propagation: a 4-level UNet over the cost volume, fused with the 2D gates.

Fusion is a broadcast sum ``v + f[:, :, None]`` placed before normalisation, which the
paper shows equals a 3D conv over the concatenation of volume and image features.
Modules live at the top of the state dict (``encoder3d_downs``, ...), hence a mixin.
"""

from __future__ import annotations

import torch
from torch import nn

from .blocks import CNA, NA, atrous_layers, conv, sequential
from .config import ICVPConfig


class Propagation3D(nn.Module):
    def _build_propagation_3d(self, cfg: ICVPConfig) -> None:
        channels = list(cfg.channels_3d)
        last = cfg.channel_3d_last
        b = cfg.atrous_branches
        # Without the 1x1 projections the atrous blocks leave b*c channels, reduced to c
        # only by the first CNA of the "complete" stage.
        wide = 1 if cfg.use_1x1 else b
        downs, completes = [], []
        for cin, c in zip([cfg.correlation_channels, *channels[:-1]], channels):
            downs.append(nn.Sequential(CNA(cin, c, stride=2, dims=3),
                                       *atrous_layers(c, c, 3, cfg.use_1x1, b)))
            completes.append(nn.Sequential(NA(wide * c, 3), CNA(wide * c, c, dims=3), CNA(c, c, dims=3)))
        self.encoder3d_downs = nn.ModuleList(downs)
        self.encoder3d_completes = nn.ModuleList(completes)

        ups_in = channels[::-1]
        ups_out = [*channels[-2::-1], last]
        self.decoder3d_ups = nn.ModuleList(
            CNA(cin, cout, dims=3, deconv=True) for cin, cout in zip(ups_in, ups_out)
        )
        fusions, dec_completes = [], []
        for c in ups_out[:-1]:
            # Input: upsampled volume (c) concatenated with the encoder volume (c).
            if cfg.use_1x1:
                layers = [CNA(2 * c, c, kernel_size=1, dims=3), *atrous_layers(c, c, 3, True, b)]
            else:
                layers = atrous_layers(2 * c, c, 3, False, b)
            fusions.append(sequential(layers))
            dec_completes.append(nn.Sequential(NA(wide * c, 3), CNA(wide * c, c, dims=3)))
        # The top level (1/3 resolution) is the memory bottleneck: no atrous block there.
        fusions.append(conv(cfg.correlation_channels + last, last, 3, dims=3))
        dec_completes.append(nn.Sequential(NA(last, 3), conv(last, 1, 3, dims=3)))
        self.decoder3d_fusions = nn.ModuleList(fusions)
        self.decoder3d_completes = nn.ModuleList(dec_completes)

    def _propagate_3d(self, volume: torch.Tensor, encoder_gates: list[torch.Tensor] | None,
                      decoder_gates: list[torch.Tensor] | None) -> torch.Tensor:
        """volume: (N, G, D, h, w) cost volume. Returns (N, 1, D, h, w) matching costs.
        Gates are None when 2D propagation is switched off."""
        levels = [volume]
        for i, (down, complete) in enumerate(zip(self.encoder3d_downs, self.encoder3d_completes)):
            v = down(levels[-1])
            if encoder_gates is not None:
                v = v + encoder_gates[i][:, :, None]
            levels.append(complete(v))
        x = levels[-1]
        for i, (up, fusion, complete) in enumerate(
            zip(self.decoder3d_ups, self.decoder3d_fusions, self.decoder3d_completes)
        ):
            skip = levels[-2 - i]
            x = fusion(torch.cat([up(x, like=skip), skip], dim=1))
            if decoder_gates is not None:
                x = x + decoder_gates[i][:, :, None]
            x = complete(x)
        return x
