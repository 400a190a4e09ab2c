"""The dashboard's parts that need no browser: previews, pictures, settings, certificates."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from cryptography.hazmat.primitives.serialization import Encoding, pkcs12
from cryptography.x509.oid import NameOID
from inkjet.closed_loop import LayerRecord
from inkjet.config import JobConfig
from inkjet.grid import Grid
from inkjet.previews import downsample
from inkjet.runtime import cluster
from inkjet.runtime.certs import (
    CertificateError,
    create_ca,
    ensure_cluster,
    export_browser,
    issue,
)
from inkjet_coordinator.jobstore import JobStore
from inkjet_dashboard import render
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


def test_maps_are_drawn_bottom_row_first_and_the_error_about_zero() -> None:
    values = np.zeros((4, 8))
    values[0] = 1.0  # row 0 of the bed: the bottom of the picture
    image = pixels(render.map_png("heights", values))
    assert image.shape[1] == render.MAP_PIXELS and image.shape[0] == render.MAP_PIXELS // 2
    assert (image[-1] != image[0]).any() and (image[-1] == image[-1, 0]).all()
    error = pixels(render.map_png("error", np.array([[-1.0, 0.0, 1.0]])))
    middle = error[0, error.shape[1] // 2]
    assert abs(int(middle.max()) - int(middle.min())) < 20, "zero error is the neutral colour"


def test_the_convergence_and_bed_pictures_show_their_data() -> None:
    history = [{"iterations": 20 + i, "seconds": 0.5 + 0.1 * i} for i in range(5)]
    changes = {i + 1: list(np.logspace(0, -4, 15 + i)) for i in range(5)}
    plot = pixels(render.convergence_png(history, changes))
    assert (plot != 255).any(axis=2).mean() > 0.03
    open_loop = [{"controller": "ol", "iterations": 0, "seconds": 0.0}] * 5
    dmpc = [{"controller": "dmpc", **h} for h in history]
    mixed = pixels(render.convergence_png(open_loop + dmpc, changes))
    np.testing.assert_array_equal(mixed, plot)  # open loop's layers plan nothing: left out
    empty = pixels(render.convergence_png([], {}))  # before the first layer
    assert empty.shape == plot.shape
    bed = pixels(render.bed_png([40, 20], [[0, 19, 0, 19], [20, 39, 0, 19]], {0: "w1", 1: "w2"}))
    left, right = bed[bed.shape[0] // 4, 5], bed[bed.shape[0] // 4, -5]
    assert (left != right).any(), "two workers, two colours"


def test_the_dashboard_needs_the_cluster_s_certificates() -> None:
    with pytest.raises(ValidationError, match="needs the cluster's certificates"):
        DashboardSettings()
    with pytest.raises(RuntimeError, match="needs a secure cluster"):
        cluster.up(Path("/nonexistent"), 1, None, "x", 3000, secure=False, dashboard_port=0)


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
