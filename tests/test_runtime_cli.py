"""The cluster commands of the ``inkjet`` CLI against a cluster it starts itself."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from inkjet.cli import app
from inkjet.runtime.processes import free_port
from typer.core import TyperGroup, TyperOption
from typer.main import get_command
from typer.testing import CliRunner

pytestmark = pytest.mark.cluster
runner = CliRunner()
JOB = {
    "name": "clijob",
    "grid": {"nx": 10, "ny": 10},
    "part": {"shape": "square", "layers": 2},
    "controller": {"regions": [2, 1], "horizon": 2},
}


def invoke(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A directory with a job file and a cluster brought up by `inkjet cluster up`."""
    directory = tmp_path_factory.mktemp("cli")
    previous = os.getcwd()
    os.chdir(directory)
    (directory / "job.yaml").write_text(yaml.safe_dump(JOB))
    try:
        result = invoke("cluster", "up", "--workers", "2", "--namespace", "clitest")
        assert result.exit_code == 0, result.output
        assert Path(".inkjet/cluster.json").is_file()
        yield directory
    finally:
        invoke("cluster", "down")
        os.chdir(previous)


def test_every_runtime_command_documents_every_option() -> None:
    root = get_command(app)
    assert isinstance(root, TyperGroup)
    group = root.commands["cluster"]
    assert isinstance(group, TyperGroup)
    commands = [
        root.commands[n] for n in ("submit", "jobs", "status", "result", "workers", "cancel")
    ] + list(group.commands.values())
    for command in commands:
        assert command.help, command.name
        for param in command.params:
            if isinstance(param, TyperOption):
                assert param.help, f"{command.name} {param.name}"
        names = {p.name for p in command.params}
        if command.name not in ("up", "down", "certs"):
            assert {"endpoint", "namespace"} <= names, command.name


def test_every_cluster_command_takes_the_same_connection_options() -> None:
    """The connection options are declared once: same help, env and default everywhere."""
    root = get_command(app)
    assert isinstance(root, TyperGroup)
    seen: dict[str, tuple] = {}
    for name in ("submit", "jobs", "status", "result", "workers", "cancel"):
        options = {p.name: p for p in root.commands[name].params if isinstance(p, TyperOption)}
        for option in ("endpoint", "namespace", "certs", "user", "timeout"):
            param = options[option]
            described = (param.opts, param.help, param.envvar)
            assert seen.setdefault(option, described) == described, f"{name} --{option}"
    defaults = {n: {p.name: p.default for p in root.commands[n].params} for n in ("jobs", "result")}
    assert defaults["jobs"]["timeout"] == 30.0 and defaults["result"]["timeout"] == 120.0


def test_submit_follows_the_job_and_the_other_commands_see_it(workdir: Path) -> None:
    result = invoke("submit", "job.yaml")
    assert result.exit_code == 0, result.output
    job_id = re.search(r"(clijob-\S+)", result.output).group(1)
    assert f"job {job_id} done" in result.output
    listing = invoke("jobs")
    assert listing.exit_code == 0 and job_id in listing.output and "done" in listing.output
    status = invoke("status", job_id)
    assert status.exit_code == 0 and "done (ol 2/2, dmpc 2/2)" in status.output
    fetched = invoke("result", job_id, "--out", "out")
    assert fetched.exit_code == 0, fetched.output
    assert (workdir / "out" / "metrics.json").is_file()
    assert (workdir / "out" / "dmpc" / "layer_001.npz").is_file()
    workers = invoke("workers")
    assert workers.exit_code == 0 and "worker-1" in workers.output
    again = invoke("cancel", job_id)
    assert again.exit_code == 2 and "already done" in again.output


def test_submit_checks_the_job_locally_first(workdir: Path) -> None:
    (workdir / "bad.yaml").write_text(yaml.safe_dump({**JOB, "grid": {"nx": 1, "ny": 10}}))
    result = invoke("submit", "bad.yaml")
    assert result.exit_code == 2
    assert "grid.nx" in result.output and "not a valid job" in result.output


def test_unknown_jobs_and_missing_routers_are_clear_errors(workdir: Path) -> None:
    result = invoke("status", "no-such-job")
    assert result.exit_code == 2 and "no job 'no-such-job'" in result.output
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    result = invoke("jobs", "--endpoint", nowhere)
    assert result.exit_code == 2
    assert f"no Zenoh router at {nowhere}" in result.output


def test_a_user_made_after_cluster_up_is_told_to_restart_and_is_admitted_after_it(
    workdir: Path,
) -> None:
    """The router admits the users it found at start: a later one hears why it sees no
    coordinator and what to do, and after a restart on the same ports it is in."""
    before = json.loads(Path(".inkjet/cluster.json").read_text())
    made = invoke("cluster", "certs", ".inkjet/certs", "--user", "latecomer")
    assert made.exit_code == 0 and "admits 'latecomer' once restarted" in made.output
    refused = invoke("jobs", "--user", "latecomer")
    assert refused.exit_code == 2
    assert "'latecomer' is not admitted by the local cluster" in refused.output
    assert "inkjet cluster down && inkjet cluster up" in refused.output
    assert invoke("cluster", "down").exit_code == 0
    restarted = invoke("cluster", "up", "--workers", "2", "--namespace", "clitest")
    assert restarted.exit_code == 0, restarted.output
    after = json.loads(Path(".inkjet/cluster.json").read_text())
    assert (after["endpoint"], after["dashboard"]) == (before["endpoint"], before["dashboard"])
    admitted = invoke("jobs", "--user", "latecomer")
    assert admitted.exit_code == 0, admitted.output


def test_a_submit_that_outwaits_its_timeout_asks_again_and_makes_one_job(workdir: Path) -> None:
    """With a timeout shorter than the admission, submit says the job is still being admitted,
    asks the same request again and follows the one job it made."""
    big = {**JOB, "name": "bigjob", "grid": {"nx": 7000, "ny": 7000}}
    big["controller"] = {"regions": [4, 4], "horizon": 1}
    Path("big.yaml").write_text(yaml.safe_dump(big))
    result = invoke("submit", "big.yaml", "--timeout", "0.5", "--no-wait")
    assert "still being admitted" in result.output, result.output
    listing = invoke("jobs").output
    assert listing.count("bigjob") <= 1
    if result.exit_code == 0:  # admitted: one job, cancel it before it prints
        job_id = re.search(r"(bigjob-\S+)", result.output).group(1)
        assert listing.count("bigjob") == 1
        assert invoke("cancel", job_id).exit_code == 0
    else:  # refused for its memory, once, and nothing stored
        assert "too large" in result.output and "bigjob" not in listing


HEAVY = {"scipy", "matplotlib", "piqp", "clarabel", "numba", "trimesh"}
"""What a command that neither solves nor plots must not load (seconds of imports)."""


def loaded_by(*args: str) -> set[str]:
    """The heavy packages ``inkjet ARGS`` imported, run in a process of its own."""
    code = (
        "import sys\nfrom inkjet.cli import main\nsys.argv = ['inkjet', *sys.argv[1:]]\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        f"print('LOADED', *sorted({{m.split('.')[0] for m in sys.modules}} & set({sorted(HEAVY)})))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, check=True
    )
    line = next(x for x in done.stdout.splitlines() if x.startswith("LOADED"))
    return set(line.split()[1:])


def test_the_quick_commands_load_no_solver_plot_or_scipy(workdir: Path) -> None:
    job_id = re.search(r"(clijob-\S+)", invoke("submit", "job.yaml").output).group(1)
    for args in (
        ["--help"],
        ["submit", "--help"],
        ["example-job"],
        ["validate", "job.yaml"],
        ["jobs"],
        ["status", job_id],
    ):
        assert loaded_by(*args) == set(), args
    assert "scipy" in loaded_by("print", "--nx", "10", "--ny", "10", "--layers", "1", "--out", "o")
