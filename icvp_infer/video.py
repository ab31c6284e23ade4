"""Frames of video files as stereo pairs (torch-free): two synchronised videos, one per camera,
or one video of side-by-side frames. Frames are read in order through one open capture per
video and process, so a batch reads each video once.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .errors import ImageError, UsageError

#: Files taken as videos (OpenCV's FFmpeg backend reads them).
VIDEO_EXTENSIONS = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm")

#: Why a video's frames are not shared out among processes (Ray workers, shards), and what to do.
NOT_SHARED_OUT = ("each process would seek through the video, decoding up to a keyframe interval per frame: extract "
                  "the frames (ffmpeg -i VIDEO frames/%06d.png), give the folder")

#: Videos kept open at once (a batch reads one or two; more are closed, oldest first).
MAX_OPEN = 4
_open: dict[Path, list] = {}  # video -> [cv2.VideoCapture, index of the frame its next read gives, file signature]


def parse_frames(text: str) -> slice:
    """``START:STOP[:STEP]`` (frame numbers from 0, STOP not included, each part optional, as a
    Python slice: ``100:200``, ``::10``, ``300:``) -> the slice; UsageError for anything else."""
    m = re.fullmatch(r"\s*(\d*)\s*:\s*(\d*)\s*(?::\s*(\d*)\s*)?", text)
    start, stop, step = (int(g) if g else None for g in m.groups()) if m else (None, None, None)
    if not m or step == 0:
        raise UsageError(f"--frames must be START:STOP[:STEP] (frame numbers from 0, STOP not included, STEP "
                         f"at least 1; e.g. 0:100 or ::10), got {text!r}")
    if start is not None and stop is not None and stop <= start:
        raise UsageError(f"--frames {text.strip()} selects no frame: STOP must be above START")
    return slice(start, stop, step)


def is_video(path: str | os.PathLike[str]) -> bool:
    """A file with a video extension."""
    return Path(path).suffix.lower() in VIDEO_EXTENSIONS and Path(path).is_file()


def frame_count(path: str | os.PathLike[str]) -> int:
    """How many frames the video holds (the container's count; counted by reading where it has
    none). ImageError for a file OpenCV cannot open as a video."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise ImageError(f"cannot open video: {path}")
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        if count <= 0:
            count = 0
            while capture.grab():
                count += 1
        if count == 0:
            raise ImageError(f"video {path} has no frames")
        return count
    finally:
        capture.release()


def read_frame(path: str | os.PathLike[str], index: int) -> np.ndarray:
    """Frame ``index`` (from 0) of the video: (H, W, 3) uint8 RGB. Reading the next frame of the
    last read is a plain read; any other frame seeks. A video replaced or rewritten since it was
    opened is opened again. ImageError where the frame cannot be read."""
    import cv2

    path = Path(path)
    try:
        stat = path.stat()
    except OSError as exc:
        raise ImageError(f"cannot open video: {path}: {exc.strerror}") from None
    signature = (stat.st_ino, stat.st_size, stat.st_mtime_ns)
    if path in _open and _open[path][2] != signature:
        _open.pop(path)[0].release()
    if path not in _open:
        while len(_open) >= MAX_OPEN:
            _open.pop(next(iter(_open)))[0].release()
        capture = cv2.VideoCapture(str(path))
        if not capture.isOpened():
            raise ImageError(f"cannot open video: {path}")
        _open[path] = [capture, 0, signature]
    state = _open[path]
    if state[1] != index:
        state[0].set(cv2.CAP_PROP_POS_FRAMES, index)
    ok, frame = state[0].read()
    state[1] = index + 1 if ok else -1  # after a failed read, seek next time
    if not ok or frame is None:
        raise ImageError(f"cannot read frame {index} of {path}")
    return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)


#: Videos written (the colour views of a video's frames): extension -> codec (FourCC), the ones
#: every OpenCV build with FFmpeg writes. H.264 needs an encoder opencv-python does not carry.
WRITTEN_VIDEO_CODECS = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "MJPG"}
#: Frames per second of a written video of images, or of a video that states none (KITTI's 10 Hz).
DEFAULT_FPS = 10.0


def frame_rate(path: str | os.PathLike[str], frames: slice | None = None) -> float:
    """Frames per second of a video of the batch ``path``: a video's own (``DEFAULT_FPS``
    where it states none) divided by the step of the ``frames`` selection, so that a video of
    every tenth frame keeps the duration; ``DEFAULT_FPS`` for images."""
    import cv2

    if not is_video(path):
        return DEFAULT_FPS
    capture = cv2.VideoCapture(str(path))
    try:
        fps = capture.get(cv2.CAP_PROP_FPS) if capture.isOpened() else 0.0
    finally:
        capture.release()
    fps = fps if np.isfinite(fps) and fps > 0 else DEFAULT_FPS
    return fps / ((frames.step or 1) if frames is not None else 1)


def _writer(path: Path, fps: float, width: int, height: int):
    import cv2

    codec = WRITTEN_VIDEO_CODECS[path.suffix.lower()]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, (width, height))
    if not writer.isOpened():
        raise ImageError(f"cannot write video {path}: OpenCV's {codec} encoder did not open")
    return writer


def check_video_writable(path: str | os.PathLike[str]) -> None:
    """ImageError unless a video can be written at ``path`` (its extension one of
    ``WRITTEN_VIDEO_CODECS``, its encoder present, its folder writable), tried on a frame in a
    temporary file next to it, so that a run learns it before any inference. Where the folder
    is yet to be made, the trial file goes to its nearest existing parent."""
    path = Path(path)
    if path.suffix.lower() not in WRITTEN_VIDEO_CODECS:
        raise ImageError(f"cannot write video {path}: use {', '.join(WRITTEN_VIDEO_CODECS)}")
    folder = next(p for p in (path.absolute().parent, *path.absolute().parents) if p.exists())
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=path.suffix)
    except OSError as exc:
        raise ImageError(f"cannot write video {path}: {exc.strerror}") from None
    os.close(fd)
    try:
        _writer(Path(name), DEFAULT_FPS, 16, 16).release()
    finally:
        os.unlink(name)


def write_video(path: str | os.PathLike[str], frames: Iterable[np.ndarray | None], fps: float) -> int:
    """(H, W, 3) uint8 BGR frames, all of one size, into the video ``path`` (atomically; codec
    by extension, ``WRITTEN_VIDEO_CODECS``). A None frame is black, so that a video keeps its
    timing past a frame that failed. An odd width or height gets one black column or row (the
    encoders need even sizes and would drop the last). Returns the number of black frames;
    ImageError when every frame is None or the sizes differ."""
    from .io import atomic_write

    path = Path(path)
    black = 0

    def write(tmp: Path) -> None:
        nonlocal black
        writer, size, canvas, waiting = None, None, None, 0  # waiting: None frames before the first image
        try:
            for frame in frames:
                if frame is None:
                    black += 1
                    if writer is None:
                        waiting += 1
                    else:
                        writer.write(np.zeros_like(canvas))
                    continue
                if writer is None:
                    size = frame.shape
                    canvas = np.zeros((size[0] + size[0] % 2, size[1] + size[1] % 2, 3), np.uint8)
                    writer = _writer(tmp, fps, canvas.shape[1], canvas.shape[0])
                    for _ in range(waiting):
                        writer.write(canvas)
                elif frame.shape != size:
                    raise ImageError(f"cannot write video {path}: a frame of {frame.shape[1]}x{frame.shape[0]} among "
                                     f"frames of {size[1]}x{size[0]}")
                canvas[:size[0], :size[1]] = frame
                writer.write(canvas)
        finally:
            if writer is not None:
                writer.release()
        if writer is None:
            raise ImageError(f"no frame to write into {path}: none was matched")

    atomic_write(path, write)
    return black
