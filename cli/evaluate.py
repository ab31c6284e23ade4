"""icvp-eval: EPE, bad-n and D1 of an ICVP model (or OpenCV SGBM) on a stereo dataset."""

from __future__ import annotations

import enum
import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from .common import fail, make_app, one_line, run_app

PROG = "icvp-eval"
app = make_app(__doc__)


class Dataset(str, enum.Enum):
    sceneflow = "sceneflow"
    kitti2015 = "kitti2015"
    kitti2012 = "kitti2012"
    middlebury = "middlebury"
    eth3d = "eth3d"
    folder = "folder"


class Baseline(str, enum.Enum):
    sgbm = "sgbm"


class Submission(str, enum.Enum):
    kitti = "kitti"
    eth3d = "eth3d"


SHOWN = ("epe", "bad_1", "bad_2", "bad_3", "d1", "density")


def _table(results: dict[str, dict]) -> str:
    lines = ["| method | pairs | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) | D1 (%) | density (%) | s/pair |",
             "|---|---|---|---|---|---|---|---|---|"]
    for method, r in results.items():
        m = r["mean"]
        cells = " | ".join(f"{m[k]:.3f}" if k == "epe" else f"{m[k]:.2f}" for k in SHOWN)
        lines.append(f"| {method} | {len(r['pairs'])} | {cells} | {m['seconds']:.3f} |")
    return "\n".join(lines)


@app.command()
def main(
    dataset: Annotated[Dataset, typer.Option(help="Dataset layout (see icvp_infer.datasets).")],
    root: Annotated[Path, typer.Option(help="Dataset folder.")],
    model: Annotated[Path | None, typer.Option(help="ICVP .onnx (default: $ICVP_MODEL, else the bundled model).")]
    = None,
    baseline: Annotated[Baseline | None, typer.Option(
        help="Also run OpenCV StereoSGBM (raw and hole-filled) through the same pipeline.")] = None,
    sgbm_disparities: Annotated[int | None, typer.Option(
        min=16, help="SGBM disparity range (default: tightest multiple of 16 covering each pair's ground truth).")]
    = None,
    only_baseline: Annotated[bool, typer.Option("--only-baseline", help="Skip the network.")] = False,
    limit: Annotated[int | None, typer.Option(min=1, help="Evaluate the first N pairs.")] = None,
    max_disp: Annotated[float | None, typer.Option(help="Ignore ground truth >= this (the authors' cut).")] = None,
    provider: Annotated[list[str] | None, typer.Option(help="Execution provider(s), e.g. cuda, cpu.")] = None,
    scale: Annotated[float | None, typer.Option(min=0.05, max=8.0, help="Resize pairs before matching.")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write per-pair and mean metrics.")] = None,
    submission: Annotated[Submission | None, typer.Option(help="Also write predictions in this layout.")] = None,
    submission_dir: Annotated[Path, typer.Option(help="Folder for --submission.")] = Path("submission"),
) -> None:
    """Print per-pair and mean EPE / bad-n / D1 with runtime per pair."""
    from icvp_infer.datasets import iter_dataset
    from icvp_infer.evaluation import SGBMSettings, evaluate, onnx_matcher, sgbm_matcher

    try:
        samples = list(iter_dataset(dataset.value, root))
    except (FileNotFoundError, ValueError, OSError) as exc:
        fail(PROG, one_line(exc))
    if not samples:
        fail(PROG, f"no pairs with ground truth found in {root} ({dataset.value} layout)")
    def tracked(items):
        with typer.progressbar(items, label="evaluating", file=sys.stderr) as bar:
            yield from bar

    methods = {}
    if not only_baseline:
        from icvp_infer import ModelError
        from icvp_infer.models import default_model

        model_path = model or default_model()[0]
        if model_path is None:
            fail(PROG, "no model: pass --model M.onnx or set $ICVP_MODEL (or use --only-baseline)")
        try:
            matcher, sm = onnx_matcher(model_path, provider, scale=scale)
        except ModelError as exc:
            fail(PROG, one_line(exc))
        methods[f"ICVP {sm.info.variant} ({Path(model_path).name})"] = (matcher, True)
    if baseline is not None:
        for fill in (False, True):
            settings = SGBMSettings(num_disparities=sgbm_disparities, fill_holes=fill)
            methods[f"SGBM {'hole-filled' if fill else 'raw'}"] = (sgbm_matcher(settings), False)
    if not methods:
        fail(PROG, "nothing to evaluate: --only-baseline needs --baseline sgbm", 2)

    results = {}
    for name, (matcher, is_network) in methods.items():
        sub = (submission.value, submission_dir) if submission and is_network else None
        results[name] = evaluate(matcher, samples, max_disp=max_disp, limit=limit, submission=sub, progress=tracked)
        for f in results[name]["failed"]:
            typer.echo(f"{PROG}: failed: {f['name']}: {f['error']}", err=True)
    for name, r in results.items():
        typer.echo(f"\n{name}")
        for p in r["pairs"]:
            typer.echo(f"  {p['name']}: EPE {p['epe']:.3f} px, bad-2 {p['bad_2']:.2f} %, bad-3 {p['bad_3']:.2f} %, "
                       f"{p['seconds']:.3f} s")
    typer.echo("\n" + _table(results))
    if json_path:
        json_path.write_text(json.dumps(results, indent=2))
    if any(r["failed"] for r in results.values()):
        raise typer.Exit(1)


def entry() -> None:
    run_app(app, PROG)


if __name__ == "__main__":
    entry()
