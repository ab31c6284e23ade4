"""icvp-eval: EPE, bad-n and D1 of an ICVP model (or OpenCV SGBM) on a stereo dataset.

Over 100 lines for its 14 option declarations with help text and its per-pair printout; the
evaluation itself is icvp_infer.evaluation.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated

import typer

from icvp_infer.datasets import DATASETS
from icvp_infer.errors import one_line
from icvp_infer.evaluation import SUBMISSION_LAYOUTS
from icvp_infer.runtime import SCALE_RANGE

from .common import (
    AUTO_SCALES_TEXT,
    MaxMemoryOption,
    Precision,
    PrecisionOption,
    ProviderOption,
    ThreadsOption,
    fail,
    make_app,
    max_memory_option,
    number,
    progress,
    run_app,
    scale_value,
    version_option,
    warnings_as_lines,
)

PROG = "icvp-eval"
app = make_app(__doc__)
Dataset = enum.Enum("Dataset", {d: d for d in DATASETS}, type=str)
Submission = enum.Enum("Submission", {s: s for s in SUBMISSION_LAYOUTS}, type=str)


class Baseline(str, enum.Enum):
    sgbm = "sgbm"


@app.command()
def main(
    dataset: Annotated[Dataset, typer.Option(help="Dataset layout (see icvp_infer.datasets).")],
    root: Annotated[Path, typer.Option(help="Dataset folder.")],
    model: Annotated[Path | None, typer.Option(help="ICVP .onnx (default: $ICVP_MODEL, else the bundled model).")]
    = None,
    baseline: Annotated[Baseline | None, typer.Option(
        help="Also run OpenCV StereoSGBM (raw and hole-filled) through the same pipeline.")] = None,
    sgbm_disparities: Annotated[int | None, typer.Option(
        min=16, help="SGBM disparity range, rounded up to a multiple of 16 and below the image width "
                    "(default: the tightest multiple of 16 covering each pair's ground truth).")]
    = None,
    only_baseline: Annotated[bool, typer.Option("--only-baseline", help="Skip the network.")] = False,
    limit: Annotated[int | None, typer.Option(min=1, help="Evaluate the first N pairs.")] = None,
    max_disp: Annotated[float | None, typer.Option(
        parser=number(0.0, above=True), metavar="PX", help="Ignore ground truth >= this (the authors' cut).")]
    = None,
    provider: ProviderOption = None,
    precision: PrecisionOption = Precision.auto,
    threads: ThreadsOption = None,
    lr_check: Annotated[float | None, typer.Option(
        parser=number(0.0), metavar="PX",
        help="Left-right check threshold in px: inconsistent pixels are holes (scored as bad, density below 100).")]
    = None,
    min_confidence: Annotated[float | None, typer.Option(
        parser=number(0.0, 1.0), metavar="C",
        help="Pixels whose confidence is below C are holes, as with --lr-check (a model with the confidence "
             "output).")] = None,
    scale: Annotated[str | None, typer.Option(
        parser=scale_value, metavar="auto|FLOAT",
        help=f"Resize pairs by this factor ({SCALE_RANGE[0]:g} to {SCALE_RANGE[1]:g}) before matching; auto: the "
             f"largest of {AUTO_SCALES_TEXT} each pair's disparities fit (as icvp-infer's).")] = None,
    max_memory: MaxMemoryOption = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write per-pair and mean metrics.")] = None,
    submission: Annotated[Submission | None, typer.Option(help="Also write predictions in this layout.")] = None,
    submission_dir: Annotated[Path | None, typer.Option(
        help="Folder for --submission (default: submission).")] = None,
    version: Annotated[bool, version_option(PROG)] = False,
) -> None:
    """Print per-pair and mean EPE / bad-n / D1 with runtime per pair."""
    from icvp_infer import ModelError
    from icvp_infer.backends import check_providers
    from icvp_infer.batch import check_creatable, check_folder, check_result_file, make_folder_of
    from icvp_infer.datasets import iter_dataset
    from icvp_infer.errors import InputError, UsageError
    from icvp_infer.evaluation import SGBMSettings, evaluate, markdown_table, onnx_matcher, sgbm_matcher
    from icvp_infer.io import write_json
    from icvp_infer.models import resolve_model

    warnings_as_lines(PROG)
    if only_baseline and baseline is None:
        fail(PROG, "nothing to evaluate: --only-baseline needs --baseline sgbm", 2)
    if only_baseline and submission is not None:
        fail(PROG, "--submission writes the network's predictions; with --only-baseline there are none", 2)
    network_options = [name for name, value in (("--model", model), ("--provider", provider), ("--scale", scale),
                                                ("--max-memory", max_memory), ("--threads", threads),
                                                ("--lr-check", lr_check), ("--min-confidence", min_confidence))
                       if value is not None]
    if precision != Precision.auto:
        network_options.append("--precision")
    if only_baseline and network_options:  # options that would change nothing are a mistake in the command
        fail(PROG, f"{', '.join(network_options)} set{'s' if len(network_options) == 1 else ''} up the network; "
                   "--only-baseline runs none", 2)
    if sgbm_disparities is not None and baseline is None:
        fail(PROG, "--sgbm-disparities is the range of --baseline sgbm: give --baseline sgbm too", 2)
    if submission_dir is not None and submission is None:
        fail(PROG, "--submission-dir is the folder of --submission: give --submission LAYOUT too", 2)
    submission_dir = submission_dir or Path("submission")
    try:  # options and outputs first: a bad option or a failure to write must not come after the work
        check_providers(provider or None, precision.value)
        budget = max_memory_option(max_memory)
        if not only_baseline:
            model_path, _ = resolve_model(model)
        if json_path is not None:
            check_result_file(json_path)
            if not only_baseline and json_path.resolve() == model_path.resolve():
                raise UsageError(f"--json {json_path} is the model: refusing to overwrite it")
        if submission is not None:
            check_creatable(submission_dir)  # made once the model has loaded
        samples = list(iter_dataset(dataset.value, root))
    except (InputError, ModelError, FileNotFoundError, ValueError, OSError) as exc:
        fail(PROG, one_line(exc), 2 if isinstance(exc, UsageError) else 1)
    unscored = sum(s.gt_path is None for s in samples)
    predicts = submission is not None
    if not samples:
        fail(PROG, f"no pairs found in {root} ({dataset.value} layout)")
    if unscored == len(samples) and not predicts:
        fail(PROG, f"no pairs with ground truth found in {root} ({dataset.value} layout): {unscored} without; "
                   "--submission writes the network's predictions for them")
    if unscored:
        typer.echo(f"{PROG}: {unscored} of {len(samples)} pairs have no ground truth: "
                   + ("predicted for the submission, not scored" if predicts else "not scored"), err=True)

    methods = {}
    if not only_baseline:
        try:
            matcher, sm = onnx_matcher(model_path, provider, precision.value, budget, threads, scale=scale,
                                       lr_check=lr_check, min_confidence=min_confidence)
        except UsageError as exc:  # a graph without the confidence output
            fail(PROG, f"--min-confidence: {one_line(exc)}", 2)
        except (ModelError, ValueError) as exc:
            fail(PROG, one_line(exc))
        checked = f", left-right check {lr_check:g} px" if lr_check is not None else ""
        checked += f", confidence >= {min_confidence:g}" if min_confidence is not None else ""
        methods[f"ICVP {sm.info.variant} ({Path(model_path).name}){checked}"] = (matcher, True)
    if submission is not None:
        try:
            check_folder(submission_dir, create=True)
        except InputError as exc:
            fail(PROG, one_line(exc))
    if baseline is not None:
        for fill in (False, True):
            settings = SGBMSettings(num_disparities=sgbm_disparities, fill_holes=fill)
            methods[f"SGBM {'hole-filled' if fill else 'raw'}"] = (sgbm_matcher(settings), False)

    tracked = progress(PROG, "evaluating")
    results = {}
    for name, (matcher, is_network) in methods.items():
        sub = (submission.value, submission_dir) if submission and is_network else None
        results[name] = evaluate(matcher, samples, max_disp=max_disp, limit=limit, submission=sub, progress=tracked)
        for f in results[name].failed:
            typer.echo(f"{PROG}: failed: {f.name}: {f.error}", err=True)
    for name, r in results.items():
        typer.echo(f"\n{name}")
        for p in r.pairs:
            m = p.metrics
            typer.echo(f"  {p.name}: EPE {m['epe']:.3f} px, bad-2 {m['bad_2']:.2f} %, bad-3 {m['bad_3']:.2f} %, "
                       f"{p.seconds:.3f} s")
    typer.echo("\n" + markdown_table(results))  # printed before anything is written
    if json_path:
        try:
            make_folder_of(json_path)
            write_json(json_path, {n: r.to_dict() for n, r in results.items()})
        except (OSError, ValueError) as exc:
            fail(PROG, f"{one_line(exc)} (the results are printed above)")
    if predicts:
        network = next(iter(results.values()))
        typer.echo(f"{PROG}: {len(network.submitted)} of {len(network.submitted) + len(network.failed)} predictions "
                   f"written to {submission_dir} ({submission.value} layout)", err=True)
    if any(r.failed for r in results.values()):
        raise typer.Exit(1)


def entry() -> None:
    run_app(app, PROG)


if __name__ == "__main__":
    entry()
