"""The torch model is the authors' model: reference vectors, key names, loaders, sizes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional

from icvp_infer.export import (  # noqa: E402
    CheckpointError,
    GraphOptions,
    build_model,
    count_parameters,
    infer_config,
    load_checkpoint,
)
from icvp_infer.export.blocks import CNA  # noqa: E402
from icvp_infer.export.correlation import groupwise_correlation  # noqa: E402
from icvp_infer.export.regression import regress_disparity  # noqa: E402

from .conftest import FIXTURES, MANIFEST, REFERENCE_MAX_DISP  # noqa: E402


def to_tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(img).permute(2, 0, 1)[None].float()


@pytest.mark.parametrize("variant", ["paper", "general"])
def test_reference_vectors(variant, reference_pair):
    """Authors' output on the reference pair. fp32 rounding of this random-weight network
    alone moves the output by ~1e-3 px at a few pixels (two conv back-ends of the same torch
    differ by as much), so the max bound is 5e-3 px and the mean bound 1e-4 px."""
    spec = MANIFEST["variants"][variant]
    model = load_checkpoint(FIXTURES / spec["checkpoint"], max_disp=REFERENCE_MAX_DISP)
    assert list(model.cfg.channels_3d) == spec["channels_3d"]
    assert model.cfg.channel_3d_last == spec["channel_3d_last"]
    assert list(model.cfg.feature_channels) == spec["feature_channels"]
    left, right = reference_pair
    with torch.no_grad():
        disp = model(to_tensor(left), to_tensor(right))[0, 0].numpy()
    expected = np.load(FIXTURES / spec["expected_disparity"])
    err = np.abs(disp - expected)
    assert disp.shape == expected.shape
    assert err.max() < 5e-3, err.max()
    assert err.mean() < 1e-4, err.mean()
    assert np.percentile(err, 99) < 1e-3
    assert disp.min() == pytest.approx(spec["disp_range"][0], abs=1e-3)
    assert disp.max() == pytest.approx(spec["disp_range"][1], abs=1e-2)


@pytest.mark.parametrize("variant", ["paper", "general"])
def test_full_presets_have_authors_keys_and_shapes(variant):
    expected = json.loads((FIXTURES / f"{variant}_full_state_dict_shapes.json").read_text())
    model = build_model(variant)
    got = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert list(got) == list(expected)
    assert got == expected
    assert count_parameters(model) == MANIFEST["variants"][variant]["full_num_parameters"]
    assert infer_config(model.state_dict()).name == variant


def test_tiny_preset_is_small_paper_topology():
    model = build_model("tiny")
    assert count_parameters(model) <= 2_000_000
    assert model.cfg.use_1x1
    assert infer_config(model.state_dict()).name == "tiny"


@pytest.fixture(scope="module")
def small_state_dict():
    return torch.load(FIXTURES / "paper_small.pt", weights_only=True)["model_state_dict"]


@pytest.mark.parametrize("wrap", ["authors", "bare", "state_dict", "module_prefix"])
def test_loader_formats(tmp_path, small_state_dict, wrap, reference_pair):
    sd = small_state_dict
    obj = {
        "authors": {"model_state_dict": sd, "epoch": 3, "optimizer": {"state": {}, "param_groups": []}},
        "bare": sd,
        "state_dict": {"state_dict": sd},
        "module_prefix": {"model_state_dict": {f"module.{k}": v for k, v in sd.items()}},
    }[wrap]
    path = tmp_path / "ck.pt"
    torch.save(obj, path)
    model = load_checkpoint(path, max_disp=REFERENCE_MAX_DISP)
    assert not model.training
    for k, v in model.state_dict().items():
        assert torch.equal(v, sd[k]), k


def test_full_preset_roundtrip_is_recognised(tmp_path):
    model = build_model("general")
    path = tmp_path / "general.pt"
    torch.save({"model_state_dict": model.state_dict(), "epoch": 1}, path)
    loaded = load_checkpoint(path)
    assert loaded.cfg.name == "general"
    x = torch.rand(1, 3, 48, 96) * 255
    with torch.no_grad():
        assert torch.equal(model(x, x), loaded(x, x))


def test_wrong_variant_lists_keys(tmp_path, small_state_dict):
    path = tmp_path / "ck.pt"
    torch.save({"model_state_dict": small_state_dict}, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, variant="general", max_disp=96)
    msg = str(info.value)
    assert "\n" not in msg
    assert "missing" in msg and "unexpected" in msg and "mis-shaped" in msg


def test_dropped_key_is_an_error(tmp_path, small_state_dict):
    sd = dict(small_state_dict)
    del sd["decoder3d_completes.3.1.bias"]
    path = tmp_path / "ck.pt"
    torch.save(sd, path)
    with pytest.raises(CheckpointError, match="1 missing: decoder3d_completes.3.1.bias"):
        load_checkpoint(path, variant="paper")


def test_loader_errors(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"definitely not a checkpoint")
    with pytest.raises(CheckpointError, match="not a valid PyTorch file"):
        load_checkpoint(bad)
    empty = tmp_path / "empty.pt"
    torch.save({"epoch": 1}, empty)
    with pytest.raises(CheckpointError, match="no state dict"):
        load_checkpoint(empty)
    with pytest.raises(CheckpointError, match="unknown variant"):
        load_checkpoint(FIXTURES / "paper_small.pt", variant="huge")
    with pytest.raises(CheckpointError, match="multiple of 48"):
        load_checkpoint(FIXTURES / "paper_small.pt", max_disp=100)


class Scheduler:  # an object that weights_only loading refuses
    def __init__(self) -> None:
        self.milestones = [25, 30]


def test_untrusted_objects_need_opt_in(tmp_path, small_state_dict):
    path = tmp_path / "ck.pt"
    torch.save({"model_state_dict": small_state_dict, "scheduler": Scheduler()}, path)
    with pytest.raises(CheckpointError, match="trusted=True"):
        load_checkpoint(path, max_disp=96)
    model = load_checkpoint(path, max_disp=96, trusted=True)
    assert model.cfg.channels_3d == (8, 16, 16, 32)


@pytest.mark.parametrize("size", [(50, 77), (96, 96), (61, 145), (144, 48)])
def test_odd_sizes(size):
    model = load_checkpoint(FIXTURES / "general_small.pt", max_disp=48)
    h, w = size
    torch.manual_seed(0)
    left, right = torch.rand(2, 1, 3, h, w) * 255
    with torch.no_grad():
        disp = model(left, right)
    assert disp.shape == (1, 1, h, w)
    assert torch.isfinite(disp).all()
    assert disp.min() >= 0 and disp.max() <= 47


def test_batch_equals_singles():
    model = load_checkpoint(FIXTURES / "paper_small.pt", max_disp=48)
    torch.manual_seed(1)
    left, right = torch.rand(2, 2, 3, 48, 96) * 255
    with torch.no_grad():
        both = model(left, right)
        singles = torch.cat([model(left[i: i + 1], right[i: i + 1]) for i in range(2)])
    assert (both - singles).abs().max() < 1e-3


# --- The export-friendly formulations equal the authors' eager ones, at odd sizes. ---

def authors_correlation(fl, fr, planes, groups):
    """In-place volume assignment as written in GwcNet-style code."""
    n, c, h, w = fl.shape
    gs = c // groups
    volume = fl.new_zeros(n, groups, planes, h, w)
    for d in range(min(planes, w)):
        prod = fl[..., d:] * fr[..., : w - d]
        volume[:, :, d, :, d:] = prod.reshape(n, groups, gs, h, w - d).sum(2) / math.sqrt(gs)
    return volume


@pytest.mark.parametrize("w", [7, 20, 33])
@pytest.mark.parametrize("groups", [1, 4, 32])  # plain correlation, group-wise, one channel per group
def test_correlation_matches_inplace_formulation(w, groups):
    torch.manual_seed(0)
    fl, fr = torch.randn(2, 2, 32, 5, w)
    ours = groupwise_correlation(fl, fr, 12, groups)
    assert ours.shape == (2, groups, 12, 5, w)
    assert (ours - authors_correlation(fl, fr, 12, groups)).abs().max() < 1e-5


@pytest.mark.parametrize("skip_size", [(11, 17), (12, 18), (5, 9)])
def test_transposed_cna_matches_output_size(skip_size):
    torch.manual_seed(0)
    block = CNA(4, 3, deconv=True).eval()
    x = torch.randn(1, 4, (skip_size[0] + 1) // 2, (skip_size[1] + 1) // 2)
    ref = block.conv(x, output_size=list(skip_size))
    ours = block.conv(x)[:, :, : skip_size[0], : skip_size[1]]
    assert torch.equal(ours, ref)


@pytest.mark.parametrize("size", [(17, 29), (48, 96)])
def test_regression_matches_trilinear(size):
    torch.manual_seed(0)
    h, w = size
    cost = torch.randn(1, 1, 16, (h + 2) // 3, (w + 2) // 3) * 20
    volume = F.interpolate(cost, size=(48, h, w), mode="trilinear", align_corners=True)[:, 0]
    ref = (torch.softmax(volume, 1) * torch.arange(48.0)[None, :, None, None]).sum(1, keepdim=True)
    assert (regress_disparity(cost, h, w, 48) - ref).abs().max() < 1e-3


@pytest.mark.parametrize("dims", [2, 3])
def test_chunked_transposed_conv_is_identical(dims):
    """The export computes transposed convs a few output channels at a time (memory): same values."""
    torch.manual_seed(0)
    block = CNA(6, 20, dims=dims, deconv=True).eval()
    chunked = CNA(6, 20, dims=dims, deconv=True, deconv_chunk=8).eval()  # 8 + 8 + 4 channels
    chunked.load_state_dict(block.state_dict())
    x = torch.randn(1, 6, *([3, 5, 7][:dims] if dims == 3 else [5, 7]))
    like = torch.empty(1, 20, *[2 * s - 1 for s in x.shape[2:]])
    assert torch.equal(chunked(x, like), block(x, like))


@pytest.mark.parametrize("chunk", [7, 16, 48])
def test_chunked_regression_matches_whole(chunk):
    """Soft-argmax over disparity chunks merged by their maxima equals the one-shot form,
    also for a sharply peaked volume (the merge must not overflow or lose the peak)."""
    torch.manual_seed(1)
    cost = torch.randn(2, 1, 16, 7, 11) * 20
    cost[0, 0, 12] += 200.0  # a plane far above the others
    whole = regress_disparity(cost, 19, 31, 48)
    chunked = regress_disparity(cost, 19, 31, 48, chunk=chunk)
    assert torch.isfinite(chunked).all()
    assert (chunked - whole).abs().max() < 1e-4


@pytest.mark.parametrize("chunk", [0, 7, 48])
@pytest.mark.parametrize("window", [2, 5])
def test_windowed_regression_is_soft_argmax_around_the_argmax(chunk, window):
    """The opt-in regression: softmax expectation over the planes within ``window`` of the
    argmax of the trilinearly upsampled volume, whether or not it runs in chunks."""
    torch.manual_seed(2)
    h, w = 19, 31
    cost = torch.randn(2, 1, 16, 7, 11) * 5
    volume = F.interpolate(cost, size=(48, h, w), mode="trilinear", align_corners=True)[:, 0]
    planes = torch.arange(48.0)[None, :, None, None]
    outside = (planes - volume.argmax(1, keepdim=True)).abs() > window
    ref = (torch.softmax(volume.masked_fill(outside, -math.inf), 1) * planes).sum(1, keepdim=True)
    ours = regress_disparity(cost, h, w, 48, chunk=chunk, window=window)
    assert (ours - ref).abs().max() < 1e-3
    full = regress_disparity(cost, h, w, 48)
    assert (ours - full).abs().mean() > 0.5  # it is a different regression on a multi-modal volume
    assert (regress_disparity(cost, h, w, 48, chunk=chunk, window=48) - full).abs().max() < 1e-3


@pytest.mark.parametrize("window", [1, 4, 5])
def test_windowed_regression_across_chunk_boundaries(window):
    """Where a pixel's window straddles two chunks (or the volume's ends), each chunk's second
    pass adds its own planes of the window: the same disparity and confidence as the whole
    volume at once, for the pixels whose argmax lies next to a boundary too."""
    torch.manual_seed(4)
    h, w, chunk = 23, 37, 16
    cost = torch.randn(2, 1, 16, 9, 13) * 8
    volume = F.interpolate(cost, size=(48, h, w), mode="trilinear", align_corners=True)[:, 0]
    peak = volume.argmax(1)
    near_boundary = ((peak % chunk) < window) | ((peak % chunk) >= chunk - window)
    assert near_boundary.float().mean() > 0.2  # windows across chunk boundaries are exercised
    assert (peak < window).any() and (peak >= 48 - window).any()  # and the clamps at both ends
    whole = regress_disparity(cost, h, w, 48, window=window, confidence=True)
    chunked = regress_disparity(cost, h, w, 48, chunk=chunk, window=window, confidence=True)
    assert (chunked[0] - whole[0]).abs().max() < 1e-4
    assert (chunked[1] - whole[1]).abs().max() < 1e-5


@pytest.mark.parametrize("chunk", [0, 7, 48])
def test_confidence_is_the_probability_within_the_window(chunk):
    """The confidence output: the softmax mass within ``window`` px of the argmax of the
    trilinearly upsampled volume, the same with or without chunks; the disparity beside it
    is the windowed regression's, unchanged."""
    torch.manual_seed(3)
    h, w, window = 19, 31, 4
    cost = torch.randn(2, 1, 16, 7, 11) * 5
    cost[1, 0, 9] += 100.0  # one image with a single sharp peak: confidence near 1
    volume = F.interpolate(cost, size=(48, h, w), mode="trilinear", align_corners=True)[:, 0]
    planes = torch.arange(48.0)[None, :, None, None]
    inside = (planes - volume.argmax(1, keepdim=True)).abs() <= window
    ref = (torch.softmax(volume, 1) * inside).sum(1, keepdim=True)
    disparity, confidence = regress_disparity(cost, h, w, 48, chunk=chunk, window=window, confidence=True)
    assert confidence.shape == disparity.shape == (2, 1, h, w)
    assert (confidence - ref).abs().max() < 1e-5
    assert torch.equal(disparity, regress_disparity(cost, h, w, 48, chunk=chunk, window=window))
    assert 0 < confidence.min() and confidence.max() <= 1 + 1e-6
    assert confidence[0].mean() < 0.9 < confidence[1].min()  # the random volume is spread, the peaked one not
    with pytest.raises(ValueError, match="window"):
        regress_disparity(cost, h, w, 48, confidence=True)


def test_confidence_option_adds_an_output_and_keeps_the_disparity():
    model = build_model("tiny", 48, GraphOptions(regression_window=4))
    with_confidence = model.with_options(GraphOptions(regression_window=4, confidence=True))
    left, right = torch.rand(1, 3, 48, 96) * 255, torch.rand(1, 3, 48, 96) * 255
    with torch.no_grad():
        disparity, confidence = with_confidence(left, right)
        assert torch.equal(disparity, model(left, right))
    assert confidence.shape == (1, 1, 48, 96) and 0 < confidence.min() and confidence.max() <= 1 + 1e-6
    with pytest.raises(ValueError, match="regression window"):
        GraphOptions(confidence=True)
