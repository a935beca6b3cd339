"""A serial bridge played into a pseudo-terminal by its own process, as a USB CDC bridge delivers it.

``python -m tiltlink.bench.pty_feed --fd N --rate-hz R --format ascii|binary --seconds S [--gyro]``
writes int16 counts (4096 per g) of a slowly rocking sensor into the pty master ``N`` (inherited),
in bursts of ``--burst-ms`` as a USB CDC device hands them to the host, paced on the host clock.
With ``--gyro`` each sample also carries the rocking's body rate in mrad/s (ascii columns
``t_us,x,y,z,gx,gy,gz``, binary gyro frames; drivers/PROTOCOL.md).
Each burst is made just before it is written. The bench runs it once per measured process, so
tiltlink and the paced script read the same stream.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Sequence

from tiltlink.drivers.serial_bridge import encode_frame

COUNTS_PER_G = 4096  # int16 counts, 4096 per g (a +-8 g part)
ROCK_DEG = 20.0  # the sensor rocks in pitch and roll by this much ...
ROCK_HZ = 0.2  # ... this often


def counts_at(t_s: float) -> tuple[int, int, int]:
    """The sensor's counts at time ``t_s``: a pitch and roll rocking, no noise (the stream is the same every run)."""
    pitch = math.radians(ROCK_DEG) * math.sin(2 * math.pi * ROCK_HZ * t_s)
    roll = math.radians(ROCK_DEG) * math.cos(2 * math.pi * ROCK_HZ * 0.7 * t_s)
    g = (math.sin(pitch), math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch))
    return tuple(round(v * COUNTS_PER_G) for v in g)  # type: ignore[return-value]


def gyro_counts_at(t_s: float) -> tuple[int, int, int]:
    """The rocking's body rate at ``t_s`` on the chip's axes (FLU), mrad/s (the serial default gyro_scale).

    Roll φ and pitch θ of ``counts_at`` with no yaw: FRD body rate (φ', θ' cos φ, -θ' sin φ)
    (the Euler kinematics), FLU = (p, -q, -r).
    """
    w_pitch, w_roll = 2 * math.pi * ROCK_HZ, 2 * math.pi * ROCK_HZ * 0.7
    roll = math.radians(ROCK_DEG) * math.cos(w_roll * t_s)
    pitch_rate = math.radians(ROCK_DEG) * w_pitch * math.cos(w_pitch * t_s)
    roll_rate = -math.radians(ROCK_DEG) * w_roll * math.sin(w_roll * t_s)
    frd = (roll_rate, pitch_rate * math.cos(roll), -pitch_rate * math.sin(roll))
    return round(1e3 * frd[0]), round(-1e3 * frd[1]), round(-1e3 * frd[2])


def burst_bytes(fmt: str, rate_hz: float, start: int, count: int, gyro: bool = False) -> bytes:
    """Samples ``start`` .. ``start + count - 1`` as the bridge sends them (with ``gyro``: and its rates)."""
    parts = []
    for seq in range(start, start + count):
        t_us = round(seq * 1e6 / rate_hz)
        xyz = counts_at(seq / rate_hz)
        rate = gyro_counts_at(seq / rate_hz) if gyro else None
        if fmt == "binary":
            parts.append(encode_frame(seq, t_us, xyz, gyro=rate))
        elif rate is None:
            parts.append(f"{t_us},{xyz[0]},{xyz[1]},{xyz[2]}\n".encode())
        else:
            parts.append(f"{t_us},{xyz[0]},{xyz[1]},{xyz[2]},{rate[0]},{rate[1]},{rate[2]}\n".encode())
    return b"".join(parts)


def stream_bytes(fmt: str, rate_hz: float, seconds: float, burst_s: float, gyro: bool = False) -> list[bytes]:
    """The whole run, one bytes object per burst (for tests; the feed makes each burst when it is due)."""
    per_burst = max(1, round(rate_hz * burst_s))
    total = int(rate_hz * seconds)
    return [
        burst_bytes(fmt, rate_hz, start, min(per_burst, total - start), gyro) for start in range(0, total, per_burst)
    ]


def feed(fd: int, fmt: str, rate_hz: float, seconds: float, burst_s: float, gyro: bool = False) -> int:
    """Writes each burst at its time, made just before (a few samples: far less than the reader's work);
    a burst the pty cannot take is dropped, as a UART drops it. Returns the bytes dropped."""
    os.set_blocking(fd, False)
    per_burst = max(1, round(rate_hz * burst_s))
    total = int(rate_hz * seconds)
    dropped = 0
    t0 = time.monotonic()
    for i, start in enumerate(range(0, total, per_burst)):
        data = burst_bytes(fmt, rate_hz, start, min(per_burst, total - start), gyro)
        wait = t0 + i * burst_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        try:
            dropped += len(data) - os.write(fd, data)
        except BlockingIOError:
            dropped += len(data)
        except OSError:  # the reader closed the port
            break
    return dropped


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tiltlink.bench.pty_feed")
    parser.add_argument("--fd", type=int, required=True, help="the pty master, inherited")
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--format", choices=("ascii", "binary"), default="ascii")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--burst-ms", type=float, default=2.0)
    parser.add_argument("--gyro", action="store_true", help="send the body rate too (mrad/s)")
    args = parser.parse_args(argv)
    feed(args.fd, args.format, args.rate_hz, args.seconds, args.burst_ms / 1e3, args.gyro)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = [
    "COUNTS_PER_G",
    "ROCK_DEG",
    "ROCK_HZ",
    "burst_bytes",
    "counts_at",
    "feed",
    "gyro_counts_at",
    "main",
    "stream_bytes",
]
