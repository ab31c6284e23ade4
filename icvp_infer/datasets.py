"""Readers for stereo datasets: each yields ``Sample`` records, whose ground truth is read when
the pair is evaluated (listing a dataset reads no disparity file, and a bad one fails its pair).
A pair without a ground truth file (a benchmark's test split) is a sample too, with
``gt_path`` None: it can be predicted for a submission, not scored.

Layouts (``root`` is the folder given to ``icvp-eval --root``):
- ``sceneflow``: ``frames_{finalpass,cleanpass}/**/left/*.png`` (+ ``right/``) and
  ``disparity/**/left/*.pfm``.
- ``kitti2015``: ``[training/]image_2/*_10.png``, ``image_3``, ``disp_occ_0`` (all) and
  ``disp_noc_0`` (non-occluded), 16-bit PNG (disparity x 256, 0 = invalid).
- ``kitti2012``: ``[training/]colored_0/*_10.png``, ``colored_1``, ``disp_occ``, ``disp_noc``.
- ``middlebury``: ``<scene>/im0.png``, ``im1.png``, ``disp0GT.pfm``, ``calib.txt`` (ndisp,
  calibration), optional ``mask0nocc.png`` (255 = non-occluded).
- ``eth3d``: ``<scene>/im0.png``, ``im1.png``, ``disp0GT.pfm``, ``mask0nocc.png``, ``calib.txt``.
- ``folder``: ``root`` or its subfolders, each with ``left.png``, ``right.png`` and
  ``disp.pfm``, ``disp.npy`` or ``disp.png`` (16-bit KITTI); a calibration from ``calib.txt``
  or from ``meta.json``'s ``calib`` (f, cx, cy, doffs px, baseline_mm).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .geometry import Calibration, CalibrationError, calibration_entries
from .io import ImageError, opencv_decode, read_disparity

DATASETS = ("sceneflow", "kitti2015", "kitti2012", "middlebury", "eth3d", "folder")


@dataclass
class Sample:
    """One pair of a dataset. ``gt_path``: disparity (PFM, NPY or 16-bit KITTI PNG), None where the
    dataset has none for the pair; ``noc_path``: the non-occluded region, a mask PNG (255 =
    non-occluded) or, with ``noc_is_disparity``, a KITTI ``disp_noc`` PNG (valid = non-occluded)."""

    name: str
    left: Path
    right: Path
    gt_path: Path | None
    noc_path: Path | None = None
    noc_is_disparity: bool = False
    info: dict[str, str] = field(default_factory=dict)
    calibration: Calibration | None = None  # for depth errors, where the dataset has one

    def read_gt(self) -> np.ndarray:
        """(H, W) float32 disparity px, inf where invalid; ImageError for an unreadable file or
        a pair without ground truth."""
        if self.gt_path is None:
            raise ImageError(f"{self.name} has no ground truth")
        return read_disparity(self.gt_path)

    def read_noc_mask(self) -> np.ndarray | None:
        """(H, W) bool, True = non-occluded; None where the dataset has no such region."""
        if self.noc_path is None or not self.noc_path.is_file():
            return None
        return np.isfinite(read_disparity(self.noc_path)) if self.noc_is_disparity else _mask_png(self.noc_path)


def _calib_entries(scene: Path) -> dict[str, str]:
    """The entries of the scene's ``calib.txt``; {} where there is none or it is not text."""
    try:
        return calibration_entries((scene / "calib.txt").read_text()) if (scene / "calib.txt").is_file() else {}
    except (OSError, UnicodeDecodeError):
        return {}


def _calibration(scene: Path, entries: dict[str, str] | None = None) -> Calibration | None:
    """The scene's calibration: from its ``calib.txt`` (``entries``, when already read), else from
    ``meta.json``'s ``calib`` entry; None where there is none or it is unusable (the scene is
    then evaluated without depth errors)."""
    if entries is None:
        entries = _calib_entries(scene)
    if entries:
        try:
            return Calibration.from_entries(entries, scene / "calib.txt")
        except CalibrationError:
            return None
    if (scene / "meta.json").is_file():
        try:
            c = json.loads((scene / "meta.json").read_text()).get("calib")
            if c:
                return Calibration(c["f"], c["cx"], c["cy"], c["baseline_mm"] / 1000.0, c.get("doffs", 0.0))
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None
    return None


def _existing(path: Path) -> Path | None:
    """``path`` if it is a file, else None (no ground truth for that pair)."""
    return path if path.is_file() else None


def _mask_png(path: Path) -> np.ndarray:
    import cv2

    return opencv_decode(path, cv2.IMREAD_GRAYSCALE) == 255


def _kitti(root: Path, left: str, right: str, occ: str, noc: str) -> Iterator[Sample]:
    base = root / "training" if (root / "training" / left).is_dir() else root
    if not (base / left).is_dir():
        raise FileNotFoundError(f"no {left}/ folder under {root}")
    for lp in sorted((base / left).glob("*_10.png")):
        yield Sample(lp.stem, lp, base / right / lp.name, _existing(base / occ / lp.name), base / noc / lp.name,
                     noc_is_disparity=True)


def _scene_folders(root: Path, left: str, right: str, gt: str, mask: str | None) -> Iterator[Sample]:
    scenes = sorted(p for p in root.iterdir() if (p / left).is_file()) if root.is_dir() else []
    if (root / left).is_file():
        scenes = [root]
    if not scenes:
        raise FileNotFoundError(f"no scene folders with {left} under {root}")
    for scene in scenes:
        info = _calib_entries(scene)
        yield Sample(scene.name, scene / left, scene / right, _existing(scene / gt), scene / mask if mask else None,
                     info=info, calibration=_calibration(scene, info))


def _sceneflow(root: Path) -> Iterator[Sample]:
    lefts = sorted(p for pattern in ("frames_finalpass", "frames_cleanpass")
                   for p in (root / pattern).glob("**/left/*.png"))
    if not lefts:
        raise FileNotFoundError(f"no frames_finalpass/ or frames_cleanpass/ under {root}")
    for lp in lefts:
        rel = lp.relative_to(root)
        gt_path = _existing(root / "disparity" / Path(*rel.parts[1:]).with_suffix(".pfm"))
        name = "_".join(p for p in rel.parts[1:-1] if p != "left") + "_" + lp.stem
        yield Sample(name, lp, lp.parent.parent / "right" / lp.name, gt_path)


def _folder(root: Path) -> Iterator[Sample]:
    if (root / "left.png").is_file():
        scenes = [root]
    else:
        scenes = sorted(p for p in root.iterdir() if (p / "left.png").is_file())
    if not scenes:
        raise FileNotFoundError(f"no left.png in {root} or its subfolders")
    for scene in scenes:
        gt_path = next((scene / f"disp{ext}" for ext in (".pfm", ".npy", ".png") if (scene / f"disp{ext}").is_file()),
                       None)
        yield Sample(scene.name, scene / "left.png", scene / "right.png", gt_path, scene / "mask_noc.png",
                     calibration=_calibration(scene))


def iter_dataset(name: str, root: str | Path) -> Iterator[Sample]:
    """Samples of dataset layout ``name`` under ``root`` (see the module docstring)."""
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"dataset root not found: {root}")
    if name == "sceneflow":
        return _sceneflow(root)
    if name == "kitti2015":
        return _kitti(root, "image_2", "image_3", "disp_occ_0", "disp_noc_0")
    if name == "kitti2012":
        return _kitti(root, "colored_0", "colored_1", "disp_occ", "disp_noc")
    if name == "middlebury":
        return _scene_folders(root, "im0.png", "im1.png", "disp0GT.pfm", "mask0nocc.png")
    if name == "eth3d":
        return _scene_folders(root, "im0.png", "im1.png", "disp0GT.pfm", "mask0nocc.png")
    if name == "folder":
        return _folder(root)
    raise ValueError(f"unknown dataset {name!r}; choose from {', '.join(DATASETS)}")
