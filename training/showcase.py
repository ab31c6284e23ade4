"""The bundled default model on every real pair at hand, against OpenCV SGBM.

    python -m training.showcase                 # the README's table and docs/default_model_pairs.png
    python -m training.showcase --model candidate.onnx   # the same table for another export (no picture)
    python -m training.showcase --precision int8         # the default path of a CPU without bf16 (no picture)
    python -m training.showcase --detail ../shared/data/middlebury2014_motorcycle_q data/middlebury2006_aloe_third

Pairs: every ``folder``-layout pair in ``../shared/data`` and ``data/`` (held out from training:
never train or tune on them). One row per pair and the mean row: EPE (px) / bad-2 / bad-3 (%) of
the model on the default CPU path, of raw OpenCV SGBM (EPE over the pixels it gives a value;
holes are bad pixels in bad-n; its density) and of hole-filled SGBM; SGBM's range is the
tightest multiple of 16 covering the ground truth. The picture has one row per pair: left image,
model, ground truth (same colour range).

``--detail ROOT ...``: for each pair, the model fed RGB and BGR, on ONNX Runtime fp32 and on the
default path, made sparse by its own left-right check (1 px) and then hole-filled like SGBM,
and, when the bundled graph does not use the authors' regression, the same weights with the
authors' soft-argmax (exported to a temporary file).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from icvp_infer import StereoMatcher
from icvp_infer import metadata as meta
from icvp_infer.backends import PRECISIONS
from icvp_infer.datasets import Sample, iter_dataset
from icvp_infer.evaluation import SGBMSettings, evaluate, fill_holes, sgbm_matcher
from icvp_infer.io import colorize
from icvp_infer.models import bundled_model
from icvp_infer.views import read_views

REPO = Path(__file__).resolve().parents[1]
PAIR_ROOTS = (REPO.parent / "shared" / "data", REPO / "data")
PAIR_NAMES = {
    "flyingthings3d_test_A_0000_0006": "FlyingThings3D TEST A 0000/6",
    "kitti2015_000000": "KITTI 2015 000000",
    "middlebury2003_cones": "Middlebury 2003 Cones",
    "middlebury2005_laundry": "Middlebury 2005 Laundry",
    "middlebury2006_aloe_third": "Middlebury 2006 Aloe",
    "middlebury2006_plastic": "Middlebury 2006 Plastic",
    "middlebury2014_motorcycle_q": "Middlebury 2014 Motorcycle",
}


def pair_folder(name: str, roots: tuple[Path, ...] = PAIR_ROOTS) -> Path:
    """The folder of the real pair ``name`` (e.g. ``middlebury2006_plastic``): under the first
    of ``roots`` that has it, else where the first root would hold it (so callers can skip)."""
    return next((root / name for root in roots if (root / name).is_dir()), roots[0] / name)


def real_pairs(roots: tuple[Path, ...] = PAIR_ROOTS) -> list[Sample]:
    """Every folder-layout pair with ground truth under ``roots`` (missing roots are skipped),
    sorted by display name."""
    samples = [s for root in roots if root.is_dir() for s in iter_dataset("folder", root) if s.gt_path]
    return sorted(samples, key=lambda s: PAIR_NAMES.get(s.name, s.name))


def pairs_table(model: StereoMatcher, samples: list[Sample]) -> str:
    """The markdown table of ``model`` against raw and hole-filled SGBM, one row per pair and
    the mean, and a line counting the pairs it wins."""
    results = {
        "model": evaluate(lambda a, b, _: model.predict(a, b), samples),
        "raw": evaluate(sgbm_matcher(SGBMSettings()), samples),
        "filled": evaluate(sgbm_matcher(SGBMSettings(fill_holes=True)), samples),
    }
    lines = ["| pair | default model: EPE / bad-2 / bad-3 | SGBM raw: EPE * / bad-2 / bad-3 (density) | "
             "SGBM hole-filled: EPE / bad-2 / bad-3 | bad-3 below SGBM hole-filled |",
             "|---|---|---|---|---|"]
    failed = [f"{f.name} ({f.error})" for r in results.values() for f in r.failed]
    if failed:
        raise SystemExit(f"showcase: pairs failed: {'; '.join(failed)}")
    rows = [(PAIR_NAMES.get(s.name, s.name), [r.pairs[i].metrics for r in results.values()])
            for i, s in enumerate(samples)]  # no pair failed, so every result lists them in order
    rows.append((f"mean of {len(samples)}", [r.mean for r in results.values()]))
    for name, (m, raw, filled) in rows:
        wins = "yes" if m["bad_3"] < filled["bad_3"] else "no"
        lines.append(f"| {name} | {m['epe']:.2f} / {m['bad_2']:.2f} / {m['bad_3']:.2f} | "
                     f"{raw['epe']:.2f} / {raw['bad_2']:.2f} / {raw['bad_3']:.2f} ({raw['density']:.1f} %) | "
                     f"{filled['epe']:.2f} / {filled['bad_2']:.2f} / {filled['bad_3']:.2f} | {wins} |")
    m, filled = results["model"].mean, results["filled"].mean
    wins = sum(p.metrics["bad_3"] < q.metrics["bad_3"] for p, q in zip(results["model"].pairs, results["filled"].pairs))
    lines.append(f"\nbad-3 below hole-filled SGBM on {wins} of {len(samples)}; "
                 f"mean bad-3 {m['bad_3'] / filled['bad_3']:.2f}x hole-filled SGBM's, "
                 f"mean EPE {m['epe']:.2f} against {filled['epe']:.2f} px; "
                 f"unrounded means (to compare two models): EPE {m['epe']:.4f} px, bad-3 {m['bad_3']:.4f} %")
    return "\n".join(lines)


def pairs_picture(model: StereoMatcher, samples: list[Sample], path: Path, row_height: int = 160) -> None:
    """One row per pair: left image | model | ground truth, each ``row_height`` px high (PNG)."""
    rows = []
    for sample in samples:
        (left, right), gt = read_views(sample.left, sample.right), sample.read_gt()
        vmax = float(np.max(gt[np.isfinite(gt)]))
        panels = [cv2.cvtColor(left.astype(np.uint8), cv2.COLOR_RGB2BGR), colorize(model.predict(left, right), 0, vmax),
                  colorize(gt, 0, vmax)]
        row = np.concatenate(panels, axis=1)
        rows.append(cv2.resize(row, (round(row.shape[1] * row_height / row.shape[0]), row_height),
                               interpolation=cv2.INTER_AREA))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(rows, axis=0), [cv2.IMWRITE_PNG_COMPRESSION, 9])


def detail(root: Path, fp32: StereoMatcher, default: StereoMatcher, authors: StereoMatcher | None) -> str:
    """Every variant of the model on one pair, with SGBM (markdown)."""
    samples = list(iter_dataset("folder", root))
    rows = {
        "default model (RGB), ONNX Runtime fp32": evaluate(lambda a, b, _: fp32.predict(a, b), samples),
        f"default model (RGB), default path ({default.describe()})": evaluate(
            lambda a, b, _: default.predict(a, b), samples),
        "default model, left-right check 1 px": evaluate(
            lambda a, b, _: fp32.match(a, b, lr_check=1.0).disparity, samples),
        "default model, left-right check 1 px, holes filled as SGBM's": evaluate(
            lambda a, b, _: fill_holes(fp32.match(a, b, lr_check=1.0).disparity), samples),
        "default model fed BGR": evaluate(lambda a, b, _: fp32.predict(a[:, :, ::-1], b[:, :, ::-1]), samples),
    }
    if authors is not None:
        rows["same weights, authors' soft-argmax"] = evaluate(lambda a, b, _: authors.predict(a, b), samples)
        rows["same weights, authors' soft-argmax, left-right check 1 px"] = evaluate(
            lambda a, b, _: authors.match(a, b, lr_check=1.0).disparity, samples)
    rows["OpenCV SGBM raw"] = evaluate(sgbm_matcher(SGBMSettings()), samples)
    rows["OpenCV SGBM hole-filled"] = evaluate(sgbm_matcher(SGBMSettings(fill_holes=True)), samples)
    lines = [f"| {PAIR_NAMES.get(root.name, root.name)} | EPE (px) | bad-2 (%) | bad-3 (%) | density (%) |",
             "|---|---|---|---|---|"]
    for name, r in rows.items():
        m = r.mean
        lines.append(f"| {name} | {m['epe']:.2f} | {m['bad_2']:.2f} | {m['bad_3']:.2f} | {m['density']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, help="an exported ONNX file instead of the bundled model")
    p.add_argument("--picture", type=Path, help="where to draw the picture (default: the README's, for the "
                                                "bundled model only)")
    p.add_argument("--detail", type=Path, nargs="+", metavar="ROOT", help="every variant on these pairs")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="OpenVINO's precision on the default path (auto: what icvp-infer runs on this CPU)")
    args = p.parse_args()
    model_path = args.model or bundled_model()
    exact_default = args.model is None and args.precision == "auto"
    picture = args.picture or (REPO / "docs" / "default_model_pairs.png" if exact_default else None)
    default = StereoMatcher(model_path, precision=args.precision)  # with auto, what icvp-infer runs
    print(f"{model_path.name}, default path: {default.describe()}\n")
    if not args.detail:
        samples = real_pairs()
        print(pairs_table(default, samples))
        if picture:
            pairs_picture(default, samples, picture)
            print(f"\nwrote {picture}: left image | default model | ground truth, one row per pair")
        return
    fp32 = StereoMatcher(model_path, providers=["cpu"])
    with tempfile.TemporaryDirectory() as tmp:
        authors = None
        checkpoint = model_path.with_suffix(".pt")  # the authors' variant needs the weights beside the export
        if fp32.info.regression != meta.SOFT_ARGMAX and checkpoint.is_file():
            from icvp_infer.export import export_onnx, load_checkpoint

            model = load_checkpoint(checkpoint, max_disp=fp32.max_disp)
            export_onnx(model, Path(tmp) / "soft_argmax.onnx", verify=False)
            authors = StereoMatcher(Path(tmp) / "soft_argmax.onnx", providers=["cpu"])
        for root in args.detail:
            print(detail(root, fp32, default, authors) + "\n")


if __name__ == "__main__":
    main()
