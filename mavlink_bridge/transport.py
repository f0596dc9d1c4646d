"""The transport interface every link kind implements, and the registry choosing one from a URL.

A transport moves bytes only; framing and MAVLink live in :mod:`.codec` and :mod:`.link`.
``datagram`` transports (UDP, replay) deliver whole datagrams; stream transports (TCP, serial)
deliver arbitrary chunks and call ``on_reset`` when the byte stream restarts (reconnect).

Each implementation registers itself for its link kinds with :func:`register_transport` (as
skybrush-server registers its autopilots), so this base never imports its implementations;
:mod:`.link`, which opens transports, imports them all.
"""

from __future__ import annotations

import abc
import asyncio
from collections.abc import Callable
from dataclasses import dataclass
from typing import Self, TypeVar

from .errors import LinkError
from .tasks import cancel_and_wait
from .types import Address
from .url import LinkURL

DataHandler = Callable[[bytes, Address], None]
ResetHandler = Callable[[], None]


@dataclass(frozen=True)
class TransportOptions:
    """What a transport may need of the bridge besides its URL."""

    gcs_system_id: int = 255   # replay: the recording GCS's own packets are not played back


class Transport(abc.ABC):
    """Bytes in and out of one link."""

    datagram: bool = True
    read_only: bool = False

    def __init__(self, url: LinkURL) -> None:
        self.url = url
        self.on_data: DataHandler = lambda data, addr: None
        self.on_reset: ResetHandler = lambda: None
        self.send_errors = 0
        self.connected = False

    @classmethod
    def from_url(cls, url: LinkURL, options: TransportOptions) -> Self:
        """The transport for ``url`` (not yet open); those that need an option override this."""
        return cls(url)

    @abc.abstractmethod
    async def open(self) -> None:
        """Open sockets / start reader tasks; raise :class:`LinkError` naming the URL on failure."""

    @abc.abstractmethod
    def send(self, data: bytes, addr: Address | None) -> bool:
        """Send ``data`` to ``addr`` (``None``: the single peer); False if it was dropped."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Stop every task and close every socket; safe to call twice."""

    @property
    def default_address(self) -> Address | None:
        """Where outbound packets go when no peer address is known (None: nowhere yet)."""
        return None

    @property
    def local_address(self) -> Address | None:
        """The bound local address (useful with port 0), or None."""
        return None


class TaskTransport(Transport):
    """A transport driven by one background task (the TCP reconnect loop, the replay player):
    closing it cancels and awaits that task."""

    def __init__(self, url: LinkURL) -> None:
        super().__init__(url)
        self._task: asyncio.Task[None] | None = None

    async def close(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            await cancel_and_wait([task])     # cancelled again if a cancel is swallowed (tasks.py)
            if not task.cancelled() and (exc := task.exception()) is not None:
                raise exc                     # it had failed: say so, as awaiting it would
        self.connected = False


_T = TypeVar("_T", bound=type[Transport])
_REGISTRY: dict[str, type[Transport]] = {}


def register_transport(*kinds: str) -> Callable[[_T], _T]:
    """Class decorator: the decorated transport serves URLs of ``kinds`` (``udpin``, ...)."""
    def register(cls: _T) -> _T:
        for kind in kinds:
            if kind in _REGISTRY:
                raise ValueError(f"link kind {kind!r} already served by {_REGISTRY[kind]!r}")
            _REGISTRY[kind] = cls
        return cls
    return register


def open_transport(url: LinkURL, options: TransportOptions | None = None) -> Transport:
    """Create (not yet open) the transport registered for ``url``'s kind."""
    cls = _REGISTRY.get(url.kind)
    if cls is None:
        known = ", ".join(sorted(_REGISTRY)) or "none"
        raise LinkError(f"{url.url}: no transport registered for {url.kind!r} links "
                        f"(registered: {known})")
    return cls.from_url(url, options or TransportOptions())
