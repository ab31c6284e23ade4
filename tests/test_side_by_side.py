"""Side-by-side input (``--side-by-side``): one image holding both views, left view in its left half."""

from __future__ import annotations

import numpy as np
import pytest

from icvp_infer import io as sio
from icvp_infer.errors import ImageError

from .conftest import LEFT, RIGHT, read_rgb, write_rgb
from .conftest import invoke_infer as invoke


def side_by_side(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    return np.concatenate([left, right], axis=1)


@pytest.fixture(scope="module")
def fixture_disparity(model, tmp_path_factory) -> np.ndarray:
    """The CLI's disparity of the fixture pair given as two files."""
    out = tmp_path_factory.mktemp("two_files") / "d.pfm"
    r = invoke(LEFT, RIGHT, "-o", out, "--model", model)
    assert r.exit_code == 0, r.output
    return sio.read_pfm(out)


def test_a_side_by_side_image_gives_the_disparity_of_its_two_halves(tmp_path, model, fixture_disparity):
    sbs = write_rgb(tmp_path / "frame.png", side_by_side(read_rgb(LEFT), read_rgb(RIGHT)))
    r = invoke(sbs, "--side-by-side", "-o", tmp_path / "d.pfm", "--model", model, "--color", tmp_path / "c.png")
    assert r.exit_code == 0, r.output
    assert np.array_equal(sio.read_pfm(tmp_path / "d.pfm"), fixture_disparity)
    assert sio.decode_image(tmp_path / "c.png").shape[:2] == fixture_disparity.shape  # the left view's size
    r = invoke(sbs, "--side-by-side", "-o", tmp_path, "--model", model)  # a folder: named after the image
    assert r.exit_code == 0 and np.array_equal(sio.read_pfm(tmp_path / "frame.pfm"), fixture_disparity), r.output


def test_a_camera_that_puts_the_right_view_first_is_warned_about_and_read_with_right_half_first(
        tmp_path, model, fixture_disparity):
    sbs = write_rgb(tmp_path / "frame.png", side_by_side(read_rgb(RIGHT), read_rgb(LEFT)))
    r = invoke(sbs, "--side-by-side", "-o", tmp_path / "as_given.pfm", "--model", model)
    assert r.exit_code == 0 and "warning: the views look swapped" in r.output, r.output
    r = invoke(sbs, "--side-by-side", "--right-half-first", "-o", tmp_path / "d.pfm", "--model", model,
               "--color", tmp_path / "c.png")
    assert r.exit_code == 0 and "swapped" not in r.output.replace(str(tmp_path), ""), r.output
    assert np.array_equal(sio.read_pfm(tmp_path / "d.pfm"), fixture_disparity)
    r = invoke(LEFT, RIGHT, "--right-half-first", "-o", tmp_path / "x.pfm", "--model", model)
    assert r.exit_code == 2 and "--right-half-first is for --side-by-side images; for two inputs, swap LEFT and RIGHT" \
        in r.output and not (tmp_path / "x.pfm").exists()


def test_a_side_by_side_rig_is_rectified_after_the_split(tmp_path, model):
    from .test_rectification import make_rig, write_rig

    rig = make_rig()
    write_rig(tmp_path / "rig.yml", rig)
    raw = rig.unrectify(read_rgb(LEFT), read_rgb(RIGHT))
    left, right = write_rgb(tmp_path / "l.png", raw[0]), write_rgb(tmp_path / "r.png", raw[1])
    sbs = write_rgb(tmp_path / "sbs.png", side_by_side(*raw))
    for args, out in (([left, right], "two.pfm"), ([sbs, "--side-by-side"], "sbs.pfm")):
        r = invoke(*args, "-o", tmp_path / out, "--model", model, "--rectify", tmp_path / "rig.yml")
        assert r.exit_code == 0, r.output
    assert np.array_equal(sio.read_pfm(tmp_path / "sbs.pfm"), sio.read_pfm(tmp_path / "two.pfm"))


def test_a_side_by_side_batch_goes_past_an_odd_width_and_mirrors_scene_folders(tmp_path, model, fixture_disparity):
    pair = read_rgb(LEFT), read_rgb(RIGHT)
    for scene in ("s1", "s2"):
        (tmp_path / "in" / scene).mkdir(parents=True)
        write_rgb(tmp_path / "in" / scene / "frame.png", side_by_side(*pair))
    write_rgb(tmp_path / "in" / "s2" / "odd.png", side_by_side(pair[0], pair[1][:, :-1]))
    (tmp_path / "in" / "s2" / "notes.txt").write_text("not an image")
    glob = str(tmp_path / "in" / "*" / "*.png")
    dry = invoke(glob, "--side-by-side", "-o", tmp_path / "out", "--dry-run")
    assert dry.exit_code == 0 and dry.output.count("(side by side) ->") == 3, dry.output
    assert not (tmp_path / "out").exists()
    r = invoke(glob, "--side-by-side", "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == 1, r.output
    assert "odd.png is 287 px wide: a side-by-side image holds two views of equal width" in r.output
    assert "2 of 3 pairs written" in r.output
    for scene in ("s1", "s2"):
        assert np.array_equal(sio.read_pfm(tmp_path / "out" / scene / "frame.pfm"), fixture_disparity)
    assert not (tmp_path / "out" / "s2" / "odd.pfm").exists()
    folder = invoke(tmp_path / "in" / "s1", "--side-by-side", "-o", tmp_path / "flat", "--model", model)
    assert folder.exit_code == 0 and (tmp_path / "flat" / "frame.pfm").is_file(), folder.output


@pytest.mark.parametrize("args, message", [
    ([LEFT, RIGHT, "--side-by-side"], "--side-by-side reads both views from"),
    ([LEFT], "RIGHT is missing: give the right image, folder or glob (or --side-by-side"),
])
def test_side_by_side_and_right_conflict_or_are_missing(tmp_path, model, args, message):
    r = invoke(*args, "-o", tmp_path / "d.pfm", "--model", model)
    assert r.exit_code == 2 and message in r.output and not list(tmp_path.iterdir()), r.output


def test_a_side_by_side_output_may_not_replace_its_input(tmp_path, model):
    sbs = write_rgb(tmp_path / "frame.png", side_by_side(read_rgb(LEFT), read_rgb(RIGHT)))
    before = sbs.read_bytes()
    r = invoke(sbs, "--side-by-side", "-o", tmp_path / "d.pfm", "--color", sbs, "--model", model)
    assert r.exit_code == 2 and "is an input image" in r.output and sbs.read_bytes() == before, r.output


def test_split_side_by_side_gives_views_of_the_halves():
    image = np.arange(2 * 6 * 3).reshape(2, 6, 3)
    left, right = sio.split_side_by_side(image)
    assert np.array_equal(left, image[:, :3]) and np.array_equal(right, image[:, 3:])
    assert np.shares_memory(left, image)  # no copy until the network's input is made
    with pytest.raises(ImageError, match="cam.png is 5 px wide"):
        sio.split_side_by_side(np.zeros((2, 5)), "cam.png")
