"""The one place the tests get ports from: no two pytest-xdist workers are handed the same one.

A port found free by binding port 0 and closing the socket is in the OS's ephemeral range, where
the kernel hands it to the next ``bind(0)`` or outgoing socket of any process - on two workers,
the other worker's - before the test binds it (seen once in three fresh-clone runs). Here each
worker owns a block of ports *below* the ephemeral range (``ip_local_port_range`` in /proc),
so the kernel never gives them out on its own and the other worker never looks at them:

* worker ``gwN`` of ``PYTEST_XDIST_WORKER_COUNT`` owns block N of ``[FIRST_PORT, ephemeral low)``
  split evenly; a serial run ("master") owns block 0;
* ports are handed out in order, never twice while a block lasts (a port a finished test bound
  may linger in TIME_WAIT); the start in the block is random per session, so two test sessions
  on one machine (two checkouts) are unlikely to walk the same ports at the same time;
* every candidate is probed (UDP and TCP bind on the host) before it is handed out, so a port
  another program holds (another session, a user's service on 14550) is skipped.

What is handed out is still only free at the time of the probe; the block makes sure nothing in
this suite takes it in between.
"""

from __future__ import annotations

import os
import random
import socket
import threading
from pathlib import Path

#: The low end of the test blocks: above the registered ports the machine's own services and
#: people's ad-hoc runs tend to use (8080, 14540-14560, 18xxx).
FIRST_PORT = 20_000
#: Linux's default ephemeral range, when /proc does not say.
DEFAULT_EPHEMERAL = (32_768, 60_999)
#: A block smaller than this (many workers, a tiny gap) takes the ports above the ephemeral range.
MIN_BLOCK = 200
HOST = "127.0.0.1"


def ephemeral_range(path: Path = Path("/proc/sys/net/ipv4/ip_local_port_range")) -> tuple[int, int]:
    """The kernel's ephemeral (automatically assigned) port range, inclusive."""
    try:
        low, high = (int(v) for v in path.read_text().split())
    except (OSError, ValueError):
        return DEFAULT_EPHEMERAL
    return low, high


def worker_index(env: dict[str, str] | os._Environ[str] = os.environ) -> tuple[int, int]:
    """(this worker's index, number of workers): ``gw3`` of 4 -> (3, 4); a serial run -> (0, 1)."""
    name = env.get("PYTEST_XDIST_WORKER", "master")
    count = max(int(env.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1), 1)
    if name.startswith("gw") and name[2:].isdigit():
        return int(name[2:]) % count, count
    return 0, count


def worker_block(index: int, count: int, ephemeral: tuple[int, int]) -> range:
    """Worker ``index`` of ``count``'s ports: its share of the gap below the ephemeral range, or
    of the ports above it when that gap is too small."""
    low, high = ephemeral
    start, stop = FIRST_PORT, low
    if (stop - start) // count < MIN_BLOCK:
        start, stop = high + 1, 65_536
    if (stop - start) // count < MIN_BLOCK:
        # No room outside the ephemeral range: share the whole range and rely on the probe.
        start, stop = 1_024, 65_536
    size = (stop - start) // count
    return range(start + index * size, start + (index + 1) * size)


def is_free(port: int, host: str = HOST) -> bool:
    """Nothing holds ``port`` on ``host``, for UDP or TCP (probed by binding both)."""
    for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
        with socket.socket(socket.AF_INET, kind) as probe:
            try:
                probe.bind((host, port))
            except OSError:
                return False
    return True


class PortAllocator:
    """Hands out runs of consecutive free ports from one block, in order, never twice until the
    block wraps around."""

    def __init__(self, block: range, start: int | None = None, host: str = HOST) -> None:
        if len(block) < 1:
            raise ValueError(f"PortAllocator: empty port block {block}")
        self.block = block
        self.host = host
        self._cursor = block.start if start is None else start
        self._lock = threading.Lock()

    def run(self, count: int, host: str | None = None) -> int:
        """The first of ``count`` consecutive ports that are all free now (on ``host``, default
        the allocator's); the next call starts after them. OSError when the block has none."""
        host = host or self.host
        if not 1 <= count <= len(self.block):
            raise ValueError(f"PortAllocator.run: count={count} must be in 1..{len(self.block)}")
        with self._lock:
            scanned = 0
            while scanned < len(self.block):
                base = self._cursor
                if base + count > self.block.stop:      # a run does not wrap: start over
                    scanned += self.block.stop - base
                    self._cursor = self.block.start
                    continue
                taken = next((p for p in range(base, base + count)
                              if not is_free(p, host)), None)
                if taken is None:
                    self._cursor = base + count
                    return base
                scanned += taken + 1 - base
                self._cursor = taken + 1
            raise OSError(f"no {count} consecutive free ports in {self.block.start}-"
                          f"{self.block.stop - 1} on {host}")


def _session_allocator() -> PortAllocator:
    index, count = worker_index()
    block = worker_block(index, count, ephemeral_range())
    return PortAllocator(block, start=random.SystemRandom().randrange(block.start, block.stop))


_ALLOCATOR: PortAllocator | None = None


def _allocator() -> PortAllocator:
    # Made on first use, not at import: xdist names the worker in the environment early, but a
    # module imported before that would take block 0 on every worker.
    global _ALLOCATOR
    if _ALLOCATOR is None:
        _ALLOCATOR = _session_allocator()
    return _ALLOCATOR


def free_ports(count: int) -> int:
    """The first of ``count`` consecutive ports on 127.0.0.1, free for UDP and TCP (stub fleets:
    vehicle i on base + i)."""
    return _allocator().run(count)


def free_port() -> int:
    """One port on 127.0.0.1, free for UDP and TCP."""
    return _allocator().run(1)


def free_udp_base_port(count: int, host: str = HOST) -> int:
    """What ``sim_sitl_stub.free_udp_base_port`` returns in the tests (conftest installs it: the
    stub's own probe of the ephemeral range races across workers)."""
    return _allocator().run(count, host)
