"""Grid graph, step model and lifted model (paper §III): the mathematics that can go wrong.

* D (eq. 2) has one +1 (link end) and one −1 (link start) per column, on 4-neighbours.
* Every step matrix A_k = I − D K_k Dᵀ (eqs. 3–4) and the lifted 𝒜 (eq. 6) conserve mass,
  1ᵀA = 1ᵀ, and ℬ's columns hold exactly one droplet's volume; truncation keeps both.
* The lifted model is the step model run along the path: exactly without truncation, and
  within the error :class:`~inkjet.model.flow.LiftedModel` documents with it.
* Flowabilities outside (0, K_max] are refused with :class:`~inkjet.model.flow.UnstableFlowError`.
* All of it holds on a grid with a pitch per axis too, where a link carries K · p_⊥ / p_∥.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from inkjet.model.droplet import PICOLITRE_MM3, Footprints, gaussian_stencil, place
from inkjet.model.flow import (
    FlowModel,
    LiftedModel,
    UnstableFlowError,
    lift,
    link_flowability,
    max_stable_flowability,
)
from inkjet.model.grid import Grid
from inkjet.model.path import printing_path

K = 0.1
RADIUS = 1
LIFT_TOLERANCE = 1e-5
MASS_ATOL = 1e-9
V0 = 0.03 * 0.125**2 / PICOLITRE_MM3  # one layer height of liquid per cell, pL
SHAPES = [(7, 5), (5, 7), (12, 12)]
PATHS = ["raster", "serpentine"]
SQUARE = (0.125, 0.125)
PITCHES = [SQUARE, (0.0423, 0.0847)]  # and a 600 × 300 dpi tray


def flow_cases(max_side: int) -> dict[str, st.SearchStrategy]:
    """Strategies for a flow model (grid sides, path, K as a fraction of K_max, window
    radius) and a seed for its layer."""
    return {
        "nx": st.integers(2, max_side),
        "ny": st.integers(2, max_side),
        "kind": st.sampled_from(PATHS),
        "k_fraction": st.floats(0.01, 1.0),
        "radius": st.integers(0, 2),
        "seed": st.integers(0, 2**31),
    }


@cache
def build(
    nx: int,
    ny: int,
    kind: str = "raster",
    k: float = K,
    radius: int = RADIUS,
    pitch: tuple[float, float] = SQUARE,
) -> tuple[Grid, np.ndarray, FlowModel, Footprints]:
    grid = Grid(nx, ny, *pitch)
    path = printing_path(kind, grid)
    flow = FlowModel(grid, path, link_flowability(grid, k), radius)
    return grid, path, flow, place(grid, path, gaussian_stencil(0.45, 2))


@cache
def lifted(
    nx: int,
    ny: int,
    kind: str = "raster",
    tolerance: float = LIFT_TOLERANCE,
    pitch: tuple[float, float] = SQUARE,
) -> LiftedModel:
    _, _, flow, footprints = build(nx, ny, kind, pitch=pitch)
    return lift(flow, footprints, tolerance)


def random_layer(grid: Grid, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Uneven heights (mm) and droplet volumes in [0, 2 v0] (pL, by node)."""
    rng = np.random.default_rng(seed)
    return 0.03 * rng.uniform(0.0, 5.0, grid.n), rng.uniform(0.0, 2.0 * V0, grid.n)


def column_sums(m: sp.spmatrix) -> np.ndarray:
    return np.asarray(m.sum(axis=0)).ravel()


def droplet_volumes(grid: Grid, b: sp.spmatrix) -> np.ndarray:
    """pL of liquid per pL fired, by column: column sum × cell area / (mm³ per pL)."""
    return column_sums(b) * grid.cell_area / PICOLITRE_MM3


# --- grid and incidence matrix (eq. 2) --------------------------------------------------------


def check_incidence(grid: Grid) -> None:
    d = grid.incidence().toarray()
    assert d.shape == (grid.n, grid.ny * (grid.nx - 1) + grid.nx * (grid.ny - 1))
    assert set(np.unique(d)) <= {-1.0, 0.0, 1.0}
    assert np.all((d == 1).sum(axis=0) == 1), "each link ends at exactly one node"
    assert np.all((d == -1).sum(axis=0) == 1), "each link starts at exactly one node"
    start, end = grid.link_ends
    links = np.arange(grid.n_links)
    assert np.all(d[end, links] == 1) and np.all(d[start, links] == -1)
    # Links join 4-neighbours and point in +x (first) or +y (after the horizontal ones).
    (sx, sy), (ex, ey) = grid.coords(start), grid.coords(end)
    horizontal = links < grid.n_horizontal_links
    assert np.all((ex - sx == 1) & (ey == sy) | ~horizontal)
    assert np.all((ey - sy == 1) & (ex == sx) | horizontal)
    assert len(set(zip(start.tolist(), end.tolist(), strict=True))) == grid.n_links
    # D Dᵀ is the graph Laplacian: node degrees 2 (corner), 3 (edge), 4 (interior).
    laplacian = d @ d.T
    ix, iy = grid.coords(np.arange(grid.n))
    degree = (ix > 0).astype(int) + (ix < grid.nx - 1) + (iy > 0) + (iy < grid.ny - 1)
    np.testing.assert_array_equal(np.diag(laplacian), degree)


@pytest.mark.parametrize("shape", [(2, 2), (3, 2), (2, 3), (7, 5), (5, 7), (12, 12)])
def test_incidence_has_one_start_and_one_end_per_link(shape: tuple[int, int]) -> None:
    check_incidence(Grid(*shape))


@settings(max_examples=30, deadline=None)
@given(nx=st.integers(2, 15), ny=st.integers(2, 15))
def test_incidence_property(nx: int, ny: int) -> None:
    check_incidence(Grid(nx, ny))


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_box_queries_match_brute_force(data: st.DataObject) -> None:
    grid = Grid(data.draw(st.integers(2, 9)), data.draw(st.integers(2, 9)))
    x0 = data.draw(st.integers(0, grid.nx - 1))
    x1 = data.draw(st.integers(x0, grid.nx - 1))
    y0 = data.draw(st.integers(0, grid.ny - 1))
    y1 = data.draw(st.integers(y0, grid.ny - 1))
    ix, iy = grid.coords(np.arange(grid.n))
    inside = (ix >= x0) & (ix <= x1) & (iy >= y0) & (iy <= y1)
    assert sorted(grid.nodes_in_box(x0, x1, y0, y1).tolist()) == np.flatnonzero(inside).tolist()
    start, end = grid.link_ends
    both = inside[start] & inside[end]
    assert sorted(grid.links_in_box(x0, x1, y0, y1).tolist()) == np.flatnonzero(both).tolist()


def test_grid_rejects_degenerate_sizes() -> None:
    with pytest.raises(ValueError, match="at least 2 × 2"):
        Grid(1, 5)
    with pytest.raises(ValueError, match="pitch"):
        Grid(3, 3, pitch_x=0.0)
    with pytest.raises(ValueError, match="pitch_y must be positive"):
        Grid(3, 3, 0.1, -0.1)


def test_one_pitch_is_a_square_grid() -> None:
    grid = Grid(3, 3, 0.1)
    assert (grid.pitch_x, grid.pitch_y, grid.pitch_mm) == (0.1, 0.1, 0.1)
    assert grid == Grid(3, 3, 0.1, 0.1)
    tray = Grid(3, 3, 0.0423, 0.0847)
    assert tray.pitch_mm == (0.0423, 0.0847)
    assert tray.cell_area == 0.0423 * 0.0847


# --- step model (eqs. 3–4) --------------------------------------------------------------------


@pytest.mark.parametrize("pitch", PITCHES)
@pytest.mark.parametrize("kind", PATHS)
@pytest.mark.parametrize("shape", [(7, 5), (5, 7)])
def test_step_matrices_are_eq3_and_conserve_mass(
    shape: tuple[int, int], kind: str, pitch: tuple[float, float]
) -> None:
    grid, path, flow, _ = build(*shape, kind, pitch=pitch)
    pitch_x, pitch_y = pitch
    along_x = np.arange(grid.n_links) < grid.n_horizontal_links
    k_links = np.where(along_x, K * pitch_y / pitch_x, K * pitch_x / pitch_y)
    d = grid.incidence()
    for k in range(grid.n):
        a_k = flow.step_matrix(k)
        # A_k = I − D K_k Dᵀ with K_k the flowability of the links in the nozzle's window.
        cx, cy = grid.coords(int(path[k]))
        box = (
            max(cx - RADIUS, 0),
            min(cx + RADIUS, grid.nx - 1),
            max(cy - RADIUS, 0),
            min(cy + RADIUS, grid.ny - 1),
        )
        k_diag = np.zeros(grid.n_links)
        k_diag[grid.links_in_box(*box)] = k_links[grid.links_in_box(*box)]
        expected = sp.identity(grid.n) - d @ sp.diags(k_diag) @ d.T
        assert abs(a_k - expected).max() < 1e-15
        np.testing.assert_allclose(column_sums(a_k), 1.0, rtol=0, atol=1e-15)
        assert a_k.min() >= 0.0, "K ≤ K_max keeps A_k non-negative"


@pytest.mark.parametrize("pitch", PITCHES)
@settings(max_examples=25, deadline=None)
@given(**flow_cases(max_side=8))
def test_print_layer_adds_exactly_the_fired_volume(
    pitch: tuple[float, float], nx: int, ny: int, kind: str, k_fraction: float, radius: int,
    seed: int,
) -> None:  # fmt: skip
    grid = Grid(nx, ny, *pitch)
    path = printing_path(kind, grid)
    k = link_flowability(grid, k_fraction * max_stable_flowability(grid))
    flow = FlowModel(grid, path, k, radius)
    footprints = place(grid, path, gaussian_stencil(0.45, 2))
    h, v = random_layer(grid, seed)
    after = flow.print_layer(h, footprints, v)
    volume_mm3 = (after.sum() - h.sum()) * grid.cell_area
    assert volume_mm3 == pytest.approx(v.sum() * PICOLITRE_MM3, rel=1e-12)


# --- lifted model (eqs. 5–6) ------------------------------------------------------------------


@pytest.mark.parametrize("pitch", PITCHES)
@pytest.mark.parametrize("tolerance", [0.0, 1e-9, LIFT_TOLERANCE, 1e-3])
@pytest.mark.parametrize("kind", PATHS)
@pytest.mark.parametrize("shape", SHAPES)
def test_lifted_model_conserves_mass(
    shape: tuple[int, int], kind: str, tolerance: float, pitch: tuple[float, float]
) -> None:
    """1ᵀ𝒜 = 1ᵀ and every ℬ column holds 1 pL per pL (Σ h · p_x p_y), at every tolerance."""
    grid = Grid(*shape, *pitch)
    model = lifted(*shape, kind, tolerance, pitch)
    np.testing.assert_allclose(column_sums(model.A), 1.0, rtol=0, atol=MASS_ATOL)
    np.testing.assert_allclose(droplet_volumes(grid, model.B), 1.0, rtol=0, atol=MASS_ATOL)
    assert model.A.min() >= 0.0 and model.B.min() >= 0.0


@pytest.mark.parametrize("pitch", PITCHES)
@pytest.mark.parametrize("chunk", [None, 1, 3, 1000])
@pytest.mark.parametrize("kind", PATHS)
@pytest.mark.parametrize("shape", SHAPES)
def test_exact_lift_is_the_step_model(
    shape: tuple[int, int], kind: str, chunk: int | None, pitch: tuple[float, float]
) -> None:
    """Without truncation, 𝒜 h + ℬ u is print_layer along the path, for any chunking."""
    grid, path, flow, footprints = build(*shape, kind, pitch=pitch)
    model = lift(flow, footprints, 0.0, chunk=chunk)
    for seed in range(3):
        h, v = random_layer(grid, seed)
        expected = flow.print_layer(h, footprints, v[path])  # print_layer takes step order
        np.testing.assert_allclose(model.predict(h, v), expected, rtol=0, atol=1e-12)


def documented_error_bound(exact: np.ndarray, tolerance: float) -> np.ndarray:
    """Per column, the 1-norm change the truncation rule of LiftedModel allows.

    Entries below ``tolerance`` × the column's largest are dropped and their sum moved onto
    the largest entry, so a column changes by at most twice what it drops; the intermediate
    pruning (1e-3 × tolerance) is covered by counting at least one entry.
    """
    col_max = np.abs(exact).max(axis=0)
    below = (np.abs(exact) < tolerance * col_max) & (exact != 0)
    return 2.0 * tolerance * col_max * np.maximum(below.sum(axis=0), 1)


@pytest.mark.parametrize("kind", PATHS)
@pytest.mark.parametrize("shape", SHAPES)
def test_truncated_lift_matches_step_model_within_documented_tolerance(
    shape: tuple[int, int], kind: str
) -> None:
    grid, path, flow, footprints = build(*shape, kind)
    exact = lifted(*shape, kind, 0.0)
    model = lifted(*shape, kind, LIFT_TOLERANCE)
    bounds = []
    for approx, reference in [(model.A, exact.A), (model.B, exact.B)]:
        ref = reference.toarray()
        bound = documented_error_bound(ref, LIFT_TOLERANCE)
        change = np.abs(approx.toarray() - ref).sum(axis=0)
        assert np.all(change <= bound), f"worst column uses {(change / bound).max():.2f} of it"
        bounds.append(bound)
    assert model.A.nnz + model.B.nnz < exact.A.nnz + exact.B.nnz, "truncation must drop some"
    for seed in range(5):
        h, v = random_layer(grid, seed)
        error = np.abs(model.predict(h, v) - flow.print_layer(h, footprints, v[path])).sum()
        assert error <= bounds[0] @ np.abs(h) + bounds[1] @ np.abs(v) + 1e-12
        assert error <= 1e-3 * 0.03 * grid.n, "and in practice far below a layer height"


@settings(max_examples=25, deadline=None)
@given(**flow_cases(max_side=7), tolerance=st.sampled_from([0.0, 1e-7, 1e-4, 1e-2]))
def test_lift_property(
    nx: int, ny: int, kind: str, k_fraction: float, radius: int, tolerance: float, seed: int
) -> None:
    """Mass conservation at any tolerance, and exactness at tolerance 0, on random setups."""
    grid = Grid(nx, ny)
    path = printing_path(kind, grid)
    flow = FlowModel(grid, path, k_fraction * max_stable_flowability(grid), radius)
    footprints = place(grid, path, gaussian_stencil(0.45, 2))
    model = lift(flow, footprints, tolerance)
    np.testing.assert_allclose(column_sums(model.A), 1.0, rtol=0, atol=MASS_ATOL)
    np.testing.assert_allclose(droplet_volumes(grid, model.B), 1.0, rtol=0, atol=MASS_ATOL)
    if tolerance == 0.0:
        h, v = random_layer(grid, seed)
        expected = flow.print_layer(h, footprints, v[path])
        np.testing.assert_allclose(model.predict(h, v), expected, rtol=0, atol=1e-12)


def test_no_flow_lifts_to_identity_and_footprints() -> None:
    """flow_radius 0: nothing flows, so 𝒜 = I and ℬ's columns are the placed droplets."""
    grid = Grid(6, 4)
    path = printing_path("serpentine", grid)
    footprints = place(grid, path, gaussian_stencil(0.45, 2))
    model = lift(FlowModel(grid, path, K, 0), footprints, 0.0)
    assert abs(model.A - sp.identity(grid.n)).max() == 0.0
    b = model.B.toarray()
    for k, node in enumerate(path):
        nodes, heights = footprints.column(k)
        expected = np.zeros(grid.n)
        expected[nodes] = heights
        np.testing.assert_allclose(b[:, node], expected, rtol=0, atol=1e-18)


# --- stability of the flowability -------------------------------------------------------------


@pytest.mark.parametrize(
    ("shape", "k_max"), [((2, 2), 0.5), ((2, 5), 1 / 3), ((5, 2), 1 / 3), ((5, 5), 0.25)]
)
def test_max_stable_flowability_is_the_limit(shape: tuple[int, int], k_max: float) -> None:
    grid = Grid(*shape)
    path = printing_path("raster", grid)
    assert max_stable_flowability(grid) == pytest.approx(k_max)
    flow = FlowModel(grid, path, k_max, 2)  # at the limit: accepted
    for k in range(grid.n):
        a_k = flow.step_matrix(k).toarray()
        assert a_k.min() >= -1e-15
        assert np.abs(np.linalg.eigvalsh(a_k)).max() <= 1.0 + 1e-12
    with pytest.raises(UnstableFlowError, match=r"outside the stable range.*K ≤"):
        FlowModel(grid, path, k_max * 1.001, 2)


@pytest.mark.parametrize(
    ("pitch", "shape", "k_max"),
    [
        ((0.05, 0.1), (5, 5), 1 / (2 * 2 + 2 / 2)),  # links along x carry 2 K, along y K/2
        ((0.1, 0.05), (5, 5), 1 / (2 * 2 + 2 / 2)),
        ((0.1, 0.3), (5, 2), 1 / (2 * 3 + 1 / 3)),
        ((0.3, 0.1), (5, 2), 1 / (2 / 3 + 3)),
    ],
)
def test_max_stable_flowability_weighs_the_links_by_the_pitches(
    pitch: tuple[float, float], shape: tuple[int, int], k_max: float
) -> None:
    """Gershgorin on the per-link K: the limit holds exactly, and no further."""
    grid = Grid(*shape, *pitch)
    path = printing_path("raster", grid)
    assert max_stable_flowability(grid) == pytest.approx(k_max, rel=1e-12)
    flow = FlowModel(grid, path, link_flowability(grid, k_max), 2)
    for k in range(grid.n):
        a_k = flow.step_matrix(k).toarray()
        assert a_k.min() >= -1e-15
        assert np.abs(np.linalg.eigvalsh(a_k)).max() <= 1.0 + 1e-12
    with pytest.raises(UnstableFlowError, match="stable range"):
        FlowModel(grid, path, link_flowability(grid, k_max * 1.001), 2)


def test_link_flowability_is_k_times_the_face_over_the_link_length() -> None:
    square = Grid(4, 3)
    assert np.array_equal(link_flowability(square, K), np.full(square.n_links, K))
    grid = Grid(4, 3, 0.0423, 0.0847)
    k = link_flowability(grid, K)
    h = grid.n_horizontal_links
    np.testing.assert_allclose(k[:h], K * 0.0847 / 0.0423, rtol=1e-15)
    np.testing.assert_allclose(k[h:], K * 0.0423 / 0.0847, rtol=1e-15)
    # per unit of height difference, the volume a link moves in a step is D Δt · face / length
    # with K = D Δt / (p_x p_y): the same D on both axes
    np.testing.assert_allclose(k[:h] * grid.cell_area * 0.0423 / 0.0847, K * grid.cell_area)
    np.testing.assert_allclose(k[h:] * grid.cell_area * 0.0847 / 0.0423, K * grid.cell_area)


@pytest.mark.parametrize("k", [0.0, -0.1])
def test_non_positive_flowability_is_refused(k: float) -> None:
    grid = Grid(5, 4)
    with pytest.raises(UnstableFlowError, match="must be > 0"):
        FlowModel(grid, printing_path("raster", grid), k, 1)


def test_per_link_flowability_is_checked_link_by_link() -> None:
    grid = Grid(5, 4)
    path = printing_path("raster", grid)
    k = np.full(grid.n_links, 0.1)
    k[3] = 0.0
    with pytest.raises(UnstableFlowError, match="must be > 0"):
        FlowModel(grid, path, k, 1)
    k = np.full(grid.n_links, 0.1)
    node = grid.node(2, 2)  # an interior node: its 4 links may carry 1 in total
    start, end = grid.link_ends
    k[(start == node) | (end == node)] = 0.26
    with pytest.raises(UnstableFlowError, match="stable range"):
        FlowModel(grid, path, k, 1)
    assert issubclass(UnstableFlowError, ValueError)


def test_path_must_visit_every_node_once() -> None:
    grid = Grid(4, 3)
    with pytest.raises(ValueError, match="every node exactly once"):
        FlowModel(grid, np.r_[0, np.arange(grid.n - 1)], K, 1)
