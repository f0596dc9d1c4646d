"""One link: a transport, a frame parser per peer, an encoder and the link's statistics.

A link may carry many vehicles (all the stubs to one ``udpin`` port) and learns each vehicle's
address from what it receives, so replies go where that vehicle listens.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Collection
from dataclasses import dataclass

# Each transport module registers its link kinds when imported (transport.register_transport).
from . import replay, serial_port, tcp, udp  # noqa: F401
from .codec import ERROR_KINDS, Encoder, FrameParser, ParserCounters
from .signature import SignatureCheck, Verdict
from .transport import Transport, TransportOptions, open_transport
from .types import Address, Message
from .url import LinkURL

log = logging.getLogger(__name__)
# Bound on per-address parsers kept for udpin: spoofed sources cannot exhaust memory.
MAX_PEERS = 4096
MAX_SEQ_STREAMS = 16384   # (address, sysid, compid) sequence trackers kept

# (link, addr, msgid, sysid, compid, raw frame, message or None)
LinkFrameHandler = Callable[["Link", Address, int, int, int, bytes, Message | None], None]
LinkErrorHandler = Callable[["Link", str, str], None]
# (link, addr, sysid, compid, frames missed): whether the gap counts as the link's drops
GapHandler = Callable[["Link", Address, int, int, int], bool]


@dataclass(frozen=True)
class LinkStats:
    """Counts for one link (or their sum over all links, named "total")."""

    name: str
    packets_in: int = 0
    packets_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    drops: int = 0                # sequence-number gaps on received streams
    bad_crc: int = 0
    parse_errors: int = 0
    unknown_ids: int = 0
    signature_rejected: int = 0
    unsigned: int = 0             # signature_rejected because unsigned
    bad_signature: int = 0        # signature_rejected because signed with another key / replayed
    send_errors: int = 0
    duplicate_sysid: int = 0      # frames from a second source claiming a known system id
    handler_errors: int = 0       # exceptions raised while handling a frame (bugs; logged once)
    peers: int = 0
    connected: bool = False


class Link:
    """A running link: frames go to ``on_frame``, damage to ``on_error`` (first of a kind is
    logged)."""

    def __init__(self, url: LinkURL, *, encoder: Encoder, on_frame: LinkFrameHandler,
                 on_error: LinkErrorHandler | None = None, wanted: Collection[int] | None = None,
                 signing_key: bytes | None = None, transport: Transport | None = None,
                 transport_options: TransportOptions | None = None,
                 on_gap: GapHandler | None = None) -> None:
        self.url = url
        self.name = url.name
        self.transport = transport or open_transport(url, transport_options)
        self.transport.on_data = self._on_data
        self.transport.on_reset = self._on_reset
        self._encoder = encoder
        self._on_frame_cb = on_frame
        self._on_error_cb = on_error
        self._on_gap_cb = on_gap
        self._wanted = wanted
        self._signing_key = signing_key
        # One signing state per link, shared by its peers' parsers: a frame replayed from another
        # address is as old as from the vehicle's own (see mavlink_bridge.signature).
        self._signature = SignatureCheck(signing_key) if signing_key is not None else None
        # Senders of correctly signed frames whose timestamps were refused (a clock behind the
        # link's): they are sent the bridge's signed heartbeat too, to catch up from it.
        self._catching_up: dict[Address, None] = {}
        self._parsers: dict[Address, FrameParser] = {}
        self._retired = ParserCounters()
        self._last_seq: dict[tuple[Address, int, int], int] = {}
        self._valid_peers: dict[Address, None] = {}  # addresses that sent a valid frame, in order
        self.drops = 0
        self.packets_out = 0
        self.bytes_out = 0
        self.duplicate_sysid = 0
        self.handler_errors = 0
        self._logged: set[str] = set()

    async def start(self) -> None:
        await self.transport.open()

    async def stop(self) -> None:
        await self.transport.close()

    @property
    def peers(self) -> list[Address]:
        """Addresses that sent at least one valid frame (garbage senders are not peers)."""
        return list(self._valid_peers)

    # --- inbound --------------------------------------------------------------------------------
    def _parser(self, addr: Address) -> FrameParser:
        p = self._parsers.get(addr)
        if p is None:
            if len(self._parsers) >= MAX_PEERS:
                # Forget the oldest peer's parser; keep its counts.
                old_addr = next(iter(self._parsers))
                self._retire(self._parsers.pop(old_addr))
                self._valid_peers.pop(old_addr, None)
            p = FrameParser(functools.partial(self._frame, addr),
                            on_error=self._error, wanted=self._wanted,
                            signature=self._signature,
                            on_stale=functools.partial(self._stale, addr))
            self._parsers[addr] = p
        return p

    def _retire(self, p: FrameParser) -> None:
        _add_counters(self._retired, p.counters)

    def _on_data(self, data: bytes, addr: Address) -> None:
        try:
            self._parser(addr).feed(data, datagram=self.transport.datagram)
        except Exception:
            # A bug in a handler must not kill the transport's reader: count it, log it once.
            self.handler_errors += 1
            if "handler" not in self._logged:
                self._logged.add("handler")
                log.exception("%s: error while handling a received packet (further ones only "
                              "counted)", self.name)

    def _on_reset(self) -> None:
        # A new TCP connection: bytes held from the old one belong to no frame.
        for p in self._parsers.values():
            self._retire(p)
        self._parsers.clear()
        self._last_seq.clear()
        self._valid_peers.clear()
        self._catching_up.clear()

    def _frame(self, addr: Address, msgid: int, sysid: int, compid: int, seq: int, raw: bytes,
               msg: Message | None) -> None:
        # Sequence numbers are per sender: a gap is counted per (address, sysid, compid), so
        # frames of another source claiming the same ids cannot make drops out of thin air.
        key = (addr, sysid, compid)
        last = self._last_seq.get(key)
        if last is not None:
            gap = (seq - last - 1) & 0xFF
            on_gap = self._on_gap_cb
            if gap and (on_gap is None or on_gap(self, addr, sysid, compid, gap)):
                self.drops += gap
        elif len(self._last_seq) >= MAX_SEQ_STREAMS:
            self._last_seq.pop(next(iter(self._last_seq)))
        self._last_seq[key] = seq
        if addr not in self._valid_peers:
            self._valid_peers[addr] = None
            self._catching_up.pop(addr, None)
        self._on_frame_cb(self, addr, msgid, sysid, compid, raw, msg)

    def _stale(self, addr: Address, verdict: Verdict, behind_s: float) -> None:
        if addr in self._valid_peers or addr in self._catching_up:
            return
        if len(self._catching_up) >= MAX_PEERS:
            self._catching_up.pop(next(iter(self._catching_up)))
        self._catching_up[addr] = None
        if "stale" in self._logged:
            return
        self._logged.add("stale")
        log.warning("%s: correctly signed frames from %s are refused (%s, timestamp %.1f s behind "
                    "the link's): sending it the bridge's signed heartbeat, from which a vehicle "
                    "following the MAVLink signing spec takes the newer time; if it does not join, "
                    "set its clock (further ones not logged)",
                    self.name, addr, verdict.value, behind_s)

    def _error(self, kind: str, detail: str) -> None:
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning("%s: %s (first of its kind; further ones only counted)", self.name, detail)
        if self._on_error_cb is not None:
            self._on_error_cb(self, kind, detail)

    # --- outbound -------------------------------------------------------------------------------
    def send(self, msg: Message, addr: Address | None) -> bytes | None:
        """Encode and send ``msg`` to ``addr`` (None: the transport's default peer).

        Returns the raw frame (for the .tlog) or None if it could not go out.
        """
        if self.transport.read_only:
            return None
        target = addr if addr is not None else self.transport.default_address
        raw = self._encode(msg)
        if not self.transport.send(raw, target):
            return None
        self.packets_out += 1
        self.bytes_out += len(raw)
        return raw

    def broadcast(self, msg: Message) -> tuple[bytes | None, int]:
        """Send one encoding of ``msg`` to every known peer (or the default one); (raw, count)."""
        if self.transport.read_only:
            return None, 0
        targets: list[Address | None] = []
        if self.transport.datagram:
            targets = [*self._valid_peers, *self._catching_up]
        if not targets and self.transport.default_address is not None:
            targets = [None]
        if not targets:
            return None, 0
        raw = self._encode(msg)
        sent = 0
        for t in targets:
            if self.transport.send(raw, t):
                sent += 1
        self.packets_out += sent
        self.bytes_out += sent * len(raw)
        return (raw if sent else None), sent

    def _encode(self, msg: Message) -> bytes:
        if self._signature is not None:
            self._encoder.follow(self._signature.newest)
        return self._encoder.encode(msg)

    # --- stats ----------------------------------------------------------------------------------
    def counters(self) -> ParserCounters:
        """The parser counts of this link, summed over its peers (and forgotten peers)."""
        total = ParserCounters()
        for c in [self._retired, *(p.counters for p in self._parsers.values())]:
            _add_counters(total, c)
        return total

    def stats(self) -> LinkStats:
        c = self.counters()
        return LinkStats(
            name=self.name, packets_in=c.frames_ok, packets_out=self.packets_out,
            bytes_in=c.bytes_in, bytes_out=self.bytes_out, drops=self.drops, bad_crc=c.bad_crc,
            parse_errors=c.parse_errors, unknown_ids=c.unknown_ids,
            signature_rejected=c.signature_rejected, unsigned=c.unsigned,
            bad_signature=c.bad_signature, send_errors=self.transport.send_errors,
            duplicate_sysid=self.duplicate_sysid, handler_errors=self.handler_errors,
            peers=len(self._valid_peers),
            connected=self.transport.connected)


_COUNTER_FIELDS = ("frames_ok", "bad_crc", "parse_errors", "unknown_ids", "signature_rejected",
                   "unsigned", "bad_signature", "bytes_in", "bytes_ok", "bytes_skipped")


def _add_counters(into: ParserCounters, c: ParserCounters) -> None:
    for f in _COUNTER_FIELDS:
        setattr(into, f, getattr(into, f) + getattr(c, f))
    for mid, n in c.by_msgid.items():
        into.by_msgid[mid] = into.by_msgid.get(mid, 0) + n


def sum_stats(items: list[LinkStats]) -> LinkStats:
    """The "total" row: every count summed; connected if any link is."""
    fields = ("packets_in", "packets_out", "bytes_in", "bytes_out", "drops", "bad_crc",
              "parse_errors", "unknown_ids", "signature_rejected", "unsigned", "bad_signature",
              "send_errors",
              "duplicate_sysid", "handler_errors", "peers")
    totals = {f: sum(getattr(s, f) for s in items) for f in fields}
    return LinkStats(name="total", connected=any(s.connected for s in items), **totals)


assert set(ERROR_KINDS) <= set(LinkStats.__dataclass_fields__)
