"""sim_sitl_stub.params and the PARAM protocol over UDP (PX4 bytewise, ArduPilot C-cast)."""

import contextlib
import struct
from collections.abc import AsyncIterator

import pytest

from sim_sitl_stub import StubConfig, StubFleet, free_udp_base_port
from sim_sitl_stub.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    Param,
    ParamError,
    ParamTable,
)
from sim_sitl_stub.testing import GcsLink

pytestmark = pytest.mark.timeout(60)


@contextlib.asynccontextmanager
async def vehicle(autopilot: str, count: int = 1) -> AsyncIterator[tuple[StubFleet, GcsLink]]:
    port = free_udp_base_port(count)
    gcs = GcsLink(port + count - 1)
    try:
        config = StubConfig(autopilot=autopilot, ready_after_s=0.0)  # type: ignore[arg-type]
        async with StubFleet(count, config, base_port=port) as fleet:
            await gcs.recv("HEARTBEAT")
            yield fleet, gcs
    finally:
        gcs.close()


def as_int_bytewise(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


def test_table_encodes_ints_bytewise_or_by_cast() -> None:
    params = [
        Param("A_INT", 3.0, MAV_PARAM_TYPE_INT32, 0, 10),
        Param("B_F", 0.5, MAV_PARAM_TYPE_REAL32),
    ]
    bytewise, cast = (
        ParamTable(params, "bytewise"),
        ParamTable(
            [Param(p.name, p.value, p.param_type, p.minimum, p.maximum) for p in params], "c_cast"
        ),
    )
    assert as_int_bytewise(bytewise.wire_value(bytewise.by_name("A_INT"))) == 3
    assert cast.wire_value(cast.by_name("A_INT")) == 3.0
    assert bytewise.wire_value(bytewise.by_name("B_F")) == 0.5
    wire = struct.unpack("<f", struct.pack("<i", 7))[0]
    assert bytewise.set_from_wire("A_INT", wire, MAV_PARAM_TYPE_INT32).value == 7.0
    assert cast.set_from_wire("A_INT", 7.0, MAV_PARAM_TYPE_INT32).value == 7.0
    with pytest.raises(ParamError, match="A_INT"):
        bytewise.set("A_INT", 11)
    with pytest.raises(ParamError, match="NOPE"):
        bytewise.by_name("NOPE")
    with pytest.raises(ParamError, match="index 5"):
        bytewise.by_index(5)
    with pytest.raises(ParamError, match="longer than 16"):
        ParamTable([Param("X" * 17, 0.0, MAV_PARAM_TYPE_REAL32)], "c_cast")


@pytest.mark.parametrize(
    ("autopilot", "sysid_param", "timeout_param"),
    [("px4", "MAV_SYS_ID", "COM_OF_LOSS_T"), ("ardupilot", "SYSID_THISMAV", "GUID_TIMEOUT")],
)
async def test_param_list_read_set_round_trip(
    autopilot: str, sysid_param: str, timeout_param: str
) -> None:
    async with vehicle(autopilot, count=2) as (fleet, gcs):
        sysid = 2  # the GCS listens on vehicle 1's port
        table = fleet.vehicles[1].autopilot.params
        mark = gcs.mark()
        gcs.conn.mav.param_request_list_send(sysid, 1)
        values = {}
        while len(values) < len(table):
            m = await gcs.recv("PARAM_VALUE", since=mark)
            mark = gcs.history.index(next(h for h in gcs.history if h[1] is m)) + 1
            assert m.param_count == len(table)
            values[m.param_id] = m
        assert {sysid_param, timeout_param} <= values.keys()
        raw = values[sysid_param].param_value
        decoded = as_int_bytewise(raw) if autopilot == "px4" else raw
        assert decoded == sysid

        mark = gcs.mark()
        gcs.conn.mav.param_set_send(sysid, 1, timeout_param.encode(), 2.5, MAV_PARAM_TYPE_REAL32)
        echo = await gcs.recv("PARAM_VALUE", lambda m: m.param_id == timeout_param, since=mark)
        assert echo.param_value == 2.5
        assert table.get(timeout_param) == 2.5

        mark = gcs.mark()
        gcs.conn.mav.param_request_read_send(sysid, 1, timeout_param.encode(), -1)
        read = await gcs.recv("PARAM_VALUE", since=mark)
        assert (read.param_id, read.param_value) == (timeout_param, 2.5)
        index = table.index_of(timeout_param)
        mark = gcs.mark()
        gcs.conn.mav.param_request_read_send(sysid, 1, b"", index)
        read = await gcs.recv("PARAM_VALUE", since=mark)
        assert (read.param_id, read.param_index) == (timeout_param, index)

        # Out of range: rejected, the unchanged value is echoed and a STATUSTEXT says why.
        mark = gcs.mark()
        gcs.conn.mav.param_set_send(sysid, 1, timeout_param.encode(), 999.0, MAV_PARAM_TYPE_REAL32)
        echo = await gcs.recv("PARAM_VALUE", since=mark)
        assert echo.param_value == 2.5
        assert timeout_param in (await gcs.recv("STATUSTEXT", since=mark)).text


async def test_param_set_changes_behaviour_offboard_loss_time() -> None:
    async with vehicle("px4") as (fleet, gcs):
        mark = gcs.mark()
        gcs.conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.3, MAV_PARAM_TYPE_REAL32)
        await gcs.recv("PARAM_VALUE", since=mark)
        for _ in range(12):
            gcs.send_accel(1, (0.0, 0.0, 0.0))
            last = fleet.time
            await fleet.sleep(0.05)
        assert (await gcs.command(1, 176, 1, 6)).result == 0
        switched = await fleet.wait_until(lambda: fleet.vehicles[0].state.mode != "OFFBOARD", 2.0)
        assert 0.3 <= switched - last < 0.55  # the new COM_OF_LOSS_T, not the default 1 s


async def test_unknown_param_gets_no_answer() -> None:
    async with vehicle("ardupilot") as (_, gcs):
        gcs.conn.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
        gcs.conn.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, MAV_PARAM_TYPE_REAL32)
        msgs = await gcs.collect(0.4)
        assert not any(m.get_type() == "PARAM_VALUE" for m in msgs)
