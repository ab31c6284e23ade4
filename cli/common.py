"""Shared CLI plumbing: one-line errors on stderr, non-zero exit, no tracebacks."""

from __future__ import annotations

import sys
from typing import NoReturn

import typer


def fail(program: str, message: str, code: int = 1) -> NoReturn:
    typer.echo(f"{program}: error: {message}", err=True)
    raise typer.Exit(code)


def one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def make_app(help_text: str) -> typer.Typer:
    return typer.Typer(help=help_text, add_completion=False, pretty_exceptions_enable=False,
                       no_args_is_help=False, context_settings={"help_option_names": ["-h", "--help"]})


def run_app(app: typer.Typer) -> None:
    """Entry point wrapper: Ctrl-C exits 130 without a traceback."""
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
