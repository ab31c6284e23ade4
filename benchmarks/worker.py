"""One benchmark row, measured in a fresh process (``python -m icvp_infer.benchmarks.worker``).

Prints one JSON object on stdout. Peak memory on CPU is the peak RSS of this process above
its level just before the model is loaded (imports excluded); on GPU it is torch's peak
allocated/reserved memory, or the device memory in use (NVML) for ONNX Runtime.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from icvp_infer.backends import OpenVinoEngine, OrtEngine


@dataclass(frozen=True)
class BenchBackend:
    """How a row runs. ``engine`` rows run ``StereoMatcher``'s own engines on the exported graph
    (``providers`` None: whatever ``StereoMatcher`` picks with no provider named); ``torch`` rows
    run the eager model, ``authors`` with the authors' regression code path."""

    kind: str  # "torch" | "engine"
    description: str
    device: str = "cpu"
    authors: bool = False
    providers: tuple[str, ...] | None = None
    precision: str = "auto"

    @property
    def gpu(self) -> bool:
        return self.device == "cuda" or any(p in ("cuda", "tensorrt") for p in self.providers or ())


#: The one registry of icvp-bench backends.
BACKENDS: dict[str, BenchBackend] = {
    "torch-authors": BenchBackend("torch", "the authors' eager code path (5-D trilinear resize + softmax)",
                                  authors=True),
    "torch-authors-cuda": BenchBackend("torch", "the authors' eager code path on CUDA", device="cuda", authors=True),
    "torch-cpu": BenchBackend("torch", "this package's eager model on CPU"),
    "torch-cuda": BenchBackend("torch", "this package's eager model on CUDA", device="cuda"),
    "default": BenchBackend("engine", "StereoMatcher with no provider named (what icvp-infer runs)"),
    "openvino-f32": BenchBackend("engine", "OpenVINO CPU, f32", providers=("openvino",), precision="f32"),
    "openvino-bf16": BenchBackend("engine", "OpenVINO CPU, bf16", providers=("openvino",), precision="bf16"),
    "openvino-int8": BenchBackend("engine", "OpenVINO CPU, f32 with the 3D network's top level in int8 (graphs "
                                  "calibrated for it)", providers=("openvino",), precision="int8"),
    "ort-cpu": BenchBackend("engine", "ONNX Runtime CPU", providers=("cpu",)),
    "ort-cuda": BenchBackend("engine", "ONNX Runtime CUDA", providers=("cuda",)),
    "ort-tensorrt": BenchBackend("engine", "ONNX Runtime TensorRT", providers=("tensorrt",)),
}


def _status_mb(field: str) -> float | None:
    try:
        with open("/proc/self/status") as lines:
            for line in lines:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return None


class RssPeak:
    """Peak resident memory above the level at construction. On Linux the kernel's
    high-water mark is reset first (``/proc/self/clear_refs`` = 5), so earlier peaks (such as
    imports) do not hide what the model uses; elsewhere ``ru_maxrss`` is the fallback."""

    def __init__(self) -> None:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self.exact = True
        except OSError:
            self.exact = False
        self.base = _status_mb("VmRSS") if self.exact else self._maxrss()

    @staticmethod
    def _maxrss() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB

    def above_base(self) -> float:
        peak = _status_mb("VmHWM") if self.exact else self._maxrss()
        return max(0.0, (peak or 0.0) - (self.base or 0.0))


def nvml_used_mb() -> float | None:
    try:
        import pynvml

        pynvml.nvmlInit()
        handle = pynvml.nvmlDeviceGetHandleByIndex(0)
        return pynvml.nvmlDeviceGetMemoryInfo(handle).used / 2**20
    except Exception:
        return None


def _timed(run, warmup: int, runs: int, sync=lambda: None) -> list[float]:
    times = []
    for i in range(warmup + runs):
        sync()
        t0 = time.perf_counter()
        run()
        sync()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return times


def run_torch(args: argparse.Namespace, backend: BenchBackend, h: int, w: int) -> dict:
    import torch

    from icvp_infer.export import ICVP, GraphOptions, ICVPConfig, load_checkpoint

    cuda = backend.device == "cuda"
    device = torch.device(backend.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    options = GraphOptions(authors_regression=backend.authors)
    rss = RssPeak()
    start = time.perf_counter()
    if args.checkpoint:
        model = load_checkpoint(args.checkpoint, max_disp=args.max_disp, options=options)
    else:
        model = ICVP(ICVPConfig(**json.loads(args.config)), args.max_disp, options).eval()
    model = model.to(device)
    dtype = torch.float16 if args.fp16 else torch.float32
    if args.fp16:
        model = model.half()
    left = (torch.rand(1, 3, h, w) * 255).to(device, dtype)
    right = (torch.rand(1, 3, h, w) * 255).to(device, dtype)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    with torch.inference_mode():
        model(left, right)
        sync()
        first = time.perf_counter() - start
        times = _timed(lambda: model(left, right), max(args.warmup - 1, 0), args.runs, sync)
    out = {"times": times, "first_s": first}
    if cuda:
        out["memory_mb"] = torch.cuda.max_memory_allocated() / 2**20
        out["memory_reserved_mb"] = torch.cuda.max_memory_reserved() / 2**20
        out["memory_kind"] = "torch peak allocated (GPU)"
    else:
        out["memory_mb"] = rss.above_base()
        out["memory_kind"] = "peak RSS above baseline (CPU)"
    return out


def run_engine(args: argparse.Namespace, backend: BenchBackend, h: int, w: int) -> dict:
    from icvp_infer.backends import open_engine, resolve_backend
    from icvp_infer.metadata import DISPARITY

    rss, base_gpu = RssPeak(), nvml_used_mb() if backend.gpu else None
    rng = np.random.default_rng(0)
    left = (rng.random((1, 3, h, w)) * 255).astype(np.float32)
    right = (rng.random((1, 3, h, w)) * 255).astype(np.float32)
    start = time.perf_counter()
    choice = resolve_backend(backend.providers, strict=True)
    # The disparity alone, as StereoMatcher runs by default (OpenVINO then leaves a confidence output out).
    engine = open_engine(args.onnx, choice, backend.precision, args.threads or None, outputs=(DISPARITY,))
    if backend.providers and backend.gpu and engine.providers[0] not in ("CUDAExecutionProvider",
                                                                         "TensorrtExecutionProvider"):
        raise RuntimeError(f"{backend.providers[0]} could not be initialised")
    engine.run(left, right)  # returns host memory: the device is synchronised
    first = time.perf_counter() - start
    gpu_peak = 0.0

    def run() -> None:
        nonlocal gpu_peak
        engine.run(left, right)
        if backend.gpu:
            gpu_peak = max(gpu_peak, nvml_used_mb() or 0.0)

    times = _timed(run, max(args.warmup - 1, 0), args.runs)
    out = {"times": times, "first_s": first, "ran_on": f"{engine.engine} ({', '.join(engine.providers)}), "
                                                         f"{engine.precision}", "precision": engine.precision}
    if choice.on_cpu:
        out["rule_mb"] = rule_mb(engine, h, w)
    if backend.gpu and base_gpu is not None:
        out["memory_mb"] = gpu_peak - base_gpu
        out["memory_kind"] = "device memory used above baseline (NVML, sampled after runs)"
    else:
        out["memory_mb"] = rss.above_base()
        out["memory_kind"] = "peak RSS above baseline (CPU)"
    return out


def rule_mb(engine: OrtEngine | OpenVinoEngine, h: int, w: int) -> float | None:
    """The peak the runtime's memory check estimates for ``engine``'s graph at padded (h, w), MB
    (the disparity alone, as measured here); None for a graph the rules do not cover."""
    from icvp_infer.memory import rule_for
    from icvp_infer.metadata import ModelInfo

    try:
        info = ModelInfo.from_props(engine.props)
    except ValueError:  # no metadata: not a graph the runtime would run
        return None
    rule = rule_for(info.variant, engine.engine, engine.precision)
    return None if rule is None else rule.estimate_mb(h, w, info.max_disp)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--backend", required=True, choices=list(BACKENDS))
    p.add_argument("--height", type=int, required=True)
    p.add_argument("--width", type=int, required=True)
    p.add_argument("--pad-multiple", type=int, required=True)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1, help="untimed runs, the first (timed as first_s) included")
    p.add_argument("--max-disp", type=int, default=192)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--fp16", action="store_true")
    p.add_argument("--config", help="ICVPConfig as JSON (torch backends)")
    p.add_argument("--checkpoint", help=".pt file (torch backends)")
    p.add_argument("--onnx", help=".onnx file (engine backends)")
    args = p.parse_args()
    from icvp_infer.errors import one_line
    from icvp_infer.runtime import Padding

    h, w = Padding(args.height, args.width, args.pad_multiple).padded
    backend = BACKENDS[args.backend]
    try:
        out = (run_torch if backend.kind == "torch" else run_engine)(args, backend, h, w)
        out["padded_size"] = f"{h}x{w}"
    except Exception as exc:  # reported as a failed row by the parent
        out = {"error": f"{type(exc).__name__}: {one_line(exc)}"}
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
