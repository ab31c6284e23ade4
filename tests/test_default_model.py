"""The bundled default model: loads, is what icvp-infer uses, and is accurate on real images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from icvp_infer import StereoMatcher
from icvp_infer import io as sio
from icvp_infer.cli.infer import app
from icvp_infer.datasets import iter_dataset
from icvp_infer.evaluation import SGBMSettings, evaluate, sgbm_matcher
from icvp_infer.models import BUNDLED_DIR, DEFAULT_CARD_NAME, DEFAULT_CHECKPOINT_NAME, DEFAULT_MODEL_NAME, bundled_model
from training.showcase import pair_folder

#: The bundled model's preset (the README's model paragraph).
BUNDLED_PRESET = "small"
PAIRS = {"motorcycle": pair_folder("middlebury2014_motorcycle_q"), "aloe": pair_folder("middlebury2006_aloe_third")}
#: The README's per-pair tables, ONNX Runtime fp32 row (EPE px, bad-3 %), fed RGB.
STATED_FP32 = {"motorcycle": (1.39, 7.63), "aloe": (1.34, 7.08)}
#: The README's table of every real pair (``python -m training.showcase``), default path:
#: {folder: (EPE px, bad-3 %, bad-3 below hole-filled SGBM's)}.
EVERY_PAIR = {
    "flyingthings3d_test_A_0000_0006": (1.76, 6.97, True),
    "kitti2015_000000": (1.37, 8.80, True),
    "middlebury2003_cones": (1.05, 6.72, True),
    "middlebury2005_laundry": (1.68, 14.10, True),
    "middlebury2006_aloe_third": (1.35, 7.11, True),
    "middlebury2006_plastic": (3.60, 27.33, True),
    "middlebury2014_motorcycle_q": (1.39, 7.62, True),
}


def test_bundled_files_and_metadata():
    path = bundled_model()
    assert path is not None and path.name == DEFAULT_MODEL_NAME
    assert path.stat().st_size < 10 * 2**20
    pt = BUNDLED_DIR / DEFAULT_CHECKPOINT_NAME
    assert pt.stat().st_size < 10 * 2**20
    m = StereoMatcher(path, providers=["cpu"])
    assert m.info.variant == BUNDLED_PRESET and m.info.trained
    assert m.info.regression == "soft-argmax within 4 px of the argmax"
    training = json.loads(m.info.props["icvp.training"])
    assert training["steps"] > 0 and "procedural" in training["data"]
    # The card beside it describes these files and this training (training/package.py writes all three).
    card = json.loads((BUNDLED_DIR / DEFAULT_CARD_NAME).read_text())
    assert (card["model"], card["checkpoint"]) == (DEFAULT_MODEL_NAME, DEFAULT_CHECKPOINT_NAME)
    assert card["training"] == training and card["max_disp"] == m.max_disp
    assert card["outputs"] == ["disparity", "confidence"]  # the graph has the confidence output
    assert StereoMatcher(path, providers=["cpu"], confidence=True).confidence


def test_checkpoint_loads_and_matches_onnx():
    torch = pytest.importorskip("torch")
    from icvp_infer.export import GraphOptions, load_checkpoint

    pt = BUNDLED_DIR / DEFAULT_CHECKPOINT_NAME
    m = StereoMatcher(bundled_model(), providers=["cpu"])
    # As exported (the metadata test checks icvp.regression).
    model = load_checkpoint(pt, max_disp=m.max_disp, options=GraphOptions(regression_window=4, confidence=True))
    assert model.cfg.name == BUNDLED_PRESET
    rng = np.random.default_rng(0)
    from icvp_infer.export.onnx_export import synthetic_pair

    left, right = synthetic_pair(rng, 96, 144)
    with torch.no_grad():
        expected, confidence = (t[0, 0].numpy() for t in model(torch.from_numpy(left), torch.from_numpy(right)))
    got = StereoMatcher(bundled_model(), providers=["cpu"], confidence=True).match(
        left[0].transpose(1, 2, 0), right[0].transpose(1, 2, 0))
    assert np.abs(got.disparity - expected).max() < 5e-3
    assert np.abs(got.confidence - confidence).max() < 1e-4


#: The README's "Confidence" table on these pairs (per pair; the table gives the mean of seven),
#: OpenVINO f32: the left-right check's density and bad-3 of kept pixels (%), the bad-3 of as many
#: of the most confident pixels, and --min-confidence 0.95's density and bad-3.
STATED_CONFIDENCE = {"motorcycle": (88.26, 4.56, 3.44, 94.65, 5.30), "aloe": (83.14, 3.37, 1.62, 90.43, 3.15)}


@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_confidence_keeps_better_pixels_than_the_left_right_check(pair):
    """As the README's table says: at the left-right check's density the most confident pixels
    have fewer bad ones, and --min-confidence 0.95 keeps what the table states."""
    if not PAIRS[pair].is_dir():
        pytest.skip(f"{PAIRS[pair]} not present")
    from icvp_infer import metrics

    sample = next(iter_dataset("folder", PAIRS[pair]))
    left, right, gt = sio.decode_image(sample.left), sio.decode_image(sample.right), sample.read_gt()
    matcher = StereoMatcher(bundled_model(), providers=["openvino"], precision="f32", confidence=True)
    dense, checked = matcher.match(left, right), matcher.match(left, right, lr_check=1.0)
    valid = metrics.valid_gt(gt)
    bad = (np.abs(dense.disparity - gt) > 3)[valid]
    kept_by_check = checked.valid[valid]
    most_confident = np.argsort(-dense.confidence[valid], kind="stable")[: kept_by_check.sum()]
    above = dense.confidence[valid] >= 0.95
    got = (100 * kept_by_check.mean(), 100 * bad[kept_by_check].mean(), 100 * bad[most_confident].mean(),
           100 * above.mean(), 100 * bad[above].mean())
    assert np.allclose(got, STATED_CONFIDENCE[pair], atol=0.1), got
    assert got[2] < got[1]


def test_icvp_infer_uses_it_by_default(tmp_path, monkeypatch):
    monkeypatch.delenv("ICVP_MODEL", raising=False)
    fixtures = Path(__file__).parent / "fixtures"
    r = CliRunner().invoke(app, [str(fixtures / "left.png"), str(fixtures / "right.png"), "-o", str(tmp_path / "d.pfm"),
                                 "-v"])
    assert r.exit_code == 0, r.output
    assert "bundled default" in r.output and f"variant {BUNDLED_PRESET}" in r.output
    assert "within 4 px of the argmax" in r.output
    assert sio.read_pfm(tmp_path / "d.pfm").shape == (96, 144)
    assert "bundled" in CliRunner().invoke(app, ["--help"]).output


@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_accuracy_on_real_pairs(pair):
    """At least the README's accuracy (small margin); better than raw SGBM's bad-3; made sparse
    by its own 1 px left-right check, lower EPE and bad-3 than raw SGBM at about its density or
    more (the issue's bar). The channel order is tested without the bundled model, in
    test_runtime (this model is nearly colour-blind on purpose: the generator permutes channels)."""
    if not PAIRS[pair].is_dir():
        pytest.skip(f"{PAIRS[pair]} not present")
    matcher = StereoMatcher(bundled_model(), providers=["cpu"])
    samples = list(iter_dataset("folder", PAIRS[pair]))
    rgb = evaluate(lambda left, right, _: matcher.predict(left, right), samples).mean
    sgbm = evaluate(sgbm_matcher(SGBMSettings()), samples).mean
    stated_epe, stated_bad3 = STATED_FP32[pair]
    assert rgb["epe"] <= stated_epe * 1.05 + 0.05, rgb
    assert rgb["bad_3"] <= stated_bad3 * 1.05 + 0.5, rgb
    assert rgb["bad_3"] < sgbm["bad_3"], (rgb, sgbm)
    sparse = evaluate(lambda left, right, _: matcher.match(left, right, lr_check=1.0).disparity, samples).mean
    assert sparse["epe"] < sgbm["epe"] and sparse["bad_3"] < sgbm["bad_3"], (sparse, sgbm)
    assert sparse["density"] > sgbm["density"] - 2.0, (sparse, sgbm)


@pytest.mark.parametrize("pair", sorted(EVERY_PAIR))
def test_every_real_pair_as_stated(pair):
    """The README's table: on the default path at least the stated accuracy (small margin), and
    bad-3 below hole-filled SGBM's wherever the table says so."""
    root = pair_folder(pair)
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    samples = list(iter_dataset("folder", root))
    default = StereoMatcher(bundled_model())
    m = evaluate(lambda left, right, _: default.predict(left, right), samples).mean
    epe, bad3, beats_sgbm = EVERY_PAIR[pair]
    assert m["epe"] <= epe * 1.05 + 0.05 and m["bad_3"] <= bad3 * 1.05 + 0.5, (m, EVERY_PAIR[pair])
    if beats_sgbm:
        filled = evaluate(sgbm_matcher(SGBMSettings(fill_holes=True)), samples).mean
        assert m["bad_3"] < filled["bad_3"], (m, filled)


@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_default_path_is_as_accurate_as_fp32(pair):
    """With no provider named the CPU path is OpenVINO, in bf16 where the CPU has it: EPE within
    0.05 px of ONNX Runtime fp32 (the README's numbers)."""
    if not PAIRS[pair].is_dir():
        pytest.skip(f"{PAIRS[pair]} not present")
    samples = list(iter_dataset("folder", PAIRS[pair]))
    fp32, default = StereoMatcher(bundled_model(), providers=["cpu"]), StereoMatcher(bundled_model())
    assert default.engine == "openvino"
    epe_fp32 = evaluate(lambda left, right, _: fp32.predict(left, right), samples).mean["epe"]
    epe_default = evaluate(lambda left, right, _: default.predict(left, right), samples).mean["epe"]
    assert abs(epe_default - epe_fp32) <= 0.05, (epe_default, epe_fp32, default.describe())
