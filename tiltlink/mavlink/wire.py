"""MAVLink 2 on the wire: the packer and parser (signed or not), per-tick messages packed fast, STATUSTEXT bytes.

**MAVLink 2 always.** pymavlink picks the wire version from ``os.environ["MAVLINK20"]``; the link
(tiltlink/mavlink/link.py) gives every connection the ``dialects.v20.common.MAVLink`` made here
instead. **Signing** (docs/design.md §7) when a key is set (tiltlink/mavlink/signing.py reads it):
every message sent is signed (link id 0, timestamp never behind the wall clock, +1 per message),
and a message received counts only when signed with that key, newer than its stream's last one
(``SigningMAVLink``). The key is never logged.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.mavlink.signing import signing_timestamp_now

STATUSTEXT_MAX_BYTES = 50  # STATUSTEXT.text is char[50], not NUL-terminated when full
STATUSTEXT_PREFIX = "tiltlink: "

_UINT32_MAX = 2**32 - 1


def _fit_utf8(text: str, max_bytes: int) -> bytes:
    """UTF-8 bytes of text, cut to at most max_bytes without splitting a character."""
    data = text.encode("utf-8")
    if len(data) <= max_bytes:
        return data
    return data[:max_bytes].decode("utf-8", errors="ignore").encode("utf-8")


def statustext_bytes(text: str) -> bytes:
    """The STATUSTEXT payload for text: whitespace collapsed, prefixed when that fits, <= 50 bytes UTF-8."""
    clean = " ".join(text.replace("\x00", " ").split())
    prefixed = STATUSTEXT_PREFIX + clean
    if len(prefixed.encode("utf-8")) <= STATUSTEXT_MAX_BYTES:
        return prefixed.encode("utf-8")
    return _fit_utf8(clean, STATUSTEXT_MAX_BYTES)


def time_boot_ms(t_mono_ns: np.ndarray, epoch_ns: int) -> np.ndarray:
    """MAVLink time_boot_ms: (t - epoch) // 1 ms, clamped to uint32 (0 .. 2**32 - 1)."""
    elapsed_ms = (np.asarray(t_mono_ns, dtype=np.int64) - np.int64(epoch_ns)) // 1_000_000
    return np.clip(elapsed_ms, 0, _UINT32_MAX)


def boot_ms(t_mono_ns: int, epoch_ns: int) -> int:
    """time_boot_ms of one tick, in Python ints (the same floor division and clamp)."""
    return min(max((t_mono_ns - epoch_ns) // 1_000_000, 0), _UINT32_MAX)


_V2_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink_header.pack for MAVLink 2
_CRC = struct.Struct("<H")


# Per tick message class: (payload packer, message id low 16 bits, high 8 bits, crc_extra as one byte).
_WIRE = {
    cls: (cls.unpacker.pack, cls.id & 0xFFFF, cls.id >> 16, bytes((cls.crc_extra,)))
    for cls in (
        mavlink2.MAVLink_attitude_message,
        mavlink2.MAVLink_attitude_quaternion_message,
        mavlink2.MAVLink_named_value_float_message,
    )
}
_MCRF4XX = getattr(mavlink2, "mcrf4xx", None)  # the fastcrc function pymavlink's x25crc uses, when installed


def _crc_x25(data: bytes, crc_extra: bytes) -> int:
    """pymavlink's x25crc over data, then over crc_extra."""
    if _MCRF4XX is not None:
        return _MCRF4XX(crc_extra, _MCRF4XX(data, 0xFFFF))
    crc = mavlink2.x25crc(data)
    crc.accumulate(crc_extra)
    return crc.crc


class TickMessage:
    """A per-tick message whose pack() gives the bytes pymavlink's does, with fewer Python calls.

    pymavlink builds a message, a header object and a bytearray for every message (most of the
    ~10 us each costs here). This packs the payload with the message class's own struct (fields
    in wire order), trims trailing zero bytes as MAVLink 2 does (at least one kept), and takes
    pymavlink's CRC (``x25crc`` over header and payload, then the class's crc_extra). A signed
    link packs through pymavlink, which adds the signature. ``args`` are the class's constructor
    arguments, ``wire`` its payload values in wire order (when they differ).
    """

    __slots__ = ("_cls", "_args", "_wire")

    def __init__(self, cls: type, args: tuple, wire: tuple | None = None) -> None:
        self._cls, self._args, self._wire = cls, args, args if wire is None else wire

    def get_type(self) -> str:
        return self._cls.msgname

    def pack(self, mav: mavlink2.MAVLink) -> bytes:
        cls = self._cls
        if mav.signing.sign_outgoing:
            return cls(*self._args).pack(mav)
        pack_payload, id_low, id_high, crc_extra = _WIRE[cls]
        payload = pack_payload(*self._wire)
        payload = payload.rstrip(b"\0") or payload[:1]
        buf = _V2_HEADER.pack(
            mavlink2.PROTOCOL_MARKER_V2, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, id_low, id_high
        ) + payload  # fmt: skip
        return buf + _CRC.pack(_crc_x25(buf[1:], crc_extra))


class SigningMAVLink(mavlink2.MAVLink):
    """pymavlink's MAVLink 2 parser/packer with the incoming signature check done in the spec's order.

    pymavlink 2.4 ``check_signature`` stores a packet's timestamp as its stream's newest *before*
    checking the signature, so one forged packet with a far-future timestamp (any key) would make
    every genuine packet of that stream look replayed. Here the signature (SHA-256 of key + packet,
    first 6 bytes, compared in constant time) is checked first; then the timestamp must be newer
    than the stream's last one (link id, system, component), or, for a stream not seen before, at
    most one minute behind our own timestamp, which is never behind the wall clock. ``bad_key`` and
    ``replayed`` count the rejections; unsigned packets are rejected by pymavlink itself.
    """

    NEW_STREAM_WINDOW = 6_000_000  # 60 s in signing units (10 us), as the MAVLink spec and pymavlink

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.bad_key = 0
        self.replayed = 0

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        signing = self.signing
        assert signing.secret_key is not None
        expected = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            self.bad_key += 1
            return False
        link_id = msgbuf[-13]
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (link_id, srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream)
        if last is not None:
            fresh = timestamp > last
        else:
            now = max(signing.timestamp, signing_timestamp_now())
            fresh = timestamp + self.NEW_STREAM_WINDOW >= now
        if not fresh:
            self.replayed += 1
            return False
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True


def new_mavlink(system_id: int, component_id: int, signing_key: bytes | None) -> mavlink2.MAVLink:
    """The MAVLink 2 packer and parser of one run: signing every message sent when signing_key is set."""
    if signing_key is None:
        mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    else:
        mav = SigningMAVLink(None, srcSystem=system_id, srcComponent=component_id)
        mav.signing.secret_key = signing_key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = (
            signing_timestamp_now()
        )  # and never behind the wall clock (the connection's _send_together)
        mav.signing.allow_unsigned_callback = None  # unsigned messages are rejected
    mav.robust_parsing = True  # bad bytes become BAD_DATA messages, not exceptions
    return mav


__all__ = [
    "STATUSTEXT_MAX_BYTES",
    "STATUSTEXT_PREFIX",
    "SigningMAVLink",
    "TickMessage",
    "boot_ms",
    "new_mavlink",
    "statustext_bytes",
    "time_boot_ms",
]
