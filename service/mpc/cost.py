"""Tracking cost of Eq. 6 (virtual reference point) and Eq. 7 (consensus), as a quadratic in z.

J(z) = 1/2 z^T H z + q^T z + const, with H fixed per built problem and q depending on the desired
states of this tick, so both the QP and the NLPs re-solve with new parameters only.

Stage terms run over s = 1..K-1, the terminal weight W (LQR/Lyapunov P of Eq. 18, or Q_n) replaces
the stage weight at s = K (the Eq. 17 form the stability argument needs); inputs are weighted over
all K applied steps, so the held last block counts K - C + 1 times.

Consensus (Eq. 7) weighs the relative error x_j - x_i - D_ij of every edge in both directions
(i.e. twice per undirected edge; the paper prints x_i - x_j - D_ij, which contradicts its own
D_ij = x_j^d - x_i^d). The relative errors leave the formation's absolute position (its centroid)
free; it is anchored only by the terminal term e(k+K)^T W e(k+K) of Eq. 7 on the desired states
of the virtual reference, which is kept here, so the formation drifts toward the reference only
through the end of the horizon.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .formation import laplacian
from .layout import Layout


class TrackingCost:
    """Quadratic tracking cost over the variable layout."""

    def __init__(self, layout: Layout, q: np.ndarray, r: np.ndarray, w_terminal: np.ndarray,
                 formation: str, edges: tuple[tuple[int, int], ...]) -> None:
        self.layout, self.q, self.r, self.w = layout, q, r, w_terminal
        self.formation = formation
        self.edges = np.array(edges, dtype=int).reshape(-1, 2)
        n, k, c = layout.n, layout.k, layout.c
        self.u_weight = np.ones(c)
        self.u_weight[c - 1] = k - c + 1
        blocks = [sp.kron(sp.eye(n), 2.0 * self.u_weight[ci] * r) for ci in range(c)]
        eye_n = sp.eye(n)
        if formation == "consensus":
            lap = sp.csr_matrix(laplacian(n, edges))
            stage = sp.kron(lap, 4.0 * q)
            terminal = stage + sp.kron(eye_n, 2.0 * w_terminal)
        else:
            stage = sp.kron(eye_n, 2.0 * q)
            terminal = sp.kron(eye_n, 2.0 * w_terminal)
        blocks += [stage] * (k - 1) + [terminal]
        self.hessian = sp.block_diag(blocks, format="csc")

    def gradient(self, xd: np.ndarray, drel: np.ndarray) -> np.ndarray:
        """q of J at z = 0 for desired states xd (K+1, N, 6) and edge targets drel (K+1, E, 3)."""
        lay = self.layout
        grad = np.zeros(lay.nz)
        gx = np.zeros((lay.k, lay.n, 6))
        if self.formation == "consensus":
            if len(self.edges):
                d6 = np.zeros((*drel.shape[:2], 6))
                d6[..., :3] = drel
                qd = 4.0 * d6[1:] @ self.q.T  # (K, E, 6)
                # Per-vehicle view (N, K, 6): np.add.at sums the edges sharing a vehicle.
                per_vehicle = gx.swapaxes(0, 1)
                np.add.at(per_vehicle, self.edges[:, 1], -qd.swapaxes(0, 1))
                np.add.at(per_vehicle, self.edges[:, 0], qd.swapaxes(0, 1))
        else:
            gx[:-1] -= 2.0 * xd[1:-1] @ self.q.T
        gx[-1] -= 2.0 * xd[-1] @ self.w.T
        grad[lay.nu:] = gx.ravel()
        return grad

    def value(self, x: np.ndarray, u: np.ndarray, xd: np.ndarray, drel: np.ndarray) -> float:
        """V of Eq. 17 for a plan: states (K+1, N, 6), applied inputs (K, N, 3)."""
        if self.formation == "consensus":
            stage = self._relative(x, drel)
            term = float(stage[-1])
            stage = stage[:-1]
        else:
            e = x[:-1] - xd[:-1]
            stage = np.einsum("sni,ij,snj->s", e, self.q, e)
            term = 0.0
        e_k = x[-1] - xd[-1]
        term += float(np.einsum("ni,ij,nj->", e_k, self.w, e_k))
        return float(np.sum(stage) + np.einsum("sni,ij,snj->", u, self.r, u) + term)

    def _relative(self, x: np.ndarray, drel: np.ndarray) -> np.ndarray:
        if not len(self.edges):
            return np.zeros(x.shape[0])
        rho = x[:, self.edges[:, 1]] - x[:, self.edges[:, 0]]
        rho[..., :3] -= drel
        return np.asarray(2.0 * np.einsum("sei,ij,sej->s", rho, self.q, rho))
