"""What the dashboard costs and how fast it shows: first paint, a layer's way to the page,
the solve per layer with and without it, its peak memory.

Each round runs the same DMPC job (T-shape, N = 5, 10 × 10 regions, 2 workers, as
``bench_bed.py``) on a fresh secure local cluster three ways, one after the other:

* ``off``: no dashboard;
* ``idle``: the dashboard running, nobody watching;
* ``watched``: the dashboard and headless Chromium (/usr/bin/chromium) showing the job.

and prints, side by side, the median DMPC solve per layer from the second layer on (the
coordinator's own figure; a job's first layer also builds its model) and the CPU time the
dashboard process used per layer of the job; for ``watched``, the delay from a layer's file
being stored by the coordinator to the page having drawn that layer (the page's clock
against the file's time: one machine) and, once the job is done so that they do not weigh
on its solve, the first contentful paint of fresh page loads (new browser contexts on
loopback); and the dashboard's VmHWM.

On a lab's cluster the browser runs on the operator's computer, not on the workers' cores.
Here it has to share the cluster's two cores, so by default it runs at the idle scheduling
priority (``chrt --idle``: it gets only the CPU the solve leaves), and the web view's cost
is that of its server and of the page's requests; ``--browser-priority normal`` lets
Chromium compete with the solve as an equal::

    uv run python benchmarks/bench_dashboard.py          # 1000 × 1000, 4 layers, 2 rounds
    uv run python benchmarks/bench_dashboard.py --size 200 --layers 6 --rounds 1
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from helpers import wait_until
from inkjet.config import JobConfig
from inkjet.runtime import local_cluster as cluster
from inkjet.runtime.client import Client
from inkjet.runtime.session import SessionSettings, close, open_session

CHROMIUM = "/usr/bin/chromium"
WAYS = ("off", "idle", "watched")
COMPLETE_JS = (
    "document.body.dataset.shownAt ? "
    "Number(document.body.dataset.shownAt) - performance.timeOrigin : null"
)
FIRST_PAINT_JS = "performance.getEntriesByName('first-contentful-paint')[0]?.startTime ?? null"


def job(size: int, layers: int) -> dict:
    return JobConfig.model_validate(
        {
            "name": f"dash-{size}",
            "grid": {"nx": size, "ny": size},
            "part": {"shape": "t-shape", "layers": layers},
            "compare_open_loop": False,
            "controller": {"kind": "dmpc", "horizon": 5, "regions": [10, 10]},
        }
    ).model_dump(mode="json")


def peak_rss_gb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"^VmHWM:\s+(\d+) kB", status, re.MULTILINE).group(1)) / 2**20


def cpu_seconds(pid: int) -> float:
    """User and system CPU time a process has used."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def browser_cpu_seconds() -> float:
    """CPU time used so far by the live Chromium processes (browser, renderers, GPU)."""
    total = 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if "chromium" in stat.with_name("cmdline").read_bytes().split(b"\0")[0].decode():
                total += cpu_seconds(int(stat.parent.name))
        except (OSError, UnicodeDecodeError, IndexError):
            continue  # gone meanwhile
    return total


class Watcher:
    """Chromium showing the dashboard with the default user's certificate."""

    def __init__(self, url: str, certs: Path, executable: Path) -> None:
        from playwright.sync_api import sync_playwright

        self.url, self.certs = url, certs
        self.driver = sync_playwright().start()
        self.browser = self.driver.chromium.launch(
            executable_path=str(executable), args=["--no-sandbox", "--disable-gpu"]
        )
        self.page = self.open()
        self.shown: dict[int, float] = {}  # layers shown → the page's clock (s) then

    def open(self):
        context = self.browser.new_context(
            ignore_https_errors=True,
            client_certificates=[
                {
                    "origin": self.url.rstrip("/"),
                    "certPath": str(self.certs / "client.pem"),
                    "keyPath": str(self.certs / "client.key"),
                }
            ],
        )
        page = context.new_page()
        page.goto(self.url)
        return page

    def first_paints(self, count: int) -> tuple[list[float], list[float]]:
        """First contentful paint, and every picture drawn, in seconds from navigation, of
        ``count`` fresh contexts' page loads."""
        paints, complete = [], []
        for _ in range(count):
            page = self.open()
            paint = wait_until(lambda p=page: p.evaluate(FIRST_PAINT_JS), "a first paint", 30)
            drawn = wait_until(lambda p=page: p.evaluate(COMPLETE_JS), "the pictures", 30)
            paints.append(paint / 1000)
            complete.append(drawn / 1000)
            page.context.close()
        return paints, complete

    def look(self) -> None:
        shown = self.page.evaluate(
            "[Number(document.body.dataset.layersShown || 0), "
            "Number(document.body.dataset.shownAt || 0)]"
        )
        if shown[0] and shown[0] not in self.shown:
            self.shown[int(shown[0])] = shown[1] / 1000

    def close(self) -> None:
        self.browser.close()
        self.driver.stop()


def browser(args: argparse.Namespace, where: Path) -> Path:
    """Chromium, or a launcher that starts it (and so every process it forks) at the idle
    scheduling priority."""
    if args.browser_priority == "normal":
        return Path(CHROMIUM)
    where.mkdir(parents=True, exist_ok=True)
    launcher = where / "chromium-idle"
    launcher.write_text(f'#!/bin/sh\nexec chrt --idle 0 {CHROMIUM} "$@"\n')
    launcher.chmod(0o755)
    return launcher


def run(way: str, args: argparse.Namespace, where: Path) -> dict:
    root = where / way / ".inkjet"
    state = cluster.up(
        root, workers=2, port=None, namespace="benchdash", lease_ms=3000,
        dashboard_port=None if way == "off" else 0,
    )  # fmt: skip
    settings = SessionSettings(connect=[state.endpoint], namespace="benchdash", certs=state.certs)
    session = open_session(settings, "bench")
    watcher = None
    figures: dict = {}
    try:
        client = Client(session, settings.keys, timeout=120)
        wait_until(client.coordinator_alive, "the coordinator", 120)
        wait_until(lambda: len(client.call("workers")[0]["workers"]) == 2, "the workers", 120)
        if way == "watched":
            port = int(state.dashboard.rstrip("/").rsplit(":", 1)[1])
            cluster.wait_listening(port, 60)
            watcher = Watcher(state.dashboard, Path(state.certs), browser(args, where))
        dashboard = state.processes.get("dashboard")
        cpu_before = cpu_seconds(dashboard) if dashboard else 0.0  # after its start-up
        browser_before = browser_cpu_seconds() if watcher else 0.0
        job_id = client.call("submit", config=job(args.size, args.layers))[0]["job_id"]
        while True:
            status = client.call("status", job_id=job_id)[0]
            if status["job"]["status"] in ("done", "failed", "cancelled"):
                break
            if watcher:
                watcher.look()
            time.sleep(0.2)
        if watcher:
            wait_until(lambda: watcher.look() or args.layers in watcher.shown, "the last layer")
        figures["status"] = client.call("status", job_id=job_id)[0]["job"]["status"]
        if dashboard:
            figures["dashboard_cpu"] = [(cpu_seconds(dashboard) - cpu_before) / args.layers]
        if watcher:
            figures["browser_cpu"] = [(browser_cpu_seconds() - browser_before) / args.layers]
        if watcher:  # fresh page loads, once the solve is timed: the last layer to draw
            figures["first_paint"], figures["complete"] = watcher.first_paints(args.paints)
        if dashboard:
            figures["dashboard_gb"] = peak_rss_gb(dashboard)
    finally:
        if watcher:
            watcher.close()
        close(session, "bench")
        cluster.down(root)
    layers = sorted((Path(state.state_dir) / "jobs" / job_id / "dmpc").glob("layer_*.npz"))
    stats = []
    for path in layers:
        with np.load(path) as data:
            stats.append(float(data["seconds"]))
    figures["solve"] = stats
    if watcher:
        stored = [path.stat().st_mtime for path in layers]
        figures["to_page"] = [watcher.shown[k] - stored[k - 1] for k in sorted(watcher.shown)]
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1000, help="nodes along x and y")
    parser.add_argument("--layers", type=int, default=4, help="layers per job")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of the three ways")
    parser.add_argument("--paints", type=int, default=5, help="page loads for the first paint")
    parser.add_argument(
        "--browser-priority",
        choices=["idle", "normal"],
        default="idle",
        help="Chromium's scheduling: idle, as if on another computer (default), or normal",
    )
    args = parser.parse_args()
    results: dict[str, list[dict]] = {way: [] for way in WAYS}
    with tempfile.TemporaryDirectory(prefix="bench-dashboard-") as where:
        for number in range(args.rounds):
            for way in WAYS:
                figures = run(way, args, Path(where) / f"round{number}")
                results[way].append(figures)
                solves = ", ".join(f"{s:.2f}" for s in figures["solve"])
                print(f"round {number + 1} {way:>7}: solve per layer {solves} s", flush=True)

    def median(way: str, key: str, skip: int = 0) -> float:
        return statistics.median(v for f in results[way] for v in f.get(key, [])[skip:])

    print(
        f"\n{args.size} × {args.size}, N = 5, 10 × 10 regions, 2 workers, {args.layers} layers, "
        f"{args.rounds} rounds; {os.cpu_count()} cores; browser at {args.browser_priority} priority"
    )
    print(f"  {'':<32} {'off':>9} {'idle':>9} {'watched':>9}")
    solves = [median(way, "solve", skip=1) for way in WAYS]  # the first also loads the model
    base = solves[0]
    print(f"  {'median solve, layers 2 on (s)':<32} " + " ".join(f"{s:9.3f}" for s in solves))
    print(f"  {'against off':<32} " + " ".join(f"{s / base:9.3f}" for s in solves))
    print(f"  first contentful paint (s)       {median('watched', 'first_paint'):9.3f}")
    print(f"  page with every picture (s)      {median('watched', 'complete'):9.3f}")
    print(f"  layer stored → on the page (s)   {median('watched', 'to_page'):9.3f}"
          f"   (max {max(v for f in results['watched'] for v in f['to_page']):.3f})")  # fmt: skip
    cpu = [median(way, "dashboard_cpu") for way in ("idle", "watched")]
    print(f"  dashboard CPU per layer (s)      {'':>9} {cpu[0]:9.3f} {cpu[1]:9.3f}")
    browser = median("watched", "browser_cpu")
    print(f"  Chromium's CPU per layer (s)     {'':>9} {'':>9} {browser:9.3f}")
    peak = max(f["dashboard_gb"] for way in ("idle", "watched") for f in results[way])
    print(f"  dashboard VmHWM (GB)             {peak:9.3f}")


if __name__ == "__main__":
    main()
