"""Camera calibration, depth and coloured point clouds from disparity (torch-free).

Depth ``Z = f * B / (d + doffs)`` in metres for a disparity ``d`` in px of the left image, focal
length ``f`` (px), baseline ``B`` (m) and disparity offset ``doffs`` (px; the difference of the
two principal points, 0 for most rigs). Points are in the left camera's OpenCV frame: x right,
y down, z forward, ``X = (u - cx) Z / f``, ``Y = (v - cy) Z / f``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import InputError, UsageError
from .io import atomic_write, write_npy, write_pfm, write_uint16_png


class CalibrationError(InputError):
    """A calibration that cannot be read or does not fit the images."""


#: KITTI's stereo pairs by camera number (left, right): colour and grey.
KITTI_STEREO_CAMERAS = {"colour": (2, 3), "grey": (0, 1)}
#: Each pair's rectified projection matrices (left, right) in the names of the object / odometry
#: sets' files and of the raw set's calib_cam_to_cam.txt (and KITTI-360's perspective.txt), and
#: its size entry.
KITTI_PAIRS = {kind: (((f"P{a}", f"P{b}"), (f"P_rect_{a:02d}", f"P_rect_{b:02d}")), f"S_rect_{a:02d}")
               for kind, (a, b) in KITTI_STEREO_CAMERAS.items()}


@dataclass(frozen=True)
class Calibration:
    """Rectified stereo calibration of the left camera: focal length, principal point and
    disparity offset in px, baseline in metres. ``cx``/``cy`` None: the image centre (see
    ``for_image``). ``width``/``height``: the image size it describes, None where unknown.
    ``grey_cameras``: the calibration of the grey pair of the same KITTI file, which
    ``for_image`` takes for one-channel images."""

    focal: float
    cx: float | None
    cy: float | None
    baseline: float
    doffs: float = 0.0
    width: int | None = None
    height: int | None = None
    grey_cameras: Calibration | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for name in ("focal", "cx", "cy", "baseline", "doffs"):
            value = getattr(self, name)
            if value is not None and not np.isfinite(value):
                raise CalibrationError(f"calibration {name} is not a finite number")
        if self.focal <= 0:
            raise CalibrationError(f"calibration focal length must be positive, got {self.focal}")
        if self.baseline <= 0:
            raise CalibrationError(f"calibration baseline must be positive, got {self.baseline} m")


    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> Calibration:
        """A Middlebury ``calib.txt`` or a KITTI calibration (``P2:``/``P3:`` of the object and
        odometry sets, ``P_rect_02``/``P_rect_03`` of ``calib_cam_to_cam.txt``; the grey pair
        ``P0``/``P1``, ``P_rect_00``/``P_rect_01`` for grey images, or alone as in KITTI-360's
        ``perspective.txt``)."""
        path = Path(path)
        try:
            entries = calibration_entries(path.read_text())
        except UnicodeDecodeError:
            raise CalibrationError(f"cannot read calibration {path}: not a text file (a Middlebury calib.txt or a "
                                   "KITTI calibration)") from None
        except OSError as exc:
            raise CalibrationError(f"cannot read calibration {path}: {exc.strerror or exc}") from None
        return cls.from_entries(entries, path)

    @classmethod
    def from_entries(cls, entries: dict[str, str], path: str | os.PathLike[str] = "calibration") -> Calibration:
        """The calibration in a file's ``calibration_entries`` (``path`` names it in errors)."""
        try:
            if entries.get("cam0"):  # "cam0:" alone opens a Kalibr camera, not Middlebury's matrix
                return cls._middlebury(entries)
            pairs = {kind: cls._kitti(entries, names, size) for kind, (options, size) in KITTI_PAIRS.items()
                     for names in options if all(name in entries for name in names)}
            if pairs:
                return replace(pairs["colour"], grey_cameras=pairs.get("grey")) if "colour" in pairs else pairs["grey"]
        except CalibrationError as exc:
            raise CalibrationError(f"{path}: {exc}") from None
        raise CalibrationError(f"{path} is neither a Middlebury calib.txt (cam0=, baseline=) nor a KITTI "
                               "calibration (P2:/P3:, P_rect_02:/P_rect_03: or the grey pair's P0:/P1:, "
                               "P_rect_00:/P_rect_01:); an unrectified rig's (OpenCV, ROS, Kalibr) goes to --rectify")

    @classmethod
    def _middlebury(cls, entries: dict[str, str]) -> Calibration:
        missing = [k for k in ("cam0", "baseline") if k not in entries]
        if missing:
            raise CalibrationError(f"Middlebury calibration lacks {', '.join(missing)}")
        k = parse_numbers(entries["cam0"], 9, "cam0")
        size = {d: int(parse_numbers(entries[d], 1, d)[0]) for d in ("width", "height") if d in entries}
        return cls(k[0], k[2], k[5], parse_numbers(entries["baseline"], 1, "baseline")[0] / 1000.0,
                   parse_numbers(entries["doffs"], 1, "doffs")[0] if "doffs" in entries else 0.0,
                   size.get("width"), size.get("height"))

    @classmethod
    def _kitti(cls, entries: dict[str, str], names: tuple[str, str], size_name: str) -> Calibration:
        """The pair of projection matrices ``names`` (left, right), and its size entry."""
        left, right = names
        p_left = parse_numbers(entries[left], 12, left).reshape(3, 4)
        p_right = parse_numbers(entries[right], 12, right).reshape(3, 4)
        focal = p_left[0, 0]
        if focal <= 0:
            raise CalibrationError(f"{left} has focal length {focal}")
        size = parse_numbers(entries[size_name], 2, size_name).astype(int) if size_name in entries else None
        # P = K [I | t] with t_x = -B_x * f: each camera sits at t_x / f from camera 0.
        return cls(focal, p_left[0, 2], p_left[1, 2], (p_left[0, 3] - p_right[0, 3]) / focal,
                   p_right[0, 2] - p_left[0, 2], int(size[0]) if size is not None else None,
                   int(size[1]) if size is not None else None)

    def resized(self, width: int, height: int) -> Calibration:
        """The same cameras for images resized to (width, height): f, cx, cy and doffs scale
        with the image (pixel-centre convention ignored, as in the Middlebury downsampled sets)."""
        if self.width is None or self.height is None or self.cx is None or self.cy is None:
            raise CalibrationError("the calibration does not say its image size, so it cannot be resized")
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 0.01 * sx:
            raise CalibrationError(f"resizing {self.width}x{self.height} to {width}x{height} changes the aspect ratio")
        grey = self.grey_cameras
        return replace(self, focal=self.focal * sx, cx=self.cx * sx, cy=self.cy * sy, doffs=self.doffs * sx,
                       width=width, height=height,
                       grey_cameras=grey.resized(width, height) if grey and grey.width is not None else None)

    def for_image(self, width: int, height: int, grey: bool = False) -> Calibration:
        """This calibration for (width, height) images (``grey``: one-channel ones, which take
        ``grey_cameras`` where the file has them): CalibrationError if it says it is for another
        size; a missing principal point becomes the image centre."""
        if grey and self.grey_cameras is not None:
            return self.grey_cameras.for_image(width, height)
        if self.width is not None and self.height is not None and (self.width, self.height) != (width, height):
            raise CalibrationError(f"calibration is for {self.width}x{self.height} images, the pair is "
                                   f"{width}x{height}")
        return replace(self, cx=(width - 1) / 2 if self.cx is None else self.cx,
                       cy=(height - 1) / 2 if self.cy is None else self.cy, width=width, height=height)

    def depth(self, disparity: np.ndarray, max_depth: float | None = None) -> np.ndarray:
        """(H, W) disparity px -> (H, W) float32 depth in metres; ``inf`` where the disparity is
        invalid (inf), ``d + doffs <= 0`` or the depth exceeds ``max_depth``."""
        d = np.asarray(disparity, dtype=np.float64) + self.doffs
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(np.isfinite(d) & (d > 0), self.focal * self.baseline / d, np.inf)
        if max_depth is not None:
            z[z > max_depth] = np.inf
        return z.astype(np.float32)

    def points(self, disparity: np.ndarray, image: np.ndarray,
               max_depth: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Valid pixels as points: (N, 3) float32 x, y, z in metres and (N, 3) uint8 R, G, B of
        ``image`` ((H, W, 3) RGB 0..255, the left image), in row-major pixel order."""
        if self.cx is None or self.cy is None:
            raise CalibrationError("points need the principal point: use for_image(width, height) first")
        z = self.depth(disparity, max_depth)
        if image.shape[:2] != z.shape:
            raise CalibrationError(f"image {image.shape[1]}x{image.shape[0]} and disparity {z.shape[1]}x{z.shape[0]} "
                                   "differ in size")
        v, u = np.nonzero(np.isfinite(z))
        zs = z[v, u].astype(np.float64)
        xyz = np.stack([(u - self.cx) * zs / self.focal, (v - self.cy) * zs / self.focal, zs], axis=1)
        colours = np.clip(np.asarray(image)[v, u, :3], 0, 255).astype(np.uint8)
        return xyz.astype(np.float32), colours


def calibration_entries(text: str) -> dict[str, str]:
    """``key=value`` (Middlebury, ETH3D) or ``key: value`` (KITTI) lines -> {key: value}."""
    entries = {}
    for line in text.splitlines():
        key, sep, value = line.partition("=") if "=" in line.split(":")[0] else line.partition(":")
        if sep and key.strip():
            entries[key.strip()] = value.strip()
    return entries


def calibration_from_options(path: str | os.PathLike[str] | None = None, *, focal: float | None = None,
                             baseline: float | None = None, doffs: float | None = None, cx: float | None = None,
                             cy: float | None = None) -> Calibration | None:
    """A calibration file, or plain values (focal px, baseline m, optional doffs, cx, cy px);
    None when neither is given. CalibrationError for a bad file, UsageError for a bad mix or a
    bad plain value."""
    plain = {"--focal": focal, "--baseline": baseline, "--doffs": doffs, "--cx": cx, "--cy": cy}
    given = [k for k, v in plain.items() if v is not None]
    if path is not None:
        if given:
            raise UsageError(f"give --calib or plain values ({', '.join(given)}), not both")
        return Calibration.from_file(path)
    if not given:
        return None
    if focal is None or baseline is None:
        raise UsageError("plain calibration values need --focal and --baseline")
    try:
        return Calibration(focal, cx, cy, baseline, doffs or 0.0)
    except CalibrationError as exc:  # the values came from options: a bad option, not a bad file
        raise UsageError(str(exc)) from None


def parse_numbers(text: str, count: int, key: str) -> np.ndarray:
    """``count`` float64 numbers of a calibration entry's text (separated by spaces, commas,
    semicolons or brackets); CalibrationError naming ``key`` otherwise."""
    values = [v for v in re.split(r"[\s,;\[\]]+", text) if v]
    try:
        numbers = np.array([float(v) for v in values], dtype=np.float64)
    except ValueError:
        raise CalibrationError(f"{key} is not a list of numbers: {text[:60]!r}") from None
    if numbers.size != count:
        raise CalibrationError(f"{key} needs {count} numbers, has {numbers.size}")
    return numbers


#: One PLY vertex as written by ``write_ply``.
PLY_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def write_ply(path: str | os.PathLike[str], points: np.ndarray, colours: np.ndarray) -> None:
    """Binary little-endian PLY, atomically: one vertex per point, float x, y, z (m) and uchar
    red, green, blue."""
    points, colours = np.asarray(points, np.float32), np.asarray(colours, np.uint8)
    if points.ndim != 2 or points.shape[1] != 3 or colours.shape != points.shape:
        raise InputError(f"points and colours must both be (N, 3), got {points.shape} and {colours.shape}")
    data = np.empty(len(points), PLY_VERTEX)
    for i, axis in enumerate("xyz"):
        data[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        data[channel] = colours[:, i]
    header = ("ply\nformat binary_little_endian 1.0\ncomment icvp-infer point cloud, left camera frame, metres\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(data.tobytes())

    atomic_write(path, write)


def read_ply(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """A PLY written by ``write_ply`` -> (N, 3) float32 points, (N, 3) uint8 RGB colours."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\nformat binary_little_endian 1.0\n") or end < 0:
        raise InputError(f"not a binary little-endian PLY: {path}")
    data = np.frombuffer(raw[end + len(b"end_header\n"):], dtype=PLY_VERTEX)
    return (np.stack([data["x"], data["y"], data["z"]], 1),
            np.stack([data["red"], data["green"], data["blue"]], 1))


DEPTH_FORMATS = (".pfm", ".npy", ".png")
#: The frames a point cloud can be in (``batch.PairOptions.points_frame``): the rectified left
#: view's, or with a rig, the first camera's own.
POINTS_FRAMES = ("rectified", "camera")


def write_depth(path: str | os.PathLike[str], depth: np.ndarray) -> None:
    """Depth in metres as PFM or NPY (``inf`` = invalid), or as a uint16 PNG in millimetres
    (0 = invalid, at most 65.535 m), the convention of RGB-D datasets."""
    suffix = Path(path).suffix.lower()
    depth = np.asarray(depth, np.float32)
    if suffix == ".pfm":
        write_pfm(path, depth)
    elif suffix == ".npy":
        write_npy(path, depth)
    elif suffix == ".png":
        write_uint16_png(path, depth, 1000.0)
    else:
        raise InputError(f"unknown depth format {suffix or '(none)'!r} for {path}; use .pfm, .npy or .png")
