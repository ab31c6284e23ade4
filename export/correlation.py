"""Group-wise correlation cost volume."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def groupwise_correlation(left: torch.Tensor, right: torch.Tensor, num_planes: int,
                          groups: int) -> torch.Tensor:
    """Cost volume ``v[n, g, d, i, j] = <fl_g(i, j), fr_g(i, j - d)> / sqrt(C / groups)``.

    left, right: (N, C, h, w) features at 1/3 resolution. Returns (N, groups, num_planes,
    h, w); entries with j < d are 0. The authors scale by the square root of the group
    size (the paper writes the group size itself). The right features are zero-padded on
    the left once and sliced per disparity, instead of writing into a preallocated
    volume in place, so the graph exports to ONNX with dynamic width.
    """
    n, c, h, w = left.shape
    group_size = c // groups
    scale = 1.0 / math.sqrt(group_size)
    right_padded = F.pad(right, (num_planes - 1, 0))
    planes = []
    for d in range(num_planes):
        start = num_planes - 1 - d
        shifted = right_padded[:, :, :, start: start + w]
        product = (left * shifted).reshape(n, groups, group_size, h, w)
        planes.append(product.sum(dim=2) * scale)
    return torch.stack(planes, dim=2)
