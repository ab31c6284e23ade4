"""The runtime's error types (each message is one line), the one-line form of any exception, and
the warnings about one pair, named after it where a run matches many."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field


class ModelError(ValueError):
    """A file that is not an ONNX model, or not an ICVP graph."""


class ProviderUnavailableError(RuntimeError):
    """A requested execution provider is not available (strict mode)."""


class InputError(ValueError):
    """Images that cannot be matched (size mismatch, bad shape)."""


class UsageError(InputError):
    """A bad option value or combination (exit code 2 on the command line)."""


class MemoryLimitError(InputError):
    """A pair whose estimated peak memory does not fit what the process may use."""


class PairWarning(RuntimeWarning):
    """A warning about one pair's views or its match (views given the wrong way round or whose
    rows disagree, disparities beyond the model's reach, a downscale to fit the memory, the views' bit depth,
    colour or value range): a run of many pairs names the pair it is about (``pair_warnings``)."""


class ImageError(ValueError):
    """An image or disparity file that cannot be read or written."""


class OutputStorageError(ImageError):
    """An output that cannot be written because its filesystem is full, over quota or
    read-only: every later output there would fail the same way, so a batch stops."""


#: What fails one pair of a batch or an evaluation (the others go on): unreadable or mismatched
#: input, an engine's failure, too little memory; ``OutputStorageError`` among them stops a batch.
PAIR_ERRORS = (OSError, ValueError, MemoryError, RuntimeError)


def one_line(exc: BaseException) -> str:
    """The first line of an exception's message, or its type name when it has none; an OS
    error as ``FILE: what went wrong``."""
    if isinstance(exc, OSError) and exc.strerror:  # not "[Errno 36] File name too long: '...'"
        name = exc.filename
        if name is None:
            return exc.strerror
        return f"{os.fsdecode(name) if isinstance(name, (str, bytes, os.PathLike)) else name}: {exc.strerror}"
    text = [line for line in str(exc).strip().splitlines() if line.strip()]
    if not text:
        return type(exc).__name__
    return text[0]


def pair_failure(exc: Exception) -> str:
    """Why one pair of a batch or an evaluation failed, in one line: a foreseen error
    (``PAIR_ERRORS``) as its message, any other (a bug) as ``internal error: TYPE: message``. Either
    fails that pair alone: the local batch, the Ray batch and ``icvp-eval`` go on past it."""
    return one_line(exc) if isinstance(exc, PAIR_ERRORS) else f"internal error: {unforeseen(exc)}"


def unforeseen(exc: BaseException) -> str:
    """The one line of an exception no handler expected (a bug): its type, then its message,
    as ``KeyError: 'right'``."""
    return f"{type(exc).__name__}: {one_line(exc)}"


@contextmanager
def pair_warnings(into: list[str]) -> Iterator[None]:
    """Record the messages of the ``PairWarning`` s given inside the block in ``into``, in order,
    instead of showing them, so that a run of many pairs can name the pair (``PairWarningLog``);
    other warnings are shown as usual when the block ends, a failing block's too. Python's warning
    filters are one state per process: blocks must not overlap (a batch's matches run one at a
    time), and a warning another thread gives meanwhile is caught too, so only the matching thread
    gives ``PairWarning`` s."""
    caught: list[warnings.WarningMessage] = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            yield
    finally:
        for warning in caught:
            if issubclass(warning.category, PairWarning):
                into.append(str(warning.message))
            else:
                warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno,
                                       source=warning.source)


@dataclass
class PairWarningLog:
    """The ``PairWarning`` s of a run's pairs (a batch, an evaluation): each message shown once,
    ``LABEL: message`` named after the first pair that gave it, and every pair's own."""

    shown: list[str] = field(default_factory=list)  # "LABEL: message", in the order shown
    by_pair: dict[str, list[str]] = field(default_factory=dict)  # label -> all the messages it gave
    _given: set[str] = field(default_factory=set, init=False, repr=False)  # the messages in ``shown``

    def add(self, label: str, messages: Iterable[str]) -> None:
        """One pair's messages (``pair_warnings``): kept for it, and each not given for an earlier
        pair shown as a ``PairWarning``."""
        for message in messages:
            self.by_pair.setdefault(label, []).append(message)
            if message not in self._given:
                self._given.add(message)
                self.shown.append(f"{label}: {message}")
                warnings.warn(self.shown[-1], PairWarning, stacklevel=3)
