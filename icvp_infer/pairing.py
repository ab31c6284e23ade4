"""Pairing left and right images for a batch: two folders by exact file name, two globs by
what their wildcards stand for (``f??_left.png`` with ``f??_right.png``; ``mb/*/im0.png`` with
``mb/*/im1.png``), side-by-side images that hold both views, or the frames of videos, and the
output name of each pair. ``batch`` plans and runs the pairs.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from glob import glob
from pathlib import Path

from .errors import UsageError
from .io import IMAGE_EXTENSIONS
from .video import frame_count, is_video

GLOB_CHARS = "*?["


@dataclass(frozen=True)
class Pair:
    """A left and a right image file to match, and the name its outputs get. ``right`` None: the
    ``left`` file holds both views side by side, the left view in its left half. ``frame``: the
    pair is that frame (from 0) of the ``left`` and ``right`` videos."""

    left: Path
    right: Path | None
    name: str  # output stem, mirrors the left input; "SCENE/im0" for a glob over folders
    key: tuple[str, ...] = ()  # what a glob's wildcards stand for in the left path (pairs them)
    frame: int | None = None

    @property
    def label(self) -> str:
        """The pair in messages and reports: the left file, and the frame of a video."""
        return str(self.left) if self.frame is None else f"{self.left} frame {self.frame}"


def is_glob(text: str | os.PathLike[str]) -> bool:
    """A pattern (``*``, ``?``, ``[...]``) rather than a path: a path that exists is taken as it
    is even with glob characters in its name (``scene[1]/left.png``)."""
    return any(c in str(text) for c in GLOB_CHARS) and not Path(text).exists()


def is_batch(left: str) -> bool:
    """A folder, a glob or a video (one pair per frame) rather than one image file."""
    return Path(left).is_dir() or is_glob(left) or is_video(left)


def same_file(a: Path, b: Path) -> bool:
    """One file (or folder) under two names: the same path, a symlink or a hard link."""
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist
        return a.resolve() == b.resolve()


def glob_regex(pattern: str) -> re.Pattern[str]:
    """A regex matching what ``glob(pattern)`` matches, with one group per wildcard (``*``,
    ``?``, ``[...]``), so that left and right files pair by what their wildcards stand for."""
    out, i = [], 0
    while i < len(pattern):
        c = pattern[i]
        if c == "*":
            out.append("([^/]*)")
        elif c == "?":
            out.append("([^/])")
        elif c == "[" and (end := pattern.find("]", i + 2 if pattern[i + 1: i + 2] in ("!", "]") else i + 1)) > 0:
            body = pattern[i + 1: end]
            body = "^" + body[1:] if body.startswith("!") else body
            out.append("([" + body.replace("\\", "\\\\") + "])")
            i = end
        else:
            out.append(re.escape(c))
        i += 1
    return re.compile("^" + "".join(out) + "$")


def check_same_kind(left: str, right: str) -> None:
    """UsageError when one side is a folder and the other is not."""
    if Path(left).is_dir() != Path(right).is_dir():
        folder, other = (left, right) if Path(left).is_dir() else (right, left)
        raise UsageError(f"{folder} is a folder but {other} is not: give two folders, two globs or two images")


def find_pairs(left: str, right: str) -> tuple[list[Pair], list[str]]:
    """Pairs of image files from two folders (matched by file name) or two globs (matched by
    what the wildcards stand for). Returns (pairs, problems), problems naming left-only and
    right-only images."""
    check_same_kind(left, right)
    if Path(left).is_dir() and same_file(Path(left), Path(right)):
        raise UsageError(f"{left} and {right} are the same folder: each image would be matched with itself")
    if not Path(left).is_dir() and wildcard_count(left) != wildcard_count(right):
        raise UsageError(f"{left} and {right} have different wildcards: pairs match by what they stand for")
    lefts, rights = _images(left), _images(right)
    where = ((f"named {{name}} in {right}", f"named {{name}} in {left}") if Path(left).is_dir()
             else (f"for {right}", f"for {left}"))  # no {name}: the patterns say which
    root = _root(left)
    pairs = [Pair(path, rights[key], _output_stem(path, root), key if root else ()) for key, path in lefts.items()
             if key in rights]
    problems = [f"{path}: no right image " + where[0].format(name=path.name) for key, path in lefts.items()
                if key not in rights]
    problems += [f"{path}: no left image " + where[1].format(name=path.name) for key, path in rights.items()
                 if key not in lefts]
    if Path(left).is_dir() and not pairs and lefts and rights:
        problems[0] += _near_miss(left, right, list(lefts.values()), list(rights.values()))
    notes = [_no_images(pattern) for pattern, images in ((left, lefts), (right, rights)) if not images]
    return pairs, [note for note in notes if note] + problems


def find_side_by_side(images: str) -> tuple[list[Pair], list[str]]:
    """One pair per image file of a folder or a glob, each holding both views side by side
    (``Pair.right`` None), named as ``find_pairs`` names a left image. Returns (pairs,
    problems); the one problem is a folder or glob with entries but no image file."""
    found = _images(images)
    root = _root(images)
    pairs = [Pair(path, None, _output_stem(path, root), key if root else ()) for key, path in found.items()]
    note = "" if found else _no_images(images)
    return pairs, [note] if note else []


def find_frames(left: str, right: str | None, frames: slice = slice(None)) -> tuple[list[Pair], list[str]]:
    """One pair per frame of the ``left`` and ``right`` videos (``right`` None: of side-by-side
    frames) that ``frames`` selects by number (``video.parse_frames``), named by frame number
    (``000012``). Returns (pairs, problems); a problem names the selected frames of the longer
    video that the shorter lacks."""
    if right is not None and not is_video(right):
        raise UsageError(f"{left} is a video and {right} is not: give two videos, or one with --side-by-side")
    if right is not None and same_file(Path(left), Path(right)):
        raise UsageError(f"{left} is given as both the left and the right video")
    counts = [frame_count(path) for path in (left, right) if path is not None]
    n = min(counts)
    selected = range(max(counts))[frames]
    pairs = [Pair(Path(left), Path(right) if right else None, f"{k:06d}", frame=k) for k in selected if k < n]
    problems = []
    lacking = [k for k in selected if k >= n]
    if lacking:
        longer = left if counts[0] > n else right
        if len(lacking) == 1:
            extra = f"frame {lacking[0]} has"
        elif selected.step == 1:
            extra = f"frames {lacking[0]} to {lacking[-1]} have"
        else:
            extra = f"{len(lacking)} frames from {lacking[0]} to {lacking[-1]} have"
        problems.append(f"{longer}: {extra} no frame of the other video")
    return pairs, problems


def _images(pattern: str) -> dict[str | tuple[str, ...], Path]:
    """{pairing key: image file} of a folder (key: the file name) or a glob (key: what its
    wildcards stand for), sorted."""
    if Path(pattern).is_dir():
        return {p.name: p for p in sorted(Path(pattern).iterdir()) if _is_image_file(p)}
    return {key: path for key, path in glob_matches(pattern) if _is_image_file(path)}


def _root(pattern: str) -> str | None:
    """None for a folder (outputs are named by file stem), a glob's literal root otherwise."""
    return None if Path(pattern).is_dir() else _literal_root(pattern)


def _split_glob(pattern: str) -> tuple[Path, str]:
    """(the longest leading folder of ``pattern`` that exists as named, the rest). Such a
    folder is taken as it is even with ``[`` or ``*`` in its name (``run[2]/*.png``)."""
    parts = Path(pattern).parts
    for i in range(len(parts) - 1, 0, -1):
        if Path(*parts[:i]).is_dir():
            return Path(*parts[:i]), str(Path(*parts[i:]))
    return Path("."), pattern


def glob_matches(pattern: str) -> list[tuple[tuple[str, ...], Path]]:
    """(what the wildcards stand for, path) of every path ``pattern`` matches, sorted; the
    leading folders that exist as named are literal (``_split_glob``)."""
    base, rest = _split_glob(pattern)
    regex = glob_regex(rest)
    return [(m.groups(), base / p) for p in sorted(glob(rest, root_dir=base)) if (m := regex.match(p))]


def wildcard_count(pattern: str) -> int:
    """How many wildcards of ``pattern`` stand for something (its literal folders have none)."""
    return glob_regex(_split_glob(pattern)[1]).groups


def _literal_root(pattern: str) -> str:
    """The folder a glob starts from: its leading components without a wildcard, and folders
    that exist as named (``data/*/im0.png`` -> ``data``; ``f?_left.png`` -> ``.``)."""
    base, rest = _split_glob(pattern)
    parts = Path(rest).parts
    literal = next((i for i, part in enumerate(parts) if any(c in part for c in GLOB_CHARS)), len(parts) - 1)
    return str(base / Path(*parts[:literal])) if literal else str(base)


def _output_stem(path: Path, root: str | None) -> str:
    """A pair's output name: the left file's stem; for a glob, its path below the glob's
    literal root without the extension (``data/*/im0.png`` -> ``Adirondack/im0``), so that
    scenes in folders of their own (Middlebury, ETH3D) do not all write ``im0``."""
    if root is None:
        return path.stem
    return Path(os.path.relpath(path, root)).with_suffix("").as_posix()


def _no_images(pattern: str) -> str:
    """For a folder or glob with no image file: how many entries it has instead, or '' if none."""
    folder = Path(pattern).is_dir()
    n = len(list(Path(pattern).iterdir())) if folder else len(glob_matches(pattern))
    if not n:
        return ""
    return (f"{pattern} {'holds' if folder else 'matches'} {n} entr{'y' if n == 1 else 'ies'}, none an image "
            "file: " + ", ".join(IMAGE_EXTENSIONS))


def _is_image_file(path: Path) -> bool:
    """What a folder or a glob contributes to a batch: files with an image extension (a
    ``*`` also matches notes, earlier outputs and subfolders)."""
    return path.suffix.lower() in IMAGE_EXTENSIONS and path.is_file()


def _near_miss(left: str, right: str, lefts: list[Path], rights: list[Path]) -> str:
    """For two folders with no name in common: a hint when names differ only in extension
    (``a.png`` / ``a.jpg``) or in case (``a.png`` / ``A.png``), else nothing."""
    by_stem = {p.stem: p for p in rights}
    by_lower = {p.name.lower(): p for p in rights}
    for path in lefts:
        if path.stem in by_stem:
            other = by_stem[path.stem]
            globs = f"'{Path(left) / ('*' + path.suffix)}' '{Path(right) / ('*' + other.suffix)}'"
            return (f"; {right} has {other.name}: folders pair by exact file name, globs such as {globs} by what * "
                    "stands for")
        if path.name.lower() in by_lower:
            return f"; {right} has {by_lower[path.name.lower()].name}: file names pair exactly, case included"
    return ""
