"""CLI: ``python -m sim_sitl_stub --count N [options]``; runs until SIGINT/SIGTERM, exits 0."""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from collections.abc import Sequence
from typing import Any

from . import __version__
from .config import StubConfig
from .errors import StubConfigError
from .fleet import StubFleet
from .response import PRESETS, parse_response


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{what}: {text!r} is not {n} comma-separated numbers"
        ) from None
    if len(values) != n:
        raise argparse.ArgumentTypeError(f"{what}: {text!r} has {len(values)} values, expected {n}")
    return values


def _signing_key(text: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--signing-key: {text!r} is not hex") from None
    if len(key) != 32:
        raise argparse.ArgumentTypeError(
            f"--signing-key: {len(key)} bytes, expected 32 (64 hex digits)"
        )
    return key


MAX_COUNT = 254  # system ids 1..254 (255 is the usual GCS id)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # one line naming what is wrong, exit code 2
        self.exit(2, f"error: {self.prog}: {message} (see --help)\n")


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 1 <= value <= MAX_COUNT:
        raise argparse.ArgumentTypeError(f"must be in 1..{MAX_COUNT}, got {value}")
    return value
def _response(text: str) -> object:
    try:
        return parse_response(text)
    except StubConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="python -m sim_sitl_stub",
        description="MAVLink stub vehicles (PX4 / ArduPilot Copter personalities) over UDP. "
        "Vehicle i (system id i+1) sends to 127.0.0.1:(base-port + i), PX4 SITL style, and "
        "answers whoever sends to it.",
    )
    p.add_argument("--version", action="version", version=f"sim_sitl_stub {__version__}")
    p.add_argument("--count", type=_count, default=1, help="number of vehicles (default 1)")
    p.add_argument("--first-sysid", type=_count, default=1, dest="first_sysid", metavar="ID",
                   help="system id of the first vehicle (default 1): one share of a fleet split "
                        "over several stub processes, each with its own --base-port")
    p.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot", "mixed"),
        default="px4",
        help="personality; mixed alternates px4, ardupilot (default px4)",
    )
    p.add_argument("--base-port", type=int, default=14540, help="vehicle i sends to this + i")
    p.add_argument("--gcs-port", type=int, default=None, help="send every vehicle to this port")
    p.add_argument("--host", default="127.0.0.1", help="GCS host (default 127.0.0.1)")
    p.add_argument(
        "--home",
        type=lambda s: _floats(s, 3, "--home"),
        default=StubConfig.home,
        metavar="LAT,LON,ALT",
        help="home of vehicle 0 (alt AMSL, m)",
    )
    p.add_argument(
        "--spacing",
        type=float,
        default=StubConfig.spacing_m,
        metavar="M",
        help="vehicle i's home is i * M east of vehicle 0's",
    )
    p.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        metavar="X",
        help="simulated seconds per wall second",
    )
    p.add_argument(
        "--ready-after",
        type=float,
        default=StubConfig.ready_after_s,
        metavar="S",
        help="arming refused for the first S simulated seconds",
    )
    p.add_argument(
        "--home-after",
        type=float,
        default=None,
        metavar="S",
        help="ArduPilot: HOME_POSITION from S s after boot (default 0.4 x --ready-after)",
    )
    p.add_argument(
        "--origin-after",
        type=float,
        default=None,
        metavar="S",
        help="ArduPilot: EKF origin (LOCAL_POSITION_NED, arming) from S s (0.9 x --ready-after)",
    )
    p.add_argument(
        "--wind",
        type=lambda s: _floats(s, 3, "--wind"),
        default=(0.0, 0.0, 0.0),
        metavar="N,E,D",
        help="wind velocity, m/s",
    )
    p.add_argument(
        "--noise", type=float, default=0.0, metavar="M", help="position noise standard deviation, m"
    )
    p.add_argument(
        "--latency", type=float, default=0.0, metavar="S", help="link latency each way, s"
    )
    p.add_argument(
        "--loss", type=float, default=0.0, metavar="P", help="packet loss probability each way"
    )
    p.add_argument(
        "--ideal",
        action="store_true",
        help="fly the ideal first-order lag (tau 0.15 s, gain 1) instead of the autopilot's "
        "measured response",
    )
    p.add_argument(
        "--response",
        type=_response,
        default=None,
        metavar="SPEC",
        help=f"every vehicle flies this response: a preset ({', '.join(PRESETS)}) or "
        "[preset=NAME,]key=value,... with keys gain tau dead_time drag jerk damping "
        "(h./v. prefix: one axis group) drift drift_period noise noise_tau; "
        "default: each personality's measured response",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--signing-key",
        type=_signing_key,
        default=None,
        metavar="HEX",
        help="MAVLink 2 signing key, 64 hex digits (32 bytes); default: no signing",
    )
    return p


def autopilot_list(kind: str, count: int) -> list[str]:
    if kind == "mixed":
        return ["px4" if i % 2 == 0 else "ardupilot" for i in range(count)]
    return [kind] * count


async def run(args: argparse.Namespace) -> None:
    names = autopilot_list(args.autopilot, args.count)
    config = StubConfig(
        autopilot="px4" if names[0] == "px4" else "ardupilot",
        home=args.home,
        spacing_m=args.spacing,
        ready_after_s=args.ready_after,
        home_after_s=args.home_after,
        origin_after_s=args.origin_after,
        time_scale=args.time_scale,
        wind_ned=args.wind,
        position_noise_m=args.noise,
        latency_s=args.latency,
        packet_loss=args.loss,
        seed=args.seed,
        signing_key=args.signing_key,
        ideal=args.ideal,
        response=args.response,
    )
    fleet = StubFleet(
        args.count,
        config,
        base_port=args.base_port,
        gcs_port=args.gcs_port,
        autopilots=names,
        host=args.host,
        first_index=args.first_sysid - 1,
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await fleet.start()
    try:
        for v in fleet.vehicles:
            local = v.local_address
            print(
                f"sysid={v.sysid} autopilot={v.autopilot.name} port={v.destination[1]} "
                f"local={local[0]}:{local[1]}"
                if local
                else "",
                flush=True,
            )
        await stop.wait()
    finally:
        await fleet.stop()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        asyncio.run(run(args))
    except StubConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: cannot open UDP sockets: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
