"""How fast a new user gets going: the README's first command from a clean clone, and after.

Each run clones this repository's HEAD into a new folder and, on a terminal (a pty, so the
progress bars draw as they would for a person):

* ``make run`` — the wall time, and the longest stretch with nothing new on the screen;
* ``make run`` again in the same clone;
* ``uv run inkjet print`` (the default job in one process), warm;
* ``inkjet --help`` and ``inkjet validate job.yaml``, through ``uv run`` as the README does;
* on a cluster of the clone's, the slowest ``jobs`` call while a 7000 × 7000 job (4.9e7
  nodes) is admitted, and whether a listing saw it ``admitting``;

then prints each figure's median over the runs. uv's package cache is used as it is (warm
after the first ``make setup`` on a machine)::

    uv run python benchmarks/bench_startup.py --runs 3
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHOW_GAPS = False


def on_terminal(command: list[str], cwd: Path) -> tuple[float, float, str]:
    """Run ``command`` on a pty: (wall s, longest s without output, the output).

    With ``--gaps`` the longest silences are printed with what ended each."""
    primary, secondary = os.openpty()
    env = dict(os.environ, TERM="xterm-256color", COLUMNS="100")
    began = time.perf_counter()
    process = subprocess.Popen(
        command, cwd=cwd, env=env, stdin=subprocess.DEVNULL, stdout=secondary, stderr=secondary
    )
    os.close(secondary)
    last, longest, chunks = began, 0.0, []
    gaps: list[tuple[float, float, str]] = []
    while True:
        ready, _, _ = select.select([primary], [], [], 0.05)
        if ready:
            try:
                data = os.read(primary, 65536)
            except OSError:  # the child closed the terminal
                data = b""
            if not data:
                break
            now = time.perf_counter()
            gaps.append((now - last, now - began, data.decode(errors="replace")[:60]))
            longest, last = max(longest, now - last), now
            chunks.append(data)
        elif process.poll() is not None:
            break
    process.wait()
    end = time.perf_counter()
    longest = max(longest, end - last)
    os.close(primary)
    output = b"".join(chunks).decode(errors="replace")
    if SHOW_GAPS:
        for gap, at, text in sorted(gaps, reverse=True)[:4]:
            print(f"    {' '.join(command)}: {gap:.2f} s silent until {at:.1f} s, then {text!r}")
    if process.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({process.returncode}):\n{output[-3000:]}")
    return end - began, longest, output


def timed(command: list[str], cwd: Path) -> float:
    began = time.perf_counter()
    subprocess.run(command, cwd=cwd, check=True, capture_output=True)
    return time.perf_counter() - began


def one_run(where: Path) -> dict[str, float]:
    clone = where / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    figures: dict[str, float] = {}
    figures["make run, clean clone"], figures["longest silence"], _ = on_terminal(
        ["make", "run"], clone
    )
    figures["make run, again"], figures["longest silence, again"], _ = on_terminal(
        ["make", "run"], clone
    )
    uv = ["uv", "run", "--frozen"]
    figures["inkjet print, warm"], _, _ = on_terminal([*uv, "inkjet", "print"], clone)
    figures["inkjet --help"] = statistics.median(
        timed([*uv, "inkjet", "--help"], clone) for _ in range(3)
    )
    figures["inkjet validate"] = statistics.median(
        timed([*uv, "inkjet", "validate", "results/t-shape.yaml"], clone) for _ in range(3)
    )
    figures["jobs during an admission"] = jobs_during_admission(clone)
    return figures


def jobs_during_admission(clone: Path) -> float:
    """The slowest ``jobs`` answer while the clone's cluster admits a large bed."""
    import threading

    from inkjet.config import JobConfig
    from inkjet.runtime.client import Client, Refused
    from inkjet.runtime.local_cluster import read_state
    from inkjet.runtime.session import SessionSettings, close, open_session

    inkjet = [str(clone / ".venv" / "bin" / "inkjet")]
    subprocess.run([*inkjet, "cluster", "up", "--workers", "2"], cwd=clone, check=True,
                   capture_output=True)  # fmt: skip
    try:
        state = read_state(clone / ".inkjet")
        assert state is not None
        settings = SessionSettings(connect=[state.endpoint], namespace=state.namespace,
                                   certs=state.certs)  # fmt: skip
        session = open_session(settings, "bench")
        client = Client(session, settings.keys, 60.0, settings.limits, settings.user)
        big = JobConfig.model_validate(
            {"name": "tray", "grid": {"nx": 7000, "ny": 7000}, "controller": {"regions": [4, 4]}}
        ).model_dump(mode="json")

        def submit() -> None:  # too large for two workers: refused after its admission
            with contextlib.suppress(Refused):
                client.call("submit", config=big, request_id="bench-tray")

        submitting = threading.Thread(target=submit)
        submitting.start()
        slowest, seen = 0.0, False
        while submitting.is_alive():
            began = time.perf_counter()
            listed = client.call("jobs")[0]["jobs"]
            slowest = max(slowest, time.perf_counter() - began)
            seen |= any(j["status"] == "admitting" for j in listed)
        submitting.join()
        close(session, "bench")
        if not seen:
            raise SystemExit("no listing saw the job admitting: the admission was too quick")
        return slowest
    finally:
        subprocess.run([*inkjet, "cluster", "down"], cwd=clone, check=True, capture_output=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=3, help="clean clones, one after another")
    parser.add_argument("--gaps", action="store_true", help="print the longest silences")
    args = parser.parse_args()
    global SHOW_GAPS
    SHOW_GAPS = args.gaps
    runs = []
    for run in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="inkjet-startup-") as tmp:
            figures = one_run(Path(tmp))
        runs.append(figures)
        print(f"run {run + 1}: " + ", ".join(f"{k} {v:.2f} s" for k, v in figures.items()))
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    print(f"\nmedians of {args.runs} runs, {head}, {os.cpu_count()} cores:")
    for key in runs[0]:
        values = [r[key] for r in runs]
        print(
            f"  {key:<28} {statistics.median(values):7.2f} s   "
            f"({min(values):.2f}–{max(values):.2f})"
        )


if __name__ == "__main__":
    main()
