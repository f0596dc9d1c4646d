"""Replay transport: ``replay:///abs/path.tlog?speed=X`` feeds a recorded .tlog into the bridge.

Only vehicle-originated frames are fed (the recording GCS's own packets are skipped), with their
recorded inter-arrival times divided by ``speed``. Outbound packets are dropped (read-only link).
Playback can be paused, resumed, sought and re-timed while it runs (``formation-gcs replay``).
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import logging
import time
from pathlib import Path
from typing import cast

from .errors import LinkError
from .tlog import TlogRecord, TlogReport, read_tlog
from .transport import TaskTransport, TransportOptions, register_transport
from .types import Address, Heartbeat
from .url import LinkURL

log = logging.getLogger(__name__)
REPLAY_ADDRESS = ("replay", 0)
_MAV_TYPE_GCS = 6


def vehicle_records(path: str | Path, gcs_system_id: int = 255,
                    report: TlogReport | None = None) -> list[TlogRecord]:
    """The records of ``path`` sent by vehicles: not from ``gcs_system_id``, not GCS heartbeats.
    Damage is skipped (see :func:`read_tlog`) and listed in ``report``."""
    out: list[TlogRecord] = []
    gcs_sysids = {gcs_system_id}
    for rec in read_tlog(path, report if report is not None else TlogReport()):
        src = rec.msg.get_srcSystem()
        if rec.msg.get_type() == "HEARTBEAT" and cast(Heartbeat, rec.msg).type == _MAV_TYPE_GCS:
            gcs_sysids.add(src)
            continue
        if src in gcs_sysids:
            continue
        out.append(rec)
    return out


@register_transport("replay")
class ReplayTransport(TaskTransport):
    """Plays back recorded frames in (scaled) real time."""

    datagram = True
    read_only = True

    @classmethod
    def from_url(cls, url: LinkURL, options: TransportOptions) -> ReplayTransport:
        return cls(url, gcs_system_id=options.gcs_system_id)

    def __init__(self, url: LinkURL, *, gcs_system_id: int = 255) -> None:
        super().__init__(url)
        self._gcs_system_id = gcs_system_id
        self._records: list[TlogRecord] = []
        self._times: list[float] = []
        self._speed = url.speed
        self._index = 0
        self._base_pos = 0.0           # playback position (s) at wall time _base_wall
        self._base_wall = 0.0
        self._paused = False
        self._changed = asyncio.Event()
        self.finished = asyncio.Event()
        self.dropped_writes = 0
        self.report = TlogReport()     # what reading the file skipped

    async def open(self) -> None:
        assert self.url.path is not None
        self._records = await asyncio.to_thread(self._load, self.url.path)
        t0 = self._records[0].t_unix if self._records else 0.0
        self._times = [r.t_unix - t0 for r in self._records]
        self._base_wall = time.monotonic()
        self.connected = True
        self._task = asyncio.create_task(self._run(), name=f"replay {self.url.url}")

    def _load(self, path: str) -> list[TlogRecord]:
        if not Path(path).is_file():
            raise LinkError(f"{self.url.url}: no such file {path}")
        records = vehicle_records(path, self._gcs_system_id, self.report)
        if self.report.damage:
            log.warning("%s; playing past the damage", self.report.summary(path))
        if self.report.records == 0:
            raise LinkError(f"{self.url.url}: not a .tlog or empty: no record could be read")
        return records

    @property
    def first_t_unix(self) -> float | None:
        """Recorded time of the first record played (None before open or for no records)."""
        return self._records[0].t_unix if self._records else None

    @property
    def duration_s(self) -> float:
        return self._times[-1] if self._times else 0.0

    @property
    def position_s(self) -> float:
        if self._paused:
            return self._base_pos
        played = (time.monotonic() - self._base_wall) * self._speed
        return min(self.duration_s, self._base_pos + played)

    @property
    def speed(self) -> float:
        return self._speed

    @property
    def paused(self) -> bool:
        return self._paused

    def _rebase(self) -> None:
        self._base_pos = self.position_s
        self._base_wall = time.monotonic()

    def pause(self) -> None:
        self._rebase()
        self._paused = True
        self._changed.set()

    def resume(self) -> None:
        self._base_wall = time.monotonic()
        self._paused = False
        self._changed.set()

    def set_speed(self, speed: float) -> None:
        if not speed > 0 or speed == float("inf"):
            raise ValueError(f"replay speed must be a finite number > 0, got {speed!r}")
        self._rebase()
        self._speed = float(speed)
        self._changed.set()

    def seek(self, t_s: float) -> None:
        """Jump to ``t_s`` seconds from the start of the recording (clamped to the recording)."""
        t = min(max(0.0, float(t_s)), self.duration_s)
        self._base_pos = t
        self._base_wall = time.monotonic()
        self._index = bisect.bisect_left(self._times, t)
        self.finished.clear()
        self._changed.set()

    async def _run(self) -> None:
        while True:
            if self._index >= len(self._records):
                self.finished.set()
                await self._wait_change(None)
                continue
            if self._paused:
                await self._wait_change(None)
                continue
            due = (self._times[self._index] - self.position_s) / self._speed
            if due > 0:
                await self._wait_change(due)
                continue
            # Everything due by now goes out in one burst, in order.
            pos = self.position_s
            while self._index < len(self._records) and self._times[self._index] <= pos:
                self.on_data(self._records[self._index].raw, REPLAY_ADDRESS)
                self._index += 1
            await asyncio.sleep(0)

    async def _wait_change(self, wait_s: float | None) -> None:
        self._changed.clear()
        # asyncio.timeout, not wait_for: Python 3.11's wait_for returns the inner result and
        # drops a cancel that lands with it (a seek/pause just before close()), and the player
        # would then run on while close() awaited it.
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(wait_s):
                await self._changed.wait()

    def send(self, data: bytes, addr: Address | None) -> bool:
        self.dropped_writes += 1
        return False

    @property
    def default_address(self) -> Address | None:
        return REPLAY_ADDRESS
