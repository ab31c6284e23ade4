"""Measure and fit the peak-memory rule of each preset and CPU engine (``icvp_infer/memory.py``).

    python -m icvp_infer.benchmarks.memory_rule [--out icvp_infer/memory_rules.json]

Peak RSS of one inference in a fresh process (model load and compilation included), for
padded sizes H x W and max disparities D, fitted as ``a + H * W * (b + c * D)`` MB: the 2D
features grow with H * W, the cost volumes with H * W * D. Random weights (memory does not
depend on them).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from icvp_infer.config import PRESETS
from icvp_infer.memory import RULES_PATH, engine_key

from .bench import Model, Settings, measure

SIZES = ((192, 384), (288, 576), (384, 768))
MAX_DISPS = (96, 192)
ENGINES = {"openvino-bf16": ("openvino", "bf16"), "openvino-f32": ("openvino", "f32"), "ort-cpu": ("onnxruntime", "")}


def fit(points: list[tuple[int, int, int, float]]) -> tuple[float, float, float]:
    """Least squares of peak_mb = a + h*w*(b + c*d) over (h, w, d, peak_mb); b, c per megapixel."""
    design = np.array([[1.0, h * w / 1e6, h * w * d / 1e6] for h, w, d, _ in points])
    target = np.array([p[3] for p in points])
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    return float(coef[0]), float(coef[1]), float(coef[2])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=RULES_PATH)
    p.add_argument("--variant", action="append", choices=list(PRESETS))
    p.add_argument("--backend", action="append", choices=list(ENGINES))
    args = p.parse_args()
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
                a, b, c = fit(points)
                worst = max(abs(a + h * w * (b + c * d) / 1e6 - m) for h, w, d, m in points)
                key = f"{name}/{engine_key(*ENGINES[backend])}"
                rules[key] = {"base_mb": round(a, 1), "mb_per_mpx": round(b, 2), "mb_per_mpx_disp": round(c, 4),
                              "worst_residual_mb": round(worst, 1), "points": points}
                print(f"{key}: {a:.0f} MB + H*W/1e6 * ({b:.1f} + {c:.3f} * D) MB; worst residual {worst:.0f} MB")
    args.out.write_text(json.dumps(rules, indent=1) + "\n")


if __name__ == "__main__":
    main()
