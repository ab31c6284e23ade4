"""icvp-bench: runtime and memory per (model, backend, input size), as in the paper's Tables 1-2.

Every row runs in its own fresh process (``benchmarks/worker.py``) so memory does not leak
between rows. Times are seconds per stereo pair (median, p90, min over ``--runs`` after
``--warmup``), with the device synchronised before the clock is read.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from icvp_infer.cli.common import fail, make_app, run_app
from icvp_infer.io import sha256_file

PROG = "icvp-bench"
BACKENDS = ("torch-cpu", "torch-cuda", "ort-cpu", "ort-cuda", "ort-tensorrt")
PRESETS = ("paper", "general", "tiny")
PAPER_SIZES = ("512x960", "540x960")
#: Table 1 of the paper: (2D propagation, group-wise correlation, atrous blocks).
ABLATIONS = ((False, False, False), (True, False, False), (True, False, True), (True, True, False), (True, True, True))

app = make_app(__doc__)


@dataclass
class Model:
    """What a row benchmarks: a preset (possibly with ablation switches), a .pt or an .onnx."""

    label: str
    config: dict | None = None  # ICVPConfig fields, for presets
    checkpoint: Path | None = None
    onnx: Path | None = None


@dataclass
class Row:
    model: str
    backend: str
    resolution: str
    status: str = "ok"  # ok | skipped | failed
    reason: str = ""
    padded_size: str = ""
    median_s: float | None = None
    p90_s: float | None = None
    min_s: float | None = None
    runs: int = 0
    memory_mb: float | None = None
    memory_reserved_mb: float | None = None
    memory_kind: str = ""
    precision: str = "fp32"
    model_sha256: str = ""
    accuracy: dict = field(default_factory=dict)


def backend_status(backend: str) -> str | None:
    """None if usable here, else the reason it is skipped."""
    if backend.startswith("torch"):
        try:
            import torch
        except ImportError:
            return "torch not installed (pip install 'icvp-infer[export]')"
        if backend == "torch-cuda" and not torch.cuda.is_available():
            return "torch reports no CUDA device"
        return None
    import onnxruntime as ort

    needed = {"ort-cpu": "CPUExecutionProvider", "ort-cuda": "CUDAExecutionProvider",
              "ort-tensorrt": "TensorrtExecutionProvider"}[backend]
    if needed not in ort.get_available_providers():
        return f"onnxruntime has no {needed} (available: {', '.join(ort.get_available_providers())})"
    return None


def environment(threads: int | None) -> dict:
    env = {"python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
           "threads": threads or "default"}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                env["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        env["cpu"] = platform.processor()
    import onnxruntime

    env["numpy"], env["onnxruntime"] = np.__version__, onnxruntime.__version__
    env["onnxruntime_providers"] = onnxruntime.get_available_providers()
    try:
        import torch

        env["torch"] = torch.__version__
        if torch.cuda.is_available():
            env["gpu"] = torch.cuda.get_device_name(0)
    except ImportError:
        env["torch"] = "not installed"
    try:
        smi = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=10)
        if smi.returncode == 0:
            env["nvidia_smi"] = smi.stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return env


def parse_models(variants: list[str], ablation: bool) -> list[Model]:
    from icvp_infer.export.config import get_preset

    models = []
    for v in variants:
        if v in PRESETS:
            cfg = get_preset(v)
            if not ablation:
                models.append(Model(v, cfg.to_dict()))
                continue
            for two_d, gwc, atrous in ABLATIONS:
                label = f"{v} 2D={'y' if two_d else 'n'} GWC={'y' if gwc else 'n'} atrous={'y' if atrous else 'n'}"
                c = cfg.replace(use_2d_propagation=two_d, use_groupwise_correlation=gwc, use_atrous=atrous)
                models.append(Model(label, c.to_dict()))
        elif v.endswith(".pt"):
            models.append(Model(Path(v).name, checkpoint=Path(v)))
        elif v.endswith(".onnx"):
            models.append(Model(Path(v).name, onnx=Path(v)))
        else:
            raise typer.BadParameter(f"--variant must be paper, general, tiny, PATH.pt or PATH.onnx, got {v!r}")
    return models


def export_for_ort(model: Model, max_disp: int, fp16: bool, cache: Path) -> Path:
    """The .onnx an ort row runs: given, or exported once from the preset / checkpoint."""
    if model.onnx is not None:
        return model.onnx
    from icvp_infer.export import ICVP, ICVPConfig, export_onnx, load_checkpoint

    key = hashlib.sha1(f"{model.label}{model.config}{model.checkpoint}{max_disp}{fp16}".encode()).hexdigest()[:12]
    path = cache / f"{key}.onnx"
    if not path.exists():
        if model.checkpoint is not None:
            net = load_checkpoint(model.checkpoint, max_disp=max_disp)
        else:
            net = ICVP(ICVPConfig(**model.config), max_disp).eval()
        export_onnx(net, path, fp16=fp16, verify=False, trained=model.checkpoint is not None)
    return path


def measure(model: Model, backend: str, resolution: str, args: dict, cache: Path) -> Row:
    row = Row(model.label, backend, resolution, precision="fp16" if args["fp16"] else "fp32")
    reason = backend_status(backend)
    if reason is None and backend.startswith("torch") and model.config is None and model.checkpoint is None:
        reason = "torch backends need a preset or a .pt checkpoint"
    if reason:
        row.status, row.reason = "skipped", reason
        return row
    h, w = (int(x) for x in resolution.lower().split("x"))
    cmd = [sys.executable, "-m", "icvp_infer.benchmarks.worker", "--backend", backend, "--height", str(h),
           "--width", str(w), "--runs", str(args["runs"]), "--warmup", str(args["warmup"]),
           "--max-disp", str(args["max_disp"]), "--threads", str(args["threads"] or 0)]
    if args["fp16"]:
        cmd.append("--fp16")
    try:
        if backend.startswith("torch"):
            if model.checkpoint is not None:
                cmd += ["--checkpoint", str(model.checkpoint)]
                row.model_sha256 = sha256_file(model.checkpoint)
            else:
                cmd += ["--config", json.dumps(model.config)]
                row.model_sha256 = "random-init"
        else:
            onnx_path = export_for_ort(model, args["max_disp"], args["fp16"], cache)
            cmd += ["--onnx", str(onnx_path)]
            row.model_sha256 = sha256_file(onnx_path)
    except Exception as exc:
        first = str(exc).splitlines()[0] if str(exc) else ""
        row.status, row.reason = "failed", f"export: {type(exc).__name__}: {first}"
        return row
    proc = subprocess.run(cmd, capture_output=True, text=True)
    try:
        out = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        row.status, row.reason = "failed", f"worker exited {proc.returncode}: {tail}"
        return row
    if "error" in out:
        row.status, row.reason = "failed", out["error"]
        return row
    times = np.asarray(out["times"])
    row.median_s, row.p90_s, row.min_s = float(np.median(times)), float(np.percentile(times, 90)), float(times.min())
    row.runs, row.padded_size = len(times), out["padded_size"]
    row.memory_mb, row.memory_kind = out["memory_mb"], out["memory_kind"]
    row.memory_reserved_mb = out.get("memory_reserved_mb")
    return row


def markdown(rows: list[Row]) -> str:
    """The paper's layout: one block per input size; model/backend | time (s) | memory (MB)."""
    lines = []
    for res in dict.fromkeys(r.resolution for r in rows):
        padded = next((r.padded_size for r in rows if r.resolution == res and r.padded_size), "-")
        lines += [f"\n**Input {res}** (padded to {padded})\n",
                  "| model | backend | time median (s) | p90 (s) | min (s) | memory (MB) | EPE | bad-2 (%) |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in (r for r in rows if r.resolution == res):
            acc_epe = f"{r.accuracy['epe']:.3f}" if "epe" in r.accuracy else "-"
            acc_bad = f"{r.accuracy['bad_2']:.2f}" if "bad_2" in r.accuracy else "-"
            if r.status != "ok":
                lines.append(f"| {r.model} | {r.backend} | {r.status}: {r.reason} | | | | {acc_epe} | {acc_bad} |")
                continue
            mem = f"{r.memory_mb:.0f}" + (f" ({r.memory_reserved_mb:.0f} reserved)" if r.memory_reserved_mb else "")
            lines.append(f"| {r.model} | {r.backend}{' fp16' if r.precision == 'fp16' else ''} | {r.median_s:.3f} | "
                         f"{r.p90_s:.3f} | {r.min_s:.3f} | {mem} | {acc_epe} | {acc_bad} |")
    return "\n".join(lines).strip() + "\n"


def plot(rows: list[Row], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        if r.status == "ok":
            ax.scatter(r.memory_mb, r.median_s)
            ax.annotate(f"{r.model} {r.backend} {r.resolution}", (r.memory_mb, r.median_s), fontsize=6)
    ax.set_xlabel("peak memory (MB)")
    ax.set_ylabel("time per pair (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=150)


@app.command()
def main(
    variant: Annotated[list[str] | None, typer.Option(help="paper, general, tiny, PATH.pt or PATH.onnx; repeatable.")]
    = None,
    backend: Annotated[list[str] | None, typer.Option(help=f"{', '.join(BACKENDS)}; repeatable.")] = None,
    resolution: Annotated[list[str] | None, typer.Option(help="HxW input size; repeatable. Default: the paper's "
                                                               "512x960 and 540x960.")] = None,
    runs: Annotated[int, typer.Option(min=1, help="Timed runs per row.")] = 5,
    warmup: Annotated[int, typer.Option(min=0, help="Untimed runs first.")] = 1,
    max_disp: Annotated[int, typer.Option(help="Max disparity (multiple of 48).")] = 192,
    threads: Annotated[int | None, typer.Option(min=1, help="CPU threads (default: all cores).")] = None,
    fp16: Annotated[bool, typer.Option("--fp16", help="Half precision (GPU backends).")] = False,
    ablation: Annotated[bool, typer.Option("--ablation", help="Table 1 rows: 2D / GWC / atrous on and off.")] = False,
    gt: Annotated[Path | None, typer.Option(help="Dataset folder (plain 'folder' layout) for EPE / bad-2.")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write rows and environment as JSON.")] = None,
    csv_path: Annotated[Path | None, typer.Option("--csv", help="Write rows as CSV.")] = None,
    plot_path: Annotated[Path | None, typer.Option("--plot", help="Runtime vs memory plot (needs matplotlib).")]
    = None,
) -> None:
    """Measure seconds per pair and peak memory; prints a Markdown table."""
    backends = backend or ["ort-cpu", "torch-cpu"]
    for b in backends:
        if b not in BACKENDS:
            fail(PROG, f"unknown backend {b!r}; choose from {', '.join(BACKENDS)}", 2)
    sizes = resolution or list(PAPER_SIZES)
    for s in sizes:
        if not re.fullmatch(r"\d+[xX]\d+", s):
            fail(PROG, f"--resolution must be HxW, got {s!r}", 2)
    if max_disp <= 0 or max_disp % 48:
        fail(PROG, f"--max-disp must be a positive multiple of 48, got {max_disp}", 2)
    try:
        models = parse_models(variant or ["tiny"], ablation)
    except typer.BadParameter as exc:
        fail(PROG, str(exc), 2)
    for m in models:
        for p in (m.checkpoint, m.onnx):
            if p is not None and not p.is_file():
                fail(PROG, f"model file not found: {p}")
    args = dict(runs=runs, warmup=warmup, max_disp=max_disp, threads=threads, fp16=fp16)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="icvp-bench-") as tmp:
        for size in sizes:
            for m in models:
                for b in backends:
                    row = measure(m, b, size, args, Path(tmp))
                    if gt is not None and row.status == "ok" and b.startswith("ort"):
                        row.accuracy = accuracy(export_for_ort(m, max_disp, fp16, Path(tmp)), gt, b)
                    typer.echo(f"{row.model} | {b} | {size}: "
                               + (f"{row.median_s:.3f} s, {row.memory_mb:.0f} MB" if row.status == "ok"
                                  else f"{row.status} ({row.reason})"), err=True)
                    rows.append(row)
    table = markdown(rows)
    typer.echo(table)
    env = environment(threads)
    if json_path:
        json_path.write_text(json.dumps({"environment": env, "settings": args, "rows": [asdict(r) for r in rows]},
                                        indent=2))
    if csv_path:
        with open(csv_path, "w", newline="") as f:
            fields = [k for k in asdict(rows[0]) if k != "accuracy"] + ["epe", "bad_2"]
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            for r in rows:
                d = asdict(r)
                acc = d.pop("accuracy")
                writer.writerow({**d, "epe": acc.get("epe", ""), "bad_2": acc.get("bad_2", "")})
    if plot_path:
        try:
            plot(rows, plot_path)
        except ImportError:
            fail(PROG, "--plot needs matplotlib (pip install 'icvp-infer[plot]')")


def accuracy(onnx_path: Path, root: Path, backend: str) -> dict:
    """EPE and bad-2 over a plain-folder dataset (see icvp-eval); '-' in the table otherwise."""
    from icvp_infer.evaluation import evaluate_model

    provider = {"ort-cpu": "cpu", "ort-cuda": "cuda", "ort-tensorrt": "tensorrt"}[backend]
    summary = evaluate_model(onnx_path, "folder", root, providers=[provider])
    return {"epe": summary["mean"]["epe"], "bad_2": summary["mean"]["bad_2"]}


def entry() -> None:
    run_app(app, PROG)


if __name__ == "__main__":
    entry()
