"""The coordinator service: a queue of jobs, each printed layer by layer on the cluster.

For every layer of a job: build the QP data from the last scan, solve it on the region
workers (:class:`DistributedSolver`), send the droplet pattern to the plant-sim, store what
came back, publish progress. Jobs run one at a time in submission order; everything is on
disk (:mod:`inkjet_coordinator.jobstore`) before the next step, so a restarted coordinator picks
up queued jobs and resumes a running one at its first missing layer.
"""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import zenoh
from inkjet.calibration.fit import Adaptation, Parameters, refitted
from inkjet.mpc.job_model import ControlModel, build_control_model
from inkjet.plant.bitmaps import LevelBitmap
from inkjet.printing.closed_loop import PrintRun, scanned
from inkjet.printing.controllers import OpenLoop
from inkjet.runtime.keys import Keys
from inkjet.runtime.messages import JobStatus, Kind, ProgressBody
from inkjet.runtime.session import SessionSettings, close, open_session, publish
from inkjet.runtime.wire import Message
from pydantic import Field

from inkjet_coordinator.api import Admission, CoordinatorApi
from inkjet_coordinator.jobstore import JobState, JobStore, now
from inkjet_coordinator.membership import Membership
from inkjet_coordinator.plant_client import PlantClient, PlantError
from inkjet_coordinator.solver import COORDINATOR, DistributedSolver, Event, JobCancelled, JobFailed

log = logging.getLogger("inkjet.coordinator")


class CoordinatorSettings(SessionSettings):
    """Coordinator settings (flags or INKJET_* variables)."""

    certificate_role: ClassVar[str] = "coordinator"

    state_dir: Path = Field(
        Path(".inkjet/coordinator"),
        description="Where jobs, their layers and results are stored (env INKJET_STATE_DIR)",
    )
    stall_seconds: float = Field(
        120.0,
        gt=0,
        description="Restart a layer's solve when no worker message arrives for this long",
    )
    plant_timeout: float = Field(
        600.0,
        gt=0,
        description="Seconds to wait for the plant-sim to print one layer before asking again",
    )
    worker_memory_gb: float = Field(
        6.0,
        gt=0,
        description="Memory each region worker may use (GB); a job whose estimate per worker "
        "exceeds it is refused at submit",
    )
    max_nodes: int = Field(
        60_000_000, ge=4, description="Largest grid (nx · ny) a submitted job may have"
    )
    max_queued: int = Field(
        100, ge=1, description="Jobs that may wait in the queue; more are refused at submit"
    )


class JobRunner:
    """Runs queued jobs one at a time, in the calling thread."""

    def __init__(
        self, session: zenoh.Session, settings: CoordinatorSettings, store: JobStore
    ) -> None:
        self.session, self.settings, self.store = session, settings, store
        self.keys: Keys = settings.keys
        self.events: queue.Queue[Event] = queue.Queue()
        self.membership = Membership(session, self.keys, self.events.put)
        self.plant = PlantClient(session, self.keys, settings.plant_timeout, settings.limits)
        self.stopping = threading.Event()
        self.wakeup = threading.Event()
        self.current: str | None = None
        self.solver: DistributedSolver | None = None
        self._cancel = threading.Event()

    def stop(self) -> None:
        """Leave the running job as running (it resumes on restart) and return soon."""
        self.stopping.set()
        self.wakeup.set()
        self.plant.cancel()

    def cancel(self, job_id: str) -> bool:
        """Cancel the running job if it is ``job_id``."""
        if self.current != job_id:
            return False
        self._cancel.set()
        self.plant.cancel()
        return True

    def assignment(self) -> dict[int, str]:
        solver = self.solver
        return dict(solver.assignment) if solver else {}

    def aborted(self) -> bool:
        return self.stopping.is_set() or self._cancel.is_set()

    def run(self) -> None:
        while not self.stopping.is_set():
            state = self.store.next_job()
            if state is None:
                self.wakeup.wait(1.0)
                self.wakeup.clear()
                continue
            self.run_job(state)
        self.membership.close()

    def run_job(self, state: JobState) -> None:
        """Print every controller of the job; set its final status unless stopping."""
        resumed = state.status == "running"
        self.current, self._cancel = state.id, threading.Event()
        latest = self.store.get(state.id)
        if latest is None or latest.status != state.status:  # cancelled just now
            self.current = None
            return
        state = self.store.update(state.id, status="running", started=state.started or now())
        log.info("job %s: %s", state.id, "resuming" if resumed else "starting")
        self.progress(state, "running", "resumed" if resumed else "started")
        try:
            config = self.store.config(state.id)
            model = build_control_model(config)
            runs = {
                c: self._print(state, config.model_dump(mode="json"), model, c)
                for c in state.controllers
            }
            self.store.finish(state.id, runs, model.grid)
            self._finish(state, "done", "")
        except (JobCancelled, InterruptedError):
            if self.stopping.is_set():
                log.info("job %s: stopping; it resumes when the coordinator restarts", state.id)
            else:
                self._finish(state, "cancelled", "cancelled on request")
        except (JobFailed, PlantError, ValueError, OSError) as err:
            log.error("job %s failed: %s", state.id, err)
            self._finish(state, "failed", str(err))
        except Exception as err:  # a bug fails this job, not the service and the queue
            log.exception("job %s failed unexpectedly", state.id)
            self._finish(state, "failed", f"internal error: {err!r}")
        finally:
            self.current = None

    def _finish(self, state: JobState, status: JobStatus, reason: str) -> None:
        state = self.store.update(
            state.id, status=status, finished=now(), reason=reason, waiting=""
        )
        log.info("job %s %s%s", state.id, status, f": {reason}" if reason else "")
        self.progress(state, status, reason)

    def _print(
        self, state: JobState, config: dict[str, Any], model: ControlModel, controller: str
    ) -> PrintRun:
        """All layers of one controller, from the first one not on disk."""
        layers, n = state.layers, model.grid.n
        done = self.store.layers_done(state.id, controller)
        records = [self.store.load_layer(state.id, controller, i) for i in range(done)]
        heights = records[-1].heights if records else np.zeros(n)
        measured = records[-1].scan if records else heights.copy()
        records = [r.without_maps() for r in records[:-1]] + records[-1:]
        self.solver = None
        adaptation = None
        if model.job.model.adapt and controller == "dmpc":  # on from the newest fit stored
            fitted = records[-1].adapted if records else None
            model = refitted(model, Parameters.of_settings(fitted)) if fitted else model
            adaptation = Adaptation.of_model(model)
        if controller == "dmpc":
            prices = self.store.load_prices(state.id, done - 1) if done else None
            self.solver = DistributedSolver(
                self.session,
                self.keys,
                state.id,
                config,
                model,
                self.membership.live,
                self.events,
                self.aborted,
                prices,
                self.settings.stall_seconds,
                self.settings.limits,
            )
        bitmap = LevelBitmap.of(model.job)  # printer-ready layers, with drop levels
        try:
            for layer in range(done, layers):
                plan = (self.solver or OpenLoop(model)).plan(measured, layer)
                before = measured
                heights, measured = self.plant.print_layer(
                    state.id,
                    config,
                    controller,
                    layer,
                    plan.pattern,
                    heights,
                    self.aborted,
                    lambda status: self._waiting(state, status),
                )
                self._waiting(state, "")
                if heights.shape != (n,) or measured.shape != (n,):
                    raise PlantError(f"the plant replied with maps of shape {heights.shape}")
                adapting = adaptation if self.solver is not None else None
                record, model = scanned(model, adapting, layer, plan, before, heights, measured)
                if adapting is not None and self.solver is not None:
                    self.solver.remodel(model)
                self.store.save_layer(
                    state.id,
                    controller,
                    record,
                    model.reference(layer + 1),
                    model.grid,
                    self.solver.prices if self.solver else None,
                    bitmap,
                )
                if records:  # its maps are on disk: keep the newest layer's only
                    records[-1] = records[-1].without_maps()
                records.append(record)
                self.progress(
                    state,
                    "running",
                    f"{controller} layer {layer + 1}/{layers}: "
                    f"{plan.iterations} iterations, {plan.seconds:.2f} s",
                    plan.iterations,
                    plan.seconds,
                    self.solver.last.price_changes if self.solver and self.solver.last else [],
                )
        finally:
            if self.solver is not None:
                self.solver.close()
                self.solver = None
        return PrintRun(controller, model.reference(layers), records)

    def _waiting(self, state: JobState, status: str) -> None:
        """Keep what a bridged layer waits for in the job's status ("" once it came)."""
        stored = self.store.get(state.id)
        if stored is None or stored.waiting == status:
            return
        self.store.update(state.id, waiting=status)
        if status:
            log.info("job %s: %s", state.id, status)
            self.progress(state, "running", status)

    def progress(
        self,
        state: JobState,
        status: JobStatus,
        message: str,
        iterations: int = 0,
        seconds: float = 0.0,
        price_changes: list[float] | None = None,
    ) -> None:
        """Publish the job's progress: every change of its status, and every layer."""
        done = sum(self.store.layers_done(state.id, c) for c in state.controllers)
        publish(
            self.session,
            self.keys.progress(state.id),
            Message(
                Kind.PROGRESS,
                job=state.id,
                sender=COORDINATOR,
                body=ProgressBody(
                    status=status,
                    layers_done=done,
                    layers=state.layers * len(state.controllers),
                    iterations=iterations,
                    seconds=seconds,
                    message=message,
                    price_changes=price_changes or [],
                ),
            ),
        )


def serve(settings: CoordinatorSettings, stop: threading.Event) -> None:
    """Run the coordinator until ``stop``: API, liveliness token, job loop; then close."""
    session = open_session(settings, COORDINATOR)
    try:
        store = JobStore(settings.state_dir)
        runner = JobRunner(session, settings, store)
        admission = Admission(settings.worker_memory_gb, settings.max_nodes, settings.max_queued)
        api = CoordinatorApi(session, settings, store, runner, admission)
        token = session.liveliness().declare_token(settings.keys.coordinator_alive)

        def stop_runner() -> None:
            stop.wait()
            runner.stop()

        threading.Thread(target=stop_runner, daemon=True).start()
        log.info("coordinator ready: %d jobs on disk in %s", len(store.all()), store.root)
        try:
            runner.run()
        finally:
            token.undeclare()
            api.close()
    finally:
        close(session, COORDINATOR)
