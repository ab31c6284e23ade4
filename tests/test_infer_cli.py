"""icvp-infer as a new user would run it: single pairs, formats, batches, every error path."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from icvp_infer import io as sio

from .conftest import FIXTURES, LEFT, RIGHT, write_png_declaring, write_rgb
from .conftest import invoke_infer as invoke

runner = CliRunner()



def test_formats_agree(tmp_path, model):
    outs = {}
    for ext in ("pfm", "png", "npy"):
        r = invoke(LEFT, RIGHT, "-o", tmp_path / f"d.{ext}", "--model", model)
        assert r.exit_code == 0, r.output
        outs[ext] = sio.read_disparity(tmp_path / f"d.{ext}")
    assert outs["pfm"].shape == (96, 144)
    assert np.array_equal(outs["pfm"], outs["npy"])
    # KITTI PNG: 1/256 px steps, and 0 means invalid, so valid values below 1/256 px become 1/256.
    expected_png = np.maximum(outs["pfm"], 1 / 256)
    assert np.abs(outs["png"] - expected_png).max() <= 0.5 / 256 + 1e-6


def test_color_mask_and_verbose(tmp_path, model):
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--lr-check", "1", "--mask",
               tmp_path / "m.png", "--color", tmp_path / "c.png", "--color-range", "0:96", "-v")
    assert r.exit_code == 0, r.output
    assert re.search(r"running on openvino \(OpenVINO CPU\), (bf16|f32)", r.output), r.output
    import cv2

    mask = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    disp = sio.read_pfm(tmp_path / "d.pfm")
    assert set(np.unique(mask)) <= {0, 255}
    assert np.array_equal(mask == 0, np.isinf(disp))
    assert cv2.imread(str(tmp_path / "c.png")).shape == (96, 144, 3)


def test_env_model_is_used(tmp_path, model, monkeypatch):
    monkeypatch.setenv("ICVP_MODEL", model)
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.npy", "-v")
    assert r.exit_code == 0, r.output
    assert "$ICVP_MODEL" in r.output


def test_env_model_that_is_no_model_names_the_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("ICVP_MODEL", str(tmp_path / "gone.onnx"))
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.npy")
    assert r.exit_code == 1 and f"model not found: {tmp_path / 'gone.onnx'} (from $ICVP_MODEL)" in r.output
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.npy", "--model", tmp_path / "gone.onnx")  # --model wins
    assert r.exit_code == 1 and "from $ICVP_MODEL" not in r.output


def test_no_model_says_how_to_get_one(tmp_path, monkeypatch):
    import icvp_infer.models as models

    monkeypatch.delenv("ICVP_MODEL", raising=False)
    monkeypatch.setattr(models, "bundled_model", lambda: None)
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm")
    assert r.exit_code == 1
    assert "no model" in r.output and "icvp-export" in r.output


def make_batch(tmp_path, reference_pair, corrupt: bool):
    left_dir, right_dir = tmp_path / "L", tmp_path / "R"
    left_dir.mkdir()
    right_dir.mkdir()
    left, right = reference_pair
    for name in ("a.png", "b.png", "c.png"):
        write_rgb(left_dir / name, left)
        write_rgb(right_dir / name, right)
    if corrupt:
        (right_dir / "b.png").write_bytes(b"garbage")
    return left_dir, right_dir


def test_batch_skips_corrupt_pair_and_exits_nonzero(tmp_path, model, reference_pair):
    left_dir, right_dir = make_batch(tmp_path, reference_pair, corrupt=True)
    out = tmp_path / "out"
    r = invoke(left_dir, right_dir, "-o", out, "--model", model, "--format", "png", "--color", tmp_path / "col")
    assert r.exit_code == 1
    assert "b.png" in r.output and "cannot decode" in r.output
    assert "2 of 3 pairs" in r.output
    assert sorted(p.name for p in out.iterdir()) == ["a.png", "c.png"]
    assert sorted(p.name for p in (tmp_path / "col").iterdir()) == ["a.png", "c.png"]
    assert sio.read_disparity(out / "a.png").shape == (96, 144)


def test_a_grey_and_a_colour_view_are_matched_in_grey_with_one_warning(tmp_path, model, reference_pair):
    import cv2

    left_dir, right_dir = make_batch(tmp_path, reference_pair, corrupt=False)
    for name in ("a.png", "b.png"):  # a mono left camera: the left images grey
        cv2.imwrite(str(left_dir / name), cv2.cvtColor(reference_pair[0], cv2.COLOR_RGB2GRAY))
    r = invoke(left_dir, right_dir, "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == 0 and "3 of 3 pairs" in r.output, r.output
    grey = "the left view is grey and the other colour: both are matched in grey"
    assert r.output.count(grey) == 1 and f"warning: {left_dir / 'a.png'}: {grey}" in r.output  # the first pair named


def test_a_batch_goes_on_past_an_image_opencv_refuses_to_decode(tmp_path, model, reference_pair):
    """A header declaring 40000x40000 px (over OpenCV's 2^30 limit) raises cv2.error, not a
    Python error type: it fails its pair in one line, and the pairs after it are written."""
    left_dir, right_dir = make_batch(tmp_path, reference_pair, corrupt=False)
    write_png_declaring(left_dir / "b.png", 40000, 40000)
    out = tmp_path / "out"
    r = invoke(left_dir, right_dir, "-o", out, "--model", model)
    assert r.exit_code == 1 and "Traceback" not in r.output and "OpenCV(" not in r.output, r.output
    assert (f"failed: {left_dir / 'b.png'}: cannot decode image: {left_dir / 'b.png'}: its header declares more "
            "pixels than OpenCV decodes" in r.output), r.output
    assert "2 of 3 pairs" in r.output
    assert sorted(p.name for p in out.iterdir()) == ["a.pfm", "c.pfm"]


@pytest.mark.parametrize("verbose", [True, False])
def test_batch_in_a_log_prints_progress_lines(tmp_path, model, reference_pair, monkeypatch, verbose):
    """stderr is not a terminal here (as in a log file): lines instead of a bar, every pair with
    -v, else every PROGRESS_LINE_SECONDS (0 here)."""
    from icvp_infer.cli import common

    monkeypatch.setattr(common, "PROGRESS_LINE_SECONDS", 60.0 if verbose else 0.0)
    left_dir, right_dir = make_batch(tmp_path, reference_pair, corrupt=False)
    r = invoke(left_dir, right_dir, "-o", tmp_path / "out", "--model", model, *(["-v"] if verbose else []))
    assert r.exit_code == 0, r.output
    lines = [line for line in r.output.splitlines() if " pairs done, " in line]
    assert [line.split(" pairs done")[0] for line in lines] == ["icvp-infer: 1 of 3", "icvp-infer: 2 of 3"], r.output
    assert all(re.fullmatch(r"icvp-infer: \d of 3 pairs done, [\d.]+ s/pair, about \d+ s left", x) for x in lines)
    assert "matching" not in r.output  # no progress bar


def test_shards_split_a_batch_exactly(tmp_path, model, reference_pair):
    """N independent jobs (a Slurm array) with --shard K/N: every pair written by exactly one,
    the pairing problems reported by shard 0 only."""
    left_dir, right_dir = make_batch(tmp_path, reference_pair, corrupt=False)
    for name in "defg":
        write_rgb(left_dir / f"{name}.png", reference_pair[0])
        write_rgb(right_dir / f"{name}.png", reference_pair[1])
    write_rgb(left_dir / "lonely.png", reference_pair[0])
    written = []
    for k in range(3):
        out = tmp_path / f"out{k}"
        r = invoke(left_dir, right_dir, "-o", out, "--model", model, "--shard", f"{k}/3")
        assert r.exit_code == (1 if k == 0 else 0), r.output
        assert ("lonely.png: no right image" in r.output) == (k == 0) and f"(shard {k}/3)" in r.output
        written += [p.name for p in out.iterdir()]
    assert sorted(written) == [f"{n}.pfm" for n in "abcdefg"]


@pytest.mark.parametrize("args,message", [
    (["--shard", "3/3"], "--shard K/N needs 0 <= K < N, got 3/3"),
    (["--shard", "1"], "--shard must be K/N (part K of N, counting from 0), got '1'"),
    (["--shard", "0/2", "--color", "disparity.mp4"], "without --shard and with --skip-existing (it matches nothing "
                                                       "anew)"),
])
def test_bad_shards_are_refused(tmp_path, model, reference_pair, args, message):
    left_dir, right_dir = make_batch(tmp_path, reference_pair, corrupt=False)
    r = invoke(left_dir, right_dir, "-o", tmp_path / "out", "--model", model, *args)
    assert r.exit_code == 2 and r.output.strip().endswith(message) and not (tmp_path / "out").exists(), r.output
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--shard", "0/2")
    assert r.exit_code == 2 and "a single pair is not split" in r.output


def test_batch_report_is_json_of_the_outcome(tmp_path, model, reference_pair):
    left_dir, right_dir = make_batch(tmp_path, reference_pair, corrupt=True)
    r = invoke(left_dir, right_dir, "-o", tmp_path / "out", "--model", model, "--report", tmp_path / "report.json")
    assert r.exit_code == 1, r.output
    report = json.loads((tmp_path / "report.json").read_text())
    assert [w["left"] for w in report["written"]] == [str(left_dir / "a.png"), str(left_dir / "c.png")]
    assert all(w["seconds"] > 0 for w in report["written"]) and report["not_run"] == [] and not report["stopped"]
    assert len(report["failures"]) == 1 and report["failures"][0].startswith(f"{left_dir / 'b.png'}: cannot decode")
    for args, message in (([left_dir, right_dir, "-o", tmp_path / "o2", "--report", tmp_path / "r.txt"],
                           "unknown report format '.txt'"),
                          ([left_dir, right_dir, "-o", tmp_path / "o2", "--report", tmp_path / "run"],
                           "run has no extension: give a file for the report (.json)\n"),
                          ([LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--report", tmp_path / "r.json"],
                           "--report is for a batch")):
        r = invoke(*args, "--model", model)
        assert r.exit_code == 2 and message in r.output and not (tmp_path / "o2").exists(), r.output
    # The report and the colour video may go into folders the run makes, made only once the model has loaded.
    run = ["-o", tmp_path / "o3", "--report", tmp_path / "o3" / "run.json", "--color", tmp_path / "o3" / "v" / "c.avi"]
    r = invoke(left_dir, right_dir, *run, "--model", tmp_path / "report.json")
    assert r.exit_code == 1 and "not a loadable ONNX model" in r.output and not (tmp_path / "o3").exists(), r.output
    for folder in (left_dir, right_dir):  # a name beyond ASCII, kept as it is in the report (UTF-8)
        (folder / "é.png").write_bytes((folder / "a.png").read_bytes())
    r = invoke(left_dir, right_dir, *run, "--model", model)
    assert r.exit_code == 1 and "c.avi: 4 frames at 10 fps, 1 of them black" in r.output, r.output
    text = (tmp_path / "o3" / "run.json").read_bytes().decode("utf-8")
    assert json.loads(text)["failures"] == report["failures"] and f'"{left_dir / "é.png"}"' in text
    assert sorted(p.name for p in (tmp_path / "o3" / "v").iterdir()) == ["c.avi"]  # the encoder's trial: gone
    (tmp_path / "o4").write_text("a file where the report's folder would be")
    r = invoke(left_dir, right_dir, "-o", tmp_path / "o5", "--report", tmp_path / "o4" / "run.json", "--model", model)
    assert r.exit_code == 1 and f"{tmp_path / 'o4'} is a file, not a folder" in r.output, r.output


def test_dry_run_prints_the_plan_and_touches_nothing(tmp_path, model, reference_pair):
    left_dir, right_dir = make_batch(tmp_path, reference_pair, corrupt=False)
    write_rgb(left_dir / "lonely.png", reference_pair[0])
    r = invoke(left_dir, right_dir, "-o", tmp_path / "out", "--color", tmp_path / "col", "--model",
               tmp_path / "never_loaded.onnx", "--dry-run")
    assert r.exit_code == 1 and "model not found" in r.output  # the model file is checked, not loaded
    r = invoke(left_dir, right_dir, "-o", tmp_path / "out", "--color", tmp_path / "col", "--model", model,
               "--dry-run")
    assert r.exit_code == 1, r.output  # a pairing problem
    lines = r.output.splitlines()
    planned = f"{left_dir / 'a.png'} + {right_dir / 'a.png'} -> {tmp_path / 'out' / 'a.pfm'}, "
    assert planned + str(tmp_path / "col" / "a.png") in lines
    assert "icvp-infer: would fail: " + str(left_dir / "lonely.png") + ": no right image" in r.output
    assert "3 pairs planned, 1 problem" in r.output
    assert not (tmp_path / "out").exists() and not (tmp_path / "col").exists()
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "a.pfm").write_bytes(b"Pf")
    r = invoke(left_dir, right_dir, "-o", tmp_path / "out", "--model", model, "--dry-run", "--skip-existing")
    assert f"-> {tmp_path / 'out' / 'a.pfm'} (all there: left alone)" in r.output
    assert f"-> {tmp_path / 'out' / 'b.pfm'}\n" in r.output


def test_batch_by_glob(tmp_path, model, reference_pair):
    left, right = reference_pair
    for i in range(2):
        write_rgb(tmp_path / f"f{i}_left.png", left)
        write_rgb(tmp_path / f"f{i}_right.png", right)
    r = invoke(tmp_path / "*_left.png", tmp_path / "*_right.png", "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["f0_left.pfm", "f1_left.pfm"]


def test_batch_reports_unmatched_left(tmp_path, model, reference_pair):
    left_dir, right_dir = make_batch(tmp_path, reference_pair, corrupt=False)
    (right_dir / "c.png").unlink()
    r = invoke(left_dir, right_dir, "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == 1 and "no right image named c.png" in r.output


def test_globs_and_folders_take_only_image_files(tmp_path, model, reference_pair):
    for side, img in (("L", reference_pair[0]), ("R", reference_pair[1])):
        (tmp_path / side).mkdir()
        write_rgb(tmp_path / side / "a.png", img)
        (tmp_path / side / "notes.txt").write_text("not an image")
        (tmp_path / side / "sub.png").mkdir()  # a folder with an image's name
        (tmp_path / side / "only.exr").write_text("")
    for args in ((tmp_path / "L", tmp_path / "R"), (tmp_path / "L" / "*", tmp_path / "R" / "*")):
        r = invoke(*args, "-o", tmp_path / "out", "--model", model)
        assert r.exit_code == 0 and "1 of 1 pairs written" in r.output, r.output
    r = invoke(tmp_path / "L" / "*.exr", tmp_path / "R" / "*.exr", "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == 1 and f"{tmp_path / 'L' / '*.exr'} matches 1 entry, none an image file: .png" in r.output


@pytest.mark.parametrize("right_name", ["a.jpg", "A.png"])
def test_folders_with_names_differing_in_extension_or_case_say_so(tmp_path, model, reference_pair, right_name):
    for side, img, name in (("L", reference_pair[0], "a.png"), ("R", reference_pair[1], right_name)):
        (tmp_path / side).mkdir()
        write_rgb(tmp_path / side / name, img)
    r = invoke(tmp_path / "L", tmp_path / "R", "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == 1 and "Traceback" not in r.output
    if right_name == "a.jpg":
        globs = f"'{tmp_path / 'L' / '*.png'}' '{tmp_path / 'R' / '*.jpg'}'"
        assert f"{tmp_path / 'R'} has a.jpg: folders pair by exact file name, globs such as {globs} by what" in r.output
        assert invoke(*globs.replace("'", "").split(), "-o", tmp_path / "out", "--model", model).exit_code == 0
    else:
        assert f"{tmp_path / 'R'} has A.png: file names pair exactly, case included" in r.output


@pytest.mark.parametrize("case, message", [
    ("corrupt", "cannot decode image"),
    ("over_opencvs_limit", "bad.png: its header declares more pixels than OpenCV decodes"),
    ("size", "left and right differ in size: 144x96 vs 100x96"),
    ("calibration", "calibration is for 640x480 images, the pair is 144x96"),
    ("rig", "the rig is calibrated for 160x120 images, the left image is 144x96"),
    ("side_by_side", "is 287 px wide: a side-by-side image holds two views"),
])
def test_a_single_pairs_images_and_calibration_fail_before_the_model_loads(tmp_path, model, reference_pair,
                                                                            monkeypatch, case, message):
    import icvp_infer

    def no_model(*args, **kwargs):
        raise AssertionError("the model was loaded")
    monkeypatch.setattr(icvp_infer, "StereoMatcher", no_model)
    args = [LEFT, RIGHT]
    if case == "corrupt":
        (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
        args = [LEFT, tmp_path / "bad.png"]
    elif case == "over_opencvs_limit":
        args = [write_png_declaring(tmp_path / "bad.png", 40000, 40000), RIGHT]
    elif case == "size":
        args = [LEFT, write_rgb(tmp_path / "small.png", reference_pair[1][:, :100])]
    elif case == "calibration":
        (tmp_path / "calib.txt").write_text("cam0=[300 0 71.5; 0 300 47.5; 0 0 1]\nbaseline=100\nwidth=640\n"
                                            "height=480\n")
        args += ["--calib", tmp_path / "calib.txt", "--depth", tmp_path / "z.npy"]
    elif case == "rig":
        from .test_rectification import make_rig, write_rig

        write_rig(tmp_path / "rig.yml", make_rig(width=160, height=120))
        args += ["--rectify", tmp_path / "rig.yml"]
    else:
        args = [write_rgb(tmp_path / "sbs.png", np.concatenate([reference_pair[0], reference_pair[1][:, 1:]], 1)),
                "--side-by-side"]
    r = invoke(*args, "-o", tmp_path / "d.pfm", "--model", model)
    assert r.exit_code == 1 and message in r.output and "model was loaded" not in r.output, r.output
    assert not (tmp_path / "d.pfm").exists() and not (tmp_path / "z.npy").exists()


@pytest.mark.parametrize(
    "case, message, code",
    [
        ("missing", "image not found", 1),
        ("corrupt", "cannot decode image", 1),
        ("empty", "bad.png is empty (0 bytes)", 1),
        ("size", "differ in size", 1),
        ("not_onnx", "not a loadable ONNX model", 1),
        ("checkpoint", "is a PyTorch checkpoint, not an ONNX graph: export it first with `icvp-export", 1),
        ("model_folder", "model is not a file", 1),
        ("same_image", "is given as both the left and the right image", 2),
        ("no_dir", "does not exist", 1),
        ("extension", "unknown output format", 2),
        ("size_flag", "--size must be HxW", 2),
        ("scale_and_size", "not both", 2),
        ("strict_provider", "not available", 1),
        ("unknown_provider", "unknown provider 'openvno'", 2),
    ],
)
def test_errors(tmp_path, model, reference_pair, case, message, code):
    left, right, out, extra = LEFT, RIGHT, tmp_path / "d.pfm", []
    if case == "missing":
        left = tmp_path / "nope.png"
    elif case == "corrupt":
        left = tmp_path / "bad.png"
        left.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    elif case == "empty":
        left = tmp_path / "bad.png"
        left.write_bytes(b"")
    elif case == "size":
        right = write_rgb(tmp_path / "small.png", reference_pair[1][:, :100])
    elif case == "not_onnx":
        fake = tmp_path / "fake.onnx"
        fake.write_text("hello")
        extra = ["--model", fake]
    elif case == "checkpoint":
        extra = ["--model", FIXTURES / "paper_small.pt"]
    elif case == "model_folder":
        extra = ["--model", tmp_path]
    elif case == "same_image":
        right = LEFT
    elif case == "no_dir":
        out = tmp_path / "missing" / "d.pfm"
    elif case == "extension":
        out = tmp_path / "d.exr"
    elif case == "size_flag":
        extra = ["--size", "big"]
    elif case == "scale_and_size":
        extra = ["--size", "48x48", "--scale", "0.5"]
    elif case == "unknown_provider":
        extra = ["--provider", "openvno"]
    elif case == "strict_provider":
        extra = ["--provider", "tensorrt", "--strict-providers"]
    if "--model" not in extra:
        extra += ["--model", model]
    r = invoke(left, right, "-o", out, *extra)
    assert r.exit_code == code, r.output
    assert message in r.output
    assert "Traceback" not in r.output
    assert not any(p.suffix in (".pfm", ".png") and p.name.startswith(("d.", ".d.")) for p in tmp_path.rglob("*"))


def test_console_script_help_and_error(tmp_path):
    exe = shutil.which("icvp-infer")
    cmd = [exe] if exe else [sys.executable, "-m", "icvp_infer.cli.infer"]
    helped = subprocess.run(cmd + ["--help"], capture_output=True, text=True)
    assert helped.returncode == 0, helped.stderr
    panels = {}  # the options of each panel of --help, grouped by what they are for
    for line in helped.stdout.splitlines():
        if line.startswith("╭─ "):
            panel = panels.setdefault(line[3:].split(" ─")[0], [])
        elif re.match(r"│ {1,4}(\* +)?--[a-z]", line):  # an option's row, not a description's wrapped line
            panel.append(line.split()[2] if line.split()[1] == "*" else line.split()[1])
    assert list(panels)[2:] == ["Inputs and outputs", "Matching", "Engine and memory",
                                "Confidence, mask and colour views", "Depth and point clouds (with a calibration)",
                                "Unrectified cameras", "Batches on a cluster"], list(panels)
    assert panels["Options"] == ["--verbose", "--version", "--help"], panels["Options"]
    assert {"--depth", "--ply", "--calib", "--focal"} <= set(panels["Depth and point clouds (with a calibration)"])
    assert {"--provider", "--threads", "--max-memory"} <= set(panels["Engine and memory"])
    assert panels["Inputs and outputs"][0] == "--output" and "--rectify" in panels["Unrectified cameras"]
    wide = subprocess.run(cmd + ["--help"], capture_output=True, text=True, env={**os.environ, "COLUMNS": "300"})
    assert 'pip install "icvp-infer[ray]"' in wide.stdout  # not taken for rich markup
    proc = subprocess.run(cmd + [str(tmp_path / "l.png"), str(tmp_path / "r.png"), "-o", str(tmp_path / "d.pfm"),
                                 "--model", str(tmp_path / "m.onnx")], capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip() == f"icvp-infer: error: model not found: {tmp_path / 'm.onnx'}"


@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="openvino not installed")
def test_non_onnx_model_is_one_line_on_stderr(tmp_path):
    """OpenVINO is asked only for ONNX: its other readers would log parse errors to stderr."""
    exe = shutil.which("icvp-infer")
    cmd = [exe] if exe else [sys.executable, "-m", "icvp_infer.cli.infer"]
    fake = tmp_path / "m.json"
    fake.write_text('{"not": "a graph"}')
    proc = subprocess.run(cmd + [str(LEFT), str(RIGHT), "-o", str(tmp_path / "d.pfm"), "--model", str(fake),
                                 "--provider", "openvino"], capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip() == (f"icvp-infer: error: not a loadable ONNX model: {fake} "
                                   "(OpenVINO's ONNX reader does not accept it)")


def test_same_folder_for_left_and_right_is_refused(tmp_path, model):
    r = invoke(FIXTURES, str(FIXTURES) + "/", "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == 2, r.output
    assert "are the same folder: each image would be matched with itself" in r.output
    assert not (tmp_path / "out").exists()


MIDDLEBURY = FIXTURES.parents[2] / "shared" / "data" / "middlebury2014_motorcycle_q"


@pytest.mark.skipif(not MIDDLEBURY.is_dir(), reason="shared Middlebury pair not present")
def test_real_odd_size_pair_formats_agree(tmp_path, model):
    """500x741 (not a multiple of 48): padded, matched, cropped; the three formats agree."""
    outs = {}
    for ext in ("pfm", "png", "npy"):
        r = invoke(MIDDLEBURY / "left.png", MIDDLEBURY / "right.png", "-o", tmp_path / f"d.{ext}", "--model", model)
        assert r.exit_code == 0, r.output
        outs[ext] = sio.read_disparity(tmp_path / f"d.{ext}")
    assert outs["pfm"].shape == (500, 741)
    assert np.array_equal(outs["pfm"], outs["npy"])
    assert np.abs(outs["png"] - np.maximum(outs["pfm"], 1 / 256)).max() <= 0.5 / 256 + 1e-6


@pytest.mark.parametrize("program", ["infer", "export", "bench", "evaluate"])
def test_version_names_the_package_and_its_engines(program):
    import importlib
    from importlib.metadata import version

    import icvp_infer

    app_of = importlib.import_module(f"icvp_infer.cli.{program}")
    r = CliRunner().invoke(app_of.app, ["--version"])
    assert r.exit_code == 0, r.output
    assert r.output.startswith(f"{app_of.PROG} {icvp_infer.__version__} (Python ")
    assert f"onnxruntime {version('onnxruntime')}" in r.output and f"openvino {version('openvino')}" in r.output
