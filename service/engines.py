"""Engines of the distributed MPC that run outside the calling process (docs/distributed.md).

The pure core (``service.mpc.distributed``) only defines the engine interface and the in-process
``local`` engine; anything with processes lives here and is handed to
``DistributedMPC(engine=...)`` as a callable ``(agent factory, n) -> Engine``.

``process``: a fixed pool of worker processes (spawned, so that no thread or lock of the parent
is inherited), vehicle i owned by worker i mod W for the whole run. Each worker builds the
agents it owns once, from the picklable factory, and keeps them - built OSQP problems and warm
starts - between ticks. Per tick every worker gets one pickled batch of its vehicles'
``AgentTick`` s and answers with their ``AgentPlan`` s; the vehicles' problems are independent
within a tick, so the workers solve at the same time.

Spawned workers import the parent's ``__main__`` module: a script that builds a process engine
must keep its work under ``if __name__ == "__main__":`` (the ``formation-gcs`` entry point does).

``ray``: the same batches, to one Ray actor per worker (``pip install -e '.[cluster]'``). The
actors may run on any machine of a Ray cluster (``ray.init(address=...)``; without an address,
and with no Ray running in this process yet, a local Ray instance is started). Every batch is
pickled here, so that what crosses the wire per tick is known exactly (``bytes_sent``,
``bytes_received``, ``ticks``); Ray carries the bytes as they are.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import pickle
from collections.abc import Callable, Sequence
from functools import partial
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from service.mpc.distributed import AgentPlan, AgentTick, Engine
from service.mpc.distributed.agent import solve_batch
from service.mpc.distributed.engine import AgentFactory

__all__ = ["ENGINE_NAMES", "EngineError", "ProcessEngine", "RayEngine", "engine_factory",
           "ray_available"]

#: Engines ``engine_factory`` knows: the core's local one and the ones here.
ENGINE_NAMES: tuple[str, ...] = ("local", "process", "ray")
#: Seconds a worker gets to exit on close before it is terminated.
CLOSE_TIMEOUT_S = 5.0


class EngineError(RuntimeError):
    """A worker failed or died; names the worker and what happened."""


#: A batch on the wire (_pack / _unpack): its ticks column by column - the per-vehicle arrays
#: stacked (V, ...), the per-neighbour ones concatenated over the vehicles' neighbours, every
#: neighbour's shared predicted positions once - and the rest of each tick as a tuple; or, for
#: a batch whose arrays do not line up, the ticks as they are (``plain``).
Packed = dict[str, Any]
_PER_VEHICLE = ("x0", "u_prev", "xd", "guess_u", "guess_x")
_PER_NEIGHBOUR = ("neighbour_x", "neighbour_n", "neighbour_rows")
_REST = ("index", "separation", "neighbours", "obstacles", "inject_failure", "limits",
         "obstacle_keys")
_NEIGHBOURS = _REST.index("neighbours")


def _pack(batch: Sequence[AgentTick], every: dict[int, AgentTick]) -> Packed:
    """``batch`` for the wire. Pickling a few large arrays instead of one dataclass with a
    dozen small arrays per vehicle is what makes a batch cheap to send (swarm64, 32 vehicles:
    2.4 -> 0.6 ms to pack and pickle in the coordinator, which does it for every worker in
    turn). A neighbour's shared predicted positions are the same for every vehicle that names
    it (its own ``AgentTick.guess_x``), so they travel once per batch (``table``) when every
    tick's ``neighbour_x`` is made of them."""
    batch = list(batch)
    plain: Packed = {"plain": batch}
    if not batch:
        return plain
    out: Packed = {"rest": [tuple(getattr(t, f) for f in _REST) for t in batch]}
    for name in _PER_VEHICLE:
        arrays = [np.asarray(getattr(t, name)) for t in batch]
        if len({(a.shape, a.dtype) for a in arrays}) != 1 or arrays[0].dtype == object:
            return plain
        out[name] = np.stack(arrays)
    counts = [len(t.neighbours) for t in batch]
    out["counts"] = counts
    for name in _PER_NEIGHBOUR:
        values = [getattr(t, name) for t in batch]
        if all(v is None for v in values):
            out[name] = None
            continue
        if any(v is None for v in values):
            return plain
        arrays = [np.asarray(v) for v in values]
        filled = [a for a, c in zip(arrays, counts, strict=True) if c]
        if (any(a.shape[:1] != (c,) for a, c in zip(arrays, counts, strict=True))
                or len({(a.shape[1:], a.dtype) for a in filled}) > 1):
            return plain
        # A tick without neighbours keeps its own (empty) array, shape and all.
        out[name + "_empty"] = {r: a for r, (a, c) in enumerate(zip(arrays, counts,
                                                                    strict=True)) if not c}
        out[name] = np.concatenate(filled) if filled else None
    ids = np.array([j for t in batch for j in t.neighbours], dtype=np.intp)
    need = np.unique(ids)
    if need.size and all(int(j) in every for j in need) and out["neighbour_x"] is not None:
        table = np.stack([np.asarray(every[int(j)].guess_x)[:, :3] for j in need])
        nx = out["neighbour_x"]
        if nx.shape[1:] == table.shape[1:] and np.array_equal(
                nx, table[np.searchsorted(need, ids)]):
            out["neighbour_x"] = None
            out["table"] = (need, table)
    return out


def _unpack(packed: Packed) -> list[AgentTick]:
    """The ticks of a packed batch, as the coordinator made them."""
    if "plain" in packed:
        return list(packed["plain"])
    counts = packed["counts"]
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(int).tolist()
    per_neighbour: dict[str, Any] = {name: packed[name] for name in _PER_NEIGHBOUR}
    if "table" in packed:
        need, table = packed["table"]
        ids = np.array([j for rest in packed["rest"] for j in rest[_NEIGHBOURS]], dtype=np.intp)
        per_neighbour["neighbour_x"] = table[np.searchsorted(need, ids)]
    out = []
    for r, rest in enumerate(packed["rest"]):
        fields = dict(zip(_REST, rest, strict=True))
        for name in _PER_VEHICLE:
            fields[name] = packed[name][r]
        for name in _PER_NEIGHBOUR:
            column = per_neighbour[name]
            empty = packed.get(name + "_empty", {})
            if r in empty:
                fields[name] = empty[r]
            elif column is not None:
                fields[name] = column[starts[r]: starts[r + 1]]
            else:
                fields[name] = None
        out.append(AgentTick(**fields))
    return out


def _serve(conn: Connection, factory: AgentFactory, indices: Sequence[int]) -> None:
    """A worker's loop: build its agents, then answer solve / reset / forget_duals / close."""
    agents = {i: factory(i) for i in indices}
    conn.send(("ready", None))
    while True:
        try:
            cmd, payload = conn.recv()
        except EOFError:  # the parent went away
            return
        if cmd == "close":
            return
        try:
            if cmd == "solve":
                ticks = _unpack(payload)
                conn.send(("ok", solve_batch([agents[t.index] for t in ticks], ticks)))
            elif cmd in ("reset", "forget_duals"):
                for agent in agents.values():
                    getattr(agent, cmd)()
                conn.send(("ok", None))
            else:
                conn.send(("error", f"unknown command {cmd!r}"))
        except Exception as exc:  # reported to the parent; the worker lives on
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class ProcessEngine:
    """Vehicle problems spread over ``workers`` processes; see the module docstring."""

    name = "process"

    def __init__(self, factory: AgentFactory, n: int, workers: int = 2) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        workers = min(workers, n)
        ctx = mp.get_context("spawn")
        self._owner = [i % workers for i in range(n)]
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        try:
            for w in range(workers):
                parent, child = ctx.Pipe()
                owned = [i for i in range(n) if self._owner[i] == w]
                proc = ctx.Process(target=_serve, args=(child, factory, owned),
                                   name=f"mpc-worker-{w}", daemon=True)
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
            for w in range(workers):
                self._receive(w)
        except BaseException:
            self.close()
            raise
        self.ticks = 0
        self.bytes_sent = 0       # pickled batches to the workers, summed over ticks
        self.bytes_received = 0   # pickled plans back

    @property
    def workers(self) -> int:
        return len(self._procs)

    def _receive(self, w: int, count: bool = False) -> Any:
        try:
            data = self._conns[w].recv_bytes()
            if count:
                self.bytes_received += len(data)
            status, payload = pickle.loads(data)
        except EOFError:
            raise EngineError(f"process engine: worker {w} died "
                              f"(exit code {self._procs[w].exitcode})") from None
        if status == "error":
            raise EngineError(f"process engine: worker {w}: {payload}")
        return payload

    def solve(self, ticks: Sequence[AgentTick]) -> list[AgentPlan]:
        batches: list[list[AgentTick]] = [[] for _ in self._conns]
        for t in ticks:
            batches[self._owner[t.index]].append(t)
        busy = [w for w, batch in enumerate(batches) if batch]
        every = {t.index: t for t in ticks}
        for w in busy:  # all sent before any answer is awaited: the workers run together
            # Pickled here (what Connection.send would do) so that the bytes are counted.
            data = pickle.dumps(("solve", _pack(batches[w], every)),
                                protocol=pickle.HIGHEST_PROTOCOL)
            self.bytes_sent += len(data)
            self._conns[w].send_bytes(data)
        plans: dict[int, AgentPlan] = {}
        for w in busy:
            plans.update({p.index: p for p in self._receive(w, count=True)})
        self.ticks += 1
        return [plans[t.index] for t in ticks]

    def _broadcast(self, cmd: str) -> None:
        for conn in self._conns:
            conn.send((cmd, None))
        for w in range(len(self._conns)):
            self._receive(w)

    def reset(self) -> None:
        self._broadcast("reset")

    def forget_duals(self) -> None:
        self._broadcast("forget_duals")

    def close(self) -> None:
        """Stop the workers (idempotent): ask, wait, then terminate what is left."""
        for conn in self._conns:
            with contextlib.suppress(BrokenPipeError, OSError):  # already gone: fine
                conn.send(("close", None))
        for proc in self._procs:
            proc.join(CLOSE_TIMEOUT_S)
            if proc.is_alive():
                proc.terminate()
                proc.join(CLOSE_TIMEOUT_S)
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []


def ray_available() -> bool:
    """Whether the optional ``ray`` package (the ``cluster`` extra) can be imported."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


class _RayWorker:
    """What one Ray actor holds: the built agents of its vehicles, between ticks."""

    def __init__(self, factory: AgentFactory, indices: Sequence[int]) -> None:
        self._agents = {i: factory(i) for i in indices}

    def ready(self) -> int:
        return len(self._agents)

    def solve(self, batch: bytes) -> bytes:
        ticks = _unpack(pickle.loads(batch))
        return pickle.dumps(solve_batch([self._agents[t.index] for t in ticks], ticks),
                            protocol=pickle.HIGHEST_PROTOCOL)

    def call(self, cmd: str) -> None:
        for agent in self._agents.values():
            getattr(agent, cmd)()


class RayEngine:
    """Vehicle problems spread over ``workers`` Ray actors; see the module docstring.

    ``address``: the Ray cluster to join (``ray.init(address=...)``, e.g. ``"auto"`` or
    ``"ray://head:10001"``); None starts a local Ray instance unless this process already has
    one (then that one is used as it is, e.g. a test's ``ray.init(num_cpus=2)``). Every actor
    asks for ``num_cpus`` CPUs, so that a cluster spreads them over its machines.
    """

    name = "ray"

    def __init__(self, factory: AgentFactory, n: int, workers: int = 2,
                 address: str | None = None, num_cpus: float = 1.0) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        try:
            import ray
        except ImportError:
            raise EngineError("ray engine: the ray package is not installed "
                              "(pip install -e '.[cluster]')") from None
        self._ray = ray
        if not ray.is_initialized():
            try:
                ray.init(address=address, include_dashboard=False, log_to_driver=False,
                         configure_logging=False)
            except Exception as exc:  # a wrong address, a cluster that is down
                raise EngineError(f"ray engine: ray.init(address={address!r}) failed: "
                                  f"{type(exc).__name__}: {exc}") from None
        workers = min(workers, n)
        cpus = float(ray.cluster_resources().get("CPU", 0.0))
        if cpus < workers * num_cpus:
            raise EngineError(f"ray engine: {workers} workers x {num_cpus:g} CPU need "
                              f"{workers * num_cpus:g} CPUs, the Ray cluster has {cpus:g}")
        self._owner = [i % workers for i in range(n)]
        actor = ray.remote(num_cpus=num_cpus)(_RayWorker)
        self._actors: list[Any] = []
        try:
            for w in range(workers):
                owned = [i for i in range(n) if self._owner[i] == w]
                self._actors.append(actor.remote(factory, owned))
            self._get([a.ready.remote() for a in self._actors])
        except BaseException:
            self.close()
            raise
        self.ticks = 0
        self.bytes_sent = 0       # pickled batches to the actors, summed over ticks
        self.bytes_received = 0   # pickled plans back

    @property
    def workers(self) -> int:
        return len(self._actors)

    @property
    def actors(self) -> tuple[Any, ...]:
        """The workers' Ray actor handles (a copy: empty once closed), e.g. to check that
        :meth:`close` stopped them."""
        return tuple(self._actors)

    def _get(self, refs: list[Any]) -> list[Any]:
        try:
            return list(self._ray.get(refs))
        except Exception as exc:  # RayActorError, RayTaskError: name what failed
            raise EngineError(f"ray engine: {type(exc).__name__}: {exc}") from None

    def solve(self, ticks: Sequence[AgentTick]) -> list[AgentPlan]:
        batches: list[list[AgentTick]] = [[] for _ in self._actors]
        for t in ticks:
            batches[self._owner[t.index]].append(t)
        refs = []
        every = {t.index: t for t in ticks}
        for w, batch in enumerate(batches):  # all submitted before any answer is awaited
            if batch:
                data = pickle.dumps(_pack(batch, every), protocol=pickle.HIGHEST_PROTOCOL)
                self.bytes_sent += len(data)
                refs.append(self._actors[w].solve.remote(data))
        plans: dict[int, AgentPlan] = {}
        for data in self._get(refs):
            self.bytes_received += len(data)
            plans.update({p.index: p for p in pickle.loads(data)})
        self.ticks += 1
        return [plans[t.index] for t in ticks]

    def reset(self) -> None:
        self._get([a.call.remote("reset") for a in self._actors])

    def forget_duals(self) -> None:
        self._get([a.call.remote("forget_duals") for a in self._actors])

    def close(self) -> None:
        """Stop the actors (idempotent); a Ray instance this engine started stays up for the
        next engine of the process and ends with it."""
        for a in self._actors:
            with contextlib.suppress(Exception):  # already gone: fine
                self._ray.kill(a)
        self._actors = []


def engine_factory(name: str, workers: int | None = None, ray_address: str | None = None
                   ) -> str | Callable[[AgentFactory, int], Engine]:
    """What ``DistributedMPC(engine=...)`` takes for the engine ``name``."""
    if name == "local":
        return "local"
    if name == "process":
        return partial(ProcessEngine, workers=workers or 2)
    if name == "ray":
        return partial(RayEngine, workers=workers or 2, address=ray_address)
    raise ValueError(f"unknown engine {name!r} (known: {', '.join(ENGINE_NAMES)})")
