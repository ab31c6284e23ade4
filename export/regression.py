"""Disparity regression: trilinear upsampling of the cost volume and soft-argmax."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _linear_weights(size_in: int, size_out: int) -> tuple[list[int], list[int], list[float]]:
    """1D linear interpolation with align_corners=True: output k samples input position
    k * (size_in - 1) / (size_out - 1)."""
    if size_out == 1 or size_in == 1:
        return [0] * size_out, [0] * size_out, [0.0] * size_out
    scale = (size_in - 1) / (size_out - 1)
    lo, hi, frac = [], [], []
    for k in range(size_out):
        pos = k * scale
        i0 = min(int(pos), size_in - 1)
        lo.append(i0)
        hi.append(min(i0 + 1, size_in - 1))
        frac.append(pos - i0)
    return lo, hi, frac


def upsample_disparity_axis(cost: torch.Tensor, size_out: int) -> torch.Tensor:
    """(N, D, h, w) -> (N, size_out, h, w), linear with align_corners=True along axis 1.

    D is fixed at export, so the gather indices and weights are constants.
    """
    lo, hi, frac = _linear_weights(cost.shape[1], size_out)
    lo_t = torch.tensor(lo, device=cost.device)
    hi_t = torch.tensor(hi, device=cost.device)
    w = torch.tensor(frac, dtype=cost.dtype, device=cost.device)[None, :, None, None]
    a = cost.index_select(1, lo_t)
    b = cost.index_select(1, hi_t)
    return a + (b - a) * w


def regress_disparity(cost: torch.Tensor, height: int, width: int, max_disp: int) -> torch.Tensor:
    """cost: (N, 1, D, h, w) final volume, D = max_disp // 3. Returns (N, 1, H, W)
    disparity in pixels of the input resolution, in [0, max_disp - 1].

    The authors resize with 5-D trilinear interpolation (align_corners=True) to
    (max_disp, H, W), take a softmax over disparities and its expectation. Linear
    interpolation is separable, so this does the disparity axis first (at low resolution,
    where it is cheap) and then a 4-D bilinear resize, which ONNX Runtime runs on CPU and
    CUDA alike. The soft-argmax is written as exp(V - max) followed by one 1x1 conv that
    yields both sum_k k * e_k and sum_k e_k: the same numbers as softmax-then-sum up to
    float rounding, without materialising the probabilities, and without ONNX Runtime's
    slow Softmax over a non-innermost axis (30 % of the CPU time of the whole network).
    """
    cost = upsample_disparity_axis(cost[:, 0], max_disp)
    cost = F.interpolate(cost, size=(height, width), mode="bilinear", align_corners=True)
    weights = torch.stack([torch.arange(max_disp, dtype=cost.dtype, device=cost.device),
                           torch.ones(max_disp, dtype=cost.dtype, device=cost.device)])[:, :, None, None]
    expo = torch.exp(cost - cost.amax(dim=1, keepdim=True))
    moments = F.conv2d(expo, weights)
    return moments[:, :1] / moments[:, 1:]
