"""Algorithm 1 in one process: :class:`DistributedMPC`, over the in-memory transport.

The shares and the coordinator's side are the same :class:`~inkjet.mpc.algorithm.ShareRun`
and :class:`~inkjet.mpc.algorithm.PriceRun` a cluster runs, and their link calls become the
same messages (:mod:`inkjet.runtime.links`); only the transport differs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from inkjet.grid import Grid
from inkjet.mpc.algorithm import DMPCResult, PriceRun, ShareRun
from inkjet.mpc.exchange import ExchangePlan
from inkjet.mpc.price_step import PriceStep
from inkjet.mpc.problem import LayerData, LayerQP, stacked
from inkjet.mpc.share import LayerOperator, LocalSolver, Share
from inkjet.regions import Region
from inkjet.runtime.links import MemoryTransport
from inkjet.sweep import Band


class DistributedMPC:
    """Algorithm 1 in one process: the shares and the coordinator's side over a MemoryTransport.

    ``shares`` lists the regions of each share (default: one share of all regions, whose
    operator covers the whole grid and is exact); each share's operator is made for its
    rows widened by ``halo_rows`` rows, and it reads its neighbours' exports, exactly as on a
    cluster. Prices are warm-started from layer to layer. ``wire``: every message goes
    through the wire format (encoded and decoded), as it would between processes.
    """

    def __init__(
        self,
        qp: LayerQP,
        grid: Grid,
        regions: list[Region],
        operator_for: Callable[[Band], LayerOperator],
        halo_rows: int,
        tolerance: float = 1e-4,
        max_iterations: int = 500,
        solver: LocalSolver = "closed_form",
        shares: list[list[int]] | None = None,
        max_seconds: float | None = None,
        wire: bool = False,
    ) -> None:
        self.qp, self.regions = qp, regions
        plan = ExchangePlan.build(grid, regions, shares or [[r.index for r in regions]], halo_rows)
        self.plan = plan
        self.shares = [
            Share(qp, [regions[j] for j in held], operator_for(band), solver)
            for held, band in zip(plan.shares, plan.bands, strict=True)
        ]
        self.exchanges = [plan.view(k, share.nodes) for k, share in enumerate(self.shares)]
        self.safe_step = PriceStep.safe_step_from([s.lipschitz_factors() for s in self.shares])
        self.tolerance, self.max_iterations, self.max_seconds = (
            tolerance,
            max_iterations,
            max_seconds,
        )
        self.prices = np.zeros((grid.n, qp.horizon))
        self.wire = wire

    def layer_data(
        self, heights: np.ndarray, references: np.ndarray, u_ref: np.ndarray
    ) -> LayerData:
        """z and c as the shares compute them, for costs and comparisons with CMPC."""
        big_n, n = self.qp.horizon, self.prices.shape[0]
        z, c_u = np.empty((n, big_n)), np.empty((n, big_n))
        for share in self.shares:
            z[share.where], c_u[share.where] = share.layer_data(
                heights[share.band.span], references[:, share.band.span], u_ref[:, share.where]
            )
        c = np.concatenate([np.zeros(big_n * n), stacked(c_u)])
        u_bar = np.asarray(u_ref, dtype=float) / self.qp.v_nominal
        return LayerData(
            z=stacked(z), c=c, constant=self.qp.weights.r * float(np.vdot(u_bar, u_bar))
        )

    def solve(self, heights: np.ndarray, references: np.ndarray, u_ref: np.ndarray) -> DMPCResult:
        """One layer from the scan ``heights`` (mm), r_0 … r_N (mm) and ū (pL)."""
        deadline = None if self.max_seconds is None else time.perf_counter() + self.max_seconds
        price_run = PriceRun(
            self.qp, self.regions, self.plan.shares, self.safe_step, self.tolerance,
            self.max_iterations, np.asarray(heights, dtype=float), self.prices, deadline,
        )  # fmt: skip
        runs = [
            ShareRun(share, exchange, references[:, share.band.span], u_ref[:, share.where])
            for share, exchange in zip(self.shares, self.exchanges, strict=True)
        ]
        share_link, price_link = MemoryTransport(self.wire).links()
        while not price_run.done:
            moved = price_run.advance(price_link)
            for run in runs:
                while run.advance(share_link):
                    moved = True
            if not moved:
                raise RuntimeError("Algorithm 1 stalled in one process: a share misses a message")
        result = price_run.result
        assert result is not None
        self.prices = result.prices
        big_n, n = self.qp.horizon, self.prices.shape[0]
        errors, inputs = np.empty((n, big_n)), np.empty((n, big_n))
        for run in runs:
            errors[run.share.where] = run.primal[:, :big_n]
            inputs[run.share.where] = run.primal[:, big_n:]
        return replace(result, x=np.concatenate([stacked(errors), stacked(inputs)]))
