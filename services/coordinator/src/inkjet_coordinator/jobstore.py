"""The coordinator's jobs on disk, written as they happen, so a restart loses nothing.

Layout under the state directory (one directory per job, the same result layout as
``inkjet print`` plus the coordinator's bookkeeping)::

    jobs/<job-id>/state.json              status (queued, running, done, failed, cancelled),
                                          queue position, timestamps, failure reason, what
                                          a bridged layer waits for
    jobs/<job-id>/job.yaml                the validated job (inkjet.printing.results.write_job)
    jobs/<job-id>/<controller>/layer_NNN.npz
                                          heights (true), scan, pattern (pL), reference,
                                          seconds, iterations, converged — one per layer,
                                          written when the layer is printed
    jobs/<job-id>/dmpc/prices_NNN.npy     λ after the newest layer NNN (nodes × N): the warm
                                          start of the next; not part of the result
    jobs/<job-id>/metrics.json            when done (inkjet.printing.results.write_metrics)
    jobs/<job-id>/final_profile.png       when done

A layer counts as done once its layer file exists; a job that was running when the
coordinator stopped resumes at its first missing layer, from the stored scan, heights and
prices, so the resumed print is the one the uninterrupted print would have been.
"""

from __future__ import annotations

import itertools
import os
import shutil
import threading
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from inkjet.config import JobConfig, load_job
from inkjet.model.grid import Grid
from inkjet.plant.bitmaps import LevelBitmap
from inkjet.printing.closed_loop import LayerRecord, PrintRun
from inkjet.printing.results import (
    fit_fields,
    layer_file,
    read_layer,
    stored_fit,
    write_job,
    write_layer,
    write_metrics,
)
from inkjet.runtime.keys import DEFAULT_USER
from inkjet.runtime.messages import JobStatus
from pydantic import BaseModel


class JobState(BaseModel):
    """What state.json holds."""

    id: str
    name: str
    status: JobStatus = "queued"
    seq: int
    layers: int
    controllers: list[str]
    submitted: str
    started: str | None = None
    finished: str | None = None
    reason: str = ""
    waiting: str = ""  # while a printer bridge's scan is awaited: for which file, and why
    owner: str = DEFAULT_USER  # the user who submitted it (their certificate's name)
    request_id: str | None = None  # the submit request's own id, which a repeat answers to


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    with open(temporary, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


class JobStore:
    """All jobs under ``root``; every method is safe to call from any thread."""

    def __init__(self, root: Path) -> None:
        self.root = root / "jobs"
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._newest: tuple[str, str, int, dict[str, np.ndarray]] | None = None
        """The newest saved layer's maps (job, controller, layer, maps), so a preview of
        the running job reads no file: decompressing a 1000 × 1000 layer takes ~0.5 s."""
        self._errors: dict[tuple[str, str, int], dict[str, float]] = {}
        """Each layer's error figures by (job, controller, layer): a stored layer never
        changes, so each is computed once, from memory when saved, else from its file."""

    def directory(self, job_id: str) -> Path:
        return self.root / job_id

    def create(
        self,
        job: JobConfig,
        owner: str = DEFAULT_USER,
        status: JobStatus = "queued",
        request_id: str | None = None,
    ) -> JobState:
        """Store a validated job under a new id, owned by ``owner``, with ``status``."""
        with self._lock:
            seq = max((s.seq for s in self._all()), default=0) + 1
            name = job.name[:40] if job.name[0].isalnum() else f"job{job.name[:40]}"
            job_id = f"{name}-{seq:04d}-{uuid.uuid4().hex[:4]}"
            state = JobState(
                id=job_id,
                name=job.name,
                seq=seq,
                layers=job.part.layers,
                controllers=list(job.controllers),
                submitted=now(),
                owner=owner,
                status=status,
                request_id=request_id,
            )
            write_job(self.directory(job_id), job)
            self._write(state)
        return state

    def get(self, job_id: str) -> JobState | None:
        path = self.directory(job_id) / "state.json"
        with self._lock:
            return JobState.model_validate_json(path.read_bytes()) if path.is_file() else None

    def all(self) -> list[JobState]:
        with self._lock:
            return self._all()

    def _all(self) -> list[JobState]:
        states = [
            JobState.model_validate_json(p.read_bytes()) for p in self.root.glob("*/state.json")
        ]
        return sorted(states, key=lambda s: s.seq)

    def update(self, job_id: str, **changes: object) -> JobState:
        with self._lock:
            path = self.directory(job_id) / "state.json"
            state = JobState.model_validate_json(path.read_bytes()).model_copy(update=changes)
            self._write(state)
        return state

    def update_if(self, job_id: str, expected: str, **changes: object) -> JobState | None:
        """:meth:`update` if the job's status is still ``expected``; else None, nothing changed."""
        with self._lock:
            path = self.directory(job_id) / "state.json"
            if not path.is_file():
                return None
            state = JobState.model_validate_json(path.read_bytes())
            if state.status != expected:
                return None
            state = state.model_copy(update=changes)
            self._write(state)
        return state

    def discard_admitting(self, job_id: str) -> None:
        """Forget a job refused at admission (its folder holds only its job and state);
        one cancelled meanwhile stays, as the user was told."""
        with self._lock:
            path = self.directory(job_id) / "state.json"
            if path.is_file() and JobState.model_validate_json(path.read_bytes()).status == (
                "admitting"
            ):
                shutil.rmtree(self.directory(job_id), ignore_errors=True)

    def _write(self, state: JobState) -> None:
        _atomic_write(
            self.directory(state.id) / "state.json", state.model_dump_json(indent=2).encode()
        )

    def next_job(self) -> JobState | None:
        """A job to resume (one that was running) first, else the oldest queued one."""
        states = self.all()
        for status in ("running", "queued"):
            for state in states:
                if state.status == status:
                    return state
        return None

    def config(self, job_id: str) -> JobConfig:
        return load_job(self.directory(job_id) / "job.yaml")

    def layers_done(self, job_id: str, controller: str) -> int:
        directory = self.directory(job_id)
        return next(
            i for i in itertools.count() if not layer_file(directory, controller, i).is_file()
        )

    def save_layer(
        self,
        job_id: str,
        controller: str,
        record: LayerRecord,
        reference: np.ndarray,
        grid: Grid,
        prices: np.ndarray | None,
        bitmap: LevelBitmap | None = None,
    ) -> None:
        """Prices first: a layer file is the mark that the layer, warm start included, is done.

        Only the newest prices are kept (N values per node): once layer L's file is written,
        the warm start of layer L is no longer needed for a resume.
        """
        directory = self.directory(job_id)
        if prices is not None:
            _atomic_save(self.prices_file(job_id, record.layer), prices)
        write_layer(directory, controller, record, reference, grid, bitmap)
        self._errors[(job_id, controller, record.layer)] = error_figures(record.heights, reference)
        maps = {"heights": record.heights, "reference": reference, "pattern": record.pattern}
        self._newest = (
            job_id,
            controller,
            record.layer,
            {k: grid.to_map(v) for k, v in maps.items()},
        )
        if prices is not None and record.layer > 0:
            self.prices_file(job_id, record.layer - 1).unlink(missing_ok=True)

    def prices_file(self, job_id: str, layer: int) -> Path:
        return self.directory(job_id) / "dmpc" / f"prices_{layer:03d}.npy"

    def load_layer(self, job_id: str, controller: str, layer: int) -> LayerRecord:
        return read_layer(self.directory(job_id), controller, layer)

    def layer_maps(
        self, job_id: str, controller: str, layer: int, names: tuple[str, ...]
    ) -> dict[str, np.ndarray]:
        """Some of one layer's maps (ny, nx), read without the others (the newest saved
        layer's from memory)."""
        newest = self._newest
        if newest is not None and newest[:3] == (job_id, controller, layer):
            return {name: newest[3][name] for name in names}
        with np.load(layer_file(self.directory(job_id), controller, layer)) as data:
            return {name: data[name] for name in names}

    def layer_stats(self, job_id: str, controller: str) -> list[dict[str, object]]:
        """Per stored layer of ``controller``: its index, iterations, seconds, converged, its
        error figures (:func:`error_figures`) and, where known, the model's one-step error
        (µm and share of the layer)."""
        stats = []
        for layer in range(self.layers_done(job_id, controller)):
            with np.load(layer_file(self.directory(job_id), controller, layer)) as data:
                errors = self._errors.get((job_id, controller, layer))
                if errors is None:  # saved before this process started
                    errors = error_figures(data["heights"], data["reference"])
                    self._errors[(job_id, controller, layer)] = errors
                stats.append(
                    {
                        "controller": controller,
                        "layer": layer,
                        "iterations": int(data["iterations"]),
                        "seconds": float(data["seconds"]),
                        "converged": bool(data["converged"]),
                        **errors,
                        **fit_fields(stored_fit(data)),
                    }
                )
        return stats

    def load_prices(self, job_id: str, layer: int) -> np.ndarray:
        return np.load(self.prices_file(job_id, layer))

    def finish(
        self, job_id: str, runs: dict[str, PrintRun], grid: Grid
    ) -> dict[str, dict[str, Any]]:
        """Metrics and the final profile plot, as ``inkjet print`` writes them."""
        from inkjet.printing.plots import final_profile_figure

        directory = self.directory(job_id)
        final_profile_figure(runs, grid, directory / "final_profile.png")
        return write_metrics(directory, runs)

    def result_files(self, job_id: str) -> list[str]:
        """The job's files by relative path (what ``inkjet result`` gets): everything but
        temporary files and the warm-start prices, which are the coordinator's own state."""
        directory = self.directory(job_id)
        with self._lock:
            return [
                str(p.relative_to(directory))
                for p in sorted(directory.rglob("*"))
                if p.is_file() and not p.name.endswith(".tmp") and not p.name.startswith("prices_")
            ]

    def result_sizes(self, job_id: str) -> dict[str, int]:
        """:meth:`result_files` with their sizes in bytes: what a viewer says the result
        weighs, and fetches in parts of bounded size."""
        directory = self.directory(job_id)
        return {path: (directory / path).stat().st_size for path in self.result_files(job_id)}

    def read(self, job_id: str, path: str) -> bytes:
        """One of :meth:`result_files`."""
        with self._lock:
            return (self.directory(job_id) / path).read_bytes()


def error_figures(heights: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """RMS and largest absolute error of a layer's true heights against its reference (mm),
    over every cell: the figures of the metrics, for each layer rather than the final one
    (a preview's block means would understate both)."""
    error = heights - reference
    return {
        "rms_error_mm": float(np.sqrt(np.mean(error**2))),
        "max_abs_error_mm": float(np.abs(error).max()),
    }


def _atomic_save(path: Path, array: np.ndarray) -> None:
    """:func:`_atomic_write` of an .npy file, written straight from the array (no copy)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    with open(temporary, "wb") as f:
        np.save(f, array)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)
