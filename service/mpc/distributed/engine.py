"""Where the vehicles' problems live and run: engines behind one small interface.

An engine holds the built :class:`~.agent.Agent` of every vehicle it owns and solves a tick's
:class:`~.agent.AgentTick` batch into :class:`~.agent.AgentPlan` s. Only plain arrays cross
that interface, so that an engine may keep its agents elsewhere: a ``process`` engine (a pool of
worker processes, each holding a fixed set of vehicles, fed one pickled batch per tick) or a
``ray`` engine (one actor per worker) implement the same three methods. ``local`` (in-process,
as one batch, :func:`~.agent.solve_batch`) is the reference every other engine must
reproduce. ``close`` releases what an engine holds (workers); the controller's owner calls it
through ``DistributedMPC.close``.

Engines that need processes, sockets or a cluster do not belong in the pure core: they live
outside ``service/mpc`` and are handed to ``DistributedMPC(engine=...)`` as a callable
``(factory, n) -> Engine``. The factory is a picklable :class:`~.controller.AgentBuilder`, so a
worker builds the agents it owns itself.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

from ..errors import ConfigError
from .agent import Agent, AgentPlan, AgentTick, solve_batch

__all__ = ["ENGINES", "AgentFactory", "Engine", "LocalEngine", "make_engine"]

#: Builds vehicle i's agent; called once per vehicle, inside whatever process will own it.
AgentFactory = Callable[[int], Agent]


class Engine(Protocol):
    """Solves batches of vehicle problems; plans come back in the order of the ticks."""

    def solve(self, ticks: Sequence[AgentTick]) -> list[AgentPlan]: ...

    def reset(self) -> None: ...

    def forget_duals(self) -> None: ...

    def close(self) -> None: ...


class LocalEngine:
    """Every agent in this process; a tick's vehicles solved as one batch (solve_batch), their
    ADMM solves on two threads where the machine has more than one core (OSQP releases the GIL
    while it solves; forest: that phase 3.1-3.4 -> 2.0-2.1 ms a tick)."""

    name = "local"

    def __init__(self, factory: AgentFactory, n: int) -> None:
        self.agents = [factory(i) for i in range(n)]
        # OSQP's solves release the GIL: a second thread runs half the vehicles' ADMM phases.
        self._pool: ThreadPoolExecutor | None = (
            ThreadPoolExecutor(1, thread_name_prefix="mpc-admm")
            if n > 1 and (os.cpu_count() or 1) > 1 else None)

    def solve(self, ticks: Sequence[AgentTick]) -> list[AgentPlan]:
        return solve_batch([self.agents[t.index] for t in ticks], ticks, self._pool)

    def reset(self) -> None:
        for agent in self.agents:
            agent.reset()

    def forget_duals(self) -> None:
        for agent in self.agents:
            agent.forget_duals()

    def close(self) -> None:
        """Stop the ADMM thread (idempotent; engines with workers stop them here)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


ENGINES: dict[str, Callable[[AgentFactory, int], Engine]] = {"local": LocalEngine}


def make_engine(name: str, factory: AgentFactory, n: int) -> Engine:
    """The engine registered under ``name`` holding ``n`` agents built by ``factory``."""
    try:
        cls = ENGINES[name]
    except KeyError:
        raise ConfigError(
            f"unknown distributed engine {name!r}; known engines: {', '.join(ENGINES)}"
        ) from None
    return cls(factory, n)
