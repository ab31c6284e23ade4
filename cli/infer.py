"""icvp-infer: disparity from a rectified stereo pair (or folders of pairs) with ONNX Runtime."""

from __future__ import annotations

import enum
import re
import sys
import time
from dataclasses import dataclass
from glob import glob
from pathlib import Path
from typing import Annotated

import typer

from icvp_infer.backends import PRECISIONS

from .common import fail, make_app, one_line, run_app

PROG = "icvp-infer"
app = make_app(__doc__)
Precision = enum.Enum("Precision", {p: p for p in PRECISIONS}, type=str)


@dataclass
class Pair:
    left: Path
    right: Path
    name: str  # output stem, mirrors the left input


def _glob_regex(pattern: str) -> re.Pattern[str]:
    parts = [re.escape(p) for p in pattern.split("*")]
    return re.compile("^" + "(.*)".join(parts).replace(r"\?", ".") + "$")


def find_pairs(left: str, right: str) -> tuple[list[Pair], list[str]]:
    """Pairs from two folders (matched by file name) or two globs (matched by what the
    wildcards stand for). Returns (pairs, problems)."""
    from icvp_infer.io import IMAGE_EXTENSIONS

    problems: list[str] = []
    if Path(left).is_dir() and Path(right).is_dir():
        lefts = {p.name: p for p in sorted(Path(left).iterdir()) if p.suffix.lower() in IMAGE_EXTENSIONS}
        rights = {p.name: p for p in sorted(Path(right).iterdir()) if p.suffix.lower() in IMAGE_EXTENSIONS}
        pairs = [Pair(lefts[n], rights[n], Path(n).stem) for n in lefts if n in rights]
        problems += [f"{lefts[n]}: no right image named {n} in {right}" for n in lefts if n not in rights]
        return pairs, problems
    lre, rre = _glob_regex(left), _glob_regex(right)
    lefts = {m.groups(): Path(p) for p in sorted(glob(left)) if (m := lre.match(p))}
    rights = {m.groups(): Path(p) for p in sorted(glob(right)) if (m := rre.match(p))}
    pairs = [Pair(path, rights[key], path.stem) for key, path in lefts.items() if key in rights]
    problems += [f"{path}: no matching right image for {right}" for key, path in lefts.items() if key not in rights]
    return pairs, problems


def _parse_size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    m = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if not m:
        fail(PROG, f"--size must be HxW (e.g. 540x960), got {text!r}", 2)
    return int(m.group(1)), int(m.group(2))


def _parse_range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    m = re.fullmatch(r"\s*([-+]?[\d.]+)\s*:\s*([-+]?[\d.]+)\s*", text)
    if not m or float(m.group(1)) >= float(m.group(2)):
        fail(PROG, f"--color-range must be MIN:MAX with MIN < MAX, got {text!r}", 2)
    return float(m.group(1)), float(m.group(2))


def _resolve_model(model: Path | None) -> tuple[Path, str]:
    from icvp_infer.models import ENV_VAR, default_model

    if model is not None:
        return model, "--model"
    path, source = default_model()
    if path is None:
        fail(PROG, f"no model: pass --model M.onnx, set ${ENV_VAR}, or export one with "
                   "`icvp-export CHECKPOINT -o M.onnx`")
    return path, source


@app.command()
def main(
    left: Annotated[str, typer.Argument(help="Left image, folder of left images, or a glob (quote it).")],
    right: Annotated[str, typer.Argument(help="Right image, folder, or glob matching LEFT.")],
    output: Annotated[Path, typer.Option("-o", "--output",
                                         help="Disparity file (.pfm, .png 16-bit KITTI, .npy), or a folder "
                                              "for a batch.")],
    model: Annotated[Path | None, typer.Option(
        help="ICVP .onnx graph. Default: $ICVP_MODEL, else the bundled tiny model (trained on synthetic "
             "scenes; demonstration grade).")] = None,
    provider: Annotated[list[str] | None, typer.Option(
        help="Provider in order of preference: openvino, cuda, tensorrt, cpu (ONNX Runtime CPU); repeatable. "
             "Default: CUDA if available, else OpenVINO, else ONNX Runtime CPU.")] = None,
    precision: Annotated[Precision, typer.Option(
        help="OpenVINO precision: auto (bf16 where the CPU has native bf16, else f32), f32 or bf16.")]
    = Precision.auto,
    strict_providers: Annotated[bool, typer.Option(help="Fail instead of falling back when a provider is missing.")]
    = False,
    threads: Annotated[int | None, typer.Option(min=1, help="CPU threads (default: one per core).")] = None,
    scale: Annotated[float | None, typer.Option(
        min=0.05, max=8.0, help="Resize the pair by this factor before matching (for disparities beyond "
                                "the model's max); output comes back at input size, values rescaled.")] = None,
    size: Annotated[str | None, typer.Option(help="Resize the pair to HxW before matching.")] = None,
    lr_check: Annotated[float | None, typer.Option(
        min=0.0, help="Left-right consistency threshold in px; inconsistent pixels become invalid "
                      "(inf in PFM/NPY, 0 in PNG).")] = None,
    mask: Annotated[Path | None, typer.Option(help="Write the validity mask (.png; a folder for a batch).")]
    = None,
    color: Annotated[Path | None, typer.Option(
        help="Write a colourised view (.png/.jpg; a folder for a batch).")] = None,
    color_range: Annotated[str | None, typer.Option(
        help="Colour range MIN:MAX in px (default 0:max disparity of the model).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="Output format in batch mode: pfm, png or npy.")] = "pfm",
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Print model, provider and timings.")] = False,
) -> None:
    """Compute disparity for LEFT/RIGHT, e.g. `icvp-infer left.png right.png -o disp.pfm`."""
    target_size = _parse_size(size)
    crange = _parse_range(color_range)
    if scale is not None and target_size is not None:
        fail(PROG, "give --scale or --size, not both", 2)
    batch = Path(left).is_dir() or any(c in left for c in "*?")
    from icvp_infer.io import DISPARITY_FORMATS

    if not batch:
        if output.suffix.lower() not in DISPARITY_FORMATS:
            fail(PROG, f"unknown output format {output.suffix or '(none)'!r} for {output}; use .pfm, .png or .npy", 2)
        for p in (output, mask, color):
            if p is not None and not (p.parent if str(p.parent) else Path(".")).is_dir():
                fail(PROG, f"cannot write {p}: folder {p.parent} does not exist")
    elif f".{fmt}" not in DISPARITY_FORMATS:
        fail(PROG, f"--format must be pfm, png or npy, got {fmt!r}", 2)

    model_path, source = _resolve_model(model)
    import warnings

    from icvp_infer import ModelError, ProviderUnavailableError, StereoMatcher

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            matcher = StereoMatcher(model_path, providers=provider or None, strict_providers=strict_providers,
                                    threads=threads, precision=precision.value)
        except (ModelError, ProviderUnavailableError, ValueError) as exc:
            fail(PROG, one_line(exc))
    for w in caught:
        typer.echo(f"{PROG}: warning: {w.message}", err=True)
    if verbose:
        info = matcher.info
        typer.echo(f"model {model_path} ({source}): variant {info.variant}, max disparity {info.max_disp}, "
                   f"{info.precision}{'' if info.trained else ', UNTRAINED'}, {info.regression}; "
                   f"running on {matcher.describe()}",
                   err=True)
    vmin, vmax = crange or (0.0, float(matcher.max_disp))
    options = dict(scale=scale, size=target_size, lr_check=lr_check)

    def process(left_path: Path, right_path: Path, out: Path, mask_out: Path | None, color_out: Path | None):
        from icvp_infer.io import write_color, write_disparity, write_mask

        start = time.perf_counter()
        pred = matcher.predict_files(left_path, right_path, **options)
        seconds = time.perf_counter() - start
        write_disparity(out, pred.disparity)
        if mask_out is not None:
            write_mask(mask_out, pred.valid)
        if color_out is not None:
            write_color(color_out, pred.disparity, vmin, vmax)
        return seconds

    errors = (OSError, ValueError)  # ImageError and InputError are ValueErrors
    if not batch:
        try:
            seconds = process(Path(left), Path(right), output, mask, color)
        except errors as exc:
            fail(PROG, one_line(exc))
        if verbose:
            typer.echo(f"{left}: {seconds:.3f} s -> {output}", err=True)
        return

    pairs, problems = find_pairs(left, right)
    if not pairs:
        fail(PROG, f"no image pairs found for {left} and {right}")
    for folder in (output, mask, color):
        if folder is not None:
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                fail(PROG, f"cannot create folder {folder}: {exc.strerror}")
    failures = list(problems)
    times = []
    with typer.progressbar(pairs, label="matching", file=sys.stderr) as bar:
        for pair in bar:
            try:
                times.append(process(pair.left, pair.right, output / f"{pair.name}.{fmt}",
                                     mask / f"{pair.name}.png" if mask else None,
                                     color / f"{pair.name}.png" if color else None))
            except errors as exc:
                failures.append(f"{pair.left}: {one_line(exc)}")
    for f in failures:
        typer.echo(f"{PROG}: failed: {f}", err=True)
    mean = f", {sum(times) / len(times):.3f} s/pair" if times else ""
    typer.echo(f"{len(times)} of {len(times) + len(failures)} pairs written to {output}{mean}", err=True)
    if failures:
        raise typer.Exit(1)


def entry() -> None:
    run_app(app, PROG)


if __name__ == "__main__":
    entry()
