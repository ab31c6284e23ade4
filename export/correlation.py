"""Group-wise correlation cost volume."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def groupwise_correlation(left: torch.Tensor, right: torch.Tensor, num_planes: int,
                          groups: int) -> torch.Tensor:
    """Cost volume ``v[n, g, d, i, j] = <fl_g(i, j), fr_g(i, j - d)> / sqrt(C / groups)``.

    left, right: (N, C, h, w) features at 1/3 resolution, group g being channels
    ``g * C / groups`` to ``(g + 1) * C / groups - 1``. Returns (N, groups, num_planes, h, w);
    entries with j < d are 0. The authors scale by the square root of the group size (the
    paper writes the group size itself).

    The right features are zero-padded on the left once and sliced per disparity, instead of
    writing into a preallocated volume in place, so the graph exports to ONNX with dynamic
    width. Both feature maps are first reordered so that the k-th channel of every group is
    in channel block k (channel ``k * groups + g``); each plane's group sums are then sums of
    whole channel blocks. Summing over a reshaped channel axis instead (the straightforward
    ``reshape(N, groups, C / groups, h, w).sum(2)``, same values) made OpenVINO convert every
    plane's product out of its blocked layout: at 576x960 on a 2-core AMD EPYC that was 1.5 s
    of the bundled model's 7.4 s, this formulation 0.5 s (benchmarks/README.md).
    """
    n, c, h, w = left.shape
    group_size = c // groups
    scale = 1.0 / math.sqrt(group_size)
    if groups > 1:
        left, right = (x.reshape(n, groups, group_size, h, w).transpose(1, 2).reshape(n, c, h, w)
                       for x in (left, right))
    right_padded = F.pad(right, (num_planes - 1, 0))
    planes = []
    for d in range(num_planes):
        start = num_planes - 1 - d
        product = left * right_padded[:, :, :, start: start + w]
        if groups == 1:
            total = product.sum(dim=1, keepdim=True)
        else:
            total = product[:, :groups]
            for k in range(1, group_size):
                total = total + product[:, k * groups: (k + 1) * groups]
        planes.append(total * scale)
    return torch.stack(planes, dim=2)
