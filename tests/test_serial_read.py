"""The serial bridge's one-call read (bridge_read.c) equals the read it replaced, bit for bit.

The oracle is the driver's read as it was: the bytes decoded by ``decode_ascii`` / ``decode_binary``,
stamped by ``BridgeStamps.stamp`` sample by sample (``steady_path`` off), scaled by numpy after.
Random streams of every column set and frame kind, with damage (cut and garbage lines, comments,
flipped bytes, noise, dropped bytes) and events (lost, repeated, restarted, jumping samples), read
in random splits at random host times, so that the clock refits, slews and restarts in both.
"""

from __future__ import annotations

import numpy as np
import pytest
from tiltlink.drivers.serial_stamps import BridgeStamps
from tiltlink.drivers.serial_wire import AUTO_COLUMNS, decode_ascii, decode_binary, encode_frame


def _events(rng: np.random.Generator, n: int):
    """(seq, t_us) of n samples at 1 kHz with lost, repeated, restarted and jumping ones at random places."""
    seq, t_us = int(rng.integers(0, 1 << 16)), int(rng.integers(0, 1 << 32))
    for _ in range(n):
        event = rng.random()
        if event < 0.005:
            seq, t_us = seq + 3, t_us + 3000  # two lost
        elif event < 0.0075:
            seq, t_us = 0, 1000  # the bridge restarted
        elif event < 0.01:
            t_us += 700_000  # t_us jumped forward
        elif event < 0.0125:
            t_us -= 5_000_000  # t_us jumped back (binary: the counter goes on)
        elif event > 0.995:
            seq, t_us = seq - 1, t_us - 1000  # repeated
        yield seq % (1 << 16), t_us % (1 << 32)
        seq, t_us = seq + 1, t_us + int(rng.choice([999, 1000, 1000, 1001]))


def _ascii_stream(rng: np.random.Generator, columns: tuple[str, ...], n: int) -> bytes:
    out = []
    for _, t_us in _events(rng, n):
        fields = {"t_us": str(t_us)}
        for name in ("x", "y", "z", "gx", "gy", "gz"):
            fields[name] = str(int(rng.integers(-40000, 40000))) if rng.random() < 0.7 else repr(rng.normal(0, 500))
        fields["temp_c"] = f"{rng.uniform(-10, 60):.2f}"
        line = ",".join(fields[c] for c in columns)
        damage = rng.random()
        if damage < 0.01:
            line = "# the bridge says hello"
        elif damage < 0.02:
            line = line[: int(rng.integers(0, len(line)))]  # a cut line
        elif damage < 0.025:
            line = "garbage" + line
        elif damage < 0.03:
            line = ""
        out.append((line + ("\r\n" if rng.random() < 0.1 else "\n")).encode())
    return b"".join(out)


def _binary_stream(rng: np.random.Generator, n: int) -> bytes:
    out = bytearray()
    for seq, t_us in _events(rng, n):
        xyz = tuple(int(v) for v in rng.integers(-30000, 30000, 3))
        gyro = tuple(int(v) for v in rng.integers(-30000, 30000, 3)) if rng.random() < 0.5 else None
        temp = float(rng.uniform(-10, 60)) if rng.random() < 0.5 else None
        frame = bytearray(encode_frame(seq, t_us, xyz, temp, wide=rng.random() < 0.3, gyro=gyro))
        damage = rng.random()
        if damage < 0.003:
            frame[int(rng.integers(2, len(frame)))] ^= 0x10  # a bad CRC (or a broken length)
        elif damage < 0.006:
            frame = frame[: int(rng.integers(1, len(frame)))]  # bytes dropped
        elif damage < 0.009:
            frame += bytes(rng.integers(0, 256, int(rng.integers(1, 8)), dtype=np.uint8))  # noise
        out += frame
    return bytes(out)


class _ReadBefore:
    """The driver's read before bridge_read.c: decode, then stamp sample by sample, then scale."""

    def __init__(self, binary: bool, columns: tuple[str, ...], scale: float, gyro_scale: float) -> None:
        self.stamps = BridgeStamps(binary, 1000.0)
        self.stamps.steady_path = False
        self.binary, self.columns, self.scale, self.gyro_scale = binary, columns, scale, gyro_scale

    def read(self, data: bytes, host_ns: int):
        decoded = decode_binary(data) if self.binary else decode_ascii(data, self.columns)
        counts = (decoded.consumed, decoded.noise_bytes, decoded.bad_crc, decoded.bad_lines, decoded.comments)
        if decoded.raw.shape[0] == 0:
            return counts, None
        stamped = self.stamps.stamp(decoded, host_ns, 1000.0)
        if stamped is None:
            return counts, None
        gyro = stamped.gyro * self.gyro_scale if stamped.gyro is not None else None
        return counts, (stamped.t_mono_ns, stamped.raw * self.scale, stamped.temp_c, gyro, stamped.gaps)


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()  # bit for bit, NaN too


def _play(fmt: str, columns: tuple[str, ...], seed: int) -> int:
    """Reads one random stream through both; returns how many reads the one-call path timed itself."""
    rng = np.random.default_rng(seed)
    binary = fmt == "binary"
    data = _binary_stream(rng, 4000) if binary else _ascii_stream(rng, columns, 4000)
    scale, gyro_scale = float(rng.uniform(1e-4, 1e-2)), float(rng.uniform(1e-4, 1e-2))
    new = BridgeStamps(binary, 1000.0)
    new.set_layout(columns, scale, gyro_scale)
    old = _ReadBefore(binary, columns, scale, gyro_scale)
    for stamps in (new, old.stamps):
        stamps.probing = True  # the first reads are the rate probe's: sample by sample in both
    host_ns, start, rest_new, rest_old, steady = int(rng.integers(1, 10**15)), 0, b"", b"", 0
    reads = 0
    while start < len(data):
        size = int(rng.integers(1, 40 if binary else 80)) * (20 if binary else 16)
        host_ns += int(rng.integers(5, 30)) * 1_000_000 + (int(rng.integers(0, 10**9)) if rng.random() < 0.01 else 0)
        chunk = data[start : start + size]
        start += size
        reads += 1
        if reads == 5:
            new.probing = old.stamps.probing = False
        damage = (new.noise_bytes, new.bad_crc, new.bad_lines)
        consumed, comments, stamped = new.read(rest_new + chunk, host_ns, 1000.0)
        damage = tuple(b - a for a, b in zip(damage, (new.noise_bytes, new.bad_crc, new.bad_lines)))
        counts, want = old.read(rest_old + chunk, host_ns)
        assert (consumed, *damage, comments) == counts
        rest_new, rest_old = (rest_new + chunk)[consumed:], (rest_old + chunk)[counts[0] :]
        if want is None:
            assert stamped is None
            continue
        for a, b in zip((stamped.t_mono_ns, stamped.raw, stamped.temp_c, stamped.gyro), want[:4], strict=True):
            assert _same(a, b)
        assert stamped.gaps == want[4]
        steady += not stamped.gaps
    for name in ("last_t_us", "last_seq", "last_read_ns", "lost_frames", "restarts", "clock_jumps", "index"):
        assert getattr(new, name) == getattr(old.stamps, name), name
    assert (new.clock.skew, new.clock.offset_s) == (old.stamps.clock.skew, old.stamps.clock.offset_s)
    assert new.restarts + new.clock_jumps > 0  # the events happened, and were handled alike
    return steady


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("width", sorted(AUTO_COLUMNS))
def test_the_one_call_ascii_read_equals_decode_then_stamp_sample_by_sample(width, seed):
    columns = AUTO_COLUMNS[width]
    if "t_us" not in columns:  # the index clock: no events to see, every read sample by sample in both
        rng = np.random.default_rng(seed)
        data = _ascii_stream(rng, columns, 1000)
        new, old = BridgeStamps(False, 1000.0), _ReadBefore(False, columns, 0.5, 0.25)
        new.set_layout(columns, 0.5, 0.25)
        host_ns, rest = 10**12, b""
        for start in range(0, len(data), 300):
            host_ns += 20_000_000
            bad_lines = new.bad_lines
            consumed, _, stamped = new.read(rest + data[start : start + 300], host_ns, 1000.0)
            counts, want = old.read(rest + data[start : start + 300], host_ns)
            rest = (rest + data[start : start + 300])[consumed:]
            assert new.bad_lines - bad_lines == counts[3]
            assert (stamped is None) == (want is None)
            if stamped is not None:
                assert _same(stamped.t_mono_ns, want[0]) and _same(stamped.raw, want[1])
        return
    assert _play("ascii", columns, seed) > 50  # most reads were timed by the one call


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_one_call_binary_read_equals_decode_then_stamp_sample_by_sample(seed):
    assert _play("binary", (), seed) > 50
