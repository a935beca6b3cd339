"""`tiltlink replay`: the live pipeline over a recording, as fast as it can, to the output CSV."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np

from tiltlink.config import Config, CrosscheckSettings
from tiltlink.core._kernel import ffi, lib
from tiltlink.core.pipeline import Pipeline, PipelineCounters
from tiltlink.drivers.csv_file import CsvSensor
from tiltlink.errors import InputError, OutputError
from tiltlink.samples import REASON_CLIPPED, REASON_MOVING, REASON_NONFINITE, REASON_STARTING, SampleBlock, TickBatch

if TYPE_CHECKING:
    from tiltlink.rerun.reader import RrdRecording

OUTPUT_COLUMNS = (
    "time_s",
    "pitch_deg",
    "roll_deg",
    "mav_roll_deg",
    "mav_pitch_deg",
    "norm",
    "valid",
    "reason",
    "roll_rate_deg_s",
    "pitch_rate_deg_s",
)
_LABEL_AT = 5  # valid,reason come after the first five floats (pitch_deg .. norm)
CROSSCHECK_COLUMN = "tilt_diff_deg"  # after OUTPUT_COLUMNS, when the .rrd holds the autopilot's ATTITUDEs
STDOUT = "-"  # --out -: the rows go to stdout (logs and warnings stay on stderr)
_DIAGNOSIS_SAMPLES = 4096  # raw samples kept to name the likely cause when every tick is rejected

log = logging.getLogger(__name__)


class ReplayInterrupted(KeyboardInterrupt):
    """Ctrl-C during a replay: OUT holds the complete rows written so far (and NEW.rrd its footer)."""

    def __init__(self, counters: PipelineCounters, rows: int) -> None:
        super().__init__(f"replay interrupted after {rows} rows")
        self.counters = counters
        self.rows = rows


def replay(
    config: Config, input_path: str | Path, out_path: str | Path, rrd_out: str | Path | None = None
) -> PipelineCounters:
    """Runs the pipeline over INPUT (a CSV of docs/design.md §7, or a tiltlink .rrd) and writes one row per output tick.

    A CSV with ``gx,gy,gz`` columns, or an .rrd with ``sensor/gyro``, is fused with its gyro
    (docs/design.md §8) unless ``[gyro] use = "off"``.
    From an .rrd the raw samples are taken at their recorded times (``t_mono_ns``) with the
    recorded sample rate and clipping limits, so the same config gives back the recorded estimate
    exactly; ``time_s`` is then the recording's ``t`` timeline. An .rrd that recorded the
    autopilot's ATTITUDEs (``autopilot/attitude_rad``) is cross-checked again with them
    (tiltlink/core/crosscheck.py, ``[crosscheck]`` of the config), into the column ``tilt_diff_deg``.
    ``rrd_out``: also a Rerun recording with the raw samples, the recorded estimate (``recorded/``)
    and the new one (``replay/``).
    The output appears only when the whole input was read: it is written beside OUT and renamed
    into place, so a malformed input leaves no half-written OUT behind. OUT ``-`` is stdout.
    Ctrl-C (SIGINT) stops at a block boundary: OUT then holds the complete rows so far, NEW.rrd
    the samples and ticks so far with its footer, and ReplayInterrupted is raised. Outputs that
    cannot be written, or that are the input, are refused (InputError) before any work.
    When every tick is rejected, a warning names the counts by reason and the likely cause.
    """
    input_path = Path(input_path)
    if rrd_out is not None and str(rrd_out) == STDOUT:
        raise InputError("--rrd -: the Rerun recording goes to a file, not to stdout; give a file name (NEW.rrd)")
    out = None if str(out_path) == STDOUT else Path(out_path)
    rrd = None if rrd_out is None else Path(rrd_out)
    _check_outputs(input_path, out, rrd)
    all_ticks: list[TickBatch] = []
    differences: list[np.ndarray] = []  # per tick of all_ticks, when cross-checked
    check: ReplayCrossCheck | None = None
    raw_head: list[np.ndarray] = []  # the first raw samples, for the diagnosis of an all-rejected replay
    with _HeldInterrupts() as interrupts:
        if input_path.suffix.lower() == ".rrd":
            from tiltlink.rerun.reader import read_rrd

            recording = read_rrd(input_path)
            pipeline = Pipeline(config, recording.sample_rate_hz)
            raw_head.append(recording.accel_raw[:_DIAGNOSIS_SAMPLES])
            blocks = _rrd_blocks(recording)
            if recording.autopilot_attitude is not None and config.crosscheck.enabled:
                check = ReplayCrossCheck(config.crosscheck, *recording.autopilot_attitude)
            rows = _write_csv(pipeline, blocks, out, recording.epoch_ns, all_ticks, interrupts, check, differences)
        else:
            settings = dataclasses.replace(config.sensor.csv, path=str(input_path))
            driver = CsvSensor(settings, realtime=False)
            samples: list[SampleBlock] = []
            with driver:
                pipeline = Pipeline(config, driver.sample_rate_hz)

                def read() -> Iterator[SampleBlock]:
                    while not driver.exhausted:
                        block = driver.read(0.0)
                        if rrd is not None:
                            samples.append(block)
                        if not raw_head and len(block):
                            raw_head.append(block.accel_raw[:_DIAGNOSIS_SAMPLES])
                        yield block

                rows = _write_csv(pipeline, read(), out, 0, all_ticks, interrupts)
            if rrd is not None:
                recording = _recording_of(input_path, samples, driver.sample_rate_hz)
        if rrd is not None:
            from tiltlink.rerun.reader import write_comparison

            with interrupts.held():  # a second Ctrl-C must not cut the recording before its footer
                try:
                    difference = np.concatenate(differences) if check is not None and differences else None
                    write_comparison(rrd, recording, _concat_ticks(all_ticks), difference)
                except OutputError as exc:  # a path the user gave (exit 2, like --out)
                    raise InputError(str(exc)) from None
        if interrupts.stopped:
            raise ReplayInterrupted(pipeline.counters, rows)
    warning = all_rejected_warning(pipeline.counters, all_ticks, raw_head, config)
    if warning is not None:
        log.warning("%s", warning)
    return pipeline.counters


def _check_outputs(input_path: Path, out: Path | None, rrd: Path | None) -> None:
    """Refuses, before any work, an output that is the input (or the other output) or cannot be written."""
    named = [("INPUT", input_path), ("--out", out), ("--rrd", rrd)]
    for i, (name, path) in enumerate(named):
        for other_name, other in named[:i]:
            if path is not None and other is not None and _same_file(path, other):
                raise InputError(
                    f"{path}: {name} is the same file as {other_name} {other}; it would be overwritten "
                    "(give another file name)"
                )
    for name, path in named[1:]:
        if path is None:
            continue
        what = "the output CSV" if name == "--out" else "the Rerun recording"
        if path.is_dir():
            raise InputError(f"{path}: {name} is a folder; give a file name for {what}")
        folder = path.parent
        if not folder.is_dir():
            raise InputError(f"{path}: cannot write {what}: no folder {folder}")
        existed = path.exists()
        try:
            with open(path, "ab"):
                pass
        except OSError as exc:
            raise InputError(f"{path}: cannot write {what}: {exc.strerror}") from None
        if not existed:
            path.unlink()


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # through symlinks and hard links
    except OSError:  # one of them does not exist (yet): not the same file
        return False


class _HeldInterrupts:
    """Ctrl-C (SIGINT) as KeyboardInterrupt, except inside ``held()``: there it waits until the block ends.

    So an interrupt never cuts a row batch or a recording's footer in half, and a blocking read
    (a FIFO, a slow disk) is still interrupted at once. Only in the main thread (signals go there).
    """

    def __init__(self) -> None:
        self._depth = 0
        self._pending = False
        self.stopped = False  # an interrupt ended the reading early
        self._previous: object = None
        self._installed = False

    def __enter__(self) -> _HeldInterrupts:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)
            self._installed = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)  # type: ignore[arg-type]

    def _on_sigint(self, _signum: int, _frame: object) -> None:
        if self._depth:
            self._pending = True
            return
        raise KeyboardInterrupt

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
        if self._pending and not self._depth:
            self._pending = False
            raise KeyboardInterrupt


def _write_csv(
    pipeline: Pipeline,
    blocks: Iterable[SampleBlock],
    out_path: Path | None,
    time_origin_ns: int,
    keep: list[TickBatch],
    interrupts: _HeldInterrupts,
    check: ReplayCrossCheck | None = None,
    keep_difference: list[np.ndarray] | None = None,
) -> int:
    """Writes the header and a row per tick to OUT (None: stdout); returns the number of rows written.

    With ``check``, each row also has the tick's cross-check difference (``tilt_diff_deg``); a
    row then waits until its tick is judged (the autopilot's next ATTITUDE).
    """
    # A device or FIFO (/dev/null, a pipe to another program) is written as it is: renaming a file over it
    # would replace it.
    special = out_path is not None and out_path.exists() and not out_path.is_file()
    partial = None if out_path is None or special else out_path.with_name(out_path.name + ".partial")
    rows = 0
    try:
        out: TextIO
        target = partial if partial is not None else out_path
        with open(target, "w", encoding="utf-8", newline="") if target is not None else _stdout() as out:
            try:
                columns = OUTPUT_COLUMNS + ((CROSSCHECK_COLUMN,) if check is not None else ())
                with interrupts.held():
                    out.write(",".join(columns) + "\n")

                def write(ready: list[tuple[TickBatch, np.ndarray | None]]) -> None:
                    nonlocal rows
                    for ticks, difference in ready:
                        shifted = ticks
                        if time_origin_ns:
                            shifted = dataclasses.replace(ticks, t_mono_ns=ticks.t_mono_ns - time_origin_ns)
                        text = format_ticks(shifted, difference)
                        with interrupts.held():  # the rows of a block are written whole, or not at all
                            keep.append(ticks)
                            if difference is not None and keep_difference is not None:
                                keep_difference.append(difference)
                            out.write(text)
                            rows += len(ticks)

                for block in blocks:
                    ticks = pipeline.process(block).ticks
                    write(check.ticks(ticks) if check is not None else [(ticks, None)])
                if check is not None:
                    write(check.finish())
            except KeyboardInterrupt:
                interrupts.stopped = True
            except BrokenPipeError:  # --out - into `head`: the reader has what it wanted
                _silence_stdout()
                return rows
            with interrupts.held():
                out.flush()
        if partial is not None and out_path is not None:
            os.replace(partial, out_path)
    except BrokenPipeError:
        _silence_stdout()
    except OSError as exc:
        raise InputError(f"{out_path}: cannot write: {exc.strerror}") from exc
    finally:
        if partial is not None and partial.exists():
            partial.unlink()
    return rows


@contextlib.contextmanager
def _stdout() -> Iterator[TextIO]:
    yield sys.stdout  # not closed: it is the process's


def _silence_stdout() -> None:
    """After a broken pipe: stdout to /dev/null, so the interpreter's last flush raises nothing."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def all_rejected_warning(
    counters: PipelineCounters, ticks: list[TickBatch], raw_head: list[np.ndarray], config: Config
) -> str | None:
    """One line when a replay gave ticks and none was valid: the counts by reason and the likely cause."""
    if counters.ticks == 0 or counters.valid:
        return None
    counts = ", ".join(f"{reason} {n}" for reason, n in counters.rejected.most_common())
    top = counters.rejected.most_common(1)[0][0] if counters.rejected else ""
    cause = _cause(top, ticks, raw_head, config)
    return f"every tick was rejected ({counters.ticks} ticks: {counts}); likely cause: {cause}"


_STANDARD_GRAVITY = 9.80665


def _cause(top_reason: str, ticks: list[TickBatch], raw_head: list[np.ndarray], config: Config) -> str:
    window_s = config.validity.motion_window_s
    if top_reason == REASON_STARTING:
        return f"the recording is shorter than the motion gate's window ([validity] motion_window_s = {window_s:g} s)"
    if top_reason == REASON_MOVING:
        return f"the direction was never steady for [validity] motion_window_s = {window_s:g} s (the motion gate)"
    if top_reason == REASON_NONFINITE:
        return "the samples are not finite numbers (nan or inf in the input)"
    if top_reason == REASON_CLIPPED:
        return "the samples sit on the sensor's range limits ([sensor] range, or a saturated sensor)"
    norms = np.concatenate([t.norm for t in ticks]) if ticks else np.zeros(0)
    norms = norms[np.isfinite(norms)]
    raw = np.concatenate(raw_head) if raw_head else np.zeros((0, 3))
    raw = raw[np.all(np.isfinite(raw), axis=1)]
    m = float(np.median(norms)) if len(norms) else float("nan")
    u = float(np.median(np.linalg.norm(raw, axis=1))) if len(raw) else float("nan")
    gains = config.calibration.gain

    def near(x: float, target: float) -> bool:
        return abs(x - target) < 0.06 * target

    if near(m, _STANDARD_GRAVITY):
        return (
            f"units: |m| ~ {m:.2f}, the input is in m/s^2 read with gain 1 "
            f"(set [calibration] gain = [{_STANDARD_GRAVITY}, {_STANDARD_GRAVITY}, {_STANDARD_GRAVITY}], or give g)"
        )
    units = {"m/s^2": _STANDARD_GRAVITY, "g": 1.0, "mg": 1000.0}
    for unit, one_g in units.items():
        if near(u, one_g) and not all(abs(b - one_g) < 0.2 * one_g for b in gains):  # a gain for another unit
            return (
                f"units: the samples look like {unit} (|x,y,z| ~ {u:.3g}) but [calibration] offset/gain are for "
                f"another unit (set offset = [0, 0, 0], gain = [{one_g:g}, {one_g:g}, {one_g:g}])"
            )
    return (
        f"calibration: |m| ~ {m:.3g} instead of 1 g, so [calibration] offset/gain do not fit this sensor "
        "(tiltlink calibrate fits them), or the x,y,z columns are not in the sensor's axis order "
        "(the [mount] rotation keeps |m|, it is not the cause)"
    )


_RRD_BLOCK_SAMPLES = 4096  # the pipeline gives the same ticks for any split; this only bounds memory per call


def _rrd_blocks(recording: RrdRecording) -> Iterator[SampleBlock]:
    for i in range(0, len(recording.t_mono_ns), _RRD_BLOCK_SAMPLES):
        part = slice(i, i + _RRD_BLOCK_SAMPLES)
        yield SampleBlock(
            t_mono_ns=recording.t_mono_ns[part],
            accel_raw=recording.accel_raw[part],
            temp_c=None if recording.temp_c is None else recording.temp_c[part],
            range_low=recording.range_low,
            range_high=recording.range_high,
            gyro_rad_s=None if recording.gyro_rad_s is None else recording.gyro_rad_s[part],
        )


def _recording_of(path: Path, blocks: list[SampleBlock], sample_rate_hz: float) -> RrdRecording:
    from tiltlink.rerun.reader import RrdRecording

    blocks = [b for b in blocks if len(b)]
    if not blocks:
        raise InputError(f"{path}: no samples")
    t = np.concatenate([b.t_mono_ns for b in blocks])
    temps = [b.temp_c for b in blocks]
    gyros = [b.gyro_rad_s for b in blocks]
    return RrdRecording(
        path=path,
        t_mono_ns=t,
        accel_raw=np.concatenate([b.accel_raw for b in blocks]),
        temp_c=None if any(x is None for x in temps) else np.concatenate(temps),
        epoch_ns=int(t[0]),
        sample_rate_hz=sample_rate_hz,
        range_low=blocks[0].range_low,
        range_high=blocks[0].range_high,
        gyro_rad_s=None if any(g is None for g in gyros) else np.concatenate(gyros),
    )


class ReplayCrossCheck:
    """The recorded ATTITUDEs and the replayed ticks through the live cross-check (tiltlink/core/crosscheck.py).

    Both are fed as they would have arrived: the ATTITUDEs that arrived up to a tick, then the
    ticks, in steps of at most ``STEP_NS`` (so that the checker's message buffer never overflows).
    The same arrival times, the same ticks and the same settings give the live run's difference.
    """

    STEP_NS = 1_000_000_000

    def __init__(
        self, settings: CrosscheckSettings, t_ns: np.ndarray, roll_rad: np.ndarray, pitch_rad: np.ndarray
    ) -> None:
        from tiltlink.core.crosscheck import CrossCheck  # only a .rrd with the autopilot's ATTITUDEs needs it

        self.check = CrossCheck(settings)
        self._t = np.asarray(t_ns, dtype=np.int64)
        self._roll, self._pitch = np.asarray(roll_rad, np.float64), np.asarray(pitch_rad, np.float64)
        self._fed = 0  # ATTITUDEs given to the checker so far
        self._waiting: list[TickBatch] = []  # ticks given to the checker, not yet judged, in order

    def ticks(self, ticks: TickBatch) -> list[tuple[TickBatch, np.ndarray]]:
        """A block's ticks in; out the ticks judged now (earlier blocks' too), each with its difference, deg."""
        ready: list[tuple[TickBatch, np.ndarray]] = []
        t = ticks.t_mono_ns
        start = 0
        while start < len(t):
            stop = int(np.searchsorted(t, int(t[start]) + self.STEP_NS, side="left"))
            self._feed_until(int(t[stop - 1]))
            part = _slice_ticks(ticks, start, stop)
            self._waiting.append(part)
            ready += self._take(self.check.process(part.t_mono_ns, part.m_tilt, part.valid).difference_deg)
            start = stop
        return ready

    def finish(self) -> list[tuple[TickBatch, np.ndarray]]:
        """The rest of the ATTITUDEs; ticks still waiting (no ATTITUDE after them) are not compared (NaN)."""
        self._feed_until(None)
        ready = self._take(
            self.check.process(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, bool)).difference_deg
        )
        ready += [(batch, np.full(len(batch), np.nan)) for batch in self._waiting if len(batch)]
        self._waiting = []
        return ready

    def _feed_until(self, t_ns: int | None) -> None:
        end = len(self._t) if t_ns is None else int(np.searchsorted(self._t, t_ns, side="right"))
        if end > self._fed:
            part = slice(self._fed, end)
            self.check.attitude(self._t[part], self._roll[part], self._pitch[part])
            self._fed = end

    def _take(self, difference: np.ndarray) -> list[tuple[TickBatch, np.ndarray]]:
        """Pairs the judged differences (in tick order) with the oldest waiting ticks."""
        ready: list[tuple[TickBatch, np.ndarray]] = []
        done = 0
        while done < len(difference):
            batch = self._waiting[0]
            n = min(len(batch), len(difference) - done)
            ready.append((_slice_ticks(batch, 0, n), difference[done : done + n]))
            self._waiting[0] = _slice_ticks(batch, n, len(batch))
            if not len(self._waiting[0]):
                self._waiting.pop(0)
            done += n
        return ready


def _slice_ticks(ticks: TickBatch, start: int, stop: int) -> TickBatch:
    return TickBatch(
        **{
            f.name: None if getattr(ticks, f.name) is None else getattr(ticks, f.name)[start:stop]
            for f in dataclasses.fields(TickBatch)
        }
    )


def _concat_ticks(batches: list[TickBatch]) -> TickBatch:
    return TickBatch(
        **{f.name: np.concatenate([getattr(b, f.name) for b in batches]) for f in dataclasses.fields(TickBatch)}
    )


def format_ticks(ticks: TickBatch, difference_deg: np.ndarray | None = None) -> str:
    """Output-CSV rows (docs/design.md §7) for a batch of ticks; ``difference_deg``: the tilt_diff_deg column.

    time_s as f"{t:.9f}", every other float as Python's repr (the shortest text that reads back to the
    same float; "nan"), valid and reason as text: written by codec.c ``tl_format_rows``.
    """
    rows = len(ticks)
    if rows == 0:
        return ""
    floats = [
        ticks.pitch_deg,
        ticks.roll_deg,
        np.degrees(ticks.mav_roll_rad),
        np.degrees(ticks.mav_pitch_rad),
        ticks.norm,
        np.degrees(ticks.rate_frd_rad_s[:, 0]),
        np.degrees(ticks.rate_frd_rad_s[:, 1]),
    ]
    if difference_deg is not None:
        floats.append(np.asarray(difference_deg, np.float64))
    values = np.ascontiguousarray(np.column_stack(floats), dtype=np.float64)
    # "valid,reason" as one label per row: 2 * the reason's number (in the order first seen) + valid
    reasons = list(dict.fromkeys(ticks.reason.tolist()))
    reason_number = np.zeros(rows, np.int64)
    for number, reason in enumerate(reasons[1:], 1):
        reason_number[ticks.reason == reason] = number
    label = 2 * reason_number + np.asarray(ticks.valid, bool)
    texts = [f"{valid},{reason}".encode() for reason in reasons for valid in (0, 1)]
    width = max(map(len, texts)) + 1
    labels = b"".join(t.ljust(width, b"\0") for t in texts)
    t_ns = np.ascontiguousarray(ticks.t_mono_ns, dtype=np.int64)
    columns = values.shape[1]
    capacity = rows * (48 + 26 * columns + width)
    out = bytearray(capacity)
    length = lib.tl_format_rows(
        ffi.from_buffer("int64_t[]", t_ns),
        ffi.from_buffer("double[]", values),
        rows,
        columns,
        _LABEL_AT,
        ffi.from_buffer("int64_t[]", label),
        labels,
        width,
        ffi.from_buffer("char[]", out),
        capacity,
    )
    if length < 0:  # not reached: the buffer is sized for the longest row
        raise OutputError("tl_format_rows: output buffer too small")
    return out[:length].decode("ascii")
