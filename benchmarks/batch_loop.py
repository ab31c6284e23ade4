"""Seconds per pair of the local batch loop (``batch.run_batch``) beside its mean match time.

    python -m icvp_infer.benchmarks.batch_loop [--pairs 12] [--size 540x960] [--scale S]
        [--provider cuda] [--model M.onnx] [--json out.json]

Writes ``--pairs`` synthetic pairs (``ray_throughput.make_pairs``) to a temporary folder, warms
the matcher up on their size, then times one ``run_batch`` over them writing the disparity (PFM)
and the colour view (PNG). Where the loop's seconds per pair equal the match's, reading and
writing the files hide behind the network (the loop reads and writes on a helper thread).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from icvp_infer import StereoMatcher
from icvp_infer.batch import Outputs, PairOptions, plan, run_batch
from icvp_infer.benchmarks.ray_throughput import make_pairs, pair_arguments


def more_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scale", type=float, default=None, help="match at this fraction of the size")
    p.add_argument("--provider", action="append", default=None, help="as icvp-infer's (default: its default)")


def main() -> None:
    args, h, w = pair_arguments(__doc__.splitlines()[0], more_arguments)
    matcher = StereoMatcher(args.model, providers=args.provider)
    options = PairOptions(scale=args.scale)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        make_pairs(folder, args.pairs, h, w)
        jobs, _ = plan(str(folder / "L"), str(folder / "R"), Outputs(folder / "out", color=folder / "color"))
        matcher.warm_up(h, w, scale=args.scale)
        start = time.perf_counter()
        report = run_batch(matcher, jobs, options)
        loop = (time.perf_counter() - start) / len(jobs)
    if not report.ok:
        raise SystemExit(f"batch_loop: {report.failures or report.not_run}")
    match = sum(report.seconds) / len(report.seconds)
    row = {"engine": matcher.describe(), "pairs": args.pairs, "size": args.size, "scale": args.scale,
           "loop_s_per_pair": round(loop, 4), "match_s_per_pair": round(match, 4)}
    print(f"{row['engine']}, {args.pairs} pairs of {args.size}, scale {args.scale}: loop {loop:.4f} s/pair, "
          f"match {match:.4f} s/pair, outside the match {1000 * (loop - match):.1f} ms/pair", flush=True)
    if args.json:
        args.json.write_text(json.dumps(row, indent=2) + "\n")


if __name__ == "__main__":
    main()
