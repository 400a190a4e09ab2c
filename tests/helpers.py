"""Helpers shared by the tests: polling with a limit, a local cluster with an API client, and
a seeded synthetic droplet library."""

from __future__ import annotations

import io
import re
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from inkjet.config import JobConfig
from inkjet.model.library import DropletLibrary, DropletLibraryConfig
from inkjet.runtime import local_cluster as launcher
from inkjet.runtime.certs import create_cluster, issue
from inkjet.runtime.client import Client
from inkjet.runtime.session import SessionSettings, close, open_session

SMALL_JOB: dict[str, Any] = {
    "seed": 3,
    "grid": {"nx": 12, "ny": 12},
    "part": {"shape": "square", "layers": 3},
    "controller": {"regions": [2, 2], "horizon": 2},
}
"""The small DMPC job most cluster tests print: 12 × 12, a square, 3 layers, N = 2."""


def merged(base: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``changes``, sections (dicts) merged key by key rather than replaced."""
    out = dict(base)
    for key, value in changes.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out


def job_config(*documents: Mapping[str, Any], **changes: Any) -> JobConfig:
    """The tests' one job builder: ``documents`` merged in order, then ``changes``, validated."""
    data: dict[str, Any] = {}
    for document in (*documents, changes):
        data = merged(data, document)
    return JobConfig.model_validate(data)


def job_document(*documents: Mapping[str, Any], **changes: Any) -> dict[str, Any]:
    """:func:`job_config` as the JSON document a cluster is sent."""
    return job_config(*documents, **changes).model_dump(mode="json")


def wait_until(
    condition: Callable[[], Any], what: str, limit: float = 90.0, pause: float = 0.1
) -> Any:
    """Poll until ``condition()`` is truthy and return it; the limit only turns a hang into
    a failure."""
    deadline = time.monotonic() + limit
    while True:
        value = condition()
        if value:
            return value
        assert time.monotonic() < deadline, f"gave up after {limit:g} s waiting for {what}"
        time.sleep(pause)


@dataclass
class LocalCluster:
    """A cluster of service processes on loopback, and an API client connected to it."""

    root: Path
    state: launcher.ClusterState
    client: Client


@contextmanager
def local_cluster(
    root: Path,
    namespace: str,
    users: tuple[str, ...] = (),
    worker_mode: str = "client",
    dashboard: bool = False,
) -> Iterator[LocalCluster]:
    """A secure cluster of two workers in ``root``, as ``inkjet cluster up`` starts it,
    handed over once the coordinator answers and both workers have joined.

    ``users`` are issued certificates besides the default ``client``; ``worker_mode`` is
    "client" or "peer"; ``dashboard`` also starts the dashboard on a free port.
    """
    if users:
        create_cluster(root / "certs")
        for user in users:
            issue(root / "certs", user)
    state = launcher.up(
        root,
        workers=2,
        port=None,
        namespace=namespace,
        lease_ms=2000,
        worker_mode=worker_mode,
        dashboard_port=0 if dashboard else None,
    )
    settings = SessionSettings(connect=[state.endpoint], namespace=namespace, certs=state.certs)
    session = open_session(settings, "test client")
    client = Client(session, settings.keys, timeout=30)
    try:
        wait_until(client.coordinator_alive, "the coordinator")
        wait_until(lambda: len(client.call("workers")[0]["workers"]) == 2, "two workers")
        yield LocalCluster(root, state, client)
    finally:
        close(session, "test client")
        launcher.down(root)


def layer_number(name: str) -> int:
    """The layer of a layer file's name: past layer 999 the names sort wrongly as text."""
    return int(name.rsplit("_", 1)[1].split(".")[0])


def layers_of(files: dict[str, np.ndarray], controller: str) -> list[dict[str, np.ndarray]]:
    """The arrays of ``controller``'s layers, in order, from a job's result files."""
    names = sorted(
        (n for n in files if re.fullmatch(rf"{controller}/layer_\d+\.npz", n)), key=layer_number
    )
    return [dict(np.load(io.BytesIO(files[n].tobytes()))) for n in names]


StartCluster = Callable[..., AbstractContextManager[LocalCluster]]
"""``start_cluster(namespace, **options)``: :func:`local_cluster` in a fresh directory."""


def synthetic_library(seed: int = 0, **config: Any) -> DropletLibrary:
    """The synthetic droplet library of ``DropletLibraryConfig(**config)``, drawn from ``seed``."""
    return DropletLibrary.synthetic(DropletLibraryConfig(**config), np.random.default_rng(seed))


HEIGHTS_ACROSS_TILINGS_MM = 1e-8
"""How far a cluster's heights may be from one process's: tiles see the grid through halos
cut at HALO_TOLERANCE (docs/model.md, "How far a halo reaches")."""
PATTERN_ACROSS_TILINGS_PL = 1e-6 * 937.5
"""And its droplet commands, 1e-6 of the largest volume: a layer's solve moves its command
by ~20 τ, and the Barzilai–Borwein step ratios of the layers after it amplify what that
moves in their scans (measured: 2e-7 of the largest volume by the third layer, 60², N = 5;
the heights stay within 1e-10 mm)."""


def assert_same_maps(
    layer: dict[str, np.ndarray],
    record: Any,
    names: tuple[str, ...] = ("pattern", "heights", "scan"),
) -> None:
    """A cluster's stored layer against the same layer printed in one process: heights and
    scan within HEIGHTS_ACROSS_TILINGS_MM, the pattern within PATTERN_ACROSS_TILINGS_PL."""
    tolerances = {"heights": HEIGHTS_ACROSS_TILINGS_MM, "scan": HEIGHTS_ACROSS_TILINGS_MM,
                  "pattern": PATTERN_ACROSS_TILINGS_PL}  # fmt: skip
    for name in names:
        atol = tolerances[name]
        np.testing.assert_allclose(
            layer[name].ravel(), getattr(record, name), rtol=0, atol=atol, err_msg=name
        )
