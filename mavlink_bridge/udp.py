"""UDP transports: ``udpin`` (listen, learn peers from what they send), ``udpout`` (send to one)."""

from __future__ import annotations

import asyncio
import logging
import socket

from .errors import LinkError
from .transport import Transport, register_transport
from .types import Address
from .url import LinkURL

log = logging.getLogger(__name__)
# A burst of 64 vehicles x 50 Hz overflows the default ~208 KiB receive buffer within a few event
# loop stalls (PROTOCOL.md); the kernel caps the request at net.core.rmem_max.
RCVBUF_BYTES = 4 * 1024 * 1024


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: _UdpBase) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self._owner.on_data(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while a peer is down: normal during link loss, only counted.
        self._owner.send_errors += 1
        log.debug("%s: %s", self._owner.url.url, exc)


class _UdpBase(Transport):
    datagram = True

    def __init__(self, url: LinkURL) -> None:
        super().__init__(url)
        self._transport: asyncio.DatagramTransport | None = None

    def _raise_rcvbuf(self) -> None:
        assert self._transport is not None
        sock: socket.socket | None = self._transport.get_extra_info("socket")
        if sock is None:
            return
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        except OSError as exc:  # pragma: no cover - depends on the kernel
            log.warning("%s: could not raise SO_RCVBUF: %s", self.url.url, exc)

    def send(self, data: bytes, addr: Address | None) -> bool:
        tr = self._transport
        if tr is None or tr.is_closing():
            self.send_errors += 1
            return False
        try:
            if addr is None:
                tr.sendto(data)
            else:
                tr.sendto(data, addr)
        except OSError:
            self.send_errors += 1
            return False
        return True

    async def close(self) -> None:
        tr, self._transport = self._transport, None
        self.connected = False
        if tr is not None:
            tr.close()
            await asyncio.sleep(0)

    @property
    def local_address(self) -> Address | None:
        if self._transport is None:
            return None
        name: Address = self._transport.get_extra_info("sockname")
        return name


@register_transport("udpin")
class UdpInTransport(_UdpBase):
    """Listen on HOST:PORT; replies go to each vehicle's own source address."""

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self), local_addr=self.url.host_port)
        except OSError as exc:
            raise LinkError(f"{self.url.url}: cannot listen on {self.url.host}:{self.url.port}: "
                            f"{exc.strerror or exc}") from exc
        self._raise_rcvbuf()
        self.connected = True

    def send(self, data: bytes, addr: Address | None) -> bool:
        if addr is None:  # nobody has spoken to us yet: nowhere to send
            self.send_errors += 1
            return False
        return super().send(data, addr)


@register_transport("udpout")
class UdpOutTransport(_UdpBase):
    """Send to HOST:PORT from an ephemeral port; the vehicle replies to that port."""

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self), remote_addr=self.url.host_port)
        except OSError as exc:
            raise LinkError(f"{self.url.url}: cannot open UDP to {self.url.host}:{self.url.port}: "
                            f"{exc.strerror or exc}") from exc
        self._raise_rcvbuf()
        self.connected = True

    def send(self, data: bytes, addr: Address | None) -> bool:
        return super().send(data, None)  # connected socket: always the one remote

    @property
    def default_address(self) -> Address | None:
        return self.url.host_port
