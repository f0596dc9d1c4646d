"""The MPC solver, run off the event loop in one dedicated thread.

The FormationMPC object is created and used from that thread only (CasADi objects are not
shared between threads). Rebuilding for a new vehicle set or a new configuration happens in the
same job as the next solve, so a rebuild is subject to the same deadline as a solve; the rebuild
runs the solver's ``warm_up`` (sized for the worst case, so later ticks never rebuild), and
``prepare`` does the same ahead of time, off any deadline.

Solvers built for other configurations are kept (``KEEP_BUILT``, least recently used out), so
a mission whose phases fly different settings (the join's and the landing's speed limit) pays
each build once, ahead of flight when prepared for each.

Every solve gets a time budget below the tick's deadline (``SOLVE_SHARE`` of it, at most the
configuration's own ``solve_budget_s``), so the solvers stop in time and hand back their best
checked plan instead of a late one.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import inspect
import math
import os
import signal
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from service.mpc import (
    ConfigError,
    Cylinder,
    FormationMPC,
    FormationSpec,
    MPCConfig,
    MPCResult,
    Prism,
)

Obstacle = Cylinder | Prism

#: (config, vehicle set, offsets as bytes): a solver is built for one key.
SolveKey = tuple[MPCConfig, tuple[int, ...], bytes]


class Solver(Protocol):
    """What flies a closed loop, live (SolverWorker) or offline (service.simulation):
    FormationMPC, DistributedMPC, a test's scripted solver."""

    def solve(self, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray, ref_vel: np.ndarray,
              obstacles: Sequence[Obstacle] = (), warm: MPCResult | None = None) -> MPCResult: ...

    def reset(self) -> None: ...


SolverFactory = Callable[[MPCConfig, FormationSpec], Solver]


#: Solvers kept built, by configuration (take-off/cruise and join/landing speed limits, plus
#: an operator's change or two): each holds a built problem of a few MB.
KEEP_BUILT = 4

#: Share of the loop's deadline a solve may use (the rest covers the hand-over to the loop).
SOLVE_SHARE = 0.75


def solve_budget(config: MPCConfig, deadline_s: float) -> MPCConfig:
    """``config`` with a time budget inside ``deadline_s`` unless it sets its own."""
    if config.time_budget_s is not None or not math.isfinite(deadline_s) or deadline_s <= 0:
        return config
    return dataclasses.replace(config,
                               time_budget_s=min(config.solve_budget_s, SOLVE_SHARE * deadline_s))


def default_solver_factory(config: MPCConfig, formation: FormationSpec) -> Solver:
    return FormationMPC(config, formation)


def distributed_solver_factory(config: MPCConfig, formation: FormationSpec) -> Solver:
    """One QP per vehicle (service.mpc.distributed), in-process (local engine)."""
    from service.mpc.distributed import DistributedMPC

    return DistributedMPC(config, formation)


def solver_factory(controller: str, engine: str = "local", workers: int | None = None,
                   ray_address: str | None = None) -> SolverFactory:
    """The factory of the ``controller`` / ``engine`` config keys: centralized, or distributed
    on the local, process or ray engine (service/engines.py)."""
    if controller != "distributed":
        return default_solver_factory
    if engine == "local":
        return distributed_solver_factory
    from service.engines import engine_factory
    from service.mpc.distributed import DistributedMPC

    make = engine_factory(engine, workers, ray_address)

    def factory(config: MPCConfig, formation: FormationSpec) -> Solver:
        return DistributedMPC(config, formation, engine=make)

    return factory


@dataclass(frozen=True)
class SolveRequest:
    key: SolveKey                 # rebuild when it changes
    config: MPCConfig
    formation: FormationSpec
    x0: np.ndarray
    u_prev: np.ndarray
    ref_pos: np.ndarray
    ref_vel: np.ndarray
    obstacles: tuple[Obstacle, ...]
    warm: MPCResult | None
    # The formation's heading per step (K + 1, 3, 3), turn-limited (service.heading); None:
    # Eq. 3's from ref_vel.
    rotations: np.ndarray | None = None
    # Position uncertainty per vehicle (N,), m: the pair separations grow by it (solvers that
    # take it: FormationMPC); None: no growth.
    pair_grow: np.ndarray | None = None


def solve_options(solver: Solver, req: SolveRequest) -> dict[str, np.ndarray]:
    """The optional per-tick inputs of ``req`` that ``solver`` takes (a test's scripted solver
    or the distributed controller may take fewer)."""
    out: dict[str, np.ndarray] = {}
    for name in ("rotations", "pair_grow"):
        value = getattr(req, name)
        if value is not None and takes_option(solver, name):
            out[name] = value
    return out


def takes_option(solver: Solver, name: str) -> bool:
    """Does ``solver.solve`` name the keyword ``name``? (Not merely ``**kwargs``: a wrapper
    forwarding those to a solver without it would fail every solve.)"""
    try:
        params = inspect.signature(solver.solve).parameters
    except (TypeError, ValueError):
        return False
    return name in params


@dataclass(frozen=True)
class SolveOutcome:
    result: MPCResult | None      # None: the solve raised (error holds why)
    error: str | None
    rebuilt: bool
    elapsed_s: float = 0.0        # in the solver thread, build included


class SolverWorker:
    """Single-thread executor owning the solver instance."""

    def __init__(self, factory: SolverFactory = default_solver_factory) -> None:
        self._factory = factory
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mpc")
        self._solver: Solver | None = None
        self._key: SolveKey | None = None
        self._pending: Future[SolveOutcome] | None = None
        self.rebuilds = 0
        self._late: Future[SolveOutcome] | None = None
        self._frozen = False
        self._config: MPCConfig | None = None
        # Built solvers by configuration (the current one included), oldest first.
        self._built: dict[MPCConfig, tuple[Solver, SolveKey]] = {}
        self._last: tuple[SolveRequest, float] | None = None  # the last solve's, for switch()

    @property
    def busy(self) -> bool:
        """A previous (late) job is still running in the thread."""
        return self._pending is not None and not self._pending.done()

    @property
    def solver(self) -> Solver | None:
        """The solver the next solve runs on (None until the first build), e.g. to tell which
        controller is in use."""
        return self._solver

    def _ensure(self, req: SolveRequest, deadline_s: float) -> bool:
        """Build (and warm up) the solver for ``req`` unless it is built; True if it was."""
        if self._solver is not None and self._key == req.key:
            return False
        kept = self._built.get(req.config) or self._retunable(req)
        if kept is not None and self._take_up(kept, req, deadline_s):
            return False
        self._solver = self._factory(solve_budget(req.config, deadline_s), req.formation)
        self._key = req.key
        self._config = req.config
        self._keep()
        self.rebuilds += 1
        warm_up = getattr(self._solver, "warm_up", None)
        if warm_up is not None:
            warm_up(req.x0, req.u_prev, req.ref_pos, req.ref_vel, req.obstacles)
        if not self._frozen:
            # What is alive now (the service's modules, the built solver) stays alive: freezing it
            # keeps the collector's full passes from walking it during later solves.
            gc.freeze()
            self._frozen = True
        return True

    def _retunable(self, req: SolveRequest) -> tuple[Solver, SolveKey] | None:
        """A built solver that takes ``req``'s configuration at run time (``set_config``: the
        distributed MPC takes another speed limit on the same problems and worker processes),
        the most recently used first; None if there is none."""
        for solver, key in reversed(list(self._built.values())):
            if getattr(solver, "set_config", None) is not None:
                return solver, key
        return None

    def _take_up(self, kept: tuple[Solver, SolveKey], req: SolveRequest,
                 deadline_s: float = math.inf) -> bool:
        """Fly ``req`` with a solver built for its configuration: as it is for the same key,
        else with the new offsets when it can swap them (e.g. taking off -> flying), which
        costs no rebuild and so not this tick's deadline. False: it cannot."""
        solver, key = kept
        retune = getattr(solver, "set_config", None)
        if retune is not None:
            try:
                retune(solve_budget(req.config, deadline_s))
            except ConfigError:
                return False
        if key != req.key:
            swap = getattr(solver, "set_formation", None)
            if swap is None:
                return False
            try:
                swap(req.formation)
            except ConfigError:
                return False
        if solver is not self._solver or (retune is not None and req.config != self._config):
            # Its last plan and duals are from when it flew before, not the fleet's now; a
            # retuned one starts the new phase as a solver prepared for it would (its held
            # heading, e.g. the take-off climb's, must not turn the join's offsets).
            forget = getattr(solver, "forget_warm_start", None)
            if forget is not None:
                forget()
        self._solver = solver
        self._key = req.key
        self._config = req.config
        self._keep()
        return True

    def _keep(self) -> None:
        """Remember the current solver as the most recently used of its configuration."""
        assert self._solver is not None and self._config is not None
        replaced = self._built.pop(self._config, None)
        assert self._key is not None
        self._built[self._config] = (self._solver, self._key)
        if replaced is not None:
            self._release(replaced[0])
        while len(self._built) > KEEP_BUILT:
            old, _ = self._built.pop(next(iter(self._built)))
            self._release(old)

    def _release(self, solver: Solver) -> None:
        """Close a solver nothing refers to any more (a distributed engine's workers stop)."""
        if solver is not self._solver and all(s is not solver for s, _ in self._built.values()):
            _close_solver(solver)

    def _prepare(self, req: SolveRequest, deadline_s: float) -> str | None:
        try:
            self._ensure(req, deadline_s)
        except Exception as exc:  # reported; the next solve retries the build
            self._drop()
            return f"{type(exc).__name__}: {exc}"
        return None

    def _drop(self) -> None:
        """Forget the current solver (it raised): the next solve builds a fresh one."""
        dropped = self._solver
        if self._config is not None:
            self._built.pop(self._config, None)
        if dropped is not None:  # also where it served other configurations (set_config)
            self._built = {c: e for c, e in self._built.items() if e[0] is not dropped}
        self._solver = None
        self._key = None
        self._config = None
        if dropped is not None:
            self._release(dropped)

    async def prepare(self, req: SolveRequest, deadline_s: float) -> str | None:
        """Build and warm up the solver for ``req`` ahead of flight, off any deadline (e.g. while
        a mission prepares); None when ready, else why not."""
        loop = asyncio.get_running_loop()
        return await asyncio.wrap_future(self._executor.submit(self._prepare, req, deadline_s),
                                         loop=loop)

    def _run(self, req: SolveRequest, deadline_s: float = math.inf) -> SolveOutcome:
        rebuilt = False
        self._last = (req, deadline_s)
        t0 = time.perf_counter()
        try:
            rebuilt = self._ensure(req, deadline_s)
            assert self._solver is not None
            result = self._solver.solve(req.x0, req.u_prev, req.ref_pos, req.ref_vel,
                                        req.obstacles, None if rebuilt else req.warm,
                                        **solve_options(self._solver, req))
            if "interrupt" in str(result.status).lower():
                # OSQP installs its own SIGINT handler while it solves: an operator's Ctrl-C
                # that lands then only stops that solve. Hand it on to the process.
                os.kill(os.getpid(), signal.SIGINT)
            return SolveOutcome(result, None, rebuilt, time.perf_counter() - t0)
        except Exception as exc:  # a broken solve is data for the fallback logic, not a crash
            self._drop()
            return SolveOutcome(None, f"{type(exc).__name__}: {exc}", rebuilt,
                                time.perf_counter() - t0)

    async def solve(self, req: SolveRequest, deadline_s: float) -> SolveOutcome | None:
        """Outcome, or None when the deadline passed (the job keeps running; see ``busy``)."""
        loop = asyncio.get_running_loop()
        fut = self._executor.submit(self._run, req, deadline_s)
        self._pending = fut
        wrapped = asyncio.wrap_future(fut, loop=loop)
        try:
            # asyncio.timeout, not wait_for: Python 3.11's wait_for returns the result and
            # drops a cancel that lands as the solve does, and the loop's task then ticks on.
            async with asyncio.timeout(deadline_s):
                return await asyncio.shield(wrapped)
        except TimeoutError:
            # Kept: once it lands, the caller may still use it (shifted) as its previous plan.
            wrapped.add_done_callback(lambda f: f.exception() if not f.cancelled() else None)
            self._late = fut
            return None

    async def wait_pending(self, timeout_s: float) -> bool:
        """Wait (bounded) for a running late job; True when the thread is free again."""
        fut = self._pending
        if fut is None or fut.done():
            return True
        try:
            async with asyncio.timeout(timeout_s):
                await asyncio.shield(asyncio.wrap_future(fut))
        except TimeoutError:
            return False
        except Exception:  # its outcome is read through take_late()
            return True
        return True

    def take_late(self) -> SolveOutcome | None:
        """The outcome of the last solve that missed its deadline, once it has finished."""
        fut = self._late
        if fut is None or not fut.done():
            return None
        self._late = None
        if fut.cancelled() or fut.exception() is not None:
            return None
        return fut.result()

    async def switch(self, factory: SolverFactory) -> None:
        """Fly solvers of ``factory`` from the next solve on, without a build on the control
        path: when a solve has run, the new solver is built and warmed up for its request in a
        thread of its own (off the event loop and the solver thread, which keeps solving with the
        old one meanwhile), then swapped in by a short job of the solver thread, i.e. between
        two solves. Raises what the build raised (nothing is swapped then); the old solvers
        are closed (their engines' workers stopped)."""
        last = self._last
        built: Solver | None = None
        if last is not None:
            req, deadline_s = last
            built = await asyncio.to_thread(factory, solve_budget(req.config, deadline_s),
                                            req.formation)
            warm_up = getattr(built, "warm_up", None)
            if warm_up is not None:
                try:
                    await asyncio.to_thread(warm_up, req.x0, req.u_prev, req.ref_pos,
                                            req.ref_vel, req.obstacles)
                except BaseException:
                    _close_solver(built)
                    raise
        loop = asyncio.get_running_loop()
        old = await asyncio.wrap_future(
            self._executor.submit(self._swap, factory, built, last), loop=loop)

        def close_old() -> None:
            for s in old:
                _close_solver(s)

        await asyncio.to_thread(close_old)

    def _swap(self, factory: SolverFactory, built: Solver | None,
              last: tuple[SolveRequest, float] | None) -> list[Solver]:
        """In the solver thread: take up ``built`` (None: build at the next solve)."""
        old = [s for s, _ in self._built.values()]
        if self._solver is not None and self._solver not in old:
            old.append(self._solver)
        self._factory = factory
        self._built = {}
        self._solver, self._key, self._config = None, None, None
        if built is not None and last is not None:
            self._solver, self._key, self._config = built, last[0].key, last[0].config
            self._keep()
        return [s for s in old if s is not built]

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
        for solver, _ in self._built.values():
            _close_solver(solver)
        self._built = {}


def _close_solver(solver: Solver) -> None:
    """Release what a solver holds (a distributed engine's workers); never raises."""
    close = getattr(solver, "close", None)
    if close is not None:
        with contextlib.suppress(Exception):  # already broken: nothing more to release
            close()
