"""Measure and fit the peak-memory rule of each preset and CPU engine (``icvp_infer/memory.py``).

    python -m icvp_infer.benchmarks.memory_rule [--out icvp_infer/memory_rules.json]

Peak RSS of one inference in a fresh process (model load and compilation included), for
padded sizes H x W and max disparities D, fitted as ``a + H * W * (b + c * D)`` MB: the 2D
features grow with H * W, the cost volumes with H * W * D. Random weights (memory does not
depend on them).

``--merge`` keeps the points already stored (measured on another CPU) and fits the larger of
the two peaks at each point, so that the rule is an upper bound on every CPU it was measured
on; ``cpus`` lists them. Without it, this CPU's points replace the stored ones.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from icvp_infer.config import PRESETS
from icvp_infer.memory import RULES_PATH, engine_key

from .bench import Model, Settings, environment, measure

SIZES = ((192, 384), (288, 576), (384, 768))
MAX_DISPS = (96, 192)
ENGINES = {"openvino-bf16": ("openvino", "bf16"), "openvino-f32": ("openvino", "f32"), "ort-cpu": ("onnxruntime", "")}


def fit(points: list[tuple[int, int, int, float]]) -> tuple[float, float, float]:
    """Least squares of peak_mb = a + h*w*(b + c*d) over (h, w, d, peak_mb); b, c per megapixel."""
    design = np.array([[1.0, h * w / 1e6, h * w * d / 1e6] for h, w, d, _ in points])
    target = np.array([p[3] for p in points])
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    return float(coef[0]), float(coef[1]), float(coef[2])


def merge(stored: list, measured: list) -> list:
    """Points (h, w, d, peak_mb) of ``measured`` with each peak raised to the stored one at the
    same (h, w, d), where there is one."""
    before = {tuple(p[:3]): p[3] for p in stored}
    return [(h, w, d, max(m, before.get((h, w, d), m))) for h, w, d, m in measured]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=RULES_PATH)
    p.add_argument("--variant", action="append", choices=list(PRESETS))
    p.add_argument("--backend", action="append", choices=list(ENGINES))
    p.add_argument("--merge", action="store_true", help="fit the larger of the stored and the new peak per point")
    args = p.parse_args()
    env = environment(None)
    cpu = f"{env.get('cpu', 'unknown CPU')} ({', '.join(env.get('cpu_flags', [])) or 'no flags read'})"
    rules: dict[str, dict] = json.loads(args.out.read_text()) if args.out.exists() else {}
    settings = [Settings(runs=1, warmup=0, max_disp=d) for d in MAX_DISPS]
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.variant or list(PRESETS):
            model = Model(name, PRESETS[name].to_dict())
            for backend in args.backend or list(ENGINES):
                points = []
                for s in settings:
                    for h, w in SIZES:
                        row = measure(model, backend, f"{h}x{w}", s, Path(tmp))
                        if row.status != "ok":
                            raise SystemExit(f"{name} {backend} {h}x{w}: {row.status}: {row.reason}")
                        points.append((h, w, s.max_disp, row.memory_mb))
                key = f"{name}/{engine_key(*ENGINES[backend])}"
                cpus = [cpu]
                if args.merge and key in rules:
                    points = merge(rules[key]["points"], points)
                    cpus = sorted(set(rules[key].get("cpus", [])) | {cpu})
                a, b, c = fit(points)
                worst = max(abs(a + h * w * (b + c * d) / 1e6 - m) for h, w, d, m in points)
                rules[key] = {"base_mb": round(a, 1), "mb_per_mpx": round(b, 2), "mb_per_mpx_disp": round(c, 4),
                              "worst_residual_mb": round(worst, 1), "cpus": cpus, "points": points}
                print(f"{key}: {a:.0f} MB + H*W/1e6 * ({b:.1f} + {c:.3f} * D) MB; worst residual {worst:.0f} MB")
    args.out.write_text(json.dumps(rules, indent=1) + "\n")


if __name__ == "__main__":
    main()
