"""icvp-bench on a tiny configuration: well-formed JSON, positive numbers, skipped rows listed."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from icvp_infer.benchmarks.bench import markdown
from icvp_infer.cli.bench import app

pytest.importorskip("torch")


def test_tiny_bench_json(tmp_path):
    out = tmp_path / "results" / "out.json"  # its folder made once the rows are measured
    backends = ["ort-cpu", "openvino-f32", "openvino-int8", "torch-cpu", "torch-authors", "ort-tensorrt"]
    result = CliRunner().invoke(app, ["--variant", "tiny", *[a for b in backends for a in ("--backend", b)],
                                      "--resolution", "48x96", "--resolution", "144x240", "--runs", "1", "--warmup",
                                      "0", "--json", str(out), "--csv", str(tmp_path / "out.csv")])
    assert result.exit_code == 0, result.output
    assert "| tiny | ort-cpu |" in result.output and "**Input 144x240**" in result.output
    data = json.loads(out.read_text())
    assert data["environment"]["onnxruntime"] and data["environment"]["cpu_count"] >= 1
    cpuinfo = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    if found := re.search(r"^cpu family\s*:\s*(\d+)", cpuinfo, re.M):  # x86 Linux: the generation named
        assert re.fullmatch(rf"family {found.group(1)} model \d+", data["environment"]["cpu_family_model"])
    rows = {(r["backend"], r["resolution"]): r for r in data["rows"]}
    assert len(rows) == 12
    for backend in backends[:-1]:
        small, large = rows[(backend, "48x96")], rows[(backend, "144x240")]
        for r in (small, large):
            assert r["status"] == "ok", r["reason"]
            assert r["median_s"] > 0 and r["min_s"] <= r["median_s"] <= r["p90_s"] and r["first_s"] > 0
            assert len(r["model_sha256"]) == 64 or r["model_sha256"] == "random-init"
        assert large["memory_mb"] > small["memory_mb"] > 0
    assert rows[("openvino-f32", "48x96")]["ran_on"] == "openvino (OpenVINO CPU), f32"
    assert rows[("openvino-int8", "48x96")]["ran_on"] == "openvino (OpenVINO CPU), int8"  # a preset, calibrated
    assert rows[("openvino-int8", "144x240")]["rule_mb"] == rows[("openvino-f32", "144x240")]["rule_mb"]
    from icvp_infer.memory import rule_for

    for backend, engine, precision in (("ort-cpu", "onnxruntime", "fp32"), ("openvino-f32", "openvino", "f32")):
        r = rows[(backend, "144x240")]  # the runtime's estimate for the graph, at the padded size
        assert r["rule_mb"] == pytest.approx(rule_for("tiny", engine, precision).estimate_mb(144, 240, 192))
    assert rows[("torch-cpu", "144x240")]["rule_mb"] is None
    skipped = rows[("ort-tensorrt", "48x96")]
    assert skipped["status"] == "skipped" and "TensorrtExecutionProvider" in skipped["reason"]
    assert (tmp_path / "out.csv").read_text().count("\n") == 13


def test_bad_arguments():
    runner = CliRunner()
    r = runner.invoke(app, ["--backend", "tpu"])
    assert r.exit_code == 2 and "unknown backend" in r.output
    r = runner.invoke(app, ["--resolution", "big"])
    assert r.exit_code == 2 and "--resolution must be HxW" in r.output
    r = runner.invoke(app, ["--resolution", "0x960"])
    assert r.exit_code == 2 and "--resolution must be HxW" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["--variant", "missing.onnx"])
    assert r.exit_code == 1 and "not found" in r.output


def test_a_failed_row_is_reported_and_exits_1(tmp_path):
    """The other rows are still measured and written; skipped rows alone would exit 0 (above)."""
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not a graph")
    out = tmp_path / "r.json"
    r = CliRunner().invoke(app, ["--variant", str(broken), "--variant", "tiny", "--backend", "ort-cpu",
                                 "--resolution", "48x96", "--runs", "1", "--warmup", "0", "--json", str(out)])
    assert r.exit_code == 1 and "1 of 2 rows failed" in r.output, r.output
    status = {row["model"]: row["status"] for row in json.loads(out.read_text())["rows"]}
    assert status == {"broken.onnx": "failed", "tiny": "ok"}


def test_a_row_beyond_memory_is_skipped_before_it_runs(tmp_path, monkeypatch):
    """A 20000x20000 row took 18.8 GB and 44 s to fail; now the engines' smallest measured rule
    skips it at once, and a row that fits still runs."""
    import icvp_infer.benchmarks.bench as bench
    import icvp_infer.limits as limits

    monkeypatch.setattr(limits, "available_mb", lambda: 3000.0)
    ran = []
    real_run = bench.subprocess.run
    monkeypatch.setattr(bench.subprocess, "run", lambda cmd, **kw: ran.append(cmd) or real_run(cmd, **kw))
    out = tmp_path / "r.json"
    r = CliRunner().invoke(app, ["--variant", "tiny", "--backend", "ort-cpu", "--backend", "torch-cpu",
                                 "--resolution", "20000x20000", "--resolution", "48x96", "--runs", "1",
                                 "--warmup", "0", "--json", str(out)])
    assert r.exit_code == 0, r.output
    rows = {(row["backend"], row["resolution"]): row for row in json.loads(out.read_text())["rows"]}
    for backend in ("ort-cpu", "torch-cpu"):
        big = rows[(backend, "20000x20000")]
        assert big["status"] == "skipped" and "needs at least" in big["reason"]
        assert "3000 MB available" in big["reason"] and rows[(backend, "48x96")]["status"] == "ok"
    assert [cmd[cmd.index("--height") + 1] for cmd in ran if "--height" in cmd] == ["48", "48"]  # only those


def test_the_memory_floor_leaves_gpu_rows_alone(monkeypatch):
    """Where ONNX Runtime has CUDA, the default backend runs there: the CPU floor must not skip it."""
    import icvp_infer.backends as backends
    import icvp_infer.limits as limits
    from icvp_infer.benchmarks.bench import memory_floor_problem

    monkeypatch.setattr(limits, "available_mb", lambda: 3000.0)
    assert "needs at least" in memory_floor_problem("default", 20000, 20000, 192)
    cuda = backends.BackendChoice("onnxruntime", ("CUDAExecutionProvider", "CPUExecutionProvider"))
    assert not cuda.on_cpu and backends.BackendChoice("openvino").on_cpu
    monkeypatch.setattr(backends, "resolve_backend", lambda *a, **k: cuda)
    assert memory_floor_problem("default", 20000, 20000, 192) is None
    assert memory_floor_problem("torch-cuda", 20000, 20000, 192) is None


def test_outputs_and_ground_truth_are_checked_before_measuring(tmp_path):
    """Each refusal comes before any row is measured (no row's progress line on stderr)."""
    runner = CliRunner()
    (tmp_path / "file").write_text("")
    (tmp_path / "m.onnx").write_text("a model")
    (tmp_path / "empty").mkdir()
    base = ["--variant", "tiny", "--backend", "default", "--resolution", "48x96", "--runs", "1"]
    cases = [(["--json", str(tmp_path / "file" / "nodir" / "r.json")], f"nodir: {tmp_path / 'file'} is a file"),
             (["--csv", str(tmp_path / "file" / "r.csv")], "a file, not a folder"),
             (["--gt", str(tmp_path / "missing")], "dataset root not found"),
             (["--gt", str(tmp_path / "file")], "--gt must be a dataset folder"),
             (["--gt", str(tmp_path / "empty")], "no left.png"),
             (["--json", str(tmp_path / "empty")], f"cannot write {tmp_path / 'empty'}: it is a folder"),
             (["--json", str(tmp_path / "r.json"), "--plot", "p.png", "--csv", str(tmp_path / "." / "r.json")],
              f"--json and --csv name the same file {tmp_path / 'r.json'}; give each its own"),
             (["--variant", str(tmp_path / "m.onnx"), "--csv", str(tmp_path / "m.onnx")],
              f"output {tmp_path / 'm.onnx'} is a model being measured: refusing to overwrite it")]
    for extra, message in cases:
        r = runner.invoke(app, base + extra)
        usage = "same file" in message or "refusing" in message
        assert r.exit_code == (2 if usage else 1) and message in r.output, (extra, r.output)
        assert "tiny | default" not in r.output and "Traceback" not in r.output


def test_markdown_shows_missing_accuracy_as_dash():
    from icvp_infer.benchmarks.bench import Row

    row = Row("tiny", "ort-cpu", "48x96", padded_size="48x96", first_s=1.5, median_s=0.1, p90_s=0.1, min_s=0.1,
              memory_mb=5)
    assert "| tiny | ort-cpu | 1.50 | 0.100 | 0.100 | 0.100 | 5 | - | - |" in markdown([row])


def test_a_peak_above_the_memory_rule_is_noted():
    from icvp_infer.benchmarks.bench import Row, above_rule_note

    def row(backend, memory_mb, rule_mb):
        return Row("tiny", backend, "540x960", padded_size="576x960", first_s=1, median_s=1, p90_s=1, min_s=1,
                   memory_mb=memory_mb, rule_mb=rule_mb)

    assert above_rule_note([row("ort-cpu", 500, 520), row("torch-cpu", 900, None), row("default", 1484, 1483.6)]) == ""
    note = above_rule_note([row("ort-cpu", 500, 520), row("openvino-f32", 530.4, 510.2)])
    assert note.splitlines()[0] == ("note: tiny | openvino-f32 | 540x960: 530 MB, above the memory rule's 510 MB "
                                    "on this CPU")
    assert len(note.splitlines()) == 2 and "memory_rule --merge" in note


def test_ablation_rows_run(tmp_path):
    out = tmp_path / "a.json"
    r = CliRunner().invoke(app, ["--variant", "tiny", "--ablation", "--backend", "torch-cpu", "--resolution", "48x96",
                                 "--runs", "1", "--warmup", "0", "--json", str(out)])
    assert r.exit_code == 0, r.output
    rows = json.loads(out.read_text())["rows"]
    assert [row["model"] for row in rows] == [
        "tiny 2D=n GWC=n atrous=n", "tiny 2D=y GWC=n atrous=n", "tiny 2D=y GWC=n atrous=y",
        "tiny 2D=y GWC=y atrous=n", "tiny 2D=y GWC=y atrous=y"]
    assert all(row["status"] == "ok" and row["median_s"] > 0 for row in rows)


def test_accuracy_column_with_gt(tmp_path, reference_onnx):
    import cv2
    import numpy as np

    from icvp_infer import io as sio

    scene = tmp_path / "gt" / "s0"
    scene.mkdir(parents=True)
    rng = np.random.default_rng(0)
    img = (rng.random((48, 96, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(scene / "left.png"), img)
    cv2.imwrite(str(scene / "right.png"), img)
    sio.write_pfm(scene / "disp.pfm", np.full((48, 96), 3.0, np.float32))
    out = tmp_path / "b.json"
    r = CliRunner().invoke(app, ["--variant", str(reference_onnx["paper"]), "--backend", "ort-cpu", "--backend",
                                 "torch-cpu", "--resolution", "48x96", "--runs", "1", "--warmup", "0",
                                 "--max-disp", "96", "--gt", str(tmp_path / "gt"), "--json", str(out)])
    assert r.exit_code == 0, r.output
    rows = {row["backend"]: row for row in json.loads(out.read_text())["rows"]}
    assert rows["ort-cpu"]["accuracy"]["epe"] >= 0 and 0 <= rows["ort-cpu"]["accuracy"]["bad_2"] <= 100
    assert rows["torch-cpu"]["status"] == "skipped" and "preset or a .pt" in rows["torch-cpu"]["reason"]
    assert "| - | - |" in r.output  # torch row has no accuracy


def test_memory_rule_merge_keeps_the_larger_peak_of_each_point():
    from icvp_infer.benchmarks.memory_rule import merge

    stored = [(192, 384, 96, 400.0), (288, 576, 96, 500.0), (96, 192, 96, 300.0)]
    measured = [(192, 384, 96, 420.0), (288, 576, 96, 480.0), (384, 768, 96, 650.0)]
    assert sorted(merge(stored, measured)) == [(96, 192, 96, 300.0), (192, 384, 96, 420.0), (288, 576, 96, 500.0),
                                               (384, 768, 96, 650.0)]


def test_memory_rule_fit_is_the_tightest_rule_above_every_peak():
    """Peaks on a known rule are fitted back exactly; with scatter added, no peak is above the
    fit, three lie on it, and it is below the least-squares fit raised to cover them all."""
    from icvp_infer.benchmarks.memory_rule import fit

    sizes = [(192, 384), (288, 576), (384, 768), (576, 960), (1104, 1920)]
    exact = [(h, w, d, 200 + h * w / 1e6 * (50 + 8 * d)) for h, w in sizes for d in (96, 192)]
    assert np.allclose(fit(exact), (200, 50, 8))
    scatter = np.random.default_rng(0).uniform(-40, 40, len(exact))
    noisy = [(h, w, d, m + e) for (h, w, d, m), e in zip(exact, scatter)]
    a, b, c = fit(noisy)
    design = np.array([[1, h * w / 1e6, h * w * d / 1e6] for h, w, d, _ in noisy])
    peaks = np.array([p[3] for p in noisy])
    excess = design @ (a, b, c) - peaks
    assert excess.min() >= -1e-6 and np.sum(excess < 1e-6) >= 3
    least_squares = np.linalg.lstsq(design, peaks, rcond=None)[0]
    raised = design @ least_squares - peaks
    raised -= raised.min()
    assert np.sum(excess / peaks) < np.sum(raised / peaks)


def test_stored_memory_rules_are_the_fits_of_their_points():
    """Each rule in icvp_infer/memory_rules.json is the fit of the points stored beside it (so
    no stored peak is above it), and names the CPUs they were measured on."""
    from icvp_infer.benchmarks.memory_rule import fit
    from icvp_infer.memory import RULES_PATH, MemoryRule

    rules = json.loads(RULES_PATH.read_text())
    assert rules
    for key, rule in rules.items():
        a, b, c = fit([tuple(p) for p in rule["points"]])
        assert rule["cpus"], key
        assert (round(a, 1), round(b, 2), round(c, 4)) == (rule["base_mb"], rule["mb_per_mpx"],
                                                           rule["mb_per_mpx_disp"]), key
        stored = MemoryRule(rule["base_mb"], rule["mb_per_mpx"], rule["mb_per_mpx_disp"])
        assert all(stored.estimate_mb(h, w, d) >= m - 0.5 for h, w, d, m in rule["points"]), key


@pytest.mark.parametrize("flags", ["avx512_bf16 amx_bf16 amx_tile", "avx512_bf16"])
def test_memory_floor_is_under_every_stored_peak_and_the_fallback_above(flags, monkeypatch):
    """``rule_for`` for a graph of no measured preset: the upper fallback is at or above, the
    floor (which skips benchmark rows that cannot fit) at or below, every preset's stored peaks
    (bf16: those of the CPU's kind, with AMX or without)."""
    from icvp_infer import memory
    from icvp_infer.memory import RULES_PATH, rule_for

    monkeypatch.setattr(memory, "cpu_model_and_flags", lambda: ("a CPU", tuple(flags.split())))
    rules = json.loads(RULES_PATH.read_text())
    bf16 = memory.BF16_WITHOUT_AMX if "amx_bf16" not in flags else "openvino-bf16"
    for engine, precision, key in (("openvino", "bf16", bf16), ("openvino", "f32", "openvino-f32"),
                                   ("onnxruntime", "fp32", "onnxruntime")):
        upper, floor = rule_for(None, engine, precision), rule_for(None, engine, precision, bound="lower")
        points = [p for name, rule in rules.items() if name.endswith("/" + key) for p in rule["points"]]
        assert len(points) >= 6, key
        assert all(floor.estimate_mb(h, w, d) <= m <= upper.estimate_mb(h, w, d) + 0.5 for h, w, d, m in points), key


def test_bf16_memory_rules_follow_the_cpus_kind_of_bf16(monkeypatch):
    """OpenVINO bf16 on a CPU with AVX512-BF16 and no AMX has rules of its own, below the AMX
    ones at large sizes; with AMX, or where the flags cannot be read, the AMX rules apply, and
    they stand in where the CPU's kind has no rule stored."""
    from icvp_infer import memory
    from icvp_infer.memory import RULES_PATH, MemoryRule, engine_key, rule_for

    rules = json.loads(RULES_PATH.read_text())

    def stored(key):
        r = rules[key]
        return MemoryRule(r["base_mb"], r["mb_per_mpx"], r["mb_per_mpx_disp"])

    def on(flags):
        monkeypatch.setattr(memory, "cpu_model_and_flags", lambda: ("a CPU", tuple(flags.split())))

    on("avx2 avx512f avx512_bf16")
    assert engine_key("openvino", "bf16") == memory.BF16_WITHOUT_AMX and engine_key("openvino", "f32") == "openvino-f32"
    without_amx = rule_for("small", "openvino", "bf16")
    assert without_amx == stored("small/" + memory.BF16_WITHOUT_AMX)
    assert without_amx.estimate_mb(1104, 1920, 192) < stored("small/openvino-bf16").estimate_mb(1104, 1920, 192)
    for flags in ("avx2 avx512f avx512_bf16 amx_bf16 amx_tile", ""):
        on(flags)
        assert engine_key("openvino", "bf16") == "openvino-bf16"
        assert rule_for("small", "openvino", "bf16") == stored("small/openvino-bf16")
    on("avx512_bf16")
    monkeypatch.setattr(memory, "_rules", lambda: {k: v for k, v in rules.items() if "avx512" not in k})
    assert rule_for("small", "openvino", "bf16") == stored("small/openvino-bf16")


def test_the_batch_loop_benchmark_times_a_batch_it_wrote(tmp_path, reference_onnx, monkeypatch):
    """``benchmarks.batch_loop`` on three small pairs: every pair matched, the loop's seconds per
    pair at least the match's."""
    import sys

    from icvp_infer.benchmarks import batch_loop

    out = tmp_path / "row.json"
    monkeypatch.setattr(sys, "argv", ["batch_loop", "--pairs", "3", "--size", "64x96", "--model",
                                      str(reference_onnx["general"]), "--provider", "cpu", "--json", str(out)])
    batch_loop.main()
    row = json.loads(out.read_text())
    assert row["pairs"] == 3 and row["engine"].startswith("onnxruntime")
    assert 0 < row["match_s_per_pair"] <= row["loop_s_per_pair"]
