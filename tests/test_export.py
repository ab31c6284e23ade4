"""ONNX export: dynamic sizes, ONNX Runtime vs torch and the authors' vectors, metadata, errors."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from typer.testing import CliRunner  # noqa: E402

from icvp_infer import io as sio  # noqa: E402
from icvp_infer import metadata as meta  # noqa: E402
from icvp_infer.cli.export import app  # noqa: E402
from icvp_infer.export import (  # noqa: E402
    ExportValidationError,
    GraphOptions,
    build_model,
    export_onnx,
    load_checkpoint,
)
from icvp_infer.export.onnx_export import NEAR_TIE_FRACTION, ExportCheck, synthetic_pair, verify_onnx  # noqa: E402
from icvp_infer.models import DEFAULT_MODEL_NAME  # noqa: E402

from .conftest import FIXTURES, LEFT, MANIFEST, REFERENCE_MAX_DISP, RIGHT  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Both reference checkpoints exported once (max disparity 96)."""
    out = {}
    for variant in ("paper", "general"):
        ck = FIXTURES / MANIFEST["variants"][variant]["checkpoint"]
        model = load_checkpoint(ck, max_disp=REFERENCE_MAX_DISP)
        path = tmp_path_factory.mktemp("onnx") / f"{variant}.onnx"
        report = export_onnx(model, path, source_sha256="abc")
        out[variant] = (model, path, report)
    return out


def run(path, left, right):
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(["disparity"], {"left": left, "right": right})[0]


def nchw(img):
    return np.ascontiguousarray(img.transpose(2, 0, 1)[None].astype(np.float32))


@pytest.mark.parametrize("variant", ["paper", "general"])
def test_onnx_reproduces_reference(exported, variant, reference_pair):
    _, path, report = exported[variant]
    assert {c.size for c in report.checks} == {(96, 144), (144, 96)}
    assert {c.engine for c in report.checks} >= {"onnxruntime fp32", "openvino f32"}
    left, right = reference_pair
    disp = run(path, nchw(left), nchw(right))[0, 0]
    err = np.abs(disp - np.load(FIXTURES / MANIFEST["variants"][variant]["expected_disparity"]))
    # 5e-3 px is at this fixture's float32 noise floor (see test_model); mean stays 1e-4.
    assert err.max() < 1e-2, err.max()
    assert err.mean() < 1e-4, err.mean()


@pytest.mark.parametrize("size", [(96, 96), (144, 48), (48, 192), (192, 240)])
def test_onnx_matches_torch_at_other_sizes(exported, size):
    model, path, _ = exported["paper"]
    left, right = synthetic_pair(np.random.default_rng(3), *size)
    got = run(path, left, right)
    with torch.no_grad():
        expected = model(torch.from_numpy(left), torch.from_numpy(right)).numpy()
    assert got.shape == (1, 1, *size)
    assert np.abs(got - expected).max() < 5e-3


def test_batch_of_two_equals_singles(exported):
    _, path, _ = exported["general"]
    rng = np.random.default_rng(5)
    pairs = [synthetic_pair(rng, 96, 144) for _ in range(2)]
    left = np.concatenate([p[0] for p in pairs])
    right = np.concatenate([p[1] for p in pairs])
    both = run(path, left, right)
    singles = np.concatenate([run(path, *p) for p in pairs])
    assert both.shape == (2, 1, 96, 144)
    assert np.abs(both - singles).max() < 5e-3
    assert np.abs(both - singles).mean() < 1e-4


def test_graph_contract_and_metadata(exported):
    model, path, _ = exported["paper"]
    proto = onnx.load(str(path))
    props = {p.key: p.value for p in proto.metadata_props}
    assert props[meta.VARIANT] == "custom"
    assert props[meta.MAX_DISP] == "96"
    assert props[meta.PAD_MULTIPLE] == "48"
    assert "RGB" in props[meta.INPUT] and "0..255" in props[meta.INPUT]
    assert props[meta.TRAINED] == "true" and props[meta.SOURCE_SHA256] == "abc"
    assert props[meta.PRECISION] == "fp32" and props[meta.WEIGHTS] == meta.FLOAT32_WEIGHTS
    info = meta.ModelInfo.from_props(props)
    assert info.regression == props[meta.REGRESSION] == "soft-argmax"  # the authors' by default
    assert info.config["channels_3d"] == [8, 16, 16, 32]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    inputs = {i.name: i.shape for i in session.get_inputs()}
    assert inputs == {"left": ["batch", 3, "height", "width"], "right": ["batch", 3, "height", "width"]}
    assert [(o.name, o.shape) for o in session.get_outputs()] == [("disparity", ["batch", 1, "height", "width"])]


def test_validation_error_is_typed(exported):
    _, path, _ = exported["paper"]
    other = load_checkpoint(FIXTURES / "general_small.pt", max_disp=REFERENCE_MAX_DISP)
    with pytest.raises(ExportValidationError) as info:
        verify_onnx(path, other, 5e-3, [(96, 144)])
    assert info.value.diff > 5e-3 and "96x144" in str(info.value) and "onnxruntime fp32" in str(info.value)


def test_fp32_check_allows_rare_near_ties_only():
    """One near-tie pixel moved by pixels passes (model v4 under OpenVINO f32), even by 70 px
    (model v16); more than NEAR_TIE_FRACTION of the pixels beyond the bound, or a mean of the
    other pixels beyond it, fails."""
    def check(diff):
        return ExportCheck.measure("openvino f32", (96, 144), diff, 5e-3, "max", 1e-4)

    diff = np.full((1, 1, 96, 144), 1e-4)
    diff[0, 0, 40, 70] = 1.39
    assert check(diff).failure() is None and 0 < check(diff).beyond <= NEAR_TIE_FRACTION
    spread = diff.copy()
    spread.flat[:: int(0.5 / NEAR_TIE_FRACTION)] = 0.01  # 28 more pixels (0.2 %), small moves
    failure = check(spread).failure()
    assert isinstance(failure, ExportValidationError) and failure.kind == "max"
    assert "0.21% of the pixels" in str(failure) and "96x144" in str(failure), str(failure)
    offset = np.full_like(diff, 6e-3)  # every pixel a little off: a wrong graph, not a tie
    assert check(offset).failure().kind == "mean"
    far_tie = np.full_like(diff, 1e-5)  # model v16: one tie between peaks 70 px apart
    far_tie[0, 0, 40, 70] = 69.6
    assert check(far_tie).mean_diff > 5e-3 and check(far_tie).failure() is None
    far_tie_and_offset = np.where(far_tie > 1, 69.6, 6e-3)  # the tie excused, not the offset
    assert check(far_tie_and_offset).failure().kind == "mean"
    half = ExportCheck.measure("openvino bf16", (96, 144), np.where(diff > 1, 1.39, 0.5), 1.92, "mean", 1e-4)
    assert half.failure() is None  # half-width engines are held to the mean only


def test_failed_validation_leaves_no_file(tmp_path, monkeypatch):
    import icvp_infer.export.onnx_export as ox

    model = build_model("tiny", max_disp=48)
    real_trace = ox._trace
    perturbed = build_model("tiny", max_disp=48)  # other random weights
    monkeypatch.setattr(ox, "_trace", lambda m, p, o, **kw: real_trace(perturbed, p, o, **kw))
    with pytest.raises(ExportValidationError):
        export_onnx(model, tmp_path / "x.onnx")
    assert list(tmp_path.iterdir()) == []


def test_fp16_export(tmp_path):
    model = load_checkpoint(FIXTURES / "paper_small.pt", max_disp=48)
    report = export_onnx(model, tmp_path / "h.onnx", fp16=True)
    assert report.precision == "fp16"
    assert all(c.kind == "mean" for c in report.checks if c.engine == "onnxruntime fp16")
    props = {p.key: p.value for p in onnx.load(str(tmp_path / "h.onnx")).metadata_props}
    assert props[meta.PRECISION] == "fp16" and props[meta.WEIGHTS] == meta.FLOAT16_WEIGHTS
    session = ort.InferenceSession(str(tmp_path / "h.onnx"), providers=["CPUExecutionProvider"])
    assert [v.type for v in session.get_inputs() + session.get_outputs()] == ["tensor(float)"] * 3


def test_fp16_export_of_a_windowed_regression_with_confidence(tmp_path):
    """The bundled model's graph options in half precision: the converter's mistyped casts are
    repaired and both outputs come back float32, checked on every engine like any export."""
    from icvp_infer import StereoMatcher
    from icvp_infer.export import GraphOptions

    model = load_checkpoint(FIXTURES / "paper_small.pt", max_disp=48,
                            options=GraphOptions(regression_window=4, confidence=True))
    report = export_onnx(model, tmp_path / "h.onnx", fp16=True)
    assert report.precision == "fp16" and {c.engine for c in report.checks} >= {"onnxruntime fp16",
                                                                                "onnxruntime fp16 confidence"}
    session = ort.InferenceSession(str(tmp_path / "h.onnx"), providers=["CPUExecutionProvider"])
    assert [v.type for v in session.get_inputs() + session.get_outputs()] == ["tensor(float)"] * 4
    weights = {t.data_type for t in onnx.load(str(tmp_path / "h.onnx")).graph.initializer}
    assert onnx.TensorProto.FLOAT16 in weights  # a half-precision body
    left, right = (sio.read_image(path) for path in (LEFT, RIGHT))
    with pytest.warns(RuntimeWarning, match="h.onnx is a half-precision graph, which is for GPUs: on a CPU"):
        half_matcher = StereoMatcher(tmp_path / "h.onnx", providers=["cpu"], confidence=True)
    export_onnx(model, tmp_path / "f.onnx", verify=False)  # checked by the other tests
    full_matcher = StereoMatcher(tmp_path / "f.onnx", providers=["cpu"], confidence=True)
    half, full = (m.match(left, right) for m in (half_matcher, full_matcher))
    assert np.abs(half.disparity - full.disparity).mean() < 0.1
    assert np.abs(half.confidence - full.confidence).mean() < 0.01

    # Its peak in a fresh process: within its memory rule, which is float32's scaled.
    from icvp_infer.benchmarks.bench import Model, Settings, measure
    from icvp_infer.memory import FP16_ONNXRUNTIME_FACTOR

    row = measure(Model("h", onnx=tmp_path / "h.onnx"), "ort-cpu", "384x768", Settings(runs=1, warmup=0), tmp_path)
    estimate, float32 = (m.estimate_memory_mb(384, 768) for m in (half_matcher, full_matcher))
    assert row.status == "ok" and float32 < estimate < float32 * FP16_ONNXRUNTIME_FACTOR
    assert row.memory_mb <= estimate, (row.memory_mb, estimate)


runner = CliRunner()


def test_float16_weights_export(tmp_path):
    """--float16-weights: every weight stored as float16 (about half the file), the graph in
    float32 equal to the rounded model to float32 precision on every engine; a checkpoint stored
    in float16 loads as any other."""
    from icvp_infer.export import float16_state_dict

    options = GraphOptions(regression_window=4, confidence=True)
    model = load_checkpoint(FIXTURES / "paper_small.pt", max_disp=48, options=options)
    half_pt = tmp_path / "half.pt"
    torch.save({"model_state_dict": float16_state_dict(model.state_dict())}, half_pt)
    out = tmp_path / "w16.onnx"
    result = runner.invoke(app, [str(half_pt), "--max-disp", "48", "--regression-window", "4", "--confidence",
                                 "--float16-weights", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "weights stored as float16" in result.output
    assert all(f"check {e} 96x144: |diff| max" in result.output for e in ("onnxruntime fp32", "openvino f32"))
    graph = onnx.load(str(out))
    floats = [t for t in graph.graph.initializer if t.data_type in (onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16)]
    stored = sum(int(np.prod(t.dims)) for t in floats if t.data_type == onnx.TensorProto.FLOAT16)
    assert stored >= sum(p.numel() for p in model.parameters())  # every weight (and BatchNorm statistic)
    props = {p.key: p.value for p in graph.metadata_props}
    assert props[meta.WEIGHTS] == meta.FLOAT16_WEIGHTS and props[meta.PRECISION] == "fp32"
    export_onnx(model, tmp_path / "w32.onnx", verify=False)
    assert out.stat().st_size < 0.6 * (tmp_path / "w32.onnx").stat().st_size

    rounded = load_checkpoint(half_pt, max_disp=48, options=options)
    left, right = synthetic_pair(np.random.default_rng(7), 144, 192)
    with torch.no_grad():
        expected = rounded(torch.from_numpy(left), torch.from_numpy(right))[0].numpy()
        unrounded = model(torch.from_numpy(left), torch.from_numpy(right))[0].numpy()
    got = run(out, left, right)
    assert np.abs(got - expected).max() < 5e-3
    assert 0 < np.abs(got - unrounded).mean() < 0.05  # the rounding moved it, a little


def test_cli_random_init(tmp_path):
    out = tmp_path / "tiny.onnx"
    result = runner.invoke(app, ["--random-init", "tiny", "--max-disp", "48", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "untrained" in result.output
    assert all(f"check {e} 96x144" in result.output for e in ("onnxruntime fp32", "openvino f32"))
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props[meta.TRAINED] == "false" and props[meta.VARIANT] == "tiny"


@pytest.mark.parametrize(
    "args, message",
    [
        (["{tmp}/missing.pt"], "checkpoint not found"),
        (["{tmp}/corrupt.pt"], "not a valid PyTorch file"),
        ([str(FIXTURES.parents[1] / "icvp_infer" / "models" / "icvp_small_synthetic.onnx")],
         "is an ONNX graph, not a PyTorch checkpoint"),
        ([str(FIXTURES / "paper_small.pt"), "--variant", "general"],
         "does not fit ICVP 'general' (the file is no preset; variant auto infers its configuration): "),
        ([str(FIXTURES.parents[1] / "icvp_infer" / "models" / "icvp_small_synthetic.pt"), "--variant", "tiny"],
         "does not fit ICVP 'tiny' (the file is the 'small' preset): 363 mis-shaped: "),
        ([str(FIXTURES / "paper_small.pt"), "--max-disp", "100"], "multiple of 48"),
        ([str(FIXTURES / "paper_small.pt"), "--max-disp", "48", "--regression-window", "48"],
         "--regression-window must be in [0, 48)"),
        ([str(FIXTURES / "paper_small.pt"), "-o", "{tmp}/no/such/dir/m.onnx"], "does not exist"),
        ([str(FIXTURES / "paper_small.pt"), "-o", "{tmp}"], "must end in .onnx"),
        ([str(FIXTURES / "paper_small.pt"), "-o", "{tmp}/adir.onnx"], "it is a folder"),
        (["--random-init", "tiny", "-o", str(FIXTURES.parents[1] / "icvp_infer" / "models" / DEFAULT_MODEL_NAME)],
         "is a model shipped with the package: refusing to overwrite it"),
        ([], "give a CHECKPOINT or --random-init"),
        (["--random-init", "tiny", "--variant", "paper"], "--variant is about a CHECKPOINT; --random-init names"),
        (["--random-init", "tiny", "--trust-checkpoint"], "--trust-checkpoint is about a CHECKPOINT"),
        (["--random-init", "tiny", "--no-verify", "--tolerance", "0.1"], "--tolerance is the validation's"),
        (["--variant", "huge"], "huge"),
        (["--random-init", "tiny", "--fp16", "--float16-weights"], "--fp16 stores the weights in float16 already"),
    ],
)
def test_cli_errors(tmp_path, args, message):
    (tmp_path / "corrupt.pt").write_bytes(b"\x00garbage")
    (tmp_path / "adir.onnx").mkdir()
    args = [a.format(tmp=tmp_path) for a in args]
    if "-o" not in args:
        args += ["-o", str(tmp_path / "out.onnx")]
    result = runner.invoke(app, args)
    assert result.exit_code != 0
    assert message in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "out.onnx").exists()
    assert not list(tmp_path.glob(".icvp-export-*"))


def test_cli_export_beyond_memory_is_refused_before_tracing(tmp_path, monkeypatch):
    """A mistyped --max-disp (4800 for 480) would take about 35 GB; it is refused at once, with
    the largest max disparity that fits, and nothing is written."""
    from icvp_infer.export import onnx_export

    monkeypatch.setattr(onnx_export, "available_mb", lambda: 4000.0)
    monkeypatch.setattr(onnx_export, "_trace", lambda *a: pytest.fail("traced"))
    result = runner.invoke(app, [str(FIXTURES / "paper_small.pt"), "--max-disp", "4800",
                                 "-o", str(tmp_path / "m.onnx")])
    assert result.exit_code == 1 and "Traceback" not in result.output
    fits = int(result.output.split("max disparity ")[-1].split()[0])
    assert "at max disparity 4800 needs about" in result.output and "4000 MB available" in result.output
    preset = result.output.split("exporting the ")[1].split()[0]
    assert onnx_export.export_memory_mb(preset, fits) <= 4000 < onnx_export.export_memory_mb(preset, fits + 48)
    assert list(tmp_path.iterdir()) == []


def test_export_memory_rule_covers_a_measured_export(tmp_path):
    """The rule holds off its measured points: the peak of a real export (the tiny preset, max
    disparity 96, in a fresh process) is more than half its estimate and at most 1.5 times it.
    On the EPYC that measured the rule: 956-1122 MB over seven runs against 972 MB. The slack is
    for other CPUs: where bf16 is native, validation compiles one more engine (OpenVINO bf16).
    A rule off by 2x, or a peak read from the wrong process, fails."""
    # VmHWM, not ru_maxrss: a forked child's ru_maxrss keeps its parent's (pytest's) peak across exec.
    code = ("import sys; from icvp_infer.export import build_model, export_onnx; "
            "export_onnx(build_model('tiny', max_disp=96), sys.argv[1], trained=False); "
            "print(next(int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmHWM')) / 1024)")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "t.onnx")], capture_output=True, text=True,
                          check=True)
    from icvp_infer.export.onnx_export import export_memory_mb

    peak, estimate = float(proc.stdout.split()[-1]), export_memory_mb("tiny", 96)
    assert 0.5 * estimate < peak <= 1.5 * estimate, (peak, estimate)


def test_console_script_usage_error_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "icvp_infer.cli.export", "--variant", "huge", "-o",
                           str(tmp_path / "m.onnx")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0
    assert proc.stderr.startswith("icvp-export: error: Invalid value for '--variant'")
    assert "huge" in proc.stderr


def test_console_script_one_line_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "icvp_infer.cli.export", str(tmp_path / "x.pt"),
                           "-o", str(tmp_path / "m.onnx")], capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0
    assert proc.stderr.startswith("icvp-export: error: checkpoint not found")


def test_windowed_regression_export(tmp_path):
    """--regression-window: exported, validated against torch with the same window, recorded."""
    out = tmp_path / "w.onnx"
    result = runner.invoke(app, [str(FIXTURES / "paper_small.pt"), "--max-disp", "48", "--regression-window", "4",
                                 "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "soft-argmax within 4 px of the argmax" in result.output
    assert all(f"check {e} 96x144" in result.output for e in ("onnxruntime fp32", "openvino f32"))
    info = meta.ModelInfo.from_props({p.key: p.value for p in onnx.load(str(out)).metadata_props})
    assert info.regression == "soft-argmax within 4 px of the argmax"
    model = load_checkpoint(FIXTURES / "paper_small.pt", max_disp=48, options=GraphOptions(regression_window=4))
    left, right = synthetic_pair(np.random.default_rng(5), 144, 192)
    with torch.no_grad():
        expected = model(torch.from_numpy(left), torch.from_numpy(right)).numpy()
        authors = load_checkpoint(FIXTURES / "paper_small.pt", max_disp=48)(torch.from_numpy(left),
                                                                            torch.from_numpy(right)).numpy()
    got = run(out, left, right)
    assert np.abs(got - expected).max() < 5e-3
    assert np.abs(got - authors).max() > 0.1  # not the authors' regression


def test_tools_without_torch_name_the_export_extra(monkeypatch, tmp_path):
    """The runtime installs without torch (``pip install icvp-infer``): icvp-export, and
    icvp-bench rows that export or run torch, then say which extra to install, before any work."""
    import importlib.util

    from icvp_infer.cli.bench import app as bench_app

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    r = runner.invoke(app, ["--random-init", "tiny", "-o", str(tmp_path / "t.onnx")])
    assert r.exit_code == 1
    assert 'icvp-export needs torch (the export extra): pip install "icvp-infer[export]"' in r.output
    r = runner.invoke(bench_app, ["--variant", "tiny", "--backend", "default", "--backend", "torch-authors"])
    assert r.exit_code == 1 and "--variant tiny and --backend torch-authors need torch (the export extra)" in r.output
    assert "or measure an exported PATH.onnx on the engine backends" in r.output and not list(tmp_path.iterdir())
