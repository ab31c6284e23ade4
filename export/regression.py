"""Disparity regression: trilinear upsampling of the cost volume and soft-argmax."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from icvp_infer.config import GraphOptions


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


def authors_regression(cost: torch.Tensor, height: int, width: int, max_disp: int) -> torch.Tensor:
    """The authors' formulation of ``regress_disparity`` (window 0): trilinear resize of the
    (N, 1, D, h, w) volume to (max_disp, H, W), softmax over disparities, expectation."""
    volume = F.interpolate(cost, size=(max_disp, height, width), mode="trilinear", align_corners=True)[:, 0]
    planes = torch.arange(max_disp, dtype=cost.dtype, device=cost.device)[None, :, None, None]
    return (torch.softmax(volume, dim=1) * planes).sum(dim=1, keepdim=True)


def regress_disparity(cost: torch.Tensor, height: int, width: int, max_disp: int, chunk: int = 0,
                      window: int = 0, confidence: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """cost: (N, 1, D, h, w) final volume, D = max_disp // 3. Returns (N, 1, H, W)
    disparity in pixels of the input resolution, in [0, max_disp - 1]; with ``confidence``
    (needs ``window`` > 0) also the (N, 1, H, W) share of the softmax probability within
    ``window`` px of the argmax, in (0, 1] (``GraphOptions.confidence``).

    The authors resize with 5-D trilinear interpolation (align_corners=True) to
    (max_disp, H, W), take a softmax over disparities and its expectation. Linear
    interpolation is separable, so this does the disparity axis first (at low resolution,
    where it is cheap) and then a 4-D bilinear resize, which ONNX Runtime runs on CPU and
    CUDA alike. The soft-argmax is written as exp(V - max) followed by one 1x1 conv that
    yields both sum_k k * e_k and sum_k e_k: the same numbers as softmax-then-sum up to
    float rounding, without materialising the probabilities, and without ONNX Runtime's
    slow Softmax over a non-innermost axis (30 % of the CPU time of the whole network).

    ``chunk`` > 0 resizes and reduces ``chunk`` disparity planes at a time and merges the
    partial sums with their own maxima (the log-sum-exp merge), so only ``chunk`` of the
    ``max_disp`` full-resolution planes exist at once: exact up to float rounding, and the
    largest tensors of the whole network shrink by max_disp / chunk.

    ``window`` > 0 is not the authors' regression but an inference-time option: the
    soft-argmax over only the planes within ``window`` px of each pixel's argmax ("sub-pixel
    MAP", Tulyakov et al., NeurIPS 2018). Where the distribution has two modes (the two sides
    of a depth edge) it returns one of them instead of their blend, so there are fewer
    "flying pixels" between foreground and background; it costs a gathering of the planes
    around the argmax (``_windowed_soft_argmax``).
    """
    cost = upsample_disparity_axis(cost[:, 0], max_disp)
    step = chunk if 0 < chunk < max_disp else max_disp
    starts = range(0, max_disp, step)

    def planes_at(start: int) -> torch.Tensor:
        return F.interpolate(cost[:, start: start + step], size=(height, width), mode="bilinear",
                             align_corners=True)

    if window > 0:
        return _windowed_soft_argmax(planes_at, starts, max_disp, window, confidence)
    if confidence:
        raise ValueError("the confidence output needs a regression window > 0")
    weights = torch.stack([torch.arange(max_disp, dtype=cost.dtype, device=cost.device),
                           torch.ones(max_disp, dtype=cost.dtype, device=cost.device)])[:, :, None, None]
    peak = moments = None
    for start in starts:
        planes = planes_at(start)
        part_peak = planes.amax(dim=1, keepdim=True)
        part = F.conv2d(torch.exp(planes - part_peak), weights[:, start: start + planes.shape[1]])
        if moments is None:
            peak, moments = part_peak, part
        else:
            new_peak = torch.maximum(peak, part_peak)
            moments = moments * torch.exp(peak - new_peak) + part * torch.exp(part_peak - new_peak)
            peak = new_peak
    return moments[:, :1] / moments[:, 1:]


def _windowed_soft_argmax(planes_at: Callable[[int], torch.Tensor], starts: range, max_disp: int, window: int,
                          confidence: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """A pass over the chunks of full-resolution planes finds each pixel's peak value and its
    plane (the first one on ties) and, for ``confidence``, the softmax's normaliser
    sum_k exp(V_k - peak) (each chunk's sum merged by the maxima, as in the chunked soft-argmax).
    Then the 2 * window + 1 planes around the peak are gathered per pixel, and their softmax
    weights give the disparity and the mass within the window. Besides the planes, no tensor has
    more than 2 * window + 1 planes: a second pass that masked every plane with the window (and,
    for the confidence, summed every plane's scores as well) cost OpenVINO 280 MB more at 576x960
    (1200 against 920 MB) for the same values up to float rounding. Unchunked, the planes are
    resized once; chunked, eager PyTorch resizes each chunk again for the gathering (so one chunk
    exists at a time), which the exported graph computes once."""
    if len(starts) == 1:
        whole = planes_at(starts[0])
        planes_at = lambda start: whole  # noqa: E731
    peak = index = total = None
    for start in starts:
        planes = planes_at(start)
        part_peak, part_index = planes.max(dim=1, keepdim=True)
        part_index = part_index.to(part_peak.dtype) + start  # float: no int64 tensors at full size in the graph
        part_total = torch.exp(planes - part_peak).sum(dim=1, keepdim=True) if confidence else None
        if peak is None:
            peak, index, total = part_peak, part_index, part_total
            continue
        better = part_peak > peak
        new_peak = torch.where(better, part_peak, peak)
        if confidence:
            total = total * torch.exp(peak - new_peak) + part_total * torch.exp(part_peak - new_peak)
        peak, index = new_peak, torch.where(better, part_index, index)
    offsets = torch.arange(-window, window + 1, dtype=peak.dtype, device=peak.device)[None, :, None, None]
    window_k = index + offsets  # (N, 2 window + 1, H, W): the planes around the peak
    inside = ((window_k >= 0) & (window_k <= max_disp - 1)).to(peak.dtype)  # those that exist
    window_k = window_k.clamp(0, max_disp - 1)
    step = starts.step  # each plane's place in its chunk, by comparisons (exact in any precision, no division)
    within = (window_k - step * sum((window_k >= start).to(peak.dtype) for start in starts[1:])).long()
    values = None
    for start in starts:
        planes = planes_at(start)
        got = planes.gather(1, within if planes.shape[1] == step else within.clamp(max=planes.shape[1] - 1))
        values = got if values is None else torch.where(window_k >= start, got, values)  # chunks in order
    scores = torch.exp(values - peak) * inside
    mass = scores.sum(dim=1, keepdim=True)
    disparity = (scores * window_k).sum(dim=1, keepdim=True) / mass
    return (disparity, (mass / total).clamp(max=1.0)) if confidence else disparity


class DisparityRegression(nn.Module):
    """(N, 1, D, h, w) final volume -> (N, 1, H, W) disparity px, as ``options`` say: the
    authors' formulation, or ``regress_disparity`` with its chunk and window (no weights);
    with ``options.confidence``, (disparity, confidence), each (N, 1, H, W)."""

    def __init__(self, max_disp: int, options: GraphOptions) -> None:
        super().__init__()
        self.max_disp, self.options = max_disp, options

    def forward(self, cost: torch.Tensor, height: int, width: int) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        if self.options.authors_regression:
            return authors_regression(cost, height, width, self.max_disp)
        return regress_disparity(cost, height, width, self.max_disp, self.options.regression_chunk,
                                 self.options.regression_window, self.options.confidence)
