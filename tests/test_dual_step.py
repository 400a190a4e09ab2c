"""The dual steps of Algorithm 1 (``controller.dual_step``, :mod:`inkjet.mpc.price_step`).

* Every step reaches the CMPC optimum at the default Λ: the cost of its pattern within
  1e-5 of Clarabel's and piqp's, and at a tighter Λ the KKT conditions of the dual — F x = z
  where x is the Lagrangian's minimiser at the final prices, with no duality gap.
* Every step gives the same bits for any split into shares (the rules read only sums added
  in region order, the shares' arrays are moved node by node), through the wire format too,
  and the whole grid's solve to the halo's tolerance on tiles.
* The share's kernels are the array expressions bit for bit; the rules' safeguards hold.
* The default takes fewer iterations than the paper's BB on a fixed closed loop, and a bad
  setting is refused naming the field and the allowed values.
"""

from __future__ import annotations

import typing
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from helpers import job_config
from inkjet.config import ConfigError, ControllerConfig, DualStep, load_job
from inkjet.model.droplet import PICOLITRE_MM3
from inkjet.model.grid import Grid
from inkjet.model.halo import HALO_TOLERANCE, measure_halos
from inkjet.model.regions import partition
from inkjet.model.sweep import PRECISIONS
from inkjet.model.tiling import RegionGrid, Tiling
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.job_model import build_control_model
from inkjet.mpc.price_step import Decision, NesterovStep, SafeguardedStep, Step, line_11
from inkjet.mpc.problem import (
    LayerData,
    LayerInputs,
    LayerQP,
    MPCProblem,
    Weights,
    by_node,
    stacked,
)
from inkjet.mpc.settings import DMPCSettings
from inkjet.mpc.share import NODE_BLOCK_FACTOR, Share
from inkjet.printing.closed_loop import run_job
from test_mpc import LAYER, SOLVERS, SQUARE, TRAY, V0, case, cmpc, everything, operator

METHODS: tuple[DualStep, ...] = typing.get_args(DualStep)


def lagrangian_minimum(problem: MPCProblem, data: LayerData, prices: np.ndarray) -> np.ndarray:
    """argmin_x xᵀ H x + cᵀ x + λᵀ (F x − z) over the box, from the explicit F."""
    linear = data.c + problem.F.T @ stacked(prices)
    return np.clip(-linear / (2.0 * problem.h_diag), problem.lower, problem.upper)


def dual_value(problem: MPCProblem, data: LayerData, prices: np.ndarray) -> float:
    """g(λ) with its constant: a lower bound of every feasible cost (weak duality)."""
    x = lagrangian_minimum(problem, data, prices)
    return problem.objective(x, data) + float(stacked(prices) @ (problem.F @ x - data.z))


def test_the_default_is_the_scaled_step_and_the_paper_s_step_stays() -> None:
    assert ControllerConfig().dual_step == "scaled-bb" == DMPCSettings().dual_step
    assert set(METHODS) == {"bb", "nonmonotone-bb", "nesterov", "scaled-bb"}


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("pitch", [SQUARE, TRAY])
@pytest.mark.parametrize("horizon", [1, 3])
@pytest.mark.parametrize("method", METHODS)
def test_every_dual_step_reaches_the_cmpc_optimum(
    method: DualStep, horizon: int, pitch: tuple[float, float], precision: str
) -> None:
    """At the default Λ = 1e-4, with float64 sweeps and with float32 ones (whose 𝒜ᵀλ, ℬᵀλ
    and F x err by about 1e-7 of their size: docs/model.md), against CMPC on the exact
    lifted model in float64."""
    c = case(horizon, pitch=pitch)
    p = c.problem
    result = c.dmpc((3, 2), dual_step=method, precision=precision).solve(c.inputs)
    assert result.converged
    cost = p.cost_of_inputs(p.inputs(result.x), c.data)  # its pattern, errors by the model
    for solver in SOLVERS:
        optimum = cmpc(horizon, solver, pitch).objective
        assert optimum is not None
        assert cost >= optimum * (1 - 1e-8), f"nothing feasible beats {solver}'s optimum"
        assert (cost - optimum) / optimum <= 1e-5


@pytest.mark.parametrize("horizon", [1, 3])
@pytest.mark.parametrize("method", METHODS)
def test_every_dual_step_meets_the_kkt_conditions_of_the_dual(
    method: DualStep, horizon: int
) -> None:
    """At the final prices λ the Lagrangian's minimiser x(λ) is primal feasible (∇g = F x − z
    = 0) and the duality gap closes: g(λ) ≤ J* ≤ J(u) squeeze the optimum."""
    c = case(horizon)
    p = c.problem
    result = c.dmpc((2, 2), dual_step=method, tolerance=1e-9, max_iterations=5000).solve(c.inputs)
    assert result.converged
    x = lagrangian_minimum(p, c.data, result.prices)
    assert np.linalg.norm(p.F @ x - c.data.z) <= 1e-6 * np.linalg.norm(c.data.z)
    np.testing.assert_allclose(x, result.x, rtol=0, atol=1e-6)
    lower, upper = dual_value(p, c.data, result.prices), p.cost_of_inputs(p.inputs(x), c.data)
    optimum = cmpc(horizon).objective
    assert lower <= optimum * (1 + 1e-9) and optimum <= upper * (1 + 1e-9)
    assert (upper - lower) / optimum <= 1e-9


def test_at_n_1_the_scaled_step_is_the_safeguarded_bb_step() -> None:
    """No horizon to couple: the lane metric is left out, and the iterates are the same."""
    c = case(1)
    methods: tuple[DualStep, ...] = ("scaled-bb", "nonmonotone-bb")
    scaled, plain = (c.dmpc((3, 2), dual_step=m).solve(c.inputs) for m in methods)
    assert scaled.iterations == plain.iterations
    np.testing.assert_array_equal(scaled.prices, plain.prices)


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("method", METHODS)
def test_the_split_into_shares_does_not_change_a_bit(method: DualStep, precision: str) -> None:
    """γ, momentum and refusals come from sums added in region order, and every array moves
    node by node, so any grouping of the regions gives the same bits, on the wire too, in
    either sweep precision."""
    c = case(3)
    parts = partition(c.grid, 3, 2)
    settings = DMPCSettings(dual_step=method)
    sweeps = partial(operator, c.grid, v0=c.v0, precision=precision)
    runs = [
        DistributedMPC(
            c.problem.qp, c.grid, parts, sweeps, everything(c.grid), settings, shares, wire
        )
        for shares, wire in [
            (None, False),
            ([[0, 1], [2, 3], [4, 5]], False),
            ([[0], [1, 2, 3, 4], [5]], True),
        ]
    ]
    for _ in range(2):  # the second layer warm-started
        results = [run.solve(c.inputs) for run in runs]
        for result in results[1:]:
            assert result.iterations == results[0].iterations
            np.testing.assert_array_equal(result.x, results[0].x)
            np.testing.assert_array_equal(result.prices, results[0].prices)
            np.testing.assert_array_equal(result.price_changes, results[0].price_changes)


@pytest.mark.parametrize("method", ["nonmonotone-bb", "scaled-bb"])
def test_a_refused_trial_point_is_tried_again_alike_in_every_share(
    method: DualStep, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The non-monotone test refuses a trial point on the first layer of a small T-shape;
    the shares step back from the last accepted prices, and any split gives the same bits."""
    refused: list[Step] = []
    decide = SafeguardedStep.decide

    def counted(self: SafeguardedStep, sums: np.ndarray, first: bool) -> Decision:
        decision = decide(self, sums, first)
        if decision.step.retry:
            refused.append(decision.step)
        return decision

    monkeypatch.setattr(SafeguardedStep, "decide", counted)
    job = job_config(
        grid={"nx": 24, "ny": 24, "pitch_mm": list(TRAY)},
        part={"shape": "t-shape", "layers": 2},
        controller={"horizon": 5, "regions": [3, 3], "dual_step": method},
    )
    model = build_control_model(job)
    one, split = (
        DistributedMPC(
            model.qp,
            model.grid,
            model.regions,
            model.operator,
            everything(model.grid),
            DMPCSettings.of(job.controller),
            shares,
        )
        for shares in (None, [[0, 4, 8], [1, 2, 3], [5, 6, 7]])
    )
    measured = model.reference(0) + np.random.default_rng(7).normal(0.0, 0.003, model.grid.n)
    inputs = model.layer_inputs(measured, 0)
    expected = one.solve(inputs)
    assert refused and expected.converged
    count = len(refused)
    result = split.solve(inputs)
    assert len(refused) == 2 * count
    assert result.iterations == expected.iterations
    np.testing.assert_array_equal(result.x, expected.x)
    np.testing.assert_array_equal(result.prices, expected.prices)


@pytest.mark.parametrize("method", ["nesterov", "scaled-bb"])
def test_shares_that_see_only_their_tiles_and_the_halo_give_the_same_solve(
    method: DualStep,
) -> None:
    """3 × 3 tiles of 6 × 6 regions at the tray's pitch, the halo on all four sides: each
    node's direction is its owner's, so the tiled solve is the whole grid's to the halo's
    tolerance."""
    grid, horizon = Grid(150, 140, *TRAY), 3
    v0 = LAYER * grid.cell_area / PICOLITRE_MM3  # one layer height on one cell
    qp = LayerQP(horizon, Weights(), 0.0, 2 * v0, v0, LAYER)
    rng = np.random.default_rng(5)
    h = LAYER * (2 + 0.3 * rng.standard_normal(grid.n))
    references = LAYER * (2 + np.arange(horizon + 1))[:, None] * np.ones((1, grid.n))
    inputs = LayerInputs(h, references, np.full((horizon, grid.n), v0))
    halo = measure_halos(partial(operator, v0=v0), grid).chained
    parts = partition(grid, 6, 6)
    tiles = RegionGrid.of(grid, 6, 6).tiles(Tiling(3, 3))
    settings = DMPCSettings(1e-6, dual_step=method)
    one, tiled = (
        DistributedMPC(qp, grid, parts, partial(operator, grid, v0=v0), halo, settings, shares)
        for shares in (None, tiles)
    )
    assert all(s.tile.cols < grid.nx and s.tile.rows < grid.ny for s in tiled.shares)
    expected, result = one.solve(inputs), tiled.solve(inputs)
    assert result.iterations == expected.iterations
    np.testing.assert_allclose(result.x, expected.x, rtol=0, atol=10 * HALO_TOLERANCE)
    np.testing.assert_allclose(result.prices, expected.prices, rtol=0, atol=10 * HALO_TOLERANCE)


def thomas(diagonal: np.ndarray, off: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Every node's tridiagonal solve (nodes, N), in the kernel's order of operations."""
    rhs, inverse = rhs.copy(), np.empty_like(diagonal)
    for j in range(rhs.shape[1]):
        pivot = diagonal[:, j].copy()
        if j:
            ratio = off[:, j] * inverse[:, j - 1]
            pivot -= ratio * off[:, j]
            rhs[:, j] -= ratio * rhs[:, j - 1]
        inverse[:, j] = 1.0 / pivot
    rhs[:, -1] *= inverse[:, -1]
    for j in range(rhs.shape[1] - 2, -1, -1):
        rhs[:, j] = (rhs[:, j] - off[:, j + 1] * rhs[:, j + 1]) * inverse[:, j]
    return rhs


def region_sums(share: Share, columns: list[np.ndarray]) -> np.ndarray:
    """Each region's sums of ``columns`` (own nodes in the sums' order), node after node."""
    out = []
    for k in range(len(share.regions)):
        rows = range(share._region_starts[k], share._region_starts[k + 1])
        totals = [0.0] * len(columns)
        for row in rows:
            for lane in range(columns[0].shape[1]):
                totals = [t + c[row, lane] for t, c in zip(totals, columns, strict=True)]
        out.append(totals)
    return np.array(out)


def tiled_share() -> tuple[Share, np.random.Generator]:
    """A share whose own nodes are not one run of its tile's rows, with random layer data
    and an input box both sides of which the random prices reach."""
    grid, horizon = Grid(40, 36), 3
    qp = LayerQP(horizon, Weights(), 0.2 * V0, 1.5 * V0, V0, LAYER)
    parts = partition(grid, 4, 4)
    halo = measure_halos(operator, grid).chained
    tiles = RegionGrid.of(grid, 4, 4).tiles(Tiling(2, 2))
    share = DistributedMPC(qp, grid, parts, partial(operator, grid), halo, shares=tiles).shares[0]
    assert not isinstance(share.own, slice)
    rng = np.random.default_rng(11)
    m = share.tile.n
    share.start_layer(rng.standard_normal((share.size, horizon)), rng.standard_normal((m, horizon)))
    return share, rng


@pytest.mark.parametrize("node", [False, True])
def test_the_scaled_step_s_kernel_is_the_array_expressions(node: bool) -> None:
    """∇g, the direction P⁻¹ ∇g (each node's lane block from its free inputs) and the seven
    sums per region are those of the expressions, bit for bit, over two iterations."""
    share, rng = tiled_share()
    m, big_n, own = share.tile.n, share.qp.horizon, share.size
    rows = share._tile_rows
    prices = 3.0 * rng.standard_normal((m, big_n))
    direction, base_direction = np.zeros((m, big_n)), rng.standard_normal((m, big_n))
    gradient, base_gradient = np.zeros((own, big_n)), rng.standard_normal((own, big_n))
    for first in (True, False):
        errors, inputs = share.local_minimum(prices)
        assert ((inputs == share.lower) | (inputs == share.upper)).any() and (
            (inputs > share.lower) & (inputs < share.upper)
        ).any()
        previous = np.zeros_like(errors)
        previous[:, 1:] = errors[:, :-1]
        g = (errors - share.operator.forward(previous, inputs))[rows] - share._z_by_region
        sums = share.scaled_gradient(
            prices, gradient, direction, base_gradient, base_direction, 0.7, first, node
        )
        np.testing.assert_array_equal(gradient, g)
        dg = np.zeros_like(g) if first else g - base_gradient
        dlam = np.zeros_like(g) if first else 0.7 * base_direction[rows]
        if node:
            w, r, rho = share.error_weight, share.qp.weights.r, NODE_BLOCK_FACTOR
            u = inputs[rows]
            free = (share.lower < u) & (u < share.upper)
            diagonal = np.tile(0.5 / w, (own, 1))
            diagonal[:, 1:] += 0.5 * rho * rho / w[:-1]
            diagonal += np.where(free, (0.5 * rho / r * share._node_curvature)[:, None], 0.0)
            off = np.zeros((own, big_n))
            off[:, 1:] = -0.5 * rho / w[:-1]
            d, h = thomas(diagonal, off, g), thomas(diagonal, off, dg)
            blocks = np.zeros((own, big_n, big_n))
            lanes = np.arange(big_n)
            blocks[:, lanes, lanes] = diagonal
            blocks[:, lanes[1:], lanes[:-1]] = blocks[:, lanes[:-1], lanes[1:]] = off[:, 1:]
            np.testing.assert_allclose(np.einsum("kij,kj->ki", blocks, d), g, atol=1e-12)
        else:
            d, h = g, dg
        np.testing.assert_array_equal(direction[rows], d)
        lam, e, u = prices[rows], errors[rows], inputs[rows]
        dual = share.error_weight * e * e + share.qp.weights.r * u * u + share.c_u[rows] * u
        dual = dual + lam * g
        expected = region_sums(share, [dg * dlam, dg * h, d * d, lam * lam, g * d, dual, g * g])
        np.testing.assert_array_equal(sums, expected)
        prices = prices + 0.3 * rng.standard_normal((m, big_n))


def test_nesterov_s_kernels_are_the_array_expressions() -> None:
    """d = D⁻¹ ∇g at y, the sums against the iterate λ, and the extrapolation, bit for bit;
    D bounds the dual Hessian: its rows are the absolute row sums of ½ F H⁻¹ Fᵀ."""
    share, rng = tiled_share()
    m, big_n = share.tile.n, share.qp.horizon
    rows = share._tile_rows
    y, iterate = 2.0 * rng.standard_normal((m, big_n)), rng.standard_normal((m, big_n))
    direction = np.zeros((m, big_n))
    errors, inputs = share.local_minimum(y)
    previous = np.zeros_like(errors)
    previous[:, 1:] = errors[:, :-1]
    g = (errors - share.operator.forward(previous, inputs))[rows] - share._z_by_region
    sums = share.nesterov_gradient(y, iterate, direction)
    d = share._nesterov_scale * g
    np.testing.assert_array_equal(direction[rows], d)
    change = (y[rows] + d) - iterate[rows]
    expected = region_sums(share, [change * change, g * change, iterate[rows] ** 2, g * g])
    np.testing.assert_array_equal(sums, expected)
    before_y, before = y.copy(), iterate.copy()
    share.extrapolate(y, iterate, 0.9, 0.4, direction)
    step = before_y + 0.9 * direction
    np.testing.assert_array_equal(iterate, step)
    np.testing.assert_array_equal(y, step + 0.4 * (step - before))


def test_nesterov_s_diagonal_is_the_absolute_row_sums_of_the_dual_hessian() -> None:
    c = case(3)
    share = c.dmpc((1, 1), dual_step="nesterov").shares[0]
    p = c.problem
    hessian = 0.5 * (p.F @ np.diag(1.0 / p.h_diag) @ p.F.T)
    rows = np.abs(hessian).sum(axis=1)
    np.testing.assert_allclose(1.0 / share._nesterov_scale, by_node(rows, 3), rtol=1e-12)


def test_the_non_monotone_test_refuses_a_fall_and_halves_the_step() -> None:
    rule = SafeguardedStep(first_step=1.0)
    first = rule.decide(np.array([0, 0, 4.0, 9.0, 2.0, -10.0, 4.0]), first=True)
    assert first.step == Step(1.0) and first.change == 2.0 and first.norm == 3.0
    # the dual fell below the last value + σ γ ∇gᵀd: refused, tried again from the base
    refused = rule.decide(np.array([-1.0, 1.0, 1.0, 1.0, 1.0, -10.5, 1.0]), first=False)
    assert refused.step == Step(0.5, retry=True) and not refused.accepted
    assert refused.change == 0.5 * 2.0  # from the refused point to the new trial
    # a rise: accepted, and the BB ratio −Δgᵀ Δλ / Δgᵀ P⁻¹ Δg is the next step
    accepted = rule.decide(np.array([-3.0, 2.0, 1.0, 1.0, 1.0, -9.0, 1.0]), first=False)
    assert accepted.accepted and accepted.step == Step(1.5)
    # at the step's floor nothing is refused, so a solve always moves on
    low = SafeguardedStep(first_step=1.0, min_factor=0.5)
    low.decide(np.array([0, 0, 1.0, 1.0, 1.0, 0.0, 1.0]), first=True)
    assert low.decide(np.array([0, 1.0, 1.0, 1.0, 1.0, -1.0, 1.0]), first=False).step.retry
    assert low.decide(np.array([0, 1.0, 1.0, 1.0, 1.0, -1.0, 1.0]), first=False).accepted


def test_nesterov_s_momentum_grows_and_restarts_against_the_gradient() -> None:
    rule = NesterovStep()
    sums = np.array([1.0, 1.0, 4.0, 1.0])  # momentum along the gradient
    momenta = [rule.decide(sums, first=s == 0).step.momentum for s in range(4)]
    t = [1.0]
    for _ in range(4):
        t.append((1 + np.sqrt(1 + 4 * t[-1] ** 2)) / 2)
    np.testing.assert_allclose(momenta, [(t[k] - 1) / t[k + 1] for k in range(4)], rtol=1e-15)
    restarted = rule.decide(np.array([1.0, -1e-3, 4.0, 1.0]), first=False)
    assert restarted.step == Step(1.0, 0.0) and rule.t == 1.0
    assert restarted.change == 1.0 and restarted.norm == 2.0


def test_line_11_on_zero_prices() -> None:
    assert line_11(0.0, 0.0, 1e-4) and not line_11(1e-30, 0.0, 1e-4)
    assert line_11(1e-5, 1.0, 1e-4) and not line_11(1e-3, 1.0, 1e-4)


def test_the_default_takes_fewer_iterations_than_the_paper_s_step() -> None:
    """The T-shape closed loop at the tray's pitch, N = 5: the scaled step needs about half
    the paper's iterations per layer (23 against 56 in the median here)."""
    counts = {}
    for method in ("bb", "scaled-bb"):
        job = job_config(
            compare_open_loop=False,
            grid={"nx": 48, "ny": 48, "pitch_mm": list(TRAY)},
            part={"shape": "t-shape", "layers": 4},
            controller={"horizon": 5, "regions": [2, 2], "dual_step": method},
        )
        layers = run_job(job)["dmpc"].layers
        assert all(r.converged for r in layers)
        counts[method] = float(np.median([r.iterations for r in layers]))
    assert counts["scaled-bb"] <= 0.6 * counts["bb"], counts


def test_a_bad_dual_step_is_refused_naming_the_field_and_the_choices(tmp_path: Path) -> None:
    path = tmp_path / "job.yaml"
    path.write_text("controller:\n  dual_step: newton\n")
    with pytest.raises(ConfigError) as info:
        load_job(path)
    assert str(info.value) == (
        "controller.dual_step: Input should be 'bb', 'nonmonotone-bb', 'nesterov' or 'scaled-bb'"
    )
