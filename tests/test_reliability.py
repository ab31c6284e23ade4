"""Misuse a demanding user hits: memory, globs, clobbered outputs, formats, late checks, messages.

Each case ends in one line and a non-zero exit, or in a correct result, never in a traceback, a
lost output or a clobbered file.
"""

from __future__ import annotations

import json
import os
import re
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import icvp_infer.runtime as runtime
from icvp_infer import StereoMatcher, limits
from icvp_infer import io as sio
from icvp_infer.errors import ImageError, InputError, MemoryLimitError, ModelError
from icvp_infer.memory import parse_max_memory

from .conftest import LEFT, RIGHT, write_rgb
from .conftest import invoke_infer as invoke

runner = CliRunner()



def one_line_error(result, code: int = 1) -> str:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if "error:" in line]
    assert len(errors) == 1, result.output
    return errors[0]


# --- Memory ---

def test_pair_beyond_memory_fails_before_inference_with_a_scale(tmp_path, model, monkeypatch):
    monkeypatch.setattr(runtime, "available_mb", lambda: 400.0)
    big = np.zeros((960, 1440, 3), np.uint8)
    left, right = write_rgb(tmp_path / "l.png", big), write_rgb(tmp_path / "r.png", big)
    line = one_line_error(invoke(left, right, "-o", tmp_path / "d.pfm", "--model", model))
    assert "needs about" in line and "400 MB available" in line and "--scale 0." in line
    assert not list(tmp_path.glob("*.pfm"))


def test_pair_beyond_memory_is_refused_before_the_float_copy(tmp_path, reference_onnx, monkeypatch):
    """The memory check comes before the float32 conversion (4x a uint8 image): refusing a pair
    takes about its decoded uint8 size, not five times it."""
    import tracemalloc

    monkeypatch.setattr(runtime, "available_mb", lambda: 300.0)
    m = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    big = np.zeros((2000, 3000, 3), np.uint8)
    left, right = write_rgb(tmp_path / "l.png", big), write_rgb(tmp_path / "r.png", big)
    tracemalloc.start()
    try:
        with pytest.raises(MemoryLimitError, match="a 3000x2000 pair needs about"):
            m.match_files(left, right)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    uint8_pair = 2 * big.nbytes
    assert uint8_pair <= peak < 2 * uint8_pair, (peak, uint8_pair)  # float32 copies alone would be 4x


def test_max_memory_auto_downscales_with_a_warning(tmp_path, model, monkeypatch):
    monkeypatch.setattr(runtime, "available_mb", lambda: 400.0)
    big = np.zeros((960, 1440, 3), np.uint8)
    left, right = write_rgb(tmp_path / "l.png", big), write_rgb(tmp_path / "r.png", big)
    r = invoke(left, right, "-o", tmp_path / "d.pfm", "--model", model, "--max-memory", "auto")
    assert r.exit_code == 0, r.output
    assert "warning:" in r.output and "matching at" in r.output
    assert sio.read_pfm(tmp_path / "d.pfm").shape == (960, 1440)


def test_scale_suggested_fits(reference_onnx, monkeypatch):
    monkeypatch.setattr(runtime, "available_mb", lambda: 350.0)
    m = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    with pytest.raises(MemoryLimitError) as info:
        m.match(np.zeros((960, 1440, 3), np.uint8), np.zeros((960, 1440, 3), np.uint8))
    scale = float(str(info.value).split("--scale ")[1].split()[0])
    assert m.estimate_memory_mb(round(960 * scale), round(1440 * scale)) <= 350 < m.estimate_memory_mb(960, 1440)


def test_batch_goes_on_past_a_pair_beyond_memory(tmp_path, model, reference_pair, monkeypatch):
    matcher = StereoMatcher(model)  # this CPU's rule: the available memory lies between the two pairs' needs
    need = matcher.pair_memory_mb(96, 144), matcher.pair_memory_mb(960, 1440)
    assert need[0] < need[1]
    monkeypatch.setattr(runtime, "available_mb", lambda: sum(need) / 2)
    (tmp_path / "L").mkdir()
    (tmp_path / "R").mkdir()
    for name, img in (("a.png", reference_pair), ("big.png", (np.zeros((960, 1440, 3), np.uint8),) * 2)):
        write_rgb(tmp_path / "L" / name, img[0])
        write_rgb(tmp_path / "R" / name, img[1])
    r = invoke(tmp_path / "L", tmp_path / "R", "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == 1 and "big.png: a 1440x960 pair needs about" in r.output
    assert "1 of 2 pairs written" in r.output and (tmp_path / "out" / "a.pfm").is_file()


def test_allocation_failure_is_one_line(tmp_path, model, monkeypatch):
    def fail(self, left, right):
        raise RuntimeError("[ONNXRuntimeError] : 6 : RUNTIME_EXCEPTION : Failed to allocate memory for buffer\n...")

    monkeypatch.setattr("icvp_infer.backends.OpenVinoEngine.run", fail)
    monkeypatch.setattr("icvp_infer.backends.OrtEngine.run", fail)
    line = one_line_error(invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model))
    assert "out of memory" in line and "--scale" in line


def test_huge_size_option_fails_before_resizing(tmp_path, model):
    line = one_line_error(invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--size", "20000x20000"))
    assert "resized to 20000x20000 needs about" in line and "--scale" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("size", [(144, 240), (240, 384)])
def test_memory_rule_holds_at_small_sizes(size):
    """The peak the runtime estimates is what a fresh process measures (bundled default model,
    default path), within 25 % + 60 MB: the rule is the upper envelope of two CPUs (an Intel Xeon
    with AMX, an AMD EPYC), and another CPU's kernels may lay out memory somewhat differently."""
    from icvp_infer.benchmarks.bench import Model, Settings, measure
    from icvp_infer.models import bundled_model

    matcher = StereoMatcher(bundled_model())
    row = measure(Model("bundled", onnx=bundled_model()), "default", f"{size[0]}x{size[1]}",
                  Settings(runs=1, warmup=0), Path("."))
    assert row.status == "ok", row.reason
    estimate = matcher.estimate_memory_mb(*size)
    assert abs(row.memory_mb - estimate) <= 0.25 * estimate + 60, (row.memory_mb, estimate)


def test_memory_too_small_for_the_smallest_pair_says_so(reference_onnx, monkeypatch):
    m = StereoMatcher(reference_onnx["general"], providers=["cpu"], max_memory="auto")
    monkeypatch.setattr(runtime, "available_mb", lambda: m.memory_rule.base_mb * 0.5)
    with pytest.raises(MemoryLimitError, match="too little even at 48x48, the smallest size the model matches"):
        m.match(np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640, 3), np.uint8))


def test_a_fit_below_the_smallest_scale_suggests_a_size(reference_onnx, monkeypatch):
    """A 20000x20000 pair that fits only below --scale 0.05 gets a --size it can use instead."""
    m = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    budget = m.estimate_memory_mb(600, 600)
    monkeypatch.setattr(runtime, "available_mb", lambda: budget)
    with pytest.raises(MemoryLimitError) as info:
        m._fit_memory(20000, 20000, (20000, 20000), 1)
    size = re.search(r"use --size (\d+)x(\d+) or less", str(info.value))
    assert size, info.value
    assert 48 <= int(size[1]) < 0.05 * 20000 and m.estimate_memory_mb(int(size[1]), int(size[2])) <= budget


def test_max_memory_values():
    assert parse_max_memory("4GB") == 4096 and parse_max_memory("1500") == 1500 and parse_max_memory("auto") == "auto"
    with pytest.raises(ValueError, match="max-memory must be"):
        parse_max_memory("lots")


# --- Pairing ---

def test_batch_output_that_is_a_file_is_refused_before_any_folder_is_made(tmp_path, model, reference_pair):
    for side, image in (("L", reference_pair[0]), ("R", reference_pair[1])):
        (tmp_path / side).mkdir()
        write_rgb(tmp_path / side / "a.png", image)
    (tmp_path / "taken").write_text("")
    line = one_line_error(invoke(tmp_path / "L", tmp_path / "R", "-o", tmp_path / "out", "--color",
                                 tmp_path / "taken", "--model", model))
    assert line.endswith(f"{tmp_path / 'taken'} is a file, not a folder"), line
    line = one_line_error(invoke(tmp_path / "L", tmp_path / "R", "-o", tmp_path / "out", "--color",
                                 tmp_path / "taken" / "sub", "--model", model))
    assert line.endswith(f"cannot create folder {tmp_path / 'taken' / 'sub'}: {tmp_path / 'taken'} is a file"), line
    assert not (tmp_path / "out").exists()


def test_question_mark_and_bracket_globs_pair_everything(tmp_path, model, reference_pair):
    for i in range(3):
        write_rgb(tmp_path / f"f{i}_left.png", reference_pair[0])
        write_rgb(tmp_path / f"f{i}_right.png", reference_pair[1])
    write_rgb(tmp_path / "f9_right.png", reference_pair[1])  # right only
    r = invoke(tmp_path / "f?_left.png", tmp_path / "f?_right.png", "-o", tmp_path / "q", "--model", model)
    assert r.exit_code == 1 and "3 of 4 pairs written" in r.output
    assert "f9_right.png: no left image" in r.output
    assert sorted(p.name for p in (tmp_path / "q").iterdir()) == [f"f{i}_left.pfm" for i in range(3)]
    r = invoke(tmp_path / "f[01]_left.png", tmp_path / "f[01]_right.png", "-o", tmp_path / "b", "--model", model)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["f0_left.pfm", "f1_left.pfm"]


def test_an_existing_file_with_glob_characters_is_one_pair(tmp_path, model, reference_pair):
    """``scene[1]/left.png`` names a file; as a glob it would match ``scene1/left.png``."""
    folder = tmp_path / "scene[1]"
    folder.mkdir()
    left, right = write_rgb(folder / "left.png", reference_pair[0]), write_rgb(folder / "right.png", reference_pair[1])
    r = invoke(left, right, "-o", tmp_path / "d.pfm", "--model", model)
    assert r.exit_code == 0, r.output
    assert sio.read_pfm(tmp_path / "d.pfm").shape == reference_pair[0].shape[:2]


def test_a_glob_inside_a_folder_with_brackets_in_its_name(tmp_path, model, reference_pair):
    """``run[2]/*_left.png``: the folder exists as named, so its brackets are no character class
    (as a glob, ``run[2]`` would only match ``run2``)."""
    folder = tmp_path / "run[2]"
    folder.mkdir()
    for i in range(2):
        write_rgb(folder / f"f{i}_left.png", reference_pair[0])
        write_rgb(folder / f"f{i}_right.png", reference_pair[1])
    r = invoke(folder / "*_left.png", folder / "*_right.png", "-o", tmp_path / "o", "--model", model)
    assert r.exit_code == 0 and "2 of 2 pairs written" in r.output, r.output
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["f0_left.pfm", "f1_left.pfm"]


@pytest.mark.parametrize("link", ["symlink", "hardlink"])
def test_one_file_under_two_names_is_not_a_pair(tmp_path, model, reference_pair, link):
    left = write_rgb(tmp_path / "left.png", reference_pair[0])
    other = tmp_path / "right.png"
    other.symlink_to(left) if link == "symlink" else os.link(left, other)
    line = one_line_error(invoke(left, other, "-o", tmp_path / "d.pfm", "--model", model), 2)
    assert line.endswith(f"{left} is given as both the left and the right image"), line
    assert not (tmp_path / "d.pfm").exists()


def test_one_folder_under_two_names_is_refused(tmp_path, model):
    (tmp_path / "L").mkdir()
    (tmp_path / "R").symlink_to(tmp_path / "L")
    line = one_line_error(invoke(tmp_path / "L", tmp_path / "R", "-o", tmp_path / "o", "--model", model), 2)
    assert line.endswith(f"{tmp_path / 'L'} and {tmp_path / 'R'} are the same folder: each image would be matched "
                         "with itself"), line
    assert not (tmp_path / "o").exists()


def test_a_glob_over_scene_folders_mirrors_them(tmp_path, model, reference_pair):
    """Middlebury / ETH3D keep each scene in a folder of its own (``SCENE/im0.png``): outputs
    mirror the tree below the glob's literal root instead of all being ``im0``."""
    for scene in ("Adirondack", "Jadeplant"):
        (tmp_path / "mb" / scene).mkdir(parents=True)
        write_rgb(tmp_path / "mb" / scene / "im0.png", reference_pair[0])
        write_rgb(tmp_path / "mb" / scene / "im1.png", reference_pair[1])
    r = invoke(tmp_path / "mb" / "*" / "im0.png", tmp_path / "mb" / "*" / "im1.png", "-o", tmp_path / "o",
               "--mask", tmp_path / "m", "--model", model)
    assert r.exit_code == 0, r.output
    for scene in ("Adirondack", "Jadeplant"):
        assert sio.read_pfm(tmp_path / "o" / scene / "im0.pfm").shape == reference_pair[0].shape[:2]
        assert (tmp_path / "m" / scene / "im0.png").is_file()
    assert sorted(p.relative_to(tmp_path).as_posix() for p in (tmp_path / "o").rglob("*.pfm")) == [
        "o/Adirondack/im0.pfm", "o/Jadeplant/im0.pfm"]


def test_two_inputs_mapping_to_one_output_are_refused(tmp_path, model, reference_pair):
    for side, img in (("L", reference_pair[0]), ("R", reference_pair[1])):
        (tmp_path / side).mkdir()
        write_rgb(tmp_path / side / "a.png", img)
        write_rgb(tmp_path / side / "a.jpg", img)
    line = one_line_error(invoke(tmp_path / "L", tmp_path / "R", "-o", tmp_path / "out", "--model", model), 2)
    assert "a.jpg" in line and "a.png" in line and "a.pfm" in line
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


@pytest.mark.parametrize("case", ["color_is_output", "output_is_input", "batch_color_is_output"])
def test_outputs_never_clobber_each_other_or_inputs(tmp_path, model, reference_pair, case):
    left = write_rgb(tmp_path / "left.png", reference_pair[0])
    right = write_rgb(tmp_path / "right.png", reference_pair[1])
    before = left.read_bytes()
    if case == "color_is_output":
        args = [left, right, "-o", tmp_path / "x.png", "--color", tmp_path / "x.png"]
    elif case == "output_is_input":
        args = [left, right, "-o", left]
    else:
        (tmp_path / "L").mkdir()
        (tmp_path / "R").mkdir()
        write_rgb(tmp_path / "L" / "a.png", reference_pair[0])
        write_rgb(tmp_path / "R" / "a.png", reference_pair[1])
        args = [tmp_path / "L", tmp_path / "R", "-o", tmp_path / "o", "--format", "png", "--color", tmp_path / "o"]
    line = one_line_error(invoke(*args, "--model", model), 2)
    assert "refusing" in line or "would both write" in line or "two outputs" in line
    assert left.read_bytes() == before and not (tmp_path / "x.png").exists()
    assert not list((tmp_path / "o").glob("*")) if (tmp_path / "o").exists() else True


@pytest.mark.parametrize("folder_side", ["left", "right"])
def test_folder_with_a_file_is_explained(tmp_path, model, folder_side):
    (tmp_path / "L").mkdir()
    args = (tmp_path / "L", RIGHT) if folder_side == "left" else (RIGHT, tmp_path / "L")
    line = one_line_error(invoke(*args, "-o", tmp_path / "o", "--model", model), 2)
    assert f"{tmp_path / 'L'} is a folder but {RIGHT} is not" in line


@pytest.mark.parametrize("flag,name,what", [("-o", "out.pfm", "output"), ("--color", "col.png", "colour view")])
def test_a_file_name_as_a_batchs_folder_is_refused(tmp_path, model, flag, name, what):
    """``-o out.pfm`` for a batch made a folder named out.pfm: likely a single pair meant."""
    for side, image in (("L", LEFT), ("R", RIGHT)):
        (tmp_path / side).mkdir()
        write_rgb(tmp_path / side / "a.png", sio.read_image(image))
    args = {"-o": tmp_path / "o", flag: tmp_path / name}
    line = one_line_error(invoke(tmp_path / "L", tmp_path / "R", *[x for kv in args.items() for x in kv],
                                 "--model", model), 2)
    assert f"{tmp_path / name} names a {what} file, but a batch writes one per pair into a folder" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["L", "R"]


def test_a_batch_whose_model_fails_to_load_leaves_no_output_folder(tmp_path):
    """The output folders are made once the model has loaded: a graph that cannot be read (or a
    provider that cannot run it) fails in one line and leaves nothing behind."""
    for side, image in (("L", LEFT), ("R", RIGHT)):
        (tmp_path / "in" / side / "scene").mkdir(parents=True)
        write_rgb(tmp_path / "in" / side / "scene" / "a.png", sio.read_image(image))
    fake = tmp_path / "fake.onnx"
    fake.write_text("not a graph")
    line = one_line_error(invoke(str(tmp_path / "in" / "L" / "*" / "a.png"), str(tmp_path / "in" / "R" / "*" / "a.png"),
                                 "-o", tmp_path / "out" / "disp", "--color", tmp_path / "col", "--model", fake))
    assert "not a loadable ONNX model" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fake.onnx", "in"]


def test_a_single_pairs_output_into_an_existing_folder_is_named_after_the_left_image(tmp_path, model):
    """As ``cp a.png dir/``: the file a batch would write there, by --format for the disparity."""
    (tmp_path / "o").mkdir()
    (tmp_path / "c").mkdir()
    stem = Path(LEFT).stem
    result = invoke(LEFT, RIGHT, "-o", tmp_path / "o", "--format", "npy", "--color", tmp_path / "c", "--model", model)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [f"{stem}.npy"]
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == [f"{stem}.png"]
    assert np.load(tmp_path / "o" / f"{stem}.npy").shape == sio.read_image(LEFT).shape[:2]
    clash = one_line_error(invoke(LEFT, RIGHT, "-o", tmp_path / "o", "--format", "png", "--color", tmp_path / "o",
                                  "--model", model), 2)
    assert f"{tmp_path / 'o' / stem}.png is given for two outputs of {LEFT}" in clash
    bad = one_line_error(invoke(LEFT, RIGHT, "-o", tmp_path / "o", "--format", "jpg", "--model", model), 2)
    assert "--format must be one of pfm, png, npy, got 'jpg'" in bad


# --- Formats ---

def test_an_output_that_is_a_symlink_is_written_through(tmp_path, model):
    (tmp_path / "runs").mkdir()
    target = tmp_path / "runs" / "d.pfm"
    sio.write_pfm(target, np.zeros((2, 2), np.float32))
    (tmp_path / "latest.pfm").symlink_to(target)
    (tmp_path / "new.pfm").symlink_to(tmp_path / "runs" / "new.pfm")  # dangling: the target is made
    for link in ("latest.pfm", "new.pfm"):
        r = invoke(LEFT, RIGHT, "-o", tmp_path / link, "--model", model)
        assert r.exit_code == 0, r.output
        assert (tmp_path / link).is_symlink()
    assert np.array_equal(sio.read_pfm(target), sio.read_pfm(tmp_path / "runs" / "new.pfm"))
    assert sio.read_pfm(target).shape == sio.decode_image(LEFT).shape[:2]
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["d.pfm", "new.pfm"]  # no temporary left
    (tmp_path / "input.png").symlink_to(LEFT)
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "input.png", "--model", model)  # a link to an input: refused
    assert r.exit_code == 2 and "is an input image: refusing to overwrite it" in r.output


def test_png16_clipping_warns_with_a_count(tmp_path):
    disp = np.full((4, 5), 10.0, np.float32)
    disp[0, :3] = 300.0
    with pytest.warns(RuntimeWarning, match="3 pixels above 255.996 px clipped"):
        sio.write_png16(tmp_path / "d.png", disp)
    assert sio.read_png16(tmp_path / "d.png")[0, 0] == pytest.approx(255.996, abs=1e-3)


def jpeg_with_orientation(path: Path, rgb: np.ndarray, orientation: int) -> Path:
    """``rgb`` stored as a JPEG (quality 100) whose EXIF says how to turn it upright: 1 as
    stored, 3 by 180 degrees, 6 by 90 degrees clockwise, 8 counter-clockwise."""
    import struct

    import cv2

    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 100])
    tiff = (b"II*\x00" + struct.pack("<IH", 8, 1) + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0)
            + struct.pack("<I", 0))  # one IFD entry: Orientation, a SHORT
    app1 = b"Exif\x00\x00" + tiff
    data = jpeg.tobytes()
    path.write_bytes(data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:])
    return path


def test_an_images_exif_orientation_turns_it_upright(tmp_path, model):
    left, right = (sio.decode_image(p) for p in (LEFT, RIGHT))
    stored = np.rot90(left)  # a portrait photo's pixels as a phone stores them: upright is 90 degrees clockwise
    as_stored = sio.decode_image(jpeg_with_orientation(tmp_path / "o1.jpg", stored, 1))
    assert as_stored.shape == stored.shape
    assert np.array_equal(sio.decode_image(jpeg_with_orientation(tmp_path / "o6.jpg", stored, 6)),
                          np.rot90(as_stored, -1))
    assert np.array_equal(sio.decode_image(jpeg_with_orientation(tmp_path / "o8.jpg", stored, 8)),
                          np.rot90(as_stored, 1))
    assert np.array_equal(sio.decode_image(jpeg_with_orientation(tmp_path / "o3.jpg", stored, 3)),
                          as_stored[::-1, ::-1])
    paths = [jpeg_with_orientation(tmp_path / f"{side}.jpg", np.rot90(img), 6)
             for side, img in (("l", left), ("r", right))]
    r = invoke(*paths, "-o", tmp_path / "d.pfm", "--model", model)
    assert r.exit_code == 0, r.output
    disparity = sio.read_disparity(tmp_path / "d.pfm")
    assert disparity.shape == left.shape[:2]  # matched upright, along the rows the picture shows
    upright = [np.rot90(sio.decode_image(jpeg_with_orientation(tmp_path / f"{side}1.jpg", np.rot90(img), 1)), -1)
               for side, img in (("l", left), ("r", right))]
    assert np.array_equal(disparity, StereoMatcher(model).match(*upright).disparity)


def test_float_image_in_unit_range_is_scaled(tmp_path):
    rgb = np.random.default_rng(0).random((6, 7, 3)).astype(np.float32)
    with pytest.warns(RuntimeWarning, match=r"\[0, 1\]: scaled by 255"):
        out = sio.to_rgb_float(rgb)
    assert np.allclose(out, rgb * 255)
    assert np.array_equal(sio.to_rgb_float(rgb * 200), rgb * 200)  # 0..255 floats stay


@pytest.mark.parametrize("image,message", [
    (np.zeros((3, 40, 60), np.uint8), "channels first? use img.transpose(1, 2, 0)"),
    (np.zeros((0, 60, 3), np.uint8), "empty image (60x0)"),
    (np.full((4, 5, 3), np.nan, np.float32), "image has 60 NaN or infinite values"),
    (np.linspace(-2, 2, 60, dtype=np.float32).reshape(4, 5, 3), "not a normalised image"),
    (np.full((4, 5, 3), 4000.0, np.float32), "float image with values in [4000, 4000]"),
    (np.full((4, 5, 3), 4000, np.int32), "int32 image with values in [4000, 4000]: expected 0..255, or uint16"),
    ("left.png", "got the path 'left.png': use match_files"),
    (np.zeros((1, 40, 60, 3), np.uint8), "got a batch of shape (1, 40, 60, 3): match one pair at a time (img[0])"),
    (Path("left.png"), "got the path 'left.png': use match_files"),
    (None, "got None (cv2.imread gives None for a missing or unreadable file)"),
])
def test_images_of_another_layout_or_range_are_refused(image, message):
    with pytest.raises(ImageError, match=re.escape(message)):
        sio.to_rgb_float(image)


def test_float_and_integer_images_near_their_range_are_taken():
    rgb = np.random.default_rng(1).random((6, 7, 3)).astype(np.float32)
    with pytest.warns(RuntimeWarning, match=r"\[0, 1\]: scaled by 255"):  # a 0..1 image after a bicubic resize
        assert np.allclose(sio.to_rgb_float(rgb * 1.04 - 0.02), (rgb * 1.04 - 0.02) * 255)
    assert np.array_equal(sio.to_rgb_float(rgb * 270 - 8), rgb * 270 - 8)  # 0..255 with an overshoot
    assert np.array_equal(sio.to_rgb_float((rgb * 255).astype(np.int64)), (rgb * 255).astype(np.int64))


def _disk_fills_after(monkeypatch, files: int) -> None:
    """os.fsync fails with ENOSPC (as on a full disk) once ``files`` files were flushed."""
    import errno

    real, flushed = os.fsync, []

    def fsync(fd):
        if len(flushed) >= files:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        flushed.append(fd)
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def test_write_failure_names_the_file_and_leaves_nothing(tmp_path, model, monkeypatch):
    _disk_fills_after(monkeypatch, 1)
    line = one_line_error(invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--color", tmp_path / "c.png",
                                 "--model", model))
    assert line.endswith(f"cannot write {tmp_path / 'c.png'}: No space left on device"), line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.pfm"]  # no temporary file, no half-written c.png


def test_long_output_names_are_written_or_refused_before_inference(tmp_path, model):
    """A 250-byte name is written (its temporary file's name is cut to fit); a name past the
    filesystem's limit, output or input, is one line before the model is loaded."""
    long = tmp_path / ("d" * 246 + ".pfm")
    r = invoke(LEFT, RIGHT, "-o", long, "--model", model)
    assert r.exit_code == 0, r.output
    assert sio.read_pfm(long).shape == (96, 144) and [p.name for p in tmp_path.iterdir()] == [long.name]
    too_long = tmp_path / ("d" * 300 + ".pfm")
    line = one_line_error(invoke(LEFT, RIGHT, "-o", too_long, "--model", model))
    assert line.endswith(f"{too_long}: File name too long"), line
    line = one_line_error(invoke(tmp_path / ("l" * 300 + ".png"), RIGHT, "-o", tmp_path / "x.pfm", "--model", model))
    assert line.endswith(f"{tmp_path / ('l' * 300 + '.png')}: File name too long"), line


def test_skip_existing_redoes_an_empty_output(tmp_path, model):
    (tmp_path / "d.pfm").write_bytes(b"")
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--skip-existing")
    assert r.exit_code == 0 and sio.read_pfm(tmp_path / "d.pfm").shape == (96, 144), r.output


def test_batch_stops_when_the_disk_is_full(tmp_path, model, reference_pair, monkeypatch):
    """Every later pair would fail the same way: no inference after the pair under way while the
    write failed (c, matched as b's outputs were written), that one and the rest counted as not
    run and left unwritten, and --skip-existing resumes once there is room."""
    for side, image in (("L", reference_pair[0]), ("R", reference_pair[1])):
        (tmp_path / side).mkdir()
        for name in "abcd":
            write_rgb(tmp_path / side / f"{name}.png", image)
    matched = []
    real_match = StereoMatcher.match
    monkeypatch.setattr(StereoMatcher, "match", lambda self, *a, **k: matched.append(1) or real_match(self, *a, **k))
    _disk_fills_after(monkeypatch, 1)
    args = [tmp_path / "L", tmp_path / "R", "-o", tmp_path / "o", "--model", model]
    r = invoke(*args)
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert f"failed: {tmp_path / 'L' / 'b.png'}: cannot write {tmp_path / 'o' / 'b.pfm'}: No space left" in r.output
    assert ("1 of 4 pairs written to" in r.output and "; stopped (cannot write" in r.output
            and "2 pairs not run: rerun with --skip-existing to resume" in r.output), r.output
    assert len(matched) == 3 and sorted(p.name for p in (tmp_path / "o").iterdir()) == ["a.pfm"]
    monkeypatch.undo()
    r = invoke(*args, "--skip-existing")
    assert r.exit_code == 0 and "3 of 4 pairs written" in r.output and "1 already there" in r.output, r.output


def test_outputs_get_the_umask_mode(tmp_path, model):
    old = os.umask(0o022)
    try:
        r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--mask", tmp_path / "m.png")
    finally:
        os.umask(old)
    assert r.exit_code == 0, r.output
    for name in ("d.pfm", "m.png"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644


# --- Checks before inference ---

@pytest.mark.parametrize("args,message", [
    (["--color-range", "0:1.2.3", "--color", "C.png"], "--color-range must be MIN:MAX"),
    (["--color-range", "0:50"], "--color-range is the range of --color: give --color too"),
    (["--format", "png"], "--format png contradicts"),
    (["--focal", "500", "--baseline", "0.1"], "a calibration is for --depth and --ply: give one of them"),
    (["--max-depth", "5"], "--max-depth limits --depth and --ply: give one of them"),
    (["--mask", "MASK.jpg"], "unknown mask format '.jpg'"),
    (["--color", "C.tif"], "unknown colour view format '.tif'"),
    (["--depth", "DEPTH", "--focal", "500", "--baseline", "0.1"],
     "has no extension: give a file for the depth (.pfm, .npy, .png) or a folder that exists"),
    (["--max-memory", "lots"], "--max-memory must be"),
    (["--provider", "cpu", "--precision", "bf16"], "precision bf16 needs the openvino provider"),
    (["--workers", "3"], "--workers and --ray-address need --engine ray"),
    (["--ray-address", "auto"], "--workers and --ray-address need --engine ray"),
])
def test_bad_options_fail_before_anything_is_written(tmp_path, model, args, message):
    args = [str(tmp_path / a) if a.isupper() else a for a in args]
    line = one_line_error(invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, *args), 2)
    assert message in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args,message", [
    (["--scale", "nan"], "Invalid value for '--scale': expected auto or a number from 0.05 to 8, got 'nan'"),
    (["--scale", "0.01"], "Invalid value for '--scale': expected auto or a number from 0.05 to 8, got '0.01'"),
    (["--scale", "half"], "Invalid value for '--scale': expected auto or a number from 0.05 to 8, got 'half'"),
    (["--lr-check", "inf"], "Invalid value for '--lr-check': expected a number of at least 0, got 'inf'"),
    (["--max-depth", "0"], "Invalid value for '--max-depth': expected a number above 0, got '0'"),
])
def test_non_finite_or_out_of_range_numbers_are_named(tmp_path, args, message):
    """Through the console entry point, as a user sees it: one line, exit 2 (typer's own range
    check called ``nan`` "greater than 8")."""
    proc = subprocess.run([sys.executable, "-m", "icvp_infer.cli.infer", LEFT, RIGHT, "-o", tmp_path / "d.pfm", *args],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == [f"icvp-infer: error: {message} (see icvp-infer --help)"]
    assert list(tmp_path.iterdir()) == []


def test_pairs_smaller_than_the_model_are_refused(tmp_path, model, reference_onnx):
    line = one_line_error(invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--size", "40x400"), 2)
    assert "--size 40x400 is smaller than 48x48 px, the smallest size the model matches" in line
    assert list(tmp_path.iterdir()) == []
    m = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    tiny = np.zeros((5, 7, 3), np.uint8)
    with pytest.raises(InputError, match="a 7x5 pair is smaller than 48x48 px"):
        m.match(tiny, tiny)
    pair = np.zeros((96, 480, 3), np.uint8)
    with pytest.raises(InputError, match="a 480x96 pair resized to 96x19 is smaller"):
        m.match(pair, pair, scale=0.2)


def test_more_threads_than_cpus_are_capped_with_a_warning(reference_onnx, monkeypatch):
    """ONNX Runtime starts every thread it is given: 10000 of them spun on two cores for minutes."""
    assert 1 <= limits.usable_cpus() <= (os.cpu_count() or 1)
    monkeypatch.setattr(runtime, "usable_cpus", lambda: 2)
    with pytest.warns(RuntimeWarning, match="10000 threads are more than the 2 CPUs this process may use; using 2"):
        m = StereoMatcher(reference_onnx["general"], providers=["cpu"], threads=10000)
    assert m._engine.session.get_session_options().intra_op_num_threads == 2


def fake_cgroups(tmp_path: Path, monkeypatch, version: str, own: str, files: dict[str, str]) -> None:
    """A cgroup tree: the process's group ``own`` (its /proc/self/cgroup path) and ``files``
    ({path under the cgroup root: content}; v1 paths start with the controller)."""
    root = tmp_path / "cgroup"
    root.mkdir()
    if version == "v2":
        (root / "cgroup.controllers").write_text("cpu memory\n")
        (tmp_path / "proc").write_text(f"0::{own}\n")
    else:
        (root / "cpu").mkdir()
        (root / "memory").mkdir()
        (tmp_path / "proc").write_text(f"5:memory:{own}\n4:cpu,cpuacct:{own}\n1:name=systemd:/\n0::/\n")
    for name, content in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(content)
    monkeypatch.setattr(limits, "CGROUP_ROOT", root)
    monkeypatch.setattr(limits, "PROC_CGROUP", tmp_path / "proc")


@pytest.mark.parametrize("version,own,files,expected", [
    ("v2", "/", {"cpu.max": "150000 100000\n"}, 2),
    ("v2", "/", {"cpu.max": "max 100000\n"}, None),
    ("v2", "/", {}, None),
    # a Slurm job: the limit is on the job's group, two levels above the step the process runs in
    ("v2", "/system.slice/job_7/step_0", {"system.slice/job_7/cpu.max": "100000 100000\n",
                                          "system.slice/job_7/step_0/cpu.max": "max 100000\n"}, 1),
    ("v1", "/", {"cpu/cpu.cfs_quota_us": "50000", "cpu/cpu.cfs_period_us": "100000"}, 1),
    ("v1", "/", {"cpu/cpu.cfs_quota_us": "-1", "cpu/cpu.cfs_period_us": "100000"}, None),
    ("v1", "/docker/abc", {"cpu/docker/cpu.cfs_quota_us": "100000", "cpu/docker/cpu.cfs_period_us": "100000"}, 1),
    # a container without its own cgroup namespace: its group is the root it sees
    ("v1", "/docker/abc", {"cpu/cpu.cfs_quota_us": "100000", "cpu/cpu.cfs_period_us": "100000"}, 1),
])
def test_usable_cpus_follows_the_cgroup_quota(tmp_path, monkeypatch, version, own, files, expected):
    """The smallest quota on the path from the process's cgroup to the root, rounded up; no
    quota: the affinity mask."""
    unlimited = len(os.sched_getaffinity(0))
    fake_cgroups(tmp_path, monkeypatch, version, own, files)
    assert limits.usable_cpus() == (min(expected, unlimited) if expected else unlimited)


@pytest.mark.parametrize("version,own,files,expected", [
    ("v2", "/user.slice/app", {"user.slice/memory.max": str(3 * 2**30), "user.slice/memory.current": str(2**30),
                               "user.slice/app/memory.max": "max", "user.slice/app/memory.current": "5"}, 2048),
    ("v2", "/", {"memory.max": "max", "memory.current": "5"}, None),
    ("v1", "/process_api/x", {"memory/process_api/x/memory.limit_in_bytes": str(2**30),
                              "memory/process_api/x/memory.usage_in_bytes": str(2**29),
                              "memory/memory.limit_in_bytes": "9223372036854771712",
                              "memory/memory.usage_in_bytes": "1"}, 512),
])
def test_available_memory_follows_the_cgroup_limit(tmp_path, monkeypatch, version, own, files, expected):
    """The least memory left under a limit anywhere on the process's cgroup path, and never more
    than the system has available."""
    fake_cgroups(tmp_path, monkeypatch, version, own, files)
    assert limits.cgroup_memory_left_mb() == expected
    if expected is not None:
        assert limits.available_mb() <= expected


def test_available_memory_without_unix_limits(monkeypatch):
    """Without a ``resource`` module (Windows) and without any reading of the available memory,
    the memory check is skipped (None) instead of failing every pair with an ImportError."""
    monkeypatch.setitem(sys.modules, "resource", None)  # import resource -> ImportError
    with_proc = limits.available_mb()
    assert with_proc is not None and with_proc > 0  # /proc/meminfo here
    monkeypatch.setattr(limits, "_read_kib", lambda path, field: None)
    monkeypatch.setattr(limits, "cgroup_memory_left_mb", lambda: None)
    assert limits.available_mb() is None


#: What ``vm_stat`` prints on an Apple silicon Mac (16 KiB pages), shortened.
VM_STAT_REPORT = """Mach Virtual Memory Statistics: (page size of 16384 bytes)
Pages free:                                7000.
Pages active:                            301245.
Pages inactive:                          120000.
Pages speculative:                         1000.
Pages throttled:                              0.
Pages wired down:                        150387.
Pages purgeable:                           4521.
"Translation faults":                1523451234.
Pages stored in compressor:              402133.
"""


def test_available_memory_on_macos(monkeypatch):
    """macOS: the free, speculative and inactive pages of ``vm_stat`` at its page size; without
    ``vm_stat`` or with a report it cannot read, no check (None) instead of an error."""
    expected = (7000 + 120000 + 1000) * 16384 / 2**20  # 2000 MB
    assert limits.vm_stat_available_mb(VM_STAT_REPORT) == expected
    assert limits.vm_stat_available_mb(VM_STAT_REPORT.replace("Pages inactive", "Pages idle")) is None
    assert limits.vm_stat_available_mb(VM_STAT_REPORT.replace("(page size of 16384 bytes)", "")) is None
    monkeypatch.setattr(limits, "sys", type("FakeSys", (), {"platform": "darwin"}))
    calls = []

    def vm_stat(command, **kwargs):
        calls.append(command)
        return subprocess.CompletedProcess(command, 0, stdout=VM_STAT_REPORT, stderr="")

    monkeypatch.setattr(limits.subprocess, "run", vm_stat)
    monkeypatch.setattr(limits, "cgroup_memory_left_mb", lambda: None)
    assert limits.system_available_mb() == expected and calls == [["vm_stat"]]
    monkeypatch.setitem(sys.modules, "resource", None)  # no ulimit -v in the way
    assert limits.available_mb() == expected

    def missing(command, **kwargs):
        raise FileNotFoundError(command[0])

    monkeypatch.setattr(limits.subprocess, "run", missing)
    assert limits.system_available_mb() is None


def test_available_memory_on_windows(monkeypatch):
    """Windows: the available physical memory of ``GlobalMemoryStatusEx``, called with the size
    of MEMORYSTATUSEX (64 bytes) in its first field as Windows requires; a failed call: None."""
    import ctypes

    class Kernel32:
        def __init__(self, succeeds: bool) -> None:
            self.succeeds, self.lengths = succeeds, []

        def GlobalMemoryStatusEx(self, pointer) -> int:  # noqa: N802 (the Windows name)
            status = pointer._obj
            self.lengths.append(status.dwLength)
            status.ullTotalPhys, status.ullAvailPhys, status.ullAvailVirtual = 16 * 2**30, 3 * 2**30, 2**40
            return int(self.succeeds)

    kernel32 = Kernel32(True)
    assert limits.windows_available_mb(kernel32) == 3072 and kernel32.lengths == [64]
    assert limits.windows_available_mb(Kernel32(False)) is None
    monkeypatch.setattr(limits, "sys", type("FakeSys", (), {"platform": "win32"}))
    monkeypatch.setattr(ctypes, "windll", type("FakeWindll", (), {"kernel32": Kernel32(True)}), raising=False)
    monkeypatch.setattr(limits, "cgroup_memory_left_mb", lambda: None)
    monkeypatch.setitem(sys.modules, "resource", None)  # Windows has none
    assert limits.available_mb() == 3072


@pytest.mark.parametrize("kwargs,message", [
    ({"size": "96x144"}, "size must be (height, width) in whole px, got '96x144'"),
    ({"size": 96}, "size must be (height, width) in whole px, got 96"),
    ({"size": (96.0, 144)}, "size must be (height, width) in whole px"),
    ({"scale": "0.5"}, "scale must be a number or 'auto', got '0.5'"),
    ({"lr_check": "1"}, "lr_check must be a number of px, got '1'"),
])
def test_match_options_of_the_wrong_type_are_named(reference_onnx, kwargs, message):
    m = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    img = np.zeros((96, 144, 3), np.uint8)
    with pytest.raises(TypeError, match=re.escape(message)):
        m.match(img, img, **kwargs)
    assert m.match(img, img, size=np.array([48, 96])).disparity.shape == (96, 144)


@pytest.mark.parametrize("kwargs,error,message", [
    ({"scale": "0.5"}, TypeError, "scale must be a number or 'auto', got '0.5'"),
    ({"scale": 0.01}, InputError, "scale must be from 0.05 to 8, got 0.01"),
    ({"scale": 0.5, "size": (96, 96)}, InputError, "give either scale or size, not both"),
    ({"lr_check": float("nan")}, InputError, "lr_check must be a threshold of at least 0 px, got nan"),
    ({"color_range": (5.0, 1.0)}, InputError, "color_range must be (min, max) with min < max"),
    ({"calibration": "calib.txt"}, InputError, "calibration must be a Calibration (e.g. Calibration.from_file(path)), "
                                               "got 'calib.txt'"),
    ({"max_depth": 0}, InputError, "max_depth must be a positive number of metres, got 0"),
])
def test_batch_options_that_fail_every_pair_fail_before_the_batch(kwargs, error, message):
    from icvp_infer.batch import PairOptions

    with pytest.raises(error, match=re.escape(message)):
        PairOptions(**kwargs)


def test_batch_api_takes_string_paths(tmp_path, reference_onnx, reference_pair):
    from icvp_infer.batch import Outputs, PairOptions, plan, run_batch

    for side, image in (("L", reference_pair[0]), ("R", reference_pair[1])):
        (tmp_path / side).mkdir()
        write_rgb(tmp_path / side / "a.png", image)
    jobs, problems = plan(str(tmp_path / "L"), str(tmp_path / "R"), Outputs(str(tmp_path / "o"),
                                                                              color=str(tmp_path / "c")))
    report = run_batch(StereoMatcher(reference_onnx["general"], providers=["cpu"]), jobs, PairOptions())
    assert report.ok and not problems and jobs[0].outputs.color == tmp_path / "c" / "a.png"
    assert sio.read_pfm(tmp_path / "o" / "a.pfm").shape == reference_pair[0].shape[:2]
    with pytest.raises(InputError, match="Outputs needs a disparity path: a file for one pair, a folder for a batch"):
        Outputs(None, depth=tmp_path / "z.pfm")  # planned, then every pair would fail writing it


def test_skip_existing_leaves_a_single_pairs_outputs_alone(tmp_path, model):
    disp, color = tmp_path / "d.pfm", tmp_path / "c.png"
    disp.write_bytes(b"earlier result")
    r = invoke(LEFT, RIGHT, "-o", disp, "--color", color, "--model", model, "--skip-existing")
    assert r.exit_code == 0, r.output
    assert disp.read_bytes() != b"earlier result" and color.is_file()  # one output missing: the pair runs
    disp.write_bytes(b"earlier result")
    r = invoke(LEFT, RIGHT, "-o", disp, "--color", color, "--model", model, "--skip-existing")
    assert r.exit_code == 0 and "left as they are (--skip-existing)" in r.output
    assert disp.read_bytes() == b"earlier result"


def test_ray_engine_on_a_single_pair_says_it_runs_here(tmp_path, model):
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--engine", "ray")
    assert r.exit_code == 0, r.output
    assert "warning: --engine ray runs batches; a single pair runs in this process" in r.output
    assert sio.read_pfm(tmp_path / "d.pfm").ndim == 2


def test_unwritable_output_folder_is_found_first(tmp_path, model, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    real_access = os.access  # root may write anywhere: the folder is made unwritable for the check
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) == str(ro) else real_access(p, mode))
    monkeypatch.setattr(StereoMatcher, "__init__", lambda *a, **k: pytest.fail("model loaded before the check"))
    line = one_line_error(invoke(LEFT, RIGHT, "-o", ro / "d.pfm", "--model", model))
    assert "not writable" in line


# --- Models that only claim to be ICVP graphs ---

def fake_icvp_graph(path, *, out_name="disparity", out_channels=1, pad_multiple="48"):
    import onnx
    from onnx import TensorProto, helper

    dims = ["N", 3, "H", "W"]
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, dims) for n in ("left", "right")]
    nodes = [helper.make_node("Sub", ["left", "right"], ["d3"])]
    if out_channels == 1:
        nodes.append(helper.make_node("ReduceMean", ["d3"], [out_name], keepdims=1, axes=[1]))
    else:
        nodes.append(helper.make_node("Identity", ["d3"], [out_name]))
    out = helper.make_tensor_value_info(out_name, TensorProto.FLOAT, ["N", out_channels, "H", "W"])
    model = helper.make_model(helper.make_graph(nodes, "g", inputs, [out]), opset_imports=[helper.make_opsetid("", 13)])
    for k, v in {"icvp.variant": "custom", "icvp.max_disp": "48", "icvp.pad_multiple": pad_multiple,
                 "icvp.input": "RGB 0..255"}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(model, str(path))
    return path


@pytest.mark.parametrize("kwargs,message", [
    ({"pad_multiple": "0"}, "icvp.pad_multiple must be positive"),
    ({"pad_multiple": "x"}, "icvp.pad_multiple is 'x', not an integer"),
    ({"out_name": "depth"}, "outputs are depth, not disparity"),
    ({"out_channels": 3}, "output disparity has shape"),
])
@pytest.mark.parametrize("provider", ["cpu", "openvino"])
def test_graphs_breaking_the_contract_are_refused(tmp_path, kwargs, message, provider):
    pytest.importorskip("onnx")
    path = fake_icvp_graph(tmp_path / "fake.onnx", **kwargs)
    with pytest.raises(ModelError, match="not an ICVP graph") as info:
        StereoMatcher(path, providers=[provider])
    assert message in str(info.value)


# --- Messages ---

def _sigint_as_in_a_terminal() -> None:
    """In the child before exec: SIGINT at its default, as in a shell with job control. A suite
    started in the background of a non-interactive shell inherits SIGINT ignored, and CPython keeps
    an ignored SIGINT ignored, so the child would never see the Ctrl-C this test sends."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig,code,word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")])
def test_ctrl_c_or_sigterm_says_so_and_leaves_no_temp_file(tmp_path, model, sig, code, word):
    """Ctrl-C, or SIGTERM as a scheduler sends on preemption (its default action would end the
    process at once, leaving a half-written temporary file). The summary and the report still
    tell what was done."""
    img = np.random.default_rng(0).integers(0, 255, (240, 480, 3), np.uint8)
    for side in ("L", "R"):
        (tmp_path / side).mkdir()
        for i in range(200):
            (tmp_path / side / f"{i:03d}.png").write_bytes(write_rgb(tmp_path / "one.png", img).read_bytes())
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "icvp_infer.cli.infer", str(tmp_path / "L"), str(tmp_path / "R"),
                             "-o", str(out), "--model", model, "--provider", "cpu", "--color", str(out),
                             "--report", str(tmp_path / "run.json")],
                            stderr=subprocess.PIPE, text=True, preexec_fn=_sigint_as_in_a_terminal)
    while not out.is_dir() or len(list(out.iterdir())) < 4:  # a few pairs written, the batch under way
        assert proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert err.strip().splitlines()[-1].endswith(f"icvp-infer: {word}")
    assert "Traceback" not in err
    written = sorted(p.name for p in out.iterdir())
    assert written and not any(name.startswith(".") for name in written)  # no temporary file left
    for name in written:
        if name.endswith(".pfm"):
            assert sio.read_pfm(out / name).shape == (240, 480)  # whole files only
    report = json.loads((tmp_path / "run.json").read_text())
    done = [Path(w["left"]).stem for w in report["written"]]
    assert done and set(done) <= {name[:-4] for name in written if name.endswith(".pfm")}
    assert len(done) + len(report["not_run"]) == 200 and report["stopped"] == word and not report["failures"]
    assert f"{len(done)} of 200 pairs written to {out}" in err and f"{200 - len(done)} pairs not run" in err


def test_eval_checks_its_outputs_before_evaluating(tmp_path):
    from icvp_infer.cli.evaluate import app as eval_app
    from icvp_infer.models import bundled_model

    scene = tmp_path / "scene"
    scene.mkdir()
    img = np.zeros((48, 96, 3), np.uint8)
    write_rgb(scene / "left.png", img)
    write_rgb(scene / "right.png", img)
    sio.write_pfm(scene / "disp.pfm", np.full((48, 96), 3.0, np.float32))
    (tmp_path / "notes").write_text("")
    r = runner.invoke(eval_app, ["--dataset", "folder", "--root", str(scene), "--baseline", "sgbm",
                                 "--only-baseline", "--json", str(tmp_path / "notes" / "x.json")])
    assert r.exit_code == 1 and f"{tmp_path / 'notes'} is a file, not a folder" in r.output, r.output
    assert "SGBM" not in r.output
    r = runner.invoke(eval_app, ["--dataset", "folder", "--root", str(scene), "--baseline", "sgbm",
                                 "--only-baseline", "--json", str(scene)])
    assert r.exit_code == 1 and f"cannot write {scene}: it is a folder" in r.output and "SGBM" not in r.output
    model = tmp_path / "m.onnx"
    model.write_bytes(Path(bundled_model()).read_bytes())
    r = runner.invoke(eval_app, ["--dataset", "folder", "--root", str(scene), "--model", str(model),
                                 "--json", str(model)])
    assert r.exit_code == 2 and f"--json {model} is the model: refusing to overwrite it" in r.output
    assert model.read_bytes() == Path(bundled_model()).read_bytes()
    (tmp_path / "file").write_text("")
    r = runner.invoke(eval_app, ["--dataset", "folder", "--root", str(scene), "--submission", "eth3d",
                                 "--submission-dir", str(tmp_path / "file")])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert f"{tmp_path / 'file'} is a file, not a folder" in r.output
    r = runner.invoke(eval_app, ["--dataset", "folder", "--root", str(scene), "--baseline", "sgbm",
                                 "--only-baseline", "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0 and json.loads((tmp_path / "r.json").read_text())["SGBM raw"]["pairs"]


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo this must never run",))


def test_malicious_pickle_names_trust_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    from icvp_infer.cli.export import app as export_app

    torch.save({"model_state_dict": {}, "x": _Evil()}, tmp_path / "evil.pt")
    r = runner.invoke(export_app, [str(tmp_path / "evil.pt"), "-o", str(tmp_path / "m.onnx")])
    line = one_line_error(r)
    assert "safe loading refuses" in line and "posix.system" in line and "--trust-checkpoint" in line
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.parametrize("content,message", [
    (b"Pf\n", "malformed PFM header"),  # header only: this read looped forever
    (b"Pf\n\n\n", "malformed PFM header"),
    (b"Pf\nab cd\n-1\n", "malformed PFM header"),
    (b"Pf\n3 2\nscale\n", "malformed PFM header"),
    (b"Pf\n0 2\n-1\n", "malformed PFM header"),
    (b"Pf\n3 2\n-1\n", "truncated PFM file"),
    (b"P6\n3 2\n255\n", "not a PFM file"),
])
def test_broken_pfm_files_are_one_image_error(tmp_path, content, message):
    path = tmp_path / "gt.pfm"
    path.write_bytes(content)
    with pytest.raises(ImageError, match=message):
        sio.read_pfm(path)
    path.write_bytes(b"Pf\n\n3 2\n-1\n" + np.arange(6, dtype="<f4").tobytes())
    assert sio.read_pfm(path).tolist() == [[3, 4, 5], [0, 1, 2]]  # blank lines allowed, rows bottom to top


def test_openvino_messages_give_what_went_wrong(tmp_path, model):
    from icvp_infer.backends import _openvino_errors, openvino_message
    from icvp_infer.errors import one_line

    message = ("Exception from src/inference/src/cpp/core.cpp:84:\nCheck 'x' failed at src/a.cpp:561:\n"
               "Model can't be parsed\n\n")
    assert openvino_message(RuntimeError(message)) == "Model can't be parsed"
    with pytest.raises(RuntimeError, match="^Model can't be parsed$"):
        with _openvino_errors():  # around the engine's compile and infer calls
            raise RuntimeError(message)
    assert openvino_message(RuntimeError("first\nsecond")) == "first" == one_line(RuntimeError("first\nsecond"))
    assert one_line(RuntimeError("")) == "RuntimeError"
    truncated = tmp_path / "truncated.onnx"
    data = Path(model).read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    for provider in ("openvino", "cpu"):
        r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", truncated, "--provider", provider)
        line = one_line_error(r)
        assert f"not a loadable ONNX model: {truncated} (" in line and "Exception from src/" not in line, line


def test_an_unforeseen_failure_is_one_line_unless_the_traceback_is_asked_for(monkeypatch, capsys):
    from icvp_infer.cli.common import TRACEBACK_ENV, make_app, run_app

    app = make_app("test")

    @app.command()
    def broken() -> None:
        raise KeyError("no such layer")

    monkeypatch.setattr(sys, "argv", ["icvp-test"])
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    with pytest.raises(SystemExit) as caught:
        run_app(app, "icvp-test")
    assert caught.value.code == 1
    assert capsys.readouterr().err == (f"icvp-test: error: KeyError: 'no such layer' (set {TRACEBACK_ENV}=1 for the "
                                       "traceback)\n")
    monkeypatch.setenv(TRACEBACK_ENV, "1")
    with pytest.raises(KeyError):
        run_app(app, "icvp-test")


def test_an_interrupted_batch_counts_every_pair_it_did_not_finish(tmp_path):
    from icvp_infer.batch import BatchReport, Job, Outputs
    from icvp_infer.pairing import Pair

    jobs = [Job(Pair(tmp_path / "v.avi", None, f"{k:06d}", frame=k), Outputs(tmp_path / f"{k}.pfm")) for k in range(5)]
    labels = [job.pair.label for job in jobs]
    report = BatchReport(written=[labels[0]], skipped=[labels[1]], failures=[f"{labels[2]}: cannot read frame: x: y",
                                                                             "w.avi: 3 frames the other lacks"])
    report.interrupted(jobs, "interrupted")
    assert report.not_run == labels[3:] and report.stopped == "interrupted" and not report.ok
    assert report.summary(tmp_path).endswith("stopped (interrupted), 2 pairs not run: rerun with --skip-existing to "
                                             "resume")
