"""The printer bridge: a plant that sends each layer to a real printer and waits for its scan.

Per layer, the bitmap of drop levels and its sidecar (:mod:`inkjet.plant.bitmaps`) go to
``<dir>/outbox/`` — written under ``<dir>/.partial/`` and renamed in, the PNG first, so a
sidecar in the outbox always has its image — and a note of the sending to ``<dir>/sent/``,
so a restarted bridge never sends a layer twice and knows how long it has waited. The scan
of that layer is then looked for in ``<dir>/inbox/`` under the layer's stem
(:meth:`Bridge.scan_names`). A good scan is moved to ``inbox/done/`` and handed on; a bad
one is moved to ``inbox/refused/`` beside a ``.reason.txt`` and the layer goes on waiting.
A scan cannot be another layer's: one that names another run or layer (its CSV header or
sidecar) is refused as mislabelled, and one written before its layer was sent is refused
as stale unless it names this run and layer (:meth:`Bridge.identity_refusal`).
Nothing is deleted. Everything the bridge knows is in these folders, so any number of
:class:`Bridge` objects on the same folder (a restarted plant-sim, a repeated query) agree.

The bridge has no true heights: the scan is the only measurement there is, so it stands for
them (``heights`` is the last accepted scan).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from inkjet.config import JobConfig
from inkjet.job import job_grid
from inkjet.model.grid import Grid
from inkjet.model.library import DropletLibrary
from inkjet.plant.bitmaps import LevelBitmap
from inkjet.plant.emulated import Plant
from inkjet.plant.scans import SUFFIXES, Scan, ScanError, on_grid, read, sidecar

log = logging.getLogger("inkjet.plant.bridge")

POLL_SECONDS = 0.02
"""How often the inbox is looked at while a layer waits."""


class Waiting(Exception):
    """The layer's scan has not come (or was refused); the message says which file is
    awaited and why the last one was not taken."""


def stem(run: str, layer: int) -> str:
    """The name every file of one layer of one print starts with."""
    return f"{run}_layer_{layer:03d}"


@dataclass
class Bridge:
    """The outbox/inbox folders of one print (``run``: job and controller)."""

    root: Path
    run: str
    grid: Grid
    bitmap: LevelBitmap
    timeout_s: float
    max_dropout: float

    @property
    def outbox(self) -> Path:
        return self.root / "outbox"

    @property
    def inbox(self) -> Path:
        return self.root / "inbox"

    def scan_names(self, layer: int) -> list[str]:
        return [f"{stem(self.run, layer)}_scan{suffix}" for suffix in SUFFIXES]

    def send(self, pattern: np.ndarray, layer: int) -> float:
        """Put the layer in the outbox unless it was sent before; when it was sent (epoch s)."""
        note = self._sent_note(layer)
        if note.is_file():
            return float(json.loads(note.read_text())["sent_epoch"])
        name = f"{stem(self.run, layer)}_levels.png"
        partial = self.root / ".partial" / name
        self.bitmap.write(partial, pattern, layer)
        self.outbox.mkdir(parents=True, exist_ok=True)
        self.inbox.mkdir(parents=True, exist_ok=True)  # where the printer puts the scan
        os.replace(partial, self.outbox / name)
        os.replace(sidecar(partial), sidecar(self.outbox / name))
        sent = time.time()
        note.parent.mkdir(parents=True, exist_ok=True)
        partial_note = partial.with_name(note.name)
        partial_note.write_text(json.dumps({"layer": layer, "sent_epoch": sent}))
        os.replace(partial_note, note)
        log.info("sent %s to %s", name, self.outbox)
        return sent

    def _sent_note(self, layer: int) -> Path:
        return self.root / "sent" / f"{stem(self.run, layer)}.json"

    def take(self, layer: int) -> np.ndarray | None:
        """The layer's scan on the grid (mm, by node), if a good one is in; refuse bad ones."""
        done = self.inbox / "done"
        for name in self.scan_names(layer):  # taken before: a repeated request gets it again
            if (done / name).is_file():
                return on_grid(read(done / name), self.grid, self.max_dropout, done / name)
        for name in self.scan_names(layer):
            path = self.inbox / name
            if not path.is_file() or (path.suffix != ".csv" and not sidecar(path).is_file()):
                continue  # a height map counts once its sidecar is in (said by waiting())
            try:
                scan = read(path)
                refusal = self.identity_refusal(path, scan, layer)
                if refusal:
                    self._refuse(path, f"{path.name}: {refusal}")
                    continue
                heights = on_grid(scan, self.grid, self.max_dropout, path.name)
            except (ScanError, OSError) as err:
                self._refuse(path, str(err))
                continue
            self._move(path, done)
            log.info("took %s for layer %d", name, layer)
            return heights
        return None

    def identity_refusal(self, path: Path, scan: Scan, layer: int) -> str:
        """Why ``scan`` (read from ``path``) cannot be layer ``layer``'s of this run, or "".

        Mislabelled: its header or sidecar names another run or layer. Stale: it was
        written before the layer was sent (by the folder's clock: its file times against the
        sent note's), and it does not name this run and layer, which would vouch for it.
        """
        if scan.run is not None and scan.run != self.run:
            return f"mislabelled: it says run {scan.run!r}, its name run {self.run!r}"
        if scan.layer is not None and scan.layer != layer:
            return f"mislabelled: it says layer {scan.layer}, its name layer {layer}"
        if scan.run == self.run and scan.layer == layer:
            return ""
        written = max(p.stat().st_mtime_ns for p in (path, sidecar(path)) if p.is_file())
        sent = self._sent_note(layer).stat().st_mtime_ns
        if written < sent:
            return (
                f"stale: written {(sent - written) / 1e9:.3f} s before layer {layer} was sent "
                "(a scan is written after its layer is sent, or names its run and layer)"
            )
        return ""

    def waiting(self, layer: int, sent: float) -> str:
        """Which file the layer waits for, why the last one (if any) was refused, and any
        height map that is in without its sidecar."""
        names = self.scan_names(layer)
        text = (
            f"layer {layer}: waiting for {self.inbox / names[0]} (or {', '.join(names[1:])} "
            "with a .json sidecar)"
        )
        for name in names[1:]:
            path = self.inbox / name
            if path.is_file() and not sidecar(path).is_file():
                text += (
                    f"; {name} is in without its sidecar {sidecar(path).name} (units, "
                    "pitch_mm): it is taken once that is there"
                )
        reasons = sorted(
            (self.inbox / "refused").glob(f"{stem(self.run, layer)}_scan*.reason.txt"),
            key=lambda p: p.stat().st_mtime,
        )
        if reasons:
            moved = reasons[-1].with_name(reasons[-1].name.removesuffix(".reason.txt"))
            text += (
                f"; the last one was refused, moved to {moved}: {reasons[-1].read_text().strip()}"
            )
        waited = time.time() - sent
        if waited > self.timeout_s:
            text += f"; no scan within plant.bridge.timeout_s = {self.timeout_s:g} s"
        return text

    def _refuse(self, path: Path, reason: str) -> None:
        refused = self.inbox / "refused"
        moved = self._move(path, refused)
        (refused / f"{moved.name}.reason.txt").write_text(reason + "\n")
        log.warning("refused %s: %s", path.name, reason)

    @staticmethod
    def _move(path: Path, folder: Path) -> Path:
        """Move a scan and its sidecar into ``folder``, never over an earlier file."""
        folder.mkdir(parents=True, exist_ok=True)
        target, n = folder / path.name, 1
        while target.exists():
            target, n = folder / f"{path.stem}.{n}{path.suffix}", n + 1
        if path.suffix != ".csv" and sidecar(path).is_file():
            os.replace(sidecar(path), sidecar(target))
        os.replace(path, target)
        return target


@dataclass
class BridgePlant:
    """A real printer behind a :class:`Bridge`, with the emulator's interface (:class:`Plant`)."""

    bridge: Bridge
    heights: np.ndarray
    _told: str = field(default="", repr=False)

    def print_layer(
        self, pattern: np.ndarray, layer: int, patience: float | None = None
    ) -> np.ndarray:
        """Send the layer, wait for its scan and return it; after ``patience`` seconds
        without one raise :class:`Waiting` (None: wait as long as it takes)."""
        sent = self.bridge.send(pattern, layer)
        deadline = None if patience is None else time.monotonic() + patience
        while True:
            heights = self.bridge.take(layer)
            if heights is not None:
                self.heights, self._told = heights, ""
                return heights.copy()
            status = self.bridge.waiting(layer, sent)
            if status != self._told:  # the plain wait first, then what went wrong, if anything
                log.log(logging.WARNING if self._told else logging.INFO, "%s", status)
                self._told = status
            if deadline is not None and time.monotonic() >= deadline:
                raise Waiting(status)
            time.sleep(POLL_SECONDS)


def make_plant(
    job: JobConfig, run: str, library: DropletLibrary | None = None
) -> Plant | BridgePlant:
    """The job's plant: the emulator, or the bridge to a printer for print ``run``."""
    if job.plant.kind == "sim":
        return Plant.from_job(job, library)
    config, grid = job.plant.bridge, job_grid(job)
    bitmap = LevelBitmap.of(job)
    assert config.dir is not None and bitmap is not None  # the job's validation makes sure
    bridge = Bridge(config.dir, run, grid, bitmap, config.timeout_s, config.max_dropout)
    return BridgePlant(bridge, np.zeros(grid.n))
