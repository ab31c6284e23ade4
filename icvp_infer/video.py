"""Frames of video files as stereo pairs (torch-free): two synchronised videos, one per camera,
or one video of side-by-side frames. Frames are read in order through one open capture per
video and process, so a batch reads each video once.
"""

from __future__ import annotations

import os
import re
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
