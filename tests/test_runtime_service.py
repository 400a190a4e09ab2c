"""The services end to end on loopback: router, coordinator, plant-sim and workers as processes.

A job printed by the cluster gives the same files as ``inkjet print`` in one process; bad
jobs are refused with a reason; jobs queue; a coordinator stopped mid-job resumes it.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import SMALL_JOB, StartCluster, assert_same_maps, job_document, layers_of, wait_until
from inkjet.config import JobConfig
from inkjet.printing.closed_loop import run_job
from inkjet.runtime import local_cluster
from inkjet.runtime.client import Client, Refused
from inkjet.runtime.processes import spawn
from inkjet.runtime.wire import decode

pytestmark = pytest.mark.cluster


@pytest.fixture(scope="module")
def running(
    start_cluster: StartCluster,
) -> Iterator[tuple[Path, local_cluster.ClusterState, Client]]:
    with start_cluster("servicetest") as started:
        yield started.root, started.state, started.client


def job(**changes) -> dict:
    return job_document(SMALL_JOB, {"name": "svc"}, changes)


def finished(client: Client, job_id: str) -> dict:
    state: dict = {}

    def done() -> bool:
        state.update(client.call("status", job_id=job_id)[0]["job"])
        return state["status"] in ("done", "failed", "cancelled")

    wait_until(done, f"job {job_id} to finish")
    return state


def same_layers(files: dict, config: dict) -> list[tuple]:
    """(in-process record, cluster layer) pairs, after checking that every map agrees."""
    pairs = []
    for controller, run in run_job(JobConfig.model_validate(config)).items():
        stored = layers_of(files, controller)
        assert len(stored) == len(run.layers)
        for record, layer in zip(run.layers, stored, strict=True):
            assert_same_maps(layer, record)
            pairs.append((record, {**layer, "controller": controller}))
    return pairs


def test_a_cluster_print_equals_the_in_process_print(running) -> None:
    _, _, client = running
    config = job()
    job_id = client.call("submit", config=config)[0]["job_id"]
    assert finished(client, job_id)["status"] == "done"
    data, files = client.call("result", job_id=job_id)
    assert data["status"] == "done"
    assert {"job.yaml", "metrics.json", "final_profile.png", "state.json"} <= set(files)
    for record, layer in same_layers(files, config):
        assert int(layer["iterations"]) == record.iterations


def test_an_adapting_job_prints_on_the_cluster_as_in_process(running) -> None:
    """``model.adapt``: the coordinator refits the model after every scan and the workers
    rebuild their shares on it; the maps, the iterations and each layer's refitted settings
    are the in-process print's."""
    _, _, client = running
    config = job(name="svc-adapt", model={"adapt": True},
                 plant={"printer": {"flowability_factor": 0.5}})  # fmt: skip
    job_id = client.call("submit", config=config)[0]["job_id"]
    assert finished(client, job_id)["status"] == "done"
    files = client.call("result", job_id=job_id)[1]
    pairs = same_layers(files, config)
    adapted = [record.adapted for record, layer in pairs if layer["controller"] == "dmpc"]
    assert len(adapted) == 3 and adapted[0] != adapted[-1], adapted
    for record, layer in pairs:
        assert int(layer["iterations"]) == record.iterations
        if layer["controller"] == "dmpc":
            stored = json.loads(str(layer["adapted_model"]))
            np.testing.assert_allclose(stored["volume_gain"], record.adapted["volume_gain"],
                                       rtol=1e-9)  # fmt: skip


def test_a_cone_from_an_stl_with_drop_levels_prints_on_the_cluster_as_in_process(
    running, tmp_path
) -> None:
    """3-D parts and drop levels: the same layers, and the same printer-ready bitmaps."""
    import trimesh

    _, _, client = running
    cone = tmp_path / "cone.stl"
    trimesh.creation.cone(radius=0.7, height=0.12, sections=48).export(cone)
    config = job(
        name="cone",
        part={"shape": str(cone), "layers": 4},
        plant={"printer": {"drop_levels_pl": {"volume_pl": 78.125, "max_drops": 12}}},
    )
    job_id = client.call("submit", config=config)[0]["job_id"]
    assert finished(client, job_id)["status"] == "done"
    _, files = client.call("result", job_id=job_id)
    for record, layer in same_layers(files, config):
        assert f"{layer['controller']}/layer_{record.layer:03d}_levels.png" in files


def test_jobs_are_validated_again_and_refused_with_a_reason(running) -> None:
    _, _, client = running
    with pytest.raises(Refused, match=r"grid\.nx"):
        client.call("submit", config={**job(), "grid": {"nx": 1, "ny": 12}})
    with pytest.raises(Refused, match="typo"):
        client.call("submit", config={**job(), "typo": 1})
    with pytest.raises(Refused, match="cmpc"):
        client.call("submit", config=job(controller={"kind": "cmpc"}))
    with pytest.raises(Refused, match="no job"):
        client.call("status", job_id="nope")
    huge = job(name="huge", grid={"nx": 2000, "ny": 2000}, controller={"horizon": 50})
    with pytest.raises(Refused, match=r"2 workers would need about [\d.]+ GB .* limit of 6 GB"):
        client.call("submit", config=huge)
    assert not [j for j in client.call("jobs")[0]["jobs"] if j["name"] == "huge"]


def coordinator_pid(state: local_cluster.ClusterState) -> int:
    return state.processes["coordinator"]


def test_queued_jobs_stay_queued_and_a_running_job_resumes_after_a_restart(running) -> None:
    root, state, client = running
    long = job(name="long", compare_open_loop=False, part={"shape": "square", "layers": 40})
    first = client.call("submit", config=long)[0]["job_id"]
    second = client.call("submit", config=job(name="next", compare_open_loop=False))[0]["job_id"]
    wait_until(
        lambda: client.call("status", job_id=first)[0]["layers_done"]["dmpc"] >= 2,
        "two layers of the first job",
    )
    pid = coordinator_pid(state)
    os.kill(pid, signal.SIGTERM)
    wait_until(lambda: not local_cluster._is_service(pid, "coordinator"), "the coordinator to stop")
    jobs_dir = root / "coordinator" / "jobs"
    assert '"status": "running"' in (jobs_dir / first / "state.json").read_text()
    assert '"status": "queued"' in (jobs_dir / second / "state.json").read_text()
    env = {
        "INKJET_CONNECT": state.endpoint,
        "INKJET_NAMESPACE": state.namespace,
        "INKJET_STATE_DIR": state.state_dir,
        "INKJET_CERTS": state.certs,
    }
    restarted = spawn("coordinator", env, root / "logs" / "coordinator.log", detach=True)
    state.processes["coordinator"] = restarted.pid
    local_cluster.state_file(root).write_text(state.model_dump_json())
    wait_until(client.coordinator_alive, "the restarted coordinator")
    assert finished(client, first)["status"] == "done"
    assert finished(client, second)["status"] == "done"
    _, files = client.call("result", job_id=first)
    expected = run_job(JobConfig.model_validate(long))["dmpc"]
    for record, layer in zip(expected.layers, layers_of(files, "dmpc"), strict=True):
        assert_same_maps(layer, record)
    log = (root / "logs" / "coordinator.log").read_text()
    assert f"job {first}: resuming" in log


def test_progress_says_queued_running_each_layer_and_done(running) -> None:
    """The progress messages docs/protocol.md promises, in order: queued when admitted,
    running when started (no layer yet), one per layer, done."""
    _, _, client = running
    seen: list[tuple[str, str, int]] = []
    subscriber = client.session.declare_subscriber(
        client.keys.progress(),
        lambda sample: seen.append(
            (lambda m: (m.job, m.body.status, m.body.layers_done))(
                decode(sample.payload.to_bytes())
            )
        ),
    )
    try:
        job_id = client.call("submit", config=job(name="told", compare_open_loop=False))[0][
            "job_id"
        ]
        assert finished(client, job_id)["status"] == "done"
        wait_until(lambda: any(s == "done" for j, s, _ in seen if j == job_id), "the done message")
    finally:
        subscriber.undeclare()
    mine = [(status, done) for j, status, done in seen if j == job_id]
    assert mine[:2] == [("queued", 0), ("running", 0)], mine
    assert mine[2:] == [("running", 1), ("running", 2), ("running", 3), ("done", 3)], mine


def test_cancel_a_queued_and_a_running_job(running) -> None:
    _, _, client = running
    slow = job(name="slow", part={"shape": "square", "layers": 40})
    running_id = client.call("submit", config=slow)[0]["job_id"]
    queued_id = client.call("submit", config=job(name="waits"))[0]["job_id"]
    assert client.call("cancel", job_id=queued_id)[0]["status"] == "cancelled"
    wait_until(
        lambda: client.call("status", job_id=running_id)[0]["job"]["status"] == "running",
        "the slow job to start",
    )
    assert client.call("cancel", job_id=running_id)[0]["status"] == "cancelling"
    assert finished(client, running_id)["status"] == "cancelled"
    assert finished(client, queued_id)["status"] == "cancelled"
    with pytest.raises(Refused, match="already cancelled"):
        client.call("cancel", job_id=queued_id)


def test_every_call_is_answered_at_once_while_a_job_is_admitted(running) -> None:
    """A large bed's admission (model, tiling, memory) takes seconds on the admission thread;
    meanwhile `jobs` answers within a second and lists the job as admitting."""
    _, _, client = running
    big = job(name="bigbed", grid={"nx": 7000, "ny": 7000}, controller={"regions": [4, 4]})
    answer: dict = {}
    submitting = threading.Thread(
        target=lambda: answer.update(outcome=_outcome(client, big, "bigbed-request"))
    )
    submitting.start()
    seen, slowest = set(), 0.0
    while submitting.is_alive():
        began = time.perf_counter()
        listed = client.call("jobs")[0]["jobs"]
        slowest = max(slowest, time.perf_counter() - began)
        seen |= {j["status"] for j in listed if j["name"] == "bigbed"}
    submitting.join()
    assert "admitting" in seen, "the admission ended before a listing saw it"
    assert slowest < 1.0, f"a listing took {slowest:.2f} s during the admission"
    again = _outcome(client, big, "bigbed-request")
    assert again == answer["outcome"], "the same request id answers as the first time"
    names = [j["name"] for j in client.call("jobs")[0]["jobs"]]
    assert names.count("bigbed") == (0 if answer["outcome"].startswith("refused") else 1)


def _outcome(client: Client, config: dict, request_id: str) -> str:
    """A submit's answer as text: the job id, or the refusal."""
    try:
        return client.call("submit", config=config, request_id=request_id)[0]["job_id"]
    except Refused as refused:
        return f"refused: {refused}"


def test_a_repeated_submit_request_returns_the_first_job(running) -> None:
    _, _, client = running
    first = client.call("submit", config=job(name="once"), request_id="once-request")[0]
    again = client.call("submit", config=job(name="once"), request_id="once-request")[0]
    assert again["job_id"] == first["job_id"] and again["layers"] == first["layers"]
    other = client.call("submit", config=job(name="once"), request_id="another-request")[0]
    assert other["job_id"] != first["job_id"]
    names = [j["name"] for j in client.call("jobs")[0]["jobs"]]
    assert names.count("once") == 2
    finished(client, first["job_id"])
    finished(client, other["job_id"])
