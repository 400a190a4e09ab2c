"""Algorithm 1 in one process: :class:`DistributedMPC`, over the in-memory transport.

The shares and the coordinator's side are the same :class:`~inkjet.mpc.algorithm.ShareRun`
and :class:`~inkjet.mpc.algorithm.PriceRun` a cluster runs, and their link calls become the
same messages (:mod:`inkjet.runtime.links`); only the transport differs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Protocol

import numpy as np

from inkjet.config import JobConfig
from inkjet.grid import Grid
from inkjet.mpc.algorithm import PriceRun, ShareRun
from inkjet.mpc.exchange import ExchangePlan
from inkjet.mpc.price_step import PriceStep
from inkjet.mpc.problem import LayerData, LayerInputs, LayerQP, stacked
from inkjet.mpc.result import DMPCResult
from inkjet.mpc.settings import DMPCSettings
from inkjet.mpc.share import LayerOperator, Share
from inkjet.regions import Region
from inkjet.runtime.links import MemoryTransport
from inkjet.tiles import Halo, Tile


class JobModel(Protocol):
    """What a DMPC is built from: a job's model (:class:`inkjet.assembly.ControlModel`)."""

    job: JobConfig
    qp: LayerQP
    grid: Grid
    regions: list[Region]
    halo: Halo

    def operator(self, tile: Tile) -> LayerOperator: ...


class DistributedMPC:
    """Algorithm 1 in one process: the shares and the coordinator's side over a MemoryTransport.

    ``shares`` lists the regions of each share (default: one share of all regions, whose
    operator covers the whole grid and is exact); each share's operator is made for its
    tile, its regions' rectangle widened by ``halo``, and it reads its neighbours' exports,
    exactly as on a cluster. Prices are warm-started from layer to layer. ``wire``: every
    message goes through the wire format (encoded and decoded), as it would between
    processes.
    """

    def __init__(
        self,
        qp: LayerQP,
        grid: Grid,
        regions: list[Region],
        operator_for: Callable[[Tile], LayerOperator],
        halo: Halo,
        settings: DMPCSettings | None = None,
        shares: list[list[int]] | None = None,
        wire: bool = False,
    ) -> None:
        self.qp, self.regions = qp, regions
        self.settings = settings or DMPCSettings()
        plan = ExchangePlan.build(grid, regions, shares or [[r.index for r in regions]], halo)
        self.plan = plan
        self.shares = [
            Share(
                qp,
                [regions[j] for j in held],
                operator_for(tile),
                self.settings.local_solver,
                self.settings.dual_step,
            )
            for held, tile in zip(plan.shares, plan.tiles, strict=True)
        ]
        self.exchanges = [plan.view(k, share.nodes) for k, share in enumerate(self.shares)]
        self.safe_step = PriceStep.safe_step_from([s.lipschitz_factors() for s in self.shares])
        self.prices = np.zeros((grid.n, qp.horizon))
        self.wire = wire

    @classmethod
    def from_model(
        cls, model: JobModel, shares: list[list[int]] | None = None, wire: bool = False
    ) -> DistributedMPC:
        """The job's DMPC: its QP, regions, sweeps, halo and settings; the rest as above."""
        settings = DMPCSettings.of(model.job.controller)
        return cls(
            model.qp, model.grid, model.regions, model.operator, model.halo, settings,
            shares, wire,
        )  # fmt: skip

    def layer_data(self, inputs: LayerInputs) -> LayerData:
        """z and c as the shares compute them, for costs and comparisons with CMPC."""
        big_n, n = self.qp.horizon, self.prices.shape[0]
        z, c_u = np.empty((n, big_n)), np.empty((n, big_n))
        for share in self.shares:
            z[share.where], tile_c_u = share.layer_data(
                inputs.scan[share.tile.nodes], *self._on_share(share, inputs)
            )
            c_u[share.where] = tile_c_u[share.own]
        c = np.concatenate([np.zeros(big_n * n), stacked(c_u)])
        u_bar = np.asarray(inputs.u_ref, dtype=float) / self.qp.v_nominal
        return LayerData(
            z=stacked(z), c=c, constant=self.qp.weights.r * float(np.vdot(u_bar, u_bar))
        )

    @staticmethod
    def _on_share(share: Share, inputs: LayerInputs) -> tuple[np.ndarray, np.ndarray]:
        """r_0 … r_N and ū on the share's tile: what its ShareRun reads."""
        nodes = share.tile.nodes
        return inputs.references[:, nodes], inputs.u_ref[:, nodes]

    def solve(self, inputs: LayerInputs) -> DMPCResult:
        """One layer: Algorithm 1 from the scan, references and ū, prices warm-started."""
        price_run = PriceRun(
            self.qp, self.regions, self.plan.shares, self.safe_step,
            np.asarray(inputs.scan, dtype=float), self.prices, self.settings,
            self.settings.deadline(),
        )  # fmt: skip
        runs = [
            ShareRun(share, exchange, *self._on_share(share, inputs))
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
        e, u = np.empty((n, big_n)), np.empty((n, big_n))
        for run in runs:
            share = run.share
            e[share.where], u[share.where] = share.errors[share.own], share.inputs[share.own]
        return replace(result, x=np.concatenate([stacked(e), stacked(u)]))
