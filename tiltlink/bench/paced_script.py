"""The script a user would write instead of tiltlink: the bench's streaming baseline.

``python -m tiltlink.bench.paced_script --port PTY --rate-hz R --format ascii|binary --connect udpout:H:P``
sleeps to each 50 Hz tick, reads what is waiting on the serial port (pyserial), parses it, runs a
2nd-order 5 Hz Butterworth with state (``scipy.signal.sosfilt`` with ``zi``), takes roll and pitch
by atan2, gates on |a| within ±3 % of 1 g, and sends ATTITUDE with pymavlink. No validity
reasons, no calibration model, no logging: the least that does the job, paced the way a careful
user would pace it.
"""

from __future__ import annotations

import argparse
import binascii
import math
import os
import struct
import time
from collections.abc import Sequence

import numpy as np
import serial
from scipy import signal

COUNTS_PER_G = 4096.0
TICK_HZ = 50.0
GATE = 0.03
SYNC = b"\xa5\x5a"


def parse_ascii(buf: bytes) -> tuple[list[tuple[float, float, float]], bytes]:
    """Complete ``t_us,x,y,z`` lines of ``buf`` as g, and the incomplete rest."""
    *lines, rest = buf.split(b"\n")
    out = []
    for line in lines:
        fields = line.split(b",")
        if len(fields) == 4:
            try:
                x, y, z = int(fields[1]), int(fields[2]), int(fields[3])
            except ValueError:
                continue
            out.append((x / COUNTS_PER_G, y / COUNTS_PER_G, z / COUNTS_PER_G))
    return out, rest


def parse_binary(buf: bytes) -> tuple[list[tuple[float, float, float]], bytes]:
    """CRC-checked frames (sync, length, seq, t_us, x, y, z, CRC-16/CCITT-FALSE) of ``buf``, and the rest."""
    out = []
    i = 0
    while True:
        j = buf.find(SYNC, i)
        if j < 0 or j + 3 > len(buf):
            return out, buf[max(i, len(buf) - 2) :] if j < 0 else buf[j:]
        n = buf[j + 2]
        end = j + 3 + n + 2
        if end > len(buf):
            return out, buf[j:]
        body = buf[j + 2 : j + 3 + n]
        if n >= 12 and binascii.crc_hqx(body, 0xFFFF) == struct.unpack_from("<H", buf, j + 3 + n)[0]:
            x, y, z = struct.unpack_from("<hhh", body, 7)
            out.append((x / COUNTS_PER_G, y / COUNTS_PER_G, z / COUNTS_PER_G))
            i = end
        else:
            i = j + 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tiltlink.bench.paced_script")
    parser.add_argument("--port", required=True)
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--format", choices=("ascii", "binary"), default="ascii")
    parser.add_argument("--connect", default="udpout:127.0.0.1:14550")
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args(argv)

    os.environ["MAVLINK20"] = "1"  # before pymavlink's mavutil is imported: MAVLink 2 on the wire
    from pymavlink import mavutil

    mav = mavutil.mavlink_connection(args.connect, source_system=1, source_component=191)
    port = serial.Serial(args.port, 230400, timeout=0)
    sos = signal.butter(2, 5.0, fs=args.rate_hz, output="sos")
    zi = None
    parse = parse_binary if args.format == "binary" else parse_ascii
    pending = b""
    period = 1.0 / TICK_HZ
    t0 = time.monotonic()
    tick = 0
    while time.monotonic() - t0 < args.seconds:
        tick += 1
        time.sleep(max(0.0, t0 + tick * period - time.monotonic()))
        pending += port.read(port.in_waiting or 1)
        samples, pending = parse(pending)
        if not samples:
            continue
        a = np.asarray(samples)
        if zi is None:
            zi = signal.sosfilt_zi(sos)[:, :, None] * a[0]
        f, zi = signal.sosfilt(sos, a, axis=0, zi=zi)
        x, y, z = f[-1]
        if abs(math.sqrt(x * x + y * y + z * z) - 1.0) > GATE:
            continue
        roll = math.atan2(y, z)
        pitch = math.atan2(x, math.sqrt(y * y + z * z))
        mav.mav.attitude_send(int((time.monotonic() - t0) * 1e3), roll, pitch, 0.0, 0.0, 0.0, 0.0)
    port.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = [
    "COUNTS_PER_G",
    "GATE",
    "SYNC",
    "TICK_HZ",
    "main",
    "parse_ascii",
    "parse_binary",
]
