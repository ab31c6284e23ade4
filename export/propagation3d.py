"""3D propagation: a 4-level UNet over the cost volume, fused with the 2D gates.

Fusion is a broadcast sum ``v + f[:, :, None]`` placed before normalisation, which the
paper shows equals a 3D conv over the concatenation of volume and image features.
Its modules are ``ICVP.propagation_3d``; in the authors' checkpoints their keys sit at the top
of the state dict (``encoder3d_downs``, ...), which ``model.AUTHORS_KEY_MAP`` bridges.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from icvp_infer.config import GraphOptions, ICVPConfig

from .blocks import CNA, NA, atrous_layers, conv, sequential


class Propagation3D(nn.Module):
    """The 3D UNet over the cost volume; ``forward(volume, encoder_gates, decoder_gates)``
    returns the (N, 1, D, h, w) matching costs."""

    def __init__(self, cfg: ICVPConfig, options: GraphOptions) -> None:
        super().__init__()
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
            CNA(cin, cout, dims=3, deconv=True, crop=not options.exact_sizes, deconv_chunk=options.deconv_chunk)
            for cin, cout in zip(ups_in, ups_out)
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
        self.top_level_strips = options.strips
        self.split_top_fusion = options.split_top_fusion

    def forward(self, volume: torch.Tensor, encoder_gates: list[torch.Tensor] | None,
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
        top = len(self.decoder3d_ups) - 1
        for i in range(top):
            x = self._decode(i, x, levels[-2 - i], decoder_gates[i] if decoder_gates is not None else None)
        top_gate = decoder_gates[top] if decoder_gates is not None else None
        if self.top_level_strips == 1:
            return self._decode(top, x, volume, top_gate)
        return self._top_level_in_strips(x, volume, top_gate)

    def _decode(self, i: int, x: torch.Tensor, skip: torch.Tensor, gate: torch.Tensor | None) -> torch.Tensor:
        """Decoder level i: upsample ``x`` to ``skip``, fuse, add the 2D gate, complete."""
        x = self._fuse(i, self.decoder3d_ups[i](x, like=skip), skip)
        if gate is not None:
            x = x + gate[:, :, None]
        return self.decoder3d_completes[i](x)

    def _fuse(self, i: int, upsampled: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        """Decoder level i's fusion of the upsampled volume with its skip volume: a conv over
        their concatenation, at the top level with ``split_top_fusion`` the sum of a conv over
        each. That saves the concatenation (at 576x960, 160 MB per strip), and OpenVINO adds the
        first conv's output into the second's in place: its peak at 576x960 went 912 -> 861 MB
        for the bundled model (benchmarks/README.md). The bias comes after the sum: added to
        the first conv, it kept OpenVINO from that (960 MB)."""
        fusion = self.decoder3d_fusions[i]
        if not (self.split_top_fusion and i == len(self.decoder3d_fusions) - 1):
            return fusion(torch.cat([upsampled, skip], dim=1))
        parts = fusion.weight.split([upsampled.shape[1], skip.shape[1]], dim=1)
        summed = (F.conv3d(upsampled, parts[0], padding=fusion.padding)
                  + F.conv3d(skip, parts[1], padding=fusion.padding))
        return summed + fusion.bias[None, :, None, None, None]

    def _top_level_in_strips(self, x: torch.Tensor, volume: torch.Tensor, gate: torch.Tensor | None) -> torch.Tensor:
        """The top decoder level (1/3 resolution, the largest tensors of the network) in
        horizontal strips, exactly: each strip is computed with a halo of 2 rows at 1/3
        (the two 3x3x3 convs of the level each need one) and of 2 rows at 1/6 for the
        transposed conv (1/3 row r uses 1/6 rows floor((r - 1) / 2) .. ceil(r / 2)), then
        cropped; where a halo would cross the image border the convs' own zero padding
        applies, as in the whole-image computation. Only one strip of the upsampled volume,
        of its concatenation with the correlation volume and of the fused volume exists at a
        time: the largest tensors of the network shrink by about the number of strips.
        (Recomputing the correlation per strip instead of slicing it was worse on OpenVINO in
        both memory and time; see benchmarks/README.md.)

        x: (N, C, D/2, h6, w6) volume at 1/6; volume: (N, G, D, h, w) correlation volume at
        1/3 (h = 2 * h6, or 2 * h6 - 1 for odd sizes in eager mode). Strip boundaries are even
        1/3 rows derived from the (symbolic, in the exported graph) h6, so one graph serves
        every size.
        """
        top = len(self.decoder3d_ups) - 1
        up, complete = self.decoder3d_ups[top], self.decoder3d_completes[top]
        h6, height = x.shape[3], volume.shape[3]
        strips = min(self.top_level_strips, h6) if isinstance(h6, int) else self.top_level_strips
        parts = []
        for k in range(strips):
            a6, b6 = k * h6 // strips, (k + 1) * h6 // strips
            lo6, hi6 = _clamp(a6 - 2, 0, h6), _clamp(b6 + 2, 0, h6)
            lo, hi = _clamp(2 * a6 - 2, 0, height), _clamp(2 * b6 + 2, 0, height)
            skip = volume[:, :, :, lo:hi]
            upsampled = up(x[:, :, :, lo6:hi6])[:, :, :, lo - 2 * lo6: hi - 2 * lo6]
            if up.crop:
                upsampled = upsampled[..., : skip.shape[4]]
            v = self._fuse(top, upsampled, skip)
            if gate is not None:
                v = v + gate[:, :, None, lo:hi]
            parts.append(complete(v)[:, :, :, 2 * a6 - lo: 2 * b6 - lo])
        return torch.cat(parts, dim=3)


def _clamp(value, low, high):
    """min(max(value, low), high) for Python ints (eager) and traced sizes (export)."""
    if isinstance(value, int) and isinstance(low, int) and isinstance(high, int):
        return min(max(value, low), high)
    return torch.clamp(torch.as_tensor(value), min=low, max=high)
