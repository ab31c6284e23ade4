"""Batches of stereo pairs (``pairing`` finds them): planning every output path before any
inference, and the per-pair pipeline (read -> match -> write atomically) with a failure report.

The CLI's local loop (``run_batch``, which reads and writes on a helper thread while the network
matches) and any distributed engine share ``plan_batch`` and the pipeline's steps
(``process_pair``: ``prepare_pair``, ``match_prepared``, ``write_outputs``).
"""

from __future__ import annotations

import numbers
import os
import re
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import (
    ImageError,
    InputError,
    OutputStorageError,
    PairWarningLog,
    UsageError,
    one_line,
    pair_failure,
    pair_warnings,
)
from .geometry import DEPTH_FORMATS, POINTS_FRAMES, Calibration, CalibrationError, write_depth, write_ply
from .io import (
    CONFIDENCE_FORMATS,
    DISPARITY_FORMATS,
    IMAGE_FORMATS,
    colorize,
    decode_image,
    is_grey,
    read_disparity,
    split_side_by_side,
    to_rgb_float,
    write_color,
    write_confidence,
    write_disparity,
    write_image,
    write_mask,
)
from .pairing import (
    Pair,
    check_same_kind,
    find_frames,
    find_pairs,
    find_side_by_side,
    glob_matches,
    is_batch,
    is_glob,
    same_file,
    wildcard_count,
)
from .rectification import StereoRig, epipolar_check
from .runtime import Prediction, StereoMatcher, check_match_options, check_same_size
from .video import WRITTEN_VIDEO_CODECS, check_video_writable, frame_count, is_video, read_frame, write_video


@dataclass(frozen=True)
class Outputs:
    """Where one pair's results go; None: not written."""

    disparity: Path
    mask: Path | None = None
    color: Path | None = None
    depth: Path | None = None
    ply: Path | None = None
    confidence: Path | None = None
    rectified: Path | None = None  # the rectified left view (PairOptions.rectification)
    rectified_pair: Path | None = None  # both rectified views with lines along their rows

    def __post_init__(self) -> None:  # str and other path-likes are taken too
        if self.disparity is None:
            raise InputError("Outputs needs a disparity path: a file for one pair, a folder for a batch")
        for kind in OUTPUT_KINDS:
            value = getattr(self, kind)
            if value is not None and not isinstance(value, Path):
                object.__setattr__(self, kind, Path(value))

    def paths(self) -> list[Path]:
        return [p for p in (getattr(self, kind) for kind in OUTPUT_KINDS) if p is not None]


#: Extensions of each kind of output ("what" in error messages, allowed suffixes).
OUTPUT_KINDS = {"disparity": ("output", DISPARITY_FORMATS), "mask": ("mask", (".png",)),
                "color": ("colour view", (".png", ".jpg", ".jpeg")), "depth": ("depth", DEPTH_FORMATS),
                "ply": ("point cloud", (".ply",)), "confidence": ("confidence", CONFIDENCE_FORMATS),
                "rectified": ("rectified left view", IMAGE_FORMATS),
                "rectified_pair": ("rectified pair", IMAGE_FORMATS)}
#: The disparity's format in an output folder without --format.
DEFAULT_FORMAT = "pfm"
#: The file each kind of output gets in a batch folder, by pair name ("{fmt}": --format).
BATCH_NAMES = {"disparity": "{name}.{fmt}", "mask": "{name}.png", "color": "{name}.png", "depth": "{name}.pfm",
               "ply": "{name}.ply", "confidence": "{name}.pfm", "rectified": "{name}.png",
               "rectified_pair": "{name}.png"}


@dataclass(frozen=True)
class Job:
    """One pair of a run and the files its results go to."""

    pair: Pair
    outputs: Outputs
    calibration: Calibration | None = None  # the pair's own (a calibration glob); else PairOptions'


@dataclass(frozen=True)
class PairOptions:
    """Per-pair settings: of ``StereoMatcher.match``, of the colour view, and the calibration
    for depth and point clouds (it describes the input images; the disparity comes back in
    their pixels whatever ``scale`` or ``size`` the network ran at). With ``rectification``
    each pair is rectified first, and every output is of the rectified left view."""

    scale: float | str | None = None  # a factor, or "auto" (``StereoMatcher.match``)
    size: tuple[int, int] | None = None
    lr_check: float | None = None
    min_confidence: float | None = None  # 0..1; needs a graph with the confidence output
    color_range: tuple[float, float] | None = None  # None: 0..the model's max disparity
    calibration: Calibration | None = None
    max_depth: float | None = None  # metres; farther points are invalid
    rectification: StereoRig | None = None  # rectify each pair first; its calibration is then the rig's
    points_frame: str = "rectified"  # of the point cloud: "rectified" (the rectified left view's) or, with a rig,
    # "camera" (the first camera's own, ``points @ rig.rectified_rotation``, for extrinsics calibrated to it)
    right_half_first: bool = False  # side-by-side images and frames hold the right view in their left half

    def __post_init__(self) -> None:
        """Options that would fail every pair fail here, before a batch starts."""
        check_match_options(self.scale, self.size, self.lr_check, self.min_confidence)
        if self.color_range is not None and not (len(self.color_range) == 2
                                                 and float(self.color_range[0]) < float(self.color_range[1])):
            raise InputError(f"color_range must be (min, max) with min < max, got {self.color_range!r}")
        if self.max_depth is not None and not (isinstance(self.max_depth, numbers.Real) and self.max_depth > 0):
            raise InputError(f"max_depth must be a positive number of metres, got {self.max_depth!r}")
        if self.calibration is not None and not isinstance(self.calibration, Calibration):
            raise InputError(f"calibration must be a Calibration (e.g. Calibration.from_file(path)), got "
                             f"{self.calibration!r}")
        if self.rectification is not None and not isinstance(self.rectification, StereoRig):
            raise InputError(f"rectification must be a StereoRig (e.g. StereoRig.from_files(path)), got "
                             f"{self.rectification!r}")
        if self.rectification is not None and self.calibration is not None:
            raise InputError("give a rectification or a calibration, not both: the rig calibrates its rectified views")
        if self.points_frame not in POINTS_FRAMES:
            raise InputError(f"points_frame must be one of {', '.join(POINTS_FRAMES)}, got {self.points_frame!r}")
        if self.points_frame == "camera" and self.rectification is None:
            raise InputError("points in the camera's frame need a rig (rectification): without one, the images are "
                             "rectified already, and their frame is the camera's")

    def colors(self, max_disp: int, scale: float = 1.0) -> tuple[float, float]:
        """The colour views' range (px): ``color_range``, or 0 to the largest disparity the model
        gives at ``scale`` (a pair's ``Prediction.scale``): its ``max_disp`` / ``scale``."""
        return self.color_range or (0.0, float(max_disp) / scale)


@dataclass
class BatchReport:
    """The outcome of a batch, by left image path."""

    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # outputs already there (skip_existing)
    failures: list[str] = field(default_factory=list)  # "PATH: reason", pairing problems included
    not_run: list[str] = field(default_factory=list)  # left images never tried once the batch stopped
    stopped: str = ""  # why the batch stopped early (a full or read-only output filesystem)
    seconds: list[float] = field(default_factory=list)  # matching time of each written pair, in order
    scales: list[float] = field(default_factory=list)  # the width each was matched at over its own (Prediction.scale)
    nodes: dict[str, int] = field(default_factory=dict)  # pairs written per Ray node (engine ray)
    warning_log: PairWarningLog = field(default_factory=PairWarningLog)  # by left image path

    @property
    def ok(self) -> bool:
        return not (self.failures or self.not_run)

    def add_written(self, label: str, seconds: float, scale: float) -> None:
        """A pair whose outputs are all written: matched in ``seconds`` at ``scale``."""
        self.written.append(label)
        self.seconds.append(seconds)
        self.scales.append(scale)

    @property
    def warnings(self) -> list[str]:
        """"PATH: message" of each ``PairWarning`` as shown: once per message, named after the first pair."""
        return self.warning_log.shown

    @property
    def warned(self) -> dict[str, list[str]]:
        """Left image path -> every ``PairWarning`` message that pair gave."""
        return self.warning_log.by_pair

    def warn(self, label: str, messages: Iterable[str]) -> None:
        """The ``PairWarning`` s one pair gave (``errors.pair_warnings``; ``PairWarningLog.add``)."""
        self.warning_log.add(label, messages)

    def stop(self, reason: str) -> None:
        """Try no further pair: each later one would fail for the same ``reason``."""
        self.stopped = self.stopped or reason

    def interrupted(self, jobs: Iterable[Job], reason: str) -> None:
        """The batch was stopped from outside (Ctrl-C, a scheduler's SIGTERM) while it filled this
        report in (``run_batch(report=...)``): each of ``jobs`` not yet written, skipped, failed
        or not run, the pair it was on included, is not run, and ``reason`` is why."""
        failed = {f[:i] for f in self.failures for i in range(len(f)) if f.startswith(": ", i)}
        accounted = set(self.written) | set(self.skipped) | set(self.not_run) | failed
        self.not_run += [job.pair.label for job in jobs if job.pair.label not in accounted]
        self.stop(reason)

    def to_dict(self) -> dict:
        """The outcome as plain data (``icvp-infer --report``): left image paths by outcome,
        each written one with its matching seconds, scale and warnings (all the messages it gave),
        failures as "PATH: reason", and the warnings as shown ("PATH: message", the first pair of
        each message)."""
        return {"written": [{"left": left, "seconds": round(t, 4), "scale": round(scale, 4),
                             "warnings": self.warned.get(left, [])}
                            for left, t, scale in zip(self.written, self.seconds, self.scales)],
                "skipped": self.skipped, "failures": self.failures, "not_run": self.not_run, "stopped": self.stopped,
                "nodes": self.nodes, "warnings": self.warnings}

    def summary(self, output: Path) -> str:
        """One line for the end of a batch: pairs written of all, to ``output``, mean seconds,
        those matched smaller or with warnings, Ray nodes, and why it stopped early."""
        mean = f", {sum(self.seconds) / len(self.seconds):.3f} s/pair" if self.seconds else ""
        smaller = [scale for scale in self.scales if scale < 1]
        if smaller:
            scales = f"{min(smaller):.2f}" + (f" to {max(smaller):.2f}" if max(smaller) > min(smaller) + 0.005 else "")
            mean += f", {len(smaller)} matched smaller (scale {scales})"
        warned = sum(label in self.warned for label in self.written)
        mean += f", {warned} with warnings" if warned else ""
        skipped = f", {len(self.skipped)} already there" if self.skipped else ""
        total = len(self.written) + len(self.skipped) + len(self.failures) + len(self.not_run)
        nodes = f", on {len(self.nodes)} Ray node{'s' if len(self.nodes) > 1 else ''}" if self.nodes else ""
        stopped = (f"; stopped ({self.stopped}), {len(self.not_run)} pair{'s' if len(self.not_run) != 1 else ''} "
                   "not run: rerun with --skip-existing to resume") if self.stopped else ""
        return f"{len(self.written)} of {total} pairs written to {output}{skipped}{mean}{nodes}{stopped}"


def check_output_suffix(path: Path, kinds: tuple[str, ...], what: str, folder_too: bool = False) -> None:
    """UsageError unless ``path`` ends in one of ``kinds``; ``folder_too``: an existing folder
    would have been taken as well (named in the message for a path without extension)."""
    if not path.suffix:
        raise UsageError(f"{path} has no extension: give a file for the {what} ({', '.join(kinds)})"
                         + (" or a folder that exists" if folder_too else ""))
    if path.suffix.lower() not in kinds:
        raise UsageError(f"unknown {what} format {path.suffix!r} for {path}; use {', '.join(kinds)}")


def _check_format(fmt: str) -> None:
    if not isinstance(fmt, str) or f".{fmt}" not in DISPARITY_FORMATS:
        raise UsageError(f"--format must be one of {', '.join(f[1:] for f in DISPARITY_FORMATS)}, got {fmt!r}")


def _in_folder(folder: Path, kind: str, name: str, fmt: str) -> Path:
    """The file of output ``kind`` of the pair ``name`` in ``folder`` (``BATCH_NAMES``)."""
    return folder / BATCH_NAMES[kind].format(name=name, fmt=fmt)


def plan_single(pair: Pair, outputs: Outputs, fmt: str | None = None) -> Job:
    """The job of one pair, with every output path checked before any inference. An output
    that is an existing folder gets the file a batch would write there (``left.pfm``, by
    ``fmt`` for the disparity), as ``cp`` does. A ``fmt`` that contradicts a disparity file's
    extension is refused."""
    if fmt is not None:
        _check_format(fmt)
    paths = {}
    for kind in OUTPUT_KINDS:
        path = getattr(outputs, kind)
        if path is not None and path.is_dir():
            path = _in_folder(path, kind, pair.name, fmt or DEFAULT_FORMAT)
        elif kind == "disparity" and fmt is not None and path.suffix.lower() != f".{fmt}":
            raise UsageError(f"--format {fmt} contradicts {path}: a file's extension gives its format (--format is "
                             "for an output folder)")
        paths[kind] = path
    job = Job(pair, Outputs(**paths))
    _check_plan([job])
    return job


def plan_batch(pairs: Iterable[Pair], folders: Outputs, fmt: str | None = None) -> list[Job]:
    """One job per pair: ``folders.disparity/NAME.fmt``, and for each other kind of output
    given a folder, ``NAME.png`` (mask, colour), ``NAME.pfm`` (depth) or ``NAME.ply``.
    Refused before any inference: two pairs that map to one output (``a.png`` and ``a.jpg``),
    an output that is an input or another output of the run (``--color`` folder = ``-o`` folder),
    a pair whose left and right are one file. ``fmt``: the disparity's format (pfm, png or npy;
    None: pfm)."""
    fmt = fmt or DEFAULT_FORMAT
    _check_format(fmt)
    jobs = []
    for p in pairs:
        paths = {kind: _in_folder(getattr(folders, kind), kind, p.name, fmt)
                 for kind in OUTPUT_KINDS if getattr(folders, kind) is not None}
        jobs.append(Job(p, Outputs(**paths)))
    _check_plan(jobs)
    return jobs


def _check_plan(jobs: list[Job]) -> None:
    resolved = {p: p.resolve() for job in jobs for p in (job.pair.left, job.pair.right) if p is not None}
    inputs = set(resolved.values())  # one lookup per file
    owner: dict[Path, str] = {}
    for pair in {(job.pair.left, job.pair.right): job.pair for job in jobs}.values():  # a video's frames: once
        if pair.right is not None and same_file(pair.left, pair.right):
            raise UsageError(f"{pair.label} is given as both the left and the right image")
    for job in jobs:
        for kind, (what, suffixes) in OUTPUT_KINDS.items():
            if getattr(job.outputs, kind) is not None:
                check_output_suffix(getattr(job.outputs, kind), suffixes, what, folder_too=True)
        for out in job.outputs.paths():
            key = out.resolve()
            if key in inputs:
                raise UsageError(f"output {out} is an input image: refusing to overwrite it")
            if key in owner:
                first = owner[key]
                raise UsageError(f"{first} and {job.pair.label} would both write {out}" if first != job.pair.label
                                 else f"{out} is given for two outputs of {job.pair.label}")
            owner[key] = job.pair.label


def plan(left: str, right: str | None, outputs: Outputs, fmt: str | None = None, calibrations: str | None = None,
         make_folders: bool = True, frames: slice | None = None) -> tuple[list[Job], list[str]]:
    """All jobs of one run and the pairing problems. ``outputs``: files (or existing folders,
    see ``plan_single``) for a single pair, or folders for a batch of folders / globs.
    ``right`` None: ``left`` (an image, folder, glob or video) holds side-by-side images, each
    a pair. A video ``left`` (with a video ``right``, or None) gives one pair per frame.
    ``frames``: the frames of a video to match (``video.parse_frames``; UsageError for another
    input). ``calibrations``: a glob giving each pair of a glob batch its own calibration
    (``_calibrate_each``; a pair without one is a problem). Every
    input is found and every output folder made (``make_folders``; else only checked that it
    can be) and checked writable first. InputError (or ImageError for a missing image) when the
    run cannot start."""
    if calibrations is not None:
        check_calibration_glob(left, calibrations)
    if frames is not None and not is_video(left):
        raise UsageError(f"--frames picks frames of a video, and {left} is not one")
    if not is_batch(left):
        if right is not None:
            check_same_kind(left, right)
            if is_video(right):
                raise UsageError(f"{right} is a video and {left} is not: give two videos, or two images")
        for image in (left, right):
            if image is not None and not Path(image).is_file():
                raise ImageError(f"image not found: {image}")
        pair = Pair(Path(left), Path(right) if right is not None else None, Path(left).stem)
        jobs = [plan_single(pair, outputs, fmt)]
        for path in jobs[0].outputs.paths():
            check_output_file(path)
        return jobs, []
    for kind, (what, suffixes) in OUTPUT_KINDS.items():  # a file name where a batch needs a folder
        path = getattr(outputs, kind)
        if path is not None and path.suffix.lower() in suffixes and not path.is_dir():
            raise UsageError(f"{path} names a {what} file, but a batch writes one per pair into a folder: give a "
                             f"folder, e.g. {path.with_suffix('')}")
    if is_video(left):
        pairs, problems = find_frames(left, right, frames or slice(None))
    else:
        pairs, problems = find_pairs(left, right) if right is not None else find_side_by_side(left)
    if not pairs:
        found_for = f"{left} and {right}" if right is not None else f"{left} (side by side)"
        if frames is not None and not problems:
            raise InputError(f"--frames selects none of the {frame_count(left)} frames of {left}")
        raise InputError(f"no image pairs found for {found_for}" + (f" ({problems[0]})" if problems else ""))
    jobs = plan_batch(pairs, outputs, fmt)
    if calibrations is not None:
        jobs, missing = _calibrate_each(jobs, calibrations)
        problems += missing
    for folder in outputs.paths():  # all checked before any is made: a refused run leaves no folder behind
        check_creatable(folder)
    if make_folders:
        make_output_folders(jobs)
    return jobs, problems


def make_output_folders(jobs: Iterable[Job], files: Iterable[Path | None] = ()) -> None:
    """Make the folder of every output of ``jobs`` (a batch's, with the SCENE/ subfolders of a
    glob over scene folders), and of the batch's own ``files`` (a report, a colour video; None:
    not written), each checked writable; InputError otherwise. ``plan`` calls it unless told
    not to, so that a caller can load the model first and leave no folder behind when that
    fails."""
    folders = {path.parent for job in jobs for path in job.outputs.paths()}
    folders |= {path.parent for path in files if path is not None}
    for folder in sorted(folders):
        check_folder(folder, create=True)


def check_creatable(path: Path) -> None:
    """InputError unless ``path`` is a folder or can be made one: no file in its place or above
    it, and its nearest existing parent writable."""
    if path.exists():
        if not path.is_dir():
            raise InputError(f"{path} is a file, not a folder")
        return
    existing = next(p for p in path.absolute().parents if p.exists())
    if not existing.is_dir():
        raise InputError(f"cannot create folder {path}: {existing} is a file")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"cannot create folder {path}: {existing} is not writable")


def check_folder(path: Path, create: bool) -> None:
    """InputError unless ``path`` is (or, with ``create``, can be made) a writable folder."""
    if create:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create folder {path}: {exc.strerror}") from None
    elif not path.is_dir():
        raise InputError(f"cannot write into {path}: " + ("a file, not a folder" if path.exists() else
                                                          "folder does not exist"))
    if not os.access(path, os.W_OK):
        raise InputError(f"cannot write into {path}: folder is not writable")


def check_output_file(path: Path) -> None:
    """InputError unless ``path`` can be written as a file: not a folder, in a writable folder."""
    if path.is_dir():
        raise InputError(f"cannot write {path}: it is a folder")
    check_folder(path.parent, create=False)


def check_result_file(path: Path) -> None:
    """InputError unless ``path``, a file a run writes once its work is done (a batch's report
    or colour video, ``icvp-eval``'s and ``icvp-bench``'s results), can be written: not a
    folder, in a writable folder or in one that can be made (``make_output_folders(jobs,
    files=...)`` or ``make_folder_of`` makes it), so that ``-o out --report out/run.json``
    needs no ``mkdir out`` first."""
    if path.is_dir():
        raise InputError(f"cannot write {path}: it is a folder")
    if path.parent.is_dir():
        check_folder(path.parent, create=False)
    else:
        check_creatable(path.parent)


def make_folder_of(path: Path) -> None:
    """Make the folder of the file ``path`` (``check_result_file``); InputError where it cannot be."""
    check_folder(path.parent, create=True)


def is_calibration_glob(calib: str | os.PathLike[str] | None) -> bool:
    """``--calib`` names one calibration file per pair (a glob, not an existing file)."""
    return calib is not None and is_glob(calib)


def check_calibration_glob(left: str, calib: str) -> None:
    """UsageError unless ``left`` is a glob with at least as many wildcards as the calibration
    glob (whose wildcards stand for the left glob's first ones)."""
    if not is_batch(left) or Path(left).is_dir():
        raise UsageError(f"--calib {calib} is a glob: that needs LEFT and RIGHT globs, whose wildcards pick each "
                         "pair's file")
    if wildcard_count(calib) > wildcard_count(left):
        raise UsageError(f"--calib {calib} has more wildcards than {left}: each pair's calibration is found by what "
                         "the left glob's first wildcards stand for")


def _calibrate_each(jobs: list[Job], calib: str) -> tuple[list[Job], list[str]]:
    """Each job with its own calibration: the file of the glob ``calib`` whose wildcards stand
    for what the first wildcards of the left glob stand for in ``job.pair.key`` (``mb/*/im0.png`` with
    ``mb/*/calib.txt``; ``raw/*/*/image_02/data/*.png`` with ``raw/*/calib_cam_to_cam.txt``),
    read and checked now. A pair without one, or with one that cannot be read, is a problem
    and is left out. ``plan`` has checked the globs with ``check_calibration_glob``."""
    files = dict(glob_matches(calib))
    wildcards = wildcard_count(calib)
    kept, problems = [], []
    for job in jobs:
        path = files.get(job.pair.key[:wildcards])
        if path is None:
            problems.append(f"{job.pair.left}: no calibration for it ({calib})")
            continue
        try:
            kept.append(replace(job, calibration=Calibration.from_file(path)))
        except CalibrationError as exc:
            problems.append(f"{job.pair.left}: {one_line(exc)}")
    return kept, problems


@dataclass(frozen=True)
class Shard:
    """Part ``index`` (0-based) of ``count``: a batch split among independent processes, such as
    the tasks of a Slurm job array (``--shard $SLURM_ARRAY_TASK_ID/10`` with ``--array=0-9``).
    Every pair goes to exactly one part (the planned order, dealt round-robin); the pairing
    problems are reported by part 0 only."""

    index: int
    count: int

    def __post_init__(self) -> None:
        if not (isinstance(self.index, int) and isinstance(self.count, int) and 0 <= self.index < self.count):
            raise UsageError(f"shard K/N needs 0 <= K < N, got {self.index}/{self.count}")

    def take(self, jobs: list[Job], problems: list[str]) -> tuple[list[Job], list[str]]:
        """This part's jobs and problems."""
        return jobs[self.index::self.count], problems if self.index == 0 else []

    def __str__(self) -> str:
        return f"shard {self.index}/{self.count}"


def parse_shard(text: str) -> Shard:
    """``K/N`` -> Shard(K, N); UsageError for anything else."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if not m:
        raise UsageError(f"--shard must be K/N (part K of N, counting from 0), got {text!r}")
    try:
        return Shard(int(m.group(1)), int(m.group(2)))
    except UsageError as exc:
        raise UsageError(f"--{exc}") from None


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """``HxW`` -> (H, W), both positive; a bad value names ``option`` in its one-line error."""
    m = re.fullmatch(r"\s*(\d+)[xX](\d+)\s*", text)
    if not m or int(m.group(1)) <= 0 or int(m.group(2)) <= 0:
        raise UsageError(f"{option} must be HxW (e.g. 540x960), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def parse_range(text: str) -> tuple[float, float]:
    """``MIN:MAX`` -> (MIN, MAX), MIN < MAX."""
    number = r"\s*([-+]?(?:\d+\.?\d*|\.\d+))\s*"
    m = re.fullmatch(number + ":" + number, text)
    if not m or float(m.group(1)) >= float(m.group(2)):
        raise UsageError(f"--color-range must be MIN:MAX with MIN < MAX, got {text!r}")
    return float(m.group(1)), float(m.group(2))


@dataclass(frozen=True)
class PreparedPair:
    """A pair read for matching (``prepare_pair``): its views as decoded (``io.decode_image``:
    (H, W) grey or (H, W, 3) RGB, in the file's type) and the calibration of the left one (None
    without one)."""

    job: Job
    left: np.ndarray
    right: np.ndarray
    calibration: Calibration | None


def prepare_pair(job: Job, options: PairOptions) -> PreparedPair:
    """The pair's two views as the network gets them, in their stored type (decoded, split
    where side by side, rectified with ``options.rectification``), and the calibration of the
    left view for its depth and points. Everything about a pair that needs
    no model is checked here: decoding, equal sizes, the rig's and the calibration's image size
    (a single pair runs it before the model loads)."""
    rig = options.rectification
    if (job.outputs.rectified is not None or job.outputs.rectified_pair is not None) and rig is None:
        raise UsageError("a rectified view needs a rig to rectify with (PairOptions.rectification)")
    if rig is not None and job.calibration is not None:
        raise UsageError(f"{job.pair.label} has a calibration of its own, and the rig calibrates its rectified views: "
                         "give one of them")
    left, right = read_pair(job.pair, options.right_half_first)
    check_same_size(left, right)
    if rig is not None:
        left, right = rig.rectify(left, right)
    calibration = rig.calibration if rig is not None else job.calibration or options.calibration
    return PreparedPair(job, left, right,
                        calibration.for_image(left.shape[1], left.shape[0], is_grey(left)) if calibration else None)


def match_prepared(matcher: StereoMatcher, pair: PreparedPair, options: PairOptions) -> tuple[Prediction, float]:
    """The network's prediction of a read pair (a rig's black borders invalid) and the matching
    seconds."""
    if pair.job.outputs.confidence is not None:
        matcher.check_confidence("a confidence file")
    start = time.perf_counter()
    pred = matcher.match(pair.left, pair.right, scale=options.scale, size=options.size, lr_check=options.lr_check,
                         min_confidence=options.min_confidence)
    seconds = time.perf_counter() - start
    region = options.rectification.valid_region if options.rectification is not None else None
    if region is not None and not region.all():  # the black borders a rig's alpha keeps match nothing
        pred = replace(pred, disparity=np.where(region, pred.disparity, np.float32(np.inf)), valid=pred.valid & region)
    return pred, seconds


def write_outputs(pair: PreparedPair, pred: Prediction, options: PairOptions, max_disp: int) -> None:
    """Every output of the pair's job, each file atomically; ``max_disp``: the model's, for the
    colour view's default range."""
    out, left = pair.job.outputs, pair.left
    write_disparity(out.disparity, pred.disparity)
    if out.mask is not None:
        write_mask(out.mask, pred.valid)
    if out.color is not None:
        write_color(out.color, pred.disparity, *options.colors(max_disp, pred.scale))
    if out.depth is not None:
        write_depth(out.depth, pair.calibration.depth(pred.disparity, options.max_depth))
    if out.ply is not None:
        points, colours = pair.calibration.points(pred.disparity, to_rgb_float(left, warn=False), options.max_depth)
        if options.points_frame == "camera":
            points = points @ options.rectification.rectified_rotation.astype(points.dtype)
        write_ply(out.ply, points, colours)
    if out.confidence is not None:
        write_confidence(out.confidence, pred.confidence)
    if out.rectified is not None:
        write_image(out.rectified, left)
    if out.rectified_pair is not None:
        write_image(out.rectified_pair, epipolar_check(left, pair.right))


def process_pair(matcher: StereoMatcher, job: Job, options: PairOptions, pair: PreparedPair | None = None,
                 matching: AbstractContextManager | None = None) -> tuple[float, float]:
    """Read (unless ``pair`` holds the job's views read already), match and write one pair (each
    file atomically); returns the matching seconds and the scale matched at (``Prediction.scale``).
    ``matching`` is held while the network runs (a lock, where several threads share ``matcher``)."""
    pair = pair if pair is not None else prepare_pair(job, options)  # match checks the rest, then converts
    with matching or nullcontext():
        pred, seconds = match_prepared(matcher, pair, options)
    write_outputs(pair, pred, options, matcher.max_disp)
    return seconds, pred.scale


def read_pair(pair: Pair, right_half_first: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The pair's (left, right) views as stored (``decode_image``; a video's frames as RGB
    uint8): two files or frames, or the halves of one side-by-side image or frame (``Pair.right``
    None), the left view in the left half unless ``right_half_first``."""
    def read(path: Path) -> np.ndarray:
        return decode_image(path) if pair.frame is None else read_frame(path, pair.frame)

    if pair.right is None:
        first, second = split_side_by_side(read(pair.left), pair.label)
        return (second, first) if right_half_first else (first, second)
    return read(pair.left), read(pair.right)


def needs_confidence(jobs: Iterable[Job], options: PairOptions) -> bool:
    """Whether the run writes or thresholds the confidence (``StereoMatcher(confidence=True)``)."""
    return options.min_confidence is not None or any(job.outputs.confidence is not None for job in jobs)


def check_matcher(matcher: StereoMatcher, jobs: Iterable[Job], options: PairOptions) -> None:
    """UsageError, before any pair, when the run needs what ``matcher`` does not compute (the
    confidence, see ``needs_confidence``)."""
    if needs_confidence(jobs, options):
        matcher.check_confidence("a confidence file or min_confidence")


def done(job: Job) -> bool:
    """All of the job's outputs exist and are not empty (``--skip-existing``; an empty file is
    what another tool's crash leaves, never an output)."""
    return all(p.is_file() and p.stat().st_size > 0 for p in job.outputs.paths())


def run_batch(matcher: StereoMatcher, jobs: list[Job], options: PairOptions, *, skip_existing: bool = False,
              problems: Iterable[str] = (), progress: Callable[[Iterable[Job]], Iterator[Job]] = iter,
              report: BatchReport | None = None) -> BatchReport:
    """Every job in turn; a pair that fails (unreadable, wrong size, out of memory) is reported
    and the batch goes on. An output filesystem that is full, over quota or read-only stops
    it: the pairs after it are counted as not run. ``progress`` wraps the iteration (a
    progress bar). ``check_matcher`` runs first. ``report``: filled in as the batch goes (and
    returned), so that a caller that is interrupted (KeyboardInterrupt) still has what was
    done (``BatchReport.interrupted``); None: a new one.

    While the network matches a pair, one helper thread writes the previous pair's outputs and
    reads the next pair (``BatchPipeline``), so that a fast engine (a GPU) does not wait for the
    files. The report is filled in the jobs' order all the same, and a pair counts as written
    only once all its files are."""
    check_matcher(matcher, jobs, options)
    report = report if report is not None else BatchReport()
    report.failures += problems
    runs = [not (skip_existing and done(job)) for job in jobs]  # decided before any pair is written
    with BatchPipeline(matcher, jobs, runs, options, report) as pipeline:
        pipeline.read_ahead(0)
        for index, job in enumerate(progress(jobs)):
            if not runs[index] or report.stopped:
                pipeline.finish_writing()  # the previous pair's outcome first: the report stays in order
                (report.skipped if not runs[index] else report.not_run).append(job.pair.label)
                continue
            pair = pipeline.take_read(index)
            alone = not isinstance(pair, str) and needs_the_memory(matcher, pair, options)
            if alone:  # the helper's buffers are outside the memory rule: the last write ends first
                pipeline.finish_writing()
            else:
                pipeline.read_ahead(index + 1)
            failure = pair if isinstance(pair, str) else None
            if failure is None:
                given: list[str] = []
                try:
                    with pair_warnings(given):  # meanwhile the helper writes and reads
                        pred, seconds = match_prepared(matcher, pair, options)
                except Exception as exc:  # the pair fails alone, a bug too (Ctrl-C and SIGTERM are not Exceptions)
                    failure = pair_failure(exc)
                report.warn(job.pair.label, given)
            if alone:
                pipeline.read_ahead(index + 1)
            pipeline.finish_writing()
            if failure is not None:
                report.failures.append(f"{job.pair.label}: {failure}")
            elif report.stopped:  # the previous pair's write found the output storage full or read-only
                report.not_run.append(job.pair.label)
            else:
                pipeline.write(pair, pred, seconds)
    return report


#: Memory of the files beside a match in ``run_batch`` (the next pair's views coming in, the
#: last pair's outputs going out), in bytes per pixel of the input, which the memory rule leaves
#: out: writing the disparity, colour view, depth and point cloud peaked at 45 MB for a 540x960
#: pair and 504 MB for 2000x3000 (``tracemalloc``; about 87 bytes a pixel), and the next pair's
#: views take 6 (uint8) to 12 (uint16) more.
PIPELINE_BYTES_PER_PIXEL = 100


def pipeline_mb(height: int, width: int) -> float:
    """MB that reading and writing beside the match of an (H, W) input pair may take."""
    return PIPELINE_BYTES_PER_PIXEL * height * width / 2**20


def needs_the_memory(matcher: StereoMatcher, pair: PreparedPair, options: PairOptions) -> bool:
    """Whether ``pair``'s match, estimated, leaves no room for the files beside it
    (``pipeline_mb``) in the memory it may use: ``max_memory``, else what is available. False
    without an estimate (GPU providers) or a reading of the memory."""
    height, width = pair.left.shape[:2]
    need = matcher.pair_memory_mb(height, width, scale=options.scale, size=options.size, lr_check=options.lr_check)
    budget = matcher.memory_budget_mb()
    return need is not None and budget is not None and need + pipeline_mb(height, width) > budget


class BatchPipeline:
    """``run_batch``'s helper thread: it reads the next job that will run (``runs``) ahead of
    the network, and writes each matched pair's outputs, in the order they are given. Leaving
    the ``with`` block (an interrupt too) waits for the write under way and records it, and
    drops the reads not yet begun."""

    def __init__(self, matcher: StereoMatcher, jobs: list[Job], runs: list[bool], options: PairOptions,
                 report: BatchReport) -> None:
        self.jobs, self.runs, self.options, self.report, self.max_disp = jobs, runs, options, report, matcher.max_disp
        self.reads: dict[int, Future] = {}  # job index -> its PreparedPair
        self.writing: tuple[str, float, float, Future] | None = None  # label, matching seconds, scale, the write

    def __enter__(self) -> BatchPipeline:
        self.helper = ThreadPoolExecutor(max_workers=1, thread_name_prefix="icvp-batch-io")
        return self

    def __exit__(self, *exc_info: object) -> None:
        try:
            self.finish_writing()
        finally:
            self.helper.shutdown(wait=True, cancel_futures=True)

    def read_ahead(self, start: int) -> None:
        """Start reading the first job from index ``start`` on that will run."""
        index = next((i for i in range(start, len(self.jobs)) if self.runs[i]), None)
        if index is not None and index not in self.reads:
            self.reads[index] = self.helper.submit(prepare_pair, self.jobs[index], self.options)

    def take_read(self, index: int) -> PreparedPair | str:
        """Job ``index``'s read pair, or why it could not be read (one line)."""
        try:
            return self.reads.pop(index).result()  # read_ahead started it
        except Exception as exc:
            return pair_failure(exc)

    def write(self, pair: PreparedPair, pred: Prediction, seconds: float) -> None:
        """Start writing ``pair``'s outputs (after ``finish_writing``)."""
        future = self.helper.submit(write_outputs, pair, pred, self.options, self.max_disp)
        self.writing = (pair.job.pair.label, seconds, pred.scale, future)

    def finish_writing(self) -> None:
        """Wait for the write under way, if any, and record its outcome in the report. A wait
        that is interrupted (Ctrl-C) leaves the write to the next call (``__exit__``'s)."""
        if self.writing is None:
            return
        label, seconds, scale, future = self.writing
        try:
            future.result()
        except Exception as exc:
            self.writing = None
            self.report.failures.append(f"{label}: {pair_failure(exc)}")
            if isinstance(exc, OutputStorageError):
                self.report.stop(one_line(exc))
            return
        self.writing = None
        self.report.add_written(label, seconds, scale)


def check_color_video(path: Path, left: str, jobs: list[Job]) -> None:
    """UsageError or InputError, before any inference, unless ``path`` can take the colour
    video of the ``jobs`` (``write_color_video``): ``left`` is a batch (a video's frames, or a
    sequence of images in the planned order), and ``path`` is a video file that can be written
    (extension, encoder, folder: one that exists or can be made, see ``check_result_file``) and
    is no input or other output."""
    if not is_batch(left):
        raise UsageError(f"a colour video ({path}) is of a batch's pairs (a video's frames, folders or globs of "
                         "images), and one pair is given: give a .png or .jpg for its colour view")
    check_output_suffix(path, tuple(WRITTEN_VIDEO_CODECS), "colour video")
    check_result_file(path)
    key = path.resolve()
    inputs = {p for job in jobs for p in (job.pair.left, job.pair.right) if p is not None}  # a video's: once
    if key in {p.resolve() for p in inputs}:
        raise UsageError(f"the colour video {path} is an input video: refusing to overwrite it")
    for job in jobs:
        if key in {p.resolve() for p in job.outputs.paths()}:
            raise UsageError(f"{job.pair.label} would write {path}, which is given for the colour video")
    try:
        check_video_writable(path)
    except ImageError as exc:
        raise InputError(one_line(exc)) from None


def write_color_video(path: Path, jobs: list[Job], report: BatchReport, fps: float,
                      color_range: tuple[float, float], progress: Callable[[Iterable[Job]], Iterator[Job]] = iter,
                      skip_existing: bool = False) -> int | None:
    """The colour view (``io.colorize`` over ``color_range``, px) of every job's disparity, in
    the jobs' order, as one video at ``fps`` (``video.write_video``; atomically). Each disparity
    is read back from its file, so that pairs ``run_batch`` left there (skip_existing) are
    in it too; a pair that failed or was not run is a black frame, which keeps the video's
    timing. Returns the number of black frames; None where ``skip_existing`` left a video
    already there alone, since the batch matched no pair anew."""
    if skip_existing and not report.written and path.is_file() and path.stat().st_size > 0:
        return None
    have = set(report.written) | set(report.skipped)
    vmin, vmax = color_range

    def frames() -> Iterator[np.ndarray | None]:
        first = None
        for job in progress(jobs):
            if job.pair.label not in have:
                yield None
                continue
            disparity = read_disparity(job.outputs.disparity)
            first = first or (job.pair.label, disparity.shape)
            if disparity.shape != first[1]:
                raise ImageError(f"cannot write video {path}: the disparity of {job.pair.label} is "
                                 f"{disparity.shape[1]}x{disparity.shape[0]} and that of {first[0]} "
                                 f"{first[1][1]}x{first[1][0]}; a video's frames have one size: give a folder "
                                 "for the colour views")
            yield colorize(disparity, vmin, vmax)

    return write_video(path, frames(), fps)
