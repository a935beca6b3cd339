"""A hostile MAVLink sender (test helper): field-level fuzz and floods of the messages tiltlink handles.

Only pymavlink encodes. ``packets(kind, n, seed)`` builds n MAVLink 2 packets of one message type
with every field drawn from that field's hostile values (NaN, +-inf, +-0, subnormals, float32
extremes, each integer type's extremes, out-of-range enums, foreign and broadcast ids, names that
are not names) or, often enough to reach the handlers' depths, from valid ones. Nothing is drawn
that would legitimately change tiltlink's ATTITUDE stream (TILT_SEND_ATT 0, another TILT_RATE_HZ,
an ATTITUDE interval): the tests judge that stream. Run as a script it sends them paced, from its
own socket, so the sender does not share a GIL with the test's receiver:

    python mavlink_attacker.py PORT RATE_PER_S KIND[,KIND...] COUNT_PER_KIND SEED

KIND is one of KINDS or OTHER (fuzzed, interleaved with the other KINDs given), ``FLOOD_<KIND>`` (a pool of
fuzzed packets of one type, cycled) or ``TOGGLE`` (accepted sets alternating TILT_LPF_HZ 5 and 6).
It prints one JSON line, ``{"sent": {kind: n}, "start": t0, "end": t1}`` (time.monotonic() when
the first was sent and after the last).
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import struct
import sys
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

KINDS = ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET", "COMMAND_LONG", "COMMAND_INT", "HEARTBEAT")
# Not handled by tiltlink, fuzzed too ("OTHER"): every other message of the common dialect (SETUP_SIGNING,
# EXTENDED_SYS_STATE, COMMAND_ACK, PARAM_VALUE, ...) with random fields, so one handled later is covered.
OTHER = tuple(
    cls for _, cls in sorted(mavlink2.mavlink_map.items()) if cls.msgname not in KINDS and cls.msgname != "BAD_DATA"
)
TILTLINK = (1, 191)  # tiltlink's system (adopted from the primer HEARTBEAT) and component
NAMES = (
    "TILT_LPF_HZ",
    "TILT_LPF_ORDER",
    "TILT_DELTA_U",
    "TILT_RATE_HZ",
    "TILT_SEND_ATT",
    "TILT_SEND_QUAT",
    "TILT_SEND_NVF",
    "TILT_TRIM_ROLL",
    "TILT_TRIM_PITCH",
    "TILT_REJ_WARN",
)
_F32 = struct.Struct("<f")
_FLT_MAX = float(np.finfo(np.float32).max)
_FLT_TINY = float(np.finfo(np.float32).smallest_subnormal)
HOSTILE_FLOATS = (
    math.nan,
    -math.nan,
    math.inf,
    -math.inf,
    0.0,
    -0.0,
    _FLT_TINY,
    -_FLT_TINY,
    1e-40,  # subnormal in float32
    float(np.finfo(np.float32).tiny),
    _FLT_MAX,
    -_FLT_MAX,
    -1.0,
    0.5,
    2.5,
    255.0,
    256.0,
    65535.0,
    65536.0,
    2.0**24 - 1,
    2.0**24,
    2.0**31,
    -(2.0**31),
    2.0**32,
    3e9,
    -3e9,
    1e20,
)
VALID_IDS = (0.0, 30.0, 31.0, 244.0, 251.0, 241.0, 33.0, 148.0)  # message ids worth asking for
_INT_RANGES = {
    "uint8_t": (0, 255),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "int32_t": (-(2**31), 2**31 - 1),
}
_INT_RANGES.update(
    {"int8_t": (-128, 127), "uint32_t": (0, 2**32 - 1), "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1)}
)


class Fuzzer:
    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def pick(self, values):
        return values[int(self.rng.integers(len(values)))]

    def chance(self, p: float) -> bool:
        return bool(self.rng.random() < p)

    def float32(self) -> float:
        """A hostile float: from the list, a random float32 bit pattern (NaN payloads too), or a wide random value."""
        r = self.rng.random()
        if r < 0.5:
            return self.pick(HOSTILE_FLOATS)
        if r < 0.75:
            return _F32.unpack(int(self.rng.integers(0, 2**32)).to_bytes(4, "little"))[0]
        return float(np.float32(self.rng.normal(0, 10.0 ** self.rng.integers(0, 12))))

    def integer(self, c_type: str) -> int:
        lo, hi = _INT_RANGES[c_type]
        r = self.rng.random()
        if r < 0.4:
            return self.pick((lo, hi, 0, 1, -1 if lo < 0 else hi - 1))
        return lo + int(self.rng.integers(0, 2**63)) % (hi - lo + 1)  # uint64 too

    def target(self) -> tuple[int, int]:
        """Mostly tiltlink (so the handlers run), else broadcast, the autopilot, another system, random."""
        if self.chance(0.7):
            return TILTLINK[0], self.pick((TILTLINK[1], TILTLINK[1], 0))
        return self.integer("uint8_t"), self.integer("uint8_t")

    def source(self) -> tuple[int, int]:
        """A GCS (component 190, allowed), tiltlink's own system, tiltlink itself (an echo), or anyone."""
        r = self.rng.random()
        if r < 0.5:
            return 255, 190
        if r < 0.6:
            return TILTLINK[0], self.integer("uint8_t")
        if r < 0.65:
            return TILTLINK
        return self.integer("uint8_t"), self.integer("uint8_t")

    def param_id(self) -> bytes:
        r = self.rng.random()
        if r < 0.6:
            return self.pick(NAMES).encode()
        if r < 0.7:
            return self.pick(NAMES).lower().encode()
        if r < 0.8:
            return (self.pick(NAMES) + "XXXXXXXX")[:16].encode()  # 16 bytes, no NUL
        if r < 0.85:
            return b""
        return bytes(self.rng.integers(0, 256, int(self.rng.integers(1, 17)), dtype=np.uint8))

    def command(self) -> int:
        if self.chance(0.7):
            return self.pick((511, 512, 241))
        return self.integer("uint16_t")

    def command_param(self, i: int, command: int) -> float:
        if i == 0 and command in (511, 512) and self.chance(0.5):
            return self.pick(VALID_IDS)
        if command == 241 and self.chance(0.4):
            return 2.0 if i == 4 else 0.0  # a valid level calibration now and then
        return self.float32()


def _any_message(fuzz: Fuzzer, mav: mavlink2.MAVLink):
    """A message of any type of OTHER, every field random (its type's extremes, NaN...), arrays and strings too."""
    cls = fuzz.pick(OTHER)
    args = []
    for i, c_type in enumerate(cls.fieldtypes):
        length = cls.array_lengths[cls.orders[i]]
        if c_type == "char":
            args.append(bytes(fuzz.rng.integers(0, 256, int(fuzz.rng.integers(0, max(length, 1) + 1)), dtype=np.uint8)))
            continue
        is_float = c_type in ("float", "double")
        if not length:
            args.append(fuzz.float32() if is_float else fuzz.integer(c_type))
        elif is_float:  # random bit patterns: NaNs, infinities, subnormals, extremes among them
            args.append(list(struct.unpack(f"<{length}f", fuzz.rng.bytes(4 * length))))
        else:
            lo, hi = _INT_RANGES[c_type]
            args.append([lo + int(v) % (hi - lo + 1) for v in fuzz.rng.integers(0, 2**63, length)])
    return cls(*args)


def _keeps_attitude_value(name: bytes, value: float) -> float:
    """value, unless it is a set tiltlink should accept that changes ATTITUDE's rate; then NaN (refused)."""
    name = name.split(b"\0", 1)[0]
    if not math.isfinite(value):
        return value
    if name == b"TILT_SEND_ATT" and 0 <= value <= 1 and value == round(value) and round(value) == 0:
        return math.nan
    if name == b"TILT_RATE_HZ" and 1 <= value <= 1000 and value != 50.0:
        return math.nan
    return value


def _keeps_attitude_command(command: int, p: list[float]) -> list[float]:
    """An accepted SET_MESSAGE_INTERVAL for ATTITUDE (30) changes its rate: such a p2 becomes NaN (denied)."""
    if command == 511 and p[0] == 30.0:
        p[1] = math.nan
    return p


def build(kind: str, fuzz: Fuzzer, mav: mavlink2.MAVLink):
    """One fuzzed message of kind (not packed)."""
    if kind == "PARAM_REQUEST_READ":
        index = fuzz.pick((-1, -1, 0, 9, 10)) if fuzz.chance(0.5) else fuzz.integer("int16_t")
        return mav.param_request_read_encode(*fuzz.target(), fuzz.param_id(), index)
    if kind == "PARAM_REQUEST_LIST":
        return mav.param_request_list_encode(*fuzz.target())
    if kind == "PARAM_SET":
        name = fuzz.param_id()
        ptype = mavlink2.MAV_PARAM_TYPE_REAL32 if fuzz.chance(0.7) else fuzz.integer("uint8_t")
        value = fuzz.float32() if fuzz.chance(0.8) else float(np.float32(fuzz.rng.uniform(-50, 1100)))
        return mav.param_set_encode(*fuzz.target(), name, _keeps_attitude_value(name, value), ptype)
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        command = fuzz.command()
        p = _keeps_attitude_command(command, [fuzz.command_param(i, command) for i in range(7)])
        if kind == "COMMAND_LONG":
            return mav.command_long_encode(*fuzz.target(), command, fuzz.integer("uint8_t"), *p)
        x = int(p[4]) if p[4] in (0.0, 2.0) else fuzz.integer("int32_t")
        y = int(p[5]) if p[5] == 0.0 else fuzz.integer("int32_t")
        return mav.command_int_encode(
            *fuzz.target(), fuzz.integer("uint8_t"), command, *(fuzz.integer("uint8_t") for _ in range(2)),
            *p[:4], x, y, p[6],
        )  # fmt: skip
    if kind == "OTHER":
        return _any_message(fuzz, mav)
    if kind == "HEARTBEAT":
        gcs = mavlink2.MAV_TYPE_GCS
        return mav.heartbeat_encode(
            gcs if fuzz.chance(0.3) else fuzz.integer("uint8_t"),
            mavlink2.MAV_AUTOPILOT_INVALID if fuzz.chance(0.3) else fuzz.integer("uint8_t"),
            fuzz.integer("uint8_t"),
            fuzz.integer("uint32_t"),
            fuzz.integer("uint8_t"),
        )
    raise ValueError(f"unknown kind {kind!r}")


def packets(kind: str, n: int, seed: int) -> list[bytes]:
    """n packed MAVLink 2 packets of kind, each with a fuzzed source and fields."""
    fuzz = Fuzzer(seed)
    mav = mavlink2.MAVLink(None)
    out = []
    for i in range(n):
        mav.srcSystem, mav.srcComponent = fuzz.source()
        mav.seq = i % 256
        out.append(build(kind, fuzz, mav).pack(mav))
    return out


def primer() -> bytes:
    """An autopilot's HEARTBEAT from system 1: tiltlink adopts system 1 before the fuzzed HEARTBEATs."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav.heartbeat_encode(
        mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mavlink2.MAV_STATE_ACTIVE
    ).pack(mav)


def toggling_sets(n: int, name: bytes = b"TILT_LPF_HZ", values: tuple[float, float] = (5.0, 6.0)) -> list[bytes]:
    """n accepted PARAM_SETs from a GCS alternating between two values (issue 16's flood)."""
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    out = []
    for i in range(n):
        mav.seq = i % 256
        msg = mav.param_set_encode(*TILTLINK, name, values[i % 2], mavlink2.MAV_PARAM_TYPE_REAL32)
        out.append(msg.pack(mav))
    return out


def send_paced(sock: socket.socket, address: tuple[str, int], datagrams: list[bytes], rate_per_s: float) -> None:
    """Sends datagrams at rate_per_s (in 1 ms bursts)."""
    start = time.monotonic()
    sent = 0
    while sent < len(datagrams):
        due = min(len(datagrams), int((time.monotonic() - start) * rate_per_s) + 1)
        while sent < due:
            # A full send buffer or an ICMP error from an earlier datagram: that one is lost.
            with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
                sock.sendto(datagrams[sent], address)
            sent += 1
        time.sleep(0.001)


def main(argv: list[str]) -> int:
    port, rate, kinds, count, seed = int(argv[0]), float(argv[1]), argv[2].split(","), int(argv[3]), int(argv[4])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    address = ("127.0.0.1", port)
    sock.sendto(primer(), address)
    batches = {}
    for i, kind in enumerate(kinds):
        if kind == "TOGGLE":
            batches[kind] = toggling_sets(count)
        elif kind.startswith("FLOOD_"):  # a flood of one type: a pool of fuzzed packets, cycled
            pool = packets(kind[6:], min(count, 5000), seed + i)
            batches[kind] = [pool[j % len(pool)] for j in range(count)]
        else:
            batches[kind] = packets(kind, count, seed + i)
    # Interleaved by kind, so that every type meets every state the others leave behind.
    order = [batches[k][j] for j in range(count) for k in kinds]
    start = time.monotonic()  # CLOCK_MONOTONIC: the same clock as the test's, in another process
    send_paced(sock, address, order, rate)
    end = time.monotonic()
    print(json.dumps({"sent": {k: len(v) for k, v in batches.items()}, "start": start, "end": end}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
