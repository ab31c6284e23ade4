"""Disparity regression: trilinear upsampling of the cost volume and soft-argmax."""

from __future__ import annotations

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


def full_resolution(planes: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(N, K, h, w) disparity planes -> (N, K, height, width), bilinear with align_corners=True
    (the spatial part of the authors' trilinear resize)."""
    return F.interpolate(planes, size=(height, width), mode="bilinear", align_corners=True)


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
    "flying pixels" between foreground and background; it costs a second pass over the
    planes (``_windowed_soft_argmax``).
    """
    cost = upsample_disparity_axis(cost[:, 0], max_disp)
    step = chunk if 0 < chunk < max_disp else max_disp
    starts = range(0, max_disp, step)

    if window > 0:
        return _windowed_soft_argmax(cost, height, width, starts, window, confidence)
    if confidence:
        raise ValueError("the confidence output needs a regression window > 0")
    weights = torch.stack([torch.arange(max_disp, dtype=cost.dtype, device=cost.device),
                           torch.ones(max_disp, dtype=cost.dtype, device=cost.device)])[:, :, None, None]
    peak = moments = None
    for start in starts:
        planes = full_resolution(cost[:, start: start + step], height, width)
        part_peak = planes.amax(dim=1, keepdim=True)
        part = F.conv2d(torch.exp(planes - part_peak), weights[:, start: start + planes.shape[1]])
        if moments is None:
            peak, moments = part_peak, part
        else:
            new_peak = torch.maximum(peak, part_peak)
            moments = moments * torch.exp(peak - new_peak) + part * torch.exp(part_peak - new_peak)
            peak = new_peak
    return moments[:, :1] / moments[:, 1:]


def after(tensor: torch.Tensor, earlier: torch.Tensor) -> torch.Tensor:
    """``tensor`` unchanged, computed after ``earlier`` (a finite tensor): an ordering edge in the
    exported graph. OpenVINO orders independent nodes by their depth in the graph, so without it
    every chunk's full-resolution planes were resized first and alive at once."""
    return tensor + earlier[:, :1, :1, :1] * 0


def _windowed_soft_argmax(cost: torch.Tensor, height: int, width: int, starts: range, window: int,
                          confidence: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """``cost``: (N, D, h, w), the volume upsampled along disparities; ``starts``: the chunks'
    first planes. Two passes over the chunks of full-resolution planes, each chunk resized in
    turn (``after`` the previous one's result, so that one chunk exists at a time):

    1. each pixel's peak value and plane (the first one on ties: one TopK node reads the
       chunk), merged over the chunks, and for ``confidence`` the softmax's normaliser
       sum_k exp(V_k - peak), merged by the maxima (as in the chunked soft-argmax);
    2. sum_k exp(V_k - peak) * (k, 1) over the planes within ``window`` of the peak, by a mask
       and a 1x1 conv per chunk: the disparity and the mass within the window.

    Its ``after`` edge also keeps the engines from merging the two passes' resizes of a chunk
    into one whose output lives through both passes. Gathering the planes around the peak instead (one pass
    and a GatherElements per chunk) kept every chunk alive for the gathering and needed a layout
    change of each chunk before it: the bundled graph at 576x960 took 835 MB on OpenVINO bf16
    against the non-windowed ``small`` graph's 529 MB, and the regression alone 1.16 s of f32
    time (2-core AMD EPYC, Zen 5); ``benchmarks/README.md`` has the figures."""
    num_planes, step = cost.shape[1], starts.step
    peak = index = total = None
    for start in starts:
        end = min(start + step, num_planes)
        chunk = cost[:, start:end] if peak is None else after(cost[:, start:end], total if confidence else peak)
        planes = full_resolution(chunk, height, width)
        part_peak, part_index = planes.topk(1, dim=1)
        # A no-op reduction over the one plane: the exported graph's shapes then say 1 there
        # (after TopK they leave it symbolic, and so would the confidence output's).
        part_peak = part_peak.amax(dim=1, keepdim=True)
        part_index = part_index.to(part_peak.dtype).amax(dim=1, keepdim=True) + start  # float: no int64 maps
        part_total = torch.exp(planes - part_peak).sum(dim=1, keepdim=True) if confidence else None
        if peak is None:
            peak, index, total = part_peak, part_index, part_total
            continue
        better = part_peak > peak
        new_peak = torch.where(better, part_peak, peak)
        if confidence:
            total = total * torch.exp(peak - new_peak) + part_total * torch.exp(part_peak - new_peak)
        peak, index = new_peak, torch.where(better, part_index, index)
    moments = None
    for start in starts:
        end = min(start + step, num_planes)
        planes = full_resolution(after(cost[:, start:end], index if moments is None else moments), height, width)
        k = torch.tensor(list(range(start, end)), dtype=planes.dtype, device=planes.device)[None, :, None, None]
        near = ((k - index).abs() <= window).to(planes.dtype)
        weights = torch.cat([k, torch.ones_like(k)]).reshape(2, end - start, 1, 1)  # sum_k (k, 1) * score_k
        part = F.conv2d(torch.exp(planes - peak) * near, weights)
        moments = part if moments is None else moments + part
    disparity = moments[:, :1] / moments[:, 1:]
    return (disparity, (moments[:, 1:] / total).clamp(max=1.0)) if confidence else disparity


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
