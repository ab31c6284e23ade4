"""Measure and fit the peak-memory rule of each preset and CPU engine (``icvp_infer/memory.py``).

    python -m icvp_infer.benchmarks.memory_rule [--out icvp_infer/memory_rules.json]

Peak RSS of one inference in a fresh process (model load and compilation included), for
padded sizes H x W (``--size``, default 192x384 to 384x768) and max disparities D, fitted as
``a + H * W * (b + c * D)`` MB: the 2D features grow with H * W, the cost volumes with
H * W * D. The fit is the tightest such rule that no measured peak is above (``fit``), so the
runtime's memory check never lets a measured size through with too little memory. Random
weights (memory does not depend on them), the default graph options; ``--graph`` adds the
peaks of an exported graph (the bundled model's options differ) to its preset's points.

``--merge`` keeps the points already stored (measured on another CPU) and fits the larger of
the two peaks at each point, so that the rule is an upper bound on every CPU it was measured
on; ``cpus`` lists them. Without it, this CPU's points replace the stored ones. ``--refit``
fits the stored points again and measures nothing. The key of a rule is this CPU's
(``memory.engine_key``): OpenVINO bf16 on a CPU with AVX512-BF16 and no AMX is stored apart from
the AMX rules.
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
from pathlib import Path

import numpy as np

from icvp_infer.batch import parse_size
from icvp_infer.config import PRESETS
from icvp_infer.memory import RULES_PATH, MemoryRule, engine_key
from icvp_infer.metadata import ModelInfo

from .bench import Model, Settings, environment, measure

SIZES = ((192, 384), (288, 576), (384, 768))
MAX_DISPS = (96, 192)
ENGINES = {"openvino-bf16": ("openvino", "bf16"), "openvino-f32": ("openvino", "f32"), "ort-cpu": ("onnxruntime", "")}


def fit(points: list[tuple[int, int, int, float]]) -> tuple[float, float, float]:
    """The rule peak_mb = a + h*w*(b + c*d) (b, c per megapixel) over points (h, w, d, peak_mb)
    that no measured peak exceeds, with the least total relative overestimate: a linear programme
    in (a, b, c), whose optimum lies where three of the points are met exactly, so every such
    triple is tried. (A least-squares fit leaves some peaks above the rule, which the runtime's
    memory check would let through with too little memory.)"""
    design = np.array([[1.0, h * w / 1e6, h * w * d / 1e6] for h, w, d, _ in points])
    peaks = np.array([p[3] for p in points], dtype=float)
    weights = design.T @ (1.0 / peaks)  # the total relative estimate is weights @ (a, b, c)
    best, best_cost = None, np.inf
    for triple in itertools.combinations(range(len(points)), 3):
        rows = list(triple)
        if abs(np.linalg.det(design[rows])) < 1e-9:
            continue
        coef = np.linalg.solve(design[rows], peaks[rows])
        if np.all(design @ coef >= peaks - 1e-6) and weights @ coef < best_cost:
            best, best_cost = coef, float(weights @ coef)
    if best is None:
        raise ValueError("the points need three sizes or max disparities that are not in proportion")
    return float(best[0]), float(best[1]), float(best[2])


def merge(stored: list, measured: list) -> list:
    """The points (h, w, d, peak_mb) of both lists, with the larger peak where both have the
    same (h, w, d): their upper envelope."""
    peaks = {tuple(p[:3]): p[3] for p in stored}
    for h, w, d, m in measured:
        peaks[(h, w, d)] = max(m, peaks.get((h, w, d), m))
    return [(h, w, d, m) for (h, w, d), m in peaks.items()]


def graph_preset(path: Path) -> tuple[str, int]:
    """(preset, max disparity) an exported graph's metadata names."""
    import onnx

    props = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    info = ModelInfo.from_props(props)
    return info.variant, info.max_disp


def measure_points(model: Model, backend: str, sizes: list[tuple[int, int]], max_disps: tuple[int, ...],
                   tmp: Path) -> list[tuple[int, int, int, float]]:
    """(h, w, d, peak MB) of ``model`` on ``backend`` at each size and max disparity."""
    points = []
    for d in max_disps:
        for h, w in sizes:
            row = measure(model, backend, f"{h}x{w}", Settings(runs=1, warmup=0, max_disp=d), tmp)
            if row.status != "ok":
                raise SystemExit(f"{model.label} {backend} {h}x{w}: {row.status}: {row.reason}")
            points.append((h, w, d, row.memory_mb))
    return points


def rule_entry(points: list[tuple[int, int, int, float]], cpus: list[str]) -> dict:
    """The stored form of the rule fitted to ``points`` (``memory_rules.json``)."""
    a, b, c = fit(points)
    worst = max(abs(MemoryRule(a, b, c).estimate_mb(h, w, d) - m) for h, w, d, m in points)
    return {"base_mb": round(a, 1), "mb_per_mpx": round(b, 2), "mb_per_mpx_disp": round(c, 4),
            "worst_residual_mb": round(worst, 1), "cpus": cpus, "points": points}


def describe(rule: dict) -> str:
    """One line for the log: the stored rule and its worst residual."""
    return (f"{rule['base_mb']:.0f} MB + H*W/1e6 * ({rule['mb_per_mpx']:.1f} + {rule['mb_per_mpx_disp']:.3f} * D) MB; "
            f"worst residual {rule['worst_residual_mb']:.0f} MB")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=RULES_PATH)
    p.add_argument("--variant", action="append", choices=list(PRESETS))
    p.add_argument("--backend", action="append", choices=list(ENGINES))
    p.add_argument("--merge", action="store_true", help="fit the larger of the stored and the new peak per point")
    p.add_argument("--size", action="append", type=parse_size, metavar="HxW",
                   help="a padded size to measure (repeatable; default "
                        + ", ".join(f"{h}x{w}" for h, w in SIZES) + ")")
    p.add_argument("--graph", action="append", type=Path, default=[], metavar="ONNX",
                   help="an exported graph (e.g. the bundled model) whose peaks its preset's rule must also cover "
                        "(repeatable)")
    p.add_argument("--refit", action="store_true", help="fit every stored rule again from its points, measuring "
                   "nothing (after a change to fit)")
    args = p.parse_args()
    rules: dict[str, dict] = json.loads(args.out.read_text()) if args.out.exists() else {}
    if args.refit:
        for key, rule in rules.items():
            rules[key] = rule_entry([tuple(point) for point in rule["points"]], rule["cpus"])
            print(f"{key}: {describe(rules[key])}")
        args.out.write_text(json.dumps(rules, indent=1) + "\n")
        return
    sizes = args.size or SIZES
    graphs = [(path, *graph_preset(path)) for path in args.graph]
    env = environment(None)
    cpu = f"{env.get('cpu', 'unknown CPU')} ({', '.join(env.get('cpu_flags', [])) or 'no flags read'})"
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.variant or list(PRESETS):
            model = Model(name, PRESETS[name].to_dict())
            for backend in args.backend or list(ENGINES):
                points = measure_points(model, backend, sizes, MAX_DISPS, Path(tmp))
                for path, variant, max_disp in graphs:
                    if variant == name:
                        points = merge(points, measure_points(Model(path.name, onnx=path), backend, sizes,
                                                              (max_disp,), Path(tmp)))
                key = f"{name}/{engine_key(*ENGINES[backend])}"
                cpus = [cpu]
                if args.merge and key in rules:
                    points = merge(rules[key]["points"], points)
                    cpus = sorted(set(rules[key].get("cpus", [])) | {cpu})
                rules[key] = rule_entry(points, cpus)
                print(f"{key}: {describe(rules[key])}")
    args.out.write_text(json.dumps(rules, indent=1) + "\n")


if __name__ == "__main__":
    main()
