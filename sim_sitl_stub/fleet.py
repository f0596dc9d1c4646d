"""StubFleet: N stub vehicles driven by one scheduler loop over real UDP sockets.

One asyncio task advances the shared simulated clock, steps every vehicle's physics and sends
whatever telemetry is due; per-vehicle work is plain function calls (no task per vehicle or per
message), which keeps 64 vehicles in one process cheap.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Callable, Sequence
from types import TracebackType

from .clock import SimClock
from .config import AUTOPILOTS, StubConfig
from .errors import StubConfigError
from .geo import ned_to_geodetic
from .vehicle import StubVehicle

TICK_WALL_S = 0.01
MAX_VEHICLES = 254


class StubFleet:
    """Vehicle i (system id i + 1, component 1) sends from its own UDP socket to
    ``host:(base_port + i)``, or every vehicle to ``host:gcs_port`` when that is given, and answers
    the source address of the last datagram it received.

    ``autopilots`` gives one personality per vehicle ("px4" / "ardupilot"); default: all
    ``config.autopilot``. Vehicle i's home is ``i * config.spacing_m`` east of ``config.home``.
    """

    def __init__(
        self,
        count: int,
        config: StubConfig = StubConfig(),  # noqa: B008 - frozen, shared safely
        *,
        base_port: int | None = 14540,
        gcs_port: int | None = None,
        autopilots: Sequence[str] | None = None,
        host: str = "127.0.0.1",
        first_index: int = 0,
    ) -> None:
        # first_index: this fleet is vehicles first_index.. of a larger one split over several
        # processes (system id first_index + 1, home first_index spacings east).
        if not isinstance(first_index, int) or not 0 <= first_index <= MAX_VEHICLES - count:
            raise StubConfigError(f"first_index={first_index!r}: no room for {count} system ids")
        if not isinstance(count, int) or not 1 <= count <= MAX_VEHICLES:
            raise StubConfigError(f"count={count!r}: expected an int in 1..{MAX_VEHICLES}")
        if gcs_port is None and base_port is None:
            raise StubConfigError("StubFleet needs base_port or gcs_port (both are None)")
        for name, port, span in (("base_port", base_port, count), ("gcs_port", gcs_port, 1)):
            if port is not None and not 1 <= port <= 65536 - span:
                raise StubConfigError(f"{name}={port}: no room for {count} UDP ports")
        names = list(autopilots) if autopilots is not None else [config.autopilot] * count
        if len(names) != count:
            raise StubConfigError(f"autopilots has {len(names)} entries for count={count}")
        for name in names:
            if name not in AUTOPILOTS:
                raise StubConfigError(f"autopilots: {name!r} is not one of {AUTOPILOTS}")
        self.config = config
        self.host = host
        self.base_port = base_port
        self.gcs_port = gcs_port
        self.clock = SimClock(config.time_scale)
        self.vehicles: list[StubVehicle] = []
        for i, name in enumerate(names):
            port = gcs_port if gcs_port is not None else (base_port or 0) + i
            index = first_index + i
            home = ned_to_geodetic(config.home, 0.0, index * config.spacing_m, 0.0)
            self.vehicles.append(StubVehicle(index, config, name, home, (host, port), self.clock))
        self._task: asyncio.Task[None] | None = None

    @property
    def time(self) -> float:
        """Simulated seconds since the fleet was created."""
        return self.clock.now

    async def start(self) -> None:
        if self._task is not None:
            return
        loopback = self.host.startswith("127.") or self.host == "localhost"
        bind_host = "127.0.0.1" if loopback else "0.0.0.0"
        try:
            for v in self.vehicles:
                await v.open(bind_host)
        except OSError:
            for v in self.vehicles:
                v.close()
            raise
        loop = asyncio.get_running_loop()
        self.clock.tick(loop.time())
        self._task = asyncio.create_task(self._run(), name="sim_sitl_stub.fleet")

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        vehicles = self.vehicles
        while True:
            now = self.clock.tick(loop.time())
            for v in vehicles:
                if v.running:
                    v.advance(now)
                    v.emit(now)
            await asyncio.sleep(TICK_WALL_S)

    async def stop_vehicle(self, index: int) -> None:
        """The vehicle goes silent and its socket closes (link loss / crash)."""
        if not 0 <= index < len(self.vehicles):
            raise IndexError(f"vehicle index {index} out of range 0..{len(self.vehicles) - 1}")
        self.vehicles[index].close()

    def set_link(self, index: int, up: bool) -> None:
        """Cut (``up=False``) or restore vehicle ``index``'s link; the vehicle keeps flying (and
        its autopilot's link-loss rules apply) while no datagram gets through either way."""
        if not 0 <= index < len(self.vehicles):
            raise IndexError(f"vehicle index {index} out of range 0..{len(self.vehicles) - 1}")
        self.vehicles[index].link_down = not up

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for v in self.vehicles:
            v.close()

    async def sleep(self, sim_seconds: float) -> None:
        """Wait until the fleet's simulated clock has advanced by ``sim_seconds``."""
        target = self.clock.now + sim_seconds
        while self.clock.now < target:
            self._check_running("sleep")
            await asyncio.sleep(TICK_WALL_S)

    def _check_running(self, caller: str) -> None:
        if self._task is None:
            raise RuntimeError(f"StubFleet.{caller}: the fleet is not running (start() it)")
        if self._task.done():
            self._task.result()  # re-raises what killed the scheduler loop
            raise RuntimeError(f"StubFleet.{caller}: the scheduler loop has ended")

    async def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> float:
        """Poll ``predicate`` every scheduler tick until it holds; returns the simulated time then.

        ``timeout_s`` is simulated seconds; raises TimeoutError naming it when it passes first.
        """
        deadline = self.clock.now + timeout_s
        while True:
            if predicate():
                return self.clock.now
            if self.clock.now > deadline:
                raise TimeoutError(f"condition not met within {timeout_s} simulated seconds")
            self._check_running("wait_until")
            await asyncio.sleep(TICK_WALL_S / 5)

    async def __aenter__(self) -> StubFleet:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.stop()


#: Where ``free_udp_base_port`` gets its ports when set (``use_port_source``): the test suite's
#: allocator, which keeps parallel test workers out of each other's ports.
_port_source: Callable[[int, str], int] | None = None


def use_port_source(source: Callable[[int, str], int] | None) -> None:
    """``free_udp_base_port(count, host)`` returns ``source(count, host)`` from now on (None: its
    own probe of the ephemeral range again)."""
    global _port_source
    _port_source = source


def free_udp_base_port(count: int, host: str = "127.0.0.1", attempts: int = 200) -> int:
    """A base port with ``count`` consecutive UDP ports free on ``host`` (checked by binding).

    Free at the time of the check only: another process may take one before it is used.
    """
    if count < 1:
        raise StubConfigError(f"free_udp_base_port: count={count} must be >= 1")
    if _port_source is not None:
        return _port_source(count, host)
    for _ in range(attempts):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind((host, 0))
            base = probe.getsockname()[1]
        if base + count > 65535:
            continue
        held: list[socket.socket] = []
        try:
            for port in range(base, base + count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                held.append(s)
                s.bind((host, port))
            return base
        except OSError:
            continue
        finally:
            for s in held:
                s.close()
    raise OSError(f"no {count} consecutive free UDP ports found on {host} in {attempts} attempts")
