"""StereoMatcher: padding, channel order, resizing, left-right check, formats, providers."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from icvp_infer import InputError, ModelError, ProviderUnavailableError, StereoMatcher, left_right_consistent
from icvp_infer import io as sio
from icvp_infer.runtime import Padding
from icvp_infer.views import LUMA_WEIGHTS

from .conftest import FIXTURES, write_rgb

torch = pytest.importorskip("torch")
from icvp_infer.export import load_checkpoint  # noqa: E402


@pytest.fixture(scope="module")
def matcher(reference_onnx):
    return StereoMatcher(reference_onnx["paper"], providers=["cpu"])


@pytest.fixture(scope="module")
def torch_model():
    return load_checkpoint(FIXTURES / "paper_small.pt", max_disp=96)


def torch_disp(model, left_rgb, right_rgb):
    t = [torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).permute(2, 0, 1)[None]
         for x in (left_rgb, right_rgb)]
    with torch.no_grad():
        return model(*t)[0, 0].numpy()


def test_import_does_not_load_torch():
    code = "import sys, icvp_infer; from icvp_infer import StereoMatcher; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_metadata_drives_padding(matcher):
    assert matcher.info.pad_multiple == 48 and matcher.max_disp == 96
    assert matcher.providers == ["CPUExecutionProvider"]


def test_rgb_matches_torch_and_bgr_differs(matcher, torch_model, reference_pair):
    left, right = reference_pair  # RGB, 96x144: no padding needed
    rgb = matcher.predict(left, right)
    bgr = matcher.predict(left[:, :, ::-1], right[:, :, ::-1])
    expected = torch_disp(torch_model, left, right)
    assert np.abs(rgb - expected).max() < 5e-3
    assert np.abs(bgr - expected).mean() > 0.1
    from_files = matcher.match_files(FIXTURES / "left.png", FIXTURES / "right.png").disparity
    assert np.array_equal(from_files, rgb)


@pytest.mark.parametrize("size", [(70, 100), (96, 97), (49, 143)])
def test_odd_sizes_pad_right_bottom_and_crop(matcher, torch_model, reference_pair, size):
    h, w = size
    left, right = (img[:h, :w].astype(np.float32) for img in reference_pair)
    disp = matcher.predict(left, right)
    assert disp.shape == (h, w) and disp.dtype == np.float32 and np.isfinite(disp).all()
    ph, pw = -(-h // 48) * 48, -(-w // 48) * 48
    pad = lambda x: np.pad(x, ((0, ph - h), (0, pw - w), (0, 0)), mode="edge")  # noqa: E731
    expected = torch_disp(torch_model, pad(left), pad(right))[:h, :w]
    assert np.abs(disp - expected).max() < 5e-3


def test_grey_rgba_uint16_inputs(matcher, reference_pair):
    left, right = reference_pair
    grey = [x.mean(axis=2).astype(np.uint8) for x in (left, right)]
    via_grey = matcher.predict(*grey)
    via_rgb = matcher.predict(*[np.repeat(g[:, :, None], 3, 2) for g in grey])
    assert np.array_equal(via_grey, via_rgb)
    rgba = [np.concatenate([x, np.full(x.shape[:2] + (1,), 255, np.uint8)], 2) for x in (left, right)]
    assert np.array_equal(matcher.predict(*rgba), matcher.predict(left, right))
    u16 = [x.astype(np.uint16) * 257 for x in (left, right)]
    assert np.abs(matcher.predict(*u16) - matcher.predict(left, right)).max() < 1e-3


@pytest.mark.parametrize("grey_side", ["left", "right"])
def test_a_grey_view_beside_a_colour_one_is_matched_in_grey(matcher, reference_pair, grey_side):
    """One grey and one colour view (a mono and a colour camera): the colour one is matched as
    its luma, with a warning; a grey view stored as three equal channels counts as grey."""
    import warnings

    left, right = reference_pair
    luma = lambda x: (x.astype(np.float32) @ LUMA_WEIGHTS).round().astype(np.uint8)  # noqa: E731
    grey_left, grey_right = luma(left), luma(right)
    mixed = (grey_left, right) if grey_side == "left" else (left, np.repeat(grey_right[:, :, None], 3, 2))
    with pytest.warns(RuntimeWarning, match=f"the {grey_side} view is grey and the other colour: both are matched"):
        disp = matcher.predict(*mixed)
    as_grey = (grey_left, right.astype(np.float32) @ LUMA_WEIGHTS) if grey_side == "left" else \
        (left.astype(np.float32) @ LUMA_WEIGHTS, grey_right)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert np.array_equal(disp, matcher.predict(*as_grey))
        assert np.abs(disp - matcher.predict(left, right)).mean() > 0.01  # nor is it the colour pair's result
    assert not [w for w in seen if "view is grey" in str(w.message)]  # both grey, and both colour: no warning


def test_a_12_bit_cameras_16_bit_views_are_scaled_by_their_bit_depth(matcher, reference_pair):
    """A uint16 pair whose values all fit 12 bits is matched as 0..4095, with a warning; a pair
    that uses the 16 bits, or whose views are not both uint16, as before."""
    import warnings

    twelve = [np.round(x / 255 * 4095).astype(np.uint16) for x in reference_pair]
    with pytest.warns(RuntimeWarning, match="16-bit views with values below 2\\^12: taken as a 12-bit camera's"):
        disp = matcher.predict(*twelve)
    scaled = [(x.astype(np.float32) / 257.0) * np.float32(65535 / 4095) for x in twelve]  # as the runtime scales
    full = [x.astype(np.uint16) * 257 for x in reference_pair]
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert np.array_equal(disp, matcher.predict(*scaled))
        assert np.abs(disp - matcher.predict(*full)).mean() < 0.05  # the same scene at 8 against 12 bits
        matcher.predict(twelve[0], full[1])  # the pair's values do not all fit 12 bits
    assert not [w for w in seen if "16-bit views" in str(w.message)]


def test_resize_rescales_disparity(matcher, reference_pair):
    import cv2

    left, right = (x.astype(np.float32) for x in reference_pair)
    full = matcher.match(left, right, scale=0.5).disparity
    half = matcher.predict(*(cv2.resize(x, (72, 48), interpolation=cv2.INTER_AREA) for x in (left, right)))
    expected = cv2.resize(half, (144, 96), interpolation=cv2.INTER_LINEAR) * 2.0
    assert full.shape == (96, 144)
    assert np.abs(full - expected).max() < 1e-3
    by_size = matcher.match(left, right, size=(48, 72)).disparity
    assert np.array_equal(by_size, full)


def test_warm_up_compiles_the_size_a_camera_will_send(reference_onnx, reference_pair):
    """OpenVINO compiles per input shape: after ``warm_up(H, W)`` the graph for that padded
    shape (two pairs with the left-right check) is compiled, and real pairs of that size match
    as they would without the warm-up."""
    left, right = reference_pair
    h, w = left.shape[:2]
    cold = StereoMatcher(reference_onnx["general"], providers=["openvino"], precision="f32")
    warm = StereoMatcher(reference_onnx["general"], providers=["openvino"], precision="f32")
    assert warm.warm_up(h - 5, w - 7, lr_check=1.0) > 0
    padded = (2, 3, *Padding(h - 5, w - 7, warm.info.pad_multiple).padded)
    assert list(warm._engine._compiled) == [padded]
    with pytest.warns(RuntimeWarning, match="--scale auto would match it at 0.75"):  # max disparity 96 here
        real = warm.match(left[:-5, :-7], right[:-5, :-7], lr_check=1.0)  # its reach check's probe is not kept
    assert list(warm._engine._compiled) == [padded]  # no second compilation
    assert np.array_equal(real.disparity, cold.match(left[:-5, :-7], right[:-5, :-7], scale=1.0,
                                                     lr_check=1.0).disparity)
    with pytest.raises(InputError, match="smaller than 48x48"):
        warm.warm_up(20, 640)
    with pytest.raises(InputError, match="warm_up needs a positive height and width in px, got 480.0x640"):
        warm.warm_up(480.0, 640)


def test_input_errors(matcher, reference_pair):
    left, right = reference_pair
    with pytest.raises(InputError, match="differ in size"):
        matcher.predict(left, right[:, :-1])
    with pytest.raises(InputError, match="either scale or size"):
        matcher.match(left, right, scale=0.5, size=(48, 48))
    for threshold in (-1.0, float("nan")):
        with pytest.raises(InputError, match="lr_check must be a threshold of at least 0 px"):
            matcher.match(left, right, lr_check=threshold)


@pytest.mark.parametrize("threads", [0, -1, 1.5])
def test_thread_count_below_one_is_refused(reference_onnx, threads):
    with pytest.raises(ValueError, match="threads must be None"):
        StereoMatcher(reference_onnx["general"], threads=threads)


def layered_disparity(h=40, w=120, bg=10.0, fg=30.0, x0=60, x1=90):
    """Exact left and right disparity maps of a fronto-parallel square in front of a wall."""
    left = np.full((h, w), bg, np.float32)
    left[10:30, x0:x1] = fg
    right = np.full((h, w), bg, np.float32)
    right[10:30, int(x0 - fg): int(x1 - fg)] = fg
    return left, right


def test_left_right_check_marks_occlusion():
    left, right = layered_disparity()
    valid = left_right_consistent(left, right, threshold=1.0)
    # Wall pixels just left of the square are hidden behind it in the right view:
    # x in [x0 - fg + bg, x0) = [40, 60) on rows 10..29.
    assert not valid[10:30, 40:60].any()
    assert valid[10:30, 61:90].all() and valid[:10, 10:].all() and valid[30:, 10:].all()
    # Matches that fall outside the right image are invalid too.
    assert not valid[:, :10].any()


def test_lr_check_runs_through_the_model(matcher, reference_pair):
    pred = matcher.match(*reference_pair, lr_check=1.0)
    assert pred.valid.shape == (96, 144) and pred.valid.dtype == bool
    assert np.isinf(pred.disparity[~pred.valid]).all()
    assert np.isfinite(pred.disparity[pred.valid]).all()
    plain = matcher.predict(*reference_pair)
    assert np.abs(pred.disparity[pred.valid] - plain[pred.valid]).max() < 5e-3  # batch of 2 vs 1


def test_provider_fallback_is_loud(reference_onnx):
    with pytest.warns(RuntimeWarning, match="CUDAExecutionProvider not available.*running on CPUExecutionProvider"):
        m = StereoMatcher(reference_onnx["paper"], providers=("cuda", "cpu"))
    assert m.providers == ["CPUExecutionProvider"]
    with pytest.raises(ProviderUnavailableError):
        StereoMatcher(reference_onnx["paper"], providers=("cuda",), strict_providers=True)


def test_model_errors(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    with pytest.raises(ModelError, match="not found"):
        StereoMatcher(tmp_path / "none.onnx")
    with pytest.raises(ModelError, match="model is not a file"):
        StereoMatcher(tmp_path)
    with pytest.raises(ModelError, match="is a PyTorch checkpoint, not an ONNX graph"):
        StereoMatcher(FIXTURES / "paper_small.pt")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not onnx at all")
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        StereoMatcher(junk)
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    other = tmp_path / "other.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(other))
    with pytest.raises(ModelError, match="not an ICVP graph"):
        StereoMatcher(other)


def test_pfm_roundtrip_and_layout(tmp_path):
    disp = np.arange(12, dtype=np.float32).reshape(3, 4)
    disp[0, 0] = np.inf
    path = tmp_path / "d.pfm"
    sio.write_pfm(path, disp)
    raw = path.read_bytes()
    assert raw.startswith(b"Pf\n4 3\n-1.0\n")
    body = np.frombuffer(raw[len(b"Pf\n4 3\n-1.0\n"):], "<f4").reshape(3, 4)
    assert np.array_equal(body[0], disp[2])  # bottom row first
    back = sio.read_pfm(path)
    assert np.array_equal(back, disp)


def test_png16_and_npy_roundtrip(tmp_path):
    disp = np.array([[0.5, 10.25, np.inf], [255.99, 3.0, 7.126]], np.float32)
    sio.write_disparity(tmp_path / "d.png", disp)
    import cv2

    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[0, 2] == 0 and raw[0, 1] == 2624
    back = sio.read_disparity(tmp_path / "d.png")
    finite = np.isfinite(disp)
    assert np.isinf(back[~finite]).all()
    assert np.abs(back[finite] - disp[finite]).max() <= 0.5 / 256 + 1e-6
    sio.write_disparity(tmp_path / "d.npy", disp)
    assert np.array_equal(sio.read_disparity(tmp_path / "d.npy"), disp)
    with pytest.raises(sio.ImageError, match="unknown disparity format"):
        sio.write_disparity(tmp_path / "d.tiff", disp)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npy", "d.png"]


@pytest.mark.parametrize("error,kind,message", [
    (OSError("connection to the server lost"), "ImageError", "connection to the server lost"),
    (OSError(28, "No space left on device"), "OutputStorageError", "No space left on device"),
    (OSError(30, "Read-only file system"), "OutputStorageError", "Read-only file system"),
])
def test_atomic_write_leaves_nothing_on_failure(tmp_path, error, kind, message):
    """A failed write leaves no file and names the output; a full or read-only filesystem is
    the error that stops a batch."""
    def broken(tmp):
        tmp.write_bytes(b"half")
        raise error

    with pytest.raises(sio.ImageError, match=f"^cannot write {tmp_path / 'x.pfm'}: {message}$") as caught:
        sio.atomic_write(tmp_path / "x.pfm", broken)
    assert type(caught.value).__name__ == kind
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_on_a_filesystem_without_fsync(tmp_path, monkeypatch):
    import errno
    import os

    def no_fsync(fd):
        raise OSError(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(os, "fsync", no_fsync)
    sio.write_pfm(tmp_path / "x.pfm", np.ones((2, 3), np.float32))
    assert np.array_equal(sio.read_pfm(tmp_path / "x.pfm"), np.ones((2, 3), np.float32))


def test_read_image_channel_order(tmp_path, reference_pair):
    left, _ = reference_pair
    path = write_rgb(tmp_path / "l.png", left)
    assert np.array_equal(sio.read_image(path), left.astype(np.float32))
    with pytest.raises(sio.ImageError, match="cannot decode"):
        (tmp_path / "bad.png").write_bytes(b"\x89PNG broken")
        sio.read_image(tmp_path / "bad.png")
