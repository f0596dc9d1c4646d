"""MAVLink 2 signing keys from files, in the layouts the autopilots and tools already use.

Accepted (the error names the file and says which were expected):

- 32 raw bytes: the secret key itself;
- 40 bytes: PX4's ``/mavlink/mavlink-signing-key.bin`` on the SD card (key, then the 8-byte
  initial timestamp, which the GCS does not need);
- text: 64 hex digits (whitespace around them ignored), as printed by
  ``python -c "import secrets; print(secrets.token_hex(32))"``.

MAVProxy's ``signing setup PASSPHRASE`` uses SHA-256 of the passphrase as the key;
:func:`key_from_passphrase` gives the same bytes (docs/service.md shows both ways).
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

KEY_LEN = 32
PX4_KEY_FILE_LEN = 40


class SigningKeyError(ValueError):
    """A signing key file that cannot be used (the message names the file and why)."""


def key_from_passphrase(passphrase: str) -> bytes:
    """The key MAVProxy's ``signing setup PASSPHRASE`` installs: SHA-256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_signing_key(data: bytes, source: str = "signing key") -> bytes:
    """The 32-byte key in ``data`` (raw, PX4's 40-byte layout, or 64 hex digits)."""
    text = data.strip()
    if len(text) == 2 * KEY_LEN and all(chr(c) in "0123456789abcdefABCDEF" for c in text):
        return bytes.fromhex(text.decode("ascii"))
    if len(data) == KEY_LEN:
        key = bytes(data)
    elif len(data) == PX4_KEY_FILE_LEN:
        key = bytes(data[:KEY_LEN])
    else:
        raise SigningKeyError(f"{source}: {len(data)} bytes; expected 32 raw bytes, PX4's "
                              "40-byte mavlink-signing-key.bin, or 64 hex digits")
    if key == bytes(KEY_LEN):
        raise SigningKeyError(f"{source}: the key is all zeros (that disables signing)")
    return key


def read_signing_key(path: str | Path) -> bytes:
    """Read and check a key file; refuses one other users may read (it is a secret)."""
    p = Path(path)
    try:
        data = p.read_bytes()
        mode = p.stat().st_mode
    except OSError as exc:
        raise SigningKeyError(f"{p}: cannot read the signing key: {exc.strerror or exc}") from exc
    if os.name == "posix" and mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningKeyError(f"{p}: the signing key is readable by other users "
                              f"(mode {stat.S_IMODE(mode):o}); chmod 600 it")
    return parse_signing_key(data, str(p))
