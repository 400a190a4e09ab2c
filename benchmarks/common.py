"""Shared helpers of the benchmarks: the default job at a size, and a run under a time budget."""

from __future__ import annotations

import multiprocessing
import os
import platform
import queue
from collections.abc import Callable
from datetime import date
from typing import Any

from inkjet.config import JobConfig
from inkjet.printing.reproduce import cell_job


def job_at(size: int, horizon: int = 5, precision: str = "float64") -> JobConfig:
    """The paper's T-shape job on size × size nodes with DMPC, as the reproduction runs it,
    its sweeps in ``precision`` (``controller.sweep_precision``, left out at float64: a
    revision from before the setting builds the same job)."""
    job = cell_job(size, "dmpc", horizon, seed=0)
    if precision == "float64":
        return job
    controller = job.controller.model_copy(update={"sweep_precision": precision})
    return job.model_copy(update={"controller": controller})


def machine_line() -> str:
    return (
        f"{date.today().isoformat()}, {platform.node()} ({platform.machine()}, "
        f"{os.cpu_count()} cores), Python {platform.python_version()}"
    )


def _child(function: Callable[..., Any], args: tuple, results: multiprocessing.Queue) -> None:
    results.put(function(*args))


def within_budget(function: Callable[..., Any], args: tuple, seconds: float) -> Any | None:
    """``function(*args)`` in a spawned process; None if it takes longer than ``seconds``."""
    context = multiprocessing.get_context("spawn")
    results: multiprocessing.Queue = context.Queue()
    process = context.Process(target=_child, args=(function, args, results))
    process.start()
    try:
        return results.get(timeout=seconds)
    except queue.Empty:
        process.terminate()
        return None
    finally:
        process.join()
