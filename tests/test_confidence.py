"""The confidence output: exported and validated against PyTorch, run by StereoMatcher (padding,
resizing, thresholds), written by icvp-infer, refused where the graph has none."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from icvp_infer import InputError, StereoMatcher
from icvp_infer import io as sio
from icvp_infer.errors import UsageError
from icvp_infer.runtime import check_match_options

from .conftest import FIXTURES, LEFT, REFERENCE_MAX_DISP, RIGHT, invoke_infer, write_rgb

torch = pytest.importorskip("torch")
from icvp_infer.export import GraphOptions, load_checkpoint  # noqa: E402

WINDOW = 4


def torch_outputs(model, left_rgb: np.ndarray, right_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = [torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).permute(2, 0, 1)[None]
         for x in (left_rgb, right_rgb)]
    with torch.no_grad():
        disparity, confidence = model(*t)
    return disparity[0, 0].numpy(), confidence[0, 0].numpy()


@pytest.fixture(scope="module")
def torch_model():
    """The network of conftest's ``confidence_export``, in PyTorch."""
    return load_checkpoint(FIXTURES / "paper_small.pt", max_disp=REFERENCE_MAX_DISP,
                           options=GraphOptions(regression_window=WINDOW, confidence=True))


@pytest.fixture(scope="module")
def matcher(confidence_export):
    return StereoMatcher(confidence_export.path, providers=["cpu"], confidence=True)


def test_export_checks_and_records_the_confidence(confidence_export):
    import onnx
    import onnxruntime as ort

    report = confidence_export
    path = report.path
    labels = [c.engine for c in report.checks]
    assert "onnxruntime fp32 confidence" in labels and "onnxruntime fp32" in labels
    full_width = [c for c in report.checks if c.engine.endswith("confidence") and c.kind == "max"]
    assert full_width and all(c.max_diff < 1e-3 for c in full_width)
    # OpenVINO bf16, where the CPU computes it natively: checked on the mean (a few pixels flip).
    assert all(c.mean_diff <= c.bound for c in report.checks if c.kind == "mean")
    assert "|diff| max" in report.summary() and "confidence 96x144" in report.summary()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [o.name for o in session.get_outputs()] == ["disparity", "confidence"]
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert "confidence: float32 (N, 1, H, W)" in props["icvp.output"]
    assert json.loads(props["icvp.options"])["confidence"] is True


@pytest.mark.parametrize("size", [(96, 144), (70, 100)])
def test_confidence_matches_torch_through_padding(matcher, torch_model, reference_pair, size):
    left, right = (img[: size[0], : size[1]] for img in reference_pair)
    pred = matcher.match(left, right)
    pad = [np.pad(x, ((0, 96 - size[0]), (0, 144 - size[1]), (0, 0)), mode="edge") for x in (left, right)]
    disparity, confidence = torch_outputs(torch_model, *pad)
    assert pred.confidence.shape == size and pred.confidence.dtype == np.float32
    assert np.abs(pred.confidence - confidence[: size[0], : size[1]]).max() < 1e-4
    assert np.abs(pred.disparity - disparity[: size[0], : size[1]]).max() < 5e-3
    assert 0 < pred.confidence.min() and pred.confidence.max() <= 1
    assert pred.valid.all()  # no threshold: every pixel stays


def test_min_confidence_invalidates_the_unsure_pixels(matcher, reference_pair):
    plain = matcher.match(*reference_pair)
    threshold = float(np.median(plain.confidence))  # half the pixels either side
    pred = matcher.match(*reference_pair, min_confidence=threshold)
    assert np.array_equal(pred.valid, plain.confidence >= threshold)
    assert 0.3 < pred.valid.mean() < 0.7
    assert np.isinf(pred.disparity[~pred.valid]).all()
    assert np.array_equal(pred.disparity[pred.valid], plain.disparity[pred.valid])
    assert np.array_equal(pred.confidence, plain.confidence)  # kept where invalid too
    both = matcher.match(*reference_pair, min_confidence=threshold, lr_check=1.0)
    checked = matcher.match(*reference_pair, lr_check=1.0)
    assert np.array_equal(both.valid, checked.valid & (checked.confidence >= threshold))
    assert matcher.match(*reference_pair, min_confidence=0.0).valid.all()


def test_confidence_comes_back_at_the_input_size(matcher, reference_pair):
    pred = matcher.match(*reference_pair, scale=0.5)
    assert pred.confidence.shape == pred.disparity.shape == (96, 144)
    assert 0 <= pred.confidence.min() and pred.confidence.max() <= 1


def test_a_graph_without_confidence_says_so(reference_onnx, reference_pair):
    with pytest.raises(UsageError, match=r"paper.onnx has no confidence output \(export one with icvp-export"):
        StereoMatcher(reference_onnx["paper"], providers=["cpu"], confidence=True)
    m = StereoMatcher(reference_onnx["paper"], providers=["cpu"])
    assert m.match(*reference_pair).confidence is None


@pytest.mark.parametrize("provider", ["openvino", "cpu"])
def test_the_confidence_is_computed_only_when_asked_for(confidence_export, reference_pair, provider):
    """Without confidence=True OpenVINO compiles the graph without the confidence output (which
    costs it time and a little memory); asked for, both engines give the same values."""
    pytest.importorskip("openvino") if provider == "openvino" else None
    plain = StereoMatcher(confidence_export.path, providers=[provider], precision="f32")  # as asked, below
    assert plain._engine.fetched == ["disparity"] and plain.match(*reference_pair).confidence is None
    with pytest.raises(UsageError, match=r"min_confidence needs the confidence: StereoMatcher\(..., confidence=True\)"):
        plain.match(*reference_pair, min_confidence=0.5)
    asked = StereoMatcher(confidence_export.path, providers=[provider], confidence=True, precision="f32")
    assert asked._engine.fetched == ["disparity", "confidence"]
    reference = StereoMatcher(confidence_export.path, providers=["cpu"], confidence=True)
    reference = reference.match(*reference_pair).confidence
    assert np.abs(asked.match(*reference_pair).confidence - reference).max() < 1e-4
    if provider == "openvino":
        from icvp_infer.memory import CONFIDENCE_MB

        fixed, per_mpx = CONFIDENCE_MB["openvino"]
        for size in ((576, 960), (1152, 1920)):  # grows with the image
            extra = asked.estimate_memory_mb(*size) - plain.estimate_memory_mb(*size)
            assert extra == pytest.approx(fixed + per_mpx * size[0] * size[1] / 1e6) and extra > fixed > 0


@pytest.mark.parametrize("value, error", [(1.5, InputError), (-0.1, InputError), ("0.5", TypeError)])
def test_min_confidence_outside_0_1_is_refused(value, error):
    with pytest.raises(error, match="min_confidence must be"):
        check_match_options(min_confidence=value)


def test_graph_option_needs_a_window():
    with pytest.raises(ValueError, match="regression window > 0"):
        GraphOptions(confidence=True)


@pytest.mark.parametrize("suffix", [".pfm", ".npy", ".png"])
def test_confidence_files_read_back(tmp_path, suffix):
    values = np.linspace(0.01, 1.0, 12, dtype=np.float32).reshape(3, 4)
    path = tmp_path / f"c{suffix}"
    sio.write_confidence(path, values)
    if suffix == ".png":
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.max() == 65535
        back = raw / sio.CONFIDENCE_PNG_SCALE
        assert np.abs(back - values).max() <= 0.5 / 65535 + 1e-7
    else:
        back = sio.read_pfm(path) if suffix == ".pfm" else np.load(path)
        assert np.array_equal(back, values)
    with pytest.raises(sio.ImageError, match="unknown confidence format .tif"):
        sio.write_confidence(tmp_path / "c.tif", values)


def test_cli_writes_the_confidence_and_thresholds(confidence_export, tmp_path):
    model = confidence_export.path
    r = invoke_infer(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--confidence", tmp_path / "c.pfm",
                     "--min-confidence", "0.9", "--mask", tmp_path / "m.png")
    assert r.exit_code == 0, r.output
    confidence = sio.read_pfm(tmp_path / "c.pfm")
    disparity = sio.read_pfm(tmp_path / "d.pfm")
    mask = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED) > 0
    assert confidence.shape == (96, 144) and np.array_equal(mask, confidence >= 0.9)
    assert np.array_equal(np.isfinite(disparity), mask)


def test_cli_batch_writes_one_confidence_per_pair(confidence_export, tmp_path, reference_pair):
    for side, img in zip(("left", "right"), reference_pair):
        (tmp_path / side).mkdir()
        for name in ("a", "b"):
            write_rgb(tmp_path / side / f"{name}.png", img)
    r = invoke_infer(tmp_path / "left", tmp_path / "right", "-o", tmp_path / "out", "--model", confidence_export.path,
                     "--confidence", tmp_path / "conf")
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "conf").iterdir()) == ["a.pfm", "b.pfm"]
    assert sio.read_pfm(tmp_path / "conf" / "a.pfm").shape == (96, 144)


@pytest.mark.parametrize("args, message", [
    (["--confidence", "{tmp}/c.pfm"], "--confidence: paper.onnx has no confidence output (export one with"),
    (["--min-confidence", "0.5"], "--min-confidence: paper.onnx has no confidence output"),
    (["--min-confidence", "1.5"], "expected a number from 0 to 1"),
    (["--confidence", "{tmp}/c.jpg"], "unknown confidence format '.jpg'"),
])
def test_cli_refuses_what_the_model_cannot_give(reference_onnx, tmp_path, args, message):
    args = [a.format(tmp=tmp_path) for a in args]
    r = invoke_infer(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", reference_onnx["paper"], *args)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_export_cli_needs_a_window_for_the_confidence(tmp_path):
    from icvp_infer.cli.export import app

    r = CliRunner().invoke(app, [str(FIXTURES / "paper_small.pt"), "--max-disp", "48", "--confidence",
                                 "-o", str(tmp_path / "m.onnx")])
    assert r.exit_code == 2 and "--confidence is the probability within the regression window" in r.output
    assert not (tmp_path / "m.onnx").exists()


def test_eval_min_confidence_needs_the_output(reference_onnx, tmp_path):
    from icvp_infer.cli.evaluate import app

    scene = tmp_path / "data" / "a"
    scene.mkdir(parents=True)
    for name in ("left.png", "right.png"):
        (scene / name).write_bytes((FIXTURES / name).read_bytes())
    sio.write_pfm(scene / "disp.pfm", np.full((96, 144), 5.0, np.float32))
    r = CliRunner().invoke(app, ["--dataset", "folder", "--root", str(tmp_path / "data"), "--model",
                                 str(reference_onnx["paper"]), "--min-confidence", "0.5"])
    assert r.exit_code == 2 and "--min-confidence: paper.onnx has no confidence output" in r.output
