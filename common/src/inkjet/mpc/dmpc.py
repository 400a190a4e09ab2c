"""Algorithm 1 in one process: :class:`DistributedMPC`, over the in-memory transport.

The shares and the coordinator's side are the same :class:`~inkjet.mpc.algorithm.ShareRun`
and :class:`~inkjet.mpc.algorithm.PriceRun` a cluster runs, and their link calls become the
same messages (:mod:`inkjet.mpc.links`); only the transport differs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import Protocol

import numpy as np

from inkjet.config import JobConfig
from inkjet.model.grid import Grid
from inkjet.model.regions import Region
from inkjet.model.tiles import Halo, Tile
from inkjet.mpc.algorithm import PriceRun, advance_all, warm_start_prices
from inkjet.mpc.exchange import ExchangePlan
from inkjet.mpc.links import MemoryTransport
from inkjet.mpc.price_step import PriceStep
from inkjet.mpc.problem import LayerData, LayerInputs, LayerQP, stacked
from inkjet.mpc.result import DMPCResult
from inkjet.mpc.settings import DMPCSettings
from inkjet.mpc.share import LayerOperator, Share
from inkjet.mpc.team import MIN_MEMBER_NODES, Team, TeamRun
from inkjet.resources import available_cores


class JobModel(Protocol):
    """What a DMPC is built from: a job's model (:class:`inkjet.mpc.job_model.ControlModel`)."""

    job: JobConfig
    qp: LayerQP
    grid: Grid
    regions: list[Region]

    @property
    def halo(self) -> Halo: ...

    def operator(self, tile: Tile) -> LayerOperator: ...


class DistributedMPC:
    """Algorithm 1 in one process: the shares and the coordinator's side over a MemoryTransport.

    ``shares`` lists the regions of each share (default: one share of all regions, whose
    operator covers the whole grid and is exact); each share's operator is made for its
    tile, its regions' rectangle widened by ``halo``, and it reads its neighbours' exports,
    exactly as on a cluster. Prices are warm-started from layer to layer (:attr:`prices`,
    :meth:`warm_start`). ``wire``: every message goes through the wire format (encoded and
    decoded), as it would between processes. ``threads``: each share runs as a
    :class:`~inkjet.mpc.team.Team` of up to this many members on threads, as a region worker
    runs its share (default: the cores), none with fewer than ``thread_nodes`` own nodes.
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
        threads: int | None = None,
        thread_nodes: int = MIN_MEMBER_NODES,
    ) -> None:
        self.qp, self.regions = qp, regions
        self.settings = settings = settings or DMPCSettings()
        plan = ExchangePlan.build(grid, regions, shares or [[r.index for r in regions]], halo)
        self.plan = plan

        def make_share(held: list[Region], tile: Tile) -> Share:
            return Share(qp, held, operator_for(tile), settings.local_solver, settings.dual_step)

        threads = available_cores() if threads is None else threads
        self.teams = [
            Team(grid, plan, k, halo, threads, make_share, thread_nodes)
            for k in range(len(plan.shares))
        ]
        self.shares = [member.share for team in self.teams for member in team.members]
        self.safe_step = PriceStep.safe_step_from([t.lipschitz_factors() for t in self.teams])
        self._prices = warm_start_prices(None, grid.n, qp.horizon)
        self.wire = wire

    @classmethod
    def from_model(
        cls,
        model: JobModel,
        shares: list[list[int]] | None = None,
        wire: bool = False,
        threads: int | None = None,
    ) -> DistributedMPC:
        """The job's DMPC: its QP, regions, sweeps, halo and settings; the rest as above."""
        settings = DMPCSettings.of(model.job.controller)
        return cls(
            model.qp, model.grid, model.regions, model.operator, model.halo, settings,
            shares, wire, threads,
        )  # fmt: skip

    @property
    def prices(self) -> np.ndarray:
        """λ by node (n, N) the next layer starts from: the last layer's, zero before the
        first unless :meth:`warm_start` set it. Read-only: the next solve starts from it."""
        return self._prices

    def warm_start(self, prices: np.ndarray | None) -> None:
        """Start the next layer from ``prices`` (λ by node, (n, N); None: zero), as a
        remodelled controller goes on from the last one's (a copy is kept)."""
        self._prices = warm_start_prices(prices, *self._prices.shape)

    def layer_data(self, inputs: LayerInputs) -> LayerData:
        """z and c as the shares compute them, for costs and comparisons with CMPC."""
        big_n, n = self.qp.horizon, self.prices.shape[0]
        z, c_u = np.empty((n, big_n)), np.empty((n, big_n))
        for share in self.shares:
            z[share.where], tile_c_u = share.layer_data(
                inputs.scan[share.tile.nodes], *_on_tile(share.tile, inputs)
            )
            c_u[share.where] = tile_c_u[share.own]
        c = np.concatenate([np.zeros(big_n * n), stacked(c_u)])
        u_bar = np.asarray(inputs.u_ref, dtype=float) / self.qp.v_nominal
        return LayerData(
            z=stacked(z), c=c, constant=self.qp.weights.r * float(np.vdot(u_bar, u_bar))
        )

    def solve(self, inputs: LayerInputs) -> DMPCResult:
        """One layer: Algorithm 1 from the scan, references and ū, prices warm-started."""
        price_run = PriceRun(
            self.qp, self.regions, self.plan.shares, self.safe_step,
            np.asarray(inputs.scan, dtype=float), self.prices, self.settings,
            self.settings.deadline(),
        )  # fmt: skip
        runs = [TeamRun(team, partial(_on_tile, inputs=inputs)) for team in self.teams]
        share_link, price_link = MemoryTransport(self.wire).links()
        while not price_run.done:
            moves = [price_run.advance(price_link)] + [advance_all(r, share_link) for r in runs]
            if not any(moves):
                raise RuntimeError("Algorithm 1 stalled in one process: a share misses a message")
        result = price_run.result
        assert result is not None
        self._prices = result.prices
        big_n, n = self.qp.horizon, self.prices.shape[0]
        e, u = np.empty((n, big_n)), np.empty((n, big_n))
        for share in self.shares:
            e[share.where], u[share.where] = share.errors[share.own], share.inputs[share.own]
        return replace(result, x=np.concatenate([stacked(e), stacked(u)]))


def _on_tile(tile: Tile, inputs: LayerInputs) -> tuple[np.ndarray, np.ndarray]:
    """r_0 … r_N and ū on a tile: what a share's run reads."""
    return inputs.references[:, tile.nodes], inputs.u_ref[:, tile.nodes]
