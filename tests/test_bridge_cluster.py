"""The printer bridge on a local cluster: the plant-sim bridges to a folder, the test printer
(`inkjet test-printer`, its own process) prints there; bad scans make the job wait and say
why in its status, a good one lets it go on, and a waiting job can be cancelled."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import (
    SMALL_JOB,
    LocalCluster,
    StartCluster,
    assert_same_maps,
    job_document,
    layers_of,
    wait_until,
)
from inkjet.cli import app
from inkjet.config import JobConfig
from inkjet.plant.bridge import stem
from inkjet.plant.scans import Scan, write_csv
from inkjet.printing.closed_loop import run_job
from typer.testing import CliRunner

pytestmark = pytest.mark.cluster
OL = {"kind": "ol", "regions": [2, 2], "horizon": 2}


@pytest.fixture(scope="module")
def running(start_cluster: StartCluster) -> Iterator[LocalCluster]:
    with start_cluster("bridgetest") as started:
        yield started


def job(directory: Path | None, **changes) -> dict:
    """A small job; on a bridge in ``directory`` unless None (the plant-sim's emulator)."""
    plant: dict = {"printer": {"drop_levels_pl": {"volume_pl": 78.125, "max_drops": 12}}}
    if directory is not None:
        plant |= {"kind": "bridge", "bridge": {"dir": str(directory), "timeout_s": 600}}
    return job_document(SMALL_JOB, name="bridged", seed=7, grid={"ny": 10}, plant=plant, **changes)


def start_test_printer(directory: Path, config: dict) -> subprocess.Popen:
    """`inkjet test-printer` in its own process, on the job's folder; its log beside it."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "job.yaml").write_text(yaml.safe_dump(config))
    inkjet = Path(sys.executable).with_name("inkjet")
    with open(directory.parent / "test-printer.log", "ab") as log:
        return subprocess.Popen(
            [str(inkjet), "test-printer", str(directory), "--job", str(directory / "job.yaml")],
            stdout=log,
            stderr=subprocess.STDOUT,
        )


def status(cluster: LocalCluster, job_id: str) -> dict:
    return cluster.client.call("status", job_id=job_id)[0]["job"]


def cli_status(cluster: LocalCluster, job_id: str) -> str:
    """What `inkjet status` prints for the job."""
    options = ["--endpoint", cluster.state.endpoint, "--namespace", "bridgetest"]
    options += ["--certs", str(cluster.state.certs)]
    result = CliRunner().invoke(app, ["status", job_id, *options], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


def finished(cluster: LocalCluster, job_id: str) -> dict:
    return wait_until(
        lambda: (s := status(cluster, job_id))["status"] in ("done", "failed", "cancelled") and s,
        f"job {job_id} to finish",
    )


def test_a_bridged_cluster_print_with_the_test_printer_equals_the_plant_sims(
    running: LocalCluster, tmp_path: Path
) -> None:
    config = job(tmp_path / "printer")
    printer = start_test_printer(tmp_path / "printer", config)
    try:
        job_id = running.client.call("submit", config=config)[0]["job_id"]
        assert finished(running, job_id)["status"] == "done"
    finally:
        printer.terminate()
        printer.wait()
    _, files = running.client.call("result", job_id=job_id)
    for controller, run in run_job(JobConfig.model_validate(job(None))).items():
        stored = layers_of(files, controller)
        assert len(stored) == len(run.layers)
        for record, layer in zip(run.layers, stored, strict=True):
            assert_same_maps(layer, record, ("pattern", "scan"))
            np.testing.assert_array_equal(layer["heights"], layer["scan"])


def test_a_refused_scan_makes_the_job_wait_and_say_why_then_a_good_one_lets_it_go_on(
    running: LocalCluster, tmp_path: Path
) -> None:
    directory = tmp_path / "printer"
    config = job(directory, compare_open_loop=False, controller=OL)
    job_id = running.client.call("submit", config=config)[0]["job_id"]
    expected = directory / "inbox" / f"{stem(f'{job_id}_ol', 0)}_scan.csv"
    wait_until(lambda: str(expected) in status(running, job_id)["waiting"], "the layer to wait")

    write_csv(expected, Scan(np.full((10, 12), np.nan), (0.125, 0.125)))
    wait_until(lambda: "was refused" in status(running, job_id)["waiting"], "the NaN scan refused")
    shown = cli_status(running, job_id)
    assert f"waiting for {expected}" in shown.replace("\n", "")
    assert "100.0% of the points are missing" in shown.replace("\n", "")
    assert status(running, job_id)["status"] == "running"
    refused = directory / "inbox" / "refused" / expected.name
    assert refused.is_file() and "max_dropout" in Path(f"{refused}.reason.txt").read_text()

    printer = start_test_printer(directory, config)  # the good scans, from the same emulator
    try:
        assert finished(running, job_id)["status"] == "done"
    finally:
        printer.terminate()
        printer.wait()
    assert status(running, job_id)["waiting"] == ""
    _, files = running.client.call("result", job_id=job_id)
    sim = run_job(JobConfig.model_validate(job(None, compare_open_loop=False, controller=OL)))
    for record, layer in zip(sim["ol"].layers, layers_of(files, "ol"), strict=True):
        assert_same_maps(layer, record, ("scan",))


def test_a_job_past_its_timeout_says_so_and_can_be_cancelled_while_it_waits(
    running: LocalCluster, tmp_path: Path
) -> None:
    directory = tmp_path / "printer"
    config = job(directory, compare_open_loop=False, controller=OL)
    config["plant"]["bridge"]["timeout_s"] = 1.0
    job_id = running.client.call("submit", config=config)[0]["job_id"]
    wait_until(
        lambda: "no scan within plant.bridge.timeout_s = 1 s" in status(running, job_id)["waiting"],
        "the timeout in the job's status",
    )
    assert status(running, job_id)["status"] == "running"
    assert running.client.call("cancel", job_id=job_id)[0]["status"] == "cancelling"
    state = finished(running, job_id)
    assert state["status"] == "cancelled" and state["waiting"] == ""
    sent = directory / "outbox" / f"{stem(f'{job_id}_ol', 0)}_levels.png"
    assert sent.is_file()  # what was sent stays for the operator
