"""Bridge settings (validated once, errors name the field) and the statistics it reports."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from .admission import AdmissionPolicy
from .codec import _check_key
from .errors import LinkURLError
from .link import LinkStats
from .plausibility import PlausibilityLimits
from .types import JSONObject
from .url import LinkURL, parse_link_url


@dataclass(frozen=True)
class BridgeConfig:
    """Bridge settings, validated once here (errors name the field)."""

    links: tuple[str, ...]
    origin: tuple[float, float, float] | None = None
    gcs_system_id: int = 255
    gcs_component_id: int = 190
    heartbeat_timeout_s: float = 3.0
    telemetry_rate_hz: float = 20.0
    signing_key: bytes | None = None
    tlog_path: Path | None = None
    command_timeout_s: float = 0.5
    command_retries: int = 3
    time_scale: float = 1.0      # vehicle seconds per wall second (sped-up stubs); clock estimate
    timesync_hz: float = 1.0     # TIMESYNC round trips per vehicle (uplink latency); 0: none
    # Integrity (issue 8): who may join, which ids the mission may fly, what a fix may jump.
    vehicles: tuple[int, ...] | None = None      # the pinned fleet; others are "foreign"
    admission: AdmissionPolicy = field(default_factory=AdmissionPolicy)
    plausibility: PlausibilityLimits | None = field(default_factory=PlausibilityLimits)
    parsed_links: tuple[LinkURL, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        links: object = self.links   # checked at run time too: a lone string is a mistake
        if isinstance(links, str):
            raise LinkURLError(f"links must be a tuple of URLs, got one string {self.links!r}")
        if not self.links:
            raise LinkURLError("links: at least one link URL is needed")
        object.__setattr__(self, "links", tuple(self.links))
        object.__setattr__(self, "parsed_links", tuple(parse_link_url(u) for u in self.links))
        if len({u.url for u in self.parsed_links}) != len(self.parsed_links):
            raise LinkURLError(f"links: the same URL is listed twice in {self.links}")
        if self.origin is not None:
            if len(self.origin) != 3 or not all(math.isfinite(float(v)) for v in self.origin):
                raise ValueError(f"origin must be finite (lat, lon, alt), got {self.origin!r}")
            if not (-90 < self.origin[0] < 90 and -180 <= self.origin[1] <= 180):
                raise ValueError(f"origin {self.origin!r}: latitude/longitude out of range")
        if not 1 <= self.gcs_system_id <= 255:
            raise ValueError(f"gcs_system_id must be 1..255, got {self.gcs_system_id}")
        if not 0 <= self.gcs_component_id <= 255:
            raise ValueError(f"gcs_component_id must be 0..255, got {self.gcs_component_id}")
        if not (isinstance(self.timesync_hz, int | float) and math.isfinite(self.timesync_hz)
                and self.timesync_hz >= 0):
            raise ValueError(f"timesync_hz must be a finite number >= 0, got {self.timesync_hz!r}")
        if self.vehicles is not None:
            ids = tuple(self.vehicles)
            if not ids or not all(isinstance(v, int) and not isinstance(v, bool)
                                  and 1 <= v <= 254 for v in ids):
                raise ValueError(f"vehicles must be system ids in 1..254, got {self.vehicles!r}")
            if len(set(ids)) != len(ids):
                raise ValueError(f"vehicles: system id listed twice in {self.vehicles!r}")
            object.__setattr__(self, "vehicles", ids)
        for name in ("heartbeat_timeout_s", "telemetry_rate_hz", "command_timeout_s",
                     "time_scale"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.command_retries, int) and self.command_retries >= 0):
            raise ValueError(f"command_retries must be an int >= 0, got {self.command_retries!r}")
        if self.signing_key is not None:
            _check_key(self.signing_key)
        if self.tlog_path is not None:
            object.__setattr__(self, "tlog_path", Path(self.tlog_path))


@dataclass(frozen=True)
class BridgeStats:
    """Per-link counts (by link URL) and their total."""

    links: dict[str, LinkStats]
    total: LinkStats
    events_dropped: int = 0
    tlog_records: int = 0
    unadmitted_frames: int = 0        # frames from sources that are not (yet) fleet vehicles
    sources: dict[str, JSONObject] = field(default_factory=dict)   # per source address
    candidates: tuple[JSONObject, ...] = ()   # heard, not admitted yet
    inconsistent_heartbeats: int = 0  # a vehicle's heartbeat naming another type/autopilot
