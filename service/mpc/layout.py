"""Decision-variable layout and the linear part of Eq. 5 shared by the QP and the NLPs.

Variables z = [u_0 .. u_{C-1} (each N x 3), x_1 .. x_K (each N x 6)]: only the C input blocks of
the control horizon exist, step s applies block min(s, C - 1) (the hold is structural). States are
kept as variables (sparse "multiple shooting" form): every avoidance row then touches only the
3 or 6 position entries it needs, which keeps the KKT systems sparse when many pairs are active.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .config import Limits

SPEED_BACKOFF = 1e-3


class Layout:
    """Index bookkeeping plus dynamics / jerk matrices for N vehicles, horizons K and C."""

    def __init__(self, n: int, horizon: int, control_horizon: int, a: np.ndarray, b: np.ndarray,
                 dt: float) -> None:
        self.n, self.k, self.c, self.dt = n, horizon, control_horizon, dt
        self.a, self.b = a, b
        self.nu = control_horizon * n * 3
        self.nx = horizon * n * 6
        self.nz = self.nu + self.nx
        self.hold = np.minimum(np.arange(horizon), control_horizon - 1)
        self.u_idx = np.arange(self.nu).reshape(control_horizon, n, 3)
        # x_idx[s] for s = 1..K; x_idx[0] is unused (x0 is data, not a variable).
        self.x_idx = np.full((horizon + 1, n, 6), -1)
        self.x_idx[1:] = self.nu + np.arange(self.nx).reshape(horizon, n, 6)
        self.dynamics = self._dynamics()
        self.jerk = self._jerk()

    def pos_idx(self) -> np.ndarray:
        """(K + 1, N, 3) variable indices of the positions (row 0 = -1, not a variable)."""
        return self.x_idx[:, :, :3]

    def _dynamics(self) -> sp.csc_matrix:
        """Rows x_{s+1} - A x_s - B u_{hold(s)} (= A x0 for s = 0, else 0), (K N 6) x nz."""
        rows, cols, vals = [], [], []
        a_nz = np.argwhere(self.a != 0.0)
        b_nz = np.argwhere(self.b != 0.0)
        for s in range(self.k):
            for i in range(self.n):
                r0 = (s * self.n + i) * 6
                for m in range(6):
                    rows.append(r0 + m)
                    cols.append(self.x_idx[s + 1, i, m])
                    vals.append(1.0)
                if s > 0:
                    for m, q in a_nz:
                        rows.append(r0 + m)
                        cols.append(self.x_idx[s, i, q])
                        vals.append(-self.a[m, q])
                for m, q in b_nz:
                    rows.append(r0 + m)
                    cols.append(self.u_idx[self.hold[s], i, q])
                    vals.append(-self.b[m, q])
        return sp.csc_matrix((vals, (rows, cols)), shape=(self.k * self.n * 6, self.nz))

    def dynamics_rhs(self, x0: np.ndarray) -> np.ndarray:
        rhs = np.zeros(self.k * self.n * 6)
        rhs[: self.n * 6] = (x0 @ self.a.T).ravel()
        return rhs

    def _jerk(self) -> sp.csc_matrix:
        """Rows u_0 (against u_prev) and u_c - u_{c-1}, c = 1..C-1; C N 3 rows (Eq. 5)."""
        rows, cols, vals = [], [], []
        for c in range(self.c):
            for i in range(self.n):
                for ax in range(3):
                    r = (c * self.n + i) * 3 + ax
                    rows.append(r)
                    cols.append(self.u_idx[c, i, ax])
                    vals.append(1.0)
                    if c > 0:
                        rows.append(r)
                        cols.append(self.u_idx[c - 1, i, ax])
                        vals.append(-1.0)
        return sp.csc_matrix((vals, (rows, cols)), shape=(self.nu, self.nz))

    def jerk_bounds(self, u_prev: np.ndarray, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
        step = limits.jerk_max * self.dt
        lo = np.full((self.c, self.n, 3), -step)
        hi = np.full((self.c, self.n, 3), step)
        lo[0] = u_prev - step
        hi[0] = u_prev + step
        return lo.ravel(), hi.ravel()

    def variable_bounds(self, limits: Limits,
                        origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Input box, position box and per-axis speed box of Eq. 5 as bounds on z; the
        position box in a frame centred at ``origin`` (3,) of the limits' own."""
        lo = np.empty(self.nz)
        hi = np.empty(self.nz)
        lo[: self.nu] = -limits.a_max
        hi[: self.nu] = limits.a_max
        xl = np.empty((self.k, self.n, 6))
        xh = np.empty((self.k, self.n, 6))
        shift = np.zeros(3) if origin is None else np.asarray(origin, dtype=float)
        xl[:, :, :3] = np.array(limits.p_min) - shift
        xh[:, :, :3] = np.array(limits.p_max) - shift
        # Back off 0.1 %: first-order solvers meet the box only to their tolerance.
        xl[:, :, 3:] = -limits.v_max * (1.0 - SPEED_BACKOFF)
        xh[:, :, 3:] = limits.v_max * (1.0 - SPEED_BACKOFF)
        lo[self.nu:] = xl.ravel()
        hi[self.nu:] = xh.ravel()
        return lo, hi

    def pack(self, u_blocks: np.ndarray, x: np.ndarray) -> np.ndarray:
        """z from (C, N, 3) input blocks and (K + 1, N, 6) states (x[0] dropped)."""
        return np.concatenate([np.asarray(u_blocks).ravel(), np.asarray(x)[1:].ravel()])
