"""tests/ports.py: per-worker port blocks below the ephemeral range, handed out once, probed."""

import socket
from pathlib import Path

import ports
import pytest

from sim_sitl_stub import fleet, free_udp_base_port

EPHEMERAL = (32_768, 60_999)


def test_the_workers_blocks_are_disjoint_and_below_the_ephemeral_range() -> None:
    for count in (1, 2, 4, 8):
        blocks = [ports.worker_block(i, count, EPHEMERAL) for i in range(count)]
        for i, block in enumerate(blocks):
            assert len(block) >= ports.MIN_BLOCK
            assert block.start >= ports.FIRST_PORT and block.stop <= EPHEMERAL[0]
            for other in blocks[i + 1:]:
                assert set(block).isdisjoint(other)


def test_no_gap_below_the_ephemeral_range_takes_the_ports_above_it() -> None:
    block = ports.worker_block(1, 2, (20_050, 50_000))
    assert block.start > 50_000 and block.stop <= 65_536


def test_the_worker_is_read_from_the_xdist_environment() -> None:
    env = {"PYTEST_XDIST_WORKER": "gw1", "PYTEST_XDIST_WORKER_COUNT": "2"}
    assert ports.worker_index(env) == (1, 2)
    assert ports.worker_index({}) == (0, 1)          # a serial run: "master"


def test_the_ephemeral_range_is_read_from_proc(tmp_path: Path) -> None:
    path = tmp_path / "range"
    path.write_text("40000\t50000\n")
    assert ports.ephemeral_range(path) == (40_000, 50_000)
    assert ports.ephemeral_range(tmp_path / "absent") == ports.DEFAULT_EPHEMERAL


def _free_block(size: int) -> range:
    """``size`` ports of this worker's block that nothing holds now (the allocator under test
    hands them out; the session's own allocator might later hand them out again, probed)."""
    base = ports.free_ports(size)
    return range(base, base + size)


def test_ports_are_handed_out_once_each_in_order() -> None:
    alloc = ports.PortAllocator(_free_block(12))
    got = [alloc.run(1) for _ in range(3)] + [alloc.run(4)]
    assert got == [alloc.block.start + i for i in (0, 1, 2, 3)]
    assert alloc.run(1) == alloc.block.start + 7


@pytest.mark.parametrize("kind", [socket.SOCK_DGRAM, socket.SOCK_STREAM])
def test_a_port_another_program_holds_is_skipped_and_a_run_goes_past_it(kind: int) -> None:
    block = _free_block(10)
    with socket.socket(socket.AF_INET, kind) as busy:
        busy.bind(("127.0.0.1", block.start + 2))
        alloc = ports.PortAllocator(block)
        assert alloc.run(3) == block.start + 3          # 0, 1 and the busy 2 do not make a run
        assert alloc.run(1) == block.start + 6


def test_the_block_wraps_around_and_says_when_it_has_no_run_left() -> None:
    block = _free_block(6)
    alloc = ports.PortAllocator(block, start=block.start + 4)
    assert alloc.run(3) == block.start                  # 4, 5 are too few: start over
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b:
        a.bind(("127.0.0.1", block.start + 1))
        b.bind(("127.0.0.1", block.start + 3))      # no three in a row left anywhere
        with pytest.raises(OSError, match="no 3 consecutive free ports"):
            alloc.run(3)
    with pytest.raises(ValueError, match="count=7"):
        alloc.run(7)


def test_the_stub_helper_takes_its_ports_from_this_worker_block() -> None:
    index, count = ports.worker_index()
    block = ports.worker_block(index, count, ports.ephemeral_range())
    base = free_udp_base_port(3)
    assert fleet._port_source is ports.free_udp_base_port
    assert base in block and base + 2 in block
    assert free_udp_base_port(1) not in range(base, base + 3)
