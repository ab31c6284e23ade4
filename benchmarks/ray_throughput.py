"""Pairs per second of ``icvp-infer DIR DIR -o OUT`` with the local engine and with Ray.

    python -m icvp_infer.benchmarks.ray_throughput [--pairs 12] [--size 540x960] [--model M.onnx]

Writes ``--pairs`` synthetic pairs (a smooth random texture and its shifted copy) to a temporary
folder, then runs the CLI in a fresh process for each setting: local, Ray with 1 and 2 workers
(threads so that workers x threads = cores). Wall time includes start-up (Ray's and the
workers' model loading), so it is reported beside the steady pairs per second.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from icvp_infer.batch import parse_size
from icvp_infer.errors import UsageError
from icvp_infer.synthetic import textured_pair


def make_pairs(folder: Path, count: int, h: int, w: int, shift: int = 12) -> None:
    """``count`` pairs of (H, W) ``synthetic.textured_pair`` textures, of disparity ``shift`` px,
    as PNG files ``L/NNNN.png`` and ``R/NNNN.png`` under ``folder``."""
    rng = np.random.default_rng(0)
    for side in ("L", "R"):
        (folder / side).mkdir(parents=True)
    for i in range(count):
        for side, view in zip(("L", "R"), textured_pair(rng, h, w, shift, cell=8, noise=0)):
            cv2.imwrite(str(folder / side / f"{i:04d}.png"), view.astype(np.uint8)[:, :, ::-1])


def run(folder: Path, out: str, extra: list[str], model: str | None) -> dict:
    cmd = [sys.executable, "-m", "icvp_infer.cli.infer", str(folder / "L"), str(folder / "R"), "-o",
           str(folder / out), *extra] + (["--model", model] if model else [])
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    summary = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else ""
    per_pair = float(summary.split(", ")[1].split()[0]) if "s/pair" in summary else None
    return {"setting": " ".join(extra) or "local", "rc": proc.returncode, "wall_s": round(wall, 2),
            "summary": summary, "matching_s_per_pair": per_pair}


def pair_arguments(description: str, more: Callable[[argparse.ArgumentParser], None] = lambda p: None,
                   ) -> tuple[argparse.Namespace, int, int]:
    """The options of a benchmark on synthetic pairs (``--pairs``, ``--size``, ``--model``,
    ``--json``, and what ``more`` adds), parsed, with the size as (H, W)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--pairs", type=int, default=12)
    p.add_argument("--size", default="540x960")
    p.add_argument("--model", default=None, help="default: the bundled default model")
    p.add_argument("--json", type=Path)
    more(p)
    args = p.parse_args()
    try:
        h, w = parse_size(args.size)
    except UsageError as exc:
        p.error(str(exc))
    return args, h, w


def main() -> None:
    args, h, w = pair_arguments(__doc__.splitlines()[0])
    cores = os.cpu_count() or 1
    settings = [[], ["--engine", "ray", "--workers", "1", "--threads", str(cores)]]
    if cores >= 2:
        settings.append(["--engine", "ray", "--workers", "2", "--threads", str(max(1, cores // 2))])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        make_pairs(Path(tmp), args.pairs, h, w)
        for i, extra in enumerate(settings):
            row = run(Path(tmp), f"out{i}", extra, args.model)
            row["pairs_per_s"] = round(args.pairs / row["wall_s"], 3)
            rows.append(row)
            print(f"{row['setting']}: {row['wall_s']} s for {args.pairs} pairs, {row['pairs_per_s']} pairs/s "
                  f"({row['summary']})", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"pairs": args.pairs, "size": args.size, "cores": cores, "rows": rows},
                                        indent=2) + "\n")


if __name__ == "__main__":
    main()
