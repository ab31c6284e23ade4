"""Rectification of an unrectified pair from an OpenCV stereo calibration (``--rectify``)."""

from __future__ import annotations

import pickle
import re
from dataclasses import replace
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from icvp_infer import StereoMatcher
from icvp_infer import io as sio
from icvp_infer.geometry import CalibrationError
from icvp_infer.rectification import StereoRig

from .conftest import LEFT, RIGHT, read_rgb, write_rgb
from .conftest import invoke_infer as invoke

HEIGHT, WIDTH = 96, 144  # the fixture pair's size


def make_rig(t=(-0.12, 0.003, 0.002), width=WIDTH, height=HEIGHT, fisheye=False) -> StereoRig:
    """Two slightly different cameras, the second 12 cm to the right, turned by about 1 degree,
    with radial distortion (``fisheye``: cv2.fisheye lenses, 80 degrees across)."""
    focal = 86.0 if fisheye else 150.0
    k1 = np.array([[focal, 0, 72], [0, focal, 48], [0, 0, 1]])
    k2 = np.array([[focal + 2, 0, 70], [0, focal + 1, 49], [0, 0, 1]])
    rotation = cv2.Rodrigues(np.array([0.01, -0.015, 0.005]))[0]
    d1, d2 = ([0.02, -0.01, 0, 0], [0.01, 0.0, 0, 0]) if fisheye else ([-0.05, 0.01, 0, 0, 0], [-0.03, 0.0, 0, 0, 0])
    return StereoRig(k1, np.array(d1), k2, np.array(d2), rotation, np.array(t, float), width, height, fisheye=fisheye)


#: The second camera's place from the first (T is the first camera's centre in the second's
#: frame): to the right, below, above; and the turn of the rectified views each gets.
LAYOUTS = {"right": ((-0.12, 0.003, 0.002), 0), "below": ((0.003, -0.12, 0.002), 90),
           "above": ((-0.003, 0.12, 0.002), -90)}


def rectification(rig: StereoRig) -> tuple[np.ndarray, ...]:
    """OpenCV's rectifying rotations R1, R2 and projections P1, P2 of the rig, made here."""
    size, t = (rig.width, rig.height), rig.T.reshape(3, 1)
    if rig.fisheye:
        return cv2.fisheye.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, size, rig.R, t,
                                         cv2.fisheye.CALIB_ZERO_DISPARITY, newImageSize=size, balance=0.0)[:4]
    return cv2.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, size, rig.R, t, flags=cv2.CALIB_ZERO_DISPARITY,
                             alpha=0)[:4]


def write_rig(path, rig: StereoRig, t_scale: float = 1.0) -> None:
    """The rig as OpenCV FileStorage (format by suffix), T multiplied by ``t_scale``."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key in ("K1", "D1", "K2", "D2", "R"):
        fs.write(key, getattr(rig, key))
    fs.write("T", rig.T.reshape(3, 1) * t_scale)
    fs.write("image_width", rig.width)
    fs.write("image_height", rig.height)
    if rig.fisheye:
        fs.write("distortion_model", "fisheye")
    fs.release()


def raw_pair_folders(root, rig: StereoRig, mirror_b: bool = False) -> None:
    """root/rig.yml, and root/L, root/R holding a.png and b.png: the test pair as the rig's
    cameras saw it (b mirrored, a different pair of the rig's size, with ``mirror_b``)."""
    write_rig(root / "rig.yml", rig)
    for side, img in zip(("L", "R"), rig.unrectify(read_rgb(LEFT), read_rgb(RIGHT))):
        (root / side).mkdir()
        write_rgb(root / side / "a.png", img)
        write_rgb(root / side / "b.png", img[:, ::-1] if mirror_b else img)


def inner(a: np.ndarray, margin: int = 12) -> np.ndarray:
    return a[margin:-margin, margin:-margin]


@pytest.mark.parametrize("layout", ["right", "below"])
@pytest.mark.parametrize("fisheye", [False, True], ids=["pinhole", "fisheye"])
def test_rectify_undoes_what_unrectify_made_of_the_views(fisheye, layout):
    rig = make_rig(t=LAYOUTS[layout][0], fisheye=fisheye)
    left, right = read_rgb(LEFT).astype(np.float32), read_rgb(RIGHT).astype(np.float32)
    if rig.turn:  # a vertical rig's views are turned: (W, H)
        left, right = np.ascontiguousarray(np.rot90(left)), np.ascontiguousarray(np.rot90(right))
    raw_left, raw_right = rig.unrectify(left, right)
    back_left, back_right = rig.rectify(raw_left, raw_right)
    assert back_left.shape == left.shape and back_left.dtype == left.dtype
    def smooth(img):  # the fixture's texture is pixel-fine, and two bilinear resamplings blur it
        return inner(cv2.GaussianBlur(img, (0, 0), 1.0))

    for back, original, raw in ((back_left, left, raw_left), (back_right, right, raw_right)):
        error = np.abs(smooth(back) - smooth(original)).mean()
        assert error < 0.1 * smooth(original).std()
        upright = np.ascontiguousarray(np.rot90(original, -rig.turn // 90))  # as the cameras hold it
        assert error < 0.25 * np.abs(smooth(raw) - smooth(upright)).mean()
    calib = rig.calibration
    assert calib.baseline == pytest.approx(np.linalg.norm(rig.T), rel=1e-6)
    assert calib.doffs == pytest.approx(0.0, abs=1e-6)  # zero disparity at infinity
    assert (calib.width, calib.height) == left.shape[1::-1] and calib.focal > 0


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("fisheye", [False, True], ids=["pinhole", "fisheye"])
def test_a_point_lands_on_one_row_of_the_rectified_views_at_the_disparity_of_its_depth(fisheye, layout):
    """Black-box geometry: a dot the raw cameras see (through their lenses, as OpenCV projects)
    is found on the same row of both rectified views, at disparity f B / Z of the rectified
    calibration, the second view's dot to the left (a vertical rig's views turned so). Matching
    a pinhole rectification to fisheye lenses misses by pixels."""
    t, turn = LAYOUTS[layout]
    rig = make_rig(t=t, fisheye=fisheye)
    assert rig.turn == turn
    project = cv2.fisheye.projectPoints if fisheye else cv2.projectPoints
    rows = np.arange(HEIGHT)[:, None, None]
    cols = np.arange(WIDTH)[None, :, None]

    def dot_at(where):  # one Gaussian dot per image, float32
        u, v = where.reshape(2)
        return np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * 2.0 ** 2)).repeat(3, 2).astype(np.float32)

    def centre(img):
        w = np.where(img[..., 0] > 0.05, img[..., 0], 0)
        y, x = np.mgrid[: img.shape[0], : img.shape[1]]
        return (w * x).sum() / w.sum(), (w * y).sum() / w.sum()

    calib, errors, unturned, to_rectified = rig.calibration, [], [], rig.rectified_rotation
    for x, y, z in ((-0.4, -0.2, 1.5), (0.3, 0.15, 2.0), (0.0, 0.0, 3.0), (0.5, -0.12, 1.2), (-0.6, 0.3, 2.5)):
        point = np.array([[[x, y, z]]])
        raw_left = dot_at(project(point, np.zeros(3), np.zeros(3), rig.K1, rig.D1)[0])
        raw_right = dot_at(project(point, cv2.Rodrigues(rig.R)[0], rig.T, rig.K2, rig.D2)[0])
        (u1, v1), (u2, v2) = (centre(view) for view in rig.rectify(raw_left, raw_right))
        depth = (to_rectified @ point.reshape(3))[2]  # Z in the rectified left camera's frame
        assert u1 - u2 > 0
        errors.append((abs(v1 - v2), abs((u1 - u2) - calib.focal * calib.baseline / depth)))
        z = float(calib.depth(np.full((1, 1), u1 - u2, np.float32))[0, 0])  # the dot back in 3D, rectified frame
        found = np.array([[(u1 - calib.cx) * z / calib.focal, (v1 - calib.cy) * z / calib.focal, z]])
        def angle(a, b):
            return np.arccos(np.clip(a.ravel() @ b.ravel() / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))
        assert angle(found @ rig.rectified_rotation, point) < 0.003  # turned back into the camera's frame
        unturned.append(angle(found, point))  # (a vertical rig's turn leaves the dot on the optical axis alone)
        assert np.linalg.norm(found) == pytest.approx(np.linalg.norm(point), rel=0.03)
    assert min(unturned) > 0.009 and max(unturned) > 0.02  # the rectified frame is not the camera's
    if turn == 0:
        assert np.allclose(rig.rectified_rotation, rectification(rig)[0])  # OpenCV's own
    else:  # turned about the optical axis: the views' rows run along the cameras' columns
        assert abs(rig.rectified_rotation[0, 1]) > 0.99 and (calib.width, calib.height) == (HEIGHT, WIDTH)
    assert np.max(errors, axis=0).tolist() == pytest.approx([0, 0], abs=0.1), errors
    if fisheye and turn == 0:  # the lens model matters: the same numbers as a pinhole rig put the dots rows apart
        pinhole = StereoRig(rig.K1, rig.D1, rig.K2, rig.D2, rig.R, rig.T, WIDTH, HEIGHT)
        point = np.array([[[0.5, -0.25, 1.2]]])
        raw_left = dot_at(project(point, np.zeros(3), np.zeros(3), rig.K1, rig.D1)[0])
        raw_right = dot_at(project(point, cv2.Rodrigues(rig.R)[0], rig.T, rig.K2, rig.D2)[0])
        (u1, v1), (u2, v2) = (centre(view) for view in pinhole.rectify(raw_left, raw_right))
        assert abs((u1 - u2) - pinhole.calibration.focal * pinhole.calibration.baseline / 1.2) > 1


@pytest.mark.parametrize("fisheye", [False, True], ids=["pinhole", "fisheye"])
def test_alpha_keeps_more_of_the_view_and_its_black_borders_are_outside_the_valid_region(tmp_path, fisheye):
    cropped, full = make_rig(fisheye=fisheye), replace(make_rig(fisheye=fisheye), alpha=1.0)
    white = np.full((HEIGHT, WIDTH, 3), 255, np.uint8)
    assert cropped.valid_region.mean() > 0.99
    view = full.rectify(white, white)[0]
    assert 0.03 < 1 - full.valid_region.mean() < 0.5  # black borders, where the camera saw nothing
    assert (view[~full.valid_region] < 255).all() and (view[full.valid_region] == 255).all()
    assert full.calibration.focal < cropped.calibration.focal  # the same pixels hold more of the view
    write_rig(tmp_path / "rig.yml", cropped)
    assert StereoRig.from_files(tmp_path / "rig.yml", alpha=1.0).calibration == full.calibration
    for alpha in (-0.1, 1.5, float("nan")):
        with pytest.raises(CalibrationError, match="alpha must be from 0 to 1"):
            replace(cropped, alpha=alpha)


def test_rig_files_in_every_opencv_format_and_split_files_agree(tmp_path):
    rig = make_rig()
    loaded = []
    for suffix in ("yml", "xml", "json"):
        write_rig(tmp_path / f"rig.{suffix}", rig)
        loaded.append(StereoRig.from_files(tmp_path / f"rig.{suffix}"))
    # OpenCV's stereo_calib sample: intrinsics (M1, D1, M2, D2) and extrinsics (R, T) apart
    fs = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", rig.K1), ("D1", rig.D1), ("M2", rig.K2), ("D2", rig.D2)):
        fs.write(key, value)
    fs.write("image_size", np.array([WIDTH, HEIGHT], float))
    fs.release()
    fs = cv2.FileStorage(str(tmp_path / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", rig.R)
    fs.write("T", rig.T.reshape(3, 1))
    fs.release()
    loaded.append(StereoRig.from_files(tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml"))
    (tmp_path / "plain.yaml").write_text(  # plain YAML lists, no OpenCV header
        f"K1: {rig.K1.ravel().tolist()}\nD1: {rig.D1.tolist()}\nK2: {rig.K2.ravel().tolist()}\n"
        f"D2: {rig.D2.tolist()}\nR: {rig.R.ravel().tolist()}\nT: {rig.T.tolist()}\nimage_size: [{WIDTH}, {HEIGHT}]\n")
    loaded.append(StereoRig.from_files(tmp_path / "plain.yaml"))
    for other in loaded:
        for key in ("K1", "D1", "K2", "D2", "R", "T"):
            assert np.allclose(getattr(other, key), getattr(rig, key), atol=1e-12), key
        assert (other.width, other.height) == (WIDTH, HEIGHT)
    write_rig(tmp_path / "mm.yml", rig, t_scale=1000)
    assert np.allclose(StereoRig.from_files(tmp_path / "mm.yml", unit="mm").T, rig.T)
    with pytest.raises(CalibrationError, match=r"mm.yml: rig baseline \|T\| is 120.*--rectify-unit mm"):
        StereoRig.from_files(tmp_path / "mm.yml")


def camera_info(k, d, r, p, width=WIDTH, height=HEIGHT, model="plumb_bob") -> str:
    """A ROS camera_info YAML (as camera_calibration writes it)."""
    def matrix(a, rows, cols):
        return f"\n  rows: {rows}\n  cols: {cols}\n  data: {np.asarray(a).ravel().tolist()}"
    return (f"image_width: {width}\nimage_height: {height}\ncamera_name: cam\ncamera_matrix:{matrix(k, 3, 3)}\n"
            f"distortion_model: {model}\ndistortion_coefficients:{matrix(d, 1, len(d))}\n"
            f"rectification_matrix:{matrix(r, 3, 3)}\nprojection_matrix:{matrix(p, 3, 4)}\n")


def test_ros_camera_info_pairs_give_the_same_rig(tmp_path):
    rig = make_rig()
    r1, r2, p1, p2, *_ = cv2.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, (WIDTH, HEIGHT), rig.R,
                                           rig.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    (tmp_path / "left.yaml").write_text(camera_info(rig.K1, rig.D1, r1, p1))
    (tmp_path / "right.yaml").write_text(camera_info(rig.K2, rig.D2, r2, p2))
    ros = StereoRig.from_files(tmp_path / "left.yaml", tmp_path / "right.yaml")
    assert np.allclose(ros.R, rig.R, atol=1e-6) and np.allclose(ros.T, rig.T, atol=1e-6)
    assert np.allclose(ros.K2, rig.K2) and np.allclose(ros.D2, rig.D2)
    left = read_rgb(LEFT)
    assert np.abs(ros.rectify(left, left)[0].astype(int) - rig.rectify(left, left)[0]).max() <= 1
    with pytest.raises(CalibrationError, match="come as two files"):
        StereoRig.from_files(tmp_path / "left.yaml")
    (tmp_path / "fisheye.yaml").write_text(camera_info(rig.K2, [0.1, 0, 0, 0], r2, p2, model="equidistant"))
    with pytest.raises(CalibrationError, match="one camera_info is of a fisheye lens"):
        StereoRig.from_files(tmp_path / "left.yaml", tmp_path / "fisheye.yaml")
    (tmp_path / "kb.yaml").write_text(camera_info(rig.K2, [0.1, 0, 0, 0], r2, p2, model="kannala_brandt"))
    with pytest.raises(CalibrationError, match="distortion_model kannala_brandt is not a lens model rectified here"):
        StereoRig.from_files(tmp_path / "left.yaml", tmp_path / "kb.yaml")
    (tmp_path / "other.yaml").write_text(camera_info(rig.K2, rig.D2, r2, p2, width=160))
    with pytest.raises(CalibrationError, match="differ in size: 144x96 and 160x96"):
        StereoRig.from_files(tmp_path / "left.yaml", tmp_path / "other.yaml")
    with pytest.raises(CalibrationError, match="first camera_info is the right camera's"):
        StereoRig.from_files(tmp_path / "right.yaml", tmp_path / "left.yaml")


def kalibr_camchain(rig: StereoRig, cam1: dict | None = None) -> str:
    """The rig as a Kalibr camchain (PyYAML's block style, as kalibr_calibrate_cameras writes it;
    OpenCV's YAML reader fails on it), cam1's entries replaced by ``cam1``."""
    import yaml

    def camera(k, d):
        return {"camera_model": "pinhole", "intrinsics": [float(v) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2])],
                "distortion_model": "equidistant" if rig.fisheye else "radtan", "distortion_coeffs": d[:4].tolist(),
                "resolution": [WIDTH, HEIGHT], "rostopic": "/cam/image_raw"}
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rig.R, rig.T
    chain = {"cam0": camera(rig.K1, rig.D1), "cam1": {"T_cn_cnm1": pose.tolist(), **camera(rig.K2, rig.D2)}}
    chain["cam1"].update(cam1 or {})
    return yaml.safe_dump(chain, default_flow_style=None)


def kitti_raw_calibration(rig: StereoRig, skip: str = "", cams: tuple[str, str] = ("02", "03")) -> str:
    """The rig as cameras ``cams`` of a KITTI raw calib_cam_to_cam.txt, each posed from a
    camera 00 that neither is (``skip``: an entry left out)."""
    to_left = cv2.Rodrigues(np.array([0.004, 0.003, -0.005]))[0], np.array([0.06, 0.0003, 0.0026])
    to_right = rig.R @ to_left[0], rig.R @ to_left[1] + rig.T  # X_3 = R X_2 + T, X_2 = R_02 X_0 + T_02
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for cam, k, d, (r, t) in ((cams[0], rig.K1, rig.D1, to_left), (cams[1], rig.K2, rig.D2, to_right)):
        for key, values in (("S", [WIDTH, HEIGHT]), ("K", k), ("D", d), ("R", r), ("T", t)):
            if f"{key}_{cam}" != skip:
                lines.append(f"{key}_{cam}: " + " ".join(f"{v:.12e}" for v in np.ravel(values)))
        lines.append(f"P_rect_{cam}: " + " ".join(["7.2e+02"] + ["0"] * 11))
    return "\n".join(lines) + "\n"


def test_kalibr_camchains_and_kitti_raw_calibrations_give_the_same_rig(tmp_path):
    rig = make_rig()
    (tmp_path / "camchain.yaml").write_text(kalibr_camchain(rig))
    (tmp_path / "calib_cam_to_cam.txt").write_text(kitti_raw_calibration(rig))
    for path in ("camchain.yaml", "calib_cam_to_cam.txt"):
        other = StereoRig.from_files(tmp_path / path)
        for key in ("K1", "K2", "R", "T"):
            assert np.allclose(getattr(other, key), getattr(rig, key), atol=1e-9), (path, key)
        size = 4 if path == "camchain.yaml" else 5  # radtan: k1, k2, p1, p2
        assert np.allclose(other.D1, rig.D1[:size]) and np.allclose(other.D2, rig.D2[:size])
        assert (other.width, other.height) == (WIDTH, HEIGHT)
        assert other.calibration.baseline == pytest.approx(rig.calibration.baseline)
    (tmp_path / "plain.yaml").write_text(kalibr_camchain(rig, {"distortion_model": "none", "distortion_coeffs": []}))
    assert StereoRig.from_files(tmp_path / "plain.yaml").D2.size == 0


def test_other_cameras_of_kalibr_and_kitti_files_are_chosen_by_number(tmp_path, model):
    import yaml

    rig = make_rig()
    first = kalibr_camchain(rig)
    chain = yaml.safe_load(first)
    to_cam1 = np.eye(4)  # a third camera in front of the rig: cam0, then the rig as cam1 and cam2
    to_cam1[:3, :3], to_cam1[:3, 3] = cv2.Rodrigues(np.array([0.02, 0.01, -0.01]))[0], [-0.05, 0.01, 0.0]
    chain = {"cam0": chain["cam0"], "cam1": {**chain["cam0"], "T_cn_cnm1": to_cam1.tolist()}, "cam2": chain["cam1"]}
    (tmp_path / "chain.yaml").write_text(yaml.safe_dump(chain, default_flow_style=None))
    pair = StereoRig.from_files(tmp_path / "chain.yaml", cameras=(1, 2))
    assert np.allclose(pair.R, rig.R) and np.allclose(pair.T, rig.T) and np.allclose(pair.K2, rig.K2)
    rig_pose = np.eye(4)
    rig_pose[:3, :3], rig_pose[:3, 3] = rig.R, rig.T
    wide = StereoRig.from_files(tmp_path / "chain.yaml", cameras=(0, 2))  # down the chain: cam2 from cam1 from cam0
    assert np.allclose(wide.R, (rig_pose @ to_cam1)[:3, :3]) and np.allclose(wide.T, (rig_pose @ to_cam1)[:3, 3])
    with pytest.raises(CalibrationError, match=r"second camera is left of the first.*Kalibr or KITTI file, its two "
                                               "numbers reversed"):
        StereoRig.from_files(tmp_path / "chain.yaml", cameras=(2, 1))
    with pytest.raises(CalibrationError, match="needs cam0, cam1, cam2, cam3 for cameras 0 and 3, has no cam3"):
        StereoRig.from_files(tmp_path / "chain.yaml", cameras=(0, 3))
    (tmp_path / "grey.txt").write_text(kitti_raw_calibration(rig, cams=("00", "01")))
    grey = StereoRig.from_files(tmp_path / "grey.txt", cameras=(0, 1))
    assert np.allclose(grey.R, rig.R) and np.allclose(grey.T, rig.T) and np.allclose(grey.K1, rig.K1)
    assert grey.source == f"{tmp_path / 'grey.txt'} (KITTI cameras 00 and 01)"
    assert pair.source == f"{tmp_path / 'chain.yaml'} (Kalibr cam1 and cam2)"
    with pytest.raises(CalibrationError, match=r"lacks S_02, K_02, R_02, T_02 \(cameras 02 and 03 are the pair\)"):
        StereoRig.from_files(tmp_path / "grey.txt")
    write_rig(tmp_path / "rig.yml", rig)
    with pytest.raises(CalibrationError, match=r"rig.yml describes one pair of cameras, 1 and 2 \(2,1 takes"):
        StereoRig.from_files(tmp_path / "rig.yml", cameras=(0, 1))
    with pytest.raises(CalibrationError, match="two different camera numbers"):
        StereoRig.from_files(tmp_path / "chain.yaml", cameras=(1, 1))
    raw = rig.unrectify(read_rgb(LEFT), read_rgb(RIGHT))
    paths = write_rgb(tmp_path / "l.png", raw[0]), write_rgb(tmp_path / "r.png", raw[1])
    for extra, code, message in (([], 0, ""), (["--rectify-cameras", "1,1"], 2, "two different camera numbers"),
                                 (["--rectify-cameras", "one,two"], 2, "must be two different camera numbers L,R")):
        r = invoke(*paths, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "chain.yaml",
                   *(extra or ["--rectify-cameras", "1,2"]))
        assert r.exit_code == code and message in r.output, r.output
    r = invoke(*paths, "-o", tmp_path / "e.pfm", "--model", model, "--rectify-cameras", "1,2")
    assert r.exit_code == 2 and "--rectify-cameras is for --rectify's calibration: give --rectify too" in r.output


def test_an_opencv_rig_whose_second_camera_is_the_left_is_taken_with_cameras_2_1(tmp_path, model):
    rig = make_rig()
    swapped = SimpleNamespace(K1=rig.K2, D1=rig.D2, K2=rig.K1, D2=rig.D1, R=rig.R.T, T=-rig.R.T @ rig.T, width=WIDTH,
                              height=HEIGHT, fisheye=False)
    write_rig(tmp_path / "rig.yml", swapped)  # calibrated with the right camera as camera 1
    with pytest.raises(CalibrationError, match=r"second camera is left of the first: swap LEFT and RIGHT and the "
                                               r"cameras \(--rectify-cameras 2,1 for an OpenCV file"):
        StereoRig.from_files(tmp_path / "rig.yml")
    again = StereoRig.from_files(tmp_path / "rig.yml", cameras=(2, 1))
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        assert np.allclose(getattr(again, key), getattr(rig, key)), key
    assert again.source == f"{tmp_path / 'rig.yml'} (camera 2 as the left)"
    assert StereoRig.from_files(tmp_path / "rig.yml", cameras=(2, 1)).calibration == rig.calibration
    raw = rig.unrectify(read_rgb(LEFT), read_rgb(RIGHT))
    paths = write_rgb(tmp_path / "l.png", raw[0]), write_rgb(tmp_path / "r.png", raw[1])
    r = invoke(*paths, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "rig.yml",
               "--rectify-cameras", "2,1")
    assert r.exit_code == 0, r.output
    matcher = StereoMatcher(model, providers=["openvino"])
    assert np.array_equal(sio.read_pfm(tmp_path / "d.pfm"), matcher.predict(*rig.rectify(*raw)))
    r = invoke(*paths, "-o", tmp_path / "e.pfm", "--model", model, "--rectify", tmp_path / "rig.yml")
    assert r.exit_code == 1 and "--rectify-cameras 2,1" in r.output and not (tmp_path / "e.pfm").exists()


@pytest.mark.parametrize("cam1, message", [
    ({"camera_model": "omni"}, "cam1 camera_model is omni: only pinhole"),
    ({"distortion_model": "fov"}, "cam1 distortion_model is fov: radtan, equidistant .fisheye. and none"),
    ({"distortion_model": "equidistant"}, "one camera is a fisheye lens"),
    ({"resolution": [160, 96]}, r"the cameras. images differ in size: \[144, 96\] and \[160, 96\]"),
    ({"intrinsics": [150, 150, 72]}, "cam1 intrinsics needs 4 numbers, has 3"),
    ({"intrinsics": ["f", 150, 72, 48]}, "cam1 intrinsics must be finite numbers"),
    ({"T_cn_cnm1": None}, "cam1 T_cn_cnm1 must be finite numbers"),
])
def test_bad_kalibr_camchains_say_what_is_wrong(tmp_path, cam1, message):
    path = tmp_path / "camchain.yaml"
    path.write_text(kalibr_camchain(make_rig(), cam1))
    with pytest.raises(CalibrationError, match=f"camchain.yaml: {message}"):
        StereoRig.from_files(path)


@pytest.mark.parametrize("content, message", [
    ("cam0:\n  camera_model: pinhole\n", "a Kalibr camchain needs cam0, cam1 for cameras 0 and 1, has no cam1"),
    ("cam0:\n  intrinsics: [1, 2\n", "cannot be parsed as YAML"),
])
def test_kalibr_files_without_two_cameras_or_not_yaml_are_refused(tmp_path, content, message):
    path = tmp_path / "camchain.yaml"
    path.write_text(content)
    with pytest.raises(CalibrationError, match=f"camchain.yaml: {message}"):
        StereoRig.from_files(path)


def test_a_unit_is_refused_for_files_whose_baseline_is_in_metres(tmp_path, model):
    rig = make_rig()
    r1, r2, p1, p2 = rectification(rig)
    (tmp_path / "left.yaml").write_text(camera_info(rig.K1, rig.D1, r1, p1))
    (tmp_path / "right.yaml").write_text(camera_info(rig.K2, rig.D2, r2, p2))
    (tmp_path / "camchain.yaml").write_text(kalibr_camchain(rig))
    (tmp_path / "calib_cam_to_cam.txt").write_text(kitti_raw_calibration(rig))
    for files, name in (((tmp_path / "camchain.yaml",), "a Kalibr camchain"),
                        ((tmp_path / "calib_cam_to_cam.txt",), "a KITTI calib_cam_to_cam.txt"),
                        ((tmp_path / "left.yaml", tmp_path / "right.yaml"), "ROS camera_info")):
        assert np.allclose(StereoRig.from_files(*files, unit="m").T, rig.T, atol=1e-6)
        with pytest.raises(CalibrationError, match=f"{name} gives (T|the baseline) in metres: the unit"):
            StereoRig.from_files(*files, unit="mm")
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "camchain.yaml",
               "--rectify-unit", "mm")
    assert r.exit_code == 1 and "a Kalibr camchain gives T in metres" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "d.pfm").exists()


def test_grey_images_are_refused_by_kittis_colour_cameras(tmp_path, model):
    rig = make_rig()
    (tmp_path / "colour.txt").write_text(kitti_raw_calibration(rig))
    (tmp_path / "grey.txt").write_text(kitti_raw_calibration(rig, cams=("00", "01")))
    colour, grey = StereoRig.from_files(tmp_path / "colour.txt"), StereoRig.from_files(tmp_path / "grey.txt",
                                                                                       cameras=(0, 1))
    raw = rig.unrectify(read_rgb(LEFT), read_rgb(RIGHT))
    grey_raw = [cv2.cvtColor(v, cv2.COLOR_RGB2GRAY) for v in raw]
    assert colour.colour and not grey.colour
    assert np.array_equal(colour.rectify(*raw)[0], grey.rectify(*raw)[0])  # the same rig, either way
    assert grey.rectify(*grey_raw)[0].ndim == 2
    with pytest.raises(CalibrationError, match=r"the left image is grey, and the rig \(.*colour.txt \(KITTI cameras "
                                               r"02 and 03\)\) is of colour cameras: .*--rectify-cameras 0,1"):
        colour.rectify(*grey_raw)
    paths = [tmp_path / "l.png", tmp_path / "r.png"]
    for path, view in zip(paths, grey_raw):
        cv2.imwrite(str(path), view)  # one channel, as KITTI stores its grey images
    r = invoke(*paths, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "colour.txt")
    assert r.exit_code == 1 and "is of colour cameras" in r.output and not (tmp_path / "d.pfm").exists()
    r = invoke(*paths, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "grey.txt",
               "--rectify-cameras", "0,1")
    assert r.exit_code == 0, r.output
    assert sio.read_disparity(tmp_path / "d.pfm").shape == (HEIGHT, WIDTH)


def test_bad_kitti_raw_calibrations_say_what_is_wrong(tmp_path):
    path = tmp_path / "calib_cam_to_cam.txt"
    path.write_text(kitti_raw_calibration(make_rig(), skip="T_03"))
    with pytest.raises(CalibrationError, match="calib_cam_to_cam.txt: KITTI calib_cam_to_cam lacks T_03"):
        StereoRig.from_files(path)
    path.write_text(kitti_raw_calibration(make_rig()).replace("S_03: 1.44", "S_03: 1.60"))
    with pytest.raises(CalibrationError, match="differ in size"):
        StereoRig.from_files(path)
    path.write_text(kitti_raw_calibration(make_rig(), skip="D_02"))  # no D: no distortion
    assert StereoRig.from_files(path).D1.size == 0


def test_fisheye_rigs_from_opencv_ros_and_kalibr_files_agree(tmp_path):
    rig = make_rig(fisheye=True)
    write_rig(tmp_path / "rig.yml", rig)
    r1, r2, p1, p2 = rectification(rig)
    (tmp_path / "left.yaml").write_text(camera_info(rig.K1, rig.D1, r1, p1, model="equidistant"))
    (tmp_path / "right.yaml").write_text(camera_info(rig.K2, rig.D2, r2, p2, model="equidistant"))
    (tmp_path / "camchain.yaml").write_text(kalibr_camchain(rig))
    left = read_rgb(LEFT)
    expected = rig.rectify(left, left)[0]
    for paths in (["rig.yml"], ["left.yaml", "right.yaml"], ["camchain.yaml"]):
        other = StereoRig.from_files(*(tmp_path / path for path in paths))
        assert other.fisheye, paths
        for key in ("K1", "D1", "K2", "D2"):
            assert np.allclose(getattr(other, key), getattr(rig, key)), (paths, key)
        assert np.allclose(other.R, rig.R, atol=1e-6) and np.allclose(other.T, rig.T, atol=1e-6), paths
        assert np.abs(other.rectify(left, left)[0].astype(int) - expected).max() <= 1, paths
    with pytest.raises(CalibrationError, match="D1 of a fisheye lens must have 4 coefficients .k1..k4., got 5"):
        StereoRig(rig.K1, np.zeros(5), rig.K2, rig.D2, rig.R, rig.T, WIDTH, HEIGHT, fisheye=True)
    (tmp_path / "odd.yml").write_text((tmp_path / "rig.yml").read_text().replace("fisheye", "omnidir"))
    with pytest.raises(CalibrationError, match="distortion_model omnidir is not a lens model rectified here"):
        StereoRig.from_files(tmp_path / "odd.yml")


def test_a_rig_without_distortion_rectifies_with_none():
    rig = make_rig()
    plain = StereoRig(rig.K1, np.zeros(0), rig.K2, np.zeros(0), rig.R, rig.T, WIDTH, HEIGHT)
    left = read_rgb(LEFT)
    out_left, _ = plain.rectify(left, left)
    assert out_left.dtype == np.uint8 and out_left.shape == left.shape


@pytest.mark.parametrize("change, message", [
    (dict(t=(-120.0, 3.0, 2.0)), "give T in metres"),
    (dict(t=(0.12, 0.0, 0.0)), "second camera is left of the first"),
    (dict(t=(0.12, 0.0, 0.0), fisheye=True), "second camera is left of the first"),
    (dict(t=(0.0, 0.0, 0.0)), "at one place"),
])
def test_rigs_that_cannot_be_matched_are_refused_before_any_image(change, message):
    with pytest.raises(CalibrationError, match=message):
        make_rig(**change)


@pytest.mark.parametrize("content, message", [
    (None, "cannot read rig calibration"),
    ("", "is empty"),
    ("not: [a valid\n", "not an OpenCV YAML, XML or JSON file"),
    ("cam0=[300 0 71.5; 0 300 47.5; 0 0 1]\nbaseline=100\n", "calibration of rectified images .*--calib, without"),
    ("K1: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nimage_size: [144, 96]\n", "has no K2 or M2"),
    ("K1: [1, 0, 0]\nK2: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nT: [-0.1, 0, 0]\n"
     "image_size: [144, 96]\n", "K1 must be 3x3"),
    ("K1: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nK2: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nR: [2, 0, 0, 0, 1, 0, 0, 0, 1]\n"
     "T: [-0.1, 0, 0]\nimage_size: [144, 96]\n", "not a rotation"),
    ("K1: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nK2: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
     "T: [-0.1, 0, 0]\n", "no image size"),
])
def test_bad_rig_files_say_what_is_wrong(tmp_path, content, message):
    path = tmp_path / "rig.yml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(CalibrationError, match=message):
        StereoRig.from_files(path)


def test_a_rig_with_values_that_are_not_numbers_is_refused():
    rig = make_rig()
    with pytest.raises(CalibrationError, match="rig K2 has values that are not finite numbers"):
        StereoRig(rig.K1, rig.D1, rig.K2 * np.nan, rig.D2, rig.R, rig.T, WIDTH, HEIGHT)


def test_images_of_another_size_are_refused():
    with pytest.raises(CalibrationError, match=r"calibrated for 144x96 images, the left image is 100x96"):
        make_rig().rectify(np.zeros((96, 100, 3), np.uint8), np.zeros((96, 144, 3), np.uint8))


def test_a_pickled_rig_carries_no_tables_and_rectifies_the_same():
    rig = make_rig()
    left = read_rgb(LEFT)
    expected = rig.rectify(left, left)[0]
    assert "left" in rig._cache
    copy = pickle.loads(pickle.dumps(rig))  # as a Ray worker receives it
    assert "left" not in copy._cache and "right" not in copy._cache
    assert np.array_equal(copy.rectify(left, left)[0], expected)


def test_a_rig_used_by_two_threads_never_shows_one_table_without_the_other():
    """A Ray worker rectifies two pairs at once on a rig that arrived without its tables: while
    one thread makes them, the other must find neither (and make them too) or both, never the
    left alone (which failed the second pair with a KeyError)."""
    import threading

    rig = make_rig(width=WIDTH * 8, height=HEIGHT * 8)  # tables that take a while to make
    image = np.zeros((HEIGHT * 8, WIDTH * 8), np.uint8)
    making = threading.Thread(target=rig.rectify, args=(image, image))
    making.start()
    halves = 0
    while making.is_alive():
        tables = set(rig._cache) & {"left", "right"}
        halves += len(tables) == 1
    making.join()
    assert halves == 0 and {"left", "right"} <= set(rig._cache)


def test_cli_rectifies_before_matching_and_uses_the_rectified_calibration(tmp_path, model):
    rig = make_rig()
    write_rig(tmp_path / "rig.yml", rig)
    rectified = read_rgb(LEFT), read_rgb(RIGHT)
    raw = rig.unrectify(*rectified)
    raw_paths = write_rgb(tmp_path / "raw_left.png", raw[0]), write_rgb(tmp_path / "raw_right.png", raw[1])
    r = invoke(*raw_paths, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "rig.yml",
               "--depth", tmp_path / "z.npy", "--ply", tmp_path / "p.ply", "--precision", "f32", "-v")
    assert r.exit_code == 0, r.output
    c = rig.calibration
    assert (f"rectifying 144x96 pairs with {tmp_path / 'rig.yml'}; the rectified views: focal {c.focal:.3f} px, "
            f"principal point ({c.cx:.3f}, {c.cy:.3f}) px, baseline {c.baseline:.6f} m") in r.output
    disparity = sio.read_pfm(tmp_path / "d.pfm")
    matcher = StereoMatcher(model, providers=["openvino"], precision="f32")  # bf16's rounding would add to the bound
    # exactly the network's disparity of the rectified views
    assert np.array_equal(disparity, matcher.predict(*rig.rectify(*(sio.decode_image(p) for p in raw_paths))))
    # which is the disparity of the pair before it was unrectified, up to the two resamplings
    truth = matcher.predict(*rectified)
    assert np.median(np.abs(inner(disparity) - inner(truth))) < 0.5
    unrectified = matcher.predict(*raw)
    assert np.median(np.abs(inner(unrectified) - inner(truth))) > 2 * np.median(np.abs(inner(disparity) - inner(truth)))
    assert np.allclose(np.load(tmp_path / "z.npy"), rig.calibration.depth(disparity))


@pytest.mark.parametrize("layout", ["below", "above"])
def test_a_vertical_rigs_views_are_turned_and_matched_along_the_cameras_columns(tmp_path, model, layout):
    """Portrait cameras one above the other: the rectified views, turned so that the second
    camera is on the right, are the fixture pair, and every output is of the turned view."""
    t, turn = LAYOUTS[layout]
    k1, k2 = np.array([[150.0, 0, 48], [0, 150, 72], [0, 0, 1]]), np.array([[152.0, 0, 49], [0, 151, 70], [0, 0, 1]])
    rig = replace(make_rig(t=t), K1=k1, K2=k2, width=HEIGHT, height=WIDTH)
    assert rig.turn == turn and (rig.calibration.width, rig.calibration.height) == (WIDTH, HEIGHT)
    write_rig(tmp_path / "rig.yml", rig)
    rectified = read_rgb(LEFT), read_rgb(RIGHT)
    raw = rig.unrectify(*rectified)
    assert raw[0].shape == (WIDTH, HEIGHT, 3)  # portrait
    raw_paths = write_rgb(tmp_path / "top.png", raw[0]), write_rgb(tmp_path / "bottom.png", raw[1])
    r = invoke(*raw_paths, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "rig.yml",
               "--depth", tmp_path / "z.npy", "--rectified", tmp_path / "view.png", "-v", "--ply", tmp_path / "r.ply")
    assert r.exit_code == 0, r.output
    side = "below" if turn > 0 else "above"
    assert (f"the second camera is {side} the first: the rectified views are turned {abs(turn)} degrees "
            f"{'counter-clockwise' if turn > 0 else 'clockwise'}") in r.output
    disparity = sio.read_pfm(tmp_path / "d.pfm")
    assert disparity.shape == (HEIGHT, WIDTH)
    matcher = StereoMatcher(model, providers=["openvino"])
    views = rig.rectify(*(sio.decode_image(p) for p in raw_paths))
    assert np.array_equal(sio.decode_image(tmp_path / "view.png"), views[0])
    assert np.array_equal(disparity, matcher.predict(*views))
    truth = matcher.predict(*rectified)
    error = np.median(np.abs(inner(disparity) - inner(truth)))  # two resamplings: 0.5 to 0.6 px
    upright = [np.ascontiguousarray(np.rot90(v, -turn // 90)) for v in views]  # not turned: the baseline on columns
    unturned = np.rot90(matcher.predict(*upright), turn // 90)
    assert error < 1.0 and np.median(np.abs(inner(unturned) - inner(truth))) > 10 * error
    assert np.allclose(np.load(tmp_path / "z.npy"), rig.calibration.depth(disparity))
    from icvp_infer.geometry import read_ply

    r = invoke(*raw_paths, "-o", tmp_path / "d2.pfm", "--model", model, "--rectify", tmp_path / "rig.yml",
               "--ply", tmp_path / "c.ply", "--ply-frame", "camera")
    assert r.exit_code == 0, r.output
    (rectified_points, colours), (camera_points, same) = read_ply(tmp_path / "r.ply"), read_ply(tmp_path / "c.ply")
    assert np.array_equal(colours, same)
    assert np.allclose(camera_points, rectified_points @ rig.rectified_rotation, atol=1e-5)
    assert abs(rig.rectified_rotation[0, 1]) > 0.99  # the turned view's x is the camera's y (or -y)
    assert not np.allclose(camera_points, rectified_points, atol=0.1)


def test_cli_writes_the_rectified_view_the_outputs_are_of(tmp_path, model):
    rig = make_rig()
    write_rig(tmp_path / "rig.yml", rig)
    raw = rig.unrectify(read_rgb(LEFT), read_rgb(RIGHT))
    raw16 = [(img.astype(np.uint16) * 257 + 100) for img in raw]  # a 16-bit camera
    paths = []
    for side, img in zip(("left", "right"), raw16):
        cv2.imwrite(str(tmp_path / f"{side}.png"), img[:, :, ::-1])
        paths.append(tmp_path / f"{side}.png")
    r = invoke(*paths, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "rig.yml",
               "--rectified", tmp_path / "view.png", "--ply", tmp_path / "p.ply", "--rectified-pair",
               tmp_path / "check.png")
    assert r.exit_code == 0, r.output
    view = sio.decode_image(tmp_path / "view.png")
    expected, expected_right = rig.rectify(*(sio.decode_image(p) for p in paths))
    assert view.dtype == np.uint16 and np.array_equal(view, expected)
    check = sio.decode_image(tmp_path / "check.png")  # both views, a green line every 32 rows
    assert check.shape == (HEIGHT, 2 * WIDTH, 3) and check.dtype == np.uint16
    rows = np.arange(HEIGHT) % 32 != 0
    assert np.array_equal(check[rows, :WIDTH], expected[rows]) and np.array_equal(check[rows, WIDTH:],
                                                                                  expected_right[rows])
    assert (check[::32] == [0, 65535, 0]).all()
    from icvp_infer.geometry import read_ply

    _, colours = read_ply(tmp_path / "p.ply")  # the points are coloured from the rectified view
    finite = np.isfinite(sio.read_pfm(tmp_path / "d.pfm"))
    assert len(colours) == finite.sum() and np.abs(colours - expected[finite] / 257).max() < 1
    r = invoke(*paths, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "rig.yml",
               "--rectified", tmp_path / "view.jpg")
    assert r.exit_code == 0, r.output
    assert cv2.imread(str(tmp_path / "view.jpg")).shape == (HEIGHT, WIDTH, 3)


def test_the_epipolar_check_of_grey_views_is_colour():
    from icvp_infer.rectification import epipolar_check

    grey = np.full((70, 10), 7, np.uint8)
    check = epipolar_check(grey, grey + 1, every=32)
    assert check.shape == (70, 20, 3) and (check[[0, 32, 64]] == [0, 255, 0]).all()
    assert (check[1, :10] == 7).all() and (check[1, 10:] == 8).all()
    assert (epipolar_check(np.zeros((4, 4, 3), np.float32), np.zeros((4, 4, 3), np.float32))[0] == [0, 255, 0]).all()


def test_cli_with_rectify_alpha_marks_the_black_borders_invalid_in_every_output(tmp_path, model):
    rig = make_rig()
    write_rig(tmp_path / "rig.yml", rig)
    raw = rig.unrectify(read_rgb(LEFT), read_rgb(RIGHT))
    paths = write_rgb(tmp_path / "l.png", raw[0]), write_rgb(tmp_path / "r.png", raw[1])
    r = invoke(*paths, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "rig.yml",
               "--rectify-alpha", "1", "--mask", tmp_path / "m.png", "--depth", tmp_path / "z.npy",
               "--rectified", tmp_path / "view.png")
    assert r.exit_code == 0, r.output
    region = replace(rig, alpha=1.0).valid_region
    disparity, mask = sio.read_pfm(tmp_path / "d.pfm"), sio.decode_image(tmp_path / "m.png") > 0
    assert not region.all() and np.array_equal(mask, region) and np.array_equal(np.isfinite(disparity), region)
    assert np.isinf(np.load(tmp_path / "z.npy")[~region]).all()
    assert (sio.decode_image(tmp_path / "view.png")[~region] < 255).all()  # black, or nearly, at the borders


@pytest.mark.parametrize("extra, message", [
    (["--ply-frame", "camera"], "--ply-frame is the frame of --ply's points, which differs from the camera's only "
                                "with --rectify: give --ply\n"),
    (["--calib", "CALIB"], "--rectify calibrates the rectified views"),
    (["--focal", "100", "--baseline", "0.1"], "--rectify calibrates the rectified views"),
    (["--rectify-unit", "inch"], "--rectify-unit must be one of m, cm, mm"),
])
def test_rectify_option_conflicts_are_usage_errors(tmp_path, model, extra, message):
    write_rig(tmp_path / "rig.yml", make_rig())
    (tmp_path / "calib.txt").write_text("cam0=[100 0 72; 0 100 48; 0 0 1]\nbaseline=100\n")
    extra = [str(tmp_path / "calib.txt") if a == "CALIB" else a for a in extra]
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "rig.yml",
               "--depth", tmp_path / "z.npy", *extra)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
    assert not (tmp_path / "d.pfm").exists()


def test_rectify_unit_alone_and_a_rig_of_another_size_write_nothing(tmp_path, model):
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--rectify-unit", "mm")
    assert r.exit_code == 2 and "--rectify-unit is for --rectify's calibration: give --rectify too" in r.output
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--rectified", tmp_path / "v.png")
    assert r.exit_code == 2 and "--rectified is of the views --rectify makes: give --rectify too" in r.output
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "gone.yml")
    assert r.exit_code == 1 and "cannot read rig calibration" in r.output
    write_rig(tmp_path / "rig.yml", make_rig(width=160, height=120))
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--rectify", tmp_path / "rig.yml")
    assert r.exit_code == 1, r.output
    assert "calibrated for 160x120 images, the left image is 144x96" in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "d.pfm").exists()


def test_the_library_refuses_a_rig_beside_a_calibration_or_a_view_without_a_rig(tmp_path, model):
    from icvp_infer.batch import Outputs, PairOptions, plan, process_pair
    from icvp_infer.errors import InputError, UsageError
    from icvp_infer.geometry import Calibration

    rig = make_rig()
    calibration = Calibration(100.0, None, None, 0.1)
    with pytest.raises(InputError, match="give a rectification or a calibration, not both"):
        PairOptions(rectification=rig, calibration=calibration)
    with pytest.raises(InputError, match="points in the camera's frame need a rig"):
        PairOptions(calibration=calibration, points_frame="camera")
    with pytest.raises(InputError, match="points_frame must be one of rectified, camera, got 'world'"):
        PairOptions(rectification=rig, points_frame="world")
    (job,), _ = plan(LEFT, RIGHT, Outputs(tmp_path / "d.pfm", rectified=tmp_path / "v.png"))
    matcher = StereoMatcher(model, providers=["openvino"])
    with pytest.raises(UsageError, match="a rectified view needs a rig"):
        process_pair(matcher, job, PairOptions())
    with pytest.raises(UsageError, match="has a calibration of its own"):
        process_pair(matcher, replace(job, calibration=calibration), PairOptions(rectification=rig))
    assert not (tmp_path / "d.pfm").exists() and not (tmp_path / "v.png").exists()


def test_a_batch_rectifies_every_pair(tmp_path, model):
    rig = make_rig()
    raw_pair_folders(tmp_path, rig)
    write_rgb(tmp_path / "L" / "c.png", read_rgb(LEFT)[:, :100])  # another size: fails by name
    write_rgb(tmp_path / "R" / "c.png", read_rgb(RIGHT)[:, :100])
    r = invoke(tmp_path / "L", tmp_path / "R", "-o", tmp_path / "out", "--model", model, "--rectify",
               tmp_path / "rig.yml", "--rectified", tmp_path / "views", "--rectified-pair", tmp_path / "checks")
    assert r.exit_code == 1, r.output
    assert "c.png: the rig is calibrated for 144x96 images" in r.output
    assert sorted(p.name for p in (tmp_path / "checks").iterdir()) == ["a.png", "b.png"]
    a, b = sio.read_pfm(tmp_path / "out" / "a.pfm"), sio.read_pfm(tmp_path / "out" / "b.pfm")
    matcher = StereoMatcher(model, providers=["openvino"])
    assert np.array_equal(a, b)
    assert np.array_equal(a, matcher.predict(*rig.rectify(*(sio.decode_image(tmp_path / s / "a.png") for s in "LR"))))
    assert not (tmp_path / "out" / "c.pfm").exists()
    assert sorted(p.name for p in (tmp_path / "views").iterdir()) == ["a.png", "b.png"]


def test_the_row_check_passes_a_rectified_rig_and_tells_a_stale_calibration(tmp_path, model):
    """The row check runs on the views as matched, so after ``--rectify``: a pair rectified with
    its rig's calibration gives no warning; rectified with the calibration of a second camera
    turned 1 degree less than it is (a rig knocked since it was calibrated), it names the offset."""
    from icvp_infer.synthetic import textured_pair

    from .test_views import ROWS_WARNING

    height, width = 288, 432  # the fixture pair's rows are too fine-grained to survive two resamplings
    s = width / WIDTH
    rig = replace(make_rig(width=width, height=height), K1=make_rig().K1 * [[s], [s], [1]],
                  K2=make_rig().K2 * [[s], [s], [1]])
    stale = replace(rig, R=cv2.Rodrigues(np.array([0.0, 0.0, np.radians(1.0)]))[0] @ rig.R)
    write_rig(tmp_path / "rig.yml", rig)
    write_rig(tmp_path / "stale.yml", stale)
    for name, view in zip(("cam0.png", "cam1.png"), rig.unrectify(*textured_pair(np.random.default_rng(0), height,
                                                                                   width, 12, cell=8))):
        write_rgb(tmp_path / name, np.clip(np.round(view), 0, 255).astype(np.uint8))
    common = [tmp_path / "cam0.png", tmp_path / "cam1.png", "--model", model]
    r = invoke(*common, "-o", tmp_path / "d.pfm", "--rectify", tmp_path / "rig.yml")
    assert r.exit_code == 0 and ROWS_WARNING not in r.output, r.output
    r = invoke(*common, "-o", tmp_path / "e.pfm", "--rectify", tmp_path / "stale.yml")
    found = re.search(r"warning: the views' rows look (\d+\.\d) px apart", r.output)
    assert r.exit_code == 0 and found and 1.5 <= float(found[1]) <= 2.5, r.output  # 1 degree at 432 px: 1.9 px
    assert "calibrate the rig anew" in r.output
