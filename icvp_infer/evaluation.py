"""Evaluation pipeline: a matcher (ICVP through ONNX Runtime, or OpenCV SGBM) over a dataset.

``evaluate`` returns per-pair and mean metrics plus runtime per pair; it can write the
KITTI (``disp_0/*.png``), ETH3D (``low_res_two_view/*.pfm`` + ``*.txt``) and Middlebury
(``SCENE/disp0ICVP.pfm`` + ``SCENE/timeICVP.txt``) submission layouts.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import metrics
from .datasets import Sample, iter_dataset
from .errors import InputError, PairWarningLog, one_line, pair_failure, pair_warnings
from .io import atomic_write, decode_image, write_disparity
from .views import to_float_pair

if TYPE_CHECKING:
    from .runtime import StereoMatcher

#: Matcher: (left, right, top) -> (H, W) disparity px, inf = hole; left, right are (H, W, 3)
#: RGB float32 0..255, ``top`` the largest ground-truth disparity of the pair in px (None for a
#: pair without ground truth, predicted for a submission), there for methods that need a
#: per-pair range (SGBM's oracle range); networks ignore it. The ground truth itself never
#: reaches a matcher.
Matcher = Callable[[np.ndarray, np.ndarray, float | None], np.ndarray]


@dataclass(frozen=True)
class SGBMSettings:
    """OpenCV StereoSGBM as used for the baseline (block 5, P1 = 8*3*5^2, P2 = 32*3*5^2,
    3-way mode, uniqueness 10, speckle window 100 / range 2, LR max diff 1).
    ``num_disparities`` None: the tightest multiple of 16 covering the pair's ground truth."""

    num_disparities: int | None = None
    block_size: int = 5
    fill_holes: bool = False


def sgbm_disparity(left: np.ndarray, right: np.ndarray, num_disparities: int, block_size: int = 5) -> np.ndarray:
    """OpenCV SGBM on an RGB pair; (H, W) float32 px with inf where SGBM gives no value.
    ``num_disparities`` is rounded up to a multiple of 16 and must stay below the width
    (InputError); OpenCV's own errors become one-line RuntimeErrors."""
    import cv2

    nd = int(np.ceil(num_disparities / 16) * 16)
    if nd >= left.shape[1]:
        raise InputError(f"SGBM disparity range {nd} is not below the image width {left.shape[1]}")
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=nd, blockSize=block_size,
                                 P1=8 * 3 * block_size**2, P2=32 * 3 * block_size**2, disp12MaxDiff=1,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    to_u8 = lambda x: np.clip(x, 0, 255).astype(np.uint8)[:, :, ::-1].copy()  # noqa: E731  (BGR for OpenCV)
    try:
        raw = sgbm.compute(to_u8(left), to_u8(right)).astype(np.float32) / 16.0
    except cv2.error as exc:  # not a Python error type: it would escape the batch as a traceback
        raise RuntimeError(f"OpenCV SGBM failed: {one_line(exc)}") from None
    raw[raw < 0] = np.inf
    return raw


def fill_holes(disp: np.ndarray) -> np.ndarray:
    """Fill each hole with the smaller (farther) of the nearest valid values to its left and
    right on the same row, the usual background-favouring interpolation."""
    disp = np.asarray(disp, dtype=np.float32)
    valid = np.isfinite(disp)
    h, w = disp.shape
    idx = np.where(valid, np.arange(w)[None, :], -1)
    left_idx = np.maximum.accumulate(idx, axis=1)
    idx_r = np.where(valid, np.arange(w)[None, :], w)
    right_idx = np.minimum.accumulate(idx_r[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    big = np.float32(np.inf)
    from_left = np.where(left_idx >= 0, disp[rows, np.clip(left_idx, 0, w - 1)], big)
    from_right = np.where(right_idx < w, disp[rows, np.clip(right_idx, 0, w - 1)], big)
    filled = np.where(valid, disp, np.minimum(from_left, from_right))
    filled[~np.isfinite(filled)] = 0.0  # a row without any valid pixel
    return filled


@dataclass(frozen=True)
class PairResult:
    """One pair's metrics (``metrics.pair_metrics`` names: ``epe``, ``bad_2``, ``d1``, ...)."""

    name: str
    seconds: float
    metrics: dict[str, float]


@dataclass(frozen=True)
class Failure:
    name: str
    error: str


@dataclass
class EvaluationResult:
    """Per-pair results of one method, the pairs it failed on, the dataset's pairs without
    ground truth (``unscored``: predicted only for a submission), those written to the
    submission, and the means."""

    pairs: list[PairResult] = field(default_factory=list)
    failed: list[Failure] = field(default_factory=list)
    unscored: list[str] = field(default_factory=list)
    submitted: list[str] = field(default_factory=list)  # pairs whose prediction is in the submission
    warning_log: PairWarningLog = field(default_factory=PairWarningLog)  # by pair name

    @property
    def warnings(self) -> list[str]:
        """"NAME: message" of each ``PairWarning`` as shown: once per message, named after the first pair."""
        return self.warning_log.shown

    def warn(self, name: str, messages: Iterable[str]) -> None:
        """The ``PairWarning`` s one pair gave (``errors.pair_warnings``; ``PairWarningLog.add``)."""
        self.warning_log.add(name, messages)

    @property
    def mean(self) -> dict[str, float]:
        """Mean of each metric over the pairs, and ``seconds`` per pair."""
        if not self.pairs:
            return {}
        keys = [*dict.fromkeys(k for p in self.pairs for k in p.metrics), "seconds"]
        return {k: float(np.nanmean([p.seconds if k == "seconds" else p.metrics.get(k, np.nan) for p in self.pairs]))
                for k in keys}

    def to_dict(self) -> dict:
        return {"pairs": [{"name": p.name, "seconds": p.seconds, **p.metrics,
                           "warnings": self.warning_log.by_pair.get(p.name, [])} for p in self.pairs],
                "mean": self.mean,
                "failed": [{**asdict(f), "warnings": self.warning_log.by_pair.get(f.name, [])} for f in self.failed],
                "unscored": self.unscored,
                "submitted": self.submitted, "warnings": self.warnings}


#: Layouts ``evaluate`` can write predictions in (``submission``).
SUBMISSION_LAYOUTS = ("kitti", "eth3d", "middlebury")
#: The method name in Middlebury's file names (``disp0ICVP.pfm``, ``timeICVP.txt``).
MIDDLEBURY_METHOD = "ICVP"
SHOWN = ("epe", "bad_1", "bad_2", "bad_3", "d1", "density")


def markdown_table(results: dict[str, EvaluationResult]) -> str:
    """One row per method: pairs, mean EPE / bad-n / D1 / density, depth errors where the
    dataset has a calibration, seconds per pair."""
    depth = any("depth_rmse" in r.mean for r in results.values())
    shown = SHOWN + (("depth_abs_rel", "depth_rmse") if depth else ())
    lines = ["| method | pairs | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) | D1 (%) | density (%) |"
             + (" depth AbsRel | depth RMSE (m) |" if depth else "") + " s/pair |",
             "|---" * (len(shown) + 3) + "|"]
    for method, r in results.items():
        m = r.mean
        if not m:
            lines.append(f"| {method} | 0 |" + " - |" * (len(shown) + 1))
            continue
        cells = " | ".join(f"{m.get(k, float('nan')):.3f}" if k in ("epe", "depth_abs_rel", "depth_rmse")
                           else f"{m[k]:.2f}" for k in shown)
        lines.append(f"| {method} | {len(r.pairs)} | {cells} | {m['seconds']:.3f} |")
    return "\n".join(lines)


def evaluate(matcher: Matcher, samples: Iterable[Sample], *, max_disp: float | None = None, limit: int | None = None,
             submission: tuple[str, Path] | None = None, progress: Callable[[Iterable], Iterable] | None = None,
             ) -> EvaluationResult:
    """Run ``matcher`` on each sample; a pair that fails is recorded and the others go on. A
    pair without ground truth is listed in ``unscored``, and matched only for a submission.
    ``limit``: the first N pairs run (with ground truth, unless for a submission).

    ``submission``: ("kitti", DIR) writes DIR/disp_0/<name>.png; ("eth3d", DIR) writes
    DIR/low_res_two_view/<name>.pfm and <name>.txt with the runtime; ("middlebury", DIR)
    writes DIR/<name>/disp0ICVP.pfm and timeICVP.txt (seconds).
    """
    samples = list(samples)
    result = EvaluationResult(unscored=[s.name for s in samples if s.gt_path is None])
    if submission is None:
        samples = [s for s in samples if s.gt_path is not None]
    samples = samples[:limit] if limit else samples
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="icvp-eval-read") as helper:
        ahead = helper.submit(read_stored_sample, samples[0]) if samples else None
        for index, sample in enumerate(progress(samples) if progress else samples):
            arrays = ahead  # the next pair is read while this one is matched
            ahead = helper.submit(read_stored_sample, samples[index + 1]) if index + 1 < len(samples) else None
            given: list[str] = []
            try:
                left, right, gt, noc_mask = arrays.result()
                with pair_warnings(given):  # the views' warnings too: converted here, not on the helper
                    left, right = to_float_pair(left, right)
                    start = time.perf_counter()
                    pred = matcher(left, right, largest_disparity(gt) if gt is not None else None)
                    seconds = time.perf_counter() - start
            except Exception as exc:  # the pair fails alone, a bug too
                result.failed.append(Failure(sample.name, pair_failure(exc)))
                continue
            finally:
                result.warn(sample.name, given)
            scored = gt is not None
            if scored:
                calibration = sample.calibration.for_image(left.shape[1], left.shape[0]) if sample.calibration else None
                scores = metrics.pair_metrics(pred, gt, max_disp=max_disp, noc_mask=noc_mask, calibration=calibration)
                result.pairs.append(PairResult(sample.name, seconds, scores))
            if submission is not None:
                try:
                    _write_submission(submission, sample.name, pred, seconds)
                    result.submitted.append(sample.name)
                except (OSError, ValueError) as exc:
                    result.failed.append(Failure(sample.name, one_line(exc)))
    return result


def read_sample(sample: Sample) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A sample's views ((H, W, 3) RGB float32 0..255; a 10-14-bit camera's 16-bit files scaled by
    their bit depth, ``views.to_float_pair``), its ground truth ((H, W) px, inf where unknown) and
    non-occluded mask ((H, W) bool), both None without ground truth. InputError where the ground
    truth or the mask is of another size than the views."""
    left, right, gt, noc_mask = read_stored_sample(sample)
    return *to_float_pair(left, right), gt, noc_mask


def read_stored_sample(sample: Sample) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``read_sample`` with the views as stored (``io.decode_image``: (H, W) grey or (H, W, 3)
    RGB, in the file's type): ``evaluate`` reads them ahead on a helper thread, which must give no
    ``PairWarning`` (``errors.pair_warnings``)."""
    left, right = decode_image(sample.left), decode_image(sample.right)
    if sample.gt_path is None:
        return left, right, None, None
    gt, noc_mask = sample.read_gt(), sample.read_noc_mask()
    for what, array in (("ground truth", gt), ("non-occluded mask", noc_mask)):
        if array is not None and array.shape != left.shape[:2]:
            raise InputError(f"{what} is {array.shape[1]}x{array.shape[0]}, the images "
                             f"{left.shape[1]}x{left.shape[0]}")
    return left, right, gt, noc_mask


def _write_submission(submission: tuple[str, Path], name: str, pred: np.ndarray, seconds: float) -> None:
    """One pair's prediction in a benchmark's layout; holes are 0 for KITTI and ETH3D, ``inf``
    (unknown) for Middlebury."""
    kind, folder = submission
    if kind not in SUBMISSION_LAYOUTS:
        raise ValueError(f"unknown submission layout {kind!r}; use {', '.join(SUBMISSION_LAYOUTS)}")
    dense = np.where(np.isfinite(pred), pred, 0.0).astype(np.float32)
    if kind == "kitti":
        (folder / "disp_0").mkdir(parents=True, exist_ok=True)
        write_disparity(folder / "disp_0" / f"{name}.png", dense)
        return
    if kind == "eth3d":
        out, disparity, runtime = folder / "low_res_two_view", f"{name}.pfm", f"{name}.txt"
        text = f"runtime {seconds:.4f}\n"
    else:  # MiddEval3: SCENE/disp0METHOD.pfm and SCENE/timeMETHOD.txt (seconds)
        out, disparity, runtime = folder / name, f"disp0{MIDDLEBURY_METHOD}.pfm", f"time{MIDDLEBURY_METHOD}.txt"
        text, dense = f"{seconds:.4f}\n", np.asarray(pred, np.float32)
    out.mkdir(parents=True, exist_ok=True)
    write_disparity(out / disparity, dense)
    atomic_write(out / runtime, lambda tmp: tmp.write_text(text))


def onnx_matcher(model_path: str | Path, providers: Sequence[str] | None = None, precision: str = "auto",
                 max_memory: float | str | None = None, threads: int | None = None,
                 **match_kwargs) -> tuple[Matcher, StereoMatcher]:
    """A ``Matcher`` running an ICVP .onnx (``StereoMatcher`` options; ``match_kwargs``: ``scale``,
    ``size``, ``lr_check``, ``min_confidence``), and the ``StereoMatcher``."""
    from .runtime import StereoMatcher

    sm = StereoMatcher(model_path, providers=providers, precision=precision, max_memory=max_memory, threads=threads,
                       confidence=match_kwargs.get("min_confidence") is not None)
    return (lambda left, right, _top: sm.match(left, right, **match_kwargs).disparity), sm


def largest_disparity(gt: np.ndarray) -> float:
    """The largest finite ground-truth disparity (px), 0 where there is none."""
    return float(np.max(gt[np.isfinite(gt)], initial=0.0))


def tightest_range(top: float) -> int:
    """Smallest multiple of 16 above a largest disparity ``top`` (px), at least 16."""
    return max(16, int(np.ceil((top + 1) / 16) * 16))


def sgbm_matcher(settings: SGBMSettings) -> Matcher:
    """A ``Matcher`` running OpenCV SGBM as ``settings`` say (range from the ground truth when
    ``num_disparities`` is None)."""

    def run(left: np.ndarray, right: np.ndarray, top: float | None) -> np.ndarray:
        if settings.num_disparities is None and top is None:
            raise InputError("no ground truth to take the SGBM disparity range from: give num_disparities")
        nd = settings.num_disparities or tightest_range(top)
        disp = sgbm_disparity(left, right, nd, settings.block_size)
        return fill_holes(disp) if settings.fill_holes else disp

    return run


def evaluate_model(model_path: str | Path, dataset: str, root: str | Path, *, providers: Sequence[str] | None = None,
                   precision: str = "auto", limit: int | None = None) -> EvaluationResult:
    """Convenience: an ICVP .onnx over a dataset with default settings."""
    matcher, _ = onnx_matcher(model_path, providers, precision)
    return evaluate(matcher, iter_dataset(dataset, root), limit=limit)
