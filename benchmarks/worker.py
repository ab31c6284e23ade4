"""One benchmark row, measured in a fresh process (``python -m icvp_infer.benchmarks.worker``).

Prints one JSON object on stdout. Peak memory on CPU is the peak RSS of this process above
its peak just before the model is loaded (imports excluded); on GPU it is torch's peak
allocated/reserved memory, or the device memory in use (NVML) for ONNX Runtime.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time

import numpy as np


def _status_mb(field: str) -> float | None:
    try:
        for line in open("/proc/self/status"):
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


def run_torch(args, h: int, w: int) -> dict:
    import torch

    from icvp_infer.export import ICVP, ICVPConfig, load_checkpoint

    cuda = args.backend == "torch-cuda"
    device = torch.device("cuda" if cuda else "cpu")
    if args.threads:
        torch.set_num_threads(args.threads)
    rss = RssPeak()
    if args.checkpoint:
        model = load_checkpoint(args.checkpoint, max_disp=args.max_disp)
    else:
        model = ICVP(ICVPConfig(**json.loads(args.config)), args.max_disp).eval()
    model = model.to(device)
    dtype = torch.float16 if args.fp16 else torch.float32
    if args.fp16:
        model = model.half()
    left = (torch.rand(1, 3, h, w) * 255).to(device, dtype)
    right = (torch.rand(1, 3, h, w) * 255).to(device, dtype)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    times = []
    with torch.inference_mode():
        for i in range(args.warmup + args.runs):
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            model(left, right)
            if cuda:
                torch.cuda.synchronize()
            if i >= args.warmup:
                times.append(time.perf_counter() - t0)
    out = {"times": times}
    if cuda:
        out["memory_mb"] = torch.cuda.max_memory_allocated() / 2**20
        out["memory_reserved_mb"] = torch.cuda.max_memory_reserved() / 2**20
        out["memory_kind"] = "torch peak allocated (GPU)"
    else:
        out["memory_mb"] = rss.above_base()
        out["memory_kind"] = "peak RSS above baseline (CPU)"
    return out


def run_ort(args, h: int, w: int) -> dict:
    import onnxruntime as ort

    provider = {"ort-cpu": "CPUExecutionProvider", "ort-cuda": "CUDAExecutionProvider",
                "ort-tensorrt": "TensorrtExecutionProvider"}[args.backend]
    gpu = provider != "CPUExecutionProvider"
    rss, base_gpu = RssPeak(), nvml_used_mb() if gpu else None
    from icvp_infer.runtime import session_options

    options = session_options(args.threads or None)
    providers = [provider] + (["CPUExecutionProvider"] if gpu else [])
    session = ort.InferenceSession(args.onnx, options, providers=providers)
    if session.get_providers()[0] != provider:
        raise RuntimeError(f"{provider} could not be initialised")
    rng = np.random.default_rng(0)
    feed = {"left": (rng.random((1, 3, h, w)) * 255).astype(np.float32),
            "right": (rng.random((1, 3, h, w)) * 255).astype(np.float32)}
    times, gpu_peak = [], 0.0
    for i in range(args.warmup + args.runs):
        t0 = time.perf_counter()
        session.run(["disparity"], feed)  # returns host memory: the device is synchronised
        if i >= args.warmup:
            times.append(time.perf_counter() - t0)
        if gpu:
            gpu_peak = max(gpu_peak, nvml_used_mb() or 0.0)
    out = {"times": times}
    if gpu and base_gpu is not None:
        out["memory_mb"] = gpu_peak - base_gpu
        out["memory_kind"] = "device memory used above baseline (NVML, sampled after runs)"
    else:
        out["memory_mb"] = rss.above_base()
        out["memory_kind"] = "peak RSS above baseline (CPU)"
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--backend", required=True)
    p.add_argument("--height", type=int, required=True)
    p.add_argument("--width", type=int, required=True)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--max-disp", type=int, default=192)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--fp16", action="store_true")
    p.add_argument("--config", help="ICVPConfig as JSON (torch backends)")
    p.add_argument("--checkpoint", help=".pt file (torch backends)")
    p.add_argument("--onnx", help=".onnx file (ort backends)")
    args = p.parse_args()
    from icvp_infer.runtime import Padding

    h, w = Padding(args.height, args.width, 48).padded
    try:
        out = run_torch(args, h, w) if args.backend.startswith("torch") else run_ort(args, h, w)
        out["padded_size"] = f"{h}x{w}"
    except Exception as exc:  # reported as a failed row by the parent
        out = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
