"""The images the Docker tests run, built in the background from the moment the suite is
collected: on a fresh machine `make images` takes minutes (the base root filesystem, the
wheelhouse, the app image's venv), and the tests that need no image run meanwhile — the
Docker and Swarm tests are ordered last (``conftest.py``) and wait for the build.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LOG_DIR = REPO / "build" / "logs"
LOG = LOG_DIR / "e2e-make-images.log"
LIMIT = 1500.0
"""Seconds `make images` may take from its start, a fresh machine's build included."""


@cache
def compose_tool() -> tuple[str, ...] | None:
    """``docker compose`` (v2) if the CLI has it, else the standalone ``docker-compose``."""
    for tool in (("docker", "compose"), ("docker-compose",)):
        if shutil.which(tool[0]) is None:
            continue
        probe = subprocess.run(
            [*tool, "version"], capture_output=True, text=True, timeout=30, stdin=subprocess.DEVNULL
        )
        if probe.returncode == 0:
            return tool
    return None


@cache
def docker_unavailable() -> str | None:
    """Why the Docker tests cannot run here, or None if they can."""
    if shutil.which("docker") is None:
        return "the docker CLI is not installed"
    try:
        info = subprocess.run(
            ["docker", "info", "--format", "{{.ServerVersion}}"],
            capture_output=True,
            text=True,
            timeout=30,
            stdin=subprocess.DEVNULL,
        )
    except subprocess.TimeoutExpired:
        return "the Docker engine did not answer `docker info` within 30 s"
    if info.returncode != 0 or not info.stdout.strip():
        detail = (info.stderr.strip().splitlines() or ["no output"])[-1]
        return f"the Docker engine is unavailable ({detail})"
    if compose_tool() is None:
        return "neither `docker compose` nor `docker-compose` is installed"
    if shutil.which("make") is None:
        return "make is not installed (the images are built by `make images`)"
    return None


class ImageBuild:
    """One `make images` for the session: started once, waited for by every Docker test."""

    def __init__(self) -> None:
        self.process: subprocess.Popen[bytes] | None = None
        self.began = 0.0

    def start(self) -> None:
        """Start the build unless it is under way or done; output to :data:`LOG`."""
        if self.process is not None:
            return
        LOG_DIR.mkdir(parents=True, exist_ok=True)
        self.began = time.monotonic()
        with open(LOG, "wb") as log:
            self.process = subprocess.Popen(
                ["make", "images"], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, start_new_session=True,  # a group to stop
            )  # fmt: skip

    def wait(self) -> tuple[str | None, float]:
        """(why the build failed, or None; seconds since it started), once it has ended."""
        self.start()
        assert self.process is not None
        try:
            code = self.process.wait(timeout=max(1.0, self.began + LIMIT - time.monotonic()))
        except subprocess.TimeoutExpired:
            self.stop()
            return f"`make images` took over {LIMIT:.0f} s (log {LOG})", LIMIT
        seconds = time.monotonic() - self.began
        if code != 0:
            tail = LOG.read_text(errors="replace")[-4000:]
            return f"`make images` failed (log {LOG}):\n{tail}", seconds
        return None, seconds

    def stop(self) -> None:
        """End a build still running (the session is over, or it overran)."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)  # make and the builds it runs
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)


BUILD = ImageBuild()
