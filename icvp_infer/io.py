"""Reading images and writing/reading disparity maps (PFM, 16-bit PNG, NPY), atomically.

Disparity arrays are (H, W) float32 in pixels; invalid pixels are ``inf`` in memory, in PFM
and in NPY, and 0 in KITTI-style PNG.
"""

from __future__ import annotations

import errno
import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .errors import ImageError, OutputStorageError, PairWarning, one_line

DISPARITY_FORMATS = (".pfm", ".png", ".npy")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
#: How far outside 0..255 a float image may reach (the overshoot of a bicubic or Lanczos resize)
#: before it is taken for another value range; scaled by 1/255 for images in 0..1.
FLOAT_RANGE_SLACK = 32.0


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image file as (H, W, 3) RGB, float32 in 0..255.

    Grayscale is repeated to 3 channels, alpha is dropped, 16-bit is scaled to 0..255.
    """
    return to_rgb_float(decode_image(path))


def decode_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Decode an image file as it is shown: (H, W) grey or (H, W, 3) RGB, alpha dropped, in
    the file's type (uint8, uint16, float32), turned upright by its EXIF orientation (a phone's
    portrait photo; as image viewers and ``cv2.imread`` show it). ``to_rgb_float`` makes it the
    model's input; until then it takes a quarter of the float32 memory (uint8), so a pair's size
    can be checked first.

    OpenCV decodes to BGR; the channels are reordered here, once.
    """
    import cv2

    # the file's depth and grey or colour kept, alpha dropped, EXIF orientation applied (which
    # IMREAD_UNCHANGED would ignore)
    img = opencv_decode(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def opencv_decode(path: str | os.PathLike[str], flags: int) -> np.ndarray:
    """``cv2.imdecode(file's bytes, flags)``: the array as OpenCV gives it (BGR order). The file
    is read by numpy, so any path the OS takes works. ImageError for a missing or empty file, one
    OpenCV cannot decode, and one it refuses outright (a header of more pixels than its limit):
    ``cv2.error`` is not a Python error type, so a batch would stop on it instead of going on."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"image not found: {path}")
    data = np.fromfile(str(path), dtype=np.uint8)
    if not data.size:  # left by a crashed or unfinished copy
        raise ImageError(f"cannot decode image: {path} is empty (0 bytes)")
    try:
        img = cv2.imdecode(data, flags)
    except cv2.error as exc:
        raise ImageError(f"cannot decode image: {path}: {opencv_refusal(exc)}") from None
    if img is None:
        raise ImageError(f"cannot decode image: {path}")
    return img


def opencv_refusal(exc: Exception) -> str:
    """A ``cv2.error`` in a few words: its failed condition, without OpenCV's file and line."""
    condition = str(getattr(exc, "err", "") or "").strip() or one_line(exc)
    if "CV_IO_MAX_IMAGE_PIXELS" in condition:
        return ("its header declares more pixels than OpenCV decodes (2^30 unless the environment variable "
                "OPENCV_IO_MAX_IMAGE_PIXELS raises it)")
    return f"OpenCV refused it ({condition})"


def split_side_by_side(img: np.ndarray, name: str | os.PathLike[str] = "the image") -> tuple[np.ndarray, np.ndarray]:
    """(H, 2W[, C]) image holding two views side by side, each at its full resolution (as
    stereo cameras deliver them) -> the left half and the right half, (H, W[, C]) views of it.
    ImageError for an odd width (``name`` names the image)."""
    width = img.shape[1] if img.ndim >= 2 else 0
    if width < 2 or width % 2:
        raise ImageError(f"{name} is {width} px wide: a side-by-side image holds two views of equal width, so its "
                         "width is even")
    return img[:, : width // 2], img[:, width // 2:]


def is_grey(img: np.ndarray) -> bool:
    """A one-channel image as stored: (H, W) or (H, W, 1)."""
    return img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 1)


def rgb_layout(img: np.ndarray) -> np.ndarray:
    """An in-memory image (H, W), (H, W, 1), (H, W, 3) RGB or (H, W, 4) RGBA -> (H, W, 3) in
    its own type (alpha dropped, grey repeated); ImageError for another layout or an empty
    image. The value checks and the float32 conversion are ``to_rgb_float``'s."""
    if isinstance(img, (str, bytes, os.PathLike)):
        raise ImageError(f"expected an image array, got the path {os.fsdecode(img)!r}: use match_files, or read it "
                         "with icvp_infer.io.read_image")
    if img is None:  # what cv2.imread returns for a file it cannot read
        raise ImageError("expected an image array, got None (cv2.imread gives None for a missing or unreadable "
                         "file): use match_files, which names the file")
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim == 3 and img.shape[0] in (1, 3, 4) and img.shape[2] > 4:
        raise ImageError(f"expected an (H, W, 3) image, got shape {img.shape}: channels first? "
                         "use img.transpose(1, 2, 0)")
    if img.ndim == 4:
        raise ImageError(f"expected one (H, W, 3) image, got a batch of shape {img.shape}: match one pair at a time "
                         "(img[0]), or use the batch API (icvp_infer.batch)")
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ImageError(f"expected an (H, W), (H, W, 3) or (H, W, 4) image, got shape {img.shape}")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise ImageError(f"empty image ({img.shape[1]}x{img.shape[0]})")
    return img[:, :, :3]


def to_rgb_float(img: np.ndarray, warn: bool = True) -> np.ndarray:
    """An in-memory image (a layout ``rgb_layout`` takes), uint8, uint16, another integer type
    with values in 0..255, or float -> (H, W, 3) float32 RGB in 0..255.

    Float images are taken as 0..255, except that a float image whose values all lie in
    [0, 1] (a float TIFF, an image from a 0..1 pipeline; give or take a resize's overshoot) is
    scaled by 255, with a warning (a ``PairWarning``; none with ``warn`` False, for the outputs
    of views that were matched, and warned of, already). ImageError for a layout ``rgb_layout`` refuses, NaN or
    infinite values, and values far outside 0..255 (a normalised image, 16-bit values in a
    wider integer type).
    """
    img = rgb_layout(img)
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 257.0
    if img.dtype == np.uint8:
        return img.astype(np.float32)
    if np.issubdtype(img.dtype, np.floating):
        img = img.astype(np.float32)
        if not np.isfinite(img).all():
            raise ImageError(f"image has {int((~np.isfinite(img)).sum())} NaN or infinite values")
        lo, hi = float(img.min()), float(img.max())
        if lo >= -FLOAT_RANGE_SLACK / 255 and 0.0 < hi <= 1.0 + FLOAT_RANGE_SLACK / 255:
            if warn:
                warnings.warn("float image with values in [0, 1]: scaled by 255 (the model expects 0..255)",
                              PairWarning, stacklevel=2)
            return img * 255.0
        normalised = lo < -FLOAT_RANGE_SLACK / 255 and hi < 16.0  # e.g. (x - mean) / std
        if normalised or lo < -FLOAT_RANGE_SLACK or hi > 255.0 + FLOAT_RANGE_SLACK:
            raise ImageError(f"float image with values in [{lo:.4g}, {hi:.4g}]: expected RGB in 0..255 (or 0..1)"
                             + (", not a normalised image" if normalised else ""))
        return img
    if np.issubdtype(img.dtype, np.integer):
        lo, hi = int(img.min()), int(img.max())
        if lo < 0 or hi > 255:
            raise ImageError(f"{img.dtype} image with values in [{lo}, {hi}]: expected 0..255, or uint16 for "
                             "16-bit images")
        return img.astype(np.float32)
    raise ImageError(f"unsupported image dtype {img.dtype}")


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file (model provenance in metadata and benchmark records)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


#: Bytes of an output's name kept in its temporary file's name (``.NAME.XXXXXXXX.ext``).
TMP_NAME_KEPT = 200
#: errno values after which every later write to the same filesystem fails too.
STORAGE_ERRNOS = frozenset({errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EROFS})


def write_json(path: str | os.PathLike[str], data: object) -> None:
    """``data`` as indented JSON in UTF-8 (non-ASCII paths and names kept as they are), atomically."""
    import json

    text = json.dumps(data, indent=2, ensure_ascii=False)
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file next to ``path``, flush it to disk, then rename
    it into place: a failure (or a crash) never leaves a half-written file. A symlink ``path``
    is written through (its target replaced, the link kept, as ``open`` and ``cp`` do). An OS
    error is an ImageError naming ``path``; OutputStorageError when the filesystem is full, over
    quota or read-only."""
    path = Path(path)
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    folder = path.parent  # Path("d.pfm").parent is Path(".")
    if not folder.is_dir():
        raise ImageError(f"cannot write {path}: folder {folder} does not exist")
    try:
        kept = os.fsdecode(os.fsencode(path.name)[:TMP_NAME_KEPT])  # within a file name's 255 bytes
        fd, tmp_name = tempfile.mkstemp(dir=folder, prefix=f".{kept}.", suffix=path.suffix)
    except OSError as exc:
        raise _write_error(path, exc) from exc
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        _flush_to_disk(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a new file gets the umask's mode
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _write_error(path, exc) from exc
    except BaseException:  # Ctrl-C included: no temporary file is left behind
        tmp.unlink(missing_ok=True)
        raise


def _flush_to_disk(path: Path) -> None:
    """fsync ``path``: a full disk or an NFS server may report a failed write only here. A
    filesystem without fsync (some FUSE mounts) is let be: the write itself succeeded."""
    fd = os.open(path, os.O_RDWR)
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, getattr(errno, "EOPNOTSUPP", errno.ENOTSUP)):
            raise
    finally:
        os.close(fd)


def _write_error(path: Path, exc: OSError) -> ImageError:
    kind = OutputStorageError if exc.errno in STORAGE_ERRNOS else ImageError
    return kind(f"cannot write {path}: {exc.strerror or one_line(exc)}")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_pfm(path: str | os.PathLike[str], disp: np.ndarray) -> None:
    """Little-endian PFM (scale -1), rows bottom to top, as SceneFlow and Middlebury."""
    disp = np.asarray(disp, dtype="<f4")
    if disp.ndim != 2:
        raise ImageError(f"PFM needs a 2-D array, got shape {disp.shape}")
    h, w = disp.shape

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(f"Pf\n{w} {h}\n-1.0\n".encode("ascii"))
            f.write(np.ascontiguousarray(disp[::-1]).tobytes())

    atomic_write(path, write)


def read_pfm(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a grey PFM ('Pf') or the first channel of a colour one ('PF'), as (H, W) float32."""
    with open(path, "rb") as f:
        header = f.readline().strip()
        if header not in (b"Pf", b"PF"):
            raise ImageError(f"not a PFM file: {path}")
        line = f.readline()
        while line and not line.split():  # blank lines before the size (EOF ends the loop)
            line = f.readline()
        dims = line.split()
        try:
            w, h = int(dims[0]), int(dims[1])
            scale = float(f.readline().strip())
        except (IndexError, ValueError):
            raise ImageError(f"malformed PFM header: {path}") from None
        if w <= 0 or h <= 0 or scale == 0 or not np.isfinite(scale):
            raise ImageError(f"malformed PFM header: {path}")
        channels = 3 if header == b"PF" else 1
        data = np.frombuffer(f.read(w * h * channels * 4), dtype="<f4" if scale < 0 else ">f4")
    if data.size != w * h * channels:
        raise ImageError(f"truncated PFM file: {path}")
    img = data.reshape(h, w, channels)[::-1, :, 0]
    return np.ascontiguousarray(img, dtype=np.float32)


#: The largest disparity a KITTI-style 16-bit PNG holds (px).
PNG16_MAX_DISPARITY = 65535 / 256.0


def write_png16(path: str | os.PathLike[str], disp: np.ndarray) -> None:
    """KITTI-style 16-bit PNG: round(disparity * 256), 0 = invalid, at most 255.996 px: larger
    values are clipped, with a warning that counts them (use PFM or NPY for those)."""
    disp = np.asarray(disp, dtype=np.float32)
    valid = np.isfinite(disp) & (disp > 0)
    clipped = int((disp[valid] > PNG16_MAX_DISPARITY).sum())
    if clipped:
        warnings.warn(f"{path}: {clipped} pixels above {PNG16_MAX_DISPARITY:.3f} px clipped (the 16-bit PNG limit; "
                      "use .pfm or .npy)", RuntimeWarning, stacklevel=2)
    write_uint16_png(path, disp, 256.0)


def write_uint16_png(path: str | os.PathLike[str], values: np.ndarray, factor: float) -> None:
    """16-bit PNG of round(values * factor), clipped to 1..65535; 0 where values are not
    finite and positive (invalid)."""
    values = np.asarray(values, dtype=np.float32)
    valid = np.isfinite(values) & (values > 0)
    encoded = np.zeros(values.shape, np.uint16)
    encoded[valid] = np.clip(np.round(values[valid] * factor), 1, 65535).astype(np.uint16)
    write_encoded(path, encoded, ".png")


def write_encoded(path: str | os.PathLike[str], image: np.ndarray, suffix: str) -> None:
    """Encode ``image`` with OpenCV as ``suffix`` (.png, .jpg) and write it atomically."""
    import cv2

    def write(tmp: Path) -> None:
        try:
            ok, buf = cv2.imencode(suffix, image)
        except cv2.error as exc:  # e.g. a side over JPEG's 65,535 px
            raise ImageError(f"cannot encode {path}: {opencv_refusal(exc)}") from None
        if not ok:
            raise ImageError(f"cannot encode {path}")
        tmp.write_bytes(buf.tobytes())

    atomic_write(path, write)


def read_png16(path: str | os.PathLike[str]) -> np.ndarray:
    """KITTI-style 16-bit PNG -> (H, W) float32 disparity, ``inf`` where the file has 0."""
    import cv2

    raw = opencv_decode(path, cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ImageError(f"not a 16-bit single-channel disparity PNG: {path}")
    disp = raw.astype(np.float32) / 256.0
    disp[raw == 0] = np.inf
    return disp


def write_npy(path: str | os.PathLike[str], disp: np.ndarray) -> None:
    """(H, W) disparity px as float32 NPY, ``inf`` kept where invalid; written atomically."""
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.save(f, np.asarray(disp, dtype=np.float32))

    atomic_write(path, write)


def write_disparity(path: str | os.PathLike[str], disp: np.ndarray) -> None:
    """Write by extension: .pfm, .png (16-bit KITTI) or .npy."""
    suffix = Path(path).suffix.lower()
    writers = {".pfm": write_pfm, ".png": write_png16, ".npy": write_npy}
    if suffix not in writers:
        raise ImageError(f"unknown disparity format {suffix or '(none)'} for {path}; use .pfm, .png or .npy")
    writers[suffix](path, disp)


#: Confidence files: float32 .pfm or .npy, or a 16-bit .png of round(confidence * 65535).
CONFIDENCE_FORMATS = (".pfm", ".png", ".npy")
CONFIDENCE_PNG_SCALE = 65535.0


def write_confidence(path: str | os.PathLike[str], confidence: np.ndarray) -> None:
    """(H, W) confidence in 0..1 by extension: .pfm or .npy float32, .png 16-bit
    (round(confidence * ``CONFIDENCE_PNG_SCALE``); 1 / 65535 steps)."""
    suffix = Path(path).suffix.lower()
    writers = {".pfm": write_pfm, ".npy": write_npy,
               ".png": lambda p, values: write_uint16_png(p, values, CONFIDENCE_PNG_SCALE)}
    if suffix not in writers:
        raise ImageError(f"unknown confidence format {suffix or '(none)'} for {path}; use .pfm, .png or .npy")
    writers[suffix](path, np.clip(np.asarray(confidence, dtype=np.float32), 0.0, 1.0))


def read_disparity(path: str | os.PathLike[str]) -> np.ndarray:
    """A disparity file by extension (.pfm, 16-bit KITTI .png, .npy) -> float32 px, ``inf``
    where the file marks no value."""
    suffix = Path(path).suffix.lower()
    if suffix == ".pfm":
        return read_pfm(path)
    if suffix == ".png":
        return read_png16(path)
    if suffix == ".npy":
        return np.load(path).astype(np.float32)
    raise ImageError(f"unknown disparity format {suffix or '(none)'} for {path}")


def colorize(disp: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """(H, W) disparity -> (H, W, 3) uint8 BGR (OpenCV's TURBO map) over the fixed range
    [vmin, vmax], so frames of a sequence are comparable; invalid pixels are black."""
    import cv2

    disp = np.asarray(disp, dtype=np.float32)
    valid = np.isfinite(disp)
    norm = np.zeros(disp.shape, np.float32)
    norm[valid] = (disp[valid] - vmin) / max(vmax - vmin, 1e-6)
    img = cv2.applyColorMap(np.clip(norm * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img


def write_color(path: str | os.PathLike[str], disp: np.ndarray, vmin: float, vmax: float) -> None:
    """``colorize`` written as .png or .jpg (atomically)."""
    suffix = Path(path).suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        raise ImageError(f"colour view must be .png or .jpg: {path}")
    write_encoded(path, colorize(disp, vmin, vmax), suffix)


#: Extensions of a written image (the rectified left view).
IMAGE_FORMATS = (".png", ".tif", ".tiff", ".jpg", ".jpeg")


def write_image(path: str | os.PathLike[str], image: np.ndarray) -> None:
    """An image as ``decode_image`` gives it ((H, W) grey or (H, W, 3) RGB), atomically: uint8
    and uint16 as they are (16-bit in PNG and TIFF, 8-bit in JPEG), other types as 8-bit of
    ``to_rgb_float``'s 0..255."""
    import cv2

    suffix = Path(path).suffix.lower()
    if suffix not in IMAGE_FORMATS:
        raise ImageError(f"image must be {', '.join(IMAGE_FORMATS)}: {path}")
    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        img = np.clip(np.round(to_rgb_float(img, warn=False)), 0, 255).astype(np.uint8)
    if img.dtype == np.uint16 and suffix in (".jpg", ".jpeg"):
        img = ((img.astype(np.uint32) + 128) // 257).astype(np.uint8)
    write_encoded(path, cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img, suffix)


def write_mask(path: str | os.PathLike[str], valid: np.ndarray) -> None:
    """8-bit PNG, 255 = valid, 0 = invalid."""
    if Path(path).suffix.lower() != ".png":
        raise ImageError(f"mask must be .png: {path}")
    write_encoded(path, np.where(valid, 255, 0).astype(np.uint8), ".png")
