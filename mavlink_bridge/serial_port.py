"""Serial transport (telemetry radios, USB autopilots) on pyserial, read with ``loop.add_reader``.

Named ``serial_port`` so that ``import serial`` keeps meaning pyserial.
"""

from __future__ import annotations

import asyncio
import logging
import os

import serial

from .errors import LinkError
from .transport import Transport, register_transport
from .types import Address
from .url import LinkURL

log = logging.getLogger(__name__)
READ_CHUNK = 4096
MAX_PENDING = 64 * 1024  # bytes queued while the port is busy before outbound packets are dropped


@register_transport("serial")
class SerialTransport(Transport):
    """Non-blocking reads and writes on the port's file descriptor inside the event loop."""

    datagram = False

    def __init__(self, url: LinkURL) -> None:
        super().__init__(url)
        self._port: serial.Serial | None = None
        self._fd: int | None = None
        self._pending = bytearray()
        self._loop: asyncio.AbstractEventLoop | None = None

    async def open(self) -> None:
        assert self.url.path is not None
        try:
            port = serial.serial_for_url(self.url.path, baudrate=self.url.baud, timeout=0,
                                         write_timeout=0, exclusive=False)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"{self.url.url}: cannot open serial port {self.url.path}: "
                            f"{exc}") from exc
        self._port = port
        self._fd = port.fileno()
        os.set_blocking(self._fd, False)
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._fd, self._readable)
        self.connected = True

    def _readable(self) -> None:
        assert self._fd is not None
        try:
            data = os.read(self._fd, READ_CHUNK)
        except BlockingIOError:
            return
        except OSError as exc:
            log.warning("%s: read failed: %s", self.url.url, exc)
            self._detach()
            return
        if data:
            self.on_data(data, self.url.path or self.url.url)

    def _writable(self) -> None:
        assert self._fd is not None and self._loop is not None
        try:
            n = os.write(self._fd, self._pending)
        except BlockingIOError:
            return
        except OSError:
            self.send_errors += 1
            self._pending.clear()
            n = 0
        del self._pending[:n]
        if not self._pending:
            self._loop.remove_writer(self._fd)

    def send(self, data: bytes, addr: Address | None) -> bool:
        if self._fd is None or self._loop is None:
            self.send_errors += 1
            return False
        if self._pending:
            if len(self._pending) + len(data) > MAX_PENDING:
                self.send_errors += 1
                return False
            self._pending += data
            return True
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError:
            self.send_errors += 1
            return False
        if n < len(data):
            self._pending += data[n:]
            self._loop.add_writer(self._fd, self._writable)
        return True

    def _detach(self) -> None:
        if self._fd is not None and self._loop is not None:
            self._loop.remove_reader(self._fd)
            self._loop.remove_writer(self._fd)
        self._fd = None
        self.connected = False

    async def close(self) -> None:
        self._detach()
        port, self._port = self._port, None
        if port is not None:
            port.close()

    @property
    def default_address(self) -> Address | None:
        return self.url.path
