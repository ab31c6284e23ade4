"""Widen a trained ICVP network to a preset with more propagation channels, keeping its function.

A wider network started from scratch would need the whole training history again; started from
a narrower trained one (Net2WiderNet, Chen et al. 2016) it computes exactly what the narrow one
did and training goes on from there. Each widened channel space (one per UNet level, plus the
top-level width ``channel_3d_last``) keeps its old channels and adds copies of randomly chosen
ones: every layer that produces the space copies the rows of those channels (weights, bias,
BatchNorm parameters and statistics), and every layer that reads it splits each old channel's
weight over the channel and its copies, with random positive shares summing to one per output
channel. The sum a reader computes is then unchanged (the copies carry equal values), while the
copies get different gradients, so they drift apart in training.

Only the 2D and 3D propagation parts are widened: the feature extractor, the 2D stem and the
correlation volume keep their widths (the group-wise correlation depends on the feature width).
Supported: narrow and wide configs that differ only in ``channels_3d`` and ``channel_3d_last``,
each width no smaller, with the 1x1 projections (``use_1x1``) and every ablation switch on.
"""

from __future__ import annotations

import torch
from torch import nn

from icvp_infer.config import ICVPConfig
from icvp_infer.export import ICVP
from icvp_infer.export.propagation2d import STEM2D_CHANNELS

#: A channel space: "L0".."L3" (UNet levels, 1/6 to 1/48), "last" (1/3), or an int: a fixed
#: width that is not widened.
Space = str | int


def check_widenable(narrow: ICVPConfig, wide: ICVPConfig) -> None:
    """ValueError unless ``wide`` is ``narrow`` with equal or wider propagation channels."""
    same = narrow.replace(name=wide.name, channels_3d=wide.channels_3d, channel_3d_last=wide.channel_3d_last)
    if same != wide:
        raise ValueError(f"cannot widen {narrow.name!r} to {wide.name!r}: they differ in more than the "
                         "propagation widths (channels_3d, channel_3d_last)")
    if not (narrow.use_1x1 and narrow.use_2d_propagation and narrow.use_groupwise_correlation
            and narrow.use_atrous):
        raise ValueError("widening supports the configs with 1x1 projections and every part switched on")
    pairs = [*zip(narrow.channels_3d, wide.channels_3d), (narrow.channel_3d_last, wide.channel_3d_last)]
    if any(w < n for n, w in pairs):
        raise ValueError(f"{wide.name!r} is narrower than {narrow.name!r} somewhere")


def _widths(cfg: ICVPConfig) -> dict[str, int]:
    """{space: width} of the widenable spaces: the levels "L0".."L3", then "last"."""
    return {**{f"L{i}": c for i, c in enumerate(cfg.channels_3d)}, "last": cfg.channel_3d_last}


def layer_spaces(cfg: ICVPConfig) -> dict[str, tuple[list[Space], list[Space]]]:
    """{module path: (output spaces, input spaces)} for every conv, transposed conv and
    BatchNorm of the 2D and 3D propagation parts (a BatchNorm's input is its output). A list
    of several spaces is their concatenation along the channel axis."""
    branches = cfg.atrous_branches
    *levels, last = _widths(cfg)  # the level names, then "last"
    top = len(levels) - 1
    ups_out = [*levels[-2::-1], last]  # decoder level k: from level 3-k up to 2-k (top: last)
    ups_in = levels[::-1]
    stem2d, correlation = STEM2D_CHANNELS[-1], cfg.correlation_channels
    out: dict[str, tuple[list[Space], list[Space]]] = {}

    def cna(path: str, space: Space, inputs: list[Space]) -> None:
        out[f"{path}.conv"] = ([space], inputs)
        out[f"{path}.norm"] = ([space], [space])

    def atrous(path: str, space: Space, first: int) -> None:
        """``atrous_layers`` with the 1x1 projection, its modules numbered from ``first``."""
        for b in range(branches):
            out[f"{path}.{first}.convs.{b}"] = ([space], [space])
        out[f"{path}.{first + 1}.norm"] = ([space] * branches, [space] * branches)
        out[f"{path}.{first + 2}"] = ([space], [space] * branches)

    p2, p3 = "propagation_2d", "propagation_3d"
    for i, level in enumerate(levels):
        below = levels[i - 1] if i else stem2d
        cna(f"{p2}.encoder2ds.{i}.0", level, [below])
        cna(f"{p2}.encoder2ds.{i}.1", level, [level])
        cna(f"{p2}.encoder2ds.{i}.2", level, [level])
        atrous(f"{p2}.encoder2d_gates.{i}", level, 0)
        cna(f"{p3}.encoder3d_downs.{i}.0", level, [levels[i - 1] if i else correlation])
        atrous(f"{p3}.encoder3d_downs.{i}", level, 1)
        out[f"{p3}.encoder3d_completes.{i}.0.norm"] = ([level], [level])
        cna(f"{p3}.encoder3d_completes.{i}.1", level, [level])
        cna(f"{p3}.encoder3d_completes.{i}.2", level, [level])
    skips_2d = [*levels[-2::-1], stem2d]
    for k, (up_in, up_out, skip) in enumerate(zip(ups_in, ups_out, skips_2d)):
        cna(f"{p2}.decoder2d_ups.{k}", up_out, [up_in])
        cna(f"{p2}.decoder2d_completes.{k}.0", up_out, [up_out, skip])
        cna(f"{p2}.decoder2d_completes.{k}.1", up_out, [up_out])
        cna(f"{p2}.decoder2d_completes.{k}.2", up_out, [up_out])
        cna(f"{p3}.decoder3d_ups.{k}", up_out, [up_in])
        if k < top:
            atrous(f"{p2}.decoder2d_gates.{k}", up_out, 0)
            cna(f"{p3}.decoder3d_fusions.{k}.0", up_out, [up_out, up_out])
            atrous(f"{p3}.decoder3d_fusions.{k}", up_out, 1)
            out[f"{p3}.decoder3d_completes.{k}.0.norm"] = ([up_out], [up_out])
            cna(f"{p3}.decoder3d_completes.{k}.1", up_out, [up_out])
    out[f"{p2}.decoder2d_gates.{top}"] = ([last], [last])
    out[f"{p3}.decoder3d_fusions.{top}"] = ([last], [last, correlation])
    out[f"{p3}.decoder3d_completes.{top}.0.norm"] = ([last], [last])
    out[f"{p3}.decoder3d_completes.{top}.1"] = ([1], [last])
    return out


def channel_maps(narrow: ICVPConfig, wide: ICVPConfig, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """{space: old channel of each new channel}: the old channels in order, then copies of
    randomly chosen old ones (each old channel copied at most once while there are more new
    channels than old ones to copy)."""
    maps = {}
    for space, old in _widths(narrow).items():
        extra = _widths(wide)[space] - old
        picks = [torch.randperm(old, generator=generator)[: min(old, extra - done)]
                 for done in range(0, extra, old)]
        maps[space] = torch.cat([torch.arange(old), *picks])
    return maps


def _index(spaces: list[Space], maps: dict[str, torch.Tensor], narrow: ICVPConfig) -> torch.Tensor:
    """Old channel (in the narrow layer's concatenated channel axis) of each new channel."""
    widths = _widths(narrow)
    parts, offset = [], 0
    for space in spaces:
        if isinstance(space, int):
            parts.append(torch.arange(space) + offset)
            offset += space
        else:
            parts.append(maps[space] + offset)
            offset += widths[space]
    return torch.cat(parts)


def _split_shares(index: torch.Tensor, rows: int, generator: torch.Generator) -> torch.Tensor:
    """(rows, len(index)) positive shares; for each row they sum to 1 over the new channels
    that copy one old channel (1 where a channel has no copy)."""
    raw = 0.5 + torch.rand(rows, len(index), generator=generator)
    total = torch.zeros(rows, int(index.max()) + 1).index_add_(1, index, raw)
    return raw / total[:, index]


def widen(model: ICVP, wide: ICVPConfig, seed: int = 0) -> ICVP:
    """A new ICVP of config ``wide`` (same max disparity and graph options) computing what
    ``model`` computes, up to float rounding, in eval mode. ``seed`` picks the copied channels
    and the weight shares."""
    check_widenable(model.cfg, wide)
    generator = torch.Generator().manual_seed(seed)
    maps = channel_maps(model.cfg, wide, generator)
    spaces = layer_spaces(model.cfg)
    result = ICVP(wide, model.max_disp, model.options)
    old_modules = dict(model.named_modules())
    with torch.no_grad():
        for name, new in result.named_modules():
            if not isinstance(new, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d,
                                    nn.BatchNorm2d, nn.BatchNorm3d)):
                continue
            old = old_modules[name]
            if name not in spaces:  # feature extractor, 2D stem: not widened
                new.load_state_dict(old.state_dict())
                continue
            out_spaces, in_spaces = spaces[name]
            rows = _index(out_spaces, maps, model.cfg)
            if isinstance(new, (nn.BatchNorm2d, nn.BatchNorm3d)):
                for key, value in old.state_dict().items():
                    getattr(new, key).copy_(value if value.dim() == 0 else value[rows])
                continue
            cols = _index(in_spaces, maps, model.cfg)
            transposed = isinstance(new, (nn.ConvTranspose2d, nn.ConvTranspose3d))
            weight = old.weight.transpose(0, 1) if transposed else old.weight  # (out, in, k...)
            shares = _split_shares(cols, len(rows), generator)
            widened = weight[rows][:, cols] * shares.view(*shares.shape, *[1] * (weight.dim() - 2))
            new.weight.copy_(widened.transpose(0, 1) if transposed else widened)
            if new.bias is not None:
                new.bias.copy_(old.bias[rows])
    return result.eval()

