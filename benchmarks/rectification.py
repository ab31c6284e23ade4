"""What rectification (``icvp-infer --rectify``) costs in accuracy and time, on the real pairs.

    python -m icvp_infer.benchmarks.rectification [--model M.onnx] [--root DIR ...]

Each real pair (``folder`` layout with ground truth; evaluation only) is made unrectified through
a rig of its own size with ``StereoRig.unrectify``: two cameras about 1 degree apart, with slightly
different intrinsics and lens distortion (a pinhole rig with barrel distortion, and a fisheye
rig). The model then matches the original pair, the unrectified pair rectified back (what
``--rectify`` does), and the unrectified pair as it is. A vertical rig of portrait cameras, the
second below the first, records the pair as well: its rectified views, turned by 90 degrees
(``StereoRig.turn``), are the pair again, so that this checks the turn end to end on real
pairs (the network sees the scenes upright, not on their side). The table gives EPE (px) / bad-3 (%)
against the ground truth, over the pixels that have it, and the median time of ``rectify`` (5
runs after the first, which builds the tables).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from icvp_infer import StereoMatcher
from icvp_infer.datasets import iter_dataset
from icvp_infer.metrics import bad_pixel_rate, epe, valid_gt
from icvp_infer.rectification import StereoRig
from icvp_infer.views import read_views

REPO = Path(__file__).resolve().parents[1]
ROOTS = (REPO.parent / "shared" / "data", REPO / "data")


def benchmark_rig(width: int, height: int, fisheye: bool, vertical: bool = False) -> StereoRig:
    """Two cameras 12 cm apart, turned by about 1 degree, with different intrinsics and
    distortion: barrel (k1 -0.10, -0.08) at a 58-degree field of view, or fisheye lenses at 90;
    whose rectified views are ``width`` x ``height``. ``vertical``: portrait cameras, the second
    below the first, so that the rectified views, turned, are landscape again."""
    if vertical:
        width, height = height, width
    focal = 0.5 * max(width, height) if fisheye else 0.9 * max(width, height)
    k1 = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    k2 = np.array([[focal * 1.01, 0, width / 2 - 2], [0, focal * 1.01, height / 2 + 1], [0, 0, 1]])
    d1, d2 = ([0.02, -0.01, 0, 0], [0.01, 0, 0, 0]) if fisheye else ([-0.10, 0.02, 0, 0, 0], [-0.08, 0.01, 0, 0, 0])
    rotation = cv2.Rodrigues(np.array([0.01, -0.015, 0.005]))[0]
    t = [0.003, -0.12, 0.002] if vertical else [-0.12, 0.003, 0.002]
    return StereoRig(k1, np.array(d1), k2, np.array(d2), rotation, np.array(t), width, height, fisheye=fisheye)


def scores(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    valid = valid_gt(gt)
    return epe(pred, gt, valid), bad_pixel_rate(pred, gt, 3.0, valid)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default=None, help="ONNX graph (default: the bundled model)")
    parser.add_argument("--root", action="append", type=Path,
                        help="folder of real pairs (default: ../shared/data and data)")
    args = parser.parse_args()
    matcher = StereoMatcher(args.model)
    samples = [s for root in (args.root or ROOTS) if root.is_dir() for s in iter_dataset("folder", root) if s.gt_path]
    print(f"model {matcher.model_path}, {matcher.describe()}")
    print("| pair | size | original | pinhole rig: rectified ; as recorded | fisheye rig: rectified ; as recorded "
          "| vertical pinhole rig: rectified | rectify ms: pinhole / fisheye |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for sample in sorted(samples, key=lambda s: s.name):
        (left, right), gt = read_views(sample.left, sample.right), sample.read_gt()
        height, width = gt.shape
        row, milliseconds = [scores(matcher.predict(left, right), gt)], {}
        for fisheye in (False, True):
            rig = benchmark_rig(width, height, fisheye)
            raw = rig.unrectify(left, right)
            rig.rectify(*raw)  # builds the tables
            times = []
            for _ in range(5):
                start = time.perf_counter()
                back = rig.rectify(*raw)
                times.append(time.perf_counter() - start)
            milliseconds[fisheye] = 1000 * np.median(times)
            row += [scores(matcher.predict(*back), gt), scores(matcher.predict(*raw), gt)]
        vertical = benchmark_rig(width, height, False, vertical=True)  # views turned: the pair as it was
        row.append(scores(matcher.predict(*vertical.rectify(*vertical.unrectify(left, right))), gt))
        rows.append(row)
        cells = [f"{e:.2f} / {b:.2f}" for e, b in row]
        print(f"| {sample.name} | {width}x{height} | {cells[0]} | {cells[1]} ; {cells[2]} | {cells[3]} ; {cells[4]} "
              f"| {cells[5]} | {milliseconds[False]:.1f} / {milliseconds[True]:.1f} |")
    mean = np.mean(np.array(rows), axis=0)
    cells = [f"{e:.2f} / {b:.2f}" for e, b in mean]
    print(f"| mean of {len(rows)} | | {cells[0]} | {cells[1]} ; {cells[2]} | {cells[3]} ; {cells[4]} | {cells[5]} | |")


if __name__ == "__main__":
    main()
