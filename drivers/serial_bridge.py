"""The ``serial`` driver: a microcontroller bridge on a serial port (pyserial), ascii or binary.

The wire formats are specified in ``drivers/PROTOCOL.md`` (the firmware's contract):

* ``ascii``: one sample per line, ``x,y,z`` | ``t_us,x,y,z`` | ``t_us,x,y,z,temp_c``, with a gyro
  ``x,y,z,gx,gy,gz`` | ``t_us,x,y,z,gx,gy,gz`` | ``t_us,x,y,z,temp_c,gx,gy,gz`` (or the columns named
  in ``[sensor.serial] columns``); lines starting with ``#`` are skipped.
* ``binary``: frames ``A5 5A len seq:u16 t_us:u32 x y z:i16|i32 [temp:i16 centi-degC] crc:u16``,
  little-endian, CRC-16/CCITT-FALSE over ``len`` .. the last payload byte; gyro frames (an odd
  ``len``) put a type byte ``'G'`` first and ``gx gy gz:i16`` after ``z``.

gx, gy, gz (either format) are multiplied by ``gyro_scale`` into rad/s, on the chip's axes.

Decoding works on whole buffers, so the Python cost is per read, not per sample: the usual read
(frames back to back, or lines of integers) is parsed by one kernel call (tiltlink/core/codec.c);
any other is searched with numpy (sync search, CRC and field extraction vectorised over the
frames) or line by line. A read that continues the last one without an event (no repeat, loss,
restart or jump) is timed as one clock segment; the others sample by sample.
x, y, z are multiplied by ``scale`` into the driver unit. Times: the device's ``t_us`` mapped to
the host's monotonic clock with drift correction (``timing.ClockMap``); without ``t_us``, the
sample index at the nominal rate, mapped the same way (de-jittered host time). Lost frames
(the sequence counter skipped) and bad lines become ``Gap`` events on the block.

Reading wakes once per read in the steady state: once the rate and the last sample's time are
known, ``read(duration_s)`` sleeps until the read's last sample is due (plus a margin for the
bridge's transfer bursts), takes everything waiting in one go and decodes it once; only a short
read waits again, for the next bytes, and for at most ``duration_s`` more (a bridge that stopped
still raises after ``timeout_s``, an unplugged one at the next read).
"""

from __future__ import annotations

import logging
import os
import re
import select
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tiltlink.core._kernel import ffi, lib
from tiltlink.drivers.base import Driver, DriverError
from tiltlink.drivers.timing import ClockMap, WakeMargin, unwrap_counter

from tiltlink.config import SerialSettings
from tiltlink.errors import ConfigError
from tiltlink.samples import GAP_CLOCK_JUMP, GAP_DEVICE_RESTART, GAP_LOST_FRAMES, Gap, SampleBlock

log = logging.getLogger(__name__)

SYNC = b"\xa5\x5a"
GYRO_FRAME_TYPE = 0x47  # 'G': the first payload byte of a gyro frame (whose len is odd; the old ones' even)
# payload length (the len byte) -> (axis width in bytes, temperature present, gyro present)
FRAME_LENGTHS = {
    12: (2, False, False),
    14: (2, True, False),
    18: (4, False, False),
    20: (4, True, False),
    19: (2, False, True),
    21: (2, True, True),
    25: (4, False, True),
    27: (4, True, True),
}
_SEQ_MODULUS = 1 << 16
_T_US_MODULUS = 1 << 32
# t_us stepping forward by more than the host time since the previous read plus this is a clock jump
# (no sample can be taken later than it is read); it covers the last sample's transfer delay.
CLOCK_JUMP_MARGIN_S = 0.1


def _crc_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint16)
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table[byte] = crc & 0xFFFF
    return table


def _crc_table16(table: np.ndarray) -> np.ndarray:
    """The register after 16 more bits: crc' = T16[crc ^ (b0 << 8 | b1)] (two bytes a step)."""
    crc = np.arange(1 << 16, dtype=np.uint16)
    for _ in range(2):
        crc = (crc << 8) ^ table[crc >> 8]
    return crc


_CRC_TABLE = _crc_table()
_CRC_TABLE16 = _crc_table16(_CRC_TABLE)
_KNOWN_LENGTH = np.isin(np.arange(256), list(FRAME_LENGTHS))  # len byte -> a frame length
_GYRO_LENGTH = np.isin(np.arange(256), [n for n, (_, _, gyro) in FRAME_LENGTHS.items() if gyro])


def crc16_ccitt_false(data: bytes | np.ndarray) -> int | np.ndarray:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, xorout 0); "123456789" -> 0x29B1.

    ``data`` bytes give an int; a (K, L) uint8 array gives (K,) CRCs, one per row (vectorised).
    """
    rows = np.frombuffer(data, dtype=np.uint8)[None, :] if isinstance(data, (bytes, bytearray)) else data
    crc = np.full(rows.shape[0], 0xFFFF, dtype=np.uint16)
    first = rows.shape[1] % 2
    if first:  # an odd length: one byte, then two at a time
        crc = (crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ rows[:, 0]) & 0xFF]
    for column in range(first, rows.shape[1], 2):
        crc = _CRC_TABLE16[crc ^ ((rows[:, column].astype(np.uint16) << 8) | rows[:, column + 1])]
    return int(crc[0]) if isinstance(data, (bytes, bytearray)) else crc


def encode_frame(
    seq: int,
    t_us: int,
    xyz: tuple[int, int, int],
    temp_c: float | None = None,
    wide: bool = False,
    gyro: tuple[int, int, int] | None = None,
) -> bytes:
    """One binary frame (PROTOCOL.md), as the firmware sends it; with ``gyro`` (int16 counts) a gyro frame."""
    axis = "<i" if wide else "<h"
    payload = bytearray()
    if gyro is not None:
        payload.append(GYRO_FRAME_TYPE)
    payload += int(seq % _SEQ_MODULUS).to_bytes(2, "little")
    payload += int(t_us % _T_US_MODULUS).to_bytes(4, "little")
    for v in xyz:
        payload += np.array(v, dtype=axis).tobytes()
    for v in gyro or ():
        payload += np.array(v, dtype="<i2").tobytes()
    if temp_c is not None:
        payload += np.array(round(temp_c * 100), dtype="<i2").tobytes()
    body = bytes([len(payload)]) + bytes(payload)
    return SYNC + body + int(crc16_ccitt_false(body)).to_bytes(2, "little")


@dataclass
class Decoded:
    """What one buffer held: per sample arrays, and what was thrown away."""

    raw: np.ndarray  # (N, 3) float64, before scale
    t_us: np.ndarray | None = None  # (N,) int64 device microseconds (wrapping), if sent
    seq: np.ndarray | None = None  # (N,) int64 sequence counter (wrapping), binary only
    temp_c: np.ndarray | None = None  # (N,) float64
    gyro: np.ndarray | None = None  # (N, 3) float64 raw gyro counts, before gyro_scale (NaN: a frame without)
    consumed: int = 0  # bytes of the buffer used up (the rest is an incomplete frame or line)
    bad_crc: int = 0  # binary: frames with a valid header whose CRC failed
    noise_bytes: int = 0  # binary: bytes outside any valid frame
    bad_lines: int = 0  # ascii: lines that are not a sample (wrong field count, not numbers)
    comments: list[str] = field(default_factory=list)  # ascii: '#' lines, for the log


def decode_binary(buffer: bytes) -> Decoded:
    """Finds every valid frame in ``buffer`` (vectorised); see PROTOCOL.md for the layout."""
    clean = _clean_frames(buffer)
    if clean is not None:  # the usual case: frames back to back, parsed in one C call
        return clean
    arr = np.frombuffer(buffer, dtype=np.uint8)
    n = arr.size
    empty = Decoded(raw=np.zeros((0, 3)), t_us=np.zeros(0, np.int64), seq=np.zeros(0, np.int64))
    if n < 2:
        empty.consumed = 0 if n and arr[-1] == 0xA5 else n
        empty.noise_bytes = empty.consumed  # a lone byte that cannot start a frame is noise too
        return empty
    cand = np.flatnonzero((arr[:-1] == 0xA5) & (arr[1:] == 0x5A))
    has_len = cand + 2 < n
    lengths = np.where(has_len, arr[np.minimum(cand + 2, n - 1)], 0).astype(np.int64)
    # A gyro frame's length is known only with its type byte (an odd len with another type: a false sync).
    has_type = cand + 3 < n
    type_ok = ~has_type | (arr[np.minimum(cand + 3, n - 1)] == GYRO_FRAME_TYPE)
    known = _KNOWN_LENGTH[lengths] & (~_GYRO_LENGTH[lengths] | type_ok)
    size = 5 + lengths
    complete = has_len & known & (cand + size <= n)
    starts, ends, parts = [], [], []
    bad_crc_positions = []
    for length, (width, has_temp, has_gyro) in FRAME_LENGTHS.items():
        pos = cand[complete & (lengths == length)]
        if pos.size == 0:
            continue
        body = arr[pos[:, None] + np.arange(2, 3 + length)]  # len byte + payload, (K, length + 1)
        received = arr[pos + 3 + length].astype(np.uint16) | (arr[pos + 4 + length].astype(np.uint16) << 8)
        ok = crc16_ccitt_false(body) == received
        bad_crc_positions.append(np.stack([pos[~ok], pos[~ok] + 5 + length]))
        pos, body = pos[ok], body[ok]
        if pos.size == 0:
            continue
        payload = np.ascontiguousarray(body[:, 2:] if has_gyro else body[:, 1:])  # after the type byte
        seq = payload[:, 0:2].copy().view("<u2")[:, 0].astype(np.int64)
        t_us = payload[:, 2:6].copy().view("<u4")[:, 0].astype(np.int64)
        end_axes = 6 + 3 * width
        axes = payload[:, 6:end_axes].copy().view("<i2" if width == 2 else "<i4").astype(np.float64)
        if has_gyro:
            rates = payload[:, end_axes : end_axes + 6].copy().view("<i2").astype(np.float64)
            end_axes += 6
        else:
            rates = np.full((pos.size, 3), np.nan)
        temp = (
            payload[:, end_axes : end_axes + 2].copy().view("<i2")[:, 0] / 100.0
            if has_temp
            else np.full(pos.size, np.nan)
        )
        starts.append(pos)
        ends.append(pos + 5 + length)
        parts.append((seq, t_us, axes, temp, np.full(pos.size, has_temp), rates, np.full(pos.size, has_gyro)))
    if starts:
        start = np.concatenate(starts)
        order = np.argsort(start, kind="stable")
        start = start[order]
        end = np.concatenate(ends)[order]
        seq, t_us, axes, temp, has_temp, rates, has_gyro = (
            np.concatenate([p[i] for p in parts])[order] for i in range(7)
        )
        # Frames never overlap; a frame starting inside an earlier valid one is a false sync.
        previous_end = np.maximum.accumulate(np.concatenate([[-1], end[:-1]]))
        keep = start >= previous_end
        start, end, seq, t_us, axes, temp, has_temp, rates, has_gyro = (
            a[keep] for a in (start, end, seq, t_us, axes, temp, has_temp, rates, has_gyro)
        )
    else:
        start = end = seq = t_us = np.zeros(0, np.int64)
        axes, temp, has_temp, rates, has_gyro = (
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros(0, bool),
            np.zeros((0, 3)),
            np.zeros(0, bool),
        )
    last_end = int(end[-1]) if end.size else 0
    # Keep an incomplete frame at the end for the next read.
    pending = cand[(cand >= last_end) & ~complete & (~has_len | known)]
    if pending.size:
        consumed = int(pending[0])
    else:
        consumed = n - 1 if arr[-1] == 0xA5 and n - 1 >= last_end else n
    bad, bad_end = np.concatenate(bad_crc_positions, axis=1) if bad_crc_positions else np.zeros((2, 0), np.int64)
    if bad.size and start.size:  # a candidate overlapping a valid frame is a false sync (noise), not a bad frame
        j = np.searchsorted(start, bad_end, side="left") - 1
        overlaps = (j >= 0) & (end[np.maximum(j, 0)] > bad)
        bad, bad_end = bad[~overlaps], bad_end[~overlaps]
    # A damaged candidate reaching into the kept tail may yet overlap a frame completed by the next
    # read: it is kept too and judged then. Candidates in the kept tail are counted with that read.
    while bad.size:
        waiting = (bad < consumed) & (bad_end > consumed)
        if not waiting.any():
            break
        consumed = int(bad[waiting].min())
    bad = bad[bad < consumed]
    return Decoded(
        raw=axes,
        t_us=t_us,
        seq=seq,
        temp_c=temp if has_temp.any() else None,
        gyro=rates if has_gyro.any() else None,
        consumed=consumed,
        bad_crc=int(bad.size),
        noise_bytes=consumed - int(np.sum(end - start)),
    )


def _clean_frames(buffer: bytes) -> Decoded | None:
    """What ``buffer`` holds when it is valid frames back to back and the start of one (codec.c), else None."""
    most = len(buffer) // 17 + 1  # the shortest frame: 17 bytes
    seq, t_us, raw = np.empty(most, np.int64), np.empty(most, np.int64), np.empty((most, 3))
    temp, gyro, consumed = np.empty(most), np.empty((most, 3)), ffi.new("int64_t *")
    frames = lib.tl_parse_binary_frames(
        buffer,
        len(buffer),
        most,
        *(ffi.from_buffer("int64_t[]", a) for a in (seq, t_us)),
        *(ffi.from_buffer("double[]", a) for a in (raw, temp, gyro)),
        consumed,
    )
    if frames < 0:
        return None
    temp, gyro = temp[:frames], gyro[:frames]
    return Decoded(
        raw=raw[:frames],
        t_us=t_us[:frames],
        seq=seq[:frames],
        temp_c=temp if not np.isnan(temp).all() else None,
        gyro=gyro if not np.isnan(gyro).all() else None,
        consumed=int(consumed[0]),
    )


def decode_ascii(buffer: bytes, columns: tuple[str, ...]) -> Decoded:
    """Parses the complete lines of ``buffer`` with the given column names (PROTOCOL.md, ascii)."""
    cut = buffer.rfind(b"\n") + 1
    chunk = buffer[:cut]
    width = len(columns)
    out = Decoded(raw=np.zeros((0, 3)), consumed=cut)
    if not chunk:
        return out
    numbers = _decimal_lines(chunk, width)
    if numbers is not None:  # the usual case: whole lines of integer counts, parsed in one C call
        return _ascii_columns(out, numbers.reshape(-1, width), columns)
    arr = np.frombuffer(chunk, dtype=np.uint8)
    newlines = np.flatnonzero(arr == 10)
    commas = np.concatenate([[0], np.cumsum(arr == 44)[newlines]])
    per_line = np.diff(commas)
    line_starts = np.concatenate([[0], newlines[:-1] + 1])
    comment = arr[line_starts] == 35  # '#'
    values: np.ndarray | None = None
    # The fast path only for text made of number characters (float() alone would also take "1_0",
    # form feeds, a CR inside a line); anything else goes line by line against _NUMBER.
    plain = chunk.replace(b"\r\n", b"\n")
    if not comment.any() and np.all(per_line == width - 1) and not plain.translate(None, _NUMBER_BYTES):
        try:
            values = np.array(plain.replace(b"\n", b",")[:-1].split(b","), dtype=np.float64)
        except ValueError:
            values = None
    if values is not None:
        table = values.reshape(-1, width)
    else:  # comments or damaged lines in this buffer: the slow path, line by line
        rows = []
        for line in chunk.split(b"\n")[:-1]:
            text = line.strip(b" \t\r")
            if text.startswith(b"#"):
                out.comments.append(text.decode("utf-8", "replace"))
                continue
            if not text:
                continue
            fields = text.split(b",")
            if len(fields) == width and all(_NUMBER.fullmatch(f) for f in fields):
                rows.append([float(f) for f in fields])
            else:
                out.bad_lines += 1
        table = np.array(rows, dtype=np.float64).reshape(-1, width)
    return _ascii_columns(out, table, columns)


def _decimal_lines(chunk: bytes, width: int) -> np.ndarray | None:
    """(rows * width,) values when every line of ``chunk`` is ``width`` plain decimals (codec.c), else None."""
    max_rows = chunk.count(b"\n")
    values = np.empty(max_rows * width)
    rows = lib.tl_parse_decimal_lines(chunk, len(chunk), width, ffi.from_buffer("double[]", values), max_rows)
    return values[: rows * width] if rows >= 0 else None


def _ascii_columns(out: Decoded, table: np.ndarray, columns: tuple[str, ...]) -> Decoded:
    """The parsed (N, width) table's columns into ``out``; lines whose t_us is not a sample time are bad."""
    if "t_us" in columns:
        t = table[:, columns.index("t_us")]
        sample_time = (t >= 0) & (t < 2.0**53) & (t == np.floor(t))  # an exact integer (not NaN or inf)
        if not sample_time.all():
            out.bad_lines += int(np.sum(~sample_time))
            table = table[sample_time]
        out.t_us = table[:, columns.index("t_us")].astype(np.int64) % _T_US_MODULUS
    x = columns.index("x")
    xyz = slice(x, x + 3) if columns[x : x + 3] == ("x", "y", "z") else [x, columns.index("y"), columns.index("z")]
    out.raw = table[:, xyz]
    if "temp_c" in columns:
        out.temp_c = table[:, columns.index("temp_c")]
    if "gx" in columns:
        out.gyro = table[:, [columns.index("gx"), columns.index("gy"), columns.index("gz")]]
    return out


# One ascii field (PROTOCOL.md): a decimal integer or fraction, or nan/inf as printf writes a failed
# reading (the pipeline rejects it as non-finite), with spaces or tabs around it.
_NUMBER = re.compile(rb"[ \t]*[+-]?(\d+\.?\d*([eE][+-]?\d+)?|\.\d+([eE][+-]?\d+)?|nan|inf|infinity)[ \t]*", re.I)
_NUMBER_BYTES = b"0123456789+-.eE \t,\nnNaAiIfFtTyY"  # every byte such a line may hold

# The column sets told apart by the field count (PROTOCOL.md, ascii); each count names one set.
AUTO_COLUMNS = {
    3: ("x", "y", "z"),
    4: ("t_us", "x", "y", "z"),
    5: ("t_us", "x", "y", "z", "temp_c"),
    6: ("x", "y", "z", "gx", "gy", "gz"),
    7: ("t_us", "x", "y", "z", "gx", "gy", "gz"),
    8: ("t_us", "x", "y", "z", "temp_c", "gx", "gy", "gz"),
}


class SerialSensor(Driver):
    """A bridge on ``[sensor.serial] port``; see the module docstring and PROTOCOL.md."""

    name = "serial"

    def __init__(
        self,
        settings: SerialSettings,
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        serial_factory: Callable[..., Any] | None = None,
    ) -> None:
        self.settings = settings
        self.port = settings.port
        self._clock_ns = clock_ns
        self._serial_factory = serial_factory
        self._serial: Any = None
        self._buffer = b""
        self._columns: tuple[str, ...] = ()
        self._clock = ClockMap()
        self._last_seq: int | None = None
        self._last_t_us: int | None = None
        self._index = 0  # samples since open (incl. lost ones): the device clock without t_us
        # ascii: the next bytes may start inside a line (after open, after dropping garbage): skip to a line end
        self._resync = True
        # The rate probe's device clock: sample periods (incl. lost samples) over device microseconds
        self._probing = False
        self._probe_periods = 0
        self._probe_span_us = 0
        self._pending: list[SampleBlock] = []
        self._last_data_ns = 0
        scale = settings.scale
        low, high = sorted((settings.raw_min * scale, settings.raw_max * scale))
        self._range = (np.full(3, low), np.full(3, high))
        # Diagnostics (the reliability issue reads these).
        self.lost_frames = 0
        self.bad_crc = 0
        self.noise_bytes = 0
        self.bad_lines = 0
        self.restarts = 0
        self.clock_jumps = 0  # t_us jumped (back with the sequence counter going on, or forward): resynced
        self.has_gyro = False  # the probe at open saw gyro samples (gx,gy,gz columns or gyro frames)
        self.resync_bytes = 0  # ascii: bytes skipped up to a line end after open or a resync (a cut line)
        self._last_read_ns: int | None = None  # host time of the previous read with device times
        self._last_sample_ns: int | None = None  # host time of the newest sample handed out
        self._margin = WakeMargin()  # after a read's last sample is due: the bridge's bursts (USB CDC ~2 ms)
        # Wake-up accounting (tests count these, not time): blocking waits (a sleep or a select with a
        # timeout) and reads from the port; reads that found fewer samples than asked for when due.
        self.waits = 0
        self.port_reads = 0
        self.short_reads = 0

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        s = self.settings
        if not s.port:
            raise ConfigError("[sensor.serial] port is empty: name the bridge's port (`tiltlink sensors` lists them)")
        if self._serial_factory is None and not os.path.exists(s.port):
            raise DriverError(_missing_port_text(s.port))
        try:
            if self._serial_factory is not None:
                self._serial = self._serial_factory(s.port, s.baud)
            else:
                import serial  # pyserial

                self._serial = serial.Serial(s.port, s.baud, timeout=0)
            self._serial.reset_input_buffer()  # bytes from before we listened are stale
            self._buffer, self._resync = b"", True  # and the first bytes after it may start inside a line
        except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
            raise DriverError(f"serial port {s.port}: cannot open: {_reason(exc)}") from exc
        if s.columns:
            self._columns = tuple(c.strip() for c in s.columns.split(","))
        try:
            self._probe()
        except BaseException:
            self.close()
            raise

    def _probe(self) -> None:
        """Listens for probe_s: checks the format and measures the rate; the data is kept."""
        s = self.settings
        start_ns = self._clock_ns()
        self._last_data_ns = start_ns
        blocks = []
        measure = s.rate_hz <= 0
        self._probing = True
        try:
            while True:
                blocks.append(self._read_block(s.probe_s, allow_empty=True))
                got = sum(len(b) for b in blocks)
                waited_s = (self._clock_ns() - start_ns) / 1e9
                # Measuring from t_us: listen on until it has advanced over a few sample periods.
                timed = not (measure and self._device_time) or (self._probe_span_us > 0 and self._probe_periods >= 2)
                if got >= 2 and waited_s >= s.probe_s and timed:
                    break
                if waited_s >= s.timeout_s:
                    if got >= 2:
                        raise DriverError(
                            f"serial port {s.port}: t_us did not advance over {got} samples in {waited_s:.1f} s: "
                            "no sample rate (send the sample time in microseconds, drivers/PROTOCOL.md, "
                            "or set [sensor.serial] rate_hz)"
                        )
                    raise DriverError(
                        f"serial port {s.port}: no valid {s.format} samples in {waited_s:.1f} s "
                        f"(check the baud rate ({s.baud}), [sensor.serial] format and the bridge's power)"
                    )
        finally:
            self._probing = False
        self._pending = [b for b in blocks if len(b)]
        self.has_gyro = any(b.gyro_rad_s is not None for b in self._pending)
        listened_s = (self._clock_ns() - start_ns) / 1e9
        arrival_hz = (got + sum(g.lost for b in blocks for g in b.gaps)) / listened_s
        if s.rate_hz > 0:
            self.sample_rate_hz = float(s.rate_hz)
        elif self._device_time:
            # Sample periods (the counter's, incl. lost frames) per device second: a repeated or
            # jittery t_us cannot make it absurd, as the median interval could (1 ns: "1e9 Hz").
            self.sample_rate_hz = self._probe_periods / (self._probe_span_us / 1e6)
            if not 0.5 < self.sample_rate_hz / arrival_hz < 2.0:
                raise DriverError(
                    f"serial port {s.port}: t_us gives {self.sample_rate_hz:.6g} Hz but samples arrive at "
                    f"{arrival_hz:.6g} Hz (t_us must be the sample time in microseconds, drivers/PROTOCOL.md; "
                    "or set [sensor.serial] rate_hz)"
                )
        else:  # host arrival: samples over the time listened
            self.sample_rate_hz = float(got / listened_s)
        log.info(
            "serial %s: %s, %.1f Hz",
            s.port,
            s.format if s.format == "binary" else ",".join(self._columns),
            self.sample_rate_hz,
        )

    def close(self) -> None:
        if self._serial is not None:
            log.info(
                "serial %s: %d lost frames, %d bad CRC, %d noise bytes, %d bad lines, %d restarts, %d clock jumps",
                self.port,
                self.lost_frames,
                self.bad_crc,
                self.noise_bytes,
                self.bad_lines,
                self.restarts,
                self.clock_jumps,
            )
            try:
                self._serial.close()
            except OSError:
                log.debug("serial %s: close failed (already gone)", self.port)
            self._serial = None

    def describe(self) -> str:
        gyro = " with gyro" if self.has_gyro else ""
        return f"serial {self.port} {self.settings.format} {self.sample_rate_hz:.6g} Hz{gyro}"

    # ------------------------------------------------------------------ reading

    def read(self, duration_s: float) -> SampleBlock:
        if self._pending:
            blocks, self._pending = self._pending, []
            return _concat(blocks, self._range)
        if self._last_sample_ns is None or self.sample_rate_hz <= 0:
            return self._read_block(duration_s)
        return self._read_when_due(duration_s)

    def _read_when_due(self, duration_s: float) -> SampleBlock:
        """The next ``duration_s`` of samples: one sleep until the last is due, one read of what is waiting.

        Short (the bridge's burst is late): waits on the port for the rest, at most ``duration_s``
        more, and reads again; what it has then is returned (empty blocks raise after timeout_s).
        """
        want = max(1, round(duration_s * self.sample_rate_hz))
        margin_ns = round(self._margin.for_read(duration_s) * 1e9)
        due_ns = self._last_sample_ns + round(want / self.sample_rate_hz * 1e9) + margin_ns
        now_ns = self._clock_ns()
        due_ns = min(due_ns, now_ns + round(duration_s * 1e9) + margin_ns)  # never a longer sleep than the read
        give_up_ns = max(due_ns, now_ns) + round(duration_s * 1e9)
        if due_ns > now_ns:
            self.waits += 1
            time.sleep((due_ns - now_ns) / 1e9)
        chunks = [self._buffer]
        binary = self.settings.format == "binary"
        got = self._buffer.count(SYNC) if binary else 0  # a frame begun in the last read ends in this one
        while True:
            data = self._read_waiting()
            chunks.append(data)
            got += data.count(SYNC) if binary else data.count(b"\n")
            if got >= want:
                break
            now_ns = self._clock_ns()
            if now_ns >= give_up_ns:
                break
            if len(chunks) == 2:  # the first read after the sleep was short
                self.short_reads += 1
                self._margin.short()
            self._wait_readable((give_up_ns - now_ns) / 1e9)
        if got >= want and len(chunks) == 2:
            self._margin.full()
        return self._finish_read(b"".join(chunks), allow_empty=False)

    def _read_block(self, duration_s: float, allow_empty: bool = False) -> SampleBlock:
        deadline = self._clock_ns() + round(duration_s * 1e9)
        chunks = [self._buffer]
        while True:
            remaining_s = (deadline - self._clock_ns()) / 1e9
            if remaining_s <= 0:
                break
            chunks.append(self._wait_and_read(remaining_s))
        return self._finish_read(b"".join(chunks), allow_empty)

    def _finish_read(self, data: bytes, allow_empty: bool) -> SampleBlock:
        host_ns = self._clock_ns()
        block = self._decode(data, host_ns)
        if len(block):
            self._last_data_ns = host_ns
            self._last_sample_ns = int(block.t_mono_ns[-1])
        elif not allow_empty and (host_ns - self._last_data_ns) / 1e9 > self.settings.timeout_s:
            raise DriverError(
                f"serial port {self.port}: no valid sample for {self.settings.timeout_s:g} s "
                "(bridge stopped or unplugged)"
            )
        return block

    def _wait_and_read(self, timeout_s: float) -> bytes:
        """Waits up to ``timeout_s`` for bytes and reads what is there (b"" on timeout)."""
        if not self._wait_readable(timeout_s):
            return b""
        return self._read_waiting()

    def _wait_readable(self, timeout_s: float) -> bool:
        self.waits += 1
        try:
            ready, _, _ = select.select([self._serial.fileno()], [], [], timeout_s)
        except (OSError, ValueError, TypeError) as exc:  # a closed port
            raise DriverError(f"serial port {self.port}: device gone: {_reason(exc)}") from exc
        return bool(ready)

    def _read_waiting(self) -> bytes:
        """Everything the port holds now, without waiting (a hung-up port raises DriverError)."""
        ser = self._serial
        self.port_reads += 1
        try:  # pyserial with timeout=0: b"" when nothing is waiting, SerialException when hung up
            return bytes(ser.read(max(1, ser.in_waiting)))
        except (OSError, ValueError, TypeError) as exc:  # SerialException (disconnect), EIO, closed port
            raise DriverError(f"serial port {self.port}: device gone: {_reason(exc)}") from exc

    def _decode(self, data: bytes, host_ns: int) -> SampleBlock:
        s = self.settings
        if s.format == "binary":
            decoded = decode_binary(data)
            self.bad_crc += decoded.bad_crc
            self.noise_bytes += decoded.noise_bytes
        else:
            if self._resync:
                data = self._skip_to_line_end(data)
                if self._resync:
                    return _empty(self._range)
            if not self._columns:
                self._columns = _auto_columns(data)
                if not self._columns:
                    self._buffer = data[-4096:]
                    return _empty(self._range)
            decoded = decode_ascii(data, self._columns)
            self.bad_lines += decoded.bad_lines
            for text in decoded.comments:
                log.info("serial %s: %s", self.port, text)
        self._buffer = data[decoded.consumed :]
        if len(self._buffer) > 1 << 16:  # no line end / frame in 64 KiB: garbage, drop it
            self._buffer = b""
            self._resync = s.format == "ascii"  # and the line it ends inside
        n = decoded.raw.shape[0]
        gaps: list[Gap] = []
        if n == 0:
            # A damaged line is not a lost sample period: without t_us nothing tells whether it
            # replaced a sample or came on top; with t_us the next sample's step tells.
            return _empty(self._range)
        raw, temp, t_us, gyro = decoded.raw, decoded.temp_c, decoded.t_us, decoded.gyro
        steady_ns = self._steady_times(t_us, decoded.seq, host_ns)
        if steady_ns is not None:  # nothing repeated, lost, restarted or jumped: one clock segment
            return self._sample_block(steady_ns, raw, temp, gyro, ())
        if decoded.seq is None and t_us is not None:  # ascii: a line repeated (same t_us) is dropped
            previous = np.concatenate([[self._last_t_us if self._last_t_us is not None else t_us[0] - 1], t_us[:-1]])
            fresh = (t_us - previous) % _T_US_MODULUS != 0
            if not fresh.all():
                raw, t_us = raw[fresh], t_us[fresh]
                temp = temp[fresh] if temp is not None else None
                gyro = gyro[fresh] if gyro is not None else None
                n = raw.shape[0]
                if n == 0:
                    return _empty(self._range)
        index_offset = np.zeros(n, np.int64)  # lost samples before each sample (for the index clock)
        if decoded.seq is not None:
            keep, lost_before, restart_at = self._sequence(decoded.seq)
            raw, index_offset, lost_before, restart_at = (
                raw[keep],
                index_offset[keep],
                lost_before[keep],
                restart_at[keep],
            )
            temp = temp[keep] if temp is not None else None
            gyro = gyro[keep] if gyro is not None else None
            t_us = t_us[keep] if t_us is not None else None
            index_offset = np.cumsum(lost_before)
            n = raw.shape[0]
            if n == 0:
                return _empty(self._range)
        elif t_us is not None:  # ascii with t_us: a lost line shows as a longer step of t_us
            lost_before = self._lost_from_t_us(t_us)
            index_offset = np.cumsum(lost_before)
            restart_at = np.zeros(n, bool)
        else:  # ascii without t_us: the index clock counts the samples received, bad lines are not periods
            lost_before = np.zeros(n, np.int64)
            restart_at = np.zeros(n, bool)
        t_ns, restart_at, jump_at = self._times(t_us, index_offset, restart_at, host_ns)
        lost_before = np.where(restart_at, 0, lost_before)  # a restarted counter says nothing of losses
        if decoded.seq is None:  # ascii: a t_us that restarted or jumped says nothing of losses either
            lost_before = np.where(jump_at, 0, lost_before)
        for i in np.flatnonzero(lost_before):
            gaps.append(Gap(int(t_ns[i]), int(lost_before[i]), GAP_LOST_FRAMES))
        for i in np.flatnonzero(restart_at):
            gaps.append(Gap(int(t_ns[i]), 0, GAP_DEVICE_RESTART))
        for i in np.flatnonzero(jump_at):
            gaps.append(Gap(int(t_ns[i]), 0, GAP_CLOCK_JUMP))
        self.lost_frames += int(lost_before.sum())
        if gaps:
            gaps.sort(key=lambda g: g.t_mono_ns)
        return self._sample_block(t_ns, raw, temp, gyro, tuple(gaps))

    def _sample_block(
        self, t_ns: np.ndarray, raw: np.ndarray, temp: np.ndarray | None, gyro: np.ndarray | None, gaps: tuple
    ) -> SampleBlock:
        s = self.settings
        return SampleBlock(
            t_mono_ns=t_ns,
            accel_raw=raw * s.scale,
            temp_c=temp,
            gyro_rad_s=gyro * s.gyro_scale if gyro is not None else None,
            range_low=self._range[0],
            range_high=self._range[1],
            gaps=gaps,
        )

    def _steady_times(self, t_us: np.ndarray | None, seq: np.ndarray | None, host_ns: int) -> np.ndarray | None:
        """Host times of a read that continues the last one without an event, else None (``_decode`` then
        looks at each sample). Without an event (the conditions of ``_sequence``, ``_lost_from_t_us`` and
        ``_times`` checked on the extreme steps) every step is kept and the whole read is one segment of
        the clock, unwrapped from the last sample: the same times, from a few whole-array operations."""
        last = self._last_t_us
        if t_us is None or last is None or self._probing:
            return None
        largest = ffi.new("int64_t *")
        if seq is not None:  # binary: the counter steps by one frame each time
            seq_c = ffi.from_buffer("int64_t[]", seq)
            if (
                self._last_seq is None
                or lib.tl_counter_steps(seq_c, len(seq), self._last_seq, _SEQ_MODULUS, ffi.NULL, largest) != 1
                or largest[0] != 1
            ):
                return None
        unwrapped = np.empty(len(t_us), np.int64)
        t_c, out_c = ffi.from_buffer("int64_t[]", t_us), ffi.from_buffer("int64_t[]", unwrapped)
        low = lib.tl_counter_steps(t_c, len(t_us), last, _T_US_MODULUS, out_c, largest)
        high = largest[0]
        elapsed_us = (host_ns - self._last_read_ns) / 1e3 if self._last_read_ns is not None else np.inf
        if high > elapsed_us + CLOCK_JUMP_MARGIN_S * 1e6 or high >= _T_US_MODULUS // 2:  # a jump, or back
            return None
        if seq is None:  # ascii: no repeated line, no lost one (at most 1.5 sample periods a step)
            rate = self.sample_rate_hz or self.settings.rate_hz
            if low == 0 or rate <= 0 or np.rint(high / (1e6 / rate)) > 1:
                return None
        else:
            self._last_seq = int(seq[-1])
        self._last_read_ns = host_ns
        self._last_t_us = int(unwrapped[-1])
        device_s = unwrapped / 1e6
        self._clock.observe(float(device_s[-1]), host_ns)
        return self._clock.to_host_ns(device_s)

    def _skip_to_line_end(self, data: bytes) -> bytes:
        """ascii after open or a resync: drops the bytes up to and including the first line end.

        They may be the tail of a line whose start was never received (``52,0,999`` from
        ``-52,0,999``), which would parse as a sample. No line end yet: all of it is dropped.
        """
        cut = data.find(b"\n") + 1
        if cut == 0:
            self.resync_bytes += len(data)
            return b""
        self.resync_bytes += cut
        self._resync = False
        return data[cut:]

    def _lost_from_t_us(self, t_us: np.ndarray) -> np.ndarray:
        """ascii with t_us: the samples missing before each (a step of k sample periods: k - 1 lost)."""
        previous = np.concatenate([[self._last_t_us if self._last_t_us is not None else t_us[0]], t_us[:-1]])
        step_us = (t_us - previous) % _T_US_MODULUS
        forward = (step_us > 0) & (step_us < _T_US_MODULUS // 2)
        rate = self.sample_rate_hz or self.settings.rate_hz
        if rate > 0:
            period_us = 1e6 / rate
        elif np.count_nonzero(forward) >= 2:  # probing: the block's typical step
            period_us = float(np.median(step_us[forward]))
        else:
            return np.zeros(t_us.shape[0], np.int64)
        lost = np.rint(step_us / period_us).astype(np.int64) - 1
        return np.where(forward, np.maximum(lost, 0), 0)

    @property
    def _device_time(self) -> bool | None:
        if self.settings.format == "binary":
            return True
        return ("t_us" in self._columns) if self._columns else None

    def _sequence(self, seq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sequence counter -> (keep, lost frames before each, restart flags): duplicates dropped."""
        previous = np.concatenate([[self._last_seq if self._last_seq is not None else seq[0] - 1], seq[:-1]])
        step = (seq - previous) % _SEQ_MODULUS
        restart = step > _SEQ_MODULUS // 2  # the counter went back: the bridge restarted
        keep = step != 0  # a repeated frame
        lost = np.where(restart | ~keep, 0, step - 1)
        self._last_seq = int(seq[-1])
        return keep, lost, restart

    def _times(
        self, t_us: np.ndarray | None, index_offset: np.ndarray, restart: np.ndarray, host_ns: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Host times of the samples, where the device restarted, and where its clock jumped.

        A restart: the sequence counter went back (binary), or t_us did (ascii: no counter to tell).
        A clock jump: t_us went back while the counter went on (binary), or t_us stepped forward by
        more than the host time since the previous read plus CLOCK_JUMP_MARGIN_S (either format).
        Either way the clock is mapped afresh from that sample on: times never go back or run ahead.
        """
        n = index_offset.shape[0]
        jump = np.zeros(n, bool)
        if t_us is None:
            index = self._index + np.arange(n) + index_offset
            self._index = int(index[-1]) + 1
            rate = self.sample_rate_hz or self.settings.rate_hz or 1000.0
            device_s = index / rate
            self._clock.observe(float(device_s[-1]), host_ns)
            # The index clock is only as good as the rate: never let it run ahead of the reads.
            return self._clock.to_host_ns(device_s, not_after_ns=host_ns), restart, jump
        # A step back of more than half the counter's range is a restart or a jump, not a wrap.
        previous = np.concatenate([[self._last_t_us if self._last_t_us is not None else t_us[0]], t_us[:-1]])
        step_us = (t_us - previous) % _T_US_MODULUS
        back = step_us > _T_US_MODULUS // 2
        elapsed_us = (host_ns - self._last_read_ns) / 1e3 if self._last_read_ns is not None else np.inf
        self._last_read_ns = host_ns
        jump = ~back & (step_us > elapsed_us + CLOCK_JUMP_MARGIN_S * 1e6)
        if self.settings.format == "binary":
            jump |= back & ~restart  # the counter goes on: the clock jumped, the bridge did not restart
        else:
            restart = restart | back
        cuts = np.flatnonzero(restart | jump)
        parts = []
        for first, last in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [n]])):
            if first == last:
                continue
            if restart[first] or jump[first]:  # map the clock afresh; earlier samples keep their times
                self.restarts += int(restart[first])
                self.clock_jumps += int(jump[first] and not restart[first])
                self._clock = _continue_clock(self._clock)
                self._last_t_us = None
            unwrapped = unwrap_counter(t_us[first:last], self._last_t_us, _T_US_MODULUS)
            if self._probing:  # sample periods (the lost ones too) and device time, for the rate
                offsets = index_offset[first:last]
                self._probe_periods += last - first - 1 + int(offsets[-1] - offsets[0])
                self._probe_span_us += int(unwrapped[-1] - unwrapped[0])
                if self._last_t_us is not None:  # the step from the previous read's last sample
                    self._probe_periods += 1 + int(offsets[0])
                    self._probe_span_us += int(unwrapped[0]) - self._last_t_us
            self._last_t_us = int(unwrapped[-1])
            device_s = unwrapped / 1e6
            self._clock.observe(float(device_s[-1]), host_ns)
            parts.append(self._clock.to_host_ns(device_s))
        return np.concatenate(parts), restart, jump & ~restart


def _continue_clock(old: ClockMap) -> ClockMap:
    new = ClockMap(bin_s=old.bin_s, min_span_s=old.min_span_s)
    new._last_ns = old._last_ns  # keep times increasing across the restart
    return new


def _auto_columns(data: bytes) -> tuple[str, ...]:
    for line in data.split(b"\n")[:-1]:
        text = line.strip()
        if not text or text.startswith(b"#"):
            continue
        fields = text.split(b",")
        try:
            [float(f) for f in fields]
        except ValueError:
            continue
        if len(fields) in AUTO_COLUMNS:
            return AUTO_COLUMNS[len(fields)]
    return ()


def _missing_port_text(port: str) -> str:
    """A port that does not exist, by its full path; a bare name (``ttyUSB0``) is most likely meant under /dev."""
    full = os.path.abspath(port)
    hint = "`tiltlink sensors` lists the ports found"
    under_dev = os.path.join("/dev", port)
    if not os.path.isabs(port) and os.path.exists(under_dev):
        return f"serial port {full} does not exist (did you mean {under_dev}? {hint})"
    return f"serial port {full} does not exist ({hint})"


def _reason(exc: BaseException) -> str:
    return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__


def _empty(ranges: tuple[np.ndarray, np.ndarray]) -> SampleBlock:
    return SampleBlock(np.zeros(0, np.int64), np.zeros((0, 3)), range_low=ranges[0], range_high=ranges[1])


def _concat(blocks: list[SampleBlock], ranges: tuple[np.ndarray, np.ndarray]) -> SampleBlock:
    if len(blocks) == 1:
        return blocks[0]
    temps = [b.temp_c for b in blocks]
    gyros = [b.gyro_rad_s if b.gyro_rad_s is not None else np.full((len(b), 3), np.nan) for b in blocks]
    has_gyro = any(b.gyro_rad_s is not None for b in blocks)
    return SampleBlock(
        t_mono_ns=np.concatenate([b.t_mono_ns for b in blocks]),
        accel_raw=np.concatenate([b.accel_raw for b in blocks]),
        temp_c=np.concatenate(temps) if all(t is not None for t in temps) else None,  # type: ignore[arg-type]
        gyro_rad_s=np.concatenate(gyros) if has_gyro else None,
        range_low=ranges[0],
        range_high=ranges[1],
        gaps=tuple(g for b in blocks for g in b.gaps),
    )
