"""TCP client transport (e.g. ArduPilot SITL on 5760 + 10 i) with exponential-backoff reconnect."""

from __future__ import annotations

import asyncio
import contextlib
import logging

from .transport import TaskTransport, register_transport
from .types import Address
from .url import LinkURL

log = logging.getLogger(__name__)
BACKOFF_START_S = 0.25
BACKOFF_MAX_S = 8.0
READ_CHUNK = 65536


@register_transport("tcp")
class TcpTransport(TaskTransport):
    """Connects to HOST:PORT; on failure or disconnect retries after 0.25, 0.5, 1, ... 8 s."""

    datagram = False

    def __init__(self, url: LinkURL) -> None:
        super().__init__(url)
        self._writer: asyncio.StreamWriter | None = None
        self.connections = 0
        self.connected_event = asyncio.Event()

    async def open(self) -> None:
        # Connecting happens in the background: a vehicle that is not up yet is not an error.
        self._task = asyncio.create_task(self._run(), name=f"tcp {self.url.url}")

    async def _run(self) -> None:
        delay = BACKOFF_START_S
        addr = self.url.host_port
        while True:
            try:
                reader, writer = await asyncio.open_connection(self.url.host, self.url.port)
            except OSError as exc:
                log.debug("%s: connect failed (%s), retry in %.2f s", self.url.url, exc, delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, BACKOFF_MAX_S)
                continue
            delay = BACKOFF_START_S
            self.connections += 1
            self.on_reset()
            self._writer = writer
            self.connected = True
            self.connected_event.set()
            log.info("%s: connected", self.url.url)
            try:
                while data := await reader.read(READ_CHUNK):
                    self.on_data(data, addr)
            except OSError as exc:
                log.info("%s: connection lost: %s", self.url.url, exc)
            finally:
                self.connected = False
                self.connected_event.clear()
                self._writer = None
                writer.close()
                with contextlib.suppress(OSError):
                    await writer.wait_closed()
            await asyncio.sleep(delay)

    def send(self, data: bytes, addr: Address | None) -> bool:
        w = self._writer
        if w is None or w.is_closing():
            self.send_errors += 1
            return False
        w.write(data)
        return True

    @property
    def default_address(self) -> Address | None:
        return self.url.host_port
