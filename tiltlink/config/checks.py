"""The checks a setting's value passes: ranges, text, hosts, connection strings, files; one clear message each."""

from __future__ import annotations

import ipaddress
import os
import re
import stat
from typing import Any

from tiltlink.errors import ConfigError

_SHOWN_CHARS = 120  # an error quotes at most this much of a value (a 1 MB string is not echoed whole)


def shown(value: Any) -> str:
    """repr(value) for an error message, cut to _SHOWN_CHARS."""
    try:
        text = repr(value)
    except RecursionError:  # a list nested too deep to print
        text = f"<{type(value).__name__} nested too deep to show>"
    return text if len(text) <= _SHOWN_CHARS else text[: _SHOWN_CHARS - 5] + "[...]"


def check(ok: bool, key: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"{key} = {shown(value)}: {allowed}")


def check_in(key: str, value: float, lo: float, hi: float, unit: str = "", *, off: bool = False) -> None:
    """value in [lo, hi] (or exactly 0 when ``off``: the setting's "0: off"), with a message saying so."""
    unit_text = f" {unit}" if unit else ""
    allowed = f"must be 0 (off) or in [{lo:g}, {hi:g}]{unit_text}" if off else f"must be in [{lo:g}, {hi:g}]{unit_text}"
    check((off and value == 0) or lo <= value <= hi, key, value, allowed)


def check_all_in(key: str, values: tuple[float, ...], lo: float, hi: float, unit: str = "") -> None:
    """Every element of a list setting in [lo, hi]."""
    unit_text = f" {unit}" if unit else ""
    check(all(lo <= v <= hi for v in values), key, list(values), f"every value must be in [{lo:g}, {hi:g}]{unit_text}")


MAX_TEXT_CHARS = 4096  # a setting's string (a path: Linux PATH_MAX) is at most this long


def check_text(key: str, value: str) -> None:
    """A string setting: no control characters (a NUL cuts a path short in the C library), bounded length.

    The message never quotes the value (it may be the signing key)."""
    if len(value) > MAX_TEXT_CHARS:
        raise ConfigError(f"{key}: must be at most {MAX_TEXT_CHARS} characters, not {len(value)}")
    for position, char in enumerate(value, start=1):
        if ord(char) < 0x20 or 0x7F <= ord(char) < 0xA0:
            raise ConfigError(f"{key}: must not contain control characters (U+{ord(char):04X} at character {position})")


_LABEL = r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOSTNAME = re.compile(rf"{_LABEL}(\.{_LABEL})*\.?")


def _is_host(text: str) -> bool:
    """An IPv4/IPv6 address or a DNS host name (RFC 1123)."""
    try:
        ipaddress.ip_address(text)
        return True
    except ValueError:
        return len(text) <= 253 and _HOSTNAME.fullmatch(text) is not None


def check_host(key: str, value: str) -> None:
    check(_is_host(value), key, value, "must be an IP address or a host name, e.g. '127.0.0.1' or '0.0.0.0'")


CONNECT_SCHEMES = ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin")
_CONNECT_FORMS = (
    "must be udpin:HOST:PORT, udpout:HOST:PORT, udpbcast:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT "
    "(port 1-65535) or a serial device /dev/...[,BAUD]"
)


def check_connect(key: str, connect: str) -> None:
    """A MAVLink connection string tiltlink can open: a known scheme with a host and a port in 1..65535,
    or a serial device path with an optional baud rate. Syntax only: see ``check_connect_target``."""
    check_text(key, connect)
    if connect.startswith("/"):
        device, sep, baud = connect.rpartition(",")
        if not sep:
            device = connect
        elif not (baud.isdigit() and 50 <= int(baud) <= 10_000_000):
            check(False, key, connect, f"baud rate {baud!r} of {device} must be an integer in 50..10000000")
        check(device not in ("/", ""), key, connect, _CONNECT_FORMS)
        return
    scheme, _, rest = connect.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in CONNECT_SCHEMES or not _is_host(host):
        check(False, key, connect, _CONNECT_FORMS)
    check(port.isdigit() and 1 <= int(port) <= 65535, key, connect, f"port {port!r} must be an integer in 1..65535")


def check_connect_target(key: str, connect: str) -> None:
    """A serial-device connection string must not name something that exists and is not a device
    (a log file, a folder, a FIFO): pymavlink would read a regular file as a flight log."""
    if not connect.startswith("/"):
        return
    device = connect.rpartition(",")[0] if "," in connect else connect
    try:
        info = os.stat(device)
    except OSError:
        return  # missing: the output waits for it (a USB adapter plugged in later)
    if not stat.S_ISCHR(info.st_mode):
        raise ConfigError(f"{key} = {shown(connect)}: {device} is {_file_kind(info.st_mode)}, not a serial device")


def _file_kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISREG, "a regular file"),
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def check_regular_file(where: str, path: str | os.PathLike[str]) -> os.stat_result:
    """Stats a file the config names that tiltlink reads, before opening it: only a regular file will
    do (a FIFO would block the open forever, a device could be a serial port that resets its board).

    Returns the stat result; raises ConfigError (naming ``where``) when it is missing or not a regular file.
    """
    try:
        info = os.stat(path)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot open: {exc.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError(f"{where}: {_file_kind(info.st_mode)}, not a regular file")
    return info


def check_backoff(key: str, min_s: float, max_s: float) -> None:
    """A reconnect backoff: reconnect_min_s in (0, 60], reconnect_max_s in [reconnect_min_s, 60]."""
    check_in(f"{key}.reconnect_min_s", min_s, 0.01, 60, "s")
    check(min_s <= max_s <= 60, f"{key}.reconnect_max_s", max_s, "must be in [reconnect_min_s, 60] s")


__all__ = [
    "CONNECT_SCHEMES",
    "MAX_TEXT_CHARS",
    "check",
    "check_all_in",
    "check_backoff",
    "check_connect",
    "check_connect_target",
    "check_host",
    "check_in",
    "check_regular_file",
    "check_text",
    "shown",
]
