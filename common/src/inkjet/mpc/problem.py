"""The MPC problem of one layer as the partitionable QP of eqs. (12)–(15).

Variables (eq. 13), stacked by horizon step, each block one value per node::

    x = [e_1, …, e_N, u_0, …, u_{N-1}],   e_i = h_{i|L} − r_{i|L}

Cost (eqs. 8, 11, 14) ``xᵀ H x + cᵀ x`` with H diagonal: Q on e_1…e_{N-1}, P on e_N and an
input weight R on every u_i, which penalises ``‖u_i − ū_i‖²`` (ū_i the open-loop pattern).
R > 0 makes the primal strongly convex, so the dual function is differentiable with a
Lipschitz gradient — the property the price ascent of Algorithm 1 relies on. (e_0 is
measured, so its cost is a constant and is left out.)

Dynamics ``F x = z`` (the equality of eq. 12), one block row per horizon step::

    e_1         − ℬ u_0     = 𝒜 h_L − r_1
    e_{i+1} − 𝒜 e_i − ℬ u_i = 𝒜 r_i − r_{i+1}     (i ≥ 1)

Box ``u_min ≤ u_i ≤ u_max`` (eqs. 9, 15). Internally heights are in units of the layer
height and volumes in units of the nominal droplet volume, so every block is O(1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # scipy is loaded where a matrix is built, not by every command
    import scipy.sparse as sp

from inkjet.model.flow import LiftedModel


@dataclass(frozen=True)
class Weights:
    """Q (tracking), P (terminal) and R (input) weights, scalars times the identity."""

    q: float = 1.0
    p: float = 1.0
    r: float = 0.1


@dataclass(frozen=True)
class LayerQP:
    """What defines the layer QP besides 𝒜 and ℬ: horizon N, weights, box (pL) and units.

    Internally heights are in units of ``layer_height`` and volumes in units of
    ``v_nominal``, so every block of the QP is O(1).
    """

    horizon: int
    weights: Weights
    v_min: float
    v_max: float
    v_nominal: float
    layer_height: float

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be ≥ 1, got {self.horizon}")
        w = self.weights
        if w.q <= 0 or w.p <= 0 or w.r <= 0:
            raise ValueError("weights Q, P and R must be > 0")

    @property
    def volume_scale(self) -> float:
        """ℬ's factor from mm per pL to layer heights per nominal volume."""
        return self.v_nominal / self.layer_height


@dataclass(frozen=True)
class LayerInputs:
    """What a controller reads to plan one layer; every controller's layer QP comes from it.

    ``scan`` is the measured h_L (mm, by node), ``references`` r_0 … r_N (mm, (N+1, n)) and
    ``u_ref`` the open-loop patterns ū_0 … ū_{N−1} (pL, (N, n)). CMPC turns it into z and c
    with the explicit 𝒜 (:meth:`MPCProblem.layer_data`); DMPC's shares each read their tile.
    """

    scan: np.ndarray
    references: np.ndarray
    u_ref: np.ndarray


@dataclass(frozen=True)
class LayerData:
    """What changes from layer to layer: the right-hand side z and the linear cost c."""

    z: np.ndarray
    c: np.ndarray
    constant: float


class MPCProblem:
    """Eqs. (12)–(15) for a lifted model, horizon N and input box [v_min, v_max] (pL)."""

    def __init__(
        self,
        lifted: LiftedModel,
        horizon: int,
        weights: Weights,
        v_min: float,
        v_max: float,
        v_nominal: float,
        layer_height: float,
    ) -> None:
        self.qp = LayerQP(horizon, weights, v_min, v_max, v_nominal, layer_height)
        self.n = lifted.A.shape[0]
        self.horizon = horizon
        self.weights = weights
        self.v_nominal = v_nominal
        self.v_min, self.v_max = v_min, v_max
        self.layer_height = layer_height
        self.A = lifted.A.tocsr()
        self.B = (lifted.B * self.qp.volume_scale).tocsr()
        n, big_n = self.n, horizon
        self.F = self._dynamics_matrix()
        self.h_diag = np.concatenate(
            [
                np.full((big_n - 1) * n, weights.q),
                np.full(n, weights.p),
                np.full(big_n * n, weights.r),
            ]
        )
        self.lower = np.concatenate(
            [np.full(big_n * n, -np.inf), np.full(big_n * n, v_min / v_nominal)]
        )
        self.upper = np.concatenate(
            [np.full(big_n * n, np.inf), np.full(big_n * n, v_max / v_nominal)]
        )

    @property
    def n_variables(self) -> int:
        return 2 * self.horizon * self.n

    def e_index(self, i: int) -> slice:
        """Slice of e_i (i = 1…N) in x."""
        return slice((i - 1) * self.n, i * self.n)

    def u_index(self, i: int) -> slice:
        """Slice of u_i (i = 0…N−1) in x."""
        start = (self.horizon + i) * self.n
        return slice(start, start + self.n)

    def _dynamics_matrix(self) -> sp.csr_matrix:
        import scipy.sparse as sp

        big_n, n = self.horizon, self.n
        shift = sp.diags(np.ones(big_n - 1), -1, shape=(big_n, big_n))
        e_part = sp.kron(sp.identity(big_n), sp.identity(n)) - sp.kron(shift, self.A)
        u_part = -sp.kron(sp.identity(big_n), self.B)
        return sp.hstack([e_part, u_part], format="csr")

    def layer_data(self, inputs: LayerInputs) -> LayerData:
        """z and c for the scan h_L, references r_0…r_N and open-loop patterns ū_0…ū_{N-1}."""
        ell, v0 = self.layer_height, self.v_nominal
        r = np.asarray(inputs.references, dtype=float) / ell
        u_bar = np.asarray(inputs.u_ref, dtype=float) / v0
        z = np.empty(self.horizon * self.n)
        z[: self.n] = self.A @ (np.asarray(inputs.scan, dtype=float) / ell) - r[1]
        for i in range(1, self.horizon):
            z[i * self.n : (i + 1) * self.n] = self.A @ r[i] - r[i + 1]
        c = np.concatenate([np.zeros(self.horizon * self.n), -2.0 * self.weights.r * u_bar.ravel()])
        return LayerData(z=z, c=c, constant=self.weights.r * float(u_bar.ravel() @ u_bar.ravel()))

    def objective(self, x: np.ndarray, data: LayerData) -> float:
        """J of eq. (8) plus the input term, for a stacked x (scaled units)."""
        return float(x @ (self.h_diag * x) + data.c @ x + data.constant)

    def states_from_inputs(self, inputs: np.ndarray, data: LayerData) -> np.ndarray:
        """The x whose tracking errors follow the model exactly from scaled inputs (N, n)."""
        x = np.empty(self.n_variables)
        x[self.horizon * self.n :] = np.asarray(inputs).ravel()
        e_prev = np.zeros(self.n)
        for i in range(self.horizon):
            u = x[self.u_index(i)]
            e_prev = (
                (self.A @ e_prev if i else 0.0) + self.B @ u + data.z[i * self.n : (i + 1) * self.n]
            )
            x[self.e_index(i + 1)] = e_prev
        return x

    def cost_of_inputs(self, inputs: np.ndarray, data: LayerData) -> float:
        """The true MPC cost of an input sequence: errors predicted by the model, not trusted."""
        return self.objective(self.states_from_inputs(inputs, data), data)

    def first_input(self, x: np.ndarray) -> np.ndarray:
        """u_{0|L} in pL: the droplet pattern applied to the next layer."""
        return x[self.u_index(0)] * self.v_nominal

    def inputs(self, x: np.ndarray) -> np.ndarray:
        return x[self.horizon * self.n :].reshape(self.horizon, self.n)


def stacked(by_node: np.ndarray) -> np.ndarray:
    """(n, N) lanes → one vector stacked by horizon step, the layout of MPCProblem."""
    return np.ascontiguousarray(by_node.T).ravel()


def by_node(stack: np.ndarray, horizon: int) -> np.ndarray:
    """The inverse of :func:`stacked`."""
    return np.ascontiguousarray(np.asarray(stack, dtype=float).reshape(horizon, -1).T)
