"""Shared CLI plumbing: one-line errors on stderr, non-zero exit, no tracebacks."""

from __future__ import annotations

import enum
import math
import os
import signal
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from typing import Annotated, NoReturn

import typer

from icvp_infer.backends import PRECISIONS
from icvp_infer.errors import unforeseen
from icvp_infer.runtime import AUTO, AUTO_SCALES, SCALE_RANGE

#: --precision of icvp-infer and icvp-eval (OpenVINO's; ONNX Runtime runs the graph's own).
Precision = enum.Enum("Precision", {p: p for p in PRECISIONS}, type=str)

#: The --help panel of the options that choose and tune the inference engine.
ENGINE_HELP_PANEL = "Engine and memory"
#: The engine options icvp-infer and icvp-eval share, declared once.
ProviderOption = Annotated[list[str] | None, typer.Option(
    "--provider", metavar="NAME", help="Provider in order of preference: openvino, cuda, tensorrt, cpu (ONNX Runtime "
                                       "CPU); repeatable. Default: CUDA if available, else OpenVINO, else ONNX Runtime "
                                       "CPU.", rich_help_panel=ENGINE_HELP_PANEL)]
PrecisionOption = Annotated[Precision, typer.Option(
    "--precision", help="OpenVINO precision: auto (bf16 where the CPU has native bf16, else int8 for a graph "
                        "calibrated for it, else f32), f32 (exact), bf16 or int8 (the 3D network's top level in int8).",
    rich_help_panel=ENGINE_HELP_PANEL)]
ThreadsOption = Annotated[int | None, typer.Option("--threads", min=1, metavar="N",
                                                   help="CPU threads (default: one per core).",
                                                   rich_help_panel=ENGINE_HELP_PANEL)]
#: --max-memory, parsed by ``max_memory_option``.
MaxMemoryOption = Annotated[str | None, typer.Option(
    "--max-memory", metavar="auto|MB",
    help="Default: a pair whose estimated peak memory does not fit the available memory fails with the scale to use. "
         "auto: downscale such pairs to fit (with a warning); N or NGB: the same within N MB.",
    rich_help_panel=ENGINE_HELP_PANEL)]


def max_memory_option(text: str | None) -> float | str | None:
    """--max-memory's value (None, "auto" or MB; ``parse_max_memory``), UsageError if malformed."""
    from icvp_infer.errors import UsageError
    from icvp_infer.memory import parse_max_memory

    try:
        return parse_max_memory(text)
    except ValueError as exc:
        raise UsageError(f"--{exc}") from None


#: ``--scale auto``'s scales, for the options' help.
AUTO_SCALES_TEXT = ", ".join(f"{scale:g}" for scale in AUTO_SCALES)


def scale_value(text: str) -> float | str:
    """--scale's value: ``auto`` (``runtime.AUTO``) or a factor within ``SCALE_RANGE``."""
    if text.strip().lower() == AUTO:
        return AUTO
    try:
        return number(*SCALE_RANGE)(text)
    except typer.BadParameter:
        raise typer.BadParameter(f"expected auto or a number from {SCALE_RANGE[0]:g} to {SCALE_RANGE[1]:g}, "
                                 f"got {text!r}") from None


def warnings_as_lines(program: str) -> None:
    """Show Python warnings as ``PROGRAM: warning: MESSAGE`` on stderr, without the source line."""
    warnings.showwarning = lambda message, *_, **__: typer.echo(f"{program}: warning: {message}", err=True)


def fail(program: str, message: str, code: int = 1) -> NoReturn:
    typer.echo(f"{program}: error: {message}", err=True)
    raise typer.Exit(code)


def number(minimum: float | None = None, maximum: float | None = None, *,
           above: bool = False) -> Callable[[str], float]:
    """A typer ``parser`` for a finite float option within [minimum, maximum] (``above``: the
    minimum itself excluded). Unlike typer's ``min``/``max`` it names ``nan`` and ``inf`` as
    what they are instead of as out of range."""
    if minimum is not None and maximum is not None:
        wanted = f"a number from {minimum:g} to {maximum:g}"
    elif minimum is not None:
        wanted = f"a number {'above' if above else 'of at least'} {minimum:g}"
    else:
        wanted = "a finite number"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        low = minimum is not None and (value <= minimum if above else value < minimum)
        if not math.isfinite(value) or low or (maximum is not None and value > maximum):
            raise typer.BadParameter(f"expected {wanted}, got {text!r}")
        return value

    return parse


#: Seconds between progress lines where stderr is not a terminal (a log file, a Slurm job).
PROGRESS_LINE_SECONDS = 60.0


def progress(program: str, label: str, verbose: bool = False, unit: str = "pair") -> Callable[[Iterable], Iterator]:
    """The progress of a loop over pairs (or another ``unit``), for ``run_batch``/``evaluate``:
    a bar on a terminal; in a log (stderr not a terminal), or with ``verbose``, a line
    ``PROGRAM: K of N pairs done, S s/pair, about T left`` every ``PROGRESS_LINE_SECONDS``
    (``verbose``: every pair)."""

    def bar(items: Iterable) -> Iterator:
        with typer.progressbar(items, label=label, file=sys.stderr) as shown:
            yield from shown

    def lines(items: Iterable) -> Iterator:
        total, start = len(items), time.monotonic()
        last = start
        for done, item in enumerate(items):
            now = time.monotonic()
            if done and (verbose or now - last >= PROGRESS_LINE_SECONDS):
                per_pair = (now - start) / done
                typer.echo(f"{program}: {done} of {total} {unit}s done, {per_pair:.2f} s/{unit}, about "
                           f"{_duration(per_pair * (total - done))} left", err=True)
                last = now
            yield item

    return lines if verbose or not sys.stderr.isatty() else bar


def _duration(seconds: float) -> str:
    """``45 s``, ``12 min``, ``3 h 05 min``."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    minutes = round(seconds / 60)
    return f"{minutes} min" if minutes < 90 else f"{minutes // 60} h {minutes % 60:02d} min"


#: Set to show the traceback of a failure no tool foresaw instead of its one line.
TRACEBACK_ENV = "ICVP_TRACEBACK"


#: What the ``export`` extra installs, which icvp-export (and icvp-bench's torch rows) need.
EXPORT_MODULES = ("torch", "onnx")


def missing_export_modules() -> list[str]:
    """The modules of the ``export`` extra that are not installed (none: an empty list)."""
    import importlib.util

    return [name for name in EXPORT_MODULES if importlib.util.find_spec(name) is None]


def export_extra_hint(*what: str) -> str:
    """``WHAT needs torch and onnx (the export extra): pip install "icvp-infer[export]"``, or
    '' when they are installed."""
    missing = missing_export_modules()
    if not missing:
        return ""
    return (f"{' and '.join(what)} need{'s' if len(what) == 1 else ''} {' and '.join(missing)} (the export extra): "
            "pip install \"icvp-infer[export]\"")


#: Distributions whose versions ``--version`` reports beside the package's (those installed).
ENGINE_DISTRIBUTIONS = ("onnxruntime", "onnxruntime-gpu", "openvino", "torch", "ray")


def version_line(program: str) -> str:
    """``icvp-infer 0.1.0 (Python 3.11.9; onnxruntime 1.22.0, openvino 2025.2.0)``: what a bug
    report needs, read from the installed distributions' metadata (nothing is imported)."""
    from importlib.metadata import PackageNotFoundError, version

    from icvp_infer import __version__

    found = []
    for name in ENGINE_DISTRIBUTIONS:
        try:
            found.append(f"{name} {version(name)}")
        except PackageNotFoundError:
            pass
    return f"{program} {__version__} (Python {sys.version.split()[0]}; {', '.join(found) or 'no engine installed'})"


def version_option(program: str):
    """An eager ``--version`` option for a command: prints ``version_line`` and exits 0."""

    def show(value: bool) -> None:
        if value:
            typer.echo(version_line(program))
            raise typer.Exit()

    return typer.Option("--version", callback=show, is_eager=True, help="Print the versions and exit.")


def make_app(help_text: str) -> typer.Typer:
    return typer.Typer(help=help_text, add_completion=False, pretty_exceptions_enable=False,
                       no_args_is_help=False, context_settings={"help_option_names": ["-h", "--help"]})


class Terminated(BaseException):
    """SIGTERM (a scheduler's preemption, ``kill``), raised in the main thread so that what is
    being written is cleaned up like on Ctrl-C (a BaseException: no ``except Exception`` eats it)."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


def run_app(app: typer.Typer, program: str) -> None:
    """Console-script entry: usage errors (bad option values, missing arguments) become one
    line on stderr with exit code 2 instead of a framed panel; Ctrl-C exits 130, SIGTERM 143
    (both leave no temporary file); any other exception is one line with exit code 1
    (``$ICVP_TRACEBACK`` set: its traceback)."""
    try:  # typer >= 0.20 vendors click; older releases depend on it
        from typer._click import exceptions as click_exceptions
    except ImportError:
        from click import exceptions as click_exceptions

    signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        code = app(standalone_mode=False)
    except click_exceptions.ClickException as exc:
        typer.echo(f"{program}: error: {exc.format_message()} (see {program} --help)", err=True)
        sys.exit(exc.exit_code)
    except Terminated:
        typer.echo(f"{program}: terminated", err=True)
        sys.exit(143)
    except (typer.Abort, KeyboardInterrupt):
        code = 130
    except Exception as exc:  # a failure no tool foresaw (a bug): still one line, the traceback on request
        if os.environ.get(TRACEBACK_ENV):
            raise
        typer.echo(f"{program}: error: {unforeseen(exc)} (set {TRACEBACK_ENV}=1 for the traceback)", err=True)
        sys.exit(1)
    if code == 130:  # typer turns Ctrl-C into exit code 130 without a word
        typer.echo(f"{program}: interrupted", err=True)
    sys.exit(code if isinstance(code, int) else 0)
