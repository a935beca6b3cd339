"""The serial bridge driver on real pseudo-terminals: both wire formats, damage, unplug, and
`tiltlink run` publishing the tilt a 1 kHz bridge plays (heard on a raw UDP socket)."""

from __future__ import annotations

import os
import re
import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import serial
from installed import tiltlink_argv as _tiltlink
from reference.clockmap import unwrap_counter as reference_unwrap
from reference.serial_wire import decode_binary as reference_decode_binary
from serial_bridge_play import COUNTS_PER_G, BridgePlayer, Pty, ReplugPlayer
from test_run_e2e import Listener
from tiltlink.core._kernel import ffi, lib
from tiltlink.drivers import create_driver
from tiltlink.drivers.serial_bridge import (
    AUTO_COLUMNS,
    SYNC,
    SerialSensor,
    crc16_ccitt_false,
    decode_ascii,
    decode_binary,
    encode_frame,
)
from tiltlink.drivers.timing import ClockMap, unwrap_counter

from tiltlink.config import SerialSettings, config_from_dict
from tiltlink.core.tilt import gravity_from_roll_pitch, mav_roll_pitch_rad, seed_angles_deg
from tiltlink.errors import ConfigError, DriverError
from tiltlink.samples import GAP_DEVICE_RESTART, GAP_LOST_FRAMES

PROTOCOL = Path(__file__).resolve().parents[1] / "drivers" / "PROTOCOL.md"


# ----------------------------------------------------------------------------- the wire format


def test_the_serial_driver_pins_its_public_names():
    """``tiltlink.drivers.serial_bridge`` is the driver's one public path; its job modules' names resolve from it."""
    from tiltlink.drivers import serial_bridge, serial_port, serial_stamps, serial_wire

    assert sorted(serial_bridge.__all__) == [
        "AUTO_COLUMNS",
        "CLOCK_JUMP_MARGIN_S",
        "Decoded",
        "FRAME_LENGTHS",
        "GYRO_FRAME_TYPE",
        "SYNC",
        "SerialSensor",
        "crc16_ccitt_false",
        "decode_ascii",
        "decode_binary",
        "encode_frame",
    ]
    for module in (serial_bridge, serial_port, serial_stamps, serial_wire):
        assert all(hasattr(module, name) for name in module.__all__), module.__name__
    assert serial_bridge.decode_binary is serial_wire.decode_binary


def test_crc_test_vector_and_the_documented_frame():
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    frame = encode_frame(1, 1000, (100, -200, 4096), 25.5)
    documented = re.search(r"```\n(a5 5a 0e[0-9a-f ]+)\n", PROTOCOL.read_text()).group(1)
    assert frame.hex(" ") == documented.strip()
    assert "0x29B1" in PROTOCOL.read_text()


def test_binary_frames_of_every_length_decode_exactly():
    frames = [
        encode_frame(7, 123, (1, -2, 3)),
        encode_frame(8, 456, (-32768, 32767, 0), -5.25),
        encode_frame(9, 789, (2**31 - 1, -(2**31), 70000), wide=True),
        encode_frame(10, 2**32 - 1, (-70000, 5, 6), 99.99, wide=True),
    ]
    d = decode_binary(b"".join(frames))
    assert d.seq.tolist() == [7, 8, 9, 10]
    assert d.t_us.tolist() == [123, 456, 789, 2**32 - 1]
    assert d.raw.tolist() == [[1, -2, 3], [-32768, 32767, 0], [2**31 - 1, -(2**31), 70000], [-70000, 5, 6]]
    np.testing.assert_array_equal(d.temp_c, [np.nan, -5.25, np.nan, 99.99])
    assert d.consumed == sum(map(len, frames)) and d.noise_bytes == 0 and d.bad_crc == 0


def _same_decoded(a, b) -> bool:
    fields = ("raw", "t_us", "seq", "temp_c", "gyro")
    same = all(
        (x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y, equal_nan=True))
        for x, y in ((getattr(a, f), getattr(b, f)) for f in fields)
    )
    return same and (a.consumed, a.bad_crc, a.noise_bytes) == (b.consumed, b.bad_crc, b.noise_bytes)


def test_frames_parsed_by_the_kernel_equal_the_reference_candidate_search():
    """Clean reads (every frame kind, cut anywhere) and damaged ones: the same as the vectorised search."""
    rng = np.random.default_rng(11)
    frames = []
    for i in range(3000):
        kind = int(rng.integers(8))
        xyz = tuple(int(v) for v in rng.integers(-30000, 30000, 3))
        gyro = tuple(int(v) for v in rng.integers(-30000, 30000, 3)) if kind & 1 else None
        temp = float(rng.integers(-4000, 9000)) / 100 if kind & 2 else None
        frames.append(encode_frame(i, int(rng.integers(0, 2**32)), xyz, temp, wide=bool(kind & 4), gyro=gyro))
    stream = bytearray(b"".join(frames))
    buffers = []
    for _ in range(1000):
        start = int(rng.integers(len(stream) - 400))
        start = stream.find(SYNC, start) if rng.random() < 0.8 else start
        piece = bytearray(stream[start : start + int(rng.integers(0, 400))])
        if piece and rng.random() < 0.3:  # a flipped byte, a dropped one or a sync pattern put in
            at = int(rng.integers(len(piece)))
            choice = rng.integers(3)
            if choice == 0:
                piece[at] ^= 1 << int(rng.integers(8))
            elif choice == 1:
                del piece[at]
            else:
                piece[at : at + 2] = SYNC
        buffers.append(bytes(piece))
    # A valid frame inside another one's payload, and inside the incomplete frame at the end: the
    # search takes the inner one (its frames never overlap), and so must the kernel.
    inner = encode_frame(7, 700, (1, 2, 3))
    body = bytes([27]) + b"G" + inner + bytes(26 - len(inner))
    outer = SYNC + body + int(crc16_ccitt_false(body)).to_bytes(2, "little")
    buffers += [frames[0] + outer + frames[1], frames[0] + outer[:25], frames[0] + outer[:25] + frames[2][:5]]
    fast = [decode_binary(b) for b in buffers]
    for buffer, got in zip(buffers, fast):
        assert _same_decoded(got, reference_decode_binary(buffer)), buffer.hex()
    assert sum(len(d.raw) for d in fast) > 3000


def test_binary_keeps_an_incomplete_frame_for_the_next_read():
    frame = encode_frame(1, 10, (1, 2, 3))
    for cut in range(len(frame)):
        d = decode_binary(frame + frame[:cut])
        assert len(d.raw) == 1
        assert d.consumed == len(frame)
        assert len(decode_binary((frame + frame[:cut])[d.consumed :] + frame[cut:]).raw) == 1


def test_noise_false_syncs_and_bad_crcs_never_give_a_wrong_sample():
    rng = np.random.default_rng(3)
    stream, truth = bytearray(), {}
    for seq in range(3000):
        xyz = tuple(int(v) for v in rng.integers(-32768, 32768, 3))
        frame = bytearray(encode_frame(seq, seq * 1000, xyz))
        r = rng.random()
        if r < 0.05:
            frame[rng.integers(2, len(frame))] ^= 0x10  # bad CRC (or a broken length)
        else:
            truth[seq] = xyz
        if r > 0.9:
            stream += rng.integers(0, 256, rng.integers(1, 30), dtype=np.uint8).tobytes() + b"\xa5\x5a\x0c"
        stream += frame
    d = decode_binary(bytes(stream))
    got = {int(s): tuple(int(v) for v in xyz) for s, xyz in zip(d.seq, d.raw)}
    assert got == truth
    assert d.bad_crc >= 140


def test_ascii_forms_comments_and_bad_lines():
    d = decode_ascii(b"1,2,3\r\n-4.5,5e-1,6\n7,8", ("x", "y", "z"))
    assert d.raw.tolist() == [[1, 2, 3], [-4.5, 0.5, 6]] and d.consumed == 19
    d = decode_ascii(
        b"# bridge v1\n100,1,2,3,21.5\n200,4,5\n300,x,5,6,1\n400,7,8,9,22\n", ("t_us", "x", "y", "z", "temp_c")
    )
    assert d.t_us.tolist() == [100, 400]
    assert d.raw.tolist() == [[1, 2, 3], [7, 8, 9]]
    assert d.temp_c.tolist() == [21.5, 22.0]
    assert d.bad_lines == 2 and d.comments == ["# bridge v1"]
    d = decode_ascii(b"1,2,3,25.0\n", ("x", "y", "z", "temp_c"))
    assert d.raw.tolist() == [[1, 2, 3]] and d.temp_c.tolist() == [25.0]


def _decimal_lines_reference(chunk: bytes, width: int) -> list[list[float]] | None:
    """Python's float() of every field when each line is ``width`` plain decimals (sign, digits, one '.'), else None."""
    rows = []
    for line in chunk.split(b"\n")[:-1]:
        fields = line[:-1].split(b",") if line.endswith(b"\r") else line.split(b",")
        if len(fields) != width or not all(re.fullmatch(rb"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)", f) for f in fields):
            return None
        rows.append([float(f) for f in fields])
    return rows


def test_the_kernels_decimal_line_parser_equals_float_on_random_and_damaged_lines():
    rng = np.random.default_rng(17)
    damage = [b" ", b"#", b".5", b".", b"\r", b"", b",", b"e3", b"nan", b"1234567890123456789012", b"-", b"+", b"\r\n"]
    for trial in range(400):
        width = int(rng.integers(3, 9))
        lines = []
        for _ in range(int(rng.integers(1, 30))):
            fields = [
                str(v).encode() for v in rng.integers(-(10**15) + 1, 10**15, size=width) // 10 ** rng.integers(0, 15)
            ]
            if rng.random() < 0.1:
                fields[0] = (b"+" if rng.random() < 0.5 else b"-") + fields[0].lstrip(b"-")
            lines.append(b",".join(fields) + (b"\r\n" if rng.random() < 0.2 else b"\n"))
        if trial % 2:  # damage one line somewhere
            k = int(rng.integers(len(lines)))
            at = int(rng.integers(len(lines[k])))
            lines[k] = lines[k][:at] + damage[int(rng.integers(len(damage)))] + lines[k][at:]
        chunk = b"".join(lines)
        chunk = chunk[: chunk.rfind(b"\n") + 1]
        values = np.empty(chunk.count(b"\n") * width)
        rows = lib.tl_parse_decimal_lines(chunk, len(chunk), width, ffi.from_buffer("double[]", values), len(values))
        got = values[: rows * width] if rows >= 0 else None
        want = _decimal_lines_reference(chunk, width)
        if want is None:
            assert got is None, chunk
        else:
            assert got is not None, chunk
            assert np.array_equal(got.reshape(-1, width), np.array(want).reshape(-1, width)), chunk
            assert np.array_equal(np.signbit(got), np.signbit(np.array(want).ravel()))  # "-0" is -0.0, as float()
            columns = AUTO_COLUMNS[width]
            timed = [r for r in want if "t_us" not in columns or (0 <= r[0] < 2**53 and r[0] == int(r[0]))]  # else bad
            d = decode_ascii(chunk, columns)
            assert d.raw.tolist() == [[r[columns.index(a)] for a in "xyz"] for r in timed]
            assert d.bad_lines == len(want) - len(timed)


def _stream_with_events(fmt: str, rng: np.random.Generator, n: int) -> bytes:
    """A 1 kHz stream with lost, repeated, restarted and jumping samples at random places."""
    out, seq, t_us = [], 0, 5_000_000
    for _ in range(n):
        event = rng.random()
        if event < 0.02:
            seq, t_us = seq + 3, t_us + 3000  # two lost
        elif event < 0.03:
            seq, t_us = 0, 1000  # the bridge restarted
        elif event < 0.04:
            t_us += 700_000  # t_us jumped forward
        elif event > 0.98:
            seq, t_us = seq - 1, t_us - 1000  # repeated
        xyz = tuple(int(v) for v in rng.integers(-4096, 4096, 3))
        out.append(encode_frame(seq, t_us, xyz) if fmt == "binary" else f"{t_us},{xyz[0]},{xyz[1]},{xyz[2]}\n".encode())
        seq, t_us = seq + 1, t_us + 1000
    return b"".join(out)


@pytest.mark.parametrize("fmt", ["ascii", "binary"])
def test_a_read_without_events_gives_the_same_blocks_as_the_sample_by_sample_bookkeeping(fmt):
    rng = np.random.default_rng(5)
    data = _stream_with_events(fmt, rng, 6000)
    settings = SerialSettings(
        port="/dev/null", format=fmt, rate_hz=1000.0, columns="t_us,x,y,z" if fmt == "ascii" else ""
    )
    sensors = [SerialSensor(settings), SerialSensor(settings)]
    sensors[1]._stamps.steady_path = False  # every read through the per-sample path
    for sensor in sensors:
        sensor.sample_rate_hz = 1000.0
        sensor._columns = ("t_us", "x", "y", "z") if fmt == "ascii" else ()
        sensor._resync = False
    host_ns, start, steady = 10**12, 0, 0
    while start < len(data):
        size = int(rng.integers(1, 60)) * (17 if fmt == "binary" else 20)
        host_ns += int(rng.integers(15, 25)) * 1_000_000
        a, b = (s._decode(s._buffer + data[start : start + size], host_ns) for s in sensors)
        steady += len(a) > 0 and not a.gaps
        assert np.array_equal(a.t_mono_ns, b.t_mono_ns) and np.array_equal(a.accel_raw, b.accel_raw)
        assert a.gaps == b.gaps
        start += size
    assert steady > 50  # most reads have no event
    for name in ("lost_frames", "restarts", "clock_jumps", "bad_lines"):
        assert getattr(sensors[0], name) == getattr(sensors[1], name), name
    for name in ("last_t_us", "last_seq", "last_read_ns"):
        assert getattr(sensors[0]._stamps, name) == getattr(sensors[1]._stamps, name), name
    assert sensors[0].lost_frames and sensors[0].restarts and sensors[0].clock_jumps


def test_the_kernels_counter_steps_equal_unwrap_counter_across_wraps_and_steps_back():
    rng = np.random.default_rng(3)
    for modulus in (1 << 16, 1 << 32):
        for _ in range(200):
            n = int(rng.integers(1, 50))
            last = int(rng.integers(0, 4 * modulus))
            values = (last + np.cumsum(rng.integers(-modulus // 3, modulus // 3, n))) % modulus
            unwrapped, largest = np.empty(n, np.int64), ffi.new("int64_t *")
            low = lib.tl_counter_steps(
                ffi.from_buffer("int64_t[]", values), n, last, modulus, ffi.from_buffer("int64_t[]", unwrapped), largest
            )
            steps = np.diff(np.concatenate([[last], reference_unwrap(values, last, modulus)]))
            assert np.array_equal(unwrapped, reference_unwrap(values, last, modulus))
            assert (low, largest[0]) == (steps.min(), steps.max())
            for start in (last, None):  # the runtime function on the kernel, against the numpy it replaced
                assert np.array_equal(unwrap_counter(values, start, modulus), reference_unwrap(values, start, modulus))


def test_unwrap_counter_continues_across_wraps():
    assert unwrap_counter(np.array([65534, 65535, 0, 1]), None, 65536).tolist() == [65534, 65535, 65536, 65537]
    assert unwrap_counter(np.array([3, 4]), 65537 + 65536, 65536).tolist() == [131075, 131076]


def test_clock_map_follows_a_drifting_device_clock_without_the_read_jitter():
    """A device clock 150 ppm slow, read every 10 ms with 0.1-3 ms random delays."""
    rng = np.random.default_rng(5)
    clock = ClockMap()
    rate, drift = 1000.0, -150e-6
    host0 = 5_000_000_000
    errors, mapped_all = [], []
    for read in range(3000):  # 30 s
        last_index = (read + 1) * 10 - 1
        device_s = np.arange(read * 10, last_index + 1) / rate
        true_host_ns = host0 + device_s * (1 + drift) * 1e9
        clock.observe(device_s[-1], int(true_host_ns[-1] + rng.uniform(1e5, 3e6)))
        mapped = clock.to_host_ns(device_s)
        mapped_all.append(mapped)
        if read > 1000:
            errors.append(np.max(np.abs(mapped - true_host_ns)))
    assert clock.skew == pytest.approx(1 + drift, abs=10e-6)
    assert max(errors) < 300_000  # within 0.3 ms of the truth, though reads jitter by 3 ms
    spacing = np.diff(np.concatenate(mapped_all))
    assert np.all(spacing > 0)
    np.testing.assert_allclose(spacing, 1e6, rtol=0.06)  # a correction slews at most 5 % (of an early skew)
    late = spacing[len(spacing) // 3 :]
    deviation = np.abs(late - 1e6 * (1 + drift))
    assert np.median(deviation) < 20  # de-jittered: the device's spacing to 20 ppm...
    assert np.percentile(deviation, 99) < 2000  # ...2 us for 99 % where the reads jitter by 3 ms...
    assert np.max(deviation) < 0.05 * 1e6  # ...and a refit never moves a sample by more than the slew


# ----------------------------------------------------------------------------- the driver on a pty


class _SignallingSerial(serial.Serial):
    """A real pyserial port that tells the player when the driver starts listening."""

    opened = threading.Event()

    def reset_input_buffer(self) -> None:
        super().reset_input_buffer()
        type(self).opened.set()


def _collect(driver: SerialSensor, player: BridgePlayer, timeout_s: float = 15.0):
    """Reads while the player plays, then drains what is left."""
    blocks = []
    deadline = time.monotonic() + timeout_s
    while player.is_alive() and time.monotonic() < deadline:
        blocks.append(driver.read(0.02))
    return blocks + [driver.read(0.05) for _ in range(4)]


@pytest.fixture
def pty_pair():
    pty = Pty()
    yield pty
    pty.close()


def test_binary_over_a_pty_with_noise_drops_and_bad_crcs(pty_pair):
    _SignallingSerial.opened = threading.Event()
    m = np.array([0.3, -0.5, 0.81])
    player = BridgePlayer(pty_pair.master, m, fmt="binary", seconds=2.5, damage=True, start=_SignallingSerial.opened)
    settings = SerialSettings(port=pty_pair.path, format="binary", scale=1 / COUNTS_PER_G, probe_s=0.2)
    driver = SerialSensor(settings, serial_factory=lambda port, baud: _SignallingSerial(port, baud, timeout=0))
    player.start()
    with driver:
        assert driver.sample_rate_hz == pytest.approx(1000, rel=1e-3)  # from t_us
        blocks = _collect(driver, player)
    assert player.dropped_bytes == 0
    samples = np.concatenate([b.accel_raw for b in blocks])
    temps = np.concatenate([b.temp_c for b in blocks if len(b)])
    sent = [player.sent[s] for s in sorted(player.sent)]
    counts = np.array([c for _, c in sent], dtype=np.float64)
    # Every sample sent whole arrives, in order, exactly; nothing else arrives.
    assert samples.shape == counts.shape
    np.testing.assert_array_equal(samples, counts / COUNTS_PER_G)
    np.testing.assert_array_equal(temps, 24.5)
    lost = sorted(player.skipped + player.corrupted)
    assert len(lost) > 20
    assert driver.lost_frames == len(lost)
    gaps = [g for b in blocks for g in b.gaps]
    assert all(g.kind == GAP_LOST_FRAMES for g in gaps)
    assert sum(g.lost for g in gaps) == len(lost)
    assert driver.bad_crc >= len(player.corrupted) - 2  # a flipped len byte is noise, not a bad CRC
    assert driver.noise_bytes > 0
    # Device times, de-jittered: 1 ms apart (lost frames leave their slot empty); while the fit
    # settles, the mapping slews at most 5 %.
    t = np.concatenate([b.t_mono_ns for b in blocks])
    seqs = np.array(sorted(player.sent))
    spacing = np.diff(t) / np.diff(seqs)
    assert np.median(spacing) == pytest.approx(1e6, rel=1e-3)  # the skew fitted over 2.5 s of reads
    np.testing.assert_allclose(spacing, 1e6, rtol=0.06)  # a better fit is slewed in at 5 %, never jumped
    assert (t[-1] - t[0]) / 1e6 == pytest.approx(seqs[-1] - seqs[0], rel=0.02)


# Real processes, ptys and sockets on a shared 2-core machine: a rare load-induced miss is retried.
@pytest.mark.flaky(reruns=2)
@pytest.mark.parametrize(
    ("columns", "setting"),
    [("x,y,z", ""), ("t_us,x,y,z", ""), ("t_us,x,y,z,temp_c", ""), ("x,y,z,temp_c", "x,y,z,temp_c")],
)
def test_ascii_over_a_pty(pty_pair, columns, setting):
    _SignallingSerial.opened = threading.Event()
    m = np.array([-0.2, 0.1, -0.97])
    player = BridgePlayer(
        pty_pair.master, m, fmt="ascii", columns=columns, seconds=1.2, damage=True, start=_SignallingSerial.opened
    )
    settings = SerialSettings(port=pty_pair.path, format="ascii", columns=setting, scale=1 / COUNTS_PER_G, probe_s=0.2)
    driver = SerialSensor(settings, serial_factory=lambda port, baud: _SignallingSerial(port, baud, timeout=0))
    player.start()
    with driver:
        blocks = _collect(driver, player)
    samples = np.concatenate([b.accel_raw for b in blocks])
    counts = np.array([player.sent[s][1] for s in sorted(player.sent)], dtype=np.float64)
    # The first line after open is dropped (it may be a cut line's tail): a sample, unless junk or a comment.
    assert len(counts) - len(samples) in (0, 1)
    np.testing.assert_array_equal(samples, counts[len(counts) - len(samples) :] / COUNTS_PER_G)
    assert player.corrupted and driver.bad_lines == len(player.corrupted) - (0 in player.corrupted)
    # A damaged line is a lost sample only where t_us shows one missing (a longer step); without t_us it is not.
    last_sent = max(player.sent)
    lost = len([c for c in player.corrupted if 0 < c < last_sent]) if "t_us" in columns else 0
    assert driver.lost_frames == lost
    assert sum(g.lost for b in blocks for g in b.gaps) == lost
    assert driver.sample_rate_hz == pytest.approx(1000, rel=0.05 if columns.startswith("x") else 1e-3)
    has_temp = "temp_c" in columns
    assert all((b.temp_c is not None) == has_temp for b in blocks if len(b))
    t = np.concatenate([b.t_mono_ns for b in blocks])
    assert np.all(np.diff(t) > 0)


def test_a_bridge_that_restarts_is_a_gap_and_its_clock_is_mapped_afresh(pty_pair):
    _SignallingSerial.opened = threading.Event()
    boots = [[encode_frame(seq, 7_000_000 + seq * 1000, (seq, -seq, boot)) for seq in range(700)] for boot in (1, 2)]
    frames = boots[0] + boots[1]  # the second boot starts again at seq 0, t_us 7 s

    def play():
        _SignallingSerial.opened.wait(10)
        for i in range(0, len(frames), 10):
            os.write(pty_pair.master, b"".join(frames[i : i + 10]))
            time.sleep(0.01)

    player = threading.Thread(target=play)
    driver = SerialSensor(
        SerialSettings(port=pty_pair.path, probe_s=0.1),
        serial_factory=lambda port, baud: _SignallingSerial(port, baud, timeout=0),
    )
    player.start()
    with driver:
        blocks = []
        while player.is_alive():
            blocks.append(driver.read(0.02))
        blocks += [driver.read(0.05) for _ in range(3)]
    raw = np.concatenate([b.accel_raw for b in blocks])
    assert raw.shape == (1400, 3)
    np.testing.assert_array_equal(raw[:, 2], [1] * 700 + [2] * 700)
    gaps = [g for b in blocks for g in b.gaps]
    assert [(g.kind, g.lost) for g in gaps] == [(GAP_DEVICE_RESTART, 0)]
    assert driver.restarts == 1 and driver.lost_frames == 0
    t = np.concatenate([b.t_mono_ns for b in blocks])
    assert np.all(np.diff(t) > 0)
    assert gaps[0].t_mono_ns == t[700]


class _CountingSerial(_SignallingSerial):
    """... that also counts the reads of the port (pyserial's, below the driver)."""

    reads = 0

    def read(self, size: int = 1) -> bytes:
        type(self).reads += 1
        return super().read(size)


# The 1 kHz bridge is a Python thread; the bench's feed process (tiltlink.bench.pty_feed) covers 3.2 kHz.
@pytest.mark.flaky(reruns=2)
@pytest.mark.parametrize("fmt", ["ascii", "binary"])
def test_a_read_of_a_tick_wakes_once_and_hands_out_every_sample_within_a_tick(pty_pair, fmt):
    """Issue 17: a 1 kHz bridge sending 2 ms bursts, read up to each 50 Hz tick's sample as `tiltlink run` reads."""
    _CountingSerial.opened = threading.Event()
    _CountingSerial.reads = 0
    rate_hz, burst, per_tick = 1000.0, 2, 20
    player = BridgePlayer(
        pty_pair.master, np.array([0, 0, 1.0]), fmt=fmt, chunk=burst, seconds=3.0, temp_c=None,
        start=_CountingSerial.opened,
    )  # fmt: skip
    settings = SerialSettings(port=pty_pair.path, format=fmt, scale=1 / COUNTS_PER_G, rate_hz=rate_hz, probe_s=0.2)
    driver = SerialSensor(settings, serial_factory=lambda port, baud: _CountingSerial(port, baud, timeout=0))
    player.start()
    with driver:
        delivered = heard = len(driver.read(0.02))  # what the rate probe heard
        before = (driver.waits, driver.port_reads, _CountingSerial.reads)
        reads = behind = 0
        while player.is_alive():
            wanted = per_tick - delivered % per_tick  # up to the next tick's sample (_read_s, align_reads)
            delivered += len(driver.read(wanted / rate_hz))
            reads += 1
            # Every sample written a tick before the read returned has been handed out (by sequence:
            # the player's count of the samples it has written, taken after the read returned).
            behind = max(behind, player.samples_written - per_tick - burst - delivered)
        after = (driver.waits, driver.port_reads, _CountingSerial.reads)
    waits, port_reads, serial_reads = (a - b for a, b in zip(after, before))

    assert reads > 50 and delivered > 2000
    assert behind <= per_tick  # a generous bound: one more tick (a loaded machine)
    # One sleep and one read of the port per tick, a rare short read aside (a burst later than the
    # margin); a reader woken by every 2 ms burst shows 10 of each per tick.
    ticks = (delivered - heard) / per_tick
    assert waits <= 1.3 * ticks, (waits, ticks, driver.short_reads)
    assert port_reads <= 1.3 * ticks and serial_reads <= 1.3 * ticks, (port_reads, serial_reads, ticks)


def test_clipping_range_is_raw_limits_times_scale():
    driver = SerialSensor(SerialSettings(port="x", scale=-0.5, raw_min=0, raw_max=1023))
    np.testing.assert_array_equal(driver._range[0], -511.5)
    np.testing.assert_array_equal(driver._range[1], 0.0)


def test_unplugged_bridge_raises_driver_error(pty_pair):
    _SignallingSerial.opened = threading.Event()
    player = BridgePlayer(pty_pair.master, np.array([0, 0, 1.0]), seconds=30, start=_SignallingSerial.opened)
    driver = SerialSensor(
        SerialSettings(port=pty_pair.path, probe_s=0.1),
        serial_factory=lambda port, baud: _SignallingSerial(port, baud, timeout=0),
    )
    player.start()
    with driver, pytest.raises(DriverError) as exc:
        driver.read(0.05)
        player.stop.set()
        player.join(5)
        os.close(pty_pair.master)  # the USB cable comes out: the port hangs up
        for _ in range(100):
            driver.read(0.02)
    message = str(exc.value)
    assert message.startswith(f"serial port {pty_pair.path}: device gone") and "\n" not in message


def test_a_bridge_that_stops_sending_raises_driver_error_after_the_timeout(pty_pair):
    _SignallingSerial.opened = threading.Event()
    player = BridgePlayer(pty_pair.master, np.array([0, 0, 1.0]), seconds=0.4, start=_SignallingSerial.opened)
    driver = SerialSensor(
        SerialSettings(port=pty_pair.path, probe_s=0.1, timeout_s=0.3),
        serial_factory=lambda port, baud: _SignallingSerial(port, baud, timeout=0),
    )
    player.start()
    with driver, pytest.raises(DriverError) as exc:
        for _ in range(100):  # the bridge hangs after 0.4 s; the port stays open
            driver.read(0.02)
    assert str(exc.value) == f"serial port {pty_pair.path}: no valid sample for 0.3 s (bridge stopped or unplugged)"


def test_a_silent_bridge_and_a_missing_port(pty_pair, tmp_path):
    with pytest.raises(DriverError, match=r"no valid binary samples in 0\.\d s \(check the baud rate"):
        SerialSensor(SerialSettings(port=pty_pair.path, probe_s=0.1, timeout_s=0.3)).open()
    with pytest.raises(DriverError, match=r"serial port .*/ttyNOPE does not exist \(`tiltlink sensors`"):
        SerialSensor(SerialSettings(port=str(tmp_path / "ttyNOPE"))).open()
    with pytest.raises(ConfigError, match=r"\[sensor.serial\] port is empty"):
        SerialSensor(SerialSettings()).open()


def test_serial_settings_are_validated():
    with pytest.raises(ConfigError, match=r"\[sensor\].serial.format = 'hex': must be one of ascii, binary"):
        config_from_dict({"sensor": {"serial": {"format": "hex"}}})
    with pytest.raises(ConfigError, match=r"\[sensor\].serial.columns = 'x,y': must be empty or a comma list"):
        config_from_dict({"sensor": {"serial": {"columns": "x,y"}}})
    config = config_from_dict({"sensor": {"driver": "serial", "serial": {"port": "/dev/ttyACM0"}}})
    assert isinstance(create_driver(config), SerialSensor)


# ----------------------------------------------------------------------------- tiltlink run, end to end

RUN_S = 5.0


@pytest.fixture(scope="module")
def serial_runs(tmp_path_factory):
    """Two `tiltlink run` processes, each reading its own pty bridge at 1 kHz: ascii and damaged binary."""
    tmp = tmp_path_factory.mktemp("serial_runs")
    cases = {
        "ascii": dict(fmt="ascii", columns="t_us,x,y,z", roll_deg=25.0, pitch_deg=-40.0, damage=True),
        "binary": dict(fmt="binary", columns="", roll_deg=150.0, pitch_deg=30.0, damage=True),  # upside-down
    }
    started = {}
    for name, case in cases.items():
        pty = Pty()
        m_tilt = gravity_from_roll_pitch(np.radians(case["roll_deg"]), np.radians(case["pitch_deg"]))
        player = BridgePlayer(
            pty.master,
            m_tilt,
            fmt=case["fmt"],
            columns=case["columns"] or "t_us,x,y,z",
            seconds=RUN_S + 15,
            damage=case["damage"],
            seed=len(name),
        )
        port = pty.path
        if name == "binary":  # as udev names a USB bridge: a stable link to the tty
            by_id = tmp / "serial" / "by-id"
            by_id.mkdir(parents=True)
            port = str(by_id / "usb-Arduino_LLC_Arduino_Uno_bridge-if00")
            os.symlink(pty.path, port)
        cfg = tmp / f"{name}.toml"
        cfg.write_text(
            '[sensor]\ndriver = "serial"\n'
            f'[sensor.serial]\nport = "{port}"\nformat = "{case["fmt"]}"\nscale = {1 / COUNTS_PER_G!r}\n'
            "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
            "[filter]\nlag_compensation = false\n"  # the driver's figures with the fixed low-pass (issue 8)
            '[rerun]\nsink = "off"\n'
        )
        listener = Listener()
        player.start()
        proc = subprocess.Popen(
            _tiltlink(
                "run", "--config", str(cfg), "--duration", str(RUN_S), "--connect", f"udpout:127.0.0.1:{listener.port}"
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=tmp,
            text=True,
        )
        started[name] = (case, m_tilt, pty, player, listener, proc)
    deadline = time.monotonic() + RUN_S + 40
    while time.monotonic() < deadline and any(v[-1].poll() is None for v in started.values()):
        for v in started.values():
            v[4].pump()
    results = {}
    for name, (case, m_tilt, pty, player, listener, proc) in started.items():
        if proc.poll() is None:
            proc.kill()
        _, err = proc.communicate(timeout=10)
        for _ in range(10):
            listener.pump()
        player.stop.set()
        player.join(5)
        listener.close()
        pty.close()
        results[name] = (case, m_tilt, listener, proc.returncode, err)
    return results


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ascii", "binary"])
def test_tiltlink_run_publishes_the_bridges_tilt(serial_runs, name):
    case, m_tilt, listener, code, err = serial_runs[name]
    assert code == 0, err[-2000:]
    assert "Traceback" not in err
    port = r"/dev/pts/\d+" if name == "ascii" else r"\S+/serial/by-id/usb-Arduino_LLC_Arduino_Uno_bridge-if00"
    assert re.search(rf"tiltlink started: serial {port} {case['fmt']} 1000(\.\d+)? Hz", err), err[-2000:]
    att = listener.messages["ATTITUDE"]
    # 50 Hz of ticks for most of the run (the process starts, then probes the port for 0.5 s).
    assert len(att) >= 0.5 * RUN_S * 50
    t_ms = np.array([a.time_boot_ms for a in att])
    # On the 50 Hz grid; a tick whose sample was lost is taken at the next one, 1 ms later.
    assert np.all(np.diff(t_ms) > 0) and np.all(t_ms % 20 <= 3) and np.mean(t_ms % 20 == 0) > 0.9
    roll_rad, pitch_rad = mav_roll_pitch_rad(m_tilt)
    assert np.degrees(np.max(np.abs([a.roll - roll_rad for a in att]))) < 0.3
    assert np.degrees(np.max(np.abs([a.pitch - pitch_rad for a in att]))) < 0.3
    alpha3, beta3 = seed_angles_deg(m_tilt)
    named = defaultdict(list)
    for msg in listener.messages["NAMED_VALUE_FLOAT"]:
        named[msg.name].append(msg.value)
    assert abs(len(named["TILT_PITCH"]) - len(att)) <= 2  # UDP: a datagram may drop on a loaded host
    assert np.max(np.abs(np.array(named["TILT_PITCH"]) - alpha3)) < 0.3
    assert np.max(np.abs(np.array(named["TILT_ROLL"]) - beta3)) < 0.3
    if name == "binary":
        assert abs(beta3) > 90  # the paper's full-range roll, beyond what ATTITUDE can say
        assert re.search(rf"serial {port}: [1-9]\d* lost frames", err), err[-2000:]


# ----------------------------------------------------------------------------- stream starts and the clock (issue 16)


def _play_bytes(master: int, opened: threading.Event, pieces: list[bytes], pause_s: float = 0.01) -> threading.Thread:
    """A thread writing ``pieces`` into the pty once the driver listens, one write per piece."""

    def play():
        opened.wait(10)
        for piece in pieces:
            try:
                os.write(master, piece)
            except OSError:  # the test closed the pty
                return
            time.sleep(pause_s)

    thread = threading.Thread(target=play, daemon=True)
    thread.start()
    return thread


def _signalling_driver(settings: SerialSettings) -> SerialSensor:
    _SignallingSerial.opened = threading.Event()
    return SerialSensor(settings, serial_factory=lambda port, baud: _SignallingSerial(port, baud, timeout=0))


def test_ascii_the_tail_of_a_line_cut_at_open_is_never_a_sample(pty_pair):
    """Issue 16 defect 3: the port opens inside `-52,0,999`; its tail `52,0,999` parses as a sample."""
    line = b"-52,0,999\n"
    driver = _signalling_driver(SerialSettings(port=pty_pair.path, format="ascii", probe_s=0.1))
    pieces = [line[1:]] + [line] * 300  # the first write is the tail of a line the driver did not see begin
    player = _play_bytes(
        pty_pair.master, _SignallingSerial.opened, [b"".join(pieces[i : i + 10]) for i in range(0, 301, 10)]
    )
    with driver:
        blocks = []
        while player.is_alive():
            blocks.append(driver.read(0.02))
        blocks += [driver.read(0.05) for _ in range(3)]
    raw = np.concatenate([b.accel_raw for b in blocks])
    assert len(raw) == 300 and np.all(raw == [-52, 0, 999])
    assert driver.bad_lines == 0 and driver.lost_frames == 0


def test_ascii_after_a_resync_the_rest_of_the_cut_line_is_dropped(pty_pair):
    """64 KiB without a line end is dropped as garbage; the line it ends inside is not a sample either."""
    line = b"-52,0,999\n"
    garbage = b"7" * 70_000  # no line end: the driver drops it and resynchronises on the next one
    pieces = [line * 20, garbage, b"5,0,999\n" + line * 20]
    driver = _signalling_driver(SerialSettings(port=pty_pair.path, format="ascii", columns="x,y,z", probe_s=0.1))
    player = _play_bytes(pty_pair.master, _SignallingSerial.opened, pieces, pause_s=0.05)
    with driver:
        blocks = []
        while player.is_alive():
            blocks.append(driver.read(0.02))
        blocks += [driver.read(0.05) for _ in range(3)]
    raw = np.concatenate([b.accel_raw for b in blocks])
    assert np.all(raw == [-52, 0, 999]) and len(raw) >= 39  # the first line after open is dropped too


def test_ascii_without_t_us_junk_lines_do_not_move_the_clock_or_count_as_lost(pty_pair):
    """Issue 16 defect 4: one junk line per valid line at 1 kHz; the clock is the samples', losses none."""
    n = 1500
    lines = [b"%d,0,4096\nzz,%d\n" % (i % 7, i) for i in range(n)]  # a junk line after every sample
    pieces = [b"".join(lines[i : i + 10]) for i in range(0, n, 10)]
    driver = _signalling_driver(SerialSettings(port=pty_pair.path, format="ascii", probe_s=0.2))
    player = _play_bytes(pty_pair.master, _SignallingSerial.opened, pieces)
    reads = []
    with driver:
        while player.is_alive():
            block = driver.read(0.02)
            reads.append((time.monotonic_ns(), block))
        assert driver.sample_rate_hz == pytest.approx(100 * 10 / 1.0, rel=0.5)  # ~10 samples / 10 ms
    blocks = [b for _, b in reads]
    t = np.concatenate([b.t_mono_ns for b in blocks])
    assert driver.lost_frames == 0 and not [g for b in blocks for g in b.gaps]
    assert driver.bad_lines >= n - 2
    assert np.all(np.diff(t) > 0)
    # Sample spacing is the sample period (the index clock counts samples, not lines): no 2x steps.
    spacing = np.diff(t)
    assert np.percentile(spacing, 99) < 1.5e9 / driver.sample_rate_hz
    # A sample is never stamped after the read that returned it.
    for read_ns, block in reads:
        if len(block):
            assert block.t_mono_ns[-1] <= read_ns


def test_binary_rate_probe_with_repeated_t_us_measures_samples_per_device_second(pty_pair):
    """Issue 16 defect 8: a bridge stamping two samples with each t_us (2 kHz on a 1 ms clock) is a 2 kHz sensor."""
    frames = [encode_frame(seq, 5_000_000 + (seq // 2) * 1000, (0, 0, 4096)) for seq in range(2000)]
    pieces = [b"".join(frames[i : i + 20]) for i in range(0, 2000, 20)]
    driver = _signalling_driver(SerialSettings(port=pty_pair.path, format="binary", probe_s=0.2))
    player = _play_bytes(pty_pair.master, _SignallingSerial.opened, pieces)
    with driver:
        assert driver.sample_rate_hz == pytest.approx(2000, rel=0.01)
        while player.is_alive():
            driver.read(0.02)


def test_binary_rate_probe_refuses_a_t_us_that_does_not_advance(pty_pair):
    """A t_us stuck at one value gives no rate: a clear error, not a 1e9 Hz sensor."""
    frames = [encode_frame(seq, 777, (0, 0, 4096)) for seq in range(1000)]
    pieces = [b"".join(frames[i : i + 10]) for i in range(0, 1000, 10)]
    driver = _signalling_driver(SerialSettings(port=pty_pair.path, format="binary", probe_s=0.1, timeout_s=0.5))
    _play_bytes(pty_pair.master, _SignallingSerial.opened, pieces)
    with pytest.raises(DriverError) as exc:
        driver.open()
    message = str(exc.value)
    assert message.startswith(f"serial port {pty_pair.path}: ") and "t_us" in message and "rate_hz" in message
    assert "\n" not in message


def _replug_run(tmp_path: Path, replugs: int, down_s: float = 0.0) -> dict:
    """`tiltlink run` on an ascii bridge (x,y,z, no t_us) written in random splits and replugged ``replugs`` times.

    ``down_s``: how long the bridge is unplugged each time (its port gone, no samples taken).
    """
    roll_deg, pitch_deg = 1.5, -3.0  # a small x: the tail of a cut line is a plausible sample (|m| ~ 1)
    m_tilt = gravity_from_roll_pitch(np.radians(roll_deg), np.radians(pitch_deg))
    link = str(tmp_path / "ttyBRIDGE")
    player = ReplugPlayer(link, m_tilt, replugs=replugs, down_s=down_s)
    cfg = tmp_path / "replug.toml"
    cfg.write_text(
        '[sensor]\ndriver = "serial"\nreconnect_min_s = 0.05\nreconnect_max_s = 0.2\n'
        f'[sensor.serial]\nport = "{link}"\nformat = "ascii"\nscale = {1 / COUNTS_PER_G!r}\n'
        "rate_hz = 1000\nprobe_s = 0.1\ntimeout_s = 0.5\n"
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        '[rerun]\nsink = "off"\n'
    )
    listener = Listener()
    player.start()
    duration_s = replugs * (player.session_s + down_s) + 3.0
    log = tmp_path / "tiltlink.log"  # a file, not a pipe: nobody reads a pipe until the run ends
    with log.open("w") as err_file:
        proc = subprocess.Popen(
            _tiltlink(
                "run",
                "--config",
                str(cfg),
                "--duration",
                str(duration_s),
                "--connect",
                f"udpout:127.0.0.1:{listener.port}",
            ),
            stdout=subprocess.DEVNULL,
            stderr=err_file,
            cwd=tmp_path,
        )
        deadline = time.monotonic() + duration_s + 60
        while proc.poll() is None and time.monotonic() < deadline:
            listener.pump()
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
    err = log.read_text()
    for _ in range(5):
        listener.pump()
    player.stop.set()
    player.join(5)
    listener.close()
    att = listener.messages["ATTITUDE"]
    roll_rad, pitch_rad = mav_roll_pitch_rad(m_tilt)
    error_deg = np.degrees(np.array([max(abs(a.roll - roll_rad), abs(a.pitch - pitch_rad)) for a in att]))
    t_ms = np.array([a.time_boot_ms for a in att], dtype=np.int64)
    received_s = np.array(listener.received_at["ATTITUDE"])
    return dict(
        player=player,
        down_s=down_s,
        code=proc.returncode,
        err=err,
        error_deg=error_deg,
        t_ms=t_ms,
        received_s=received_s,
        att=att,
    )


def _check_replug_run(run: dict, replugs: int) -> None:
    player, err = run["player"], run["err"]
    assert run["code"] == 0, err[-2000:]
    assert "Traceback" not in err
    assert player.replugs == replugs and player.cut_pieces > player.pieces // 2  # most writes end inside a line
    assert len(re.findall(r"sensor back", err)) >= replugs - 1, err[-3000:]
    back_lines = [line for line in err.splitlines() if "sensor back" in line]
    assert all("sensor back: serial " in line for line in back_lines), back_lines[:4]  # one line each, naming it
    error_deg, t_ms = run["error_deg"], run["t_ms"]
    assert len(t_ms) >= replugs * 10  # ATTITUDE from every session
    assert np.max(error_deg) < 0.5  # no ATTITUDE from a cut line's tail (or from one sample at a start)
    step_ms = np.diff(t_ms)
    assert np.all(step_ms > 0)  # time_boot_ms never goes back, across replugs too
    # On the 50 Hz grid: 20 ms apart in a session (a tick's sample can be 1 ms late); a longer step only
    # where the sensor was down (one per replug, a rare UDP drop aside) - never a clock running ahead.
    assert np.all(t_ms % 20 <= 2)
    assert np.sum(step_ms > 21) <= replugs + 2
    # time_boot_ms follows the host clock (the listener's time.monotonic is tiltlink's clock): a tick is
    # heard after its sample, by the processing time, or by up to probe_s for the samples of a reopened
    # port's rate probe. Over the run, time_boot_ms advances as the host clock does, down times included.
    boot_s = (t_ms - t_ms[0]) / 1e3
    heard_s = run["received_s"] - run["received_s"][0]
    span_s = heard_s[-1]
    assert np.all(boot_s <= heard_s + 0.5)  # never ahead of the wall clock (the first tick may be heard late)
    assert abs(boot_s[-1] - span_s) < 0.1 * span_s, (boot_s[-1], span_s)
    assert np.ptp(heard_s - boot_s) < 0.1 * span_s, np.ptp(heard_s - boot_s)
    if run["down_s"] > 0:  # after a down time of D, the next tick's time_boot_ms is about D later
        # Each reconnect seen steps by the down time at least (the last one may have sent nothing yet).
        seen = len(re.findall(r"sensor back:", err))  # replugs before tiltlink opened the port are not seen
        assert np.sum(step_ms >= 1e3 * run["down_s"]) >= seen - 1, (seen, np.sort(step_ms)[-seen:])


@pytest.mark.slow
@pytest.mark.flaky(reruns=2)
def test_tiltlink_run_across_replugs_of_an_ascii_bridge_written_in_random_splits(tmp_path):
    """Issue 16: 6 replugs of a bridge written in random pieces (most writes end inside a line); 100 when long."""
    _check_replug_run(_replug_run(tmp_path, 6), 6)


@pytest.mark.slow
@pytest.mark.flaky(reruns=2)
def test_tiltlink_run_across_replugs_time_boot_ms_follows_the_host_clock_through_down_times(tmp_path):
    """Issue 17: 4 replugs with the bridge unplugged 0.3 s each time: time_boot_ms steps by the down time."""
    _check_replug_run(_replug_run(tmp_path, 4, down_s=0.3), 4)


@pytest.mark.long
def test_tiltlink_run_across_100_replugs_of_an_ascii_bridge_written_in_random_splits(tmp_path):
    run = _replug_run(tmp_path, 100)
    _check_replug_run(run, 100)
