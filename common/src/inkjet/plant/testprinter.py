"""A test printer for the printer bridge: prints the outbox's layers with the emulator.

It stands where a lab's printer and scanner would: it watches ``<dir>/outbox/`` for layers
(a ``*_levels.json`` sidecar beside its PNG, :mod:`inkjet.plant.bitmaps`), prints each with the
same emulated printer and scanner as the plant-sim (:class:`inkjet.plant.emulated.Plant`, the
job's seed, so the same droplets and scanner noise), writes the scan to ``<dir>/inbox/`` in
the CSV export (or a height map with a sidecar, :mod:`inkjet.plant.scans`) and moves the layer to
``outbox/printed/``. A bridged print then equals the plant-sim's print of the same job.

Like a real part, each print's height map lives in the printer: this one keeps it in memory,
one per print (the files' ``<run>`` prefix), so it must run from a print's first layer on.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from inkjet.config import JobConfig
from inkjet.job import build_library, job_grid
from inkjet.plant.bitmaps import volumes
from inkjet.plant.bridge import POLL_SECONDS
from inkjet.plant.emulated import Plant
from inkjet.plant.scans import from_grid, write_array, write_csv

log = logging.getLogger("inkjet.plant.testprinter")

LAYER = re.compile(r"(?P<run>.+)_layer_(?P<layer>\d{3,})_levels\.json")
FORMATS = {"csv": ".csv", "npy": ".npy", "tiff": ".tif"}


@dataclass
class TestPrinter:
    """Prints every complete layer found in ``root/outbox`` and scans it into ``root/inbox``."""

    __test__ = False  # not a test case, whatever its name

    root: Path
    job: JobConfig
    scan_format: str = "csv"
    plants: dict[str, Plant] = field(default_factory=dict)
    printed: dict[str, int] = field(default_factory=dict)  # layers printed, by print
    print_seconds: list[float] = field(default_factory=list)
    """What the emulator took per layer printed: the printer's own time, apart from the files'."""

    def __post_init__(self) -> None:
        if self.scan_format not in FORMATS:
            raise ValueError(f"scan format must be one of {', '.join(FORMATS)}")
        self.library = build_library(self.job)
        self.grid = job_grid(self.job)

    def step(self) -> int:
        """Print what is in the outbox now, in layer order; how many layers were printed."""
        outbox = self.root / "outbox"
        found = [(m, p) for p in outbox.glob("*_levels.json") if (m := LAYER.fullmatch(p.name))]
        found.sort(key=lambda item: (item[0]["run"], int(item[0]["layer"])))
        for match, sidecar in found:
            png = sidecar.with_suffix(".png")
            try:
                self._print(match["run"], int(match["layer"]), png)
            except (ValueError, OSError) as err:
                log.error("%s: cannot print it (%s); set aside", png.name, err)
                self._set_aside(png, "skipped")
        return len(found)

    def _print(self, run: str, layer: int, png: Path) -> None:
        expected = self.printed.get(run, 0)
        if layer != expected:
            log.error(
                "%s: layer %d of %s, but this printer has printed %d of its layers; set aside",
                png.name,
                layer,
                run,
                expected,
            )
            self._set_aside(png, "skipped")
            return
        plant = self.plants.setdefault(run, Plant.from_job(self.job, self.library))
        pattern = volumes(png).ravel()
        start = time.perf_counter()
        scan = plant.print_layer(pattern, layer)
        self.print_seconds.append(time.perf_counter() - start)
        name = f"{run}_layer_{layer:03d}_scan{FORMATS[self.scan_format]}"
        path = self.root / "inbox" / name
        scanned = replace(from_grid(scan, self.grid), run=run, layer=layer)  # what it is of
        if self.scan_format == "csv":
            write_csv(path, scanned)
        else:
            write_array(path, scanned)
        self.printed[run] = layer + 1
        self._set_aside(png, "printed")
        log.info("printed %s in %.2f s, scan in %s", png.name, self.print_seconds[-1], path)

    @staticmethod
    def _set_aside(png: Path, folder: str) -> None:
        target = png.parent / folder
        target.mkdir(exist_ok=True)
        for path in (png, png.with_suffix(".json")):
            if path.exists():
                os.replace(path, target / path.name)

    def run(self, stop: threading.Event) -> None:
        """Print layers as they come until ``stop``."""
        log.info("test printer watching %s", self.root / "outbox")
        while not stop.is_set():
            if not self.step():
                stop.wait(POLL_SECONDS)
