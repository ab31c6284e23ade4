"""GraphOptions change how the network computes, not what (except the regression window):
strips, chunks and the authors' regression all reproduce the authors' vectors and each other."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from icvp_infer.export import GraphOptions, load_checkpoint  # noqa: E402
from icvp_infer.export.onnx_export import export_options  # noqa: E402

from .conftest import FIXTURES, MANIFEST, REFERENCE_MAX_DISP  # noqa: E402

OPTIONS = {
    "authors' regression": GraphOptions(authors_regression=True),
    "exported graph's": export_options(GraphOptions()),
    "3 strips": GraphOptions(strips=3),
    "top fusion split": GraphOptions(split_top_fusion=True),
}


@pytest.mark.parametrize("variant", ["paper", "general"])
@pytest.mark.parametrize("name", list(OPTIONS))
def test_options_reproduce_reference_vectors(variant, name, reference_pair):
    spec = MANIFEST["variants"][variant]
    model = load_checkpoint(FIXTURES / spec["checkpoint"], max_disp=REFERENCE_MAX_DISP, options=OPTIONS[name])
    left, right = (torch.from_numpy(img).permute(2, 0, 1)[None].float() for img in reference_pair)
    with torch.no_grad():
        disp = model(left, right)[0, 0].numpy()
    err = np.abs(disp - np.load(FIXTURES / spec["expected_disparity"]))
    assert err.max() < 5e-3 and err.mean() < 1e-4, (err.max(), err.mean())


@pytest.mark.parametrize("size", [(96, 144), (144, 240), (100, 130), (61, 145), (48, 96)])
@pytest.mark.parametrize("strips", [2, 4, 8])
def test_strips_equal_the_whole_image(size, strips):
    """The top 3D level in strips with halos equals the whole-image computation, also where a
    strip is a few rows high (48 px: 8 rows at 1/6 for 8 strips) and for odd sizes (eager crops)."""
    whole = load_checkpoint(FIXTURES / "general_small.pt", max_disp=48)
    stripped = whole.with_options(GraphOptions(strips=strips))
    torch.manual_seed(sum(size) + strips)
    left, right = torch.rand(2, 1, 3, *size) * 255
    right = torch.roll(left, -5, dims=3) * 0.9 + right * 0.1  # image-like: a shifted copy
    with torch.no_grad():
        expected, got = whole(left, right), stripped(left, right)
    assert got.shape == expected.shape == (1, 1, *size)
    assert (got - expected).abs().max() < 1e-3


@pytest.mark.parametrize("checkpoint", ["general_small.pt", "paper_small.pt"])
@pytest.mark.parametrize("strips", [1, 4])
def test_split_top_fusion_equals_the_concatenation(checkpoint, strips):
    """The top level's fusion as the sum of a conv over each input equals the conv over their
    concatenation, whole or in strips."""
    concatenated = load_checkpoint(FIXTURES / checkpoint, max_disp=48).with_options(GraphOptions(strips=strips))
    split = concatenated.with_options(GraphOptions(strips=strips, split_top_fusion=True))
    assert split.propagation_3d.split_top_fusion and not concatenated.propagation_3d.split_top_fusion
    torch.manual_seed(strips)
    left = torch.rand(1, 3, 96, 144) * 255
    right = torch.roll(left, -5, dims=3) * 0.9 + torch.rand(1, 3, 96, 144) * 25
    with torch.no_grad():
        expected, got = concatenated(left, right), split(left, right)
    assert (got - expected).abs().max() < 1e-3 and not torch.equal(got, expected)  # rounding only


def test_options_are_checked():
    with pytest.raises(ValueError, match="strips"):
        GraphOptions(strips=0)
    with pytest.raises(ValueError, match="regression_chunk"):
        GraphOptions(regression_chunk=-1)
    with pytest.raises(ValueError, match="regression window"):
        load_checkpoint(FIXTURES / "general_small.pt", max_disp=48).with_options(GraphOptions(regression_window=48))
