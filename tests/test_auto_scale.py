"""``scale="auto"`` (``--scale auto``): a pair whose disparities go beyond the model's max is
matched smaller, found from a quarter-size match first; a pair that fits is matched as given."""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

from icvp_infer import PairWarning, StereoMatcher
from icvp_infer.batch import PairOptions
from icvp_infer.errors import InputError
from icvp_infer.io import colorize, read_disparity
from icvp_infer.models import bundled_model
from icvp_infer.runtime import AUTO_SCALES, check_match_options
from icvp_infer.synthetic import textured_pair

from .conftest import invoke_infer, write_rgb


@pytest.fixture(scope="module")
def bundled() -> StereoMatcher:
    return StereoMatcher(bundled_model(), providers=["openvino"], precision="f32")


def shifted_pair(disparity: int, height: int = 192, width: int = 768) -> tuple[np.ndarray, np.ndarray]:
    """A textured pair at one disparity (px), cells large enough to match at a quarter size."""
    return textured_pair(np.random.default_rng(5), height, width, disparity, cell=12)


def seen_part(disp: np.ndarray, disparity: int) -> np.ndarray:
    """The columns whose match is inside the right view, and off the right border's padding."""
    return disp[:, disparity + 8:-8]


def test_a_pair_that_fits_is_matched_as_given(bundled):
    left, right = shifted_pair(40)
    auto = bundled.match(left, right, scale="auto")
    assert auto.scale == 1.0
    assert np.array_equal(auto.disparity, bundled.match(left, right).disparity)
    assert abs(np.median(seen_part(auto.disparity, 40)) - 40) < 1


def test_a_pair_beyond_the_reach_is_matched_smaller(bundled):
    """300 px is beyond the model's 192: as given, the model answers far less; auto matches at
    0.5 (150 px there) and recovers it."""
    assert bundled.max_disp == 192
    left, right = shifted_pair(300)
    as_given = bundled.match(left, right, scale=1.0)
    assert as_given.scale == 1.0
    assert abs(np.median(seen_part(as_given.disparity, 300)) - 300) > 50
    auto = bundled.match(left, right, scale="auto")
    assert auto.scale == 0.5
    assert auto.disparity.shape == left.shape[:2]
    assert abs(np.median(seen_part(auto.disparity, 300)) - 300) < 3
    halved = bundled.match(left, right, scale=0.5)
    assert np.array_equal(auto.disparity, halved.disparity)


@pytest.mark.parametrize("disparity,scale", [(40, 1.0), (300, 0.5)])
def test_the_probe_and_the_match_stay_compiled(bundled, disparity, scale):
    """OpenVINO keeps the quarter-size probe's compiled model in a slot of its own beside the
    match's, so a stream of ``auto`` pairs compiles each once, whichever scale it picks; a
    match without ``auto`` drops the probe's (the memory check no longer counts it)."""
    left, right = shifted_pair(disparity)
    assert bundled.match(left, right, scale="auto").scale == scale
    engine = bundled._engine
    requests = [*engine._probe.values(), *engine._compiled.values()]
    assert [s[2:] for s in engine._probe] == [(48, 192)]
    assert [s[2:] for s in engine._compiled] == [(192, 768) if scale == 1 else (96, 384)]
    assert bundled.match(left, right, scale="auto").scale == scale
    assert [*engine._probe.values(), *engine._compiled.values()] == requests  # nothing compiled anew
    bundled.match(left[:, :384], right[:, :384], scale=1.0)
    assert engine._probe == {} and [s[2:] for s in engine._compiled] == [(192, 384)]


def test_scale_choice_and_a_small_pair(bundled):
    """The scale is the largest of ``AUTO_SCALES`` the probe's disparities fit; a pair too
    small to probe at a quarter of its size is probed at the smallest scale that keeps it
    ``min_size``, and one too small for any is matched as given."""
    probe = np.full((8, 8), 100.0, np.float32)
    assert bundled.fitting_scale(probe) == 1.0
    assert bundled.fitting_scale(probe * 2) == 0.75
    assert bundled.fitting_scale(probe * 3) == 0.5
    assert bundled.fitting_scale(probe * 100) == AUTO_SCALES[-1]
    assert bundled._probe_size(96, 400) == (48, 200)  # at 0.5
    assert bundled._probe_size(60, 400) is None
    left, right = shifted_pair(20, 60, 400)
    assert bundled.match(left, right, scale="auto").scale == 1.0


def test_auto_with_the_left_right_check(bundled):
    left, right = shifted_pair(300)
    checked = bundled.match(left, right, scale="auto", lr_check=1.0)
    assert checked.scale == 0.5
    assert np.array_equal(checked.valid, bundled.match(left, right, scale=0.5, lr_check=1.0).valid)


def test_auto_is_the_only_word_scale_takes():
    check_match_options(scale="auto")
    assert PairOptions(scale="auto").scale == "auto"
    with pytest.raises(TypeError, match="a number or 'auto'"):
        check_match_options(scale="half")
    with pytest.raises(InputError, match="either scale or size"):
        check_match_options(scale="auto", size=(96, 96))


def test_cli_scale_auto(tmp_path):
    left, right = shifted_pair(300)
    write_rgb(tmp_path / "l.png", left.round().astype(np.uint8))
    write_rgb(tmp_path / "r.png", right.round().astype(np.uint8))
    result = invoke_infer(tmp_path / "l.png", tmp_path / "r.png", "-o", tmp_path / "d.pfm", "--scale", "auto",
                          "--precision", "f32", "--color", tmp_path / "c.png", "-v")
    assert result.exit_code == 0, result.output
    assert " at scale 0.50 -> " in result.output
    disp = read_disparity(tmp_path / "d.pfm")
    assert abs(np.median(seen_part(disp, 300)) - 300) < 3
    # the colour view's default range is what the model reaches at that scale, 0..384, not 0..192
    assert np.array_equal(cv2.imread(str(tmp_path / "c.png")), colorize(disp, 0, 384))


def test_the_memory_check_counts_the_probe_openvino_keeps(bundled):
    """OpenVINO keeps the probe's compiled model while the pair is matched: its term of the
    rule plus ``AUTO_PROBE_MB``; ONNX Runtime keeps none."""
    from icvp_infer.memory import AUTO_PROBE_MB

    plain = bundled.pair_memory_mb(540, 960)
    probe = bundled.pair_memory_mb(540, 960, scale=0.25) - bundled.memory_rule.base_mb
    assert bundled.pair_memory_mb(540, 960, scale="auto") == pytest.approx(plain + probe + AUTO_PROBE_MB["openvino"])
    ort = StereoMatcher(bundled_model(), providers=["cpu"])
    assert ort.pair_memory_mb(540, 960, scale="auto") == ort.pair_memory_mb(540, 960)
    assert bundled.pair_memory_mb(60, 400, scale="auto") == bundled.pair_memory_mb(60, 400)  # nothing to probe


def test_a_batch_reports_the_scale_of_each_pair(tmp_path):
    """``--scale auto`` on a folder batch: the report gives each written pair its scale, and the
    summary counts those matched smaller."""
    for side in ("left", "right"):
        (tmp_path / side).mkdir()
    for name, disparity in (("a", 40), ("b", 300)):
        for side, view in zip(("left", "right"), shifted_pair(disparity)):
            write_rgb(tmp_path / side / f"{name}.png", view.round().astype(np.uint8))
    result = invoke_infer(tmp_path / "left", tmp_path / "right", "-o", tmp_path / "out", "--scale", "auto",
                          "--precision", "f32", "--report", tmp_path / "run.json")
    assert result.exit_code == 0, result.output
    assert "2 of 2 pairs written" in result.output and "1 matched smaller (scale 0.50)" in result.output
    written = json.loads((tmp_path / "run.json").read_text())["written"]
    assert [(w["left"][-5:], w["scale"]) for w in written] == [("a.png", 1.0), ("b.png", 0.5)]


def test_warm_up_compiles_the_probe_and_the_match(bundled):
    left, right = shifted_pair(40)
    bundled.match(left[:, :384], right[:, :384])  # another size first: nothing of 192x768 compiled
    bundled.warm_up(192, 768, scale="auto")
    engine = bundled._engine
    requests = [*engine._probe.values(), *engine._compiled.values()]
    assert [s[2:] for s in [*engine._probe, *engine._compiled]] == [(48, 192), (192, 768)]
    bundled.match(left, right, scale="auto")
    assert [*engine._probe.values(), *engine._compiled.values()] == requests


def test_auto_on_onnx_runtime():
    left, right = shifted_pair(300)
    auto = StereoMatcher(bundled_model(), providers=["cpu"]).match(left, right, scale="auto")
    assert auto.scale == 0.5
    assert abs(np.median(seen_part(auto.disparity, 300)) - 300) < 3


def test_a_pair_beyond_the_reach_is_warned_about_once():
    """Without a scale, the first pair whose disparity reaches 0.9 of the max is probed at a
    quarter of its size, and a warning names the scale auto would take, once per matcher; a pair
    that fits, a warm-up and a given scale probe nothing."""
    matcher = StereoMatcher(bundled_model(), providers=["openvino"], precision="f32")
    near, far = shifted_pair(300), shifted_pair(40)
    matcher.warm_up(192, 768)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        matcher.match(*far)
        matcher.match(*near, scale=1.0)
    assert matcher._reach_check.skips == 0  # nothing probed yet
    beyond = r"beyond what the model matches well .* --scale auto would match it at 0\.5"
    with pytest.warns(PairWarning, match=beyond):
        as_given = matcher.match(*near)
    assert matcher._reach_check.done and matcher._engine._probe == {}  # the probe is not kept
    assert np.array_equal(as_given.disparity, bundled_scale_one(near))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        matcher.match(*near)  # once per matcher


def test_the_reach_check_probes_again_until_it_warns(monkeypatch):
    """A pair that reaches 0.9 of the max and fits (its probe says scale 1) leaves the check on:
    it probes one in ``REACH_CHECK_EVERY`` such pairs, pairs that do not reach it uncounted,
    so that a stream whose scene comes nearer later is warned of, and stops once it has warned."""
    from icvp_infer import runtime

    monkeypatch.setattr(runtime, "REACH_CHECK_EVERY", 3)
    matcher = StereoMatcher(bundled_model(), providers=["openvino"], precision="f32")
    near, far = shifted_pair(300), shifted_pair(40)
    probes, probe, fitting_scale = [], matcher._probe, matcher.fitting_scale
    monkeypatch.setattr(matcher, "_probe", lambda left, right, size: probes.append(size) or probe(left, right, size))
    monkeypatch.setattr(matcher, "fitting_scale", lambda disparity: 1.0)  # the verdict of a pair that fits
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for pair in (near, far, near, near, far, near, near):
            matcher.match(*pair)
    assert probes == [(48, 192), (48, 192)]  # the 1st and the 4th of the five near pairs
    monkeypatch.setattr(matcher, "fitting_scale", fitting_scale)  # the next one due, the 7th near pair, warns
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for _ in range(5):
            matcher.match(*near)
    assert [w.category for w in seen] == [PairWarning] and matcher._reach_check.done


def bundled_scale_one(pair: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    return StereoMatcher(bundled_model(), providers=["openvino"], precision="f32").match(*pair, scale=1.0).disparity
