"""The production tray, measured on real tiles: per-iteration time, iterations, s per layer.

The tray is 490 × 390 mm at 600 × 300 dpi (11,575 × 4,606 nodes, pitch 0.0423 × 0.0847 mm),
DMPC with N = 5, K = 0.1, raster path, 128 × 64 regions. It cannot be solved whole on this
machine, so the script measures what a layer is made of:

1. **the plan**: the tray's ControlModel, its chained halo, and the tiling the coordinator
   picks for W workers (tile size, halo per side, largest tile with its halo), and the cost of
   the exchange plan of all 8,192 regions;
2. **one real tile**: an interior tile of the tiling (8 neighbours) in a real region worker
   process (:class:`RegionWorker`, timed) that builds the tray's model, the exchange plan
   and its own share from the coordinator's assignment, exactly as on a cluster. Its
   traffic goes through a Zenoh router on loopback, without shared memory (as between
   hosts), optionally through a TCP relay that delays the tile's link each way. The
   neighbours and the coordinator are stand-ins in this process that read the tile's sums
   and exports. The neighbours publish their gradient exports of iteration s (every
   neighbour region the tile reads, of the plan's shapes, encoded ahead) when the tile's
   first export of iteration s arrives (``--neighbours lockstep``: on a cluster the 8
   neighbours finish iteration s with the tile and publish their exports while it
   publishes its own), or only once its sums have arrived (``after-sums``: the stand-ins'
   serial publishing then adds to the tile's wait, an upper bound); the coordinator sends
   its step γ^s when the sums arrive. Both cross the tile's link once on the way out and
   once back (k = 2), as on a cluster with the coordinator beside the router;
3. **the iterations a layer takes**: closed-loop DMPC prints of the T-shape on square node
   grids of the tray's pitch and settings (one process), warm-started from layer to layer;
4. **the projection**: s per layer = iterations × per-iteration time, against the 5 s goal,
   and the scaling model (docs/scaling.md) against the measured figures.

::

    uv run python benchmarks/bench_tray.py                          # everything, about 2.5 min
    uv run python benchmarks/bench_tray.py --sizes 200 400 --layers 4
    uv run python benchmarks/bench_tray.py --tile-workers 128 --latencies 0 0.1 --sizes
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TRAY = {"nx": 11575, "ny": 4606, "pitch_mm": [0.0423, 0.0847]}
GOAL_SECONDS = 5.0
WORKER_ID = "tray-tile"
NAMESPACE = "tray"
MEMORY_LIMIT_GB = 4.0


def tray_job(regions: tuple[int, int], horizon: int = 5, grid: dict | None = None) -> dict:
    return {
        "name": "tray",
        "grid": grid or TRAY,
        "part": {"shape": "t-shape", "layers": 10},
        "controller": {"regions": list(regions), "horizon": horizon},
    }


def status_gb(field: str, pid: str = "self") -> float:
    """VmHWM or VmRSS of a process from /proc, in GB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024 / 1e9
    return float("nan")


# -- the tile's process: a region worker, timed ----------------------------------------------


def tile_worker(stats_path: str) -> None:
    """A region worker whose sweeps, vector work and messaging are timed per iteration."""
    from inkjet.mpc.share import Share
    from inkjet.runtime.lifecycle import install_stop_handlers, setup_logging
    from inkjet.runtime.messages import Kind
    from inkjet.runtime.session import close, open_session
    from inkjet_region_worker.service import RegionWorker, WorkerSettings

    setup_logging()
    clock = time.perf_counter
    spent: dict[str, float] = defaultdict(float)  # cumulative seconds by what
    iterations: list[dict[str, float]] = []
    marks: dict = {}
    opened: dict[str, float] = {}  # the timed calls in progress, by when they began

    class TimedOperator:
        """The share's sweeps, timed."""

        def __init__(self, inner) -> None:
            self.inner, self.tile = inner, inner.tile

        def forward(self, *args, **kwargs):
            begun = clock()
            try:
                return self.inner.forward(*args, **kwargs)
            finally:
                spent["sweeps"] += clock() - begun

        def adjoint(self, *args, **kwargs):
            begun = clock()
            try:
                return self.inner.adjoint(*args, **kwargs)
            finally:
                spent["sweeps"] += clock() - begun

    class TimedWorker(RegionWorker):
        def _hold(self, loaded, body) -> None:
            begun = clock()
            super()._hold(loaded, body)
            spent["hold"] = clock() - begun

        def _load(self, job, body):
            begun = clock()
            try:
                return super()._load(job, body)
            finally:
                spent["load"] = clock() - begun

        def _share_for(self, loaded, plan, index) -> Share:
            begun = clock()
            share = super()._share_for(loaded, plan, index)
            spent["share"] = clock() - begun
            share.operator = TimedOperator(share.operator)
            spent["tile_nodes"] = share.tile.n
            spent["own_nodes"] = share.size
            spent["rows"], spent["cols"] = share.tile.rows, share.tile.cols
            return share

        def handle(self, key: str, frame: bytes) -> None:
            begun = opened["handle"] = clock()
            try:
                super().handle(key, frame)
            finally:
                spent["handle"] += clock() - begun
                del opened["handle"]

        def _advance(self, held) -> None:
            begun = opened["advance"] = clock()
            try:
                super()._advance(held)
            finally:
                spent["advance"] += clock() - begun
                del opened["advance"]
            if held.solve is not None and held.solve.run.done and not marks.get("written"):
                marks["written"] = 1.0
                self._write(held)

        def _publish(self, message) -> None:
            begun = clock()
            super()._publish(message)
            now = clock()
            spent["publish"] += now - begun
            if message.kind is Kind.SUMS:
                self._mark(now)

        def _mark(self, now: float) -> None:
            """One iteration ends where its sums are out: its figures since the last one."""
            # the calls in progress count up to now: the counters are "time spent by now"
            current = dict(spent)
            for what, begun in opened.items():
                current[what] = current.get(what, 0.0) + now - begun
            if "at" in marks:
                last = marks["last"]
                delta = {k: current.get(k, 0.0) - last.get(k, 0.0) for k in current}
                iterations.append(
                    {
                        "period": now - marks["at"],
                        "sweeps": delta["sweeps"],
                        "publish": delta["publish"],
                        # handle − advance so far: decoding, the inbox (advance is open)
                        "handle": delta.get("handle", 0.0),
                        "advance": delta.get("advance", 0.0),
                    }
                )
            marks["at"], marks["last"] = now, current

        def _write(self, held) -> None:
            out = {
                "iterations": iterations,
                "vm_hwm_gb": status_gb("VmHWM"),
                "vm_rss_gb": status_gb("VmRSS"),
                "load_s": spent["load"],
                "hold_s": spent["hold"],
                "share_s": spent["share"],
                "tile_nodes": spent["tile_nodes"],
                "own_nodes": spent["own_nodes"],
                "rows": spent["rows"],
                "cols": spent["cols"],
                "sources": len(held.exchange.sources),
                "exports": len(held.exchange.exports),
            }
            Path(stats_path).write_text(json.dumps(out))

    settings = WorkerSettings()
    stop = install_stop_handlers()
    session = open_session(settings, f"worker {settings.worker_id}")
    worker = TimedWorker(session, settings.keys, settings.worker_id, settings.limits)
    try:
        worker.run(stop)
    finally:
        close(worker.session, "worker")


def split(iterations: list[dict[str, float]]) -> dict[str, float]:
    """Medians of one tile's iteration: period, compute (sweeps + vector work), messaging.

    An iteration (sums to sums) is the λ update, the adjoint and forward sweeps, the vector
    work and sending the exports and sums; ``advance`` holds all of that, from which the
    sweeps and the publishing (encode + put) are taken apart. Decoding what arrives and the
    inbox are ``handle − advance``; the rest of the period the worker waits.
    """
    rows = []
    for it in iterations:
        compute = it["advance"] - it["publish"]
        vector = compute - it["sweeps"]
        receive = max(it["handle"] - it["advance"], 0.0)
        wait = it["period"] - it["handle"]
        rows.append((it["period"], it["sweeps"], vector, compute, it["publish"], receive, wait))
    names = ("period", "sweeps", "vector", "compute", "publish", "receive", "wait")
    return {n: float(np.median([r[i] for r in rows])) for i, n in enumerate(names)}


# -- the plan ------------------------------------------------------------------------------


@dataclass
class Planned:
    workers: int
    tiling: object
    shares: list[list[int]]
    index: int  # the interior tile under test
    largest: int  # nodes of the largest tile with its halo
    own: int  # nodes of the largest own tile
    cols: int  # own columns and rows of the tested tile
    rows: int
    tile_nodes: int  # the tested tile with its halo


def plan_for(model, workers: int) -> Planned:
    from inkjet.mpc.exchange import share_tile

    tiling = model.tiling(workers)
    shares = model.tiles(workers)
    index = (tiling.ty // 2) * tiling.tx + tiling.tx // 2
    regions = [model.regions[j] for j in shares[index]]
    cols = max(r.x_range[1] for r in regions) - min(r.x_range[0] for r in regions) + 1
    rows = max(r.y_range[1] for r in regions) - min(r.y_range[0] for r in regions) + 1
    tile = share_tile(model.grid, regions, model.halo)
    largest, own = model.region_grid.largest(tiling, model.halo)
    return Planned(workers, tiling, shares, index, largest, own, cols, rows, tile.n)


def show_plan(model, workers: list[int]) -> dict[int, Planned]:
    h = model.halo
    f, a = model.halos.forward, model.halos.adjoint
    print(
        f"\nThe tray: {model.grid.nx} × {model.grid.ny} nodes ({model.grid.n / 1e6:.1f} M), "
        f"pitch {model.grid.pitch_x} × {model.grid.pitch_y} mm, N = {model.qp.horizon}, "
        f"K = {model.job.model.flowability}, {model.job.model.path} path, "
        f"{model.region_grid.px} × {model.region_grid.py} regions"
    )
    print(
        f"  halo per side (−y, +y, −x, +x): forward {f.y_minus}, {f.y_plus}, {f.x_minus}, "
        f"{f.x_plus}; adjoint {a.y_minus}, {a.y_plus}, {a.x_minus}, {a.x_plus}; chained "
        f"{h.y_minus}, {h.y_plus}, {h.x_minus}, {h.x_plus} (rows, rows, columns, columns)"
    )
    print(
        f"  {'W':>5} {'tiling':>8} {'own tile (cols × rows)':>23} {'largest with halo':>18} "
        f"{'halo share':>10}"
    )
    plans = {}
    for w in workers:
        p = plan_for(model, w)
        plans[w] = p
        print(
            f"  {w:>5} {p.tiling.tx:>3} × {p.tiling.ty:<3} {p.cols:>11} × {p.rows:<9} "
            f"{p.largest:>18,} {1 - p.own / p.largest:>10.0%}"
        )
    return plans


# -- one tile over Zenoh ---------------------------------------------------------------------


@dataclass
class TileRun:
    workers: int
    latency_ms: float
    stats: dict
    medians: dict[str, float]
    bytes_in: int  # per iteration, to the tile
    bytes_out: int  # per iteration, from the tile
    standin_s: float  # median time the stand-ins took to answer an iteration's sums
    setup_s: float
    neighbours: str  # when the stand-in neighbours published (NEIGHBOURS)


NEIGHBOURS = ("lockstep", "after-sums")
"""When the stand-in neighbours publish their exports of an iteration (module docstring)."""


def run_tile(
    model, config: dict, p: Planned, latency_ms: float, iterations: int, neighbours: str
) -> TileRun:
    """The tested tile in a real worker process, its neighbours and coordinator stand-ins."""
    import zenoh
    from delay_relay import DelayRelay
    from inkjet.mpc.exchange import ExchangePlan
    from inkjet.mpc.links import Outbox, array_names
    from inkjet.mpc.price_step import PriceStep
    from inkjet.runtime.inbox import SolveId
    from inkjet.runtime.keys import Keys, decode_job_sample
    from inkjet.runtime.messages import AssignBody, Kind, ReadyBody, StartBody, StepBody
    from inkjet.runtime.processes import free_port
    from inkjet.runtime.session import SessionSettings, close, open_session, publish
    from inkjet.runtime.wire import Message, encode
    from inkjet_coordinator.membership import Membership
    from inkjet_router.service import RouterSettings, open_router

    keys, job, big_n, layer = Keys(NAMESPACE), "tray", model.qp.horizon, 2
    plan = ExchangePlan.build(model.grid, model.regions, p.shares, model.halo)
    share = plan.shares.index(sorted(p.shares[p.index]))
    mine = plan.shares[share]
    sources = plan.sources(share)
    exported = [j for j in mine if plan.readers[j]]

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = open_router(
        RouterSettings(listen=[endpoint], namespace=NAMESPACE, shared_memory=False)
    )
    relay, tile_endpoint = None, endpoint
    if latency_ms > 0:
        relay = DelayRelay(port, latency_ms / 1000)
        relay.start()
        tile_endpoint = f"tcp/127.0.0.1:{relay.port}"
    settings = SessionSettings(
        connect=[endpoint], namespace=NAMESPACE, shared_memory=False, mode="client"
    )
    session = open_session(settings, "stand-ins")
    arrived: queue.Queue[Message] = queue.Queue()
    counted = defaultdict(int)  # bytes by iteration, from the tile
    exporting: set[int] = set()  # the iterations whose first export has arrived

    def on_sample(sample) -> None:
        frame = sample.payload.to_bytes()
        message = decode_job_sample(keys, str(sample.key_expr), frame)
        counted[message.iteration] += len(frame)
        if message.kind is Kind.GRADIENT:
            if message.iteration in exporting:
                return
            exporting.add(message.iteration)
        arrived.put(message)

    subscribers = [
        session.declare_subscriber(key, on_sample)
        for key in [
            keys.ready(job),
            keys.layer_key(Kind.SUMS, job),
            keys.layer_key(Kind.FINAL, job),
            *(keys.layer_key(Kind.GRADIENT, job, "*", j) for j in exported),
        ]
    ]
    membership = Membership(session, keys)
    stats_path = Path(tempfile.mkdtemp(prefix="bench-tray-")) / "stats.json"
    log = stats_path.with_name("worker.log")
    env = {
        **os.environ,
        "INKJET_CONNECT": tile_endpoint,
        "INKJET_NAMESPACE": NAMESPACE,
        "INKJET_WORKER_ID": WORKER_ID,
        "INKJET_SHARED_MEMORY": "false",
        "INKJET_LOG_LEVEL": "WARNING",
    }
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--tile-worker", str(stats_path)],
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
    sent: dict[int, int] = defaultdict(int)  # bytes by iteration, to the tile

    def post(message: Message) -> None:
        """As :func:`publish`, counting the frame's bytes."""
        frame = encode(message)
        sent[message.iteration] += len(frame)
        session.put(
            keys.of_message(message),
            frame,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def expect(kind: Kind, iteration: int, seconds: float = 300.0) -> Message:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"the tile's worker exited ({log}): {log.read_text()[-2000:]}")
            try:
                message = arrived.get(timeout=0.5)
            except queue.Empty:
                continue
            if message.kind is kind and message.iteration == iteration:
                return message
        raise TimeoutError(f"no {kind} of iteration {iteration} from the tile ({log})")

    try:
        while WORKER_ID not in membership.live():
            if proc.poll() is not None:
                raise RuntimeError(f"the tile's worker exited: {log.read_text()[-2000:]}")
            time.sleep(0.1)
        begun = time.perf_counter()
        assign = Message(
            Kind.ASSIGN,
            job=job,
            sender="coordinator",
            body=AssignBody(epoch=1, regions=mine, shares=plan.shares, config=config),
        )
        publish(session, keys.assign(WORKER_ID), assign)
        ready = expect(Kind.READY, 0)
        setup_s = time.perf_counter() - begun
        assert isinstance(ready.body, ReadyBody)
        if ready.body.error:
            raise RuntimeError(ready.body.error)
        gamma = PriceStep.safe_step_from([ready.body.factors])
        rng = np.random.default_rng(7)
        outbox = Outbox(post, job, SolveId(layer, 0), "standin")
        reference = model.reference(layer)
        for j in sorted(mine + sources):
            nodes = model.regions[j].nodes
            scan = reference[nodes] + rng.normal(0, 0.003, nodes.size)
            prices = rng.normal(0, 1e-3, (nodes.size, big_n))
            outbox.send(Kind.START, j, 0, scan, prices, body=StartBody(epoch=1))
        halo_values = {p: rng.normal(0, 1e-3, (plan.exports[p].size, big_n)) for p in sources}

        def exports_of(s: int) -> list[tuple[str, bytes]]:
            """The neighbours' exports of iteration s, encoded ahead (they are other hosts')."""
            frames = []
            for q in sources:
                message = Message(
                    Kind.GRADIENT,
                    job=job,
                    layer=layer,
                    attempt=0,
                    iteration=s,
                    region=q,
                    sender="standin",
                    arrays={array_names(Kind.GRADIENT)[0]: halo_values[q]},
                )
                frames.append((keys.of(Kind.GRADIENT, **message.ids()), encode(message)))
            return frames

        def publish_exports(s: int) -> None:
            for key, frame in ahead:
                sent[s] += len(frame)
                session.put(key, frame, congestion_control=zenoh.CongestionControl.BLOCK)

        answered, ahead = [], exports_of(1)
        for s in range(1, iterations + 1):
            last = s == iterations  # no one reads the exports of the last iteration
            if neighbours == "lockstep" and exported:
                expect(Kind.GRADIENT, s)
                if not last:
                    publish_exports(s)
            expect(Kind.SUMS, s)
            t0 = time.perf_counter()
            if neighbours == "after-sums" and not last:
                publish_exports(s)
            outbox.send(Kind.STEP, -1, s, body=StepBody(gamma=gamma * 0.5, stop=last))
            answered.append(time.perf_counter() - t0)
            if not last:
                ahead = exports_of(s + 1)
        expect(Kind.FINAL, iterations)
        deadline = time.monotonic() + 30
        while not stats_path.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        stats = json.loads(stats_path.read_text())
    finally:
        proc.terminate()
        proc.wait()
        for subscriber in subscribers:
            subscriber.undeclare()
        membership.close()
        close(session, "stand-ins")
        close(router, "router")
        if relay is not None:
            relay.stop()
    warm = stats["iterations"][WARM_UP:]
    middle = list(range(WARM_UP + 1, iterations))
    return TileRun(
        p.workers,
        latency_ms,
        stats,
        split(warm),
        int(np.median([sent[s] for s in middle])),
        int(np.median([counted[s] for s in middle])),
        float(np.median(answered[WARM_UP:])),
        setup_s,
        neighbours,
    )


WARM_UP = 5


def show_tile(run: TileRun, p: Planned) -> None:
    s, m = run.stats, run.medians
    print(
        f"\nTile {p.index} of W = {run.workers} ({p.tiling.tx} × {p.tiling.ty}), "
        f"{s['cols']} × {s['rows']} nodes with its halo = {s['tile_nodes']:,.0f} "
        f"({s['own_nodes']:,.0f} own), reads {s['sources']} neighbour regions, exports "
        f"{s['exports']}; link latency {run.latency_ms:g} ms each way"
        + (" (TCP relay)" if run.latency_ms else " (loopback)")
        + f"; neighbours {run.neighbours}"
    )
    print(
        f"  set-up: assignment to ready {run.setup_s:.1f} s (model {s['load_s']:.1f} s, "
        f"plan and share {s['hold_s']:.1f} s, of it the share {s['share_s']:.1f} s)"
    )
    n = len(s["iterations"]) - WARM_UP
    print(f"  per iteration, median of {n} after {WARM_UP} warm-up:")
    print(f"    period (sums to sums)        {m['period'] * 1e3:8.1f} ms")
    print(
        f"    compute                      {m['compute'] * 1e3:8.1f} ms  (sweeps "
        f"{m['sweeps'] * 1e3:.1f}, vector work {m['vector'] * 1e3:.1f}; "
        f"{m['compute'] / s['tile_nodes'] * 1e9:.0f} ns per tile node)"
    )
    messaging = m["period"] - m["compute"]
    print(
        f"    messaging and waiting        {messaging * 1e3:8.1f} ms  (publishing "
        f"{m['publish'] * 1e3:.1f}, decoding {m['receive'] * 1e3:.1f}, waiting "
        f"{m['wait'] * 1e3:.1f}; the stand-ins' answer took {run.standin_s * 1e3:.1f})"
    )
    print(
        f"    traffic: {run.bytes_in / 1e6:.2f} MB in, {run.bytes_out / 1e6:.2f} MB out "
        f"(at 10 Gb/s {(run.bytes_in + run.bytes_out) * 8 / 1e10 * 1e3:.1f} ms, at 1 Gb/s "
        f"{(run.bytes_in + run.bytes_out) * 8 / 1e9 * 1e3:.0f} ms)"
    )
    print(
        f"  memory: VmHWM {s['vm_hwm_gb']:.2f} GB (VmRSS {s['vm_rss_gb']:.2f} GB at the end) "
        f"against {MEMORY_LIMIT_GB:g} GB"
    )


# -- iterations per layer ------------------------------------------------------------------


def iterations_at(size: int, layers: int) -> dict:
    from inkjet.config import JobConfig
    from inkjet.printing.closed_loop import run_job
    from inkjet.printing.reproduce import NODES_PER_REGION_SIDE

    side = max(1, round(size / NODES_PER_REGION_SIDE))
    job = JobConfig.model_validate(
        {
            "name": f"tray-pitch-{size}",
            "compare_open_loop": False,
            "grid": {"nx": size, "ny": size, "pitch_mm": TRAY["pitch_mm"]},
            "part": {"shape": "t-shape", "layers": layers},
            "controller": {"kind": "dmpc", "horizon": 5, "regions": [side, side]},
        }
    )
    run = run_job(job)["dmpc"]
    return {
        "size": size,
        "iterations": [r.iterations for r in run.layers],
        "converged": [r.converged for r in run.layers],
        "per_iteration_s": [r.seconds / r.iterations for r in run.layers],
    }


def show_iterations(sizes: list[int], layers: int) -> list[dict]:
    print(
        f"\nIterations per layer: closed-loop DMPC, T-shape, tray pitch {TRAY['pitch_mm']} mm, "
        f"N = 5, K = 0.1, Λ = 1e-4, {layers} layers warm-started (one process)"
    )
    print(f"  {'grid':>6} {'iterations by layer':>28} {'median':>7} {'ns/node/iter':>13}")
    rows = []
    for size in sizes:
        r = iterations_at(size, layers)
        rows.append(r)
        per_node = np.median(r["per_iteration_s"]) / size**2 * 1e9
        print(
            f"  {size:>5}² {', '.join(map(str, r['iterations'])):>28} "
            f"{np.median(r['iterations']):>7.0f} {per_node:>13.0f}"
        )
    return rows


# -- the projection ------------------------------------------------------------------------


def project(
    plans: dict[int, Planned], runs: list[TileRun], counts: list[dict], latency_ms: float
) -> None:
    every = [i for r in counts for i in r["iterations"]]
    warm = [i for r in counts for i in r["iterations"][1:]]
    iterations = float(np.median(every)) if every else 65.0
    print(
        f"\nPer layer, projected from the measured tile: iterations × per iteration; "
        f"I = {iterations:.0f} (median of {len(every)} layers"
        + (f"; warm layers only: {np.median(warm):.0f}" if warm else "")
        + f"), one core per worker, link latency {latency_ms:g} ms each way"
    )
    base = next((r for r in runs if r.latency_ms == latency_ms), runs[0] if runs else None)
    if base is None:
        return
    c = base.medians["compute"] / base.stats["tile_nodes"]
    overhead = base.medians["period"] - base.medians["compute"]
    print(
        f"  from W = {base.workers}: compute {c * 1e9:.0f} ns per tile node and iteration, "
        f"messaging {overhead * 1e3:.1f} ms per iteration"
    )
    print(
        f"  {'W':>5} {'largest with halo':>18} {'per iteration':>14} {'per layer':>10} "
        f"{'goal ≤ 5 s':>10}  source"
    )
    measured = {r.workers: r for r in runs if r.latency_ms == latency_ms}
    for w, p in sorted(plans.items()):
        if w in measured:
            per_iteration = measured[w].medians["period"]
            source = f"measured tile ({measured[w].stats['tile_nodes']:,.0f} nodes)"
        else:
            per_iteration = c * p.largest + overhead
            source = "c · nodes + messaging of the measured tile"
        layer = iterations * per_iteration
        print(
            f"  {w:>5} {p.largest:>18,} {per_iteration * 1e3:>11.1f} ms {layer:>8.1f} s "
            f"{'met' if layer <= GOAL_SECONDS else 'not met':>10}  {source}"
        )
    needed = GOAL_SECONDS / iterations
    nodes = (needed - overhead) / c
    print(
        f"  ≤ {GOAL_SECONDS:g} s at I = {iterations:.0f} needs ≤ {needed * 1e3:.0f} ms per "
        f"iteration: a tile of ≤ {nodes:,.0f} nodes with its halo at this c and messaging"
    )


def model_check(runs: list[TileRun], counts: list[dict]) -> None:
    """The scaling model against the tile runs: c from the one-process runs, k = 2."""
    if not runs:
        return
    largest = max(counts, key=lambda r: r["size"]) if counts else None
    print("\nThe scaling model T_it ≈ c · nodes + m + k · ℓ (k = 2) against the tile runs")
    if largest is not None:
        c = float(np.median(largest["per_iteration_s"])) / largest["size"] ** 2
        print(
            f"  c = {c * 1e9:.0f} ns per node and iteration from the one-process "
            f"{largest['size']}² runs above"
        )
    else:
        c = 0.28e-6
        print("  c = 280 ns per node and iteration (docs/benchmarks.md, 1000², one process)")
    loopback = next((r for r in runs if r.latency_ms == 0), None)
    m = (loopback.medians["period"] - loopback.medians["compute"]) if loopback else 0.005
    print(
        f"  m = {m * 1e3:.1f} ms: the loopback tile's messaging"
        + ("" if loopback else " (assumed: no loopback run)")
    )
    print(f"  {'run':>22} {'model ms':>9} {'measured ms':>12} {'error':>7}")
    for r in runs:
        predicted = c * r.stats["tile_nodes"] + m + 2 * r.latency_ms / 1000
        measured = r.medians["period"]
        print(
            f"  {f'W = {r.workers}, ℓ = {r.latency_ms:g} ms':>22} {predicted * 1e3:>9.1f} "
            f"{measured * 1e3:>12.1f} {predicted / measured - 1:>+7.0%}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tile-worker", help=argparse.SUPPRESS)
    parser.add_argument("--regions", type=int, nargs=2, default=[128, 64])
    parser.add_argument("--plan-workers", type=int, nargs="*", default=[64, 128, 256, 512])
    parser.add_argument(
        "--tile-workers",
        type=int,
        nargs="*",
        default=[128, 512],
        help="W of the tilings whose interior tile runs: every latency for the first, "
        "--latency-ms for the others",
    )
    parser.add_argument("--latencies", type=float, nargs="*", default=[0.0, 0.1, 1.0])
    parser.add_argument(
        "--latency-ms", type=float, default=0.1, help="the link latency of the projection"
    )
    parser.add_argument("--iterations", type=int, default=30, help="per tile run")
    parser.add_argument(
        "--neighbours",
        choices=NEIGHBOURS,
        default="lockstep",
        help="when the stand-in neighbours publish their exports of an iteration: with the "
        "tile's (lockstep, as on a cluster) or after its sums (an upper bound)",
    )
    parser.add_argument("--sizes", type=int, nargs="*", default=[200, 400, 800])
    parser.add_argument("--layers", type=int, default=5)
    args = parser.parse_args()
    if args.tile_worker:
        tile_worker(args.tile_worker)
        return
    sys.path.insert(0, str(HERE))
    from inkjet.config import JobConfig
    from inkjet.mpc.exchange import ExchangePlan
    from inkjet.mpc.job_model import build_control_model

    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start")
    config = JobConfig.model_validate(tray_job(tuple(args.regions))).model_dump(mode="json")
    begun = time.perf_counter()
    model = build_control_model(JobConfig.model_validate(config))
    built = time.perf_counter() - begun
    _ = model.halos
    print(
        f"tray ControlModel built in {built:.1f} s, halos measured in "
        f"{time.perf_counter() - begun - built:.1f} s; this process's VmHWM "
        f"{status_gb('VmHWM'):.2f} GB"
    )
    plans = show_plan(model, sorted(set(args.plan_workers) | set(args.tile_workers)))
    for w in args.tile_workers:
        begun = time.perf_counter()
        ExchangePlan.build(model.grid, model.regions, plans[w].shares, model.halo)
        print(
            f"  exchange plan of {len(model.regions):,} regions in {len(plans[w].shares)} "
            f"shares (W = {w}): {time.perf_counter() - begun:.2f} s"
        )
    runs = []
    for k, w in enumerate(args.tile_workers):
        for latency in args.latencies if k == 0 else [args.latency_ms]:
            run = run_tile(model, config, plans[w], latency, args.iterations, args.neighbours)
            show_tile(run, plans[w])
            runs.append(run)
    del model
    counts = show_iterations(args.sizes, args.layers) if args.sizes else []
    model_check(runs, counts)
    project(plans, runs, counts, args.latency_ms)
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    threading.current_thread().name = "bench-tray"
    main()
