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
from tiltlink.drivers.csv_decimal import decimal_rows

from tiltlink.config import CsvSettings
from tiltlink.errors import InputError
from tiltlink.samples import SampleBlock

REQUIRED = ("time_s", "x", "y", "z")
GYRO = ("gx", "gy", "gz")  # optional, rad/s on the chip's axes (docs/design.md §8)
TIME_LIMIT_S = 9e9  # |time_s| below this: sample times are int64 nanoseconds (292 years)
CHUNK_CHARS = 1 << 21  # text parsed at once by the vectorised path (~50 000 rows of a typical file)
REALTIME_CHUNK_CHARS = 1 << 15  # ... when played in real time: ~500 rows, ~2 ms (2 MB took 100-140 ms of
# CPU, a stall of the main loop every ~75 s at 400 Hz: issue 16's long flood test saw 190-590 ms gaps)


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
        self.sample_rate_hz = float(1.0 / _median(np.diff(times)))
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
    # Rows are parsed a chunk of text at a time, by the kernel (csv_decimal) or numpy (every field
    # exactly the float() a row would use). A chunk that is not plain (a quote, a blank line, a bad field, a stray CR, a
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
            fields = decimal_rows(text.encode("ascii"), width)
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


def _median(values: np.ndarray) -> float:
    """np.median's value (the mean of the middle two for an even count) without the numpy.ma import it costs."""
    ordered = np.sort(values)
    half = len(ordered) // 2
    return float(ordered[half]) if len(ordered) % 2 else float((ordered[half - 1] + ordered[half]) / 2)


__all__ = [
    "CHUNK_CHARS",
    "GYRO",
    "REALTIME_CHUNK_CHARS",
    "REQUIRED",
    "TIME_LIMIT_S",
    "CsvSensor",
]
