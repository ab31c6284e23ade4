"""The fixed generated validation sets that choose which checkpoint ships (never the real pairs).

    python -m training.validate runs/v8_bundled.pt runs/v10/ema_*.pt runs/v10/last.pt [--cache runs/validation.json]

Scores each checkpoint (trainer checkpoints or packaged ``.pt`` files) with the regression the
bundled model is exported with, on scenes of the current generator drawn from seeds no training
run uses, max disparity 192, in three fixed subsets (layered scenes, large untextured objects,
driving scenes), at two sizes: ``VALIDATION_LARGE`` (384x768, nearer the real pairs' 370-1242 px
width) decides, ``VALIDATION`` (192x384, the set v2-v9 were chosen on) guards small images.
Prints EPE (px) and bad-3 (%) per subset and over all scenes for each size, and the checkpoint
that ``SELECTION_RULE`` picks (the first checkpoint is the baseline). ``--cache`` keeps the scores
by size and file (path, size, modification time), so a checkpoint is scored once per size.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from icvp_infer import metrics
from icvp_infer.export import GraphOptions, load_checkpoint

from .scenes import SceneConfig, SceneGenerator, load_photographs
from .train import keep_freed_memory, to_batch

#: How much worse than the baseline a candidate may be on one subset, or over all scenes of the
#: guard set (EPE ratio).
SUBSET_TOLERANCE = 1.05
#: Subsets on which a candidate must beat the baseline in both EPE and bad-3: the kind of scene the
#: shipped model loses on (large untextured objects, Plastic's kind). From v22 on: v21's total rose on
#: layered scenes while this subset fell (training/README.md, Model v21).
MUST_IMPROVE = ("objects",)


@dataclass(frozen=True)
class Subset:
    """``count`` scenes from ``seed`` with these scene-kind shares (``SceneConfig`` fields)."""

    name: str
    count: int
    seed: int
    driving: float = 0.0
    large_plain: float = 0.0


@dataclass(frozen=True)
class ValidationSet:
    height: int = 192
    width: int = 384
    max_disp: int = 192
    near_range: tuple[float, float] = (0.15, 0.95)
    #: The first 32 layered and 16 driving scenes are the whole set v2 was chosen on (large_plain
    #: 0 draws no random number, so those seeds give the same scenes).
    subsets: tuple[Subset, ...] = (Subset("layered", 64, 40_000_003),
                                   Subset("objects", 32, 40_000_017, large_plain=1.0),
                                   Subset("driving", 32, 40_000_009, driving=1.0))
    regression_window: int = 4  # as the bundled model is exported (training/package.py)

    @property
    def size(self) -> str:
        return f"{self.height}x{self.width}"


#: The guard set (v2-v9 were chosen on it alone).
VALIDATION = ValidationSet()
#: The same scenes (seeds, subsets) at 384x768: decides from v10 on (training/README.md, Model v10).
VALIDATION_LARGE = replace(VALIDATION, height=384, width=768)
SELECTION_RULE = (f"lowest EPE over all {VALIDATION_LARGE.size} validation scenes; it ships only if both its EPE and "
                  "its bad-3 over all of them are below those of the model shipped before, its EPE on no "
                  f"{VALIDATION_LARGE.size} subset is more than {(SUBSET_TOLERANCE - 1) * 100:.0f} % above that "
                  f"model's, neither is its EPE over all {VALIDATION.size} scenes, and its EPE and bad-3 on "
                  f"the {', '.join(MUST_IMPROVE)} subset are below that model's")


def scenes(vset: ValidationSet = VALIDATION,
           photos: list[np.ndarray] | None = None) -> dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """{subset: [(left, right, disparity)]}: uint8 RGB (H, W, 3) views, float32 (H, W) px."""
    photos = photos if photos is not None else load_photographs()
    out = {}
    for sub in vset.subsets:
        cfg = SceneConfig(height=vset.height, width=vset.width, max_disp=vset.max_disp,
                          near_range=vset.near_range, driving=sub.driving, large_plain=sub.large_plain)
        gen = SceneGenerator(cfg, seed=sub.seed, photos=photos)
        out[sub.name] = [gen.sample() for _ in range(sub.count)]
    return out


def score(checkpoint: str, data: dict[str, list], vset: ValidationSet = VALIDATION,
          batch: int = 2) -> dict[str, dict[str, float]]:
    """{subset or "all": {"epe": px, "bad_3": %}} of one checkpoint, means over scenes.
    ``batch`` scenes per forward pass (eval mode, so the scores do not depend on it): at batch 1
    PyTorch's CPU convolution heuristic runs the top-level 3D convolutions on its slow native
    kernels (training/README.md, Model v5)."""
    model = load_checkpoint(checkpoint, max_disp=vset.max_disp,
                            options=GraphOptions(regression_window=vset.regression_window))
    rows: dict[str, list[tuple[float, float]]] = {}
    with torch.no_grad():
        for name, samples in data.items():
            for start in range(0, len(samples), batch):
                group = samples[start:start + batch]
                left, right, _ = to_batch(group)
                for pred, (_, _, gt) in zip(model(left, right)[:, 0].numpy(), group):
                    valid = metrics.valid_gt(gt, max_disp=vset.max_disp - 1)
                    rows.setdefault(name, []).append((metrics.epe(pred, gt, valid),
                                                      metrics.bad_pixel_rate(pred, gt, 3.0, valid)))
    out = {name: {"epe": float(np.mean([r[0] for r in v])), "bad_3": float(np.mean([r[1] for r in v]))}
           for name, v in rows.items()}
    every = [r for v in rows.values() for r in v]
    out["all"] = {"epe": float(np.mean([r[0] for r in every])), "bad_3": float(np.mean([r[1] for r in every]))}
    return out


def select(results: dict[str, dict[str, dict[str, float]]], baseline: str,
           guard: dict[str, dict[str, dict[str, float]]]) -> str:
    """``SELECTION_RULE``: the candidate to ship, or ``baseline`` when none beats it. ``results``
    are ``score``s on ``VALIDATION_LARGE`` by checkpoint, ``guard`` those on ``VALIDATION``.
    A ``MUST_IMPROVE`` subset the scores lack (a validation set without it) asks nothing."""
    candidates = [k for k in results if k != baseline]
    if not candidates:
        return baseline
    best = min(candidates, key=lambda k: results[k]["all"]["epe"])
    b, base = results[best]["all"], results[baseline]["all"]
    no_subset_worse = all(results[best][n]["epe"] <= SUBSET_TOLERANCE * results[baseline][n]["epe"]
                          for n in results[baseline] if n != "all")
    guard_holds = guard[best]["all"]["epe"] <= SUBSET_TOLERANCE * guard[baseline]["all"]["epe"]
    better = b["epe"] < base["epe"] and b["bad_3"] < base["bad_3"]
    failing_kinds_improve = all(results[best][n][m] < results[baseline][n][m]
                                for n in MUST_IMPROVE if n in results[baseline] for m in ("epe", "bad_3"))
    return best if better and no_subset_worse and guard_holds and failing_kinds_improve else baseline


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", type=Path, nargs="+", help="the baseline first, then the candidates")
    p.add_argument("--cache", type=Path, help="JSON file of scores already computed")
    args = p.parse_args()
    torch.set_num_threads(2)
    keep_freed_memory()  # large tensors reused, not page-faulted in again per scene
    cache = json.loads(args.cache.read_text()) if args.cache and args.cache.is_file() else {}
    results: dict[str, dict[str, dict]] = {}  # {size: {checkpoint: score}}
    photos = None  # read once, only if some checkpoint is not cached
    for vset in (VALIDATION_LARGE, VALIDATION):
        data = None
        for path in args.checkpoints:
            stat = path.stat()
            key = f"{vset.size}:{path.resolve()}:{stat.st_size}:{stat.st_mtime_ns}"
            if key not in cache:
                photos = photos if photos is not None else load_photographs()
                data = data if data is not None else scenes(vset, photos)
                cache[key] = score(str(path), data, vset)
                if args.cache:
                    args.cache.write_text(json.dumps(cache, indent=1))
            results.setdefault(vset.size, {})[str(path)] = cache[key]
    for size, by_checkpoint in results.items():
        subsets = [*next(iter(by_checkpoint.values()))]
        print(f"\n{size}\n| checkpoint | " + " | ".join(f"{n} EPE | {n} bad-3" for n in subsets) + " |")
        print("|---|" + "---|---|" * len(subsets))
        for path, r in by_checkpoint.items():
            print(f"| {path} | " + " | ".join(f"{r[n]['epe']:.3f} | {r[n]['bad_3']:.2f}" for n in subsets) + " |")
    pick = select(results[VALIDATION_LARGE.size], str(args.checkpoints[0]), guard=results[VALIDATION.size])
    print(f"\nselected ({SELECTION_RULE}): {pick}")


if __name__ == "__main__":
    main()
