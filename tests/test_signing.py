"""Signing key files in the layouts PX4, MAVProxy and a hex editor produce."""

import hashlib

import pytest

from mavlink_bridge.signing import (
    SigningKeyError,
    key_from_passphrase,
    parse_signing_key,
    read_signing_key,
)

KEY = bytes(range(1, 33))


def test_raw_px4_and_hex_layouts_give_the_key() -> None:
    assert parse_signing_key(KEY) == KEY
    assert parse_signing_key(KEY + (1234).to_bytes(8, "little")) == KEY   # PX4's 40 bytes
    assert parse_signing_key((KEY.hex() + "\n").encode()) == KEY


def test_mavproxy_passphrase_is_sha256() -> None:
    assert key_from_passphrase("secret") == hashlib.sha256(b"secret").digest()


@pytest.mark.parametrize("data, why", [(b"short", "5 bytes"), (bytes(32), "all zeros"),
                                       (b"z" * 64, "64 bytes")])
def test_bad_keys_say_why(data: bytes, why: str) -> None:
    with pytest.raises(SigningKeyError, match=why):
        parse_signing_key(data, "k.bin")


def test_file_must_be_private(tmp_path) -> None:
    p = tmp_path / "k.bin"
    p.write_bytes(KEY)
    p.chmod(0o600)
    assert read_signing_key(p) == KEY
    p.chmod(0o640)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        read_signing_key(p)
    with pytest.raises(SigningKeyError, match="cannot read"):
        read_signing_key(tmp_path / "missing.bin")
