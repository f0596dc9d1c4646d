""".tlog written by the bridge: readable by pymavlink and mavlogdump.py with every message and
timestamp intact; damaged files are read up to the damage with one clear warning."""

import asyncio
import os
import struct
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import pytest
from fake_clock import JumpingClock
from fake_vehicle import FakeVehicle
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge import Bridge, BridgeConfig, TlogDamaged, TlogWriter, read_tlog
from mavlink_bridge.clock import ManualClock
from mavlink_bridge.tlog import TlogReport

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"


def _frames(n: int) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    out = []
    for i in range(n):
        out.append(mavlink.MAVLink_local_position_ned_message(i, i * 0.5, 0, -1, 0, 0, 0).pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


def _write(path: Path, frames: list[bytes], t0: float = 1_700_000_000.0) -> list[float]:
    times = [t0 + 0.1 * i for i in range(len(frames))]
    with TlogWriter(path) as w:
        for raw, t in zip(frames, times, strict=True):
            w.write(raw, t)
    return times


def test_layout_is_timestamp_then_frame(tmp_path: Path) -> None:
    frames = _frames(3)
    _write(tmp_path / "a.tlog", frames)
    data = (tmp_path / "a.tlog").read_bytes()
    (usec,) = struct.unpack(">Q", data[:8])
    assert usec == 1_700_000_000_000_000
    assert data[8:8 + len(frames[0])] == frames[0]
    assert len(data) == sum(8 + len(f) for f in frames)


def test_round_trip_and_pymavlink_reads_it(tmp_path: Path) -> None:
    frames = _frames(50)
    times = _write(tmp_path / "a.tlog", frames)
    recs = list(read_tlog(tmp_path / "a.tlog"))
    assert [r.raw for r in recs] == frames
    assert [r.t_unix for r in recs] == pytest.approx(times, abs=1e-6)
    assert [r.msg.time_boot_ms for r in recs] == list(range(50))
    conn = mavutil.mavlink_connection(str(tmp_path / "a.tlog"))
    got = []
    while (m := conn.recv_match()) is not None:
        got.append((conn.timestamp, m.time_boot_ms))
    conn.close()
    assert [g[1] for g in got] == list(range(50))
    assert [g[0] for g in got] == pytest.approx(times, abs=1e-5)


def test_writer_flushes_within_a_second(tmp_path: Path) -> None:
    clock = ManualClock()
    w = TlogWriter(tmp_path / "f.tlog", clock=clock)
    w.write(_frames(1)[0], time.time())
    clock.advance(0.5)
    w.flush_if_due()
    assert (tmp_path / "f.tlog").stat().st_size == 0   # buffered: not due yet
    clock.advance(0.55)
    w.flush_if_due()
    # Another process (another reader) sees it before close.
    assert (tmp_path / "f.tlog").stat().st_size > 0
    w.close()


@pytest.mark.parametrize("cut", [3, 8 + 5])
def test_truncated_tail_read_up_to_damage(tmp_path: Path, cut: int) -> None:
    frames = _frames(10)
    _write(tmp_path / "t.tlog", frames)
    data = (tmp_path / "t.tlog").read_bytes()
    (tmp_path / "t.tlog").write_bytes(data[:-(len(frames[-1]) + 8) + cut])
    with pytest.warns(TlogDamaged, match=r"1 place.*9 record.*damaged at byte offset \d+") as w:
        recs = list(read_tlog(tmp_path / "t.tlog"))
    assert len(recs) == 9 and len(w) == 1
    assert str(sum(8 + len(f) for f in frames[:9])) in str(w[0].message)


def test_corrupted_bytes_are_skipped_and_reported(tmp_path: Path) -> None:
    frames = _frames(10)
    _write(tmp_path / "c.tlog", frames)
    data = bytearray((tmp_path / "c.tlog").read_bytes())
    offset_5 = sum(8 + len(f) for f in frames[:5])
    data[offset_5 + 8 + 12] ^= 0xFF   # a payload byte of record 5: bad CRC
    (tmp_path / "c.tlog").write_bytes(bytes(data))
    report = TlogReport()
    recs = list(read_tlog(tmp_path / "c.tlog", report))
    assert len(recs) == 9 and report.records == 9           # all but the damaged one
    assert [r.msg.time_boot_ms for r in recs] == [i for i in range(10) if i != 5]
    assert [(d.offset, d.skipped_bytes) for d in report.damage] == [
        (offset_5 + 8, 8 + len(frames[5]))]
    assert "bad CRC" in report.damage[0].why
    data[offset_5 + 8] = 0x42         # not a start byte any more
    (tmp_path / "c.tlog").write_bytes(bytes(data))
    with pytest.warns(TlogDamaged, match="not a MAVLink start byte"):
        assert len(list(read_tlog(tmp_path / "c.tlog"))) == 9


def test_a_flipped_timestamp_byte_cannot_stall_a_replay(tmp_path: Path) -> None:
    frames = _frames(10)
    _write(tmp_path / "s.tlog", frames)
    data = bytearray((tmp_path / "s.tlog").read_bytes())
    offset_3 = sum(8 + len(f) for f in frames[:3])
    data[offset_3 + 2] ^= 0x10        # the stamp of record 3 jumps ~8.9 years ahead
    (tmp_path / "s.tlog").write_bytes(bytes(data))
    report = TlogReport()
    recs = list(read_tlog(tmp_path / "s.tlog", report))
    assert len(recs) == 9 and "implausible timestamp" in report.damage[0].why
    assert max(r.t_unix for r in recs) - min(r.t_unix for r in recs) < 60


def test_one_flipped_byte_in_a_big_log_loses_one_record(tmp_path: Path) -> None:
    """Issue 11: one byte flipped mid-file; pymavlink reads all but one record, so must we."""
    frames = _frames(5000)
    _write(tmp_path / "b.tlog", frames)
    data = bytearray((tmp_path / "b.tlog").read_bytes())
    data[len(data) // 2] ^= 0x5A
    (tmp_path / "b.tlog").write_bytes(bytes(data))
    report = TlogReport()
    assert len(list(read_tlog(tmp_path / "b.tlog", report))) >= 4999
    assert len(report.damage) == 1 and report.records >= 4999


async def test_bridge_records_in_and_out_and_mavlogdump_reads_it(tmp_path: Path) -> None:
    path = tmp_path / "flight.tlog"
    clock = JumpingClock()
    async with Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), tlog_path=path),
                      clock=clock) as b:
        port = b.links[0].transport.local_address[1]
        fake = await FakeVehicle(2, ("127.0.0.1", port)).open()
        try:
            for i in range(20):
                fake.global_position(47.0 + i * 1e-6, 8.0, 500.0, t_ms=i)
                await asyncio.sleep(0.01)
            await b.wait_for_vehicles(1, 2.0)
            for _ in range(5):
                b.send_acceleration(2, (0.1, 0.0, 0.0))
            clock.jump(1.1)   # the flush interval passes; housekeeping flushes (10 Hz)
            deadline = time.monotonic() + 3.0
            while path.stat().st_size == 0:   # flushed while running
                assert time.monotonic() < deadline, "the running bridge never flushed"
                await asyncio.sleep(0.02)
        finally:
            await fake.close()
    recs = list(read_tlog(path))
    kinds = [r.msg.get_type() for r in recs]
    assert kinds.count("SET_POSITION_TARGET_LOCAL_NED") == 5
    assert kinds.count("GLOBAL_POSITION_INT") >= 15      # those after the bridge started
    assert "COMMAND_LONG" in kinds and "HEARTBEAT" in kinds
    sources = {r.msg.get_srcSystem() for r in recs}
    assert sources == {2, 255}
    ts = [r.t_unix for r in recs]
    assert ts == sorted(ts) and abs(ts[-1] - time.time()) < 10
    # pymavlink's own reader sees every record, in order, with the same timestamps.
    conn = mavutil.mavlink_connection(str(path))
    theirs = []
    while (m := conn.recv_match()) is not None:
        theirs.append((m.get_type(), conn.timestamp, bytes(m.get_msgbuf())))
    conn.close()
    assert [t[0] for t in theirs] == kinds
    assert [t[1] for t in theirs] == pytest.approx(ts, abs=1e-5)
    assert [t[2] for t in theirs] == [r.raw for r in recs]
    # mavlogdump.py prints every record, in order, stamped with the record's own timestamp
    # (to the centisecond), source and sequence number.
    proc = await asyncio.create_subprocess_exec(
        sys.executable, str(MAVLOGDUMP), "--show-source", "--show-seq", str(path),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    stdout, stderr = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode == 0, stderr.decode()
    lines = [ln for ln in stdout.decode().splitlines() if ln.strip()]
    assert len(lines) == len(recs)
    for ln, r in zip(lines, recs, strict=True):
        stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(r.t_unix))
        assert ln.startswith(f"{stamp}.{int(r.t_unix * 100.0) % 100:02d}: {r.msg.get_type()} "), ln
        assert ln.endswith(f" srcSystem={r.msg.get_srcSystem()} srcComponent="
                           f"{r.msg.get_srcComponent()} seq={r.msg.get_seq()}"), ln
    assert sum("type_mask : 3135" in ln for ln in lines) == 5


async def test_replay_plays_past_damage(tmp_path: Path, caplog) -> None:
    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    frames = []
    for i in range(200):
        msg = (mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 4, 3) if i % 10 == 0 else
               mavlink.MAVLink_global_position_int_message(i, 473977420 + 10 * i, 85455940,
                                                           498000, 10000, 0, 0, 0, 0))
        frames.append(bytes(msg.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    path = tmp_path / "d.tlog"
    _write(path, frames, t0=1_700_000_000.0)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x5A
    path.write_bytes(bytes(data))
    async with Bridge(BridgeConfig(links=(f"replay://{path}?speed=20",))) as b:
        player = b.replay
        await asyncio.wait_for(player.finished.wait(), 20)
        await asyncio.sleep(0.05)
        last = b.vehicles[3].lat
    assert last == pytest.approx((473977420 + 10 * 199) * 1e-7)
    assert player.report.records >= 199 and len(player.report.damage) == 1
    assert "playing past the damage" in caplog.text
