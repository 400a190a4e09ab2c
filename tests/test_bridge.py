"""The printer bridge in one process: `inkjet print` on a bridge with the test printer equals
the emulator's print; bad scans are refused and set aside, the layer waits and says why."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import SMALL_JOB, job_config, wait_until
from inkjet.cli import app
from inkjet.config import ConfigError, JobConfig, parse_job
from inkjet.model.grid import Grid
from inkjet.plant.bridge import BridgePlant, Waiting, make_plant, stem
from inkjet.plant.scans import Scan, from_grid, write_array, write_csv
from inkjet.plant.testprinter import TestPrinter
from inkjet.printing.closed_loop import run_job
from inkjet.printing.results import read_layer
from typer.testing import CliRunner

LEVELS = {"drop_levels_pl": {"volume_pl": 78.125, "max_drops": 12}}
GRID = Grid(12, 10, 0.125)


def job(directory: Path | None = None, **changes) -> JobConfig:
    """A small job, on the emulator or, given ``directory``, on a bridge there."""
    plant = {"printer": LEVELS}
    if directory is not None:
        plant |= {"kind": "bridge", "bridge": {"dir": str(directory), **changes}}
    return job_config(SMALL_JOB, name="bridged", seed=5, grid={"ny": 10}, plant=plant)


def test_inkjet_print_on_a_bridge_with_the_test_printer_equals_the_emulators_print(
    tmp_path: Path,
) -> None:
    bridged = job(tmp_path / "printer")
    (tmp_path / "job.yaml").write_text(yaml.safe_dump(bridged.model_dump(mode="json")))
    stop = threading.Event()
    printer = TestPrinter(tmp_path / "printer", bridged)
    thread = threading.Thread(target=printer.run, args=(stop,))
    thread.start()
    try:
        result = CliRunner().invoke(
            app, ["print", str(tmp_path / "job.yaml"), "--out", str(tmp_path / "out")]
        )
    finally:
        stop.set()
        thread.join()
    assert result.exit_code == 0, result.output
    for controller, run in run_job(job()).items():
        assert printer.printed[next(r for r in printer.printed if r.endswith(controller))] == 3
        for record in run.layers:
            stored = read_layer(tmp_path / "out", controller, record.layer)
            np.testing.assert_allclose(stored.pattern, record.pattern, rtol=0, atol=1e-9)
            np.testing.assert_allclose(stored.scan, record.scan, rtol=0, atol=1e-9)
            # the bridge has no true heights: the scan stands for them
            np.testing.assert_array_equal(stored.heights, stored.scan)
    sent = sorted(p.name for p in (tmp_path / "printer" / "outbox" / "printed").glob("*.png"))
    assert len(sent) == 6 and all(n.startswith("bridged-") for n in sent)


def bridged_plant(directory: Path, **changes) -> tuple[BridgePlant, JobConfig]:
    config = job(directory, **changes)
    plant = make_plant(config, "run")
    assert isinstance(plant, BridgePlant)
    return plant, config


def scan_path(directory: Path, suffix: str = ".csv") -> Path:
    return directory / "inbox" / f"{stem('run', 0)}_scan{suffix}"


def test_a_layer_waits_names_its_file_refuses_bad_scans_and_takes_a_good_one(
    tmp_path: Path,
) -> None:
    plant, _ = bridged_plant(tmp_path)
    grid, pattern = plant.bridge.grid, np.full(120, 300.0)
    with pytest.raises(Waiting, match=rf"layer 0: waiting for {scan_path(tmp_path)} \(or"):
        plant.print_layer(pattern, 0, patience=0.0)
    outbox = tmp_path / "outbox" / f"{stem('run', 0)}_levels.json"
    assert json.loads(outbox.read_text())["layer"] == 0 and outbox.with_suffix(".png").is_file()
    assert (tmp_path / "inbox").is_dir()  # ready for the printer's scan
    sent_at = outbox.stat().st_mtime_ns

    good = np.linspace(0.0, 0.05, grid.n)
    bad = {
        "NaN": (".csv", Scan(np.full((10, 12), np.nan), (0.125, 0.125)), "100.0% of the points"),
        "shape": (".npy", Scan(np.zeros((10, 5)), (0.125, 0.125)), "wrong shape"),
        "units": (".csv", Scan(np.zeros((10, 12)), (0.125, 0.125), "in"), "units must be"),
        "not a scan": (".csv", None, "not a scan"),
    }
    for what, (suffix, scan, reason) in bad.items():
        path = scan_path(tmp_path, suffix)
        if scan is None:
            path.write_text("x,y\n1,2\n")
        elif suffix == ".csv":
            write_csv(path, scan)
        else:
            write_array(path, scan)
        with pytest.raises(
            Waiting, match=f"was refused, moved to .*refused/{stem('run', 0)}_scan.*{reason}"
        ) as waiting:
            plant.print_layer(pattern, 0, patience=0.0)
        assert not path.exists(), what  # set aside, never deleted
        assert "timeout_s" not in str(waiting.value)
    refused = sorted(p.name for p in (tmp_path / "inbox" / "refused").iterdir())
    assert len([n for n in refused if n.endswith(".reason.txt")]) == 4
    assert len(refused) == 4 + 4 + 1  # each file, its reason, and the .npy's sidecar

    write_csv(scan_path(tmp_path), from_grid(good, grid))
    np.testing.assert_array_equal(plant.print_layer(pattern, 0, patience=0.0), good)
    np.testing.assert_array_equal(plant.heights, good)
    assert (tmp_path / "inbox" / "done" / scan_path(tmp_path).name).is_file()
    assert outbox.stat().st_mtime_ns == sent_at  # sent once, however often it was asked

    # a restarted bridge on the same folder sends nothing again and gets the same scan
    again, _ = bridged_plant(tmp_path)
    np.testing.assert_array_equal(again.print_layer(pattern, 0, patience=0.0), good)
    assert outbox.stat().st_mtime_ns == sent_at


def test_no_scan_within_the_timeout_is_said_and_the_layer_goes_on_waiting(
    tmp_path: Path,
) -> None:
    plant, _ = bridged_plant(tmp_path, timeout_s=0.2)

    def overdue() -> str:
        try:
            plant.print_layer(np.zeros(120), 0, patience=0.0)
        except Waiting as waiting:
            return "no scan within plant.bridge.timeout_s = 0.2 s" in str(waiting) and str(waiting)
        raise AssertionError("a layer without a scan came back")

    assert "waiting for" in wait_until(overdue, "the timeout to be reported", limit=10)
    write_array(scan_path(tmp_path, ".tif"), from_grid(np.full(120, 0.03), plant.bridge.grid))
    np.testing.assert_allclose(plant.print_layer(np.zeros(120), 0), 0.03, atol=1e-9)


def test_a_height_map_counts_once_its_sidecar_is_in_and_waits_saying_so(tmp_path: Path) -> None:
    plant, _ = bridged_plant(tmp_path)
    with pytest.raises(Waiting):
        plant.print_layer(np.zeros(120), 0, patience=0.0)  # sent
    path = scan_path(tmp_path, ".npy")
    write_array(path, from_grid(np.full(120, 0.01), plant.bridge.grid))
    sidecar = path.with_suffix(".json")
    sidecar.rename(tmp_path / "held.json")
    with pytest.raises(Waiting, match=r"_scan\.npy is in without its sidecar run_layer_000_scan"):
        plant.print_layer(np.zeros(120), 0, patience=0.0)
    assert path.is_file()  # not refused: still being written
    (tmp_path / "held.json").rename(sidecar)
    np.testing.assert_allclose(plant.print_layer(np.zeros(120), 0, patience=0.0), 0.01)


def test_a_scan_of_another_layer_or_print_or_from_before_the_sending_is_never_taken(
    tmp_path: Path,
) -> None:
    """Stale: written before its layer was sent (a file for layer 1 already in while layer 0
    waits). Mislabelled: its header or sidecar names another layer or run. Each is refused
    with its reason and set aside, and the layer takes the right scan after it."""
    plant, _ = bridged_plant(tmp_path)
    grid = plant.bridge.grid
    early, right = np.full(120, 0.04), np.full(120, 0.01)
    with pytest.raises(Waiting):
        plant.print_layer(np.zeros(120), 0, patience=0.0)  # layer 0 sent
    write_csv(tmp_path / "inbox" / f"{stem('run', 1)}_scan.csv", from_grid(early, grid))
    write_csv(scan_path(tmp_path), from_grid(right, grid))
    np.testing.assert_array_equal(plant.print_layer(np.zeros(120), 0, patience=0.0), right)
    time.sleep(0.02)  # the folder's clock moves on before layer 1 is sent
    with pytest.raises(Waiting, match=r"refused.*stale: written [\d.]+ s before layer 1 was sent"):
        plant.print_layer(np.zeros(120), 1, patience=0.0)
    name = f"{stem('run', 1)}_scan"
    mislabelled = {
        ".csv": (replace(from_grid(early, grid), layer=2), "it says layer 2, its name layer 1"),
        ".npy": (replace(from_grid(early, grid), run="other"), "it says run 'other'"),
    }
    for suffix, (scan, reason) in mislabelled.items():
        path = tmp_path / "inbox" / f"{name}{suffix}"
        write_csv(path, scan) if suffix == ".csv" else write_array(path, scan)
        with pytest.raises(Waiting, match=f"refused.*mislabelled: {reason}"):
            plant.print_layer(np.zeros(120), 1, patience=0.0)
        assert not path.exists()
    refused = tmp_path / "inbox" / "refused"
    assert len(list(refused.glob("*.reason.txt"))) == 3
    write_csv(tmp_path / "inbox" / f"{name}.csv", from_grid(right, grid))
    np.testing.assert_array_equal(plant.print_layer(np.zeros(120), 1, patience=0.0), right)
    # written before its layer was sent, but naming its run and layer: that vouches for it
    vouched = replace(from_grid(early, grid), run="run", layer=2)
    write_csv(tmp_path / "inbox" / f"{stem('run', 2)}_scan.csv", vouched)
    time.sleep(0.02)
    np.testing.assert_array_equal(plant.print_layer(np.zeros(120), 2, patience=0.0), early)


def test_the_bridge_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match=r"plant\.bridge\.dir: kind 'bridge' needs the folder"):
        parse_job({"plant": {"kind": "bridge", "printer": LEVELS}})
    with pytest.raises(ConfigError, match=r"plant\.printer\.drop_levels_pl: kind 'bridge' needs"):
        parse_job({"plant": {"kind": "bridge", "bridge": {"dir": "/tmp/x"}}})
    with pytest.raises(ConfigError, match=r"plant\.kind: Input should be 'sim' or 'bridge'"):
        parse_job({"plant": {"kind": "real"}})
    with pytest.raises(ConfigError, match=r"plant\.bridge\.max_dropout"):
        parse_job({"plant": {"bridge": {"max_dropout": 1.5}}})


def test_the_plant_sim_answers_a_bridged_layer_with_what_it_waits_for_then_its_scan(
    tmp_path: Path,
) -> None:
    from inkjet.runtime.messages import ArrayName, Kind, PlantPrintBody
    from inkjet.runtime.wire import Message, decode, encode
    from inkjet_plant_sim.service import PlantSim

    def ask(config: JobConfig) -> Message:
        body = PlantPrintBody(config=config.model_dump(mode="json"), controller="ol")
        arrays = {ArrayName.PATTERN: np.zeros(120), ArrayName.HEIGHTS: np.zeros(120)}
        query = Message(Kind.PLANT_PRINT, job="j1", layer=0, body=body, arrays=arrays)
        return decode(encode(PlantSim(None, None).answer(encode(query))))  # type: ignore[arg-type]

    config = job(tmp_path)
    waiting = ask(config)
    assert waiting.body.ok and "layer 0: waiting for" in waiting.body.data["waiting"]
    assert not waiting.arrays
    scan = np.full(120, 0.02)
    write_csv(tmp_path / "inbox" / f"{stem('j1_ol', 0)}_scan.csv", from_grid(scan, GRID))
    answer = ask(config)
    np.testing.assert_array_equal(answer.arrays[ArrayName.SCAN], scan)
    np.testing.assert_array_equal(answer.arrays[ArrayName.HEIGHTS], scan)

    (tmp_path / "file").write_text("")  # a bridge folder that cannot be one
    refused = ask(job(tmp_path / "file"))
    assert not refused.body.ok and "file" in refused.body.reason


def test_ctrl_c_cancels_inkjet_print_while_a_layer_waits(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys

    config = job(tmp_path / "printer").model_dump(mode="json")
    (tmp_path / "job.yaml").write_text(yaml.safe_dump(config))
    log = tmp_path / "print.log"
    inkjet = Path(sys.executable).with_name("inkjet")
    with open(log, "w") as out:
        printing = subprocess.Popen(
            [str(inkjet), "print", str(tmp_path / "job.yaml"), "--out", str(tmp_path / "out")],
            stdout=out,
            stderr=subprocess.STDOUT,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
    try:
        wait_until(lambda: "layer 0: waiting for" in log.read_text(), "the first layer to wait")
        printing.send_signal(signal.SIGINT)
        assert printing.wait(timeout=60) == 130
    finally:
        printing.kill()
    assert "interrupted: nothing written" in log.read_text()
    assert "Traceback" not in log.read_text() and not (tmp_path / "out").exists()
