"""The graph-based height evolution model (paper §III).

* The *step model* (eqs. 3–4) advances the height map by one nozzle time step:
  ``h_{k+1} = A_k h_k + B_k u_k`` with ``A_k = I − D K_k Dᵀ``. Only links near the nozzle
  flow at step k (liquid that has just landed is mobile, cured material is not), so A_k
  differs from the identity only on a small window, and a step costs O(window).
* The *lifted model* (eqs. 5–6) maps one layer to the next: ``h_{L+1} = 𝒜 h_L + ℬ u_L``.
  It is built as sparse matrices, never dense ``n × n`` ones; see :func:`lift`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # scipy is loaded where a matrix is built, not by every command
    import scipy.sparse as sp

from inkjet.model.droplet import Footprints
from inkjet.model.grid import AxisValue, Grid


class UnstableFlowError(ValueError):
    """Raised when the flowability would make the step model unstable."""


@dataclass(frozen=True)
class StepWindow:
    """The nodes whose height moves at one time step, and A_k restricted to them."""

    nodes: np.ndarray
    a_local: np.ndarray


def along_axes(grid: Grid, value: AxisValue | np.ndarray) -> np.ndarray:
    """One value per link: a pair gives the links along x its first, those along y its
    second; anything else is broadcast (a scalar, or already one value per link)."""
    if isinstance(value, tuple):
        links = np.empty(grid.n_links)
        links[: grid.n_horizontal_links] = value[0]
        links[grid.n_horizontal_links :] = value[1]
        return links
    return np.broadcast_to(np.asarray(value, dtype=float), (grid.n_links,))


def link_flowability(grid: Grid, flowability: AxisValue | np.ndarray) -> np.ndarray:
    """K of every link from the square-grid K: ``K · p_⊥ / p_∥`` (the job's ``flowability``).

    Liquid crosses the face between two cells like a diffusive flux: volume per step
    ``D Δt · (face length / link length) · Δh``. Spread over the cell area ``p_x p_y`` it
    moves the height by ``D Δt / p_∥² · Δh``. Taking ``K = D Δt / (p_x p_y)`` — the K of a
    square grid with the same cell area — a link along x gets ``K p_y / p_x`` and one
    along y ``K p_x / p_y``; on a square grid every link keeps K exactly. A pair is a
    square-grid K per axis (a liquid that runs more easily along one of them).
    """
    k = along_axes(grid, flowability)
    # filled in place, without link-sized temporaries (2.5 GB of them on a production tray)
    links, along_x = np.empty(grid.n_links), grid.n_horizontal_links
    np.multiply(k[:along_x], grid.pitch_y / grid.pitch_x, out=links[:along_x])
    np.multiply(k[along_x:], grid.pitch_x / grid.pitch_y, out=links[along_x:])
    return links


def busiest_degree(grid: Grid, flowability: AxisValue) -> float:
    """The largest total K over one node's links for a uniform square-grid K (per axis).

    The busiest node has up to two links along each axis, weighted by
    :func:`link_flowability`.
    """
    k_x, k_y = flowability if isinstance(flowability, tuple) else (flowability, flowability)
    along_x = min(grid.nx - 1, 2) * k_x * (grid.pitch_y / grid.pitch_x)
    along_y = min(grid.ny - 1, 2) * k_y * (grid.pitch_x / grid.pitch_y)
    return along_x + along_y


def max_stable_flowability(grid: Grid) -> float:
    """Largest uniform square-grid K for which every A_k is non-negative and non-expansive.

    A_k = I − L_K with L_K a weighted graph Laplacian. If every node's weighted degree is at
    most 1, A_k has a non-negative diagonal (no node gives away more liquid than it has) and
    by Gershgorin its eigenvalues lie in [−1, 1] (:func:`busiest_degree`): K ≤ 1/4 on a
    square grid of at least 3 × 3 nodes, K ≤ 1 / (2 p_y/p_x + 2 p_x/p_y) on an anisotropic
    one.
    """
    return 1.0 / busiest_degree(grid, 1.0)


def check_stable(grid: Grid, flowability: float | np.ndarray) -> None:
    """Refuse a K that makes some A_k unstable (see :func:`max_stable_flowability`)."""
    k = along_axes(grid, flowability)
    if np.any(k <= 0):
        raise UnstableFlowError(f"flowability K must be > 0 on every link, got min {k.min():g}")
    start, end = grid.link_ends
    degree = np.bincount(start, k, grid.n) + np.bincount(end, k, grid.n)
    if degree.max() > 1.0 + 1e-12:
        raise UnstableFlowError(
            "flowability K is outside the stable range: the links of a node may carry at "
            f"most 1 in total (K ≤ {max_stable_flowability(grid):g} for a uniform "
            f"square-grid K), got {degree.max():g}"
        )


@dataclass
class FlowModel:
    """Step model of one layer: grid, printing path, per-link flowability K and flow radius.

    ``flow_radius`` (in nodes, Chebyshev distance) sets which links flow at step k: those with
    both ends within that distance of the nozzle.
    """

    grid: Grid
    path: np.ndarray
    flowability: np.ndarray
    flow_radius: int = 2
    windows: list[StepWindow] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.path = np.asarray(self.path, dtype=np.int64)
        if sorted(self.path.tolist()) != list(range(self.grid.n)):
            raise ValueError("the printing path must visit every node exactly once")
        self.flowability = np.broadcast_to(
            np.asarray(self.flowability, dtype=float), (self.grid.n_links,)
        ).copy()
        if self.flow_radius < 0:
            raise ValueError(f"flow_radius must be ≥ 0, got {self.flow_radius}")
        check_stable(self.grid, self.flowability)
        self.windows = self._windows()

    def _windows(self) -> list[StepWindow]:
        """A_k on every step's window, built in batches of equal window shape.

        The window of step k is the box of nodes within ``flow_radius`` of the nozzle, cut
        at the grid border; it holds the flowing links. All windows of one shape share the
        local link pattern, so their Laplacians are assembled together.
        """
        g, r = self.grid, self.flow_radius
        cx, cy = g.coords(self.path)
        x0, y0 = np.maximum(cx - r, 0), np.maximum(cy - r, 0)
        widths = np.minimum(cx + r, g.nx - 1) - x0 + 1
        heights = np.minimum(cy + r, g.ny - 1) - y0 + 1
        windows: list[StepWindow | None] = [None] * g.n
        for width, height in set(zip(widths.tolist(), heights.tolist(), strict=True)):
            steps = np.flatnonzero((widths == width) & (heights == height))
            grid_x, grid_y = np.meshgrid(np.arange(width), np.arange(height), indexing="xy")
            lx, ly = grid_x.ravel(), grid_y.ravel()
            gx, gy = x0[steps, None] + lx, y0[steps, None] + ly  # (steps, m) node coordinates
            nodes = gy * g.nx + gx
            m = width * height
            a_local = np.broadcast_to(np.eye(m), (steps.size, m, m)).copy()
            local = np.arange(m)
            right = local[lx < width - 1]
            down = local[ly < height - 1]
            link_ids = [
                (right, right + 1, gy[:, right] * (g.nx - 1) + gx[:, right]),
                (down, down + width, g.n_horizontal_links + nodes[:, down]),
            ]
            for starts, ends, links in link_ids:
                for j, (a, b) in enumerate(zip(starts, ends, strict=True)):
                    k = self.flowability[links[:, j]]
                    a_local[:, a, a] -= k
                    a_local[:, b, b] -= k
                    a_local[:, a, b] += k
                    a_local[:, b, a] += k
            for i, step in enumerate(steps):
                windows[step] = StepWindow(nodes=nodes[i], a_local=a_local[i])
        return windows  # type: ignore[return-value]

    def step_matrix(self, k: int) -> sp.csr_matrix:
        """A_k = I − D K_k Dᵀ as a sparse n × n matrix (for tests and small grids)."""
        import scipy.sparse as sp

        w = self.windows[k]
        delta = sp.coo_matrix(w.a_local - np.eye(w.nodes.size))
        rows, cols = w.nodes[delta.row], w.nodes[delta.col]
        return sp.identity(self.grid.n, format="csr") + sp.csr_matrix(
            (delta.data, (rows, cols)), shape=(self.grid.n, self.grid.n)
        )

    def print_layer(self, h: np.ndarray, footprints: Footprints, volumes: np.ndarray) -> np.ndarray:
        """Run the step model (eq. 3) along the path: one droplet per time step.

        ``footprints`` and ``volumes`` (pL) are in time-step order.
        """
        h = np.array(h, dtype=float)
        for k, w in enumerate(self.windows):
            h[w.nodes] = w.a_local @ h[w.nodes]
            nodes, heights = footprints.column(k)
            h[nodes] += heights * volumes[k]
        return h


@dataclass(frozen=True)
class LiftedModel:
    """The layer-to-layer model h_{L+1} = 𝒜 h_L + ℬ u_L (eq. 6), u_L indexed by node (pL).

    ``tolerance`` is the truncation: in each column, entries below ``tolerance`` times the
    column's largest entry were dropped and their sum moved onto that largest entry, so every
    column keeps its mass (together with the far smaller pruning while lifting, see
    :func:`lift`).
    """

    A: sp.csr_matrix
    B: sp.csr_matrix
    tolerance: float

    def predict(self, h: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.A @ h + self.B @ u


def _truncate_columns(m: sp.spmatrix, tolerance: float, mass: np.ndarray) -> sp.csr_matrix:
    """Drop entries below ``tolerance`` × their column's largest; restore each column's mass.

    ``mass`` is the exact column sum (1 for 𝒜, the droplet's volume for ℬ). The first
    largest entry of each column takes up the difference, which covers both what this
    truncation drops and what the pruning inside :func:`lift` dropped before.
    """
    import scipy.sparse as sp

    m = sp.csc_matrix(m, copy=True)
    m.sum_duplicates()
    col = np.repeat(np.arange(m.shape[1]), np.diff(m.indptr))
    magnitude = np.abs(m.data)
    col_max = np.zeros(m.shape[1])
    filled = np.diff(m.indptr) > 0
    col_max[filled] = np.maximum.reduceat(magnitude, m.indptr[:-1][filled])
    if tolerance > 0:
        m.data[magnitude < tolerance * col_max[col]] = 0.0
    deficit = mass - np.bincount(col, m.data, m.shape[1])
    candidates = np.flatnonzero(magnitude == col_max[col])
    owner_cols, first = np.unique(col[candidates], return_index=True)
    m.data[candidates[first]] += deficit[owner_cols]
    m.eliminate_zeros()
    return m.tocsr()


def lift(
    flow: FlowModel, footprints: Footprints, tolerance: float = 1e-9, chunk: int | None = None
) -> LiftedModel:
    """Build 𝒜 = A_n ⋯ A_1 and ℬ = [A_n⋯A_2 B_1, …, A_n B_{n-1}, B_n] (eq. 5) sparsely.

    The path is cut into chunks of consecutive steps. A chunk moves only the nodes U its
    windows touch, so its product C_t = I + E_t and the propagated droplets G_t are dense
    blocks on U, computed exactly by running the step model there. Then, walking the
    chunks backwards with the suffix product S = C_T ⋯ C_{t+1} (sparse, starting at I),
    ℬ's columns for chunk t are S G_t and S ← S C_t; finally 𝒜 = S. Work and memory grow
    with n times the spread of one impulse, not with n².

    To stay sparse, E_t, G_t and S drop entries below ``tolerance`` · 1e-3 (absolute, or
    relative to G_t's largest entry) as they are built. The final truncation (see
    :class:`LiftedModel`) then gives every column its exact mass back, so 1ᵀ𝒜 = 1ᵀ and
    every ℬ column holds its droplet's volume (column sum × cell area = 1 pL per pL) to
    rounding.

    ``footprints`` are the controller's droplets in time-step order.
    """
    import scipy.sparse as sp

    grid, n = flow.grid, flow.grid.n
    chunk = chunk or max(grid.nx, grid.ny)
    inner_tol = tolerance * 1e-3
    starts = range(0, n, chunk)
    blocks: list[tuple[np.ndarray, sp.csr_matrix, sp.csr_matrix]] = []
    for k0 in starts:
        steps = range(k0, min(k0 + chunk, n))
        touched = [flow.windows[k].nodes for k in steps]
        touched += [footprints.column(k)[0] for k in steps]
        u_nodes = np.unique(np.concatenate(touched))
        size = u_nodes.size
        # [M | G]: M accumulates the chunk's product, G the propagated droplets.
        work = np.zeros((size, size + len(steps)))
        work[:, :size] = np.eye(size)
        for j, k in enumerate(steps):
            w = flow.windows[k]
            rows = np.searchsorted(u_nodes, w.nodes)
            work[rows] = w.a_local @ work[rows]
            nodes, heights = footprints.column(k)
            work[np.searchsorted(u_nodes, nodes), size + j] += heights
        e_block = work[:, :size] - np.eye(size)
        e_block[np.abs(e_block) < inner_tol] = 0.0
        g_block = work[:, size:]
        g_block[np.abs(g_block) < inner_tol * np.abs(g_block).max()] = 0.0
        embed = sp.csr_matrix((np.ones(size), (np.arange(size), u_nodes)), shape=(size, n))
        blocks.append((u_nodes, sp.csr_matrix(e_block) @ embed, sp.csr_matrix(g_block)))

    suffix = sp.identity(n, format="csc")
    b_parts: list[sp.csc_matrix] = []
    for u_nodes, e_full, g_block in reversed(blocks):
        s_u = suffix[:, u_nodes]
        b_parts.append(sp.csc_matrix(s_u @ g_block))
        suffix = sp.csc_matrix(suffix + s_u @ e_full)
        small = np.abs(suffix.data) < inner_tol
        if small.any():
            suffix.data[small] = 0.0
            suffix.eliminate_zeros()
    b_steps = sp.hstack(b_parts[::-1], format="csc")
    by_node = np.argsort(flow.path)
    droplet_mass = footprints.heights.sum(axis=1)[by_node]
    return LiftedModel(
        A=_truncate_columns(suffix, tolerance, np.ones(n)),
        B=_truncate_columns(b_steps[:, by_node], tolerance, droplet_mass),
        tolerance=tolerance,
    )
