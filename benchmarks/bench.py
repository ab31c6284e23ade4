"""Runtime and memory per (model, backend, input size), as in the paper's Tables 1-2.

Every row runs in its own fresh process (``benchmarks/worker.py``) so memory does not leak
between rows. Times are seconds per stereo pair: the first run (model load, compilation for
OpenVINO, first inference) apart, then median, p90 and min over the timed runs after the
warm-up, with the device synchronised before the clock is read. ``cli/bench.py`` is the CLI.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import platform
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from icvp_infer.backends import OPENVINO_CACHE_ENV
from icvp_infer.batch import parse_size
from icvp_infer.config import PAD_MULTIPLE, PRESETS, get_preset
from icvp_infer.errors import one_line
from icvp_infer.io import sha256_file
from icvp_infer.limits import cpu_family_model, cpu_model_and_flags
from icvp_infer.synthetic import textured_pair

from .worker import BACKENDS

PAPER_SIZES = ("512x960", "540x960")
#: Table 1 of the paper: (2D propagation, group-wise correlation, atrous blocks).
ABLATIONS = ((False, False, False), (True, False, False), (True, False, True), (True, True, False), (True, True, True))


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
    first_s: float | None = None
    median_s: float | None = None
    p90_s: float | None = None
    min_s: float | None = None
    runs: int = 0
    memory_mb: float | None = None
    rule_mb: float | None = None  # the runtime's memory rule for this graph on this CPU (engine rows on a CPU)
    memory_reserved_mb: float | None = None
    memory_kind: str = ""
    precision: str = "fp32"
    ran_on: str = ""
    model_sha256: str = ""
    accuracy: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Settings:
    runs: int = 5
    warmup: int = 1
    max_disp: int = 192
    threads: int | None = None
    fp16: bool = False


def backend_status(name: str) -> str | None:
    """None if the backend is usable here, else the reason it is skipped."""
    backend = BACKENDS[name]
    if backend.kind == "torch":
        try:
            import torch
        except ImportError:
            return "torch not installed (pip install 'icvp-infer[export]')"
        if backend.device == "cuda" and not torch.cuda.is_available():
            return "torch reports no CUDA device"
        return None
    from icvp_infer.backends import ProviderUnavailableError, cpu_has_native_bf16, resolve_backend

    try:
        choice = resolve_backend(backend.providers, strict=True)
    except ProviderUnavailableError as exc:
        return one_line(exc)
    if choice.engine == "openvino" and backend.precision == "bf16" and not cpu_has_native_bf16():
        return "this CPU has no native bf16 (OpenVINO would emulate it)"
    return None


def environment(threads: int | None) -> dict:
    env = {"python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
           "threads": threads or "default"}
    model, flags = cpu_model_and_flags()
    if model:
        env["cpu"] = model
        if family_model := cpu_family_model():
            env["cpu_family_model"] = family_model
        env["cpu_flags"] = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile") if f in flags]
    else:
        env["cpu"] = platform.processor()
    import onnxruntime

    env["numpy"], env["onnxruntime"] = np.__version__, onnxruntime.__version__
    env["onnxruntime_providers"] = onnxruntime.get_available_providers()
    try:
        import openvino

        env["openvino"] = openvino.__version__
        from icvp_infer.backends import cpu_has_native_bf16

        env["openvino_native_bf16"] = cpu_has_native_bf16()
    except ImportError:
        env["openvino"] = "not installed"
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
    """Presets by name (with ``ablation``: the Table 1 switches), PATH.pt or PATH.onnx;
    ValueError for anything else."""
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
            raise ValueError(f"--variant must be {', '.join(PRESETS)}, PATH.pt or PATH.onnx, got {v!r}")
    return models


def export_for_engine(model: Model, max_disp: int, fp16: bool, cache: Path, int8: bool = False) -> Path:
    """The .onnx an engine row runs: given, or exported once from the preset / checkpoint;
    ``int8``: calibrated for precision int8, on synthetic pairs (a row measures time and memory,
    which the scales do not change)."""
    if model.onnx is not None:
        return model.onnx
    from icvp_infer.export import ICVP, ICVPConfig, export_onnx, load_checkpoint

    key = hashlib.sha1(f"{model.label}{model.config}{model.checkpoint}{max_disp}{fp16}{int8}".encode()).hexdigest()[:12]
    path = cache / f"{key}.onnx"
    if not path.exists():
        if model.checkpoint is not None:
            net = load_checkpoint(model.checkpoint, max_disp=max_disp)
        else:
            net = ICVP(ICVPConfig(**model.config), max_disp).eval()
        calibration = None
        if int8:
            rng = np.random.default_rng(0)
            calibration = [textured_pair(rng, 192, 384) for _ in range(2)]
        export_onnx(net, path, fp16=fp16, verify=False, trained=model.checkpoint is not None,
                    int8_calibration=calibration, int8_source="2 synthetic pairs (icvp-bench)")
    return path


def memory_floor_problem(backend: str, height: int, width: int, max_disp: int) -> str | None:
    """Why a CPU row cannot fit the memory this process may use, or None: the smallest preset's
    measured peak on the row's engine (ONNX Runtime's for the eager torch rows, which peak
    higher) already exceeds it. A floor (under every measured peak), so no row that might fit is
    skipped; GPU rows: None."""
    from icvp_infer.backends import openvino_precision, resolve_backend
    from icvp_infer.limits import available_mb
    from icvp_infer.memory import rule_for
    from icvp_infer.runtime import Padding

    spec = BACKENDS[backend]
    choice = None if spec.kind == "torch" else resolve_backend(spec.providers)
    if spec.gpu or (choice is not None and not choice.on_cpu):  # "default" is CUDA where ONNX Runtime has it
        return None
    engine = "onnxruntime" if choice is None else choice.engine
    precision = openvino_precision(spec.precision) if engine == "openvino" else "fp32"
    rule, budget = rule_for(None, engine, precision, bound="lower"), available_mb()
    if rule is None or budget is None:
        return None
    need = rule.estimate_mb(*Padding(height, width, PAD_MULTIPLE).padded, max_disp)
    return f"needs at least {need:.0f} MB; {budget:.0f} MB available" if need > budget else None


def measure(model: Model, backend: str, resolution: str, settings: Settings, cache: Path) -> Row:
    """One row, measured by the worker in a fresh process."""
    row = Row(model.label, backend, resolution, precision="fp16" if settings.fp16 else "fp32")
    reason = backend_status(backend)
    kind = BACKENDS[backend].kind
    if reason is None and kind == "torch" and model.config is None and model.checkpoint is None:
        reason = "torch backends need a preset or a .pt checkpoint"
    if reason:
        row.status, row.reason = "skipped", reason
        return row
    h, w = parse_size(resolution, "--resolution")
    reason = memory_floor_problem(backend, h, w, settings.max_disp)
    if reason:
        row.status, row.reason = "skipped", reason
        return row
    cmd = [sys.executable, "-m", "icvp_infer.benchmarks.worker", "--backend", backend, "--height", str(h),
           "--width", str(w), "--pad-multiple", str(PAD_MULTIPLE), "--runs", str(settings.runs),
           "--warmup", str(settings.warmup), "--max-disp", str(settings.max_disp),
           "--threads", str(settings.threads or 0)]
    if settings.fp16:
        cmd.append("--fp16")
    try:
        if kind == "torch":
            if model.checkpoint is not None:
                cmd += ["--checkpoint", str(model.checkpoint)]
                row.model_sha256 = sha256_file(model.checkpoint)
            else:
                cmd += ["--config", json.dumps(model.config)]
                row.model_sha256 = "random-init"
        else:
            onnx_path = export_for_engine(model, settings.max_disp, settings.fp16, cache,
                                          int8=BACKENDS[backend].precision == "int8")
            cmd += ["--onnx", str(onnx_path)]
            row.model_sha256 = sha256_file(onnx_path)
    except Exception as exc:
        row.status, row.reason = "failed", f"export: {type(exc).__name__}: {one_line(exc)}"
        return row
    # A cold start: the first run compiles, whatever OpenVINO's model cache holds from earlier runs.
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, OPENVINO_CACHE_ENV: "off"})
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
    row.first_s = out["first_s"]
    row.runs, row.padded_size = len(times), out["padded_size"]
    row.memory_mb, row.memory_kind, row.rule_mb = out["memory_mb"], out["memory_kind"], out.get("rule_mb")
    row.memory_reserved_mb = out.get("memory_reserved_mb")
    row.ran_on = out.get("ran_on", BACKENDS[backend].description)
    row.precision = out.get("precision", row.precision)
    return row


def markdown(rows: list[Row]) -> str:
    """The paper's layout: one block per input size; model/backend | times (s) | memory (MB)."""
    lines = []
    for res in dict.fromkeys(r.resolution for r in rows):
        padded = next((r.padded_size for r in rows if r.resolution == res and r.padded_size), "-")
        lines += [f"\n**Input {res}** (padded to {padded})\n",
                  "| model | backend | first run (s) | median (s) | p90 (s) | min (s) | memory (MB) | EPE "
                  "| bad-2 (%) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in (r for r in rows if r.resolution == res):
            acc_epe = f"{r.accuracy['epe']:.3f}" if "epe" in r.accuracy else "-"
            acc_bad = f"{r.accuracy['bad_2']:.2f}" if "bad_2" in r.accuracy else "-"
            if r.status != "ok":
                lines.append(f"| {r.model} | {r.backend} | {r.status}: {r.reason} | | | | | {acc_epe} | {acc_bad} |")
                continue
            mem = f"{r.memory_mb:.0f}" + (f" ({r.memory_reserved_mb:.0f} reserved)" if r.memory_reserved_mb else "")
            first = f"{r.first_s:.2f}" if r.first_s is not None else "-"
            lines.append(f"| {r.model} | {r.backend}{' fp16' if r.precision == 'fp16' else ''} | {first} | "
                         f"{r.median_s:.3f} | {r.p90_s:.3f} | {r.min_s:.3f} | {mem} | {acc_epe} | {acc_bad} |")
    return "\n".join(lines).strip() + "\n"


#: A peak this far above its rule is noted: the rules meet some of their measured points exactly,
#: and a peak measured again differs by a few MB.
RULE_TOLERANCE = 0.01


def above_rule_note(rows: list[Row]) -> str:
    """A note naming each row whose measured peak is above the runtime's memory rule on this CPU
    by more than ``RULE_TOLERANCE`` (the check would let such a pair through with too little
    memory); empty if none is."""
    over = [f"note: {r.model} | {r.backend} | {r.resolution}: {r.memory_mb:.0f} MB, above the memory rule's "
            f"{r.rule_mb:.0f} MB on this CPU" for r in rows
            if r.status == "ok" and r.rule_mb is not None and r.memory_mb > r.rule_mb * (1 + RULE_TOLERANCE)]
    if not over:
        return ""
    return "\n".join(over + ["The memory check would let such a pair through with too little memory: python -m "
                              "icvp_infer.benchmarks.memory_rule --merge measures this CPU's peaks into the rules "
                              "(benchmarks/README.md, \"Peak-memory rule\")."])


def write_json(path: Path, rows: list[Row], settings: Settings) -> None:
    path.write_text(json.dumps({"environment": environment(settings.threads), "settings": asdict(settings),
                                "rows": [asdict(r) for r in rows]}, indent=2))


def write_csv(path: Path, rows: list[Row]) -> None:
    with open(path, "w", newline="") as f:
        fields = [k for k in asdict(rows[0]) if k != "accuracy"] + ["epe", "bad_2"]
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for r in rows:
            d = asdict(r)
            acc = d.pop("accuracy")
            writer.writerow({**d, "epe": acc.get("epe", ""), "bad_2": acc.get("bad_2", "")})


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


def accuracy(onnx_path: Path, root: Path, backend: str) -> dict:
    """EPE and bad-2 over a plain-folder dataset (see icvp-eval) on an engine backend."""
    from icvp_infer.evaluation import evaluate_model

    spec = BACKENDS[backend]
    summary = evaluate_model(onnx_path, "folder", root, providers=spec.providers, precision=spec.precision)
    return {"epe": summary.mean["epe"], "bad_2": summary.mean["bad_2"]}
