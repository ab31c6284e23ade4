"""Precision int8: the 3D network's top level in int8 on OpenVINO, from a graph's calibrated
scales (``icvp_infer.int8``, ``icvp-export --int8-calibration``)."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from icvp_infer import StereoMatcher, backends
from icvp_infer import metadata as meta
from icvp_infer.errors import ModelError, UsageError
from icvp_infer.int8 import Int8Conv, Int8Table, quantize_top_level
from icvp_infer.memory import engine_key
from icvp_infer.models import bundled_model

from .conftest import LEFT, RIGHT, write_rgb

runner = CliRunner()


def moved_share(a: np.ndarray, b: np.ndarray) -> float:
    """% of the pixels that differ by more than 1 px."""
    return float(np.mean(np.abs(a - b) > 1)) * 100


def test_the_bundled_model_runs_its_top_level_in_int8_where_the_cpu_has_no_bf16(monkeypatch, reference_pair):
    """On a CPU without native bf16 ``auto`` runs the calibrated bundled model in int8, close to
    float32; ``f32`` stays the exported graph exactly, and with native bf16 ``auto`` is bf16."""
    table = Int8Table.from_props(StereoMatcher(bundled_model(), precision="f32")._engine.props)
    assert table is not None and len(table.convs) == 24 and "generated" in table.source
    monkeypatch.setattr(backends, "cpu_has_native_bf16", lambda: False)
    int8, exact = StereoMatcher(), StereoMatcher(precision="f32")
    assert int8.precision == "int8" and int8.describe() == "openvino (OpenVINO CPU), int8"
    left, right = reference_pair
    quantized, plain = int8.predict(left, right), exact.predict(left, right)
    assert exact.precision == "f32" and int8.precision == "int8"  # read back after a pair: int8 stays said
    assert 0 < moved_share(quantized, plain) < 5 and np.abs(quantized - plain).mean() < 0.5
    convs = {op.get_friendly_name().removesuffix("/WithoutBiases"): op for op in int8._engine.model.get_ordered_ops()
             if op.get_type_name() in ("Convolution", "ConvolutionBackpropData")}
    for name in table.convs:  # each conv's input and weights quantized
        assert [convs[name].input_value(k).get_node().get_type_name() for k in (0, 1)] == ["FakeQuantize"] * 2
    assert not any(op.get_type_name() == "FakeQuantize" for op in exact._engine.model.get_ordered_ops())
    assert int8._engine.cache_key((1, 3, 96, 144)) != exact._engine.cache_key((1, 3, 96, 144))
    monkeypatch.setattr(backends, "cpu_has_native_bf16", lambda: True)
    assert StereoMatcher().precision == "bf16"


def test_int8_runs_under_the_f32_memory_rule():
    assert engine_key("openvino", "int8") == "openvino-f32" == engine_key("openvino", "f32")


def test_int8_needs_a_calibrated_graph_and_openvino(reference_onnx, monkeypatch):
    """A graph without scales is refused int8, and ``auto`` runs it in f32 where bf16 is not native."""
    with pytest.raises(UsageError, match="precision int8 needs a graph calibrated for it: general.onnx is not"):
        StereoMatcher(reference_onnx["general"], providers=["openvino"], precision="int8")
    with pytest.raises(UsageError, match="precision int8 needs the openvino provider"):
        backends.check_providers(["cpu"], "int8")
    monkeypatch.setattr(backends, "cpu_has_native_bf16", lambda: False)
    assert StereoMatcher(reference_onnx["general"], providers=["openvino"]).precision == "f32"

    from icvp_infer.cli.infer import app

    r = runner.invoke(app, [LEFT, RIGHT, "-o", "d.pfm", "--model", str(reference_onnx["general"]),
                            "--precision", "int8"])
    assert r.exit_code != 0 and "precision int8 needs a graph calibrated for it" in r.output, r.output
    assert "Traceback" not in r.output


def test_a_malformed_or_mismatched_table_is_a_model_error(reference_onnx):
    with pytest.raises(ModelError, match="malformed icvp.int8_top metadata"):
        Int8Table.from_props({meta.INT8_TOP: '{"convs": {"a": {"input": 1}}}'})
    assert Int8Table.from_props({}) is None
    model = StereoMatcher(reference_onnx["general"], providers=["openvino"], precision="f32")._engine.model
    stray = Int8Table({"/model/no/such/Conv": Int8Conv(0.1, (0.01,), 0)}, "test")
    with pytest.raises(ModelError, match="names 1 convolution.* the graph does not have, e.g. /model/no/such/Conv"):
        quantize_top_level(model, stray)


def test_export_calibrates_a_graph_for_int8(tmp_path, reference_pair):
    """``export_onnx(int8_calibration=...)``: the top level's scales in the metadata (weights
    per output channel), the int8 path checked against PyTorch with the others, and run."""
    import onnx

    from icvp_infer.export import GraphOptions, build_model, export_onnx
    from icvp_infer.export.int8 import top_level_convs

    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    model = build_model("tiny", max_disp=48, options=GraphOptions(regression_window=4))
    path = tmp_path / "tiny_int8.onnx"
    left, right = reference_pair
    report = export_onnx(model, path, int8_calibration=[(left, right), (right[:, ::-1], left[:, ::-1])],
                         int8_source="the test pair")
    graph = onnx.load(str(path))
    table = Int8Table.from_props({p.key: p.value for p in graph.metadata_props})
    names = top_level_convs(graph)
    assert sorted(table.convs) == sorted(names) and len(names) >= 8
    assert table.source == "the test pair; 2 pairs"
    assert all(c.input > 0 and all(s > 0 for s in c.weight) for c in table.convs.values())
    transposed = [c for n, c in table.convs.items() if "decoder3d_ups" in n]
    assert transposed and all(c.axis == 1 and len(c.weight) > 1 for c in transposed)
    assert "int8 top level: " in report.summary() and "calibrated on the test pair; 2 pairs" in report.int8
    assert any(c.engine == "openvino int8" for c in report.checks)
    d = StereoMatcher(path, providers=["openvino"], precision="int8").predict(left, right)
    assert d.shape == left.shape[:2] and np.isfinite(d).all()


def test_cli_int8_calibration(tmp_path, reference_pair):
    """``icvp-export --int8-calibration LEFT RIGHT`` (folders or globs), and its bad input."""
    import onnx

    from icvp_infer.cli.export import app

    for side, image in (("L", reference_pair[0]), ("R", reference_pair[1])):
        (tmp_path / side).mkdir()
        write_rgb(tmp_path / side / "a.png", image)
    out = tmp_path / "m.onnx"
    r = runner.invoke(app, ["--random-init", "tiny", "--max-disp", "48", "--regression-window", "4", "-o", str(out),
                            "--int8-calibration", str(tmp_path / "L"), str(tmp_path / "R")])
    assert r.exit_code == 0, r.output
    assert f"calibrated on {tmp_path / 'L'} + {tmp_path / 'R'}; 1 pair;" in r.output
    assert any(p.key == meta.INT8_TOP for p in onnx.load(str(out)).metadata_props)
    (tmp_path / "E").mkdir()
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "a.png").write_bytes(b"not an image")
    for extra, code, message in [
        ([str(tmp_path / "E"), str(tmp_path / "R")], 2, "--int8-calibration: no image pairs found"),
        ([str(tmp_path / "bad"), str(tmp_path / "R")], 1, "--int8-calibration: cannot decode image"),
        ([str(tmp_path / "L"), str(tmp_path / "R"), "--fp16"], 2, "--int8-calibration is for the float32 graph"),
    ]:
        bad = tmp_path / "bad.onnx"
        r = runner.invoke(app, ["--random-init", "tiny", "--max-disp", "48", "-o", str(bad),
                                "--int8-calibration", *extra])
        assert r.exit_code == code and message in r.output and "Traceback" not in r.output, r.output
        assert not bad.exists()
