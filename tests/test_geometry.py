"""Depth and coloured point clouds from Middlebury, KITTI and plain calibrations."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from icvp_infer import io as sio
from icvp_infer.cli.infer import app
from icvp_infer.geometry import Calibration, CalibrationError, write_depth, write_ply

from .conftest import FIXTURES, LEFT, RIGHT

runner = CliRunner()
MOTORCYCLE = FIXTURES.parents[2] / "shared" / "data" / "middlebury2014_motorcycle_q"

# Middlebury 2014 Motorcycle's calib.txt (full size) and KITTI calibration files.
MIDDLEBURY_CALIB = """cam0=[3979.911 0 1244.772; 0 3979.911 1019.507; 0 0 1]
cam1=[3979.911 0 1369.115; 0 3979.911 1019.507; 0 0 1]
doffs=124.343
baseline=193.001
width=2964
height=1988
ndisp=270
isint=0
vmin=23
vmax=245
dyavg=0
dymax=0
"""
KITTI_CALIB = """P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P1: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
"""
KITTI_RAW = """calib_time: 09-Jan-2012 13:57:47
S_rect_00: 1.242000e+03 3.750000e+02
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_rect_01: 1.242000e+03 3.750000e+02
P_rect_01: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_rect_02: 1.242000e+03 3.750000e+02
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_rect_03: 1.242000e+03 3.750000e+02
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""


def read_ply(path: Path) -> np.ndarray:
    """An independent reader: the header's properties -> a structured array."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    types = {"float": "<f4", "uchar": "u1"}
    dtype = [(line.split()[2], types[line.split()[1]]) for line in header if line.startswith("property")]
    data = np.frombuffer(raw[end:], dtype=np.dtype(dtype))
    assert len(data) == count
    return data


def test_middlebury_depth_is_f_b_over_d_plus_doffs(tmp_path):
    (tmp_path / "calib.txt").write_text(MIDDLEBURY_CALIB)
    c = Calibration.from_file(tmp_path / "calib.txt")
    assert (c.focal, c.cx, c.cy, c.doffs, c.width, c.height) == (3979.911, 1244.772, 1019.507, 124.343, 2964, 1988)
    assert c.baseline == pytest.approx(0.193001)
    d = np.array([[100.0, 200.0], [np.inf, 50.0]], np.float32)
    z = c.depth(d)
    assert z[0, 0] == pytest.approx(3979.911 * 0.193001 / (100 + 124.343), rel=1e-6)
    assert z[1, 1] == pytest.approx(3979.911 * 0.193001 / (50 + 124.343), rel=1e-6)
    assert np.isinf(z[1, 0])


@pytest.mark.parametrize("text", [KITTI_CALIB, KITTI_RAW])
def test_kitti_depth_uses_the_colour_pair(tmp_path, text):
    (tmp_path / "calib.txt").write_text(text)
    c = Calibration.from_file(tmp_path / "calib.txt")
    baseline = (4.485728e01 + 3.395242e02) / 7.215377e02
    assert c.focal == 7.215377e02 and c.cx == 6.095593e02 and c.cy == 1.728540e02 and c.doffs == 0
    assert c.baseline == pytest.approx(baseline, rel=1e-9) and 0.53 < c.baseline < 0.54
    assert c.depth(np.array([[40.0]]))[0, 0] == pytest.approx(7.215377e02 * baseline / 40.0, rel=1e-6)
    assert (c.width, c.height) == ((1242, 375) if "S_rect" in text else (None, None))
    assert c.for_image(1242, 375) == replace(c, width=1242, height=375)  # colour images: the colour pair


@pytest.mark.parametrize("text", [KITTI_CALIB, KITTI_RAW])
def test_kitti_grey_images_take_the_grey_pair(tmp_path, text):
    """KITTI's grey cameras 0 and 1 (odometry's usual sequences, raw image_00/01) have their own
    baseline (0.537 m, against the colour pair's 0.533) in the same file."""
    (tmp_path / "calib.txt").write_text(text)
    grey = Calibration.from_file(tmp_path / "calib.txt").for_image(1242, 375, grey=True)
    assert grey.baseline == pytest.approx(3.875744e02 / 7.215377e02, rel=1e-9) and grey.focal == 7.215377e02
    assert (grey.cx, grey.cy, grey.doffs, grey.grey_cameras) == (6.095593e02, 1.728540e02, 0, None)
    only_colour = "\n".join(line for line in text.splitlines() if not line.startswith(("P0", "P1", "P_rect_00",
                                                                                           "P_rect_01")))
    (tmp_path / "colour.txt").write_text(only_colour)  # no grey pair: grey images take the colour one
    colour = Calibration.from_file(tmp_path / "colour.txt")
    assert colour.grey_cameras is None and colour.for_image(1242, 375, grey=True).baseline == pytest.approx(0.5327, abs=1e-4)


def test_kitti_360_perspective_calibration_has_the_grey_numbers_alone(tmp_path):
    """KITTI-360's perspective.txt names its (colour) front pair 00 and 01, with no 02/03."""
    (tmp_path / "perspective.txt").write_text(
        "image_00: 1408 376\nS_rect_00: 1.408000e+03 3.760000e+02\n"
        "P_rect_00: 5.523e+02 0 6.820e+02 0 0 5.523e+02 2.387e+02 0 0 0 1 0\n"
        "S_rect_01: 1.408000e+03 3.760000e+02\n"
        "P_rect_01: 5.523e+02 0 6.820e+02 -3.283e+02 0 5.523e+02 2.387e+02 0 0 0 1 0\n")
    c = Calibration.from_file(tmp_path / "perspective.txt").for_image(1408, 376)
    assert (c.focal, c.cx, c.cy, c.width, c.height) == (552.3, 682.0, 238.7, 1408, 376)
    assert c.baseline == pytest.approx(328.3 / 552.3, rel=1e-9)


def test_points_give_back_the_pixel_grid_and_colours(tmp_path):
    rng = np.random.default_rng(0)
    disp = rng.uniform(5, 60, (12, 17)).astype(np.float32)
    disp[3, 4] = np.inf
    image = rng.integers(0, 256, (12, 17, 3)).astype(np.float32)
    c = Calibration(500.0, 8.5, 5.5, 0.12, 2.0).for_image(17, 12)
    write_ply(tmp_path / "p.ply", *c.points(disp, image))
    v = read_ply(tmp_path / "p.ply")
    assert len(v) == 12 * 17 - 1
    u = c.focal * v["x"] / v["z"] + c.cx
    row = c.focal * v["y"] / v["z"] + c.cy
    uu, vv = np.round(u).astype(int), np.round(row).astype(int)
    assert np.abs(u - uu).max() < 1e-3 and np.abs(row - vv).max() < 1e-3
    assert np.allclose(v["z"], c.focal * c.baseline / (disp[vv, uu] + c.doffs), rtol=1e-6)
    assert np.array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), image[vv, uu].astype(np.uint8))


def test_max_depth_removes_points():
    c = Calibration(100.0, 0.0, 0.0, 1.0).for_image(3, 1)
    xyz, rgb = c.points(np.array([[10.0, 50.0, 200.0]]), np.zeros((1, 3, 3)), max_depth=5.0)
    assert np.allclose(xyz[:, 2], [2.0, 0.5])  # 100 * 1 / 10 = 10 m is beyond 5 m


def test_resized_calibration_scales_with_the_image(tmp_path):
    (tmp_path / "calib.txt").write_text(MIDDLEBURY_CALIB)
    quarter = Calibration.from_file(tmp_path / "calib.txt").resized(741, 497)
    assert quarter.focal == pytest.approx(3979.911 / 4, rel=1e-3) and quarter.doffs == pytest.approx(124.343 / 4,
                                                                                                      rel=1e-3)
    with pytest.raises(CalibrationError, match="aspect ratio"):
        quarter.resized(741, 300)


def test_depth_png_is_millimetres(tmp_path):
    write_depth(tmp_path / "d.png", np.array([[1.2345, np.inf]], np.float32))
    import cv2

    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.tolist() == [[1234 if raw[0, 0] == 1234 else 1235, 0]]


# --- icvp-infer --depth / --ply ---

def test_cli_writes_depth_and_ply_matching_the_disparity(tmp_path, model):
    r = runner.invoke(app, [LEFT, RIGHT, "-o", str(tmp_path / "d.pfm"), "--model", model, "--focal", "300",
                            "--baseline", "0.1", "--depth", str(tmp_path / "z.npy"), "--ply", str(tmp_path / "p.ply"),
                            "--lr-check", "1", "--provider", "cpu"])
    assert r.exit_code == 0, r.output
    disp, z = sio.read_pfm(tmp_path / "d.pfm"), np.load(tmp_path / "z.npy")
    valid = np.isfinite(disp)
    assert 0 < valid.sum() < disp.size  # the left-right check removed some pixels
    assert np.allclose(z[valid], 300 * 0.1 / disp[valid], rtol=1e-5) and np.isinf(z[~valid]).all()
    assert len(read_ply(tmp_path / "p.ply")) == int((valid & (disp > 0)).sum())


def test_cli_ply_colours_of_a_16_bit_pair_are_8_bit(tmp_path, model):
    """A 16-bit pair is matched as 0..255; its points carry the same colours an 8-bit copy gives."""
    import cv2

    colours = {}
    for bits, scale in ((8, 1), (16, 257)):
        pair = []
        for side, path in (("l", LEFT), ("r", RIGHT)):
            image = cv2.imread(str(path), cv2.IMREAD_COLOR).astype(np.uint16) * scale
            cv2.imwrite(str(tmp_path / f"{side}{bits}.png"), image.astype(np.uint8 if bits == 8 else np.uint16))
            pair.append(str(tmp_path / f"{side}{bits}.png"))
        r = runner.invoke(app, [*pair, "-o", str(tmp_path / f"d{bits}.pfm"), "--model", model, "--focal", "300",
                                "--baseline", "0.1", "--ply", str(tmp_path / f"p{bits}.ply"), "--provider", "cpu"])
        assert r.exit_code == 0, r.output
        points = read_ply(tmp_path / f"p{bits}.ply")
        colours[bits] = np.stack([points["red"], points["green"], points["blue"]], axis=1)
    assert len(colours[8]) > 0 and np.array_equal(colours[8], colours[16])
    assert len(np.unique(colours[16])) > 10  # real colours, not 255 everywhere


def test_cli_depth_of_grey_images_uses_kittis_grey_cameras(tmp_path, model):
    import cv2

    for side, path in (("l", LEFT), ("r", RIGHT)):
        cv2.imwrite(str(tmp_path / f"{side}.png"), cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
    (tmp_path / "calib.txt").write_text(KITTI_CALIB)  # P0..P3, no size: the 144x96 test pair
    depths = {}
    for kind, pair in (("grey", ["l.png", "r.png"]), ("colour", [LEFT, RIGHT])):
        r = runner.invoke(app, [str(tmp_path / p) for p in pair] + [
            "-o", str(tmp_path / f"{kind}.pfm"), "--model", model, "--calib", str(tmp_path / "calib.txt"),
            "--depth", str(tmp_path / f"z_{kind}.pfm")])
        assert r.exit_code == 0, r.output
        disp, depths[kind] = sio.read_pfm(tmp_path / f"{kind}.pfm"), sio.read_pfm(tmp_path / f"z_{kind}.pfm")
        valid = np.isfinite(disp) & (disp > 0)
        baseline = 3.875744e02 / 7.215377e02 if kind == "grey" else (4.485728e01 + 3.395242e02) / 7.215377e02
        assert valid.mean() > 0.9 and np.allclose(depths[kind][valid], 7.215377e02 * baseline / disp[valid], rtol=1e-5)


def test_cli_resized_run_keeps_the_input_calibration(tmp_path, model):
    """--scale changes what the network sees; disparity, and so depth, stay in input pixels."""
    (tmp_path / "calib.txt").write_text("cam0=[300 0 71.5; 0 300 47.5; 0 0 1]\ndoffs=2\nbaseline=100\n"
                                        "width=144\nheight=96\n")
    r = runner.invoke(app, [LEFT, RIGHT, "-o", str(tmp_path / "d.npy"), "--model", model, "--calib",
                            str(tmp_path / "calib.txt"), "--depth", str(tmp_path / "z.pfm"), "--scale", "0.5"])
    assert r.exit_code == 0, r.output
    disp, z = np.load(tmp_path / "d.npy"), sio.read_pfm(tmp_path / "z.pfm")
    assert disp.shape == z.shape == (96, 144)
    assert np.allclose(z, 300 * 0.1 / (disp + 2), rtol=1e-5)


@pytest.mark.parametrize("content,message", [
    ("", "neither a Middlebury calib.txt"),
    ("hello world\n", "neither a Middlebury calib.txt"),
    ("cam0=[300 0 71.5; 0 300 47.5; 0 0 1]\n", "lacks baseline"),
    ("cam0=[300 0 71.5; 0 300 47.5; 0 0 1]\nbaseline=100\nwidth=640\nheight=480\n", "is for 640x480 images"),
    ("cam0=[300 0 71.5; 0 300 47.5; 0 0 1]\nbaseline=0\n", "baseline must be positive"),
    ("cam0=[300 0 71.5; 0 300]\nbaseline=100\n", "cam0 needs 9 numbers"),
    ("P2: 1 2 3\nP3: 4 5 6\n", "P2 needs 12 numbers"),
    ("cam0:\n  camera_model: pinhole\ncam1:\n  camera_model: pinhole\n", "Kalibr) goes to --rectify"),
    ("\x89PNG\r\n\x1a\n\xff\xfe", "not a text file (a Middlebury calib.txt or a KITTI calibration)"),  # an image
])
def test_bad_calibration_is_one_line_and_writes_nothing(tmp_path, model, content, message):
    calib = tmp_path / "calib.txt"
    calib.write_bytes(content.encode("latin-1"))
    out = tmp_path / "out"
    out.mkdir()
    r = runner.invoke(app, [LEFT, RIGHT, "-o", str(out / "d.pfm"), "--model", model, "--calib", str(calib),
                            "--depth", str(out / "z.pfm"), "--ply", str(out / "p.ply")])
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert [line for line in r.output.splitlines() if "error:" in line] == [
        next(line for line in r.output.splitlines() if message in line)]
    assert list(out.iterdir()) == []


def test_depth_without_calibration_is_a_usage_error(tmp_path, model):
    r = runner.invoke(app, [LEFT, RIGHT, "-o", str(tmp_path / "d.pfm"), "--model", model, "--depth",
                            str(tmp_path / "z.pfm")])
    assert r.exit_code == 2 and "need a calibration" in r.output and not list(tmp_path.iterdir())


@pytest.mark.parametrize("values,message", [
    (["--focal", "100", "--baseline", "0"], "baseline must be positive"),
    (["--focal", "-100", "--baseline", "0.1"], "focal length must be positive"),
    (["--focal", "nan", "--baseline", "0.1"], "focal is not a finite number"),
])
def test_bad_plain_calibration_value_is_a_usage_error(tmp_path, model, values, message):
    r = runner.invoke(app, [LEFT, RIGHT, "-o", str(tmp_path / "d.pfm"), "--model", model, *values, "--depth",
                            str(tmp_path / "z.npy")])
    assert r.exit_code == 2 and message in r.output and not list(tmp_path.iterdir())


@pytest.mark.skipif(not MOTORCYCLE.is_dir(), reason="shared Middlebury pair not present")
def test_motorcycle_depth_from_its_calibration():
    """The pair's own calibration (meta.json, quarter size): ground-truth disparity gives depths
    of 2-8 m, the range of the scene (a motorcycle a few metres in front of the rig)."""
    c = json.loads((MOTORCYCLE / "meta.json").read_text())["calib"]
    cal = Calibration(c["f"], c["cx"], c["cy"], c["baseline_mm"] / 1000, c["doffs"])
    z = cal.depth(np.load(MOTORCYCLE / "disp.npy"))
    finite = z[np.isfinite(z)]
    assert 1.5 < np.percentile(finite, 1) and np.percentile(finite, 99) < 8.0


@pytest.mark.skipif(not MOTORCYCLE.is_dir(), reason="shared Middlebury pair not present")
def test_eval_reports_depth_errors_where_there_is_a_calibration(tmp_path):
    from icvp_infer.cli.evaluate import app as eval_app

    r = runner.invoke(eval_app, ["--dataset", "folder", "--root", str(MOTORCYCLE), "--baseline", "sgbm",
                                 "--only-baseline", "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    assert "depth AbsRel | depth RMSE (m)" in r.output
    filled = json.loads((tmp_path / "r.json").read_text())["SGBM hole-filled"]["mean"]
    assert 0 < filled["depth_abs_rel"] < 0.2 and 0 < filled["depth_rmse"] < 1.0


def _calib_text(focal: float) -> str:
    """A Middlebury calib.txt for the 144x96 reference pair."""
    return (f"cam0=[{focal} 0 72; 0 {focal} 48; 0 0 1]\ncam1=[{focal} 0 72; 0 {focal} 48; 0 0 1]\ndoffs=0\n"
            "baseline=100\nwidth=144\nheight=96\n")


def test_a_calibration_glob_gives_each_scene_its_own(tmp_path, model):
    """'mb/*/calib.txt' beside 'mb/*/im0.png': each scene's depth from its own file (Z = f B / d);
    a scene without one is reported and the others are written."""
    for scene, focal in (("A", 500.0), ("B", 1000.0), ("C", None)):
        (tmp_path / "mb" / scene).mkdir(parents=True)
        (tmp_path / "mb" / scene / "im0.png").write_bytes(Path(LEFT).read_bytes())
        (tmp_path / "mb" / scene / "im1.png").write_bytes(Path(RIGHT).read_bytes())
        if focal:
            (tmp_path / "mb" / scene / "calib.txt").write_text(_calib_text(focal))
    mb = tmp_path / "mb"
    r = runner.invoke(app, [str(mb / "*" / "im0.png"), str(mb / "*" / "im1.png"), "-o", str(tmp_path / "d"),
                            "--calib", str(mb / "*" / "calib.txt"), "--depth", str(tmp_path / "z"), "--model", model])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert f"failed: {mb / 'C' / 'im0.png'}: no calibration for it" in r.output and "2 of 3 pairs written" in r.output
    for scene, focal in (("A", 500.0), ("B", 1000.0)):
        disp, depth = sio.read_pfm(tmp_path / "d" / scene / "im0.pfm"), sio.read_pfm(tmp_path / "z" / scene / "im0.pfm")
        valid = np.isfinite(depth)
        np.testing.assert_allclose(depth[valid] * disp[valid], focal * 0.1, rtol=1e-5)


@pytest.mark.parametrize("left,calib,message", [
    ("L", "mb/*/calib.txt", "is a glob: that needs LEFT and RIGHT globs"),
    ("mb/*/im0.png", "mb/*/*/calib.txt", "has more wildcards than"),
])
def test_a_calibration_glob_needs_matching_globs(tmp_path, model, left, calib, message):
    (tmp_path / "L").mkdir()
    (tmp_path / "R").mkdir()
    right = "R" if left == "L" else "mb/*/im1.png"
    r = runner.invoke(app, [str(tmp_path / left), str(tmp_path / right), "-o", str(tmp_path / "d"), "--calib",
                            str(tmp_path / calib), "--depth", str(tmp_path / "z"), "--model", model])
    assert r.exit_code == 2 and message in r.output and not (tmp_path / "d").exists(), r.output


def test_a_calibration_glob_may_sit_higher_up_the_tree(tmp_path, model):
    """KITTI raw: one calib_cam_to_cam.txt per day for every drive's frames; its one wildcard
    stands for the left glob's first."""
    kitti = ("P_rect_02: 721.5 0 72 44.9 0 721.5 48 0.2 0 0 1 0.003\n"
             "P_rect_03: 721.5 0 72 -339.6 0 721.5 48 2.2 0 0 1 0.003\n")
    for day in ("2011_09_26", "2011_09_29"):
        (tmp_path / day).mkdir()
        (tmp_path / day / "calib_cam_to_cam.txt").write_text(kitti)
        for side, image in (("image_02", LEFT), ("image_03", RIGHT)):
            (tmp_path / day / "drive_0001" / side).mkdir(parents=True, exist_ok=True)
            (tmp_path / day / "drive_0001" / side / "0000.png").write_bytes(Path(image).read_bytes())
    r = runner.invoke(app, [str(tmp_path / "*" / "*" / "image_02" / "*.png"), str(tmp_path / "*" / "*" / "image_03" /
                            "*.png"), "-o", str(tmp_path / "d"), "--calib", str(tmp_path / "*" / "calib_cam_to_cam.txt"),
                            "--depth", str(tmp_path / "z"), "--model", model])
    assert r.exit_code == 0, r.output
    assert sorted(p.relative_to(tmp_path / "z").as_posix() for p in (tmp_path / "z").rglob("*.pfm")) == [
        "2011_09_26/drive_0001/image_02/0000.pfm", "2011_09_29/drive_0001/image_02/0000.pfm"]
