"""Fuzzing the byte parsers: the CSV reader and both serial bridge formats (ascii, binary).

Each parser is fed, in-process, streams built from known samples and then damaged (bit flips,
inserted and deleted bytes, truncation, spans replaced or spliced from elsewhere in the
stream), and pure random bytes. What must hold for every input:

* no exception escapes except the driver's own error type (InputError for the CSV reader;
  the serial decoders raise nothing at all: damage is counted, never raised);
* no sample is invented from bad bytes. Binary: every accepted sample is one of the originals
  whose whole frame is intact in the damaged stream, in stream order (so a frame with a bad CRC is
  never accepted), and every intact original frame is accepted; the only other thing that may be
  accepted is a frame whose CRC is correct by chance (CRC-16: about 1 in 65536 damaged
  candidates), which is counted and checked to be a well-formed frame present in the input byte
  for byte. ASCII: the accepted samples are exactly those of an independent line-by-line reference
  parser of PROTOCOL.md's grammar (and a line left intact gives its original sample). CSV: the
  rows handed out, and the error raised, equal an independent reference reader's.

The default run pushes 20 000 seeded inputs through each parser (generated from precomputed
pools) plus a short hypothesis run; ``pytest -m long`` pushes 100 000 seeded inputs and 100 000
hypothesis examples through each; TILTLINK_FUZZ_INPUTS=N sets another seeded count for both.
"""

from __future__ import annotations

import binascii
import csv
import functools
import io
import math
import os
import re
import struct
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tiltlink.drivers import csv_file
from tiltlink.drivers.csv_file import CsvSensor
from tiltlink.drivers.serial_bridge import SerialSensor, decode_ascii, decode_binary

from tiltlink.config import CsvSettings, SerialSettings
from tiltlink.errors import InputError

# Seeded inputs per parser: a fifth of the full count in the default run, the full 100 000 each under
# -m long. TILTLINK_FUZZ_INPUTS=N sets another count for both; -m long also runs hypothesis with
# 100 000 examples each.
_INPUTS = os.environ.get("TILTLINK_FUZZ_INPUTS")
CI_INPUTS = int(_INPUTS) if _INPUTS else 20_000
FULL_INPUTS = int(_INPUTS) if _INPUTS else 100_000
LONG_EXAMPLES = 100_000  # per parser, hypothesis, under -m long

# ----------------------------------------------------------------------------- damage

# One damage step: (kind, where in [0, 1), a length or count, bytes to put in).
Op = tuple[int, float, int, bytes]
FLIP, INSERT, DELETE, TRUNCATE_HEAD, TRUNCATE_TAIL, REPLACE, SPLICE, DUPLICATE = range(8)


def damage(data: bytes, ops: list[Op]) -> bytes:
    """Applies the damage steps in order (positions are fractions of the current length)."""
    out = bytearray(data)
    for kind, where, size, payload in ops:
        n = len(out)
        at = int(where * n) if n else 0
        if kind == FLIP and n:
            for k in range(max(1, size % 4)):  # 1-3 bits, near each other
                i = min(n - 1, at + k * (size % 7))
                out[i] ^= 1 << ((size + 3 * k) % 8)
        elif kind == INSERT:
            out[at:at] = payload
        elif kind == DELETE:
            del out[at : at + size]
        elif kind == TRUNCATE_HEAD:
            del out[: min(at, size)]
        elif kind == TRUNCATE_TAIL:
            del out[n - min(n - at, size) :]
        elif kind == REPLACE:
            out[at : at + len(payload)] = payload
        elif kind == SPLICE and n:  # a span of the stream copied over another place of it
            src = int((where * 7919.0) % 1.0 * n)
            piece = bytes(out[src : src + size])
            out[at : at + size] = piece
        elif kind == DUPLICATE and n:
            out[at:at] = bytes(out[at : at + size])
    return bytes(out)


class Draws:
    """Seeded random numbers drawn in bulk (numpy), handed out one at a time: the per-input cost of
    generating a damaged input is a few list lookups, not dozens of Generator calls."""

    def __init__(self, seed: int, size: int = 1 << 16) -> None:
        self._rng = np.random.default_rng(seed)
        self._size = size
        self._refill()

    def _refill(self) -> None:
        self._u = self._rng.random(self._size).tolist()
        self._bytes = self._rng.bytes(self._size * 4)
        self._i = 0
        self._b = 0

    def random(self) -> float:
        if self._i >= self._size:
            self._refill()
        self._i += 1
        return self._u[self._i - 1]

    def integers(self, low: int, high: int | None = None) -> int:
        if high is None:
            low, high = 0, low
        return low + int(self.random() * (high - low))

    def bytes(self, n: int) -> bytes:
        if self._b + n > len(self._bytes):
            self._refill()
        self._b += n
        return self._bytes[self._b - n : self._b]

    def choice_bytes(self, alphabet: bytes, n: int) -> bytes:
        return bytes(alphabet[b % len(alphabet)] for b in self.bytes(n))


def random_ops(rng: Draws, count: int, alphabet: bytes) -> list[Op]:
    ops = []
    for _ in range(count):
        kind = rng.integers(8)
        size = rng.integers(1, 40)
        n = rng.integers(1, 12)
        payload = rng.choice_bytes(alphabet, n) if alphabet and rng.random() < 0.5 else rng.bytes(n)
        ops.append((kind, rng.random(), size, payload))
    return ops


op_strategy = st.tuples(
    st.integers(0, 7), st.floats(0, 1, exclude_max=True), st.integers(1, 40), st.binary(min_size=1, max_size=12)
)

# ----------------------------------------------------------------------------- binary: reference encoder

# payload length -> (axis struct code, temperature present); PROTOCOL.md's table, written out again.
LAYOUTS = {12: ("h", False), 14: ("h", True), 18: ("i", False), 20: ("i", True)}


def ref_frame(length: int, seq: int, t_us: int, xyz: tuple[int, int, int], temp_centi: int | None) -> bytes:
    """PROTOCOL.md's frame built with struct and binascii's CRC-CCITT (init 0xFFFF = CCITT-FALSE)."""
    axis, has_temp = LAYOUTS[length]
    body = struct.pack(f"<BHI3{axis}", length, seq, t_us, *xyz)
    if has_temp:
        body += struct.pack("<h", temp_centi)
    return b"\xa5\x5a" + body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))


@dataclass
class BinaryStream:
    frames: list[bytes]
    keys: list[tuple]  # (seq, t_us, x, y, z, temp_c or nan-marker)

    @property
    def data(self) -> bytes:
        return b"".join(self.frames)


def _key(seq: int, t_us: int, x: float, y: float, z: float, temp: float) -> tuple:
    return (int(seq), int(t_us), float(x), float(y), float(z), None if math.isnan(temp) else round(temp * 100))


POOL_FRAMES = 4096  # frames per pool; an input is a slice of one pool


@functools.cache
def binary_pool(kind: int) -> tuple[BinaryStream, dict]:
    """Frames of one layout (kind 0-3) or mixed layouts (kind 4), consecutive samples with a few
    skipped sequence numbers and sync bytes inside some payloads; and key -> index."""
    rng = np.random.default_rng(1000 + kind)
    lengths = list(LAYOUTS)
    seq = int(rng.integers(1 << 16))
    t_us = int(rng.integers(1 << 32))
    frames, keys = [], []
    for _ in range(POOL_FRAMES):
        length = lengths[int(rng.integers(4))] if kind == 4 else lengths[kind]
        axis, has_temp = LAYOUTS[length]
        bound = 1 << (15 if axis == "h" else 31)
        xyz = [int(v) for v in rng.integers(-bound, bound, 3)]
        if rng.random() < 0.05:  # sync bytes A5 5A inside the payload
            xyz[0] = 0x5AA5 if axis == "h" else 0x5AA5A55A
        temp = int(rng.integers(-4000, 12500)) if has_temp else None
        frames.append(ref_frame(length, seq, t_us, tuple(xyz), temp))
        keys.append((seq, t_us, *map(float, xyz), temp))
        seq = (seq + 1 + (rng.random() < 0.05)) & 0xFFFF
        t_us = (t_us + 1000) & 0xFFFFFFFF
    stream = BinaryStream(frames, keys)
    return stream, {k: i for i, k in enumerate(keys)}


def binary_slice(kind: int, start: int, n: int) -> BinaryStream:
    pool, _ = binary_pool(kind)
    start = start % (POOL_FRAMES - n)
    return BinaryStream(pool.frames[start : start + n], pool.keys[start : start + n])


def decode_binary_stream(data: bytes, cuts: list[int]) -> tuple[list[tuple], int, int]:
    """decode_binary fed as the driver feeds it: pieces, the unconsumed rest carried to the next."""
    keys: list[tuple] = []
    bad_crc = noise = 0
    carry = b""
    for start, stop in zip([0, *cuts], [*cuts, len(data)]):
        buffer = carry + data[start:stop]
        d = decode_binary(buffer)
        assert 0 <= d.consumed <= len(buffer)
        assert d.raw.shape == (len(d.seq), 3) and len(d.t_us) == len(d.seq)
        temp = d.temp_c if d.temp_c is not None else np.full(len(d.seq), np.nan)
        keys += [_key(*row) for row in zip(d.seq, d.t_us, d.raw[:, 0], d.raw[:, 1], d.raw[:, 2], temp)]
        bad_crc += d.bad_crc
        noise += d.noise_bytes
        carry = buffer[d.consumed :]
    return keys, bad_crc, noise


@dataclass
class Tally:
    inputs: int = 0
    accepted: int = 0
    collisions: int = 0  # damaged candidates whose CRC matched by chance (a valid frame, present in the input)
    errors: int = 0  # the driver's own error raised (CSV)


def check_binary(
    stream: BinaryStream, damaged: bytes, cuts: list[int], tally: Tally, compare_whole: bool = True
) -> None:
    got, bad_crc, noise = decode_binary_stream(damaged, cuts)
    if cuts and compare_whole:
        assert (got, bad_crc, noise) == decode_binary_stream(damaged, []), "in pieces != at once"
    # Where each original frame is intact in the damaged stream (frames are distinct: seq/t_us differ).
    index = {k: i for i, k in enumerate(stream.keys)}
    pos = 0
    expected_positions = [damaged.find(frame) for frame in stream.frames]
    accepted_spans = []
    collision = False
    for key in got:
        i = index.get(key)
        if i is None:
            # Not an original: only acceptable as a well-formed frame whose CRC is right, in the input.
            seq, t_us, x, y, z, temp = key
            candidates = [
                ref_frame(length, seq, t_us, (int(x), int(y), int(z)), temp)
                for length, (axis, has_temp) in LAYOUTS.items()
                if has_temp == (temp is not None) and (axis == "i" or max(abs(x), abs(y), abs(z)) < 1 << 15)
            ]
            hits = [damaged.find(c, pos) for c in candidates]
            assert any(h >= 0 for h in hits), f"invented sample {key} (no valid frame in the input)"
            at = min(h for h in hits if h >= 0)
            tally.collisions += 1
            collision = True
            accepted_spans.append((at, at + len(candidates[hits.index(at)])))
            pos = at + 1
            continue
        at = damaged.find(stream.frames[i], pos)
        assert at >= 0, f"sample {key} accepted but its frame is not intact in the input (after byte {pos})"
        accepted_spans.append((at, at + len(stream.frames[i])))
        pos = at + 1
    tally.accepted += len(got)
    if not collision:
        # Completeness: every intact original frame is accepted (its CRC is right, nothing valid overlaps it).
        # Two intact frames can share a byte (a deletion made the CRC's last byte, 0xA5 by chance, the
        # next frame's sync): a byte belongs to one frame, so only the first of the two can be accepted.
        accepted = set(got)
        for key, at, frame in zip(stream.keys, expected_positions, stream.frames):
            if at < 0 or key in accepted:
                continue
            shared = any(s < at + len(frame) and at < e for s, e in accepted_spans)
            assert shared, f"intact frame {key} at byte {at} not accepted"


def run_binary(rng: Draws, tally: Tally) -> None:
    stream = binary_slice(rng.integers(5), rng.integers(POOL_FRAMES), rng.integers(0, 24))
    damaged = damage(stream.data, random_ops(rng, rng.integers(0, 6), b"\xa5\x5a\x0c\x0e\x12\x14"))
    cuts = sorted(rng.integers(0, len(damaged) + 1) for _ in range(rng.integers(0, 3) if rng.random() < 0.25 else 0))
    check_binary(stream, damaged, cuts, tally, compare_whole=rng.random() < 0.1)
    tally.inputs += 1


# ----------------------------------------------------------------------------- ascii: reference parser

_NUMBER = re.compile(rb"[ \t]*[+-]?(\d+\.?\d*([eE][+-]?\d+)?|\.\d+([eE][+-]?\d+)?|nan|inf|infinity)[ \t]*", re.I)


def ref_ascii(data: bytes, columns: tuple[str, ...]) -> tuple[list[tuple], int]:
    """PROTOCOL.md's ascii grammar, line by line: (samples as tuples of the columns, bad lines).

    A line is complete when it ends with ``\\n``; ``#`` starts a comment; blank lines are nothing;
    otherwise exactly len(columns) comma-separated numbers (decimal, or nan/inf as a firmware's
    printf writes a failed reading), ``t_us`` a non-negative integer below 2**53.
    """
    rows, bad = [], 0
    for line in data.split(b"\n")[:-1]:
        text = line.strip(b" \t\r")
        if not text or text.startswith(b"#"):
            continue
        fields = text.split(b",")
        if len(fields) != len(columns) or not all(_NUMBER.fullmatch(f) for f in fields):
            bad += 1
            continue
        values = [float(f) for f in fields]
        if "t_us" in columns:
            t = values[columns.index("t_us")]
            if not (math.isfinite(t) and 0 <= t < 2**53 and t == math.floor(t)):
                bad += 1
                continue
            values[columns.index("t_us")] = int(t) % (1 << 32)
        rows.append(tuple(values))
    return rows, bad


def _ascii_rows(d, columns: tuple[str, ...]) -> list[tuple]:
    cols = {"x": d.raw[:, 0], "y": d.raw[:, 1], "z": d.raw[:, 2]}
    if d.t_us is not None:
        cols["t_us"] = d.t_us
    if d.temp_c is not None:
        cols["temp_c"] = d.temp_c
    return [tuple(_plain(cols[c][i]) for c in columns) for i in range(len(d.raw))]


def _plain(v: object) -> object:
    return int(v) if isinstance(v, np.integer) else float(v)


def _same_rows(a: list[tuple], b: list[tuple]) -> bool:
    return len(a) == len(b) and all(
        len(r) == len(s) and all((x == y) or (x != x and y != y) for x, y in zip(r, s)) for r, s in zip(a, b)
    )


ASCII_COLUMNS = [("x", "y", "z"), ("t_us", "x", "y", "z"), ("t_us", "x", "y", "z", "temp_c"), ("x", "y", "z", "temp_c")]


@functools.cache
def ascii_pool(which: int) -> tuple[list[bytes], list[tuple | None]]:
    """Lines a bridge sends with ASCII_COLUMNS[which] (a few comments, some CRLF), and each line's sample."""
    columns = ASCII_COLUMNS[which]
    rng = np.random.default_rng(2000 + which)
    lines: list[bytes] = []
    rows: list[tuple | None] = []
    t_us = int(rng.integers(1 << 32))
    for _ in range(POOL_FRAMES):
        if rng.random() < 0.05:
            lines.append(b"# bridge v1, 1000 Hz\n")
            rows.append(None)
            continue
        values = {
            "t_us": t_us,
            "x": int(rng.integers(-2048, 2048)),
            "y": float(np.round(rng.normal(), 4)),
            "z": int(rng.integers(0, 1024)),
            "temp_c": float(np.round(rng.uniform(-40, 85), 2)),
        }
        t_us = (t_us + 1000) % (1 << 32)
        lines.append(",".join(repr(values[c]) for c in columns).encode() + (b"\r\n" if rng.random() < 0.1 else b"\n"))
        rows.append(tuple(float(values[c]) if c != "t_us" else values[c] for c in columns))
    return lines, rows


def ascii_stream(which: int, start: int, n: int) -> tuple[list[bytes], list[tuple]]:
    lines, rows = ascii_pool(which)
    start = start % (POOL_FRAMES - n)
    return lines[start : start + n], [r for r in rows[start : start + n] if r is not None]


def check_ascii(lines: list[bytes], damaged: bytes, columns: tuple[str, ...], cuts: list[int]) -> int:
    """Feeds damaged bytes through decode_ascii in pieces (carrying the rest) against the reference."""
    got, bad, carry = [], 0, b""
    for start, stop in zip([0, *cuts], [*cuts, len(damaged)]):
        buffer = carry + damaged[start:stop]
        d = decode_ascii(buffer, columns)
        assert 0 <= d.consumed <= len(buffer)
        got += _ascii_rows(d, columns)
        bad += d.bad_lines
        carry = buffer[d.consumed :]
    want, want_bad = ref_ascii(damaged, columns)
    assert _same_rows(got, want), f"decode_ascii {got} != reference {want} for {damaged!r}"
    assert bad == want_bad
    return len(got)


def run_ascii(rng: Draws, tally: Tally) -> None:
    which = rng.integers(len(ASCII_COLUMNS))
    columns = ASCII_COLUMNS[which]
    lines, rows = ascii_stream(which, rng.integers(POOL_FRAMES), rng.integers(0, 16))
    data = b"".join(lines)
    damaged = damage(data, random_ops(rng, rng.integers(0, 5), b"0123456789,.-+e\n\r# nai"))
    cuts = sorted(rng.integers(0, len(damaged) + 1) for _ in range(rng.integers(0, 3)))
    tally.accepted += check_ascii(lines, damaged, columns, cuts)
    if damaged == data:  # undamaged: exactly the original samples
        assert _same_rows(ref_ascii(damaged, columns)[0], rows)
    tally.inputs += 1


# ----------------------------------------------------------------------------- CSV: reference reader

CSV_HEADERS = ["time_s,x,y,z", "time_s,x,y,z,temp_c", "x,time_s,extra,y,z", "time_s,x,y,z,temp_c,label"]


def ref_csv(raw: bytes) -> tuple[list[tuple], str | None]:
    """The rows SPEC §7's input CSV holds, read row by row with the csv module, and the first error.

    The error is the message's tail after the path (e.g. ``:7: x is not a number: 'a'``).
    """
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:  # the rows of the complete lines before the bad byte, then this error
        valid = raw[: exc.start]
        rows, error = ref_csv(valid[: valid.rfind(b"\n") + 1])
        return rows, error or f": not UTF-8 text ({exc.reason})"
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: list[tuple] = []

    def next_row():
        for row in reader:
            if row and not (len(row) == 1 and not row[0].strip()):
                return row
        return None

    try:
        header = next_row()
        if header is None:
            return [], ": empty file (expected a header row time_s,x,y,z)"
        names = [h.strip() for h in header]
        missing = [c for c in ("time_s", "x", "y", "z") if c not in names]
        if missing:
            return [], f":1: header lacks column(s) {','.join(missing)} (expected time_s,x,y,z[,temp_c])"
        wanted = ["time_s", "x", "y", "z"] + (["temp_c"] if "temp_c" in names else [])
        last = None
        while True:
            row = next_row()
            if row is None:
                break
            line = reader.line_num
            if len(row) != len(names):
                return rows, f":{line}: expected {len(names)} fields, found {len(row)}"
            values = []
            for name in wanted:
                field = row[names.index(name)].strip()
                try:
                    values.append(float(field))
                except ValueError:
                    return rows, f":{line}: {name} is not a number: {field!r}"
            t = values[0]
            if not math.isfinite(t):
                return rows, f":{line}: time_s is not finite: {row[names.index('time_s')].strip()!r}"
            if abs(t) >= 9e9:  # seconds: beyond int64 nanoseconds
                return rows, f":{line}: time_s {t:g} is out of range (|time_s| < 9e9 s)"
            if last is not None and t <= last:
                return rows, f":{line}: time_s {t:g} does not increase (previous {last:g})"
            last = t
            rows.append(tuple(values))
    except csv.Error as exc:
        return rows, f":{reader.line_num}: malformed CSV: {exc}"
    return rows, None


@functools.cache
def csv_pool(which: int) -> list[str]:
    """Data rows (text, no line end) under CSV_HEADERS[which], times increasing by 1 ms."""
    names = CSV_HEADERS[which].split(",")
    rng = np.random.default_rng(3000 + which)
    out = []
    t = float(np.round(rng.uniform(0, 100), 3))
    for _ in range(POOL_FRAMES):
        values = {
            "time_s": repr(t),
            "x": repr(float(np.round(rng.normal(1.5, 0.3), 5))),
            "y": repr(float(np.round(rng.normal(1.5, 0.3), 5))),
            "z": str(int(rng.integers(0, 1024))),
            "temp_c": repr(float(np.round(rng.uniform(-40, 85), 2))),
            "extra": "7",
            "label": '"a,b"' if rng.random() < 0.02 else "ok",
        }
        t = float(np.round(t + 0.001, 6))
        out.append(",".join(values[c] for c in names))
    return out


def csv_text(which: int, start: int, n: int, crlf: bool = False, final_newline: bool = True) -> str:
    rows = csv_pool(which)
    start = start % (POOL_FRAMES - n)
    sep = "\r\n" if crlf else "\n"
    return sep.join([CSV_HEADERS[which], *rows[start : start + n]]) + (sep if final_newline else "")


def read_csv_driver(path, chunk_chars: int) -> tuple[list[tuple], str | None]:
    """Every row the CSV driver hands out (unpaced, as replay reads it) and the error it raised."""
    rows: list[tuple] = []
    sensor = CsvSensor(CsvSettings(path=str(path), block_samples=int(1 + chunk_chars % 7)), realtime=False)
    old = csv_file.CHUNK_CHARS
    csv_file.CHUNK_CHARS = chunk_chars
    try:
        sensor.open()
        while not sensor.exhausted:
            block = sensor.read(0.01)
            temp = block.temp_c if block.temp_c is not None else None
            for i in range(len(block)):
                row = (block.t_mono_ns[i] / 1e9, *map(float, block.accel_raw[i]))
                rows.append(row + ((float(temp[i]),) if temp is not None else ()))
    except InputError as exc:
        text = str(exc)
        assert text.startswith(str(path)), text
        return rows, text[len(str(path)) :]
    finally:
        csv_file.CHUNK_CHARS = old
        sensor.close()
    return rows, None


def check_csv(raw: bytes, path, chunk_chars: int, tally: Tally) -> None:
    path.write_bytes(raw)
    got, error = read_csv_driver(path, chunk_chars)
    want, want_error = ref_csv(raw)
    block_samples = 1 + chunk_chars % 7
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError:
        # Text is decoded a chunk at a time: the rows handed out are some of the good ones, in order, and
        # the error is the undecodable byte (or a bad row met before it).
        assert error is not None, raw
        assert got == want[: len(got)] or _same_rows(got, want[: len(got)]), (got, want, raw)
        tally.errors += 1
        tally.inputs += 1
        return
    if want_error is not None and len(want) < block_samples:
        assert (got, error) == ([], want_error), (
            got,
            error,
            want_error,
            raw,
        )  # a bad row in the first block fails open
    elif len(want) < 2:
        assert (got, error) == ([], ": needs at least 2 samples to know the sample rate"), (got, error, raw)
    else:
        if want_error is not None:  # the block holding the bad row is not handed out (as row by row)
            want = want[: len(want) // block_samples * block_samples]
        assert len(got) == len(want), (got, want, raw)
        assert error == want_error, (error, want_error, raw)
        for g, w in zip(got, want):
            assert g[1:] == w[1:] or _same_rows([g[1:]], [w[1:]]), (g, w)
            assert abs(g[0] - w[0]) <= 1e-9 * max(1.0, abs(w[0])), (g, w)
    tally.errors += error is not None
    tally.accepted += len(got)
    tally.inputs += 1


def run_csv(rng: Draws, path, tally: Tally) -> None:
    which = rng.integers(len(CSV_HEADERS))
    text = csv_text(which, rng.integers(POOL_FRAMES), rng.integers(0, 14), rng.random() < 0.1, rng.random() < 0.9)
    damaged = damage(text.encode(), random_ops(rng, rng.integers(0, 4), b'0123456789,.-e\n\r" nai'))
    check_csv(damaged, path, rng.integers(8, 200), tally)


def fast_dir(tmp_path):
    """A RAM-backed folder when there is one: rewriting one small file on a journaling disk costs ~0.3 ms."""
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK):
        return Path(tempfile.mkdtemp(dir=shm))
    return tmp_path


# ----------------------------------------------------------------------------- the seeded runs


def _report(name: str, tally: Tally, elapsed_s: float) -> None:
    print(
        f"\n{name}: {tally.inputs} inputs, {tally.accepted} samples accepted, "
        f"{tally.collisions} CRC collisions, {tally.errors} driver errors, {elapsed_s:.1f} s"
    )


def _seeded_binary(inputs: int) -> None:
    rng = Draws(20261213)
    tally = Tally()
    start = time.perf_counter()
    while tally.inputs < inputs - inputs // 10:
        run_binary(rng, tally)
    random_tally = Tally()
    np_rng = np.random.default_rng(5)
    while random_tally.inputs < inputs // 10:  # pure random bytes, half of them sync-rich
        data = rng.bytes(rng.integers(0, 400))
        if rng.random() < 0.5:
            arr = np.frombuffer(data, np.uint8).copy()
            arr[np_rng.random(arr.size) < 0.2] = 0xA5
            arr[np.flatnonzero(arr == 0xA5)[:-1] + 1] = 0x5A
            data = arr.tobytes()
        check_binary(BinaryStream([], []), data, [len(data) // 2], random_tally)
        random_tally.inputs += 1
    _report("binary", tally, time.perf_counter() - start)
    assert tally.inputs + random_tally.inputs >= inputs
    assert random_tally.accepted == random_tally.collisions  # from random bytes: only chance-valid frames
    # Chance CRC matches are rare: far below one per thousand inputs (expected ~ 1 per 65536 candidates).
    assert tally.collisions + random_tally.collisions <= inputs // 1000


def _seeded_ascii(inputs: int) -> None:
    rng = Draws(7)
    tally = Tally()
    start = time.perf_counter()
    while tally.inputs < inputs - inputs // 10:
        run_ascii(rng, tally)
    while tally.inputs < inputs:
        data = rng.choice_bytes(b"0123456789,.-+eE\n\r# \tnaif_x\x00\xff\x0c", rng.integers(0, 200))
        columns = ASCII_COLUMNS[rng.integers(len(ASCII_COLUMNS))]
        tally.accepted += check_ascii([], data, columns, [len(data) // 3])
        tally.inputs += 1
    _report("ascii", tally, time.perf_counter() - start)
    assert tally.inputs >= inputs


def _seeded_csv(inputs: int, tmp_path: Path) -> None:
    rng = Draws(11)
    tally = Tally()
    path = fast_dir(tmp_path) / "fuzz.csv"
    start = time.perf_counter()
    while tally.inputs < inputs - inputs // 10:
        run_csv(rng, path, tally)
    while tally.inputs < inputs:
        body = rng.choice_bytes(b'0123456789,.-e\n\r" natime_sxyz\xff\xc3', rng.integers(0, 200))
        check_csv(b"time_s,x,y,z\n" + body if rng.random() < 0.7 else body, path, rng.integers(8, 200), tally)
    _report("csv", tally, time.perf_counter() - start)
    assert tally.inputs >= inputs


def test_binary_parser_on_damaged_and_random_inputs():
    _seeded_binary(CI_INPUTS)


def test_ascii_parser_on_damaged_and_random_inputs():
    _seeded_ascii(CI_INPUTS)


def test_csv_reader_on_damaged_and_random_inputs(tmp_path):
    _seeded_csv(CI_INPUTS, tmp_path)


@pytest.mark.long
def test_binary_parser_on_damaged_and_random_inputs_long():
    _seeded_binary(FULL_INPUTS)


@pytest.mark.long
def test_ascii_parser_on_damaged_and_random_inputs_long():
    _seeded_ascii(FULL_INPUTS)


@pytest.mark.long
def test_csv_reader_on_damaged_and_random_inputs_long(tmp_path):
    _seeded_csv(FULL_INPUTS, tmp_path)


# ----------------------------------------------------------------------------- hypothesis


@pytest.fixture(scope="module")
def csv_path(tmp_path_factory):
    return fast_dir(tmp_path_factory.mktemp("csv")) / "f.csv"


SHORT = settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
LONG = settings(max_examples=LONG_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))


def _binary_property(kind: int, start: int, n: int, ops: list[Op], cuts: list[float]) -> None:
    stream = binary_slice(kind, start, n)
    damaged = damage(stream.data, ops)
    check_binary(stream, damaged, sorted(int(c * len(damaged)) for c in cuts), Tally())


def _ascii_property(which: int, start: int, n: int, ops: list[Op], cuts: list[float]) -> None:
    lines, _ = ascii_stream(which, start, n)
    damaged = damage(b"".join(lines), ops)
    check_ascii(lines, damaged, ASCII_COLUMNS[which], sorted(int(c * len(damaged)) for c in cuts))


def _csv_property(path, which: int, start: int, n: int, crlf: bool, ops: list[Op], chunk: int) -> None:
    check_csv(damage(csv_text(which, start, n, crlf).encode(), ops), path, chunk, Tally())


starts = st.integers(0, POOL_FRAMES)
binary_args = (
    st.integers(0, 4),
    starts,
    st.integers(0, 24),
    st.lists(op_strategy, max_size=6),
    st.lists(st.floats(0, 1), max_size=3),
)
ascii_args = (
    st.integers(0, len(ASCII_COLUMNS) - 1),
    starts,
    st.integers(0, 16),
    st.lists(op_strategy, max_size=5),
    st.lists(st.floats(0, 1), max_size=3),
)
csv_args = (
    st.integers(0, len(CSV_HEADERS) - 1),
    starts,
    st.integers(0, 14),
    st.booleans(),
    st.lists(op_strategy, max_size=4),
    st.integers(8, 200),
)


@SHORT
@given(*binary_args)
def test_binary_parser_hypothesis(kind, start, n, ops, cuts):
    _binary_property(kind, start, n, ops, cuts)


@SHORT
@given(st.binary(max_size=300), st.lists(st.floats(0, 1), max_size=3))
def test_binary_parser_hypothesis_random_bytes(data, cuts):
    check_binary(BinaryStream([], []), data, sorted(int(c * len(data)) for c in cuts), Tally())


@SHORT
@given(*ascii_args)
def test_ascii_parser_hypothesis(which, start, n, ops, cuts):
    _ascii_property(which, start, n, ops, cuts)


@SHORT
@given(st.binary(max_size=200), st.integers(0, len(ASCII_COLUMNS) - 1))
def test_ascii_parser_hypothesis_random_bytes(data, which):
    check_ascii([], data, ASCII_COLUMNS[which], [])


@SHORT
@given(*csv_args)
def test_csv_reader_hypothesis(csv_path, which, start, n, crlf, ops, chunk):
    _csv_property(csv_path, which, start, n, crlf, ops, chunk)


@pytest.mark.long
@LONG
@given(*binary_args)
def test_binary_parser_hypothesis_long(kind, start, n, ops, cuts):
    _binary_property(kind, start, n, ops, cuts)


@pytest.mark.long
@LONG
@given(*ascii_args)
def test_ascii_parser_hypothesis_long(which, start, n, ops, cuts):
    _ascii_property(which, start, n, ops, cuts)


@pytest.mark.long
@LONG
@given(*csv_args)
def test_csv_reader_hypothesis_long(csv_path, which, start, n, crlf, ops, chunk):
    _csv_property(csv_path, which, start, n, crlf, ops, chunk)


# ----------------------------------------------------------------------------- the driver's stateful decode


def test_serial_driver_decode_on_damaged_streams_keeps_times_increasing():
    """The driver's own per-read step (sequence, gaps, clock mapping) on damaged binary and ascii
    streams: never raises, sample times strictly increase across reads, samples are originals."""
    rng = Draws(3)
    for fmt in ("binary", "ascii"):
        for _ in range(60):
            sensor = SerialSensor(SerialSettings(port="/dev/null", format=fmt, rate_hz=1000.0))
            sensor.sample_rate_hz = 1000.0
            if fmt == "binary":
                stream = binary_slice(rng.integers(5), rng.integers(POOL_FRAMES), 400)
                data, originals = stream.data, {k[2:5] for k in stream.keys}
            else:
                lines, rows = ascii_stream(1, rng.integers(POOL_FRAMES), 400)
                data, originals = b"".join(lines), {r[1:4] for r in rows}
            damaged = damage(data, random_ops(rng, 20, b"\xa5\x5a\x0c\n,0123456789"))
            host_ns, last_ns = 10**12, None
            for start in range(0, len(damaged), 97):
                host_ns += rng.integers(1, 20) * 1_000_000
                block = sensor._decode(sensor._buffer + damaged[start : start + 97], host_ns)
                t = block.t_mono_ns
                if len(t):
                    assert np.all(np.diff(t) > 0)
                    assert last_ns is None or t[0] > last_ns
                    last_ns = int(t[-1])
                    if fmt == "binary":
                        assert {tuple(map(float, r)) for r in block.accel_raw} <= originals


def test_nan_and_inf_from_the_wire_are_samples_the_pipeline_rejects_as_nonfinite():
    """A bridge printing a failed reading (printf's nan/inf, or an overflowing 1e999): the ascii
    parser keeps them as non-finite samples (not bad lines: the sample existed), the CSV reader
    takes them in x/y/z, and the pipeline never publishes a tick whose window holds one."""
    from tiltlink.config import config_from_dict
    from tiltlink.core.pipeline import Pipeline
    from tiltlink.samples import REASON_NONFINITE, REASON_STARTING, SampleBlock

    lines = [b"%d,0,0,4096\n" % (1000 * i) for i in range(400)]
    lines[200] = b"200000,nan,0,4096\n"
    lines[250] = b"250000,0,-inf,4096\n"
    lines[300] = b"300000,0,0,1e999\n"
    d = decode_ascii(b"".join(lines), ("t_us", "x", "y", "z"))
    assert d.bad_lines == 0 and len(d.raw) == 400
    assert np.isnan(d.raw[200, 0]) and d.raw[250, 1] == -np.inf and d.raw[300, 2] == np.inf
    config = config_from_dict({"validity": {"motion_gate": False}})  # its 1 s window would hold the whole stream
    pipeline = Pipeline(config, 1000.0)
    t_ns = d.t_us * 1000
    cal = config.calibration
    u_volts = np.asarray(cal.offset) + np.asarray(cal.gain) * (d.raw / 4096)  # counts -> the driver unit
    result = pipeline.process(SampleBlock(t_ns, u_volts))
    ticks = result.ticks
    # Each bad sample spoils exactly the tick whose window (the previous tick, this tick] holds it.
    # (The first tick comes before the filter has its first sample: starting.)
    assert (ticks.t_mono_ns[~ticks.valid] // 1_000_000).tolist() == [0, 200, 260, 300]
    assert ticks.reason[~ticks.valid].tolist() == [REASON_STARTING, *[REASON_NONFINITE] * 3]
    assert np.isfinite(result.filtered_tilt_g[4:]).all()  # held out of the filter: its state stays finite (from
    # the 5th sample on: the start-up rule filters from the median of the first five)

    # Published: the valid ticks only, every field finite (pymavlink decodes what went on the wire).
    import socket

    from pymavlink.dialects.v20 import common as mavlink2

    from tiltlink.config import MavlinkSettings
    from tiltlink.mavlink.output import MavlinkOutput

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.bind(("127.0.0.1", 0))
        gcs.settimeout(2.0)
        with MavlinkOutput(MavlinkSettings(connect=f"udpout:127.0.0.1:{gcs.getsockname()[1]}")) as out:
            out.send_ticks(ticks, epoch_ns=0)
        parser = mavlink2.MAVLink(None)
        sent = []
        while len([m for m in sent if m.get_type() == "ATTITUDE"]) < int(ticks.valid.sum()):
            sent += parser.parse_buffer(gcs.recv(65536)) or []
    attitude = [m for m in sent if m.get_type() == "ATTITUDE"]
    assert [m.time_boot_ms for m in attitude] == (ticks.t_mono_ns[ticks.valid] // 1_000_000).tolist()
    fields = [v for m in sent for v in m.to_dict().values() if isinstance(v, float)]
    assert fields and all(math.isfinite(v) for v in fields)
