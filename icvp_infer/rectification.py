"""Stereo rectification of an unrectified camera pair from its calibration (torch-free).

The network matches along image rows, so its input must be rectified. A rig calibrated with
OpenCV (``cv2.stereoCalibrate``: both cameras' intrinsics and distortion, and the pose of the
second camera relative to the first) is rectified here with ``cv2.stereoRectify`` (zero disparity
at infinity, ``alpha`` 0: only valid pixels, no black borders), and each pair is resampled to
the rectified views of the same size. Fisheye lenses (OpenCV's ``cv2.fisheye`` model, which ROS
and Kalibr call equidistant) are rectified with ``cv2.fisheye.stereoRectify`` (``balance`` 0, the
same choice). A pair of ROS ``camera_info`` files (each camera's own rectification), a Kalibr
camchain (cam0, cam1) or a KITTI raw ``calib_cam_to_cam.txt`` (colour cameras 02, 03) describes
a rig as well. The disparity, confidence, depth and points that follow are those of the
**rectified left view**; ``StereoRig.calibration`` is its ``Calibration``. A vertical rig's
views are turned by 90 degrees (``StereoRig.turn``) so that the second camera is on the right,
as the network matches.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .geometry import KITTI_STEREO_CAMERAS, Calibration, CalibrationError, calibration_entries, parse_numbers
from .io import is_grey, rgb_layout

#: Accepted names of each entry: cv2.stereoCalibrate's outputs, its argument names, and the
#: names OpenCV's stereo_calib sample writes (M1, M2).
KEYS = {
    "K1": ("K1", "M1", "cameraMatrix1"),
    "D1": ("D1", "distCoeffs1"),
    "K2": ("K2", "M2", "cameraMatrix2"),
    "D2": ("D2", "distCoeffs2"),
    "R": ("R",),
    "T": ("T",),
}
#: ``distortion_model`` names of the fisheye lens model (Kannala-Brandt, OpenCV's cv2.fisheye:
#: coefficients k1, k2, k3, k4) and of OpenCV's pinhole model (k1, k2, p1, p2[, k3...]): "fisheye"
#: in an OpenCV file, "equidistant" in ROS camera_info and Kalibr files.
FISHEYE_MODELS = ("fisheye", "equidistant")
PINHOLE_MODELS = ("plumb_bob", "rational_polynomial", "radtan", "none", "pinhole")
#: Metres per unit of ``T``.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: A baseline this long in metres is taken as a file in another unit.
MAX_BASELINE_M = 10.0
#: The cameras of a Kalibr camchain taken as the pair (left, right) unless chosen: cam0, cam1.
KALIBR_CAMERAS = (0, 1)
#: The cameras of a KITTI raw calib_cam_to_cam.txt taken as the pair unless chosen: the colour
#: stereo pair 02, 03 (``geometry.KITTI_STEREO_CAMERAS``; 00, 01 are grey).
KITTI_CAMERAS = KITTI_STEREO_CAMERAS["colour"]


@dataclass(frozen=True, eq=False)
class StereoRig:
    """Two calibrated cameras: intrinsics ``K1``/``K2`` (3x3, px), distortion ``D1``/``D2``
    (OpenCV's k1, k2, p1, p2[, k3...]; with ``fisheye``, cv2.fisheye's k1, k2, k3, k4), the second
    camera's rotation ``R`` (3x3) and translation ``T`` (3, metres) from the first camera's frame,
    and the image size (width, height) px. ``alpha`` (0..1, fisheye: ``balance``): 0 keeps only
    pixels both cameras saw fully (no black borders, some field of view cropped), 1 keeps every
    pixel of the cameras (black borders, outside ``valid_region``)."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    width: int
    height: int
    fisheye: bool = False
    alpha: float = 0.0
    source: str = ""  # where the rig came from, for messages: its files and, of several cameras, which
    colour: bool = False  # its file names colour cameras (KITTI 02, 03): grey images are refused
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name, shape in (("K1", (3, 3)), ("K2", (3, 3)), ("R", (3, 3)), ("T", (3,))):
            value = getattr(self, name)
            if value.shape != shape:
                raise CalibrationError(f"rig {name} must be {'x'.join(map(str, shape))}, got shape "
                                       f"{'x'.join(map(str, value.shape))}")
            if not np.all(np.isfinite(value)):
                raise CalibrationError(f"rig {name} has values that are not finite numbers")
        for name in ("D1", "D2"):
            size = getattr(self, name).size
            if self.fisheye and size not in (0, 4):
                raise CalibrationError(f"rig {name} of a fisheye lens must have 4 coefficients (k1..k4), got {size}")
            if size not in (0, 4, 5, 8, 12, 14):
                raise CalibrationError(f"rig {name} must have 4, 5, 8, 12 or 14 coefficients, got {size}")
        if not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-3):
            raise CalibrationError("rig R is not a rotation matrix")
        if not 0.0 <= self.alpha <= 1.0:  # NaN too
            raise CalibrationError(f"rig alpha must be from 0 to 1, got {self.alpha}")
        if self.width < 1 or self.height < 1:
            raise CalibrationError(f"rig image size must be positive, got {self.width}x{self.height}")
        baseline = float(np.linalg.norm(self.T))
        if baseline == 0:
            raise CalibrationError("rig T is 0: the two cameras are at one place")
        if baseline > MAX_BASELINE_M:
            raise CalibrationError(f"rig baseline |T| is {baseline:g}: give T in metres (for a file in mm, "
                                   "unit='mm' / --rectify-unit mm)")
        self._rectified()  # a rig the network cannot match fails here, before any image

    @classmethod
    def from_files(cls, *paths: str | os.PathLike[str], unit: str = "m", cameras: tuple[int, int] | None = None,
                   alpha: float = 0.0) -> StereoRig:
        """A rig from OpenCV FileStorage files (YAML, XML or JSON), their entries merged: ``K1``
        (or ``M1``, ``cameraMatrix1``), ``D1``, ``K2``, ``D2``, ``R``, ``T`` (in ``unit``: m, cm
        or mm), and the size as ``image_width``/``image_height`` or ``image_size``/``imageSize``
        ([width, height]). OpenCV's stereo_calib sample writes intrinsics.yml and extrinsics.yml:
        give both. Or two ROS ``camera_info`` files, the left camera's then the right's
        (``camera_matrix``, ``distortion_coefficients``, ``rectification_matrix``,
        ``projection_matrix``; metres). Or a Kalibr camchain YAML (``cam0`` left, ``cam1`` right:
        pinhole ``intrinsics``, ``radtan``, ``equidistant`` or ``none`` distortion, ``resolution``, cam1's
        ``T_cn_cnm1``), or a KITTI raw ``calib_cam_to_cam.txt`` (cameras 02 left and 03 right:
        ``S_0i``, ``K_0i``, ``D_0i``, and ``R_0i``/``T_0i`` from camera 00). ``cameras`` (left,
        right) picks another pair of a Kalibr or KITTI file's cameras by number: (1, 2) for cam1
        and cam2, (0, 1) for KITTI's grey pair; of an OpenCV file, (2, 1) takes camera 2 as the left
        (a rig whose second camera is left of the first). A fisheye rig says so: ``distortion_model:
        fisheye`` in an OpenCV file, ``equidistant`` in ROS and Kalibr. ROS, Kalibr and KITTI files
        are in metres, and another ``unit`` is refused for them. ``alpha``: see the class."""
        if unit not in UNITS:
            raise CalibrationError(f"rig unit must be one of {', '.join(UNITS)}, got {unit!r}")
        if cameras is not None and (len(cameras) != 2 or cameras[0] == cameras[1]
                                    or not all(isinstance(c, int) and 0 <= c < 100 for c in cameras)):
            raise CalibrationError(f"rig cameras must be two different camera numbers (left, right), got {cameras!r}")
        if not paths:
            raise CalibrationError("a rig needs at least one calibration file")
        files = [_read_rig_file(Path(path), cameras) for path in paths]
        names = ", ".join(str(p) for p in paths)
        merged = {key: value for entries in files for key, value in entries.items()}
        ros = any("projection_matrix" in entries for entries in files)
        try:
            metric = "ROS camera_info" if ros else merged.get("_format")  # formats in metres by definition
            if unit != "m" and metric:
                raise CalibrationError(f"{metric} gives T in metres: the unit (--rectify-unit) is for OpenCV files, "
                                       "whose T is in the calibration target's unit")
            if ros:
                if len(files) != 2 or not all("projection_matrix" in entries for entries in files):
                    raise CalibrationError("ROS camera_info calibrations come as two files, the left camera's then "
                                           "the right's")
                if cameras is not None:
                    raise CalibrationError("ROS camera_info files are chosen by their order, the left camera's "
                                           "first: give no cameras")
                return cls._from_camera_info(*files, alpha=alpha, source=names)
            found = {key: _entry(merged, aliases, optional=key in ("D1", "D2")) for key, aliases in KEYS.items()}
            k1, d1, k2, d2 = _square(found["K1"], "K1"), found["D1"], _square(found["K2"], "K2"), found["D2"]
            r, t, source = _square(found["R"], "R"), found["T"] * UNITS[unit], names
            if "_cameras" in merged:
                source = f"{names} ({merged['_cameras']})"
            elif cameras == (2, 1):  # camera 2 as the left: X1 = R^T X2 - R^T T
                k1, d1, k2, d2, r, t, source = k2, d2, k1, d1, r.T, -r.T @ t, f"{names} (camera 2 as the left)"
            return cls(k1, d1, k2, d2, r, t, *_image_size(merged),
                       fisheye=_is_fisheye(merged.get("distortion_model", "none"), "distortion_model"), alpha=alpha,
                       source=source, colour="_colour" in merged)
        except CalibrationError as exc:
            raise CalibrationError(f"{names}: {exc}") from None

    @classmethod
    def _from_camera_info(cls, left: dict, right: dict, alpha: float, source: str) -> StereoRig:
        """ROS gives each camera's rectification (R_i, P_i) rather than the pose between them:
        rectified camera 2 sits at (Tx / fx, 0, 0) from rectified camera 1 (P2[0, 3] = Tx), so
        X2 = R2^T (R1 X1 + t), R = R2^T R1, T = R2^T t."""
        cams, models = [], []
        for entries in (left, right):
            models.append(_is_fisheye(entries.get("distortion_model", "plumb_bob"), "distortion_model"))
            p = _entry(entries, ("projection_matrix",))
            if p.size != 12:
                raise CalibrationError(f"projection_matrix must be 3x4, got {p.size} numbers")
            cams.append((_square(_entry(entries, ("camera_matrix",)), "camera_matrix"),
                         _entry(entries, ("distortion_coefficients",), optional=True),
                         _square(_entry(entries, ("rectification_matrix",)), "rectification_matrix"),
                         p.reshape(3, 4), _image_size(entries)))
        (k1, d1, r1, p1, size1), (k2, d2, r2, p2, size2) = cams
        if p2[0, 3] == 0 and p1[0, 3] != 0:
            raise CalibrationError("the first camera_info is the right camera's (its projection_matrix holds the "
                                   "baseline): give the left camera's first")
        if size1 != size2:
            raise CalibrationError(f"the cameras' images differ in size: {size1[0]}x{size1[1]} and "
                                   f"{size2[0]}x{size2[1]}")
        if models[0] != models[1]:
            raise CalibrationError("one camera_info is of a fisheye lens (equidistant) and the other is not")
        t = np.array([p2[0, 3] / p2[0, 0], 0.0, 0.0])
        return cls(k1, d1, k2, d2, r2.T @ r1, r2.T @ t, *size1, fisheye=models[0], alpha=alpha,
                   source=source)

    def __getstate__(self) -> dict:  # the remap tables are rebuilt where the rig is used (a Ray worker)
        state = dict(self.__dict__)
        state["_cache"] = {k: v for k, v in self._cache.items() if k not in ("left", "right", "valid")}
        return state

    def _rectified(self) -> dict:
        """cv2.stereoRectify's rotations R1, R2 and projections P1, P2, turned for a vertical
        rig (``turn``), the rectified views' size and the left view's ``calibration``;
        CalibrationError for a rig this network cannot match."""
        if "P1" not in self._cache:
            import cv2

            size, t = (self.width, self.height), self.T.reshape(3, 1)
            if self.fisheye:
                r1, r2, p1, p2 = self._fisheye_rectified()
            else:
                r1, r2, p1, p2, _, _, _ = cv2.stereoRectify(self.K1, self._distortion(1), self.K2, self._distortion(2),
                                                             size, self.R, t, flags=cv2.CALIB_ZERO_DISPARITY,
                                                             alpha=self.alpha)
                if abs(p2[1, 3]) > abs(p2[0, 3]):  # one camera above the other: turn the views
                    r1, r2, p1, p2 = _turned(r1, r2, p1, p2, 90 if p2[1, 3] < 0 else -90, size)
            turn = int(round(np.degrees(np.arctan2(r1[0, 1], r1[0, 0])) / 90)) * 90  # of the camera about its axis
            view = (self.height, self.width) if turn else size
            if p2[0, 3] >= 0:
                raise CalibrationError("the rig's second camera is left of the first: swap LEFT and RIGHT and the "
                                       "cameras (--rectify-cameras 2,1 for an OpenCV file; for a Kalibr or KITTI "
                                       "file, its two numbers reversed)")
            calibration = Calibration(float(p1[0, 0]), float(p1[0, 2]), float(p1[1, 2]), float(-p2[0, 3] / p2[0, 0]),
                                      float(p2[0, 2] - p1[0, 2]), *view)
            self._cache.update(R1=r1, R2=r2, P1=p1, P2=p2, calibration=calibration, turn=turn)
        return self._cache

    def _fisheye_rectified(self) -> tuple[np.ndarray, ...]:
        """cv2.fisheye.stereoRectify's R1, R2, P1, P2. It always lays the baseline along the rows,
        turning a vertical rig's views by about 90 degrees either way within the cameras' image
        size. So a vertical rig is given to it as two cameras turned by ``turn`` about their
        optical axes, whose images are the cameras' turned: the same lenses (the fisheye model
        is symmetric about the axis) with K' = A K Rz^T (``_turned``), R' = Rz R Rz^T, T' = Rz T.
        The rotations it returns are from the turned cameras' frames, so R_i = R_i' Rz."""
        import cv2

        size, centre = (self.width, self.height), -self.R.T @ self.T  # the second camera's, in the first's frame
        k1, k2, r, t, rz = self.K1, self.K2, self.R, self.T, np.eye(3)
        if abs(centre[1]) > abs(centre[0]):  # one camera above the other
            if abs(self.K1[0, 1]) > 1e-9 or abs(self.K2[0, 1]) > 1e-9:
                raise CalibrationError("a fisheye rig with skewed cameras (K[0, 1] not 0) one above the other is not "
                                       "rectified here")
            rz, a = _turn_matrices(90 if centre[1] > 0 else -90, size)
            k1, k2, r, t = a @ k1 @ rz.T, a @ k2 @ rz.T, rz @ r @ rz.T, rz @ t
            size = (self.height, self.width)
        r1, r2, p1, p2, _ = cv2.fisheye.stereoRectify(k1, self._distortion(1), k2, self._distortion(2), size, r,
                                                      t.reshape(3, 1), cv2.fisheye.CALIB_ZERO_DISPARITY,
                                                      newImageSize=size, balance=self.alpha)
        return r1 @ rz, r2 @ rz, p1, p2

    @property
    def turn(self) -> int:
        """Degrees counter-clockwise by which the rectified views are turned from the cameras'
        upright: 0, or for a vertical rig 90 (the second camera below the first) or -90 (above),
        so that the second camera is on the right, as the network matches. A turned view is as
        wide as the cameras' images are tall and as tall as they are wide; its pixels, disparity
        (along its rows), depth and points are those of a rectified camera turned by that angle
        about its optical axis (``rectified_rotation`` includes the turn)."""
        return self._rectified()["turn"]

    def _distortion(self, camera: int) -> np.ndarray | None:
        d = self.D1 if camera == 1 else self.D2
        if self.fisheye:
            return d if d.size else np.zeros(4)  # cv2.fisheye needs its 4 coefficients
        return d if d.size else None  # OpenCV's "no distortion"

    def _tables(self) -> dict:
        """The remap tables (fixed point) of each camera, made on first use. Both are stored in
        one step: a pair rectified on another thread meanwhile (a Ray worker runs two) finds
        neither or both."""
        if "right" not in self._cache:
            import cv2

            geometry = self._rectified()
            size = (geometry["calibration"].width, geometry["calibration"].height)  # the rectified views'
            tables = cv2.fisheye.initUndistortRectifyMap if self.fisheye else cv2.initUndistortRectifyMap
            made = {side: tables(k, self._distortion(camera), geometry[f"R{camera}"], geometry[f"P{camera}"], size,
                                 cv2.CV_16SC2)
                    for side, camera, k in (("left", 1, self.K1), ("right", 2, self.K2))}
            self._cache.update(made)
        return self._cache

    @property
    def calibration(self) -> Calibration:
        """The rectified left view's calibration: focal length and principal point px, baseline m."""
        return self._rectified()["calibration"]

    @property
    def rectified_rotation(self) -> np.ndarray:
        """R1 (3x3): the rotation from the first camera's frame to the rectified left view's,
        X_rect = R1 X_cam. The points of ``calibration`` are in the rectified frame (as ROS's
        stereo pipeline gives them); ``points @ rig.rectified_rotation`` puts (N, 3) points in the
        first camera's own frame, the one its other extrinsics (IMU, LiDAR) refer to."""
        return self._rectified()["R1"].copy()

    @property
    def valid_region(self) -> np.ndarray:
        """(H, W) bool: the rectified left view's pixels that come from inside the left camera's
        image (all but a few corner pixels with ``alpha`` 0; the black borders are False)."""
        if "valid" not in self._cache:
            import cv2

            inside = np.full((self.height, self.width), 255, np.uint8)  # the left camera's image
            self._cache["valid"] = cv2.remap(inside, *self._tables()["left"], interpolation=cv2.INTER_LINEAR,
                                             borderMode=cv2.BORDER_CONSTANT) == 255
        return self._cache["valid"]

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W[, C]) images of the two cameras, any dtype OpenCV remaps -> the rectified views,
        same dtype (bilinear), same size (a vertical rig's: (W, H[, C]), turned, see ``turn``).
        CalibrationError if the images are not the rig's size."""
        import cv2

        for name, img in (("left", left), ("right", right)):
            if img.shape[:2] != (self.height, self.width):
                raise CalibrationError(f"the rig is calibrated for {self.width}x{self.height} images, the {name} image "
                                       f"is {img.shape[1]}x{img.shape[0]}")
            if self.colour and is_grey(img):
                raise CalibrationError(f"the {name} image is grey, and the rig ({self.source}) is of colour cameras: "
                                       "KITTI's grey images are cameras 00 and 01 (--rectify-cameras 0,1)")
        maps = self._tables()
        return tuple(cv2.remap(img, *maps[side], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                     for img, side in ((left, "left"), (right, "right")))

    def unrectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of ``rectify``, for simulation and tests: rectified views ->
        what the rig's two cameras would have recorded (each camera pixel samples the rectified
        view where undistorting and rotating it lands; black where that is outside), the
        cameras' size, same dtype. ``rectify`` of the result gives the views back, resampled twice."""
        import cv2

        geometry = self._rectified()
        undistort = cv2.fisheye.undistortPoints if self.fisheye else cv2.undistortPoints
        grid = np.stack(np.meshgrid(np.arange(self.width), np.arange(self.height)), -1).reshape(-1, 1, 2)
        out = []
        for img, camera, k in ((left, 1, self.K1), (right, 2, self.K2)):
            where = undistort(grid.astype(np.float64), k, self._distortion(camera), R=geometry[f"R{camera}"],
                              P=geometry[f"P{camera}"]).reshape(self.height, self.width, 2).astype(np.float32)
            out.append(cv2.remap(img, where[..., 0], where[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
        return out[0], out[1]


def _turn_matrices(degrees: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """For views of ``size`` (width, height) turned counter-clockwise by ``degrees`` (90 or
    -90): Rz, the rotation of a camera about its optical axis that turns its image so, and A,
    the turned pixel as A times the upright one (pixel centres at integers)."""
    w, h = size
    sin = 1 if degrees == 90 else -1
    rz = np.array([[0, sin, 0], [-sin, 0, 0], [0, 0, 1.0]])
    a = np.array([[0, sin, 0 if sin > 0 else h - 1], [-sin, 0, w - 1 if sin > 0 else 0], [0, 0, 1.0]])
    return rz, a


def _turned(r1: np.ndarray, r2: np.ndarray, p1: np.ndarray, p2: np.ndarray, degrees: int,
            size: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """Rectification (R1, R2, P1, P2) for views of ``size`` turned by ``degrees``
    (``_turn_matrices``) about each rectified camera's optical axis: P becomes A P diag(Rz^T, 1),
    a pinhole projection K' [I | Rz t] with K' = A K Rz^T, and R becomes Rz R."""
    rz, a = _turn_matrices(degrees, size)
    back = np.eye(4)
    back[:3, :3] = rz.T
    return rz @ r1, rz @ r2, a @ p1 @ back, a @ p2 @ back


def epipolar_check(left: np.ndarray, right: np.ndarray, every: int = 32) -> np.ndarray:
    """Two rectified (H, W[, C]) views -> (H, 2W, 3) the two side by side, same dtype, with a
    green line across both every ``every`` rows: where the calibration is right, every point
    lies on the same row in both views (the classic check of a stereo calibration)."""
    image = np.concatenate([rgb_layout(left), rgb_layout(right)], axis=1)  # grey repeated, alpha dropped
    top = np.iinfo(image.dtype).max if np.issubdtype(image.dtype, np.integer) else 255
    image[::every] = np.array([0, top, 0], image.dtype)
    return image


def _read_rig_file(path: Path, cameras: tuple[int, int] | None) -> dict[str, np.ndarray | str]:
    """{entry name: flat float64 array or string} of one rig file: a KITTI raw or Kalibr file
    as the entries of ``KEYS`` and ``image_size`` for ``cameras`` (None: the format's default
    pair), any other as OpenCV FileStorage (which describes one pair: no ``cameras``)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"cannot read rig calibration {path}: {getattr(exc, 'strerror', None) or exc}") from None
    if not text.strip():
        raise CalibrationError(f"rig calibration {path} is empty")
    try:
        if re.search(r"^K_0\d\s*:", text, re.MULTILINE):
            return _kitti_raw_entries(text, cameras or KITTI_CAMERAS)
        if re.search(r"^cam0\s*:\s*$", text, re.MULTILINE):
            return _kalibr_entries(text, cameras or KALIBR_CAMERAS)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from None
    if cameras not in (None, (1, 2), (2, 1)):
        raise CalibrationError(f"{path} describes one pair of cameras, 1 and 2 (2,1 takes camera 2 as the left): "
                               "other camera numbers are for a Kalibr camchain or a KITTI calib_cam_to_cam.txt")
    return _read_filestorage(path, text)


def _kitti_raw_entries(text: str, cameras: tuple[int, int]) -> dict[str, np.ndarray]:
    """KITTI raw's R_0i, T_0i take camera 00's frame to camera i's: X_i = R_i X_0 + T_i, so from
    the left camera l to the right camera r, R = R_r R_l^T and T = T_r - R T_l."""
    entries = calibration_entries(text)
    cams = []
    for cam in (f"{c:02d}" for c in cameras):
        missing = [f"{key}_{cam}" for key in ("S", "K", "R", "T") if f"{key}_{cam}" not in entries]
        if missing:
            raise CalibrationError(f"KITTI calib_cam_to_cam lacks {', '.join(missing)} (cameras "
                                   f"{cameras[0]:02d} and {cameras[1]:02d} are the pair)")
        number = {key: parse_numbers(entries[f"{key}_{cam}"], count, f"{key}_{cam}")
                  for key, count in (("S", 2), ("K", 9), ("R", 9), ("T", 3))}
        number["D"] = parse_numbers(entries[f"D_{cam}"], 5, f"D_{cam}") if f"D_{cam}" in entries else np.zeros(0)
        number["R"] = _square(number["R"], f"R_{cam}")
        cams.append(number)
    left, right = cams
    if not np.array_equal(left["S"], right["S"]):
        raise CalibrationError(f"the cameras' images differ in size: S_{cameras[0]:02d} {left['S']} and "
                               f"S_{cameras[1]:02d} {right['S']}")
    rotation = right["R"] @ left["R"].T
    entries = {"K1": left["K"], "D1": left["D"], "K2": right["K"], "D2": right["D"], "R": rotation.reshape(-1),
               "T": right["T"] - rotation @ left["T"], "image_size": left["S"],
               "_cameras": f"KITTI cameras {cameras[0]:02d} and {cameras[1]:02d}",
               "_format": "a KITTI calib_cam_to_cam.txt"}
    if set(cameras) <= set(KITTI_CAMERAS):  # both colour
        entries["_colour"] = "yes"
    return entries


def _kalibr_entries(text: str, cameras: tuple[int, int]) -> dict[str, np.ndarray]:
    """Two cameras of a Kalibr camchain. Each camera n after cam0 has ``T_cn_cnm1`` (4x4), which
    takes camera n-1's frame to its own, so camera k's pose from cam0 is the product down the
    chain, and from camera l to camera r it is pose_r pose_l^-1: R and T as cv2.stereoCalibrate
    gives them."""
    import yaml

    try:
        chain = yaml.safe_load(text)
    except yaml.YAMLError:
        raise CalibrationError("cannot be parsed as YAML (it looks like a Kalibr camchain)") from None
    names = [f"cam{n}" for n in range(max(cameras) + 1)]
    for name in names:
        if not isinstance(chain, dict) or not isinstance(chain.get(name), dict):
            raise CalibrationError(f"a Kalibr camchain needs {', '.join(names)} for cameras {cameras[0]} and "
                                   f"{cameras[1]}, has no {name}")
    poses = [np.eye(4)]
    for name in names[1:]:
        poses.append(_yaml_numbers(chain[name], "T_cn_cnm1", 16, name).reshape(4, 4) @ poses[-1])
    cams = []
    for name in (names[cameras[0]], names[cameras[1]]):
        cam = chain[name]
        model, distortion = cam.get("camera_model", "pinhole"), cam.get("distortion_model", "none")
        if model != "pinhole":
            raise CalibrationError(f"{name} camera_model is {model}: only pinhole cameras are rectified")
        if distortion not in ("radtan", "equidistant", "none"):
            raise CalibrationError(f"{name} distortion_model is {distortion}: radtan, equidistant (fisheye) and none "
                                   "are rectified")
        fu, fv, pu, pv = _yaml_numbers(cam, "intrinsics", 4, name)
        coefficients = _yaml_numbers(cam, "distortion_coeffs", 4, name) if distortion != "none" else np.zeros(0)
        cams.append((np.array([fu, 0, pu, 0, fv, pv, 0, 0, 1.0]), coefficients,
                     _yaml_numbers(cam, "resolution", 2, name), distortion == "equidistant"))
    (k1, d1, size1, fisheye1), (k2, d2, size2, fisheye2) = cams
    if not np.array_equal(size1, size2):
        raise CalibrationError(f"the cameras' images differ in size: {size1.astype(int).tolist()} and "
                               f"{size2.astype(int).tolist()}")
    if fisheye1 != fisheye2:
        raise CalibrationError("one camera is a fisheye lens (equidistant) and the other is not")
    pose = poses[cameras[1]] @ np.linalg.inv(poses[cameras[0]])
    return {"K1": k1, "D1": d1, "K2": k2, "D2": d2, "R": pose[:3, :3].reshape(-1), "T": pose[:3, 3].copy(),
            "image_size": size1, "distortion_model": "fisheye" if fisheye1 else "none",
            "_cameras": f"Kalibr cam{cameras[0]} and cam{cameras[1]}", "_format": "a Kalibr camchain"}


def _is_fisheye(model: object, name: str) -> bool:
    """Whether a ``distortion_model`` entry names the fisheye model; CalibrationError for a model
    that is neither it nor OpenCV's pinhole model."""
    if model in FISHEYE_MODELS:
        return True
    if model in PINHOLE_MODELS:
        return False
    raise CalibrationError(f"{name} {model} is not a lens model rectified here (pinhole: "
                           f"{', '.join(PINHOLE_MODELS)}; fisheye: {', '.join(FISHEYE_MODELS)})")


def _yaml_numbers(mapping: dict, key: str, count: int, camera: str) -> np.ndarray:
    """``count`` float64 numbers of ``mapping[key]`` (a list, or a list of lists), flat."""
    if key not in mapping:
        raise CalibrationError(f"{camera} has no {key}")
    try:
        numbers = np.asarray(mapping[key], dtype=np.float64).reshape(-1)  # None becomes NaN
        if not np.all(np.isfinite(numbers)):
            raise ValueError
    except (TypeError, ValueError):
        raise CalibrationError(f"{camera} {key} must be finite numbers, got {mapping[key]!r}") from None
    if numbers.size != count:
        raise CalibrationError(f"{camera} {key} needs {count} numbers, has {numbers.size}")
    return numbers


def _read_filestorage(path: Path, text: str) -> dict[str, np.ndarray | str]:
    """{top-level name: array or string} of an OpenCV FileStorage file's ``text``: numbers,
    lists, nested lists, ``!!opencv-matrix`` entries and ``{rows, cols, data}`` maps (ROS) as
    flat arrays."""
    import cv2

    try:
        storage = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)  # must outlive its nodes
        root = storage.root()
        entries = {key: _node_value(root.getNode(key)) for key in root.keys()}
    except (cv2.error, SystemError):
        try:
            Calibration.from_entries(calibration_entries(text))
        except CalibrationError:
            raise CalibrationError(f"rig calibration {path} is not an OpenCV YAML, XML or JSON file") from None
        raise CalibrationError(f"{path} is the calibration of rectified images (Middlebury or KITTI): give it as "
                               "--calib, without --rectify") from None
    return {key: value for key, value in entries.items() if value is not None}


def _node_value(node) -> np.ndarray | str | None:
    if node.isString():
        return node.string()
    if node.isReal() or node.isInt():
        return np.array([node.real()])
    if node.isSeq():
        parts = [_node_value(node.at(i)) for i in range(node.size())]
        if any(not isinstance(p, np.ndarray) for p in parts):
            return None
        return np.concatenate(parts) if parts else np.zeros(0)
    if node.isMap() and "data" in node.keys():  # {rows, cols, data} (ROS camera_info) or !!opencv-matrix
        return np.asarray(node.mat(), dtype=np.float64).reshape(-1) if "dt" in node.keys() \
            else _node_value(node.getNode("data"))
    return None


def _entry(entries: dict, aliases: tuple[str, ...], optional: bool = False) -> np.ndarray:
    """The flat float64 numbers of the first of ``aliases`` in ``entries``; ``optional``: none
    (no distortion) where absent."""
    name = next((a for a in aliases if a in entries), None)
    if name is None:
        if optional:
            return np.zeros(0)
        raise CalibrationError(f"the rig calibration has no {' or '.join(aliases)}")
    if not isinstance(entries[name], np.ndarray):
        raise CalibrationError(f"rig {name} must be numbers, got {entries[name]!r}")
    return entries[name].astype(np.float64).reshape(-1)


def _square(values: np.ndarray, name: str) -> np.ndarray:
    if values.size != 9:
        raise CalibrationError(f"rig {name} must be 3x3 finite numbers, got {values.size} numbers")
    return values.reshape(3, 3)


def _image_size(entries: dict) -> tuple[int, int]:
    for key in ("image_size", "imageSize", "size"):
        if isinstance(entries.get(key), np.ndarray) and entries[key].size == 2:
            return int(entries[key][0]), int(entries[key][1])
    if isinstance(entries.get("image_width"), np.ndarray) and isinstance(entries.get("image_height"), np.ndarray):
        return int(entries["image_width"][0]), int(entries["image_height"][0])
    raise CalibrationError("no image size (image_width and image_height, or image_size [width, height]) in the rig "
                           "calibration")
