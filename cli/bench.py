"""icvp-bench: seconds per pair and peak memory per (model, backend, input size), each row in a
fresh process (icvp_infer.benchmarks.bench); prints a Markdown table like the paper's Tables 1-2.
About 125 lines for its 14 option declarations with help text and its checks before measuring."""

from __future__ import annotations

import importlib.util
import tempfile
from pathlib import Path
from typing import Annotated

import typer

from icvp_infer.batch import check_result_file, make_folder_of, parse_size
from icvp_infer.benchmarks.bench import (
    PAPER_SIZES,
    Settings,
    above_rule_note,
    accuracy,
    export_for_engine,
    markdown,
    measure,
    parse_models,
    plot,
    write_csv,
    write_json,
)
from icvp_infer.benchmarks.worker import BACKENDS
from icvp_infer.config import PRESETS, check_max_disp
from icvp_infer.datasets import iter_dataset
from icvp_infer.errors import ImageError, InputError, one_line
from icvp_infer.io import atomic_write

from .common import export_extra_hint, fail, make_app, run_app, version_option

PROG = "icvp-bench"
app = make_app(__doc__)


@app.command()
def main(
    variant: Annotated[list[str] | None, typer.Option(
        metavar="NAME", help=f"{', '.join(PRESETS)}, PATH.pt or PATH.onnx; repeatable.")] = None,
    backend: Annotated[list[str] | None, typer.Option(metavar="NAME", help=f"{', '.join(BACKENDS)}; repeatable.")]
    = None,
    resolution: Annotated[list[str] | None, typer.Option(
        metavar="HxW", help="Input size; repeatable. Default: the paper's 512x960 and 540x960.")] = None,
    runs: Annotated[int, typer.Option(min=1, help="Timed runs per row.")] = 5,
    warmup: Annotated[int, typer.Option(min=0, help="Untimed runs first (the first is reported apart).")] = 1,
    max_disp: Annotated[int, typer.Option(help="Max disparity (multiple of 48).")] = 192,
    threads: Annotated[int | None, typer.Option(min=1, help="CPU threads (default: all cores).")] = None,
    fp16: Annotated[bool, typer.Option("--fp16", help="Half precision (GPU backends).")] = False,
    ablation: Annotated[bool, typer.Option("--ablation", help="Table 1 rows: 2D / GWC / atrous on and off.")] = False,
    gt: Annotated[Path | None, typer.Option(help="Dataset folder (plain 'folder' layout) for EPE / bad-2.")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write rows and environment as JSON.")] = None,
    csv_path: Annotated[Path | None, typer.Option("--csv", help="Write rows as CSV.")] = None,
    plot_path: Annotated[Path | None, typer.Option("--plot", help="Runtime vs memory plot (needs matplotlib).")]
    = None,
    version: Annotated[bool, version_option(PROG)] = False,
) -> None:
    """Measure seconds per pair (first run apart) and peak memory; prints a Markdown table."""
    backends = backend or ["default", "torch-authors"]
    for b in backends:
        if b not in BACKENDS:
            fail(PROG, f"unknown backend {b!r}; choose from {', '.join(BACKENDS)}", 2)
    sizes = resolution or list(PAPER_SIZES)
    try:
        for s in sizes:
            parse_size(s, "--resolution")
        check_max_disp(max_disp)
        models = parse_models(variant or ["tiny"], ablation)
    except ValueError as exc:
        fail(PROG, str(exc), 2)
    needs_torch = [*dict.fromkeys(f"--variant {m.label.split()[0]}" for m in models if m.onnx is None),
                   *(f"--backend {b}" for b in backends if BACKENDS[b].kind == "torch")]
    hint = export_extra_hint(*needs_torch) if needs_torch else ""
    if hint:  # an exported PATH.onnx on the engine backends needs neither
        fail(PROG, f"{hint}, or measure an exported PATH.onnx on the engine backends")
    outputs = {name: path for name, path in (("--json", json_path), ("--csv", csv_path), ("--plot", plot_path))
               if path is not None}
    for path in outputs.values():
        same = [other for other, p in outputs.items() if p.resolve() == path.resolve()]
        if len(same) > 1:
            fail(PROG, f"{' and '.join(same)} name the same file {path}; give each its own", 2)
    for m in models:
        for p in (m.checkpoint, m.onnx):
            if p is not None and not p.is_file():
                fail(PROG, f"model file not found: {p}")
            if p is not None and any(p.resolve() == out.resolve() for out in outputs.values()):
                fail(PROG, f"output {p} is a model being measured: refusing to overwrite it", 2)
    if plot_path and importlib.util.find_spec("matplotlib") is None:
        fail(PROG, "--plot needs matplotlib (pip install 'icvp-infer[plot]')")
    try:  # outputs and ground truth first: a failure must not come after the whole benchmark
        for path in outputs.values():
            check_result_file(path)
        if gt is not None and gt.exists() and not gt.is_dir():
            fail(PROG, f"--gt must be a dataset folder, got the file {gt}")
        if gt is not None and not any(sample.gt_path for sample in iter_dataset("folder", gt)):
            fail(PROG, f"no pairs with ground truth found in {gt} (folder layout)")
    except (InputError, OSError) as exc:
        fail(PROG, one_line(exc))
    settings = Settings(runs=runs, warmup=warmup, max_disp=max_disp, threads=threads, fp16=fp16)
    rows = []
    with tempfile.TemporaryDirectory(prefix="icvp-bench-") as tmp:
        for size in sizes:
            for m in models:
                for b in backends:
                    row = measure(m, b, size, settings, Path(tmp))
                    if gt is not None and row.status == "ok" and BACKENDS[b].kind == "engine":
                        row.accuracy = accuracy(export_for_engine(m, max_disp, fp16, Path(tmp)), gt, b)
                    rule = f" (rule {row.rule_mb:.0f} MB)" if row.rule_mb is not None else ""
                    typer.echo(f"{row.model} | {b} | {size}: "
                               + (f"first {row.first_s:.2f} s, {row.median_s:.3f} s, {row.memory_mb:.0f} MB{rule}"
                                  if row.status == "ok" else f"{row.status} ({row.reason})"), err=True)
                    rows.append(row)
    typer.echo(markdown(rows))  # printed before anything is written
    if note := above_rule_note(rows):
        typer.echo(note, err=True)
    for path, write in ((json_path, lambda p: write_json(p, rows, settings)), (csv_path, lambda p: write_csv(p, rows)),
                        (plot_path, lambda p: plot(rows, p))):
        if path is not None:
            try:
                make_folder_of(path)
                atomic_write(path, write)
            except (OSError, ImageError, InputError) as exc:
                fail(PROG, f"{one_line(exc)} (the table is printed above)")
    failed = [r for r in rows if r.status == "failed"]
    if failed:  # skipped rows (a backend this machine lacks) are not failures
        fail(PROG, f"{len(failed)} of {len(rows)} rows failed (see the table)")


def entry() -> None:
    run_app(app, PROG)


if __name__ == "__main__":
    entry()
