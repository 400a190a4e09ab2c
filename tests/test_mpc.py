"""The layer QP (eqs. 12–15), its centralized solve and Algorithm 1 (paper §IV).

* CMPC's x is optimal: it satisfies the KKT conditions (with multipliers recovered from the
  free tracking errors) and matches independent bounded least-squares and OSQP solves, for
  every variable order it may hand to piqp and across layers that reuse its setup.
* DMPC reaches CMPC's cost for several partitions and horizons, with the same iterates for
  any split into shares (also when each share sees only its rows and the halo, or only its
  tile and the halo on all four sides, reading up to eight neighbours); its local
  step's closed form is the piqp solve and the KKT point of its local Lagrangian; stopped
  early (by s_max or a passed deadline) it prints the Lagrangian's minimum over the box at
  its prices, where the box binds; the BB step's safeguards hold; and warm-started prices
  make an identical second layer cheaper.
* DMPC = CMPC, and bands widened by the halo = the whole grid, on a grid with a pitch per
  axis as well.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cache, partial
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from inkjet.config import ControllerConfig
from inkjet.model.droplet import PICOLITRE_MM3, gaussian_stencil, place
from inkjet.model.flow import FlowModel, lift, link_flowability
from inkjet.model.grid import Grid
from inkjet.model.halo import HALO_TOLERANCE, measure_halos
from inkjet.model.path import printing_path
from inkjet.model.regions import partition
from inkjet.model.sweep import PRECISIONS, Droplets, Sweep
from inkjet.model.tiles import Halo, Tile
from inkjet.model.tiling import RegionGrid, Tiling
from inkjet.mpc import cmpc as cmpc_module
from inkjet.mpc.cmpc import CentralizedMPC
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.price_step import PartialSums, PriceStep
from inkjet.mpc.problem import (
    LayerData,
    LayerInputs,
    LayerQP,
    MPCProblem,
    Weights,
    by_node,
    stacked,
)
from inkjet.mpc.result import MPCResult
from inkjet.mpc.settings import DMPCSettings
from inkjet.mpc.share import Share
from scipy.optimize import lsq_linear

LAYER = 0.03  # mm
V0 = LAYER * 0.125**2 / PICOLITRE_MM3  # 468.75 pL: one layer height on one cell
NX, NY = 8, 6
STENCIL = gaussian_stencil(0.45, 2)
K = 0.1
SQUARE = (0.125, 0.125)
TRAY = (0.0423, 0.0847)  # 600 × 300 dpi


@dataclass(frozen=True)
class Case:
    grid: Grid
    problem: MPCProblem
    data: LayerData
    h: np.ndarray
    references: np.ndarray
    u_ref: np.ndarray
    v0: float = V0  # one layer height on one cell (pL)

    @property
    def inputs(self) -> LayerInputs:
        """What a solve takes: the scan, r_0 … r_N and ū (the data's source)."""
        return LayerInputs(self.h, self.references, self.u_ref)

    def operator(self, tile: Tile) -> Sweep:
        """The sweeps of the same model, in the QP's units."""
        return operator(self.grid, tile, self.v0)

    def dmpc(
        self,
        regions: tuple[int, int],
        split: bool = True,
        precision: str = "float64",
        **options: Any,
    ) -> DistributedMPC:
        """DMPC with one share per region (or one share), each seeing the whole grid, its
        sweeps in ``precision``."""
        parts = partition(self.grid, *regions)
        shares = [[r.index] for r in parts] if split else None
        qp, settings = self.problem.qp, DMPCSettings(**options)
        sweeps = partial(operator, self.grid, v0=self.v0, precision=precision)
        return DistributedMPC(qp, self.grid, parts, sweeps, everything(self.grid), settings, shares)


def operator(grid: Grid, tile: Tile, v0: float = V0, precision: str = "float64") -> Sweep:
    """The sweeps of the cases' model on ``grid``, in the QP's units (``v0``: one layer
    height on one cell, pL), in ``precision`` (``controller.sweep_precision``)."""
    path = printing_path("raster", grid)
    droplets = Droplets.uniform(STENCIL, path)
    scale = PICOLITRE_MM3 / grid.cell_area * v0 / LAYER
    k = link_flowability(grid, K)
    return Sweep(tile, path, k, 1, droplets, scale, PRECISIONS[precision])


def everything(grid: Grid) -> Halo:
    """A halo that widens every tile to the whole grid."""
    return Halo.uniform(max(grid.nx, grid.ny))


@cache
def case(
    horizon: int,
    v_min: float = 0.0,
    nx: int = NX,
    ny: int = NY,
    pitch: tuple[float, float] = SQUARE,
) -> Case:
    """A layer whose scan has a dip too deep and a bump too high for one layer to fix.

    So the optimum presses against both bounds of the box, which is what the tests need.
    """
    grid = Grid(nx, ny, *pitch)
    path = printing_path("raster", grid)
    flow = FlowModel(grid, path, link_flowability(grid, K), 1)
    lifted = lift(flow, place(grid, path, STENCIL), 0.0)  # exact, as the sweeps are
    v0 = LAYER * grid.cell_area / PICOLITRE_MM3
    problem = MPCProblem(lifted, horizon, Weights(), v_min, 2 * v0, v0, LAYER)
    rng = np.random.default_rng(7)
    layer = 4
    h = LAYER * (layer + 0.2 * rng.standard_normal(grid.n))
    ix, iy = grid.coords(np.arange(grid.n))
    h[(ix < 3) & (iy < 3)] -= 2.5 * LAYER
    h[(ix >= nx - 2) & (iy >= ny - 2)] += 2.0 * LAYER
    references = LAYER * (layer + np.arange(horizon + 1))[:, None] * np.ones((1, grid.n))
    u_ref = np.full((horizon, grid.n), v0)
    data = problem.layer_data(LayerInputs(h, references, u_ref))
    return Case(grid, problem, data, h, references, u_ref, v0)


SOLVERS = ["piqp", "clarabel"]


@cache
def cmpc(horizon: int, solver: str = "piqp", pitch: tuple[float, float] = SQUARE) -> MPCResult:
    c = case(horizon, pitch=pitch)
    return CentralizedMPC(c.problem, solver).solve(c.inputs)


def condensed(problem: MPCProblem, data: LayerData) -> tuple[np.ndarray, np.ndarray]:
    """(Γ, ζ) with stacked errors e = Γ U + ζ, built independently from dense 𝒜 and ℬ."""
    n, big_n = problem.n, problem.horizon
    a, b = problem.A.toarray(), problem.B.toarray()
    gamma = np.zeros((big_n * n, big_n * n))
    zeta = np.zeros(big_n * n)
    e = np.zeros(n)
    for i in range(big_n):
        rows = slice(i * n, (i + 1) * n)
        e = (a @ e if i else 0.0) + data.z[rows]
        zeta[rows] = e
        for j in range(i + 1):
            gamma[rows, j * n : (j + 1) * n] = np.linalg.matrix_power(a, i - j) @ b
    return gamma, zeta


def bvls_inputs(problem: MPCProblem, data: LayerData) -> np.ndarray:
    """The optimal scaled inputs by bounded-variable least squares (an exact active set).

    J = Σ w_i ‖e_i‖² + r ‖U − Ū‖² = ‖[√W Γ; √r I] U − [−√W ζ; √r Ū]‖².
    """
    n, big_n = problem.n, problem.horizon
    gamma, zeta = condensed(problem, data)
    sqrt_w = np.sqrt(problem.h_diag[: big_n * n])
    sqrt_r = np.sqrt(problem.weights.r)
    u_bar = -data.c[big_n * n :] / (2.0 * problem.weights.r)
    matrix = np.vstack([sqrt_w[:, None] * gamma, sqrt_r * np.eye(big_n * n)])
    target = np.concatenate([-sqrt_w * zeta, sqrt_r * u_bar])
    bounds = (problem.lower[big_n * n :], problem.upper[big_n * n :])
    return lsq_linear(matrix, target, bounds, method="bvls", tol=1e-12).x


# --- the QP itself ----------------------------------------------------------------------------


@pytest.mark.parametrize("horizon", [1, 3])
def test_dynamics_rows_are_the_lifted_model_in_scaled_units(horizon: int) -> None:
    c = case(horizon)
    p = c.problem
    rng = np.random.default_rng(1)
    u = rng.uniform(p.v_min, p.v_max, (horizon, p.n)) / V0
    x = p.states_from_inputs(u, c.data)
    np.testing.assert_allclose(p.F @ x, c.data.z, rtol=0, atol=1e-12)
    # e_1 = h_1 / ℓ − r_1 with h_1 what the lifted model predicts from the scan (mm, pL).
    r1 = LAYER * (4 + 1)
    lifted_prediction = p.A @ c.h + p.B @ u[0] * LAYER  # B is already scaled by v0 / ℓ
    np.testing.assert_allclose(x[p.e_index(1)], lifted_prediction / LAYER - r1 / LAYER)
    assert p.objective(x, c.data) == pytest.approx(p.cost_of_inputs(u, c.data), rel=1e-12)


# --- centralized MPC --------------------------------------------------------------------------


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("horizon", [1, 3])
def test_cmpc_satisfies_the_kkt_conditions(horizon: int, solver: str) -> None:
    c, result = case(horizon), cmpc(horizon, solver)
    p, x, big_n = c.problem, result.x, horizon
    m = big_n * p.n
    # Primal feasibility: F x = z and the box.
    assert np.abs(p.F @ x - c.data.z).max() < 1e-7
    assert np.all(x[m:] >= p.lower[m:] - 1e-9) and np.all(x[m:] <= p.upper[m:] + 1e-9)
    # Stationarity in the free errors e gives the equality multipliers: F_eᵀ y = −(2 H x + c)_e.
    gradient = 2.0 * p.h_diag * x + c.data.c
    f = sp.csc_matrix(p.F)
    y = sp.linalg.spsolve(f[:, :m].T.tocsc(), -gradient[:m])
    # Then the inputs' reduced gradient g is the bound multiplier: ≥ 0 at the lower bound,
    # ≤ 0 at the upper one and 0 in between — i.e. x is a fixed point of x ↦ clip(x − g).
    reduced = gradient[m:] + f[:, m:].T @ y
    lower, upper = p.lower[m:], p.upper[m:]
    natural_residual = x[m:] - np.clip(x[m:] - reduced, lower, upper)
    assert np.abs(natural_residual).max() <= 1e-5  # an interior point stops inside
    at_lower, at_upper = x[m:] <= lower + 1e-5, x[m:] >= upper - 1e-5
    assert at_lower.any() and at_upper.any() and (~at_lower & ~at_upper).any(), "use the box"
    assert np.all(reduced[at_lower] >= -1e-5) and np.all(reduced[at_upper] <= 1e-5)
    assert reduced[at_lower].max() > 1e-3 and reduced[at_upper].min() < -1e-3, "bounds bind"


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_cmpc_matches_an_independent_bounded_least_squares_solve(horizon: int, solver: str) -> None:
    c, result = case(horizon), cmpc(horizon, solver)
    inputs = bvls_inputs(c.problem, c.data)
    reference = c.problem.cost_of_inputs(inputs, c.data)
    assert result.objective == pytest.approx(reference, rel=1e-8)
    np.testing.assert_allclose(c.problem.inputs(result.x), inputs.reshape(horizon, -1), atol=1e-5)
    np.testing.assert_allclose(result.u, inputs[: c.problem.n] * V0, atol=1e-5 * V0)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("horizon", [1, 3])
def test_cmpc_keeps_its_setup_across_layers(horizon: int, solver: str) -> None:
    """One CentralizedMPC over several layers answers each as a fresh one would."""
    c = case(horizon)
    p, grid = c.problem, c.grid
    mpc = CentralizedMPC(p, solver)
    for shift in (0.0, 0.5, -0.3):
        references = LAYER * (4 + shift + np.arange(horizon + 1))[:, None] * np.ones((1, grid.n))
        inputs = LayerInputs(c.h, references, np.full((horizon, grid.n), V0))
        data = p.layer_data(inputs)
        result, fresh = mpc.solve(inputs), CentralizedMPC(p, solver).solve(inputs)
        assert result.objective == pytest.approx(fresh.objective, rel=1e-9)
        np.testing.assert_allclose(result.u, fresh.u, rtol=0, atol=1e-4 * V0)
        inputs = bvls_inputs(p, data)
        assert result.objective == pytest.approx(p.cost_of_inputs(inputs, data), rel=1e-8)


@pytest.mark.parametrize("order", ["stage_order", "node_order"])
def test_cmpc_variable_orders_are_permutations_with_the_same_optimum(
    order: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    c = case(3)
    p = c.problem
    permutation = getattr(cmpc_module, order)(p)
    assert sorted(permutation.tolist()) == list(range(p.n_variables))
    monkeypatch.setattr(cmpc_module, "multistage_order", getattr(cmpc_module, order))
    result = CentralizedMPC(p, "piqp").solve(c.inputs)
    assert result.objective == pytest.approx(cmpc(3).objective, rel=1e-9)


@pytest.mark.parametrize("solver", SOLVERS)
def test_cmpc_matches_osqp(solver: str) -> None:
    osqp = pytest.importorskip("osqp")
    c, result = case(3), cmpc(3, solver)
    p = c.problem
    solver = osqp.OSQP()
    solver.setup(
        sp.diags(2.0 * p.h_diag, format="csc"),
        c.data.c,
        sp.vstack([p.F, sp.identity(p.n_variables)], format="csc"),
        np.concatenate([c.data.z, p.lower]),
        np.concatenate([c.data.z, p.upper]),
        eps_abs=1e-10,
        eps_rel=1e-10,
        max_iter=200_000,
        polishing=True,
        verbose=False,
    )
    x = solver.solve(raise_error=True).x
    inputs = np.clip(p.inputs(x), p.lower[-1], p.upper[-1])
    assert result.objective == pytest.approx(p.cost_of_inputs(inputs, c.data), rel=1e-6)


# --- distributed MPC --------------------------------------------------------------------------


@pytest.mark.parametrize("pitch", [SQUARE, TRAY])
@pytest.mark.parametrize("horizon", [1, 3])
@pytest.mark.parametrize("regions", [(1, 1), (2, 2), (3, 2)])
def test_dmpc_reaches_the_cmpc_cost(
    regions: tuple[int, int], horizon: int, pitch: tuple[float, float]
) -> None:
    c = case(horizon, pitch=pitch)
    p = c.problem
    result = c.dmpc(regions, tolerance=1e-7, max_iterations=5000).solve(c.inputs)
    assert result.converged
    # DMPC's inputs, with the errors the model predicts from them: a feasible point.
    cost = p.cost_of_inputs(p.inputs(result.x), c.data)
    for solver in SOLVERS:
        optimum = cmpc(horizon, solver, pitch).objective
        assert cost >= optimum * (1 - 1e-8), f"nothing feasible beats {solver}'s optimum"
        assert cost == pytest.approx(optimum, rel=1e-3)


def test_dmpc_layer_data_is_the_problem_s() -> None:
    """z and c from the shares' sweeps equal those of the explicit F (eq. 12)."""
    c = case(3)
    references = LAYER * (4 + np.arange(4))[:, None] * np.ones((1, c.grid.n))
    u_ref = np.full((3, c.grid.n), V0)
    mine = c.dmpc((3, 2)).layer_data(LayerInputs(c.h, references, u_ref))
    np.testing.assert_allclose(mine.z, c.data.z, rtol=0, atol=1e-12)
    np.testing.assert_allclose(mine.c, c.data.c, rtol=0, atol=1e-12)
    assert mine.constant == pytest.approx(c.data.constant, rel=1e-12)


def local_cost(share: Share, prices: np.ndarray, x: np.ndarray, problem: MPCProblem) -> float:
    """L_j without its constant: x_jᵀ H_j x_j + x_jᵀ (c_j + Σ_p F_pjᵀ λ_p), from explicit F."""
    big_n, n = problem.horizon, problem.n
    columns = np.concatenate([np.arange(2 * big_n)[:, None] * n + share.nodes[None, :]]).ravel()
    linear = np.concatenate([np.zeros(big_n * share.size), (share.c_u[share.own].T).ravel()])
    linear += (problem.F.T @ prices)[columns]
    return float(x @ (problem.h_diag[columns] * x) + linear @ x)


def test_dmpc_iterates_do_not_depend_on_the_split() -> None:
    """Splitting into shares only distributes Algorithm 1; the iterates stay the same."""
    c = case(3)
    results = [
        c.dmpc(regions, split, tolerance=1e-6).solve(c.inputs)
        for regions, split in [((1, 1), False), ((2, 2), True), ((3, 2), True), ((NX, NY), True)]
    ]
    for result in results[1:]:
        assert result.iterations == results[0].iterations
        np.testing.assert_allclose(result.x, results[0].x, rtol=0, atol=10 * HALO_TOLERANCE)


def test_the_split_into_shares_does_not_change_a_bit() -> None:
    """Regions' partial sums are added in region order, whichever share computed them."""
    c = case(3)
    parts = partition(c.grid, 3, 2)
    runs = [
        DistributedMPC(c.problem.qp, c.grid, parts, c.operator, everything(c.grid), shares=shares)
        for shares in (None, [[0, 1], [2, 3], [4, 5]], [[0], [1, 2, 3, 4], [5]])
    ]
    results = [run.solve(c.inputs) for run in runs]
    for result in results[1:]:
        np.testing.assert_array_equal(result.x, results[0].x)
        np.testing.assert_array_equal(result.prices, results[0].prices)


@pytest.mark.parametrize("pitch", [SQUARE, TRAY, TRAY[::-1]])
def test_shares_that_see_only_their_rows_and_the_halo_give_the_same_solve(
    pitch: tuple[float, float],
) -> None:
    """Bands of a taller grid, widened by twice the halo, are the whole grid to rounding.

    The halo is measured on the grid's own pitches: links along y carry K/2 on the tray,
    2 K turned by 90°, so what crosses a band's edge decays faster, or slower.
    """
    grid = Grid(12, 300, *pitch)
    path = printing_path("raster", grid)
    flow = FlowModel(grid, path, link_flowability(grid, K), 1)
    v0 = LAYER * grid.cell_area / PICOLITRE_MM3
    problem = MPCProblem(
        lift(flow, place(grid, path, STENCIL), 0.0), 3, Weights(), 0, 2 * v0, v0, LAYER
    )
    h = LAYER * (2 + 0.3 * np.random.default_rng(2).standard_normal(grid.n))
    references = LAYER * (2 + np.arange(4))[:, None] * np.ones((1, grid.n))
    u_ref = np.full((3, grid.n), v0)
    data = problem.layer_data(LayerInputs(h, references, u_ref))
    c = Case(grid, problem, data, h, references, u_ref, v0)
    halos = measure_halos(lambda g, tile: replace(c, grid=g).operator(tile), grid)
    square = measure_halos(lambda g, tile: replace(c, grid=Grid(g.nx, g.ny)).operator(tile), grid)
    halo = halos.chained
    assert max(halo.y_minus, halo.y_plus) < 60
    assert np.sign(halos.forward.y_minus - square.forward.y_minus) == np.sign(pitch[0] - pitch[1])
    parts = partition(grid, 2, 3)
    runs = [
        DistributedMPC(problem.qp, grid, parts, c.operator, halo, DMPCSettings(1e-6), shares)
        for shares in (None, [[0, 1], [2, 3], [4, 5]])
    ]
    assert [s.tile.rows for s in runs[1].shares] == [
        100 + halo.y_plus,
        100 + halo.y_minus + halo.y_plus,
        100 + halo.y_minus,
    ]
    one, split = (run.solve(c.inputs) for run in runs)
    assert split.iterations == one.iterations
    np.testing.assert_allclose(split.x, one.x, rtol=0, atol=10 * HALO_TOLERANCE)
    # every message through the wire format: the frames carry the values exactly
    wired = DistributedMPC(
        problem.qp, grid, parts, c.operator, halo, DMPCSettings(1e-6), [[0, 1], [2, 3], [4, 5]],
        wire=True,
    ).solve(c.inputs)  # fmt: skip
    assert wired.iterations == split.iterations
    np.testing.assert_array_equal(wired.x, split.x)


def test_shares_that_see_only_their_tiles_and_the_halo_give_the_same_solve() -> None:
    """3 × 3 tiles of 6 × 6 regions, each smaller than the grid both ways and widened by
    the halo on all four sides, are the whole grid to within the halo's tolerance (about
    C τ, C ≤ 10: docs/model.md); the middle one reads its eight neighbours."""
    grid, horizon = Grid(150, 140), 3
    qp = LayerQP(horizon, Weights(), 0.0, 2 * V0, V0, LAYER)
    rng = np.random.default_rng(5)
    h = LAYER * (2 + 0.3 * rng.standard_normal(grid.n))
    references = LAYER * (2 + np.arange(horizon + 1))[:, None] * np.ones((1, grid.n))
    inputs = LayerInputs(h, references, np.full((horizon, grid.n), V0))
    halo = measure_halos(operator, grid).union
    parts = partition(grid, 6, 6)
    tiles = RegionGrid.of(grid, 6, 6).tiles(Tiling(3, 3))
    one, tiled = (
        DistributedMPC(qp, grid, parts, partial(operator, grid), halo, DMPCSettings(1e-6), shares)
        for shares in (None, tiles)
    )
    for share in tiled.shares:
        assert share.tile.cols < grid.nx and share.tile.rows < grid.ny
    middle = tiled.plan.shares.index(tiles[4])
    neighbours = {tiled.plan.share_of(p) for p in tiled.plan.sources(middle)}
    assert len(neighbours) == 8
    expected, result = one.solve(inputs), tiled.solve(inputs)
    assert result.iterations == expected.iterations
    np.testing.assert_allclose(result.x, expected.x, rtol=0, atol=10 * HALO_TOLERANCE)
    np.testing.assert_allclose(result.prices, expected.prices, rtol=0, atol=10 * HALO_TOLERANCE)


def test_the_fused_iteration_is_the_array_expressions_bit_for_bit() -> None:
    """Lines 6, 8 and 10 of a share whose own nodes are not one run of its tile's rows (the
    fused kernels) give the bits of the array expressions, and its partial sums those of
    adding region by region in node order, over two iterations (the first has no Δ)."""
    grid, horizon = Grid(40, 36), 3
    qp = LayerQP(horizon, Weights(), 0.0, 2 * V0, V0, LAYER)
    parts = partition(grid, 4, 4)
    halo = measure_halos(operator, grid).union
    tiles = RegionGrid.of(grid, 4, 4).tiles(Tiling(2, 2))
    dmpc = DistributedMPC(qp, grid, parts, partial(operator, grid), halo, shares=tiles)
    share = dmpc.shares[0]
    assert not isinstance(share.own, slice)
    rng = np.random.default_rng(11)
    m = share.tile.n
    z, c_u = rng.standard_normal((share.size, horizon)), rng.standard_normal((m, horizon))
    share.start_layer(z, np.asfortranarray(c_u))
    prices, out = rng.standard_normal((m, horizon)), np.zeros((m, horizon))
    previous_out, step, before, lam_before = np.zeros((m, horizon)), 0.3, None, None
    for iteration in range(2):
        if iteration:  # line 10 with the last gradient, on the halo a neighbour's
            out[~np.isin(np.arange(m), share.own_rows)] = rng.standard_normal(horizon)
            expected_prices = prices + step * out
            share.ascend(prices, step, out)
            np.testing.assert_array_equal(prices, expected_prices)
            out, previous_out = previous_out, out
        errors, inputs = share.local_minimum(prices, staged=iteration > 0)
        a, b = share.operator.adjoint(prices)
        dual = prices.copy()
        dual[:, :-1] -= a[:, 1:]
        np.testing.assert_array_equal(errors, dual * (1.0 / (-2.0 * share.error_weight)))
        u = np.clip((c_u - b) / (-2.0 * qp.weights.r), share.lower, share.upper)
        np.testing.assert_array_equal(inputs, u)
        previous = np.zeros_like(errors)
        previous[:, 1:] = errors[:, :-1]
        sums = share.gradient(prices, out, previous_out if iteration else None, step)
        g = (errors - share.operator.forward(previous, inputs))[share.own] - z
        np.testing.assert_array_equal(out[share.own], g)
        lam = prices[share.own]
        # Δλ = λ^s − λ^{s−1} = γ ∇g^{s−1}: line 10 moved λ by exactly that
        if before is None:
            g_before, dlam = g, np.zeros_like(g)
        else:
            g_before, dlam = before, step * before
            np.testing.assert_allclose(dlam, lam - lam_before, rtol=0, atol=1e-12)
        dg = g - g_before
        for k, region in enumerate(share.regions):
            rows = np.searchsorted(share.nodes, region.nodes)
            expected = [0.0] * 4
            for terms in zip(
                *(v[rows].ravel() for v in (dg * dlam, dg * dg, g * g, lam * lam)), strict=True
            ):
                expected = [total + term for total, term in zip(expected, terms, strict=True)]
            np.testing.assert_array_equal(sums[k], expected)
        before, lam_before = g, lam.copy()


@pytest.mark.parametrize("horizon", [1, 3])
def test_closed_form_local_minimum_is_the_piqp_solve(horizon: int) -> None:
    c = case(horizon)
    p = c.problem
    rng = np.random.default_rng(3)
    closed_run, qp_run = c.dmpc((3, 2)), c.dmpc((3, 2), local_solver="piqp")
    for closed, qp in zip(closed_run.shares, qp_run.shares, strict=True):
        z, c_u = by_node(c.data.z, horizon), by_node(c.data.c[horizon * p.n :], horizon)
        for share in (closed, qp):
            share.start_layer(z[share.nodes], c_u[share.tile.nodes])
        for scale in (0.0, 0.1, 10.0):
            prices = scale * rng.standard_normal((p.n, horizon))
            stack = np.ascontiguousarray(prices.T).ravel()
            # each share's minimiser of L_j: the own rows of its band's local minimum
            x_closed = np.concatenate(
                [v[closed.own].T.ravel() for v in closed.local_minimum(prices)]
            )
            x_qp = np.concatenate([v[qp.own].T.ravel() for v in qp.local_minimum(prices)])
            best = local_cost(closed, stack, x_closed, p)
            found = local_cost(closed, stack, x_qp, p)
            # The clipped stationary point is the exact minimum; piqp's interior-point answer
            # matches it to its duality-gap tolerance, and so (strong convexity) in x.
            assert best <= found + 1e-12
            assert found - best <= 1e-7 * (1 + abs(found))
            np.testing.assert_allclose(x_qp, x_closed, rtol=0, atol=1e-4)
            u = x_closed[horizon * closed.size :]
            assert np.all((u >= closed.lower) & (u <= closed.upper))


def box_minimum_pattern(c: Case, prices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """u_0 (pL) of the Lagrangian's minimum over the box at ``prices`` (n, N), from the
    explicit F, and the same u_0 of its stationary point, unclipped.

    L = xᵀ H x + cᵀ x + λᵀ (F x − z) is separable with H diagonal, so its minimum over the
    box is its stationary point clipped, entry by entry.
    """
    p = c.problem
    stationary = -(c.data.c + p.F.T @ stacked(prices)) / (2.0 * p.h_diag)
    u0 = p.u_index(0)
    clipped = np.clip(stationary[u0], p.lower[u0], p.upper[u0])
    return clipped * p.v_nominal, stationary[u0] * p.v_nominal


def bad_warm_start(dmpc: DistributedMPC) -> np.ndarray:
    """Prices far from the layer's, which drive the local minima into both bounds."""
    prices = 30.0 * np.random.default_rng(5).standard_normal(dmpc.prices.shape)
    dmpc.warm_start(prices)
    return prices


@pytest.mark.parametrize("solver", ["closed_form", "piqp"])
def test_dmpc_stopped_early_prints_the_box_minimum_at_its_prices(solver: str) -> None:
    """Stopped by s_max after line 6 at the warm-start prices, DMPC prints that local
    minimum: the Lagrangian's minimum over the box (from the explicit F), whose
    unconstrained stationary point leaves the box on both sides."""
    c = case(3, v_min=0.2 * V0)
    p = c.problem
    dmpc = c.dmpc((2, 2), max_iterations=1, local_solver=solver)
    prices = bad_warm_start(dmpc)
    result = dmpc.solve(c.inputs)
    assert result.iterations == 1 and not result.converged
    assert result.status == "iteration limit"
    pattern, unclipped = box_minimum_pattern(c, prices)
    assert (unclipped < p.v_min).any() and (unclipped > p.v_max).any(), "the box binds"
    assert ((pattern > p.v_min) & (pattern < p.v_max)).any(), "and some nodes are free"
    tolerance = 1e-9 if solver == "closed_form" else 1e-4  # piqp: its interior-point accuracy
    np.testing.assert_allclose(result.u, pattern, rtol=0, atol=tolerance * V0)


def test_a_passed_deadline_stops_the_solve_with_its_first_local_minimum() -> None:
    c = case(3, v_min=0.2 * V0)
    dmpc = c.dmpc((2, 2), tolerance=1e-9, max_seconds=1e-9)
    prices = bad_warm_start(dmpc)
    result = dmpc.solve(c.inputs)
    assert result.iterations == 1 and not result.converged and result.status == "deadline"
    pattern, _ = box_minimum_pattern(c, prices)
    np.testing.assert_allclose(result.u, pattern, rtol=0, atol=1e-9 * V0)
    unhurried = c.dmpc((2, 2), tolerance=1e-9, max_iterations=40).solve(c.inputs)
    assert unhurried.iterations == 40


def test_warm_start_takes_prices_by_node_or_stacked_and_keeps_its_own_copy() -> None:
    c = case(3)
    dmpc = c.dmpc((2, 2))
    assert not dmpc.prices.any(), "zero before the first layer"
    prices = np.random.default_rng(3).standard_normal(dmpc.prices.shape)
    dmpc.warm_start(stacked(prices))  # as older jobs stored them
    np.testing.assert_array_equal(dmpc.prices, prices)
    dmpc.warm_start(prices)
    kept = prices.copy()
    prices += 1.0
    np.testing.assert_array_equal(dmpc.prices, kept)
    with pytest.raises(ValueError, match="do not fit"):
        dmpc.warm_start(prices[1:])
    dmpc.warm_start(None)
    assert not dmpc.prices.any()


def test_dmpc_settings_default_to_a_job_s() -> None:
    """DMPCSettings() runs as a job's default controller section does (its defaults)."""
    assert DMPCSettings() == DMPCSettings.of(ControllerConfig())


def test_first_price_step_is_the_safe_step() -> None:
    step = PriceStep(safe_step=0.5, tolerance=1e-4)
    assert step.next_step(PartialSums(-1.0, 1.0, 1.0, 1.0), first=True) == 0.5


@pytest.mark.parametrize(
    "sums",
    [
        PartialSums(1.0, 2.0, 1.0, 1.0),  # positive ratio ⇒ negative BB step
        PartialSums(0.0, 2.0, 1.0, 1.0),  # zero BB step
        PartialSums(-1.0, 0.0, 1.0, 1.0),  # no change of the gradient
        PartialSums(-1.0, 1e-320, 1.0, 1.0),  # overflows to inf
        PartialSums(float("nan"), 1.0, 1.0, 1.0),
    ],
)
def test_unusable_bb_ratio_keeps_the_previous_step(sums: PartialSums) -> None:
    step = PriceStep(safe_step=0.5, tolerance=1e-4)
    assert step.next_step(PartialSums(-3.0, 2.0, 1.0, 1.0), first=False) == 1.5
    assert step.next_step(sums, first=False) == 1.5


@settings(max_examples=50, deadline=None)
@given(ratio=st.floats(1e-9, 1e12), dg_dg=st.floats(1e-6, 1e6))
def test_bb_step_is_the_ratio_clamped_to_the_safe_range(ratio: float, dg_dg: float) -> None:
    step = PriceStep(safe_step=0.25, tolerance=1e-4)
    gamma = step.next_step(PartialSums(-ratio * dg_dg, dg_dg, 1.0, 1.0), first=False)
    low, high = 0.25 * step.min_factor, 0.25 * step.max_factor
    assert low <= gamma <= high
    assert gamma == pytest.approx(min(max(ratio, low), high), rel=1e-9)


def test_stopping_test_on_zero_prices() -> None:
    step = PriceStep(safe_step=1.0, tolerance=1e-3)
    assert step.converged(1.0, PartialSums(0.0, 0.0, 0.0, 0.0))
    assert not step.converged(1.0, PartialSums(0.0, 0.0, 1e-30, 0.0))
    assert step.converged(1.0, PartialSums(0.0, 0.0, 1e-8, 1.0))
    assert not step.converged(1.0, PartialSums(0.0, 0.0, 1e-4, 1.0))


@pytest.mark.parametrize("regions", [(1, 1), (3, 2)])
@pytest.mark.parametrize("horizon", [1, 3])
def test_safe_step_is_below_one_over_the_dual_lipschitz_constant(
    regions: tuple[int, int], horizon: int
) -> None:
    """∇g has Lipschitz constant ‖F‖₂² / (2 min H); the safe step must not exceed its inverse."""
    c = case(horizon)
    dmpc = c.dmpc(regions)
    spectral = np.linalg.norm(c.problem.F.toarray(), 2)
    assert 0 < dmpc.safe_step <= 2.0 * c.problem.h_diag.min() / spectral**2


def test_warm_start_needs_fewer_iterations_on_an_identical_layer() -> None:
    c = case(3)
    dmpc = c.dmpc((2, 2), tolerance=1e-5, max_iterations=3000)
    cold = dmpc.solve(c.inputs)
    warm = dmpc.solve(c.inputs)
    assert cold.converged and warm.converged
    assert warm.iterations < cold.iterations / 2
    cold_cost = c.problem.cost_of_inputs(c.problem.inputs(cold.x), c.data)
    warm_cost = c.problem.cost_of_inputs(c.problem.inputs(warm.x), c.data)
    assert warm_cost == pytest.approx(cold_cost, rel=1e-3)
