"""The standalone client of the docs, run against a secure local cluster: it prints a job.

The example imports neither the inkjet package nor anything beyond zenoh, numpy and yaml, so
passing shows that docs/protocol.md and docs/security.md say enough to write a client.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import StartCluster
from inkjet.runtime import local_cluster

pytestmark = pytest.mark.cluster

EXAMPLES = Path(__file__).resolve().parent.parent / "docs" / "examples"
NAMESPACE = "standalone"


@pytest.fixture(scope="module")
def secure(start_cluster: StartCluster) -> Iterator[local_cluster.ClusterState]:
    with start_cluster(NAMESPACE) as running:
        yield running.state


def test_the_standalone_client_prints_a_job_and_fetches_its_result(secure, tmp_path) -> None:
    out = tmp_path / "result"
    job = EXAMPLES / "tiny_job.yaml"
    command = [sys.executable, str(EXAMPLES / "standalone_client.py"), str(job)]
    options = ["--endpoint", secure.endpoint, "--certs", secure.certs, "--namespace", NAMESPACE]
    run = subprocess.run(
        [*command, *options, "--out", str(out)], capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert "done" in run.stdout and "RMS error" in run.stdout
    config = yaml.safe_load(job.read_text())
    assert json.loads((out / "state.json").read_text())["status"] == "done"
    assert set(json.loads((out / "metrics.json").read_text())) == {"dmpc"}
    shape = (config["grid"]["ny"], config["grid"]["nx"])
    for layer in range(config["part"]["layers"]):
        with np.load(out / "dmpc" / f"layer_{layer:03d}.npz") as stored:
            assert stored["heights"].shape == shape
            assert np.all(np.isfinite(stored["heights"]))
