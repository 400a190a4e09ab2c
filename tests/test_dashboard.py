"""The dashboard's parts that need no browser: previews, pictures, settings, certificates."""

from __future__ import annotations

import asyncio
import io
import json
import time
import zipfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aiohttp.test_utils import TestClient, TestServer
from cryptography.hazmat.primitives.serialization import Encoding, pkcs12
from cryptography.x509.oid import NameOID
from inkjet.config import JobConfig
from inkjet.model.grid import Grid
from inkjet.printing.closed_loop import LayerRecord, PrintRun
from inkjet.printing.previews import downsample
from inkjet.runtime import local_cluster
from inkjet.runtime.certs import (
    CertificateError,
    create_ca,
    ensure_cluster,
    export_browser,
    issue,
)
from inkjet.runtime.client import Refused
from inkjet.runtime.messages import ProgressBody, ReplyBody, RequestBody
from inkjet_coordinator.api import CoordinatorApi
from inkjet_coordinator.jobstore import JobState, JobStore
from inkjet_dashboard import render, web
from inkjet_dashboard.feed import Feed, JobProgress
from inkjet_dashboard.service import DashboardSettings
from PIL import Image
from pydantic import ValidationError


def test_a_preview_is_the_block_means_and_keeps_the_volume() -> None:
    rng = np.random.default_rng(0)
    heights = rng.random((1000, 700))
    small = downsample(heights, 320)
    assert small.shape == (250, 175) and max(small.shape) <= 320
    np.testing.assert_allclose(small[0, 0], heights[:4, :4].mean())
    np.testing.assert_allclose(small.mean(), heights.mean())  # 1000 and 700 divide by 4


def test_a_preview_averages_cut_edge_blocks_over_the_cells_they_have() -> None:
    values = np.arange(35.0).reshape(5, 7)
    small = downsample(values, 3)  # blocks of 3: the last row and column blocks are short
    assert small.shape == (2, 3)
    np.testing.assert_allclose(small[1, 2], values[3:, 6:].mean())
    np.testing.assert_array_equal(downsample(values, 7), values)  # small enough already
    with pytest.raises(ValueError, match="at least 1 cell"):
        downsample(values, 0)


def pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def drawn(name: str, values: np.ndarray) -> tuple[np.ndarray, render.Scale]:
    scale = render.Scale.of(name, values)
    return pixels(render.map_png(values, scale)), scale


def test_maps_are_drawn_bottom_row_first_and_the_error_about_zero() -> None:
    values = np.zeros((4, 8))
    values[0] = 1.0  # row 0 of the bed: the bottom of the picture
    image, _ = drawn("heights", values)
    map_rows = render.MAP_PIXELS // 2
    assert image.shape == (map_rows + render.BAR_HEIGHT, render.MAP_PIXELS, 3)
    bottom = image[map_rows - 1]
    assert (bottom != image[0]).any() and (bottom == bottom[0]).all()
    error, _ = drawn("error", np.array([[-1.0, 0.0, 1.0]]))
    middle = error[0, error.shape[1] // 2]
    assert abs(int(middle.max()) - int(middle.min())) < 20, "zero error is the neutral colour"


def test_a_map_s_colour_bar_runs_over_its_range_in_its_unit() -> None:
    heights = np.linspace(0.0, 0.12, 48).reshape(6, 8)  # mm: below a millimetre, shown in µm
    image, scale = drawn("heights", heights)
    assert (scale.unit, scale.factor) == ("µm", 1000.0)
    assert scale.shown() == {
        "label": "height",
        "unit": "µm",
        "low": 0.0,
        "high": pytest.approx(120.0),
        "text": "0 to 120 µm",
    }
    noise = render.Scale.of("heights", np.array([[3e-31, 0.10499]])).shown()["text"]
    assert noise == "0 to 105 µm", "written to the digits the range has"
    assert render.Scale.of("error", np.array([[-0.002]])).shown()["text"] == "−2 to 2 µm"
    bar = image[image.shape[0] - render.BAR_HEIGHT + 10]  # a row through the strip
    cells = image[: image.shape[0] - render.BAR_HEIGHT]
    np.testing.assert_array_equal(bar[8], cells[-1, 0])  # lowest: row 0, column 0
    np.testing.assert_array_equal(bar[image.shape[1] - 9], cells[0, -1])  # highest
    assert len({tuple(p) for p in bar[8 : image.shape[1] - 8]}) > 100, "a gradient"

    error = render.Scale.of("error", np.array([[-0.002, 0.0005]]))  # symmetric about zero
    assert (error.low, error.high, error.unit) == (-0.002, 0.002, "µm")
    assert render.Scale.of("heights", np.array([[0.5, 1.5]])).unit == "mm"
    drops = render.Scale.of("pattern", np.array([[0.0, 35.0]]))
    assert (drops.unit, drops.factor, drops.high, drops.label) == ("pL", 1.0, 35.0, "drop volume")
    tall, _ = drawn("pattern", np.ones((40, 4)))  # narrow: the canvas keeps the bar readable
    assert tall.shape[1] == render.BAR_WIDTH


def coloured(image: np.ndarray, colour: str) -> np.ndarray:
    """Where ``image`` is exactly ``colour`` (``#rrggbb``): a series' own pixels."""
    return np.all(image == tuple(bytes.fromhex(colour[1:])), axis=2)


def trace(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The columns a drawn curve covers and its mean row in each (rows grow downwards)."""
    columns = np.flatnonzero(mask.any(axis=0))
    assert columns.size > 10, "no curve drawn"
    return columns, np.array([np.flatnonzero(mask[:, k]).mean() for k in columns])


def straightness(columns: np.ndarray, rows: np.ndarray) -> tuple[float, float]:
    """The slope of the least-squares line through a trace, and the trace's largest
    distance from it (pixels)."""
    slope, offset = np.polyfit(columns, rows, 1)
    return float(slope), float(np.abs(rows - (slope * columns + offset)).max())


def test_the_convergence_and_bed_pictures_show_their_data() -> None:
    counts = [20, 21, 22, 23, 24]
    history = [{"iterations": k, "seconds": 0.5 + 0.1 * i} for i, k in enumerate(counts)]
    changes = {i + 1: list(np.logspace(0, -4, 15 + i)) for i in range(5)}
    plot = pixels(render.convergence_png(history, changes))
    width, box_height = render.PANEL[0], render.PANEL[1] - render.MARGIN[1] - render.MARGIN[3]
    bars, times, prices = (plot[:, k * width : (k + 1) * width] for k in range(3))
    # A bar per layer, as tall as its iterations (the bars stand on zero).
    blue = coloured(bars, "#4c72b0")
    columns = np.flatnonzero(blue.any(axis=0))
    runs = np.split(columns, np.flatnonzero(np.diff(columns) > 1) + 1)
    assert len(runs) == len(counts), "one bar per layer"
    bottom = np.flatnonzero(blue.any(axis=1))[-1]
    tall = np.array([bottom - np.flatnonzero(blue[:, run].any(axis=1))[0] for run in runs])
    np.testing.assert_allclose(tall / tall[-1], np.array(counts) / counts[-1], atol=0.01)
    # The planning time rises in a straight line (0.1 s a layer) over the chart's height.
    columns, rows = trace(coloured(times, "#dd8452"))
    slope, off = straightness(columns, rows)
    assert slope < 0 and off <= 2.5 and np.ptp(rows) > 0.8 * box_height, (slope, off)
    # The newest layer's price change falls straight on the log axis (geometric), drawn
    # strong (left of its label, top right); the older layers' in grey.
    green = coloured(prices, "#55a868")
    columns, rows = trace(green[:, : 3 * width // 4])
    slope, off = straightness(columns, rows)
    assert slope > 0 and off <= 2.5 and np.ptp(rows) > 0.6 * box_height, (slope, off)
    assert coloured(prices, "#bbbbbb").sum() > 300, "the older layers' curves"
    axes_only = pixels(render.convergence_png([], {}))  # before the first layer
    for colour in ("#4c72b0", "#dd8452", "#55a868"):
        assert not coloured(axes_only, colour).any(), "no data, no series drawn"
    open_loop = [{"controller": "ol", "iterations": 0, "seconds": 0.0}] * 5
    dmpc = [{"controller": "dmpc", **h} for h in history]
    mixed = pixels(render.convergence_png(open_loop + dmpc, changes))
    np.testing.assert_array_equal(mixed, plot)  # open loop's layers plan nothing: left out
    assert axes_only.shape == plot.shape
    errors = [  # DMPC's half open loop's: the lines apart, neither hiding the other
        {"controller": c, "layer": i, "rms_error_mm": k * i / 100, "max_abs_error_mm": k * i / 50}
        for c, k in (("ol", 1.0), ("dmpc", 0.5))
        for i in range(4)
    ]
    lines = pixels(render.errors_png(errors))
    blue = np.all(lines == (76, 114, 176), axis=2).sum()  # DMPC's colour, #4c72b0
    orange = np.all(lines == (221, 132, 82), axis=2).sum()  # open loop's, #dd8452
    assert blue > 100 and orange > 100, (blue, orange)
    bed = pixels(render.bed_png([40, 20], [[0, 19, 0, 19], [20, 39, 0, 19]], {0: "w1", 1: "w2"}))
    left, right = bed[bed.shape[0] // 4, 5], bed[bed.shape[0] // 4, -5]
    assert (left != right).any(), "two workers, two colours"


def test_the_dashboard_needs_the_cluster_s_certificates() -> None:
    with pytest.raises(ValidationError, match="needs the cluster's certificates"):
        DashboardSettings()
    with pytest.raises(RuntimeError, match="needs a secure cluster"):
        local_cluster.up(Path("/nonexistent"), 1, None, "x", 3000, secure=False, dashboard_port=0)


def test_a_browser_s_certificate_is_the_user_s_own_in_pkcs12(tmp_path: Path) -> None:
    create_ca(tmp_path)
    identity = issue(tmp_path, "alice")
    path = export_browser(identity, b"secret")
    assert path == tmp_path / "alice.p12" and path.stat().st_mode & 0o777 == 0o600
    key, certificate, others = pkcs12.load_key_and_certificates(path.read_bytes(), b"secret")
    assert key is not None and certificate is not None and len(others) == 1
    name = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
    assert name == "alice"
    assert certificate.public_bytes(Encoding.PEM) == identity.certificate.read_bytes()
    with pytest.raises(ValueError):
        pkcs12.load_key_and_certificates(path.read_bytes(), b"wrong")
    with pytest.raises(CertificateError, match="needs a password"):
        export_browser(identity, b"")


def test_a_missing_role_is_issued_under_the_ca_already_there(tmp_path: Path) -> None:
    ensure_cluster(tmp_path)
    ca = (tmp_path / "ca.pem").read_bytes()
    client = (tmp_path / "client.pem").read_bytes()
    (tmp_path / "viewer.pem").unlink()
    assert ensure_cluster(tmp_path) is True
    assert (tmp_path / "viewer.pem").is_file()
    assert (tmp_path / "ca.pem").read_bytes() == ca, "the CA stays"
    assert (tmp_path / "client.pem").read_bytes() == client, "handed-out certificates stay"
    assert ensure_cluster(tmp_path) is False


def test_the_newest_layer_s_maps_come_from_memory_and_equal_the_file(tmp_path: Path) -> None:
    store = JobStore(tmp_path)
    state = store.create(JobConfig.model_validate({"grid": {"nx": 6, "ny": 4}}))
    grid, rng = Grid(6, 4), np.random.default_rng(1)
    for layer in range(2):
        record = LayerRecord(layer, rng.random(24), rng.random(24), rng.random(24), 0.1, 3, True)
        store.save_layer(state.id, "dmpc", record, rng.random(24), grid, None)
    names = ("heights", "reference", "pattern")
    remembered = store.layer_maps(state.id, "dmpc", 1, names)
    on_disk = JobStore(tmp_path).layer_maps(state.id, "dmpc", 1, names)  # no memory: the file
    older = store.layer_maps(state.id, "dmpc", 0, names)
    for name in names:
        np.testing.assert_array_equal(remembered[name], on_disk[name])
        assert remembered[name].shape == (4, 6)
        assert not np.array_equal(older[name], on_disk[name])


def test_open_loop_and_dmpc_layers_are_counted_apart() -> None:
    from inkjet_dashboard.web import by_controller

    job = {"layers": 5, "controllers": ["ol", "dmpc"]}
    assert by_controller(0, job) == {"ol": 0, "dmpc": 0}
    assert by_controller(3, job) == {"ol": 3, "dmpc": 0}
    assert by_controller(7, job) == {"ol": 5, "dmpc": 2}
    assert by_controller(10, job) == {"ol": 5, "dmpc": 5}


def stored_job(tmp_path: Path) -> tuple[JobStore, JobState, dict[str, list[float]]]:
    """A job compared with open loop, two layers of each stored, the DMPC ones closer to the
    reference; and each layer's RMS error as numpy computes it, by controller."""
    store = JobStore(tmp_path)
    config = {"grid": {"nx": 8, "ny": 6}, "part": {"layers": 2}, "compare_open_loop": True}
    state = store.create(JobConfig.model_validate(config), owner="alice")
    grid, rng = Grid(8, 6), np.random.default_rng(4)
    rms: dict[str, list[float]] = {"ol": [], "dmpc": []}
    for controller, spread in (("ol", 0.02), ("dmpc", 0.005)):
        for layer in range(2):
            reference = np.full(48, 0.03 * (layer + 1))
            heights = reference + spread * rng.standard_normal(48)
            record = LayerRecord(layer, 30 * rng.random(48), heights, heights, 0.2, 7, True)
            store.save_layer(state.id, controller, record, reference, grid, None)
            rms[controller].append(float(np.sqrt(np.mean((heights - reference) ** 2))))
    return store, state, rms


def test_every_stored_layer_has_its_error_figures_from_memory_or_its_file(tmp_path: Path) -> None:
    store, state, rms = stored_job(tmp_path)
    remembered = store.layer_stats(state.id, "dmpc")
    from_files = JobStore(tmp_path).layer_stats(state.id, "dmpc")  # a restarted coordinator
    assert [s["rms_error_mm"] for s in remembered] == pytest.approx(rms["dmpc"], rel=1e-12)
    assert [s["rms_error_mm"] for s in from_files] == pytest.approx(rms["dmpc"], rel=1e-12)
    assert remembered == from_files
    last = store.load_layer(state.id, "dmpc", 1)  # the final layer: the metrics' figures
    metrics = PrintRun("dmpc", np.full(48, 0.06), [last]).metrics()
    assert from_files[-1]["rms_error_mm"] == pytest.approx(metrics["rms_error_mm"], rel=1e-12)
    assert from_files[-1]["max_abs_error_mm"] == pytest.approx(metrics["max_abs_error_mm"])


def test_each_layer_is_compared_with_open_loop_s_same_layer() -> None:
    history = [
        {"controller": "ol", "layer": 0, "rms_error_mm": 0.02, "max_abs_error_mm": 0.05},
        {"controller": "ol", "layer": 1, "rms_error_mm": 0.0, "max_abs_error_mm": 0.0},
        {"controller": "dmpc", "layer": 0, "rms_error_mm": 0.005, "max_abs_error_mm": 0.01},
        {"controller": "dmpc", "layer": 1, "rms_error_mm": 0.001, "max_abs_error_mm": 0.002},
    ]
    compared = web.against_open_loop(history)
    assert compared[:2] == history[:2], "open loop's own layers are not compared"
    assert compared[2]["rms_to_open_loop"] == pytest.approx(0.25)  # 75 % better
    assert compared[2]["open_loop_max_abs_error_mm"] == 0.05
    assert compared[3]["rms_to_open_loop"] is None, "no ratio to an error of zero"
    assert "rms_to_open_loop" not in history[2], "the coordinator's reply is left as it came"
    alone = web.against_open_loop(history[2:])  # a job that printed no open loop
    assert all("rms_to_open_loop" not in layer for layer in alone)


def progress(done: int, arrived: dict[int, float]) -> JobProgress:
    seen = JobProgress(ProgressBody(status="running", layers_done=done, layers=10))
    seen.arrived = arrived
    return seen


def test_the_eta_is_the_median_layer_of_the_controller_printing_now_times_those_left() -> None:
    started = 1_000_000.0
    job = {
        "status": "running",
        "layers": 10,
        "layers_total": 10,
        "layers_done": 3,
        "controllers": ["dmpc"],
        "started": datetime.fromtimestamp(started, UTC).isoformat(),
    }
    # layers of 10, 30 and 12 s (the first from the start): the median is 12 s
    eta = web.eta(job, progress(3, {1: started + 10, 2: started + 40, 3: started + 52}))
    assert eta == {"at": started + 52 + 12 * 7, "layer_seconds": 12.0, "lower_bound": False}

    both = job | {"layers": 5, "controllers": ["ol", "dmpc"], "layers_done": 2}
    # open loop prints first: its layers time DMPC's too, which take longer
    eta = web.eta(both, progress(2, {1: started + 4, 2: started + 8}))
    assert eta == {"at": started + 8 + 4 * 8, "layer_seconds": 4.0, "lower_bound": True}
    turned = both | {"layers_done": 5}  # open loop done, no DMPC layer timed yet
    assert web.eta(turned, progress(5, {k: started + 4 * k for k in range(1, 6)})) is None
    later = both | {"layers_done": 7}  # DMPC's own layers now, after a dashboard restart
    eta = web.eta(later, progress(7, {6: started + 100, 7: started + 120}))
    assert eta == {"at": started + 120 + 20 * 3, "layer_seconds": 20.0, "lower_bound": False}
    assert web.eta(job | {"status": "done"}, progress(3, {3: started})) is None
    assert web.eta(job, None) is None, "no progress seen: no ETA"


class StoreFeed(Feed):
    """A feed whose coordinator is the real API over a job store in this process (without
    Zenoh): every call it was asked is noted in ``asked``."""

    def __init__(self, store: JobStore) -> None:
        super().__init__(None, None, None)  # type: ignore[arg-type]
        self.api = CoordinatorApi.__new__(CoordinatorApi)  # no session, no runner: no workers
        self.api.store = store
        self.asked: list[tuple[str, str, dict[str, Any]]] = []

    async def call(
        self, user: str, action: str, job_id: str | None = None, **fields: Any
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        self.asked.append((user, action, fields))
        if action == "workers":
            return {"job": None, "workers": {}}, {}
        body = RequestBody(action=action, job_id=job_id, **fields)  # type: ignore[arg-type]
        answers = [answer for answer in self.api.handle(body, user)]
        arrays: dict[str, Any] = {}
        for answer in answers:
            assert isinstance(answer.body, ReplyBody)
            if not answer.body.ok:
                raise Refused(answer.body.reason)
            arrays |= answer.arrays
        return answers[0].body.data, arrays  # type: ignore[union-attr]


def test_the_page_gets_times_errors_scales_and_where_the_results_are(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store, state, rms = stored_job(tmp_path)
    started = time.time() - 30
    begun = datetime.fromtimestamp(started, UTC).isoformat()
    store.update(state.id, status="running", started=begun)
    feed = StoreFeed(store)
    body = ProgressBody(status="running", layers_done=4, layers=4, iterations=7, seconds=0.2)
    feed.progress[state.id] = progress(3, {1: started + 5, 2: started + 10, 3: started + 20})
    feed.progress[state.id].record(body, started + 28)
    monkeypatch.setattr(web, "user_of", lambda request: "alice")  # TLS is not tested here

    async def ask() -> tuple[dict[str, Any], dict[str, Any], bytes]:
        async with TestClient(TestServer(web.application(feed))) as client:
            listed = await (await client.get("/api/jobs")).json()
            detail = await (await client.get(f"/api/jobs/{state.id}")).json()
            picture = await (await client.get(f"/jobs/{state.id}/errors.png")).read()
            return listed, detail, picture

    listed, detail, picture = asyncio.run(ask())
    job = listed["jobs"][0]
    assert job["layers_done"] == 4 and job["layers_by_controller"] == {"ol": 2, "dmpc": 2}
    assert job["started"] is not None and job["finished"] is None
    # DMPC's layers (3 and 4 of the job): 10 and 8 s, so 9 s a layer, and none left
    assert job["eta"] == {
        "at": pytest.approx(started + 28),
        "layer_seconds": 9,
        "lower_bound": False,
    }
    history = detail["history"]
    assert [h["controller"] for h in history] == ["ol", "ol", "dmpc", "dmpc"]
    assert [h["rms_error_mm"] for h in history] == pytest.approx(rms["ol"] + rms["dmpc"])
    for layer in (0, 1):
        ratio = rms["dmpc"][layer] / rms["ol"][layer]
        assert history[2 + layer]["rms_to_open_loop"] == pytest.approx(ratio)
        assert ratio < 0.5, "DMPC's layers were printed closer to the reference"
    newest = store.layer_maps(state.id, "dmpc", 1, ("heights", "reference", "pattern"))
    assert detail["scales"]["heights"]["unit"] == "µm"
    assert detail["scales"]["heights"]["high"] == pytest.approx(1000 * newest["heights"].max())
    largest = np.abs(newest["heights"] - newest["reference"]).max()
    assert detail["scales"]["error"]["low"] == pytest.approx(-1000 * largest)
    drops = {"unit": "pL", "low": newest["pattern"].min(), "high": newest["pattern"].max()}
    assert {k: detail["scales"]["pattern"][k] for k in drops} == pytest.approx(drops)
    assert detail["results"] == str((tmp_path / "jobs" / state.id).resolve())
    assert set(detail["pictures"]) == set(web.PICTURES)
    assert pixels(picture).shape == (render.PANEL[1], 2 * render.PANEL[0], 3)


def layer_file(store: JobStore, state: JobState, controller: str, layer: int) -> dict[str, Any]:
    """A layer file as ``np.load`` reads it from the job's directory."""
    path = store.directory(state.id) / controller / f"layer_{layer:03d}.npz"
    with np.load(path) as data:
        return dict(data)


def test_a_preview_sends_any_stored_layer_s_maps_and_refuses_one_not_stored(
    tmp_path: Path,
) -> None:
    store, state, _ = stored_job(tmp_path)
    api = StoreFeed(JobStore(tmp_path)).api  # a restarted coordinator: no layer in memory

    def preview(**fields: Any) -> tuple[ReplyBody, dict[str, np.ndarray]]:
        body = RequestBody(action="preview", job_id=state.id, **fields)
        (answer,) = api.handle(body, "alice")
        assert isinstance(answer.body, ReplyBody)
        return answer.body, answer.arrays

    newest, arrays = preview()  # nothing asked: the newest, as before the fields existed
    assert (newest.data["controller"], newest.data["layer"]) == ("dmpc", 1)
    np.testing.assert_array_equal(arrays["pattern"], layer_file(store, state, "dmpc", 1)["pattern"])
    for fields, shown in (
        ({"controller": "ol", "layer": 0}, ("ol", 0)),
        ({"controller": "ol"}, ("ol", 1)),  # open loop's newest
        ({"layer": 0}, ("dmpc", 0)),  # the newest layer's controller, its first layer
    ):
        answer, arrays = preview(**fields)
        assert answer.ok and (answer.data["controller"], answer.data["layer"]) == shown, fields
        stored = layer_file(store, state, *shown)
        np.testing.assert_array_equal(arrays["heights"], stored["heights"])
        np.testing.assert_array_equal(arrays["error"], stored["heights"] - stored["reference"])
        np.testing.assert_array_equal(arrays["pattern"], stored["pattern"])
        assert answer.data["history"] == newest.data["history"], "every layer's figures still"
    for fields, reason in (
        ({"layer": 2}, f"no dmpc layer 2 in job {state.id}: 2 are stored, 0 to 1"),
        ({"controller": "cmpc"}, f"no cmpc layers in job {state.id}: it prints ol, dmpc"),
    ):
        answer, arrays = preview(**fields)
        assert (answer.ok, answer.reason, arrays) == (False, reason, {}), fields
    empty = store.create(JobConfig.model_validate({"grid": {"nx": 6, "ny": 4}}), owner="alice")
    (answer,) = api.handle(RequestBody(action="preview", job_id=empty.id, layer=0), "alice")
    assert answer.body.reason == f"no layer of job {empty.id} is stored yet"  # type: ignore[union-attr]
    (answer,) = api.handle(RequestBody(action="preview", job_id=state.id, layer=0), "bob")
    assert "is not yours" in answer.body.reason  # type: ignore[union-attr]


def test_the_layer_picker_gets_an_earlier_layer_s_maps_drawn_once_for_its_owner_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store, state, _ = stored_job(tmp_path)
    feed = StoreFeed(store)
    users = iter(["alice", "alice", "alice", "alice", "alice", "bob", "admin"])
    monkeypatch.setattr(web, "user_of", lambda request: next(users))
    base = f"/api/jobs/{state.id}/layers"

    async def ask() -> list[tuple[int, Any]]:
        async with TestClient(TestServer(web.application(feed))) as client:
            answers = []
            for path in (
                f"{base}/ol/0",
                f"/jobs/{state.id}/layers/ol/0/heights.png",
                f"/api/jobs/{state.id}",  # the newest layer's page is another drawing
                f"{base}/ol/0",  # again: drawn already
                f"{base}/dmpc/5",
                f"{base}/ol/0",  # bob: not his job, though it is drawn
                f"/jobs/{state.id}/layers/ol/0/error.png",  # the admin's: all jobs
            ):
                response = await client.get(path)
                body = await response.read()
                answers.append((response.status, body))
            return answers

    answers = asyncio.run(ask())
    assert [status for status, _ in answers] == [200, 200, 200, 200, 404, 403, 200]
    first = json.loads(answers[0][1])
    stored = layer_file(store, state, "ol", 0)
    error = stored["heights"] - stored["reference"]
    assert (first["controller"], first["layer"]) == ("ol", 0)
    assert first["scales"]["heights"]["high"] == pytest.approx(1000 * stored["heights"].max())
    assert first["scales"]["error"]["high"] == pytest.approx(1000 * np.abs(error).max())
    assert first["scales"]["pattern"]["high"] == pytest.approx(stored["pattern"].max())
    assert first["pictures"] == ["error", "heights", "pattern"]
    newest = json.loads(answers[2][1])  # the live page: the newest layer, DMPC's, unchanged
    assert newest["scales"]["heights"]["high"] != first["scales"]["heights"]["high"]
    assert json.loads(answers[3][1]) == first
    image, _ = drawn("heights", stored["heights"])  # the map the file's heights make
    np.testing.assert_array_equal(pixels(answers[1][1]), image)
    assert answers[4][1].decode() == f"no dmpc layer 5 in job {state.id}: 2 are stored, 0 to 1"
    layer_previews = [(user, f) for user, action, f in feed.asked if action == "preview" and f]
    assert layer_previews == [  # bob is asked as bob, and the coordinator refuses him
        ("alice", {"controller": "ol", "layer": 0}),
        ("alice", {"controller": "dmpc", "layer": 5}),
        ("bob", {"controller": "ol", "layer": 0}),
    ]


def finished_job(tmp_path: Path) -> tuple[JobStore, JobState, dict[str, bytes]]:
    """:func:`stored_job` done, with its metrics and final profile; and every file of its
    directory but the warm-start prices, read here: what its result is."""
    store, state, _ = stored_job(tmp_path)
    runs = {
        c: PrintRun(c, np.full(48, 0.06), [store.load_layer(state.id, c, k) for k in (0, 1)])
        for c in ("ol", "dmpc")
    }
    store.finish(state.id, runs, Grid(8, 6))
    store.update(state.id, status="done")
    directory = store.directory(state.id)
    files = {
        str(p.relative_to(directory)): p.read_bytes()
        for p in directory.rglob("*")
        if p.is_file() and not p.name.startswith("prices_")
    }
    return store, state, files


def test_a_result_sends_the_files_asked_for_and_refuses_one_not_in_it(tmp_path: Path) -> None:
    store, state, files = finished_job(tmp_path)
    api = StoreFeed(store).api
    asked = RequestBody(action="result", job_id=state.id, paths=["metrics.json", "job.yaml"])
    answers = list(api.handle(asked, "alice"))
    assert [sorted(a.arrays) for a in answers] == [["job.yaml"], ["metrics.json"]]
    for answer in answers:
        assert answer.body.data == {"status": "done", "files": 2}  # type: ignore[union-attr]
        ((path, content),) = answer.arrays.items()
        assert content.tobytes() == files[path]
    everything = list(api.handle(RequestBody(action="result", job_id=state.id), "alice"))
    assert {path for a in everything for path in a.arrays} == set(files) and len(files) == 8
    for paths in (["dmpc/prices_000.npy"], ["../state.json"], ["metrics.json", "nothing"]):
        body = RequestBody(action="result", job_id=state.id, paths=paths)
        (answer,) = api.handle(body, "alice")
        assert answer.body.reason == f"no file {paths[-1]!r} in job {state.id}'s result"  # type: ignore[union-attr]
    (answer,) = api.handle(RequestBody(action="result", job_id=state.id, paths=[]), "bob")
    assert "is not yours" in answer.body.reason  # type: ignore[union-attr]


def test_the_page_downloads_a_finished_job_s_files_and_all_of_them_as_a_zip(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store, state, files = finished_job(tmp_path)
    feed = StoreFeed(store)
    user = {"name": "alice"}
    monkeypatch.setattr(web, "user_of", lambda request: user["name"])
    monkeypatch.setattr(web, "ZIP_BATCH_BYTES", 40_000)  # a zip in several parts
    base = f"/jobs/{state.id}"

    async def ask() -> dict[str, Any]:
        async with TestClient(TestServer(web.application(feed))) as client:

            async def get(path: str, **headers: str) -> tuple[int, Any, bytes]:
                response = await client.get(path, headers=headers)
                return response.status, response.headers, await response.read()

            got = {
                "detail": await get(f"/api/jobs/{state.id}"),
                "metrics": await get(f"{base}/files/metrics.json", **{"Sec-Fetch-Site": "none"}),
                "profile": await get(f"{base}/files/final_profile.png"),
                "layer": await get(f"{base}/files/dmpc/layer_001.npz"),
                "missing": await get(f"{base}/files/metrics.yaml"),
                "zip": await get(f"{base}/results.zip", **{"Sec-Fetch-Site": "same-origin"}),
            }
            for site in ("cross-site", "same-site"):  # another site's page, or another port
                got[site] = await get(f"{base}/files/metrics.json", **{"Sec-Fetch-Site": site})
            user["name"] = "bob"
            got["bob"] = await get(f"{base}/files/metrics.json")
            return got

    got = asyncio.run(ask())
    detail = json.loads(got["detail"][2])
    assert detail["result_files"] == {path: len(content) for path, content in files.items()}
    status, headers, body = got["metrics"]
    assert (status, body, headers["Content-Type"]) == (
        200,
        files["metrics.json"],
        "application/json",
    )
    assert headers["Content-Disposition"] == 'attachment; filename="metrics.json"'
    status, headers, body = got["profile"]
    assert (status, body, headers["Content-Type"]) == (200, files["final_profile.png"], "image/png")
    assert headers["Content-Disposition"].startswith("inline")
    assert got["layer"][2] == files["dmpc/layer_001.npz"]
    assert got["layer"][1]["Content-Type"] == "application/octet-stream"
    assert got["missing"][:1] == (404,)
    assert got["missing"][2].decode() == f"no file 'metrics.yaml' in job {state.id}'s result"
    status, headers, body = got["zip"]
    assert (
        status == 200 and headers["Content-Disposition"] == f'attachment; filename="{state.id}.zip"'
    )
    with zipfile.ZipFile(io.BytesIO(body)) as archive:
        assert archive.testzip() is None
        unpacked = {name: archive.read(name) for name in archive.namelist()}
    assert unpacked == {f"{state.id}/{path}": content for path, content in files.items()}
    parts = [f["paths"] for u, action, f in feed.asked if action == "result" and u == "alice"]
    zipped = parts[4:]  # after the four single files
    assert len(zipped) > 2 and [p for part in zipped for p in part] == list(detail["result_files"])
    for site in ("cross-site", "same-site"):
        assert got[site][0] == 403 and b"another site" in got[site][2]
    assert got["bob"][0] == 403 and b"is not yours" in got["bob"][2]


def test_queued_jobs_get_an_eta_from_the_layers_timed_on_jobs_with_their_settings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = JobStore(tmp_path)
    grid = {"nx": 8, "ny": 6}

    def submitted(owner: str = "alice", layers: int = 2, ol: bool = False, **more: Any) -> str:
        config = {"grid": grid, "part": {"layers": layers}, "compare_open_loop": ol, **more}
        return store.create(JobConfig.model_validate(config), owner=owner).id

    def iso(at: float) -> str:
        return datetime.fromtimestamp(at, UTC).isoformat()

    t0 = 1_000_000.0
    done = submitted(ol=True, name="first", seed=9)  # open loop 1 s a layer, DMPC 5 and 6 s
    store.update(done, status="done", started=iso(t0), finished=iso(t0 + 13))
    running = submitted(layers=4)  # DMPC 3 s a layer so far, two left: ends at t0 + 112
    store.update(running, status="running", started=iso(t0 + 100))
    after = submitted(layers=5, ol=True)  # after the running one: 5 × (1 + 4) s
    bobs = submitted(owner="bob")  # a job alice cannot see, queued between
    last = submitted(layers=1)  # 4 s, but bob's job may be ahead of it
    other = submitted(grid={"nx": 10, "ny": 6})  # never timed: no ETA, nor after it
    behind = submitted()
    feed = StoreFeed(store)
    feed.progress[done] = progress(4, {1: t0 + 1, 2: t0 + 2, 3: t0 + 7, 4: t0 + 13})
    feed.progress[running] = progress(2, {1: t0 + 103, 2: t0 + 106})
    monkeypatch.setattr(web, "user_of", lambda request: "alice")

    async def ask() -> list[dict[str, Any]]:
        async with TestClient(TestServer(web.application(feed))) as client:
            first = await (await client.get("/api/jobs")).json()
            again = await (await client.get("/api/jobs")).json()
            assert again == first
            return first["jobs"]

    etas = {job["id"]: job["eta"] for job in asyncio.run(ask())}
    assert bobs not in etas
    assert etas[running] == {"at": t0 + 112, "layer_seconds": 3.0, "lower_bound": False}
    per_layer = {"ol": 1.0, "dmpc": 4.0}  # the medians of (1, 1) and of (5, 6, 3, 3)
    assert etas[after] == {
        "at": t0 + 137,
        "starts": t0 + 112,
        "per_layer": per_layer,
        "lower_bound": False,
    }
    assert etas[last] == {
        "at": t0 + 141,
        "starts": t0 + 137,
        "per_layer": {"dmpc": 4.0},
        "lower_bound": True,
    }
    assert etas[other] is None and etas[behind] is None and etas[done] is None
    documents = [job for user, action, f in feed.asked if action == "result" for job in f["paths"]]
    assert documents == ["job.yaml"] * 5, "each job's document fetched once: done to other"
