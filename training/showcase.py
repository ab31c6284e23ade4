"""Pictures and numbers of the bundled default model on held-out real pairs.

    python -m training.showcase ../shared/data/middlebury2014_motorcycle_q docs/default_model_middlebury.png \
        data/middlebury2006_aloe_third docs/default_model_aloe.png

For each ``ROOT PICTURE`` pair (``folder`` layout) it prints EPE / bad-2 / bad-3 of the
model (fed RGB and, as a check, BGR) and of OpenCV SGBM (raw and hole-filled, range = tightest
multiple of 16 covering the ground truth), plus the network's EPE on exactly the pixels where
raw SGBM gives a value, and the network made sparse by its own left-right check (1 px), the
like-for-like comparison with raw SGBM. When the bundled graph does not use the authors'
regression, the same weights with the authors' soft-argmax are exported to a temporary file
and shown as well.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from icvp_infer import StereoMatcher, metrics
from icvp_infer import metadata as meta
from icvp_infer.datasets import iter_dataset
from icvp_infer.evaluation import SGBMSettings, evaluate, fill_holes, sgbm_matcher
from icvp_infer.io import colorize, read_image
from icvp_infer.models import bundled_model


def main() -> None:
    args = sys.argv[1:]
    if not args or len(args) % 2:
        sys.exit("usage: python -m training.showcase ROOT PICTURE [ROOT PICTURE ...]")
    matcher = StereoMatcher(bundled_model(), providers=["cpu"])  # fp32: the reference numbers
    default = StereoMatcher(bundled_model())  # what icvp-infer runs with no provider named
    print(f"default path: {default.describe()}")
    with tempfile.TemporaryDirectory() as tmp:
        authors = None
        if matcher.info.regression != meta.SOFT_ARGMAX:
            from icvp_infer.export import export_onnx, load_checkpoint

            model = load_checkpoint(bundled_model().with_suffix(".pt"), max_disp=matcher.max_disp)
            export_onnx(model, Path(tmp) / "soft_argmax.onnx", verify=False)
            authors = StereoMatcher(Path(tmp) / "soft_argmax.onnx", providers=["cpu"])
        for root, picture in zip(args[::2], args[1::2]):
            print(f"\n## {root}\n")
            showcase(matcher, default, Path(root), Path(picture), authors)


def showcase(matcher: StereoMatcher, default: StereoMatcher, root: Path, picture: Path,
             authors: StereoMatcher | None = None) -> None:
    """Print the table for one pair and write its picture. ``default``: the same graph on the
    default CPU path; ``authors``: the same weights with the authors' soft-argmax."""
    samples = list(iter_dataset("folder", root))
    extra = {} if authors is None else {
        "same weights, authors' soft-argmax, RGB": evaluate(lambda a, b, _: authors.predict(a, b), samples),
        "same weights, authors' soft-argmax, left-right check 1 px (sparse)": evaluate(
            lambda a, b, _: authors.match(a, b, lr_check=1.0).disparity, samples),
    }
    rows = {
        "ICVP tiny (bundled), RGB": evaluate(lambda a, b, _: matcher.predict(a, b), samples),
        f"ICVP tiny (bundled), RGB, default path ({default.describe()})": evaluate(
            lambda a, b, _: default.predict(a, b), samples),
        "ICVP tiny (bundled), fed BGR": evaluate(lambda a, b, _: matcher.predict(a[:, :, ::-1], b[:, :, ::-1]),
                                                 samples),
        "ICVP tiny (bundled), RGB, left-right check 1 px (sparse)": evaluate(
            lambda a, b, _: matcher.match(a, b, lr_check=1.0).disparity, samples),
        "ICVP tiny (bundled), RGB, left-right check 1 px + SGBM's hole filling": evaluate(
            lambda a, b, _: fill_holes(matcher.match(a, b, lr_check=1.0).disparity), samples),
        **extra,
        "OpenCV SGBM raw": evaluate(sgbm_matcher(SGBMSettings()), samples),
        "OpenCV SGBM hole-filled": evaluate(sgbm_matcher(SGBMSettings(fill_holes=True)), samples),
    }
    print("| method | EPE (px) | bad-2 (%) | bad-3 (%) | density (%) | s/pair |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        m = r.mean
        print(f"| {name} | {m['epe']:.3f} | {m['bad_2']:.2f} | {m['bad_3']:.2f} | {m['density']:.1f} | "
              f"{m['seconds']:.2f} |")
    sample = samples[0]
    left, right = read_image(sample.left), read_image(sample.right)
    net = matcher.predict(left, right)
    sgbm = sgbm_matcher(SGBMSettings())(left, right, sample)
    on_sgbm = metrics.valid_gt(sample.gt) & np.isfinite(sgbm)
    print(f"\nOn the {100 * on_sgbm.sum() / metrics.valid_gt(sample.gt).sum():.1f} % of pixels where raw SGBM "
          f"has a value: network EPE {metrics.epe(net, sample.gt, on_sgbm):.3f} px, "
          f"SGBM EPE {metrics.epe(sgbm, sample.gt, on_sgbm):.3f} px")
    vmax = float(np.max(sample.gt[np.isfinite(sample.gt)]))
    panels = [cv2.cvtColor(left.astype(np.uint8), cv2.COLOR_RGB2BGR), colorize(net, 0, vmax),
              colorize(sample.gt, 0, vmax)]
    strip = np.concatenate(panels, axis=1)
    strip = cv2.resize(strip, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    picture.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(picture), strip, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {picture}: left image | default model | ground truth (same colour range 0..{vmax:.0f} px)")


if __name__ == "__main__":
    main()
