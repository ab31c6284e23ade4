"""2D propagation: a 4-level UNet over the left image whose levels feed the 3D part.

Its modules are ``ICVP.propagation_2d``; in the authors' checkpoints their keys sit at the top
of the state dict (``stem2d``, ``encoder2ds``, ...), which ``model.AUTHORS_KEY_MAP`` bridges.
"""

from __future__ import annotations

import torch
from torch import nn

from icvp_infer.config import GraphOptions, ICVPConfig

from .blocks import CNA, atrous_layers, conv, sequential
from .feature import stem

STEM2D_CHANNELS = (16, 16, 16)


class Propagation2D(nn.Module):
    """The 2D UNet over the left image; ``forward`` returns ``(encoder_gates, decoder_gates)``.

    Each gate is a 2D map (N, C_level, h_level, w_level) that the 3D part adds to its
    volume of the same level, broadcast over the disparity axis.
    """

    def __init__(self, cfg: ICVPConfig, options: GraphOptions) -> None:
        super().__init__()
        channels = list(cfg.channels_3d)
        last = cfg.channel_3d_last
        branches = cfg.atrous_branches
        stem_out = STEM2D_CHANNELS[-1]
        self.stem2d = stem(STEM2D_CHANNELS)
        self.encoder2ds = nn.ModuleList(
            nn.Sequential(CNA(cin, cout, stride=2), CNA(cout, cout), CNA(cout, cout))
            for cin, cout in zip([stem_out, *channels[:-1]], channels)
        )
        self.encoder2d_gates = nn.ModuleList(
            sequential(atrous_layers(c, c, 2, cfg.use_1x1, branches)) for c in channels
        )
        # Decoder level k goes from encoder level 3-k up to level 2-k (level -1 = stem).
        ups_in = channels[::-1]
        ups_out = [*channels[-2::-1], last]
        skips = [*channels[-2::-1], stem_out]
        self.decoder2d_ups = nn.ModuleList(
            CNA(cin, cout, deconv=True, crop=not options.exact_sizes) for cin, cout in zip(ups_in, ups_out)
        )
        completes = []
        for cout, skip in zip(ups_out, skips):
            if cfg.use_1x1:
                first = CNA(cout + skip, cout, kernel_size=1)
                completes.append(nn.Sequential(first, CNA(cout, cout), CNA(cout, cout)))
            else:
                completes.append(nn.Sequential(CNA(cout + skip, cout), CNA(cout, cout)))
        self.decoder2d_completes = nn.ModuleList(completes)
        gates = [sequential(atrous_layers(c, c, 2, cfg.use_1x1, branches)) for c in ups_out[:-1]]
        gates.append(conv(last, last, 3, dims=2))
        self.decoder2d_gates = nn.ModuleList(gates)

    def forward(self, left: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """left: normalised (N, 3, H, W). Returns the encoder and decoder gates, coarse last /
        coarse first respectively (matching the order the 3D UNet consumes them)."""
        levels = [self.stem2d(left)]
        for encoder in self.encoder2ds:
            levels.append(encoder(levels[-1]))
        encoder_gates = [gate(f) for gate, f in zip(self.encoder2d_gates, levels[1:])]
        x = levels[-1]
        decoder_gates = []
        for up, complete, gate, skip in zip(self.decoder2d_ups, self.decoder2d_completes,
                                            self.decoder2d_gates, reversed(levels[:-1])):
            x = complete(torch.cat([up(x, like=skip), skip], dim=1))
            decoder_gates.append(gate(x))
        return encoder_gates, decoder_gates
