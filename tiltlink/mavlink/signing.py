"""MAVLink 2 message signing: the key and the timestamp (MAVLink "Message Signing" spec; no pymavlink here).

The key is 32 bytes, given as 64 hexadecimal digits, either inline (``[mavlink] signing_key``) or
in a file (``[mavlink] signing_key_file``) that only its owner may read (mode 0600 or 0400, like
an ssh key). The ground station's key must be the same 32 bytes. MAVProxy's ``signing setup
PASSPHRASE`` and Mission Planner both use SHA-256 of the passphrase as the key, so the hex digits
for a passphrase are ``printf '%s' PASSPHRASE | sha256sum``.

The key is never written to a log, a STATUSTEXT or an exception message: errors say what is wrong
with it (length, a non-hex character and where) without quoting it.

The signing timestamp is in units of 10 µs since 2015-01-01 00:00:00 UTC (48 bits on the wire).
"""

from __future__ import annotations

import os
import stat
import time

from tiltlink.config import check_regular_file
from tiltlink.errors import ConfigError

SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z, the MAVLink signing epoch
KEY_BYTES = 32
KEY_HEX_DIGITS = 2 * KEY_BYTES
_MAX_KEY_FILE_BYTES = 4096  # a key file is 64 digits and a newline; anything much bigger is the wrong file


def signing_timestamp(unix_ns: int) -> int:
    """MAVLink 2 signing timestamp for a wall-clock time: (unix_ns - 2015-01-01) // 10 µs, >= 0."""
    return max(0, (unix_ns - SIGNING_EPOCH_UNIX_S * 1_000_000_000) // 10_000)


def signing_timestamp_now() -> int:
    """The signing timestamp of the wall clock now (time.time_ns())."""
    return signing_timestamp(time.time_ns())


def key_text_error(text: str) -> str | None:
    """Why ``text`` is not a signing key (64 hex digits), or None when it is one. Never quotes it."""
    digits = text.strip()
    if len(digits) != KEY_HEX_DIGITS:
        return f"must be {KEY_HEX_DIGITS} hexadecimal digits (a {KEY_BYTES}-byte key), not {len(digits)} characters"
    for position, char in enumerate(digits, start=1):
        if char not in "0123456789abcdefABCDEF":
            return f"must be {KEY_HEX_DIGITS} hexadecimal digits: character {position} is not one"
    return None


def check_key_settings(key: str, signing_key: str, signing_key_file: str) -> None:
    """Config validation of [mavlink] signing_key / signing_key_file (the file itself is read at start)."""
    if signing_key and signing_key_file:
        raise ConfigError(f"{key}.signing_key and {key}.signing_key_file are both set: give the key one way only")
    if signing_key:
        reason = key_text_error(signing_key)
        if reason is not None:
            raise ConfigError(f"{key}.signing_key: {reason}")


def load_signing_key(signing_key: str, signing_key_file: str, key: str = "[mavlink]") -> bytes | None:
    """The 32-byte signing key from the settings, or None when signing is off (both empty).

    Raises ConfigError (one line, naming the key or the file, never quoting the key) when the key is
    malformed, both are set, or the file cannot be read, is not a regular file, or is readable,
    writable or executable by its group or others (it must be mode 0600 or 0400).
    """
    check_key_settings(key, signing_key, signing_key_file)
    if signing_key:
        return bytes.fromhex(signing_key.strip())
    if not signing_key_file:
        return None
    where = f"{key}.signing_key_file = {signing_key_file!r}"
    check_regular_file(where, signing_key_file)  # a FIFO would block the open below forever
    try:  # non-blocking: should the name be swapped for a FIFO after the stat, the open still returns
        fd = os.open(signing_key_file, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise ConfigError(f"{where}: cannot open: {exc.strerror}") from None
    try:
        info = os.fstat(fd)  # the file opened, not whatever the name points to by now
        if not stat.S_ISREG(info.st_mode):
            raise ConfigError(f"{where}: not a regular file")
        mode = stat.S_IMODE(info.st_mode)
        if mode & 0o077:
            raise ConfigError(
                f"{where}: mode {mode:04o} lets its group or others at the key; it must be 0600 or 0400 "
                f"(chmod 600 {signing_key_file})"
            )
        data = os.read(fd, _MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)
    if len(data) > _MAX_KEY_FILE_BYTES:
        raise ConfigError(f"{where}: too big for a key file (a key is {KEY_HEX_DIGITS} hexadecimal digits)")
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise ConfigError(f"{where}: must hold {KEY_HEX_DIGITS} hexadecimal digits (not text)") from None
    reason = key_text_error(text)
    if reason is not None:
        raise ConfigError(f"{where}: the file {reason}")
    return bytes.fromhex(text.strip())


__all__ = [
    "KEY_BYTES",
    "SIGNING_EPOCH_UNIX_S",
    "check_key_settings",
    "key_text_error",
    "load_signing_key",
    "signing_timestamp",
    "signing_timestamp_now",
]
