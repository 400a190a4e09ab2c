"""Admission at submit: a job is refused, with the estimate and the limit, when its grid,
the queue or its memory per worker (by the largest tile with its halo) is over the
coordinator's limits, with the reason when the cluster does not run its controller, and
when the tiling it forces cannot work."""

from __future__ import annotations

import pytest
from helpers import job_config
from inkjet.config import JobConfig
from inkjet.model.tiling import Tiling
from inkjet.mpc.job_model import build_control_model
from inkjet.resources import share_bytes
from inkjet_coordinator.api import PROCESS_BASE_GB, Admission, worker_memory_gb


def job(nx: int = 60, ny: int = 60, kind: str = "dmpc") -> JobConfig:
    return job_config(grid={"nx": nx, "ny": ny}, controller={"kind": kind})


def test_a_job_within_every_limit_is_admitted() -> None:
    assert Admission().refusal(job(), queued=0, workers=2) == ""


def test_a_grid_over_the_node_limit_is_refused_naming_both() -> None:
    reason = Admission(max_nodes=3000).refusal(job(60, 60), queued=0, workers=2)
    assert "3,600 nodes" in reason and "limit of 3,000" in reason and "max_nodes" in reason
    assert Admission(max_nodes=3600).refusal(job(60, 60), queued=0, workers=2) == ""


def test_a_full_queue_refuses_the_next_job() -> None:
    limits = Admission(max_queued=2)
    assert limits.refusal(job(), queued=1, workers=2) == ""
    reason = limits.refusal(job(), queued=2, workers=2)
    assert "queue full: 2 jobs" in reason and "limit is 2" in reason


@pytest.mark.parametrize("workers", [1, 4])
def test_memory_per_worker_is_estimated_for_the_live_workers(workers: int) -> None:
    need = worker_memory_gb(job(), workers)
    limits = Admission(worker_memory_gb=need * 0.99)
    reason = limits.refusal(job(), queued=0, workers=workers)
    assert f"each of its {workers} workers would need about {need:.1f} GB" in reason
    assert Admission(worker_memory_gb=need).refusal(job(), queued=0, workers=workers) == ""
    assert limits.refusal(job(kind="ol"), queued=0, workers=workers) == "", "no workers used"


def test_a_controller_class_of_ones_own_is_refused_it_runs_in_one_process() -> None:
    custom = JobConfig.model_validate(
        {"controller": {"kind": "custom", "class": "mymodule:MyController"}}
    )
    reason = Admission().refusal(custom, queued=0, workers=2)
    assert "controller.kind 'custom'" in reason and "'mymodule:MyController'" in reason
    assert "runs in one process" in reason and "inkjet print" in reason
    cmpc = Admission().refusal(job(kind="cmpc"), queued=0, workers=2)
    assert "the cluster runs dmpc and ol" in cmpc and "inkjet print" in cmpc


def test_memory_per_worker_goes_with_the_largest_tile_with_its_halo() -> None:
    """A 3000 × 2000 bed (beyond any fixed grid bound) on 16 workers: 8 × 2 tiles of
    375 × 1000 nodes, each widened by the halo on its inner sides (one side across y)."""
    bed = JobConfig.model_validate(
        {"grid": {"nx": 3000, "ny": 2000}, "controller": {"regions": [8, 8]}}
    )
    model = build_control_model(bed)
    assert model.tiling(16) == Tiling(8, 2)
    halo = model.halo
    largest = (375 + halo.x_minus + halo.x_plus) * (1000 + max(halo.y_minus, halo.y_plus))
    expected = PROCESS_BASE_GB + share_bytes(largest, bed.controller.horizon) / 2**30
    assert worker_memory_gb(bed, 16, model) == pytest.approx(expected)
    shares = [worker_memory_gb(bed, w, model) - PROCESS_BASE_GB for w in (4, 16)]
    assert shares[1] < shares[0] / 3
    assert Admission().refusal(bed, queued=0, workers=16) == ""


def test_a_forced_tiling_narrower_than_its_halo_is_refused() -> None:
    """Regions of 15 columns: a tile of one is narrower than the 20-column halo."""
    forced = JobConfig.model_validate({"controller": {"regions": [4, 3], "tiles": [4, 1]}})
    reason = Admission().refusal(forced, queued=0, workers=4)
    assert "controller.tiles [4, 1]" in reason and "15 columns wide" in reason
    halo = build_control_model(forced).halo.x_minus
    assert f"halo of {halo}" in reason and "at most tx = 2 fits" in reason
    whole = JobConfig.model_validate({"controller": {"regions": [4, 3], "tiles": [2, 1]}})
    assert Admission().refusal(whole, queued=0, workers=4) == ""
