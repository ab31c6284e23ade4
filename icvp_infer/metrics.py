"""Stereo metrics (numpy only). Disparities are (H, W) float arrays in pixels.

Ground truth is invalid where it is non-finite (inf, NaN) or <= 0 (KITTI's 0), and
optionally where it reaches ``max_disp`` (the authors' evaluation cut). A prediction that
is non-finite (a hole, e.g. after the left-right check) counts as a bad pixel for every
threshold and is left out of the end-point error; ``density`` says how many there were.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .geometry import Calibration

DEFAULT_THRESHOLDS = (0.5, 1.0, 2.0, 3.0, 4.0)


def valid_gt(gt: np.ndarray, max_disp: float | None = None, mask: np.ndarray | None = None) -> np.ndarray:
    """Boolean mask of usable ground-truth pixels (finite, > 0, < max_disp, inside ``mask``)."""
    gt = np.asarray(gt, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt) & (gt > 0)
        if max_disp is not None:
            valid &= gt < max_disp
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    return valid


def _errors(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Absolute errors on valid pixels; inf where the prediction is missing."""
    p = np.asarray(pred, dtype=np.float64)[valid]
    g = np.asarray(gt, dtype=np.float64)[valid]
    err = np.full(p.shape, np.inf)
    ok = np.isfinite(p)
    err[ok] = np.abs(p[ok] - g[ok])
    return err


def epe(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """End-point error: mean |pred - gt| in px over valid pixels that have a prediction."""
    valid = valid_gt(gt) if valid is None else valid
    err = _errors(pred, gt, valid)
    err = err[np.isfinite(err)]
    return float(err.mean()) if err.size else float("nan")


def bad_pixel_rate(pred: np.ndarray, gt: np.ndarray, threshold: float, valid: np.ndarray | None = None) -> float:
    """Percentage of valid pixels with |pred - gt| > threshold px (holes count as bad)."""
    valid = valid_gt(gt) if valid is None else valid
    err = _errors(pred, gt, valid)
    return float(100.0 * (err > threshold).mean()) if err.size else float("nan")


def d1(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """KITTI D1: percentage of valid pixels with error > 3 px and > 5 % of the true disparity."""
    valid = valid_gt(gt) if valid is None else valid
    err = _errors(pred, gt, valid)
    g = np.asarray(gt, dtype=np.float64)[valid]
    return float(100.0 * ((err > 3.0) & (err > 0.05 * g)).mean()) if err.size else float("nan")


def density(pred: np.ndarray, valid: np.ndarray) -> float:
    """Percentage of valid ground-truth pixels that have a (finite) prediction."""
    p = np.asarray(pred)[valid]
    return float(100.0 * np.isfinite(p).mean()) if p.size else float("nan")


def depth_errors(pred: np.ndarray, gt: np.ndarray, calibration: Calibration, valid: np.ndarray) -> dict[str, float]:
    """Depth errors where both disparities give a depth: ``depth_abs_rel`` (mean |Zp - Zg| / Zg)
    and ``depth_rmse`` (m). ``calibration``: an ``icvp_infer.geometry.Calibration``."""
    zp, zg = calibration.depth(pred), calibration.depth(gt)
    both = valid & np.isfinite(zp) & np.isfinite(zg)
    if not both.any():
        return {"depth_abs_rel": float("nan"), "depth_rmse": float("nan")}
    diff = zp[both].astype(np.float64) - zg[both]
    return {"depth_abs_rel": float(np.mean(np.abs(diff) / zg[both])), "depth_rmse": float(np.sqrt(np.mean(diff**2)))}


def pair_metrics(pred: np.ndarray, gt: np.ndarray, *, max_disp: float | None = None, noc_mask: np.ndarray | None = None,
             thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS, calibration: Calibration | None = None,
                 ) -> dict[str, float]:
    """All metrics for one pair: ``epe``, ``bad_<t>`` (%), ``d1`` (%), ``density`` (%), and,
    with a non-occlusion mask, the same with a ``_noc`` suffix (the plain ones are "all");
    with a calibration, ``depth_abs_rel`` and ``depth_rmse`` (m) over all valid pixels."""
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    out: dict[str, float] = {}
    regions = {"": valid_gt(gt, max_disp)}
    if noc_mask is not None:
        regions["_noc"] = valid_gt(gt, max_disp, noc_mask)
    for suffix, valid in regions.items():
        out[f"epe{suffix}"] = epe(pred, gt, valid)
        for t in thresholds:
            out[f"bad_{t:g}{suffix}"] = bad_pixel_rate(pred, gt, t, valid)
        out[f"d1{suffix}"] = d1(pred, gt, valid)
        out[f"density{suffix}"] = density(pred, valid)
        out[f"valid_px{suffix}"] = float(valid.sum())
    if calibration is not None:
        out.update(depth_errors(pred, gt, calibration, regions[""]))
    return out
