"""Formation description and desired states (Section II-B, Eq. 2-3).

Offsets are given in the formation's body frame (x forward along the reference velocity, y right,
z down); Eq. 3 rotates them into the fleet NED frame with the reference's heading psi and
flight-path angle gamma.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError, FormationError

#: Below this reference speed (m/s) the heading is undefined and the last one is held.
REST_SPEED = 1e-6
#: Tolerance of the D_ij == -D_ji check (m).
RELATIVE_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class FormationSpec:
    """Offsets of each drone from the virtual reference point and the consensus graph.

    ``edges`` is the undirected consensus graph (None = ring 0-1-...-(N-1)-0); ``relative`` an
    optional explicit D (N, N, 3) with D[i, j] = x_j^d - x_i^d in the body frame, checked for
    D_ij == -D_ji on every edge. Without it D follows from the offsets.
    """

    offsets: np.ndarray
    edges: tuple[tuple[int, int], ...] | None = None
    relative: np.ndarray | None = None

    def __post_init__(self) -> None:
        offsets = np.array(self.offsets, dtype=float)
        if offsets.ndim != 2 or offsets.shape[1] != 3 or offsets.shape[0] < 1:
            raise FormationError(f"FormationSpec.offsets must be (N, 3), got shape {offsets.shape}")
        if not np.all(np.isfinite(offsets)):
            raise FormationError("FormationSpec.offsets must be finite")
        offsets.setflags(write=False)
        object.__setattr__(self, "offsets", offsets)
        n = offsets.shape[0]
        edges = default_edges(n) if self.edges is None else _normalise_edges(n, self.edges)
        object.__setattr__(self, "edges", edges)
        if self.relative is not None:
            rel = np.array(self.relative, dtype=float)
            if rel.shape != (n, n, 3):
                raise FormationError(
                    f"FormationSpec.relative must be (N, N, 3) = ({n}, {n}, 3), got {rel.shape}"
                )
            for i, j in edges:
                if not np.all(np.isfinite(rel[i, j])) or not np.all(np.isfinite(rel[j, i])):
                    raise FormationError(f"FormationSpec.relative D[{i},{j}] must be finite")
                if np.max(np.abs(rel[i, j] + rel[j, i])) > RELATIVE_TOL:
                    raise FormationError(
                        f"inconsistent relative offsets for pair ({i}, {j}): D[{i},{j}] = "
                        f"{rel[i, j].tolist()} but D[{j},{i}] = {rel[j, i].tolist()} "
                        f"(need D_ij == -D_ji)"
                    )
            rel.setflags(write=False)
            object.__setattr__(self, "relative", rel)

    @property
    def n(self) -> int:
        return int(self.offsets.shape[0])

    def edge_relative(self) -> np.ndarray:
        """D_ij (body frame) for every edge (i, j), (E, 3)."""
        assert self.edges is not None
        if not self.edges:
            return np.zeros((0, 3))
        i, j = np.array(self.edges).T
        if self.relative is not None:
            return np.array(self.relative[i, j])
        return np.asarray(self.offsets[j] - self.offsets[i])


def same_fleet(built: FormationSpec, formation: object) -> FormationSpec:
    """``formation`` if a controller built for ``built`` can fly it without a rebuild (the
    offsets only enter the per-tick targets; the drone count and the consensus graph's degrees
    are in the built problem), else ConfigError naming what differs."""
    if not isinstance(formation, FormationSpec):
        raise ConfigError(f"formation must be a FormationSpec, got {type(formation).__name__}")
    if formation.n != built.n or formation.edges != built.edges:
        raise ConfigError(
            f"set_formation needs the same drone count and consensus graph (N = "
            f"{built.n}, edges {built.edges}); got N = {formation.n}, "
            f"edges {formation.edges}: build a new controller instead"
        )
    return formation


def default_edges(n: int) -> tuple[tuple[int, int], ...]:
    """The ring graph 0-1-...-(n-1)-0 (a single edge for n = 2, none for n = 1)."""
    if n < 2:
        return ()
    if n == 2:
        return ((0, 1),)
    return tuple((i, (i + 1) % n) if i < (i + 1) % n else ((i + 1) % n, i) for i in range(n))


def _normalise_edges(n: int, edges: Iterable[tuple[int, int]]) -> tuple[tuple[int, int], ...]:
    seen: set[tuple[int, int]] = set()
    out: list[tuple[int, int]] = []
    for edge in edges:
        try:
            i, j = (int(v) for v in edge)
        except (TypeError, ValueError) as exc:
            raise FormationError(
                f"FormationSpec.edges entry {edge!r} is not a pair of ints"
            ) from exc
        if not (0 <= i < n and 0 <= j < n):
            raise FormationError(f"FormationSpec.edges entry ({i}, {j}) is out of range 0..{n - 1}")
        if i == j:
            raise FormationError(f"FormationSpec.edges entry ({i}, {j}) is a self-loop")
        key = (min(i, j), max(i, j))
        if key not in seen:
            seen.add(key)
            out.append(key)
    return tuple(out)


def laplacian(n: int, edges: Iterable[tuple[int, int]] | None) -> np.ndarray:
    """Graph Laplacian of Eq. 2: L_ii = deg(i), L_ij = -1 for neighbours (undirected)."""
    if n < 1:
        raise FormationError(f"laplacian needs n >= 1, got {n}")
    edge_list = default_edges(n) if edges is None else _normalise_edges(n, edges)
    lap = np.zeros((n, n))
    for i, j in edge_list:
        lap[i, j] = lap[j, i] = -1.0
        lap[i, i] += 1.0
        lap[j, j] += 1.0
    return lap


def heading_angles(v_ref: np.ndarray) -> tuple[float, float]:
    """(psi, gamma) of a NED velocity: psi = atan2(v_y, v_x), gamma = atan2(-v_z, |v_xy|).

    NED has z down, so a climb (v_z < 0) gives gamma > 0.
    """
    v = np.asarray(v_ref, dtype=float).reshape(3)
    return math.atan2(v[1], v[0]), math.atan2(-v[2], math.hypot(v[0], v[1]))


def rotation_from_velocity(v_ref: np.ndarray) -> np.ndarray:
    """Body-to-NED rotation of Eq. 3, mapping the formation's forward axis onto ``v_ref``.

    Eq. 3 writes R_y(-gamma) R_z(-psi) with frame (passive) rotation matrices; as an active
    rotation of the offsets this is a yaw by psi about the NED z axis and a pitch by gamma about
    the formation's own y axis, i.e. ``Rz(psi) @ Ry(gamma)`` with active matrices. (Multiplying the
    two literally in the written order would pitch about the NED y axis, which leaves the forward
    axis horizontal for a climb heading east.) Pitch sign: NED z is down, so a climb (gamma > 0)
    takes the forward axis to negative z. Zero velocity gives the identity.
    """
    v = np.asarray(v_ref, dtype=float).reshape(3)
    if not np.all(np.isfinite(v)):
        raise FormationError(f"reference velocity must be finite, got {v.tolist()}")
    if np.linalg.norm(v) < REST_SPEED:
        return np.eye(3)
    psi, gamma = heading_angles(v)
    if math.hypot(v[0], v[1]) < REST_SPEED:
        psi = 0.0
    return _rotation(psi, gamma)


def _rotation(psi: float, gamma: float) -> np.ndarray:
    """Active yaw by psi about NED z, then pitch by gamma about the body y axis."""
    cp, sp = math.cos(psi), math.sin(psi)
    cg, sg = math.cos(gamma), math.sin(gamma)
    yaw = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
    pitch = np.array([[cg, 0.0, sg], [0.0, 1.0, 0.0], [-sg, 0.0, cg]])
    return np.asarray(yaw @ pitch)


def rotations_of(psi: np.ndarray, gamma: np.ndarray) -> np.ndarray:
    """Eq. 3 rotations (T, 3, 3) for yaw ``psi`` (T,) and flight-path angle ``gamma`` (T,): yaw
    about NED z, then pitch about the formation's own y axis."""
    cp, sp, cg, sg = np.cos(psi), np.sin(psi), np.cos(gamma), np.sin(gamma)
    zero = np.zeros_like(psi)
    return np.stack([
        np.stack([cp * cg, -sp, cp * sg], axis=-1),
        np.stack([sp * cg, cp, sp * sg], axis=-1),
        np.stack([-sg, zero, cg], axis=-1),
    ], axis=1)


def rotations_along(ref_vel: np.ndarray, hold: np.ndarray | None = None) -> np.ndarray:
    """Eq. 3 rotation at every step, (T, 3, 3), holding the last one while the reference rests.

    ``hold`` is the rotation to use for steps at rest before the first moving step (e.g. the last
    heading of the previous window); without it they take the first moving step's rotation, or the
    identity when the whole window is at rest. A vertical reference velocity keeps the previous
    heading psi (the yaw is then undefined).
    """
    vel = np.asarray(ref_vel, dtype=float)
    horiz = np.hypot(vel[:, 0], vel[:, 1])
    if vel.shape[0] and np.all(horiz >= REST_SPEED):
        # Common case, vectorised: always moving with a defined heading.
        return rotations_of(np.arctan2(vel[:, 1], vel[:, 0]), np.arctan2(-vel[:, 2], horiz))
    rots = np.empty((vel.shape[0], 3, 3))
    last = None if hold is None else np.asarray(hold, dtype=float)
    last_psi = None
    pending: list[int] = []
    for t, v in enumerate(vel):
        speed = float(np.linalg.norm(v))
        if speed < REST_SPEED:
            if last is None:
                pending.append(t)
            else:
                rots[t] = last
            continue
        if math.hypot(v[0], v[1]) < REST_SPEED:
            # Pure climb or descent: the yaw is undefined, keep the one we had.
            if last_psi is None:
                last_psi = _yaw_of(last) if last is not None else 0.0
            rot = _rotation(last_psi, math.copysign(math.pi / 2, -v[2]))
        else:
            rot = rotation_from_velocity(v)
            last_psi = math.atan2(v[1], v[0])
        rots[t] = rot
        for p in pending:
            rots[p] = rot
        pending.clear()
        last = rot
    for p in pending:
        rots[p] = np.eye(3)
    return rots


def _yaw_of(rot: np.ndarray) -> float:
    forward = rot[:, 0]
    if math.hypot(forward[0], forward[1]) > 1e-9:
        return math.atan2(forward[1], forward[0])
    right = rot[:, 1]
    return math.atan2(right[1], right[0]) - math.pi / 2


def desired_states(
    spec: FormationSpec,
    ref_pos: np.ndarray,
    ref_vel: np.ndarray,
    hold: np.ndarray | None = None,
    rotations: np.ndarray | None = None,
) -> np.ndarray:
    """Desired state of every drone at every step, (T, N, 6), Eq. 3 (``rotations``: the
    (T, 3, 3) result of :func:`rotations_along` when the caller has it already).

    Position: reference position + R(v_ref) @ offset_i; velocity: the reference velocity.
    """
    pos = np.asarray(ref_pos, dtype=float)
    vel = np.asarray(ref_vel, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 3 or vel.shape != pos.shape:
        raise FormationError(
            f"ref_pos and ref_vel must both be (T, 3), got {pos.shape} and {vel.shape}"
        )
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
        raise FormationError("ref_pos and ref_vel must be finite")
    rots = rotations_along(vel, hold) if rotations is None else rotations
    out = np.empty((pos.shape[0], spec.n, 6))
    out[:, :, :3] = pos[:, None, :] + np.einsum("tab,nb->tna", rots, spec.offsets)
    out[:, :, 3:] = vel[:, None, :]
    return out


def relative_targets(spec: FormationSpec, ref_vel: np.ndarray,
                     hold: np.ndarray | None = None,
                     rotations: np.ndarray | None = None) -> np.ndarray:
    """D_ij(s) of Eq. 7 in NED per step and edge, (T, E, 3): the body-frame D rotated by Eq. 3."""
    rots = rotations_along(np.asarray(ref_vel, dtype=float), hold) if rotations is None \
        else rotations
    return np.asarray(np.einsum("tab,eb->tea", rots, spec.edge_relative()))
