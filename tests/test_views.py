"""The checks of a pair before matching (icvp_infer.views): left and right given the wrong way
round. The grey-beside-colour check is tested through the matcher in test_runtime."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from icvp_infer import StereoMatcher
from icvp_infer.io import read_image
from icvp_infer.views import SWAPPED_SHARE, negative_disparity_share, views_look_swapped

from .conftest import LEFT, RIGHT
from .conftest import invoke_infer as invoke

SWAP_WARNING = "the views look swapped: most of the pair matches at negative disparities"


@pytest.fixture(scope="module")
def views():
    return read_image(LEFT), read_image(RIGHT)


def test_a_swapped_pair_matches_at_negative_disparities(views):
    left, right = views
    given, swapped = negative_disparity_share(left, right, 96), negative_disparity_share(right, left, 96)
    assert given[0] < 0.05 and swapped[0] > 0.95 and min(given[1], swapped[1]) > 0.5
    assert views_look_swapped(left, right, 96) is False and views_look_swapped(right, left, 96) is True
    assert SWAPPED_SHARE > 0.5


def test_pairs_without_texture_or_width_get_no_verdict(views):
    blank, grey = np.zeros((96, 144, 3), np.float32), np.full((96, 144, 3), 128, np.float32)
    assert negative_disparity_share(blank, blank, 96) == (0.0, 0.0)
    assert views_look_swapped(blank, blank, 96) is None and views_look_swapped(grey, blank, 96) is None
    left, right = views
    assert negative_disparity_share(left[:, :60], right[:, :60], 96) is None  # under 16 px each way


def test_the_matcher_warns_once_on_swapped_views_and_not_on_a_warm_up(reference_onnx, views):
    left, right = views
    matcher = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        matcher.warm_up(96, 144)  # a blank pair: no verdict, so the next pair is still checked
        as_given = StereoMatcher(reference_onnx["general"], providers=["cpu"])
        as_given.predict(left, right)
        as_given.predict(right, left)  # checked once a pair gave a verdict: no warning now
        assert not [w for w in seen if "swapped" in str(w.message)]
        matcher.predict(right, left)
        matcher.predict(right, left)  # once only
        swaps = [str(w.message) for w in seen if "swapped" in str(w.message)]
        assert swaps == [f"{SWAP_WARNING}, which a rectified left-right pair never has; give the left camera's "
                         "image as the left view"]


def swapped_folders(root: Path) -> tuple[Path, Path]:
    """Folders L and R of two pairs, a.png and b.png, each the fixture pair with the right
    camera's view in L."""
    import shutil

    for side, image in (("L", RIGHT), ("R", LEFT)):
        (root / side).mkdir()
        for name in ("a.png", "b.png"):
            shutil.copy(image, root / side / name)
    return root / "L", root / "R"


def test_a_batch_of_swapped_folders_says_so_once_naming_the_pair(tmp_path, model):
    """The warning names the pair it is about, on the command line and in the report."""
    import json

    left, right = swapped_folders(tmp_path)
    r = invoke(left, right, "-o", tmp_path / "out", "--model", model, "--report", tmp_path / "report.json")
    assert r.exit_code == 0 and "2 of 2 pairs" in r.output, r.output
    assert r.output.count(f"warning: {left / 'a.png'}: {SWAP_WARNING}") == 1 and "b.png: the" not in r.output
    given = [w for w in json.loads((tmp_path / "report.json").read_text())["warnings"] if SWAP_WARNING in w]
    assert len(given) == 1 and given[0].startswith(f"{left / 'a.png'}: {SWAP_WARNING}")
    written = json.loads((tmp_path / "report.json").read_text())["written"]  # the first pair: the check warned
    assert [[w for w in entry["warnings"] if SWAP_WARNING in w] != [] for entry in written] == [True, False]
    assert "1 with warnings" in r.output
    r = invoke(tmp_path / "R", tmp_path / "L", "-o", tmp_path / "out2", "--model", model)
    assert r.exit_code == 0 and SWAP_WARNING not in r.output


@pytest.mark.parametrize("disparity", [6, 12])
def test_the_synthetic_pairs_of_the_checks_and_benchmarks_are_given_left_view_first(tmp_path, disparity):
    """``synthetic.textured_pair`` (the export's validation pairs) and the benchmarks' pair files
    have left pixel x at right pixel x - disparity: they were once given right view first."""
    from icvp_infer.benchmarks.ray_throughput import make_pairs
    from icvp_infer.synthetic import textured_pair

    left, right = textured_pair(np.random.default_rng(0), 96, 160, disparity)
    assert left.shape == right.shape == (96, 160, 3) and left.dtype == np.float32
    assert np.array_equal(left[:, disparity:], right[:, :-disparity])
    assert views_look_swapped(left, right, 96) is False and views_look_swapped(right, left, 96) is True
    make_pairs(tmp_path, 1, 96, 160, shift=disparity)
    files = read_image(tmp_path / "L" / "0000.png"), read_image(tmp_path / "R" / "0000.png")
    assert np.array_equal(files[0][:, disparity:], files[1][:, :-disparity])


ROWS_WARNING = "px apart (features matched between them, the median over the image)"


def moved(img: np.ndarray, down: float = 0.0, degrees: float = 0.0) -> np.ndarray:
    """``img`` shifted down by ``down`` px and turned by ``degrees`` about its centre (bilinear)."""
    import cv2

    h, w = img.shape[:2]
    m = cv2.getRotationMatrix2D((w / 2 - 0.5, h / 2 - 0.5), degrees, 1.0)
    m[1, 2] -= down
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("down,degrees,offset,unrectified", [
    (0, 0, 0.0, False), (0.5, 0, 0.5, False), (3, 0, 3.0, True), (0, 1.5, 2.5, True)])  # 1.5 deg: 96 px x sin
def test_rows_that_disagree_are_told_from_rectified_ones(down, degrees, offset, unrectified):
    """The row check's estimate of the median row offset follows the true one, and only an
    offset above ``ROWS_MISALIGNED_PX`` beyond what no offset explains counts as unrectified."""
    from icvp_infer.synthetic import textured_pair
    from icvp_infer.views import ROWS_MISALIGNED_PX, views_look_unrectified

    left, right = textured_pair(np.random.default_rng(0), 192, 384, 12)
    verdict = views_look_unrectified(left, moved(right, down, degrees))
    assert verdict is not None and verdict[0] is unrectified and abs(verdict[1] - offset) < 0.3, verdict
    assert 1 < ROWS_MISALIGNED_PX < 2


def test_pairs_without_features_get_no_row_verdict(views):
    from icvp_infer.views import row_misalignment

    blank, grey = np.zeros((96, 144, 3), np.float32), np.full((96, 144, 3), 128, np.float32)
    assert row_misalignment(blank, blank) is None and row_misalignment(grey, blank) is None
    left, right = views
    assert row_misalignment(left, right[::-1]) is None  # upside down: no stereo matches


def test_the_matcher_warns_once_on_rows_that_disagree_and_not_on_a_warm_up(reference_onnx, views):
    """The fixture pair as given gives the row check its verdict (no warning); shifted 3 px
    down it warns once per matcher, and a blank warm-up gives no verdict."""
    left, right = views
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        as_given = StereoMatcher(reference_onnx["general"], providers=["cpu"])
        as_given.warm_up(96, 144)
        assert as_given._rows_check.skips == 0  # no verdict yet
        as_given.predict(left, right)
        assert as_given._rows_check.skips > 0 and not as_given._rows_check.done
        as_given.predict(left, moved(right, 3))  # checked once a pair gave a verdict: no warning now
        assert not [w for w in seen if ROWS_WARNING in str(w.message)]
        shifted = StereoMatcher(reference_onnx["general"], providers=["cpu"])
        shifted.predict(left, moved(right, 3))
        shifted.predict(left, moved(right, 3))
        rows = [str(w.message) for w in seen if ROWS_WARNING in str(w.message)]
        assert len(rows) == 1 and rows[0].startswith("the views' rows look 3.") and "--rectify" in rows[0], rows


def test_a_pair_auto_keeps_at_its_probes_size_is_looked_at_as_matched(reference_onnx, views):
    """Where ``scale="auto"`` keeps the probe as the match, the row check looks at the probe's
    views: the fixture pair enlarged 4x with its right view 12 px down is 3 px down as matched."""
    import cv2

    left, right = (cv2.resize(v, (4 * v.shape[1], 4 * v.shape[0]), interpolation=cv2.INTER_CUBIC) for v in views)
    matcher = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    matcher.fitting_scale = lambda probe: 0.25  # as if its disparities were beyond 0.375's reach
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert matcher.match(left, moved(right, 12), scale="auto").scale == 0.25
    rows = [str(w.message) for w in seen if ROWS_WARNING in str(w.message)]
    assert len(rows) == 1 and rows[0].startswith("the views' rows look 3."), rows


def test_icvp_infer_names_rows_that_disagree(tmp_path, model):
    from .conftest import write_rgb

    write_rgb(tmp_path / "right_down.png", moved(read_image(RIGHT), 3).round().clip(0, 255).astype(np.uint8))
    r = invoke(LEFT, tmp_path / "right_down.png", "-o", tmp_path / "d.pfm", "--model", model)
    assert r.exit_code == 0 and "warning: the views' rows look 3." in r.output and (tmp_path / "d.pfm").is_file()
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "e.pfm", "--model", model)
    assert r.exit_code == 0 and ROWS_WARNING not in r.output


def test_the_view_checks_look_again_after_a_verdict(reference_onnx, views, monkeypatch):
    """After a verdict the swap and row checks look at one pair in ``VIEW_CHECK_EVERY`` (3 here),
    so a rig knocked in the middle of a stream is still warned of, once."""
    from icvp_infer import runtime

    monkeypatch.setattr(runtime, "VIEW_CHECK_EVERY", 3)
    left, right = views
    matcher = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    down = moved(right, 3)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for pair in ((left, right), (left, down), (left, down)):  # a verdict, then two pairs not looked at
            matcher.predict(*pair)
        assert not [w for w in seen if ROWS_WARNING in str(w.message)]
        for _ in range(4):  # the next one looked at warns, and that is the last look
            matcher.predict(left, down)
        assert len([w for w in seen if ROWS_WARNING in str(w.message)]) == 1 and matcher._rows_check.done
        matcher.predict(right, left)
        matcher.predict(right, left)  # the swap check's verdict was pair 1's: it looks at pair 4 and 7, as given
        assert not [w for w in seen if "swapped" in str(w.message)]
        matcher.predict(right, left)  # pair 10
        assert len([w for w in seen if "swapped" in str(w.message)]) == 1


def test_a_matcher_without_checks_looks_at_no_pair(reference_onnx, views):
    """``StereoMatcher(checks=False)``: swapped views, rows 3 px apart and disparities at the max
    give no warning and no look (so no time), and the disparity is the one the checks leave alone."""
    left, right = views
    quiet = StereoMatcher(reference_onnx["general"], providers=["cpu"], checks=False)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for pair in ((left, moved(right, 3)), (right, left)):  # a fresh matcher each: every pair is looked at
            checked = StereoMatcher(reference_onnx["general"], providers=["cpu"])
            assert np.array_equal(quiet.predict(*pair), checked.predict(*pair))
    said = " ".join(str(w.message) for w in seen)  # the checked matchers
    assert SWAP_WARNING in said and ROWS_WARNING in said
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for pair in ((right, left), (left, moved(right, 3)), (left, right)):
            quiet.predict(*pair)
    assert all(s.skips == 0 for s in (quiet._swap_check, quiet._rows_check, quiet._reach_check))


def test_a_stream_without_verdicts_is_looked_at_less_after_a_while(reference_onnx, monkeypatch):
    """Pairs that give the view checks no verdict (blank here) are looked at one after another only
    ``CHECK_PATIENCE`` times; then one in ``VIEW_CHECK_EVERY`` (4 here)."""
    from icvp_infer import runtime

    monkeypatch.setattr(runtime, "VIEW_CHECK_EVERY", 4)
    looks = []
    real = runtime.views_look_unrectified
    monkeypatch.setattr(runtime, "views_look_unrectified", lambda *pair: looks.append(1) or real(*pair))
    matcher = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    blank = np.zeros((96, 144, 3), np.uint8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", runtime.PairWarning)  # the test graph's reach warning on a blank pair
        for _ in range(runtime.CHECK_PATIENCE + 8):
            matcher.predict(blank, blank)
    assert len(looks) == runtime.CHECK_PATIENCE + 2  # then the 4th and the 8th pair after them
    assert not matcher._rows_check.done and not matcher._swap_check.done
