"""icvp-export: ICVP checkpoint (authors' format) -> validated ONNX graph."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from icvp_infer.config import MAX_DISP_MULTIPLE, PRESETS, check_max_disp
from icvp_infer.errors import MemoryLimitError, one_line, unforeseen
from icvp_infer.models import BUNDLED_DIR

from .common import export_extra_hint, fail, make_app, number, run_app, version_option

PROG = "icvp-export"
#: Calibration pairs read at most (--int8-calibration): ranges of activations settle within tens.
MAX_CALIBRATION_PAIRS = 32
app = make_app(__doc__)


#: Typer choices derived from the preset registry.
Preset = enum.Enum("Preset", {name: name for name in PRESETS}, type=str)
Variant = enum.Enum("Variant", {"auto": "auto", **{name: name for name in PRESETS}}, type=str)


@app.command()
def main(
    checkpoint: Annotated[Path | None, typer.Argument(help="Checkpoint written by the authors' code (.pt).")] = None,
    output: Annotated[Path, typer.Option("-o", "--output", help="The .onnx file to write.")] = Path("icvp.onnx"),
    variant: Annotated[Variant, typer.Option(help="Preset the checkpoint must be; auto detects.")] = Variant.auto,
    max_disp: Annotated[int, typer.Option(
        help=f"Max disparity in pixels, fixed in the graph; multiple of {MAX_DISP_MULTIPLE}.")] = 192,
    opset: Annotated[int, typer.Option(min=13, max=21, help="ONNX opset.")] = 17,
    fp16: Annotated[bool, typer.Option("--fp16", help="Half-precision body for GPUs (I/O stays float32).")] = False,
    float16_weights: Annotated[bool, typer.Option(
        "--float16-weights", help="Store the weights rounded to float16 (half the file); the graph still computes "
                                  "in float32 and is checked against the rounded model.")] = False,
    verify: Annotated[bool, typer.Option("--verify/--no-verify", help="Check ONNX Runtime against PyTorch.")] = True,
    random_init: Annotated[Preset | None, typer.Option(
        help="Export an untrained preset (runtime/memory benchmarks) instead of a checkpoint.")] = None,
    trust_checkpoint: Annotated[bool, typer.Option(
        "--trust-checkpoint",
        help="Allow full unpickling (can run code) for trusted checkpoints with non-tensor entries.")] = False,
    tolerance: Annotated[float | None, typer.Option(
        parser=number(0.0, above=True), metavar="PX", help="Validation tolerance in px.")] = None,
    regression_window: Annotated[int, typer.Option(
        help="0: the authors' soft-argmax over all disparities. R > 0: soft-argmax within R px of the "
             "argmax (sharper depth edges, fewer flying pixels; not the authors' output).")] = 0,
    confidence: Annotated[bool, typer.Option(
        "--confidence", help="Add a second output, the confidence (0..1): the probability within the regression "
                             "window of the argmax (icvp-infer --confidence, --min-confidence). Needs "
                             "--regression-window.")] = False,
    int8_calibration: Annotated[tuple[str, str] | None, typer.Option(
        metavar="LEFT RIGHT", help="Calibrate the graph for precision int8 (the default on CPUs without native "
                                   "bf16: the 3D network's top level in int8, 1.3-1.4x f32's speed with VNNI) on "
                                   "these pairs (two folders or globs, as icvp-infer pairs them; up to "
                                   f"{MAX_CALIBRATION_PAIRS} spread over them; pairs like those it will "
                                   "match).")] = None,
    version: Annotated[bool, version_option(PROG)] = False,
) -> None:
    """Export CHECKPOINT (or --random-init PRESET) to ONNX with dynamic batch, height and width."""
    hint = export_extra_hint("icvp-export")
    if hint:
        fail(PROG, hint)
    if (checkpoint is None) == (random_init is None):
        fail(PROG, "give a CHECKPOINT or --random-init PRESET (one of them)", 2)
    if random_init is not None and (variant != Variant.auto or trust_checkpoint):  # would change nothing
        fail(PROG, f"{'--variant' if variant != Variant.auto else '--trust-checkpoint'} is about a CHECKPOINT; "
                   "--random-init names the preset", 2)
    if fp16 and float16_weights:
        fail(PROG, "--fp16 stores the weights in float16 already; --float16-weights is for the float32 graph", 2)
    if tolerance is not None and not verify:
        fail(PROG, "--tolerance is the validation's; --no-verify skips it", 2)
    try:
        check_max_disp(max_disp)
    except ValueError as exc:
        fail(PROG, f"--max-disp: {exc}", 2)
    if not 0 <= regression_window < max_disp:
        fail(PROG, f"--regression-window must be in [0, {max_disp}), got {regression_window}", 2)
    if confidence and regression_window == 0:
        fail(PROG, "--confidence is the probability within the regression window: give --regression-window R > 0", 2)
    if fp16 and int8_calibration is not None:
        fail(PROG, "--int8-calibration is for the float32 graph (OpenVINO's CPU runs it); --fp16 is for GPUs", 2)
    calibration = calibration_pairs(*int8_calibration) if int8_calibration is not None else None
    if output.suffix.lower() != ".onnx":
        fail(PROG, f"output must end in .onnx: {output}", 2)
    if output.is_file() and output.resolve().parent == BUNDLED_DIR.resolve():
        fail(PROG, f"{output} is a model shipped with the package: refusing to overwrite it "
                   "(training/package.py replaces the default model)", 2)

    from icvp_infer.export import (
        CheckpointError,
        ExportError,
        GraphOptions,
        build_model,
        export_onnx,
        load_checkpoint,
        sha256_file,
    )

    options = GraphOptions(regression_window=regression_window, confidence=confidence)
    try:
        if random_init is not None:
            model = build_model(random_init.value, max_disp=max_disp, options=options)
            trained, digest = False, "none"
        else:
            model = load_checkpoint(checkpoint, variant=variant.value, max_disp=max_disp, trusted=trust_checkpoint,
                                    options=options)
            trained, digest = True, sha256_file(checkpoint)
        report = export_onnx(model, output, opset=opset, fp16=fp16, float16_weights=float16_weights,
                             verify=verify, tolerance=tolerance,
                             trained=trained, source_sha256=digest, int8_calibration=calibration,
                             int8_source=f"{int8_calibration[0]} + {int8_calibration[1]}" if calibration else "")
    except (CheckpointError, ExportError, MemoryLimitError) as exc:
        fail(PROG, one_line(exc))
    except Exception as exc:  # a failure of torch's exporter on an unusual checkpoint still ends as one line
        fail(PROG, unforeseen(exc))
    typer.echo(report.summary())


def calibration_pairs(left: str, right: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to ``MAX_CALIBRATION_PAIRS`` pairs of (H, W, 3) float32 RGB views found in ``left``
    and ``right`` (folders or globs), spread over them; exits with a one-line error where there
    are none or one cannot be read."""
    from icvp_infer.errors import ImageError, InputError, UsageError
    from icvp_infer.pairing import find_pairs
    from icvp_infer.views import read_views

    try:
        pairs, _ = find_pairs(left, right)
    except (InputError, OSError) as exc:
        fail(PROG, f"--int8-calibration: {one_line(exc)}", 2 if isinstance(exc, UsageError) else 1)
    if not pairs:
        fail(PROG, f"--int8-calibration: no image pairs found for {left} and {right}", 2)
    chosen = pairs[::max(1, len(pairs) // MAX_CALIBRATION_PAIRS)][:MAX_CALIBRATION_PAIRS]
    views = []
    for pair in chosen:
        try:
            views.append(read_views(pair.left, pair.right))  # as the runtime will see them
        except (ImageError, OSError) as exc:
            fail(PROG, f"--int8-calibration: {one_line(exc)}")
    return views


def entry() -> None:
    run_app(app, PROG)


if __name__ == "__main__":
    entry()
