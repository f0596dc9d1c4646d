"""Link URLs: ``udpin://H:P``, ``udpout://H:P``, ``tcp://H:P``, ``serial:///dev/X?baud=N``
(or MAVSDK's ``serial:///dev/X:N``), ``replay:///abs/path.tlog?speed=X``.

Parsing happens once, at the edge; every error names the part of the URL that was wrong.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path
from typing import Literal
from urllib.parse import parse_qs, urlsplit

from .errors import LinkURLError

LinkKind = Literal["udpin", "udpout", "tcp", "serial", "replay"]
KINDS: tuple[str, ...] = ("udpin", "udpout", "tcp", "serial", "replay")
_ALLOWED_QUERY: dict[str, tuple[str, ...]] = {
    "udpin": (),
    "udpout": (),
    "tcp": (),
    "serial": ("baud",),
    "replay": ("speed",),
}
DEFAULT_BAUD = 57600


@dataclass(frozen=True)
class LinkURL:
    """A parsed link URL. ``host``/``port`` for network links, ``path`` for serial and replay."""

    url: str
    kind: LinkKind
    host: str | None = None
    port: int | None = None
    path: str | None = None
    baud: int = DEFAULT_BAUD
    speed: float = 1.0

    @property
    def name(self) -> str:
        """Short display name used in stats and vehicle state (the URL itself)."""
        return self.url

    @property
    def host_port(self) -> tuple[str, int]:
        """(host, port) of a network link (udpin, udpout, tcp)."""
        if self.host is None or self.port is None:
            raise LinkURLError(f"{self.url!r}: a {self.kind} link has no host:port")
        return self.host, self.port


def _host_port(url: str, netloc: str) -> tuple[str, int]:
    if not netloc:
        raise LinkURLError(f"{url!r}: missing HOST:PORT after '//'")
    host, sep, port_text = netloc.rpartition(":")
    if not sep:
        raise LinkURLError(f"{url!r}: missing ':PORT' in {netloc!r}")
    host = host.strip("[]")
    if not host:
        raise LinkURLError(f"{url!r}: missing host before ':{port_text}'")
    if not port_text.isdigit():
        raise LinkURLError(f"{url!r}: port {port_text!r} is not a number")
    port = int(port_text)
    if not 0 <= port <= 65535:
        raise LinkURLError(f"{url!r}: port {port} outside 0..65535")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            if not all(part.replace("-", "").isalnum() for part in host.split(".")):
                raise LinkURLError(f"{url!r}: host {host!r} is neither an IP address nor a "
                                   "hostname") from None
    return host, port


def _query(url: str, kind: str, query: str) -> dict[str, str]:
    values: dict[str, str] = {}
    for key, items in parse_qs(query, keep_blank_values=True, strict_parsing=False).items():
        if key not in _ALLOWED_QUERY[kind]:
            allowed = ", ".join(_ALLOWED_QUERY[kind]) or "none"
            raise LinkURLError(f"{url!r}: unknown option {key!r} for {kind} (allowed: {allowed})")
        values[key] = items[-1]
    return values


def parse_link_url(url: str) -> LinkURL:
    """Parse one link URL; raise :class:`LinkURLError` naming the bad part."""
    if not isinstance(url, str) or not url.strip():
        raise LinkURLError(f"link URL must be a non-empty string, got {url!r}")
    url = url.strip()
    if "://" not in url:
        raise LinkURLError(f"{url!r}: missing scheme, expected one of {', '.join(KINDS)} + '://'")
    parts = urlsplit(url)
    kind = parts.scheme.lower()
    if kind not in KINDS:
        raise LinkURLError(f"{url!r}: unknown scheme {parts.scheme!r}, expected one of "
                           f"{', '.join(KINDS)}")
    query = _query(url, kind, parts.query)
    if kind in ("udpin", "udpout", "tcp"):
        if parts.path not in ("", "/"):
            raise LinkURLError(f"{url!r}: unexpected path {parts.path!r} after HOST:PORT")
        host, port = _host_port(url, parts.netloc)
        if kind != "udpin" and port == 0:
            raise LinkURLError(f"{url!r}: port 0 is only allowed for udpin (pick a free port)")
        return LinkURL(url=url, kind=kind, host=host, port=port)  # type: ignore[arg-type]
    if parts.netloc:
        raise LinkURLError(f"{url!r}: {kind} takes a path (three slashes: {kind}:///...), "
                           f"got host {parts.netloc!r}")
    if not parts.path or parts.path == "/":
        raise LinkURLError(f"{url!r}: missing path after '{kind}://'")
    if kind == "serial":
        path = parts.path
        # MAVSDK writes the baud rate after the device: serial:///dev/ttyACM0:57600.
        device, sep, tail = path.rpartition(":")
        if sep and device and tail.isdigit():
            if "baud" in query and query["baud"] != tail:
                raise LinkURLError(f"{url!r}: baud given twice ({tail} after the device, "
                                   f"{query['baud']} in ?baud=)")
            path = device
            query.setdefault("baud", tail)
        baud_text = query.get("baud", str(DEFAULT_BAUD))
        if not baud_text.isdigit() or int(baud_text) <= 0:
            raise LinkURLError(f"{url!r}: baud {baud_text!r} is not a positive integer")
        return LinkURL(url=url, kind="serial", path=path, baud=int(baud_text))
    speed_text = query.get("speed", "1")
    try:
        speed = float(speed_text)
    except ValueError:
        raise LinkURLError(f"{url!r}: speed {speed_text!r} is not a number") from None
    if not speed > 0 or speed == float("inf"):
        raise LinkURLError(f"{url!r}: speed {speed_text!r} must be a finite number > 0")
    if not Path(parts.path).is_absolute():
        raise LinkURLError(f"{url!r}: replay path {parts.path!r} must be absolute")
    return LinkURL(url=url, kind="replay", path=parts.path, speed=speed)
