"""The ``csv`` driver: a recorded input CSV (docs/design.md §7) played as a sensor.

Columns by name from the header: ``time_s,x,y,z``, optionally ``temp_c`` and optionally
``gx,gy,gz`` (a gyro, rad/s on the chip's axes; all three or none). Other columns are ignored, so
calibration files with extra columns play too. x, y, z are in the driver unit.
Errors name the file and the line: a missing column, a field that is not a number, a row of the
wrong length, a time that does not increase.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from tiltlink.drivers.base import Driver

from tiltlink.config import CsvSettings
from tiltlink.errors import InputError
from tiltlink.samples import SampleBlock

REQUIRED = ("time_s", "x", "y", "z")
GYRO = ("gx", "gy", "gz")  # optional, rad/s on the chip's axes (docs/design.md §8)
TIME_LIMIT_S = 9e9  # |time_s| below this: sample times are int64 nanoseconds (292 years)
CHUNK_CHARS = 1 << 21  # text parsed at once by the vectorised path (~50 000 rows of a typical file)
REALTIME_CHUNK_CHARS = 1 << 15  # ... when played in real time: ~500 rows, ~2 ms (2 MB took 100-140 ms of
# CPU, a stall of the main loop every ~75 s at 400 Hz: issue 16's long flood test saw 190-590 ms gaps)

# The decimal fast path (_decimal_rows): fields that are '-'? digits with at most one '.', read 8 bytes at a time.
_DECIMAL_BYTES = b"0123456789.,\n-"  # the only bytes of a chunk it takes; anything else goes to the general path
_DECIMAL_EXACT_DIGITS = 15  # up to this many digits M < 2**53, so M / 10**k is exactly float(text)
_ALL_BYTES = (1 << 64) - 1
_KEEP_LAST = np.array([0] + [_ALL_BYTES ^ ((1 << (8 * (8 - n))) - 1) for n in range(1, 9)], np.uint64)  # last n bytes
# Indexed by the '.''s slot: 0 without one, 1 + k for k digits after it (k <= 15).
_DOT_READ = np.array([0] + [14 * 10**k for k in range(16)], np.uint64)  # a '.' read as the digit 14
_DOT_SCALE = np.array([10**16] + [10**k for k in range(16)], np.uint64)  # 10**16: no field reaches it
_POW10 = np.array([1.0] + [float(10**k) for k in range(16)])  # exact: 10**k < 2**53
_WORD_PAD = 16  # bytes before the text, so every field's two words start inside the buffer


class CsvSensor(Driver):
    name = "csv"

    def __init__(
        self,
        settings: CsvSettings,
        *,
        realtime: bool = True,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.settings = settings
        self.path = Path(settings.path)
        self.realtime = realtime
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._file: io.TextIOWrapper | None = None
        self._reader: csv.reader | None = None  # type: ignore[valid-type]
        self._columns: tuple[int, ...] = ()
        self._names: tuple[str, ...] = REQUIRED  # the columns read, in the order of a parsed row
        self._temp_column: int | None = None  # temp_c's place in a parsed row
        self._gyro_column: int | None = None  # gx's place in a parsed row (gy, gz follow)
        self._pending: list[np.ndarray] = []  # parsed rows (n, len(_names)) not yet handed out, in order
        self._pending_rows = 0
        self._error: InputError | None = None  # the first bad row's error, raised once the rows before it are used
        self._lines_done = 0  # physical lines of the file consumed by the parser so far
        self._carry = ""  # text read past the last complete line
        self._row_mode = False  # csv.reader row by row for the rest of the file (a quote was seen)
        self._eof = False
        self._last_time: float | None = None
        self._start_ns = 0
        self._first_time = 0.0

    def open(self) -> None:
        if not self.settings.path:
            raise InputError("[sensor.csv] path is empty: name the CSV file to play")
        try:
            self._file = open(self.path, newline="", encoding="utf-8")  # noqa: SIM115 - closed in close()
        except FileNotFoundError:
            raise InputError(f"{self.path}: no such file") from None
        except OSError as exc:
            raise InputError(f"{self.path}: cannot open: {exc.strerror}") from exc
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> None:
        assert self._file is not None
        # The header row by the csv module, one physical line at a time (blank lines before it skipped).
        self._reader = csv.reader(iter(self._file.readline, ""))
        header = self._next_row()
        if header is None:
            raise InputError(f"{self.path}: empty file (expected a header row {','.join(REQUIRED)})")
        self._lines_done = self._reader.line_num
        self._reader = None
        self._eof = False
        names = [h.strip() for h in header]
        missing = [c for c in REQUIRED if c not in names]
        if missing:
            raise InputError(
                f"{self.path}:1: header lacks column(s) {','.join(missing)} (expected {','.join(REQUIRED)}[,temp_c])"
            )
        gyro = [c for c in GYRO if c in names]
        if gyro and len(gyro) < len(GYRO):
            lacking = ",".join(c for c in GYRO if c not in names)
            raise InputError(f"{self.path}:1: header has {','.join(gyro)} but lacks {lacking} (a gyro is gx,gy,gz)")
        read = REQUIRED + (("temp_c",) if "temp_c" in names else ()) + (GYRO if gyro else ())
        self._names = read
        self._columns = tuple(names.index(c) for c in read)
        self._temp_column = read.index("temp_c") if "temp_c" in read else None
        self._gyro_column = read.index("gx") if gyro else None
        self._width = len(names)
        self._fill(max(self.settings.block_samples, 2))  # two rows at least, for the rate
        if self._error is not None and self._pending_rows < self.settings.block_samples:
            raise self._error  # as row by row: a bad row within the first block fails the open
        if self._pending_rows < 2:
            raise InputError(f"{self.path}: needs at least 2 samples to know the sample rate")
        head = self._pending[0] if len(self._pending[0]) >= 2 else np.concatenate(self._pending)
        times = head[: max(self.settings.block_samples, 2), 0]  # at least one interval
        self.sample_rate_hz = float(1.0 / np.median(np.diff(times)))
        self._first_time = float(times[0])
        self._start_ns = self._clock_ns()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    @property
    def exhausted(self) -> bool:
        return self._eof and self._error is None and not self._pending_rows

    def describe(self) -> str:
        return f"csv {self.path} {self.sample_rate_hz:.6g} Hz" + (" with gyro" if self._gyro_column is not None else "")

    def read(self, duration_s: float) -> SampleBlock:
        if self.realtime:
            want = max(1, int(round(duration_s * self.sample_rate_hz)))
        else:
            want = self.settings.block_samples
        self._fill(want)
        if self._pending_rows < want and self._error is not None:
            raise self._error  # as row by row: the bad row is reached while reading this block
        data = self._take(want)
        if not len(data):
            return SampleBlock(t_mono_ns=np.zeros(0, np.int64), accel_raw=np.zeros((0, 3)))
        if self.realtime:
            # Recorded times mapped onto the host clock from the moment the file was opened.
            t_ns = self._start_ns + np.round((data[:, 0] - self._first_time) * 1e9).astype(np.int64)
            wait_s = (int(t_ns[-1]) - self._clock_ns()) / 1e9
            if wait_s > 0:
                self._sleep(wait_s)
        else:
            # Unpaced (replay): the recording's own clock, so output times equal input times.
            t_ns = np.round(data[:, 0] * 1e9).astype(np.int64)
        temp = data[:, self._temp_column] if self._temp_column is not None else None
        g = self._gyro_column
        gyro = data[:, g : g + 3] if g is not None else None
        return SampleBlock(t_mono_ns=t_ns, accel_raw=data[:, 1:4], temp_c=temp, gyro_rad_s=gyro)

    # ------------------------------------------------------------------ parsing
    #
    # Rows are parsed a chunk of text at a time by numpy (every field through the same float() a
    # row would use). A chunk that is not plain (a quote, a blank line, a bad field, a stray CR, a
    # row of another width, a time that does not increase) is parsed again row by row, which keeps
    # its good rows and raises the first bad row's error, with its line, once the rows before it
    # have been handed out: the same rows and the same errors as parsing every row by row.

    def _fill(self, want: int) -> None:
        while self._pending_rows < want and not self._eof and self._error is None:
            data = self._parse_chunk() if not self._row_mode else self._parse_rows(max(want - self._pending_rows, 1))
            if len(data):
                self._pending.append(data)
                self._pending_rows += len(data)

    def _take(self, want: int) -> np.ndarray:
        parts: list[np.ndarray] = []
        got = 0
        while self._pending and got < want:
            part = self._pending[0]
            if len(part) <= want - got:
                parts.append(self._pending.pop(0))
            else:
                parts.append(part[: want - got])
                self._pending[0] = part[want - got :]
            got += len(parts[-1])
        self._pending_rows -= got
        if not parts:
            return np.zeros((0, len(self._names)))
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def _read_text(self) -> str:
        """The next complete lines of the file (up to about CHUNK_CHARS, REALTIME_CHUNK_CHARS paced), '' at the end."""
        assert self._file is not None
        text = self._carry
        chunk_chars = min(CHUNK_CHARS, REALTIME_CHUNK_CHARS) if self.realtime else CHUNK_CHARS
        try:
            while True:
                more = self._file.read(chunk_chars)
                text += more
                cut = text.rfind("\n") + 1
                if not more:  # end of file: the last line may lack its newline
                    self._carry = ""
                    self._eof = True
                    return text
                if cut:
                    self._carry = text[cut:]
                    return text[:cut]
        except UnicodeDecodeError as exc:
            raise InputError(f"{self.path}: not UTF-8 text ({exc.reason})") from exc

    def _parse_chunk(self) -> np.ndarray:
        text = self._read_text()
        if not text:
            return np.zeros((0, len(self._names)))
        if '"' in text:
            # Quoted fields may hold a newline: the csv module row by row from here to the end.
            self._row_mode = True
            try:  # the line cut off at the end of the chunk, whole (the reader takes each string as a line)
                rest = self._carry + self._file.readline() if self._carry else ""  # type: ignore[union-attr]
            except UnicodeDecodeError as exc:
                raise InputError(f"{self.path}: not UTF-8 text ({exc.reason})") from exc
            self._carry = ""
            self._reader = csv.reader(itertools.chain(io.StringIO(text + rest, newline=""), self._file_lines()))
            return self._parse_rows(max(len(text) // 8, 1))
        data = self._parse_plain(text)
        if data is not None:
            self._lines_done += text.count("\n") + (not text.endswith("\n"))
            self._last_time = float(data[-1, 0])
            return data
        self._reader = csv.reader(io.StringIO(text, newline=""))
        rows = self._parse_rows(len(text))
        self._lines_done += self._reader.line_num
        self._reader = None
        return rows

    def _file_lines(self) -> Iterator[str]:
        assert self._file is not None
        try:
            yield from self._file
        except UnicodeDecodeError as exc:
            raise InputError(f"{self.path}: not UTF-8 text ({exc.reason})") from exc

    def _parse_plain(self, text: str) -> np.ndarray | None:
        """All rows of ``text`` (complete lines), or None when it is not plain numeric rows of the header's width."""
        if "\r" in text:
            text = text.replace("\r\n", "\n")
            if "\r" in text:
                return None
        if not text.endswith("\n"):
            text += "\n"
        width = self._width
        columns = self._columns
        if text.isascii():
            fields = _decimal_rows(text.encode("ascii"), width)
            if fields is not None:
                same = columns == tuple(range(width))
                return self._check_times(fields if same else fields[:, list(columns)])
        rows = text.count("\n")
        # Each newline becomes its own field, so every row's width is checked at C speed.
        fields = text.replace("\n", ",\n,").split(",")
        fields.pop()
        if len(fields) != rows * (width + 1) or fields[width :: width + 1].count("\n") != rows:
            return None
        del fields[width :: width + 1]
        try:
            if columns == tuple(range(len(columns))) and len(columns) == width:
                data = np.array(fields, dtype=np.float64).reshape(rows, width)
            else:
                data = np.column_stack([np.array(fields[c::width], dtype=np.float64) for c in columns])
        except ValueError:
            return None
        return self._check_times(data)

    def _check_times(self, data: np.ndarray) -> np.ndarray | None:
        """``data`` when its times are in range and increase (also from the previous chunk), otherwise None."""
        rows = len(data)
        t = data[:, 0]
        if not (np.abs(t) < TIME_LIMIT_S).all() or (rows > 1 and not (np.diff(t) > 0).all()):
            return None
        if self._last_time is not None and not t[0] > self._last_time:
            return None
        return data

    def _next_row(self) -> list[str] | None:
        assert self._reader is not None
        try:
            while True:
                row = next(self._reader)
                if row and not (len(row) == 1 and not row[0].strip()):
                    return row
        except StopIteration:
            return None
        except csv.Error as exc:
            raise InputError(f"{self.path}:{self._lines_done + self._reader.line_num}: malformed CSV: {exc}") from exc
        except UnicodeDecodeError as exc:
            raise InputError(f"{self.path}: not UTF-8 text ({exc.reason})") from exc

    def _parse_rows(self, count: int) -> np.ndarray:
        """Up to ``count`` rows from the csv reader, row by row; the first bad row's error is kept in _error."""
        out: list[tuple[float, ...]] = []
        try:
            self._parse_rows_into(out, count)
        except InputError as exc:
            self._error = exc
        return np.array(out, dtype=np.float64).reshape(-1, len(self._names))

    def _parse_rows_into(self, out: list[tuple[float, ...]], count: int) -> None:
        columns, names = self._columns, self._names
        while len(out) < count:
            row = self._next_row()
            if row is None:
                self._eof = self._eof or self._row_mode  # a chunk's reader ends with its chunk, not the file
                break
            line = self._lines_done + self._reader.line_num  # type: ignore[union-attr]
            if len(row) != self._width:
                raise InputError(f"{self.path}:{line}: expected {self._width} fields, found {len(row)}")
            values = []
            for name, column in zip(names, columns):
                text = row[column].strip()
                try:
                    values.append(float(text))
                except ValueError:
                    raise InputError(f"{self.path}:{line}: {name} is not a number: {text!r}") from None
            t = values[0]
            if not math.isfinite(t):  # math, not numpy: a tenth of the cost per row
                raise InputError(f"{self.path}:{line}: time_s is not finite: {row[columns[0]].strip()!r}")
            if not abs(t) < TIME_LIMIT_S:  # nanoseconds must fit an int64
                raise InputError(f"{self.path}:{line}: time_s {t:g} is out of range (|time_s| < 9e9 s)")
            if self._last_time is not None and t <= self._last_time:
                raise InputError(f"{self.path}:{line}: time_s {t:g} does not increase (previous {self._last_time:g})")
            self._last_time = t
            out.append(tuple(values))


def _decimal_rows(raw: bytes, width: int) -> np.ndarray | None:
    """The fields of ``raw`` (complete lines) as (rows, width) float64, each exactly ``float()`` of its text.

    None unless every line has ``width`` fields and every field is a plain decimal: an optional
    leading '-', digits with at most one '.', at least one digit (no spaces, exponents, signs
    elsewhere). Fields are read from the eight bytes before their end as one 64-bit word (two for a
    field longer than eight bytes) and their digits combined a word at a time. A field of at most
    15 digits is an integer M < 2**53 over 10**k (k <= 15), both exact doubles, so the one correctly
    rounded division M / 10**k is the double nearest the decimal, as float() gives (Clinger's fast
    path); a longer field goes through float() itself.
    """
    if not raw or raw.translate(None, _DECIMAL_BYTES):
        return None
    buf = b"0" * _WORD_PAD + raw
    text = np.frombuffer(buf, np.uint8)
    end = np.flatnonzero(text < 45)  # ',' and '\n' (every other byte left is '-', '.' or a digit)
    newline = text[end] == 10
    rows = np.count_nonzero(newline)
    if len(end) != rows * width or not newline[width - 1 :: width].all():
        return None
    start = np.empty_like(end)
    start[0] = _WORD_PAD
    start[1:] = end[:-1] + 1
    negative = text[start] == 45
    if np.count_nonzero(negative) != np.count_nonzero(text == 45):  # a '-' anywhere but first in its field
        return None
    length = end - start - negative  # digits and '.'
    words = np.ndarray((len(buf) - 7,), np.dtype("<u8"), buf, 0, (1,))  # words[i]: bytes i..i+7, first lowest
    value = words[end - 8] & _KEEP_LAST[np.minimum(length, 8)]
    dot = _dot_slot(value)
    _digits8(value)
    over8 = np.flatnonzero(length > 8)
    if len(over8):
        high = words[end[over8] - 16] & _KEEP_LAST[np.minimum(length[over8] - 8, 8)]
        high_dot = _dot_slot(high)
        dot[over8] = np.where(high_dot > 0, high_dot + 8, dot[over8])
        value[over8] += _digits8(high) * 100000000
    has_dot = dot > 0
    digits = length - has_dot
    long = np.flatnonzero((length > 16) | (digits > _DECIMAL_EXACT_DIGITS))
    dots = np.count_nonzero(text == 46)
    if len(long):
        spans = list(zip(start[long].tolist(), end[long].tolist()))
        dots -= sum(buf.count(b".", s, e) for s, e in spans)
        try:
            long_values = [float(buf[s:e]) for s, e in spans]
        except ValueError:
            return None
        has_dot[long] = False
        dot[long] = 0
        digits[long] = 1
    if np.count_nonzero(has_dot) != dots or not digits.all():  # a second '.' in a field, or no digit
        return None
    # The '.' was read as a digit 14 k places from the end: take it out, then close the gap it leaves.
    value -= _DOT_READ[dot]
    above, below = np.divmod(value, _DOT_SCALE[dot])  # above: the digits before the '.' and a 0 in its place
    above //= 10
    above *= _DOT_SCALE[dot]
    above += below
    out = above.astype(np.float64)
    out /= _POW10[dot]
    np.negative(out, out=out, where=negative)
    if len(long):
        out[long] = long_values
    return out.reshape(rows, width)


def _dot_slot(word: np.ndarray) -> np.ndarray:
    """Per word: 1 + the number of bytes after its '.' (1-8), 0 with none. Needs its bytes to be digits, '.' or 0.

    A digit (0x30-0x39) has bits 0x20 and 0x10, a '.' (0x2E) only 0x20, a 0 neither. The '.''s bit
    as a double has the exponent 1023 + 8j + 5 for byte j (0 is the first), so exponent >> 3 is 128 + j.
    """
    bit = word & ~(word << 1) & 0x2020202020202020
    slot = (bit.astype(np.float64).view(np.int64) >> 55).astype(np.intp)  # 128 + j, 0 for none
    return np.where(slot > 0, 136 - slot, 0)


def _digits8(word: np.ndarray) -> np.ndarray:
    """In place: eight bytes (first lowest; digits as ASCII or 0) -> the decimal number they spell."""
    word &= 0x0F0F0F0F0F0F0F0F
    word *= 2561  # 10 * 256 + 1: byte pairs -> 2 digits
    word >>= 8
    word &= 0x00FF00FF00FF00FF
    word *= 6553601  # 100 * 65536 + 1: pairs of pairs -> 4 digits
    word >>= 16
    word &= 0x0000FFFF0000FFFF
    word *= 42949672960001  # 10000 * 2**32 + 1 -> 8 digits
    word >>= 32
    return word
