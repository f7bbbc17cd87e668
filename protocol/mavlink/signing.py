"""MAVLink 2 message signing: the 32-byte secret, loading it from a file, arming a codec.

A key file holds the 32-byte secret either raw (exactly 32 bytes) or as 64 hexadecimal
digits (surrounding whitespace allowed).  Make one with::

    python -c "import secrets; print(secrets.token_hex(32))" > gimbal.key

With a key set on a ``MAVLink`` codec object every frame it packs is signed (link id,
48-bit timestamp in 10 us since 2015-01-01, SHA-256 signature) and every frame it decodes
must carry a valid signature from the same key with a timestamp newer than the last one of
its stream (pymavlink's ``check_signature``); unsigned, wrongly signed and replayed frames
raise, and :class:`protocol.mavlink.codec.MavParser` drops and counts them.
"""

from __future__ import annotations

import os
import string
import time

KEY_BYTES = 32
_EPOCH_2015_S = 1420070400


def parse_signing_key(data: bytes, *, source: str = "signing key") -> bytes:
    """The 32-byte secret from raw bytes or 64 hex digits; ValueError naming ``source``."""
    if len(data) == KEY_BYTES:
        return bytes(data)
    text = data.strip()
    if len(text) == 2 * KEY_BYTES and all(chr(c) in string.hexdigits for c in text):
        return bytes.fromhex(text.decode("ascii"))
    raise ValueError(f"{source}: a MAVLink signing key is {KEY_BYTES} bytes, raw or as "
                     f"{2 * KEY_BYTES} hex digits (got {len(data)} bytes)")


def load_signing_key(path: str | os.PathLike) -> bytes:
    """Read a key file (raw 32 bytes or 64 hex digits); ValueError with the file's name."""
    try:
        with open(path, "rb") as f:
            data = f.read(4 * KEY_BYTES + 1)
    except OSError as exc:
        raise ValueError(f"{os.fspath(path)}: cannot read the signing key: {exc.strerror}") from None
    return parse_signing_key(data, source=os.fspath(path))


def signing_timestamp() -> int:
    """Now in MAVLink signing units: 10 us since 2015-01-01 00:00 UTC."""
    return int((max(time.time(), _EPOCH_2015_S) - _EPOCH_2015_S) * 100_000)


def setup_signing(mav, key: bytes, *, link_id: int = 0) -> None:
    """Arm a pymavlink ``MAVLink`` object as ``mavutil``'s ``setup_signing`` does: sign what it
    packs, accept only correctly signed frames (no unsigned exceptions)."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a MAVLink signing key is {KEY_BYTES} bytes, got {len(key)}")
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = True
    mav.signing.allow_unsigned_callback = _refuse_unsigned  # also makes reject_count count them
    mav.signing.link_id = link_id & 0xFF
    mav.signing.timestamp = signing_timestamp()


def _refuse_unsigned(_mav, _msg_id: int) -> bool:
    return False


_default_key: bytes | None = None


def default_signing_key() -> bytes | None:
    """The key MAVLink links of this process use when none is passed (set by ``kardan gui``)."""
    return _default_key


def set_default_signing_key(key: bytes | None) -> None:
    global _default_key
    if key is not None and len(key) != KEY_BYTES:
        raise ValueError(f"a MAVLink signing key is {KEY_BYTES} bytes, got {len(key)}")
    _default_key = key
