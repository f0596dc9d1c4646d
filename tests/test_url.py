"""Link URL parsing: good URLs give typed fields, bad ones raise errors naming the bad part."""

import pytest

from mavlink_bridge import LinkURLError, parse_link_url


@pytest.mark.parametrize(("url", "kind", "host", "port"), [
    ("udpin://0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
    ("udpout://127.0.0.1:14540", "udpout", "127.0.0.1", 14540),
    ("tcp://localhost:5760", "tcp", "localhost", 5760),
    ("tcp://sitl-host.lan:5770", "tcp", "sitl-host.lan", 5770),
    ("udpin://[::1]:14551", "udpin", "::1", 14551),
    ("UDPIN://127.0.0.1:0", "udpin", "127.0.0.1", 0),
])
def test_network_urls(url: str, kind: str, host: str, port: int) -> None:
    u = parse_link_url(url)
    assert (u.kind, u.host, u.port) == (kind, host, port)
    assert u.name == url


def test_serial_and_replay_urls() -> None:
    s = parse_link_url("serial:///dev/ttyACM0?baud=921600")
    assert (s.kind, s.path, s.baud) == ("serial", "/dev/ttyACM0", 921600)
    assert parse_link_url("serial:///dev/ttyUSB1").baud == 57600


def test_mavsdk_serial_form_with_baud_after_the_device() -> None:
    s = parse_link_url("serial:///dev/ttyACM0:57600")
    assert (s.kind, s.path, s.baud) == ("serial", "/dev/ttyACM0", 57600)
    s = parse_link_url("serial:///dev/serial/by-id/usb-3DR:115200?baud=115200")
    assert (s.path, s.baud) == ("/dev/serial/by-id/usb-3DR", 115200)
    with pytest.raises(LinkURLError, match="baud given twice"):
        parse_link_url("serial:///dev/ttyACM0:57600?baud=921600")
    r = parse_link_url("replay:///tmp/flight.tlog?speed=4")
    assert (r.kind, r.path, r.speed) == ("replay", "/tmp/flight.tlog", 4.0)
    assert parse_link_url("replay:///tmp/x.tlog").speed == 1.0


@pytest.mark.parametrize(("url", "names"), [
    ("", "non-empty"),
    ("127.0.0.1:14550", "missing scheme"),
    ("udp://127.0.0.1:14550", "unknown scheme 'udp'"),
    ("udpin://127.0.0.1", "missing ':PORT'"),
    ("udpin://:14550", "missing host"),
    ("udpin://127.0.0.1:abc", "port 'abc'"),
    ("udpin://127.0.0.1:70000", "port 70000"),
    ("udpout://127.0.0.1:0", "port 0"),
    ("tcp://bad_host!:5760", "host 'bad_host!'"),
    ("tcp://127.0.0.1:5760/x", "unexpected path '/x'"),
    ("udpin://127.0.0.1:14550?baud=5", "unknown option 'baud'"),
    ("serial://dev/ttyACM0", "three slashes"),
    ("serial:///dev/ttyACM0?baud=fast", "baud 'fast'"),
    ("serial:///dev/ttyACM0?baud=0", "baud '0'"),
    ("serial:///dev/ttyACM0?speed=2", "unknown option 'speed'"),
    ("replay:///x.tlog?speed=-1", "speed '-1'"),
    ("replay:///x.tlog?speed=inf", "speed 'inf'"),
    ("replay:///x.tlog?speed=quick", "speed 'quick'"),
    ("replay://", "missing path"),
])
def test_bad_urls_name_the_problem(url: str, names: str) -> None:
    with pytest.raises(LinkURLError, match=None) as info:
        parse_link_url(url)
    assert names in str(info.value)
    assert isinstance(info.value, ValueError)
