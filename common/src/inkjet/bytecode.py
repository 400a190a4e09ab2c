"""Compile the environment's Python bytecode once, with a progress bar: ``make setup`` runs it.

Every process of a cluster imports numpy, scipy, pydantic, Zenoh and this package; where
``PYTHONDONTWRITEBYTECODE`` is set, each would compile those imports from source at every
start (1–2 s of CPU apiece). Compiled here once, they load from ``__pycache__`` instead.
The packages' own test suites are left out: nothing imports them.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import py_compile
import re
import sys
import sysconfig
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

SKIPPED = re.compile(r"[/\\](tests?|testing)[/\\]")
CHUNK = 64


def sources(roots: list[Path]) -> list[Path]:
    """The ``.py`` files under ``roots`` whose bytecode is missing or older than they are."""
    found = []
    for root in roots:
        for path in root.rglob("*.py"):
            if SKIPPED.search(str(path)):
                continue
            cached = Path(importlib.util.cache_from_source(str(path)))
            if not cached.is_file() or cached.stat().st_mtime < path.stat().st_mtime:
                found.append(path)
    return found


def _compile(paths: list[Path]) -> int:
    for path in paths:  # a file that does not compile is not imported either
        with contextlib.suppress(py_compile.PyCompileError, OSError, UnicodeDecodeError):
            py_compile.compile(str(path), doraise=True)
    return len(paths)


def main() -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    roots = [Path(sysconfig.get_paths()["purelib"]), *map(Path, sys.argv[1:])]
    todo = sources(roots)
    if not todo:
        return
    chunks = [todo[i : i + CHUNK] for i in range(0, len(todo), CHUNK)]
    columns = ("{task.description}", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns) as progress, ProcessPoolExecutor(os.cpu_count()) as pool:
        task = progress.add_task("compiling bytecode (once)", total=len(todo))
        for done in pool.map(_compile, chunks):
            progress.advance(task, done)


if __name__ == "__main__":
    main()
