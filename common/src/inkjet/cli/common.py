"""What every ``inkjet`` command shares: the console, the error path and the progress bar.

Messages go to stderr so that what a command prints on stdout (a job id, a table, YAML)
can be piped; a user's mistake ends in one red line and exit code 2, never a traceback.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:  # rich is loaded when something is printed, not for --help
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table


def command_group(**options: Any) -> typer.Typer:
    """A group of commands whose --help is click's plain text: drawn in milliseconds, where
    rich's panels take a tenth of a second (and rich itself as long again to load)."""
    return typer.Typer(rich_markup_mode=None, **options)


@cache
def stderr_console() -> Console:
    from rich.console import Console

    return Console(stderr=True)


class _Console:
    """:func:`stderr_console`, made on its first use."""

    def __getattr__(self, name: str) -> Any:
        return getattr(stderr_console(), name)


console = _Console()

LOCAL_CLUSTER = Path(".inkjet")
"""Where `inkjet cluster up` records the local cluster, its certificates and its logs."""

USER_ERRORS: tuple[type[Exception], ...] = (ValueError, OSError)
"""What a bad job file (a ConfigError is a ValueError), option or path raises: reported, not
a traceback."""


def fail(message: str, code: int = 2) -> typer.Exit:
    """Report ``message`` and return the exit to raise (``raise fail(...) from None``)."""
    from rich.markup import escape

    # "[x, y]" is text; soft wrap: a command in the message is never cut by a line break
    console.print(f"[red]error:[/red] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


@contextmanager
def reported(*errors: type[Exception], prefix: str = "") -> Iterator[None]:
    """Turn ``errors`` (default: the user's mistakes) raised inside into :func:`fail`."""
    caught = errors or USER_ERRORS
    try:
        yield
    except typer.Exit:  # click's Exit is a RuntimeError: let it through
        raise
    except caught as err:
        raise fail(f"{prefix}{err}") from None


def progress_bar() -> Progress:
    """A bar per task: description, bar, done/total, a status line and the time so far."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        console=stderr_console(),
    )


def print_table(table: Table) -> None:
    """A table on stdout, where a script reads it, unlike the messages on stderr."""
    from rich.console import Console

    Console().print(table)
