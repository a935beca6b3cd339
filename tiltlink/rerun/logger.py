"""Logs samples, ticks and events to Rerun (rerun-sdk 0.41), off the real-time path.

The only module that imports rerun. The main loop calls ``log()`` once per block; that call only
puts the block on a bounded queue (a put that never waits) and counts the samples it had to drop
when the queue is full. A worker thread gathers blocks until they cover ``batch_s`` of samples (or
the oldest has waited that long), concatenates them and sends each entity as one ``send_columns``
call — never a per-sample ``rr.log`` (~50-100 us each, where a column costs ~100 us per call
whatever its length).

Timelines, on every time-indexed column:
  ``t``          duration, (t_mono_ns - epoch_ns), exact in nanoseconds
  ``t_mono_ns``  sequence, the int64 host monotonic clock of the sample, so that a replay can
                 recover the samples and their times exactly

Entity paths (fixed: the replay-from-rrd reader relies on them):
  sensor/raw (x, y, z in the driver unit, float64), sensor/temp_c, accel/tilt, accel/filtered
  sensor/info (static: sample_rate_hz, range_low, range_high; see describe_sensor)
  health/norm, health/rejected/<reason> (value |m|), angles/paper/{pitch,roll}_deg,
  angles/mav/{roll,pitch}_deg, rates/{roll,pitch}_deg_s, world/sensor (Transform3D),
  world/sensor/gravity (Arrows3D), events (TextLog)

Files ([rerun] sink = "file"): the folder is created when missing; one that cannot be created or
written is an OutputError naming it and the setting (exit 1), or with ``required = false`` one
WARNING and the run goes on without Rerun. The recording is split into segments, each a complete
.rrd (blueprint, static entities, sensor/info, footer) with the same recording id, when the
current one reaches ``rotate_mb`` or ``rotate_min``; before each new segment the oldest files
named tiltlink-<UTC>.rrd in the folder (with [rerun] path: this run's segments) are deleted while
the total plus one full segment would exceed ``max_total_mb``. rerun keeps an index entry per chunk
in memory until it writes a file's footer (~2.5 MB a minute at batch_s = 0.5 s, whatever the sample
rate): ``rotate_min`` (10 min) bounds that memory (the 30-minute soak saw a ~25 MB sawtooth).
Live: the gRPC server buffers at most ``live_memory_mb`` for viewers that connect late (rerun's own
default is 1 GiB).

Failures during the run never reach the main loop; each is reported once through ``logging``, once
as a notice the caller sends as STATUSTEXT (``take_notices``), and the logger becomes a counter of
dropped samples:
  * below ``_MIN_FREE_BYTES`` free on the file's disk, logging stops while the sink still works,
    so that close() leaves a complete file;
  * a sink that dies anyway (rerun's file writer stops on a write error without raising) is found
    by the worker's ``flush`` after each batch, which raises. When the writer dies during that
    flush, the flush only times out; a file that cannot grow (RLIMIT_FSIZE, a full disk) is then
    found between flush slices within ~0.5 s (``_flush``). close() then never waits on it for long
    (see ``_disconnect`` for the rerun 0.41 hang this avoids);
  * a sink slower than the data (slow disk): the queue fills and log() drops and counts samples;
    reported once, after a batch did get through (a dying sink fills the queue too, and then only
    its failure is reported).

Call ``close()`` on every exit path, SIGTERM included (the CLI turns SIGTERM into a stop of the main loop):
without it the last batch and the footer of the .rrd file are lost.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import resource
import shutil
import socket
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import TracebackType

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from tiltlink.config import RerunSettings
from tiltlink.errors import OutputError
from tiltlink.samples import BlockResult
from tiltlink.vibration import VibrationReport

_log = logging.getLogger(__name__)

TIMELINE_T = "t"
TIMELINE_MONO = "t_mono_ns"

# Event levels accepted by RerunLogger.event(), and the rerun TextLog level each becomes.
EVENT_LEVELS = {"info": rr.TextLogLevel.INFO, "warning": rr.TextLogLevel.WARN, "error": rr.TextLogLevel.ERROR}

_FLUSH_TIMEOUT_S = 10.0  # a sink that cannot take one batch in this long is treated as failed
_FLUSH_SLICE_S = 0.5  # ... checked this often for a file that cannot grow (see _flush)
_FULL_BYTES = 2**20  # less free than this on the file's disk while a flush waits: the disk is full
_CLOSE_TIMEOUT_S = 30.0  # close() gives the worker, then rerun's disconnect, this long each
_BROKEN_CLOSE_TIMEOUT_S = 2.0  # ... and a sink that has failed only this long (it may never return)
_MIN_FREE_BYTES = 64 * 2**20  # the file sink stops, with a complete file, below this much free disk
_POLL_S = 0.125  # the worker looks at the queue this often, at most batch_s / 4 (0.05: +0.3 % of a core at 50 Hz)
_MB = 1_000_000  # [rerun] rotate_mb, max_total_mb, live_memory_mb: decimal megabytes, as SD cards are sold
# The names tiltlink gives its recordings in [rerun] dir: the only files the total-size cap may delete.
_SEGMENT_NAME = re.compile(r"tiltlink-\d{8}T\d{6}Z(-\d+)?\.rrd")

_RGB = [[230, 60, 60], [60, 180, 75], [60, 110, 230]]


@dataclass(frozen=True)
class _Event:
    t_mono_ns: int
    level: str
    text: str


@dataclass(frozen=True)
class _Vibration:
    """A vibration report (issue 8) queued for the worker, at the time of the block's last sample."""

    t_mono_ns: int
    epoch_ns: int
    level_m_s2: np.ndarray  # (3,)
    lines_hz: np.ndarray  # (K,) NaN: no line in that slot
    clip_count: np.ndarray  # (3,)
    cutoff_hz: float
    delay_ms: float


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


class _BoundedQueue:
    """The queue from the main loop to the worker: ``put`` never blocks (False when full), ``take`` never waits.

    A deque, with a lock around the producers' check-then-append so that the bound holds with more
    than one; queue.Queue's conditions (~3 us for a put and a get) are for callers that block, and
    none does here (the worker polls).
    """

    def __init__(self, maxsize: int) -> None:
        self._items: deque[object] = deque()
        self._maxsize = maxsize
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: object) -> bool:
        with self._lock:
            if len(self._items) >= self._maxsize:
                return False
            self._items.append(item)
            return True

    def take(self) -> object | None:
        """The oldest item, or None when there is none (items are never None)."""
        try:
            return self._items.popleft()
        except IndexError:
            return None


class _ArrowBatch:
    """An arrow array as a rerun ComponentBatchLike (what ``rr.ComponentColumn`` partitions)."""

    __slots__ = ("_array",)

    def __init__(self, array: pa.Array) -> None:
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        return self._array


def _scalar_column(values: np.ndarray | list[float]) -> rr.ComponentColumn:
    """``rr.Scalars.columns(scalars=values)`` for (N,) or (N, K) values, without its per-call checks.

    The same column (descriptor ``Scalars:scalars``, float64 values, N rows of K), built in ~10 us
    where the archetype's own path takes ~50 us, ~16 times per batch.
    """
    values = np.asarray(values, dtype=np.float64)
    rows = values.shape[0]
    width = values.size // rows if rows else 1
    offsets = np.arange(0, rows * width + 1, width, dtype=np.int32)
    array = pa.array(values.reshape(-1), type=pa.float64())
    return rr.ComponentColumn(rr.Scalars.descriptor_scalars(), _ArrowBatch(array), offsets=offsets)


def _utc_stamp() -> str:
    """Wall-clock UTC time for a file name, e.g. 20261213T121500Z (a name, not an interval)."""
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def _free_bytes(folder: Path) -> int:
    return shutil.disk_usage(folder).free


def default_blueprint() -> rrb.Blueprint:
    """The layout stored in every recording, so that ``rerun FILE.rrd`` opens something useful."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="sensor/raw", name="raw (driver unit)"),
                    rrb.TimeSeriesView(origin="sensor/temp_c", name="temperature, °C"),
                ),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="accel/filtered", name="filtered, tilt frame, g"),
                    rrb.TimeSeriesView(origin="accel/tilt", name="before the low-pass, g"),
                ),
                rrb.TimeSeriesView(origin="angles", name="angles: paper (α3, β3) vs MAVLink, deg"),
                rrb.TimeSeriesView(origin="health", name="|m| and rejected ticks"),
                rrb.TimeSeriesView(origin="rates", name="rates, deg/s"),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="orientation (FRD, zero yaw)"),
                rrb.TextLogView(origin="events", name="events"),
                row_shares=[2, 1],
            ),
            column_shares=[3, 2],
        ),
    )


class RerunLogger:
    """Rerun output: ``open()``, then ``log()``/``event()`` from the main loop, then ``close()``.

    ``log()`` and ``event()`` never block and never raise for a sink problem; samples that cannot be
    queued are counted in ``dropped_samples``. ``logged_samples`` counts samples whose batch reached
    the sink (its flush succeeded). After ``close()``, logged + dropped = samples passed to ``log()``.
    """

    def __init__(self, settings: RerunSettings, *, recording_name: str = "tiltlink") -> None:
        self.settings = settings
        self.recording_name = recording_name
        self.path: Path | None = None
        self._queue = _BoundedQueue(max(1, settings.queue_blocks))
        self._rec: rr.RecordingStream | None = None  # kept: a collected stream closes its sinks
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()  # ends the worker's wait: close(), or a block logged while a batch is due
        self._wake_on_block = False  # worker: a batch is due, log() should wake it (set back by log())
        self._opened = False
        self._closed = False
        self._failed = False  # nothing more is sent (the sink failed, or the disk is nearly full)
        self._sink_broken = False  # rerun's sink itself failed: its disconnect may never return
        # Counters, each written by one thread only (read from any).
        self._dropped_main = 0  # main thread: queue full, or log() after close()
        self._dropped_worker = 0  # worker (and close() after the join): the sink failed
        self._logged = 0  # worker
        self._dropped_events = 0
        self._queue_peak = 0  # main thread: most blocks/events waiting in the queue at once
        # Worker state.
        self._epoch_ns: int | None = None
        self._orientation_bucket = -1
        self._styled: set[str] = set()  # entities whose static style is logged on their first data
        # Rotation: every segment is a complete recording of its own (static data, blueprint, footer),
        # all with one recording id so that a viewer opening several merges them into one timeline.
        self._recording_id = str(uuid.uuid4())
        self._rec_lock = threading.Lock()  # the worker moves self._rec to a new file; the caller logs sensor/info
        self._blueprint_stream: rr.RecordingStream | None = None  # one for the run (see _save)
        self._sensor_info: rr.AnyValues | None = None
        self._segment_started = 0.0  # host monotonic time the current segment was opened
        self._segments: list[Path] = []  # the files of this run still there, oldest first
        self._segments_started = 0  # files this run has begun (numbers the [rerun] path segments)
        self._largest_segment = 0  # bytes of the largest finished segment (room kept for the current one)
        # Problems for the MAVLink side (one STATUSTEXT each), from any thread; see take_notices().
        self._notices: deque[tuple[str, str]] = deque(maxlen=8)
        self._overflowed = False  # main thread: the queue was full at least once
        self._overflow_reported = False  # worker: said so (or the sink failed, which says more)

    # ------------------------------------------------------------------ public

    @property
    def segments(self) -> list[Path]:
        """The .rrd files this logger has written, oldest first (more than one after a rotation)."""
        return list(self._segments)

    def take_notices(self) -> list[tuple[str, str]]:
        """(severity, text of at most 50 characters) for each problem since the last call, once each.

        The detailed reason has already gone to ``logging``; the caller sends these as STATUSTEXT.
        """
        taken = []
        while self._notices:
            taken.append(self._notices.popleft())
        return taken

    @property
    def dropped_samples(self) -> int:
        return self._dropped_main + self._dropped_worker

    @property
    def logged_samples(self) -> int:
        return self._logged

    @property
    def dropped_events(self) -> int:
        return self._dropped_events

    @property
    def queue_peak(self) -> int:
        """The most items (blocks and events) seen waiting in the queue; never above ``queue_blocks``."""
        return self._queue_peak

    def open(self) -> Path | None:
        """Starts the sink and the worker. Returns the .rrd path (file sink) or None.

        Raises OutputError (one line, naming the path or address and the setting) when the sink
        cannot be started. With ``[rerun] required = false`` it logs that line once as a WARNING
        instead, queues a notice, and the run goes on without Rerun (every sample counted as dropped).
        """
        if self._opened:
            return self.path
        if self._closed:
            raise RuntimeError("RerunLogger: cannot reopen a closed logger")
        sink = self.settings.sink
        if sink == "off":
            self._opened = True
            return None
        if sink not in ("file", "live"):
            raise OutputError(f"[rerun].sink = {sink!r}: must be one of file, live, off")
        try:
            if sink == "file":
                path = self._prepare_file()
                rec = self._start_file(path)
                self.path = path
                self._segments.append(path)
                self._segments_started = 1
                self._segment_started = time.monotonic()
                self._prune()
            else:
                rec = self._start_live()
        except OutputError as exc:
            if self.settings.required:
                raise
            self._opened = True  # as sink "off", but every sample is counted as dropped
            _log.warning("%s; running on without Rerun logging ([rerun] required = false)", exc)
            self._notices.append(
                ("warning", "Rerun log off: cannot write it" if sink == "file" else "Rerun live off: cannot serve it")
            )
            return None
        self._rec = rec
        self._opened = True
        self._worker = threading.Thread(target=self._run, name="tiltlink-rerun", daemon=True)
        self._worker.start()
        return self.path

    def log(self, result: BlockResult, epoch_ns: int) -> None:
        """Queues one block for logging; never blocks. Drops (and counts) it when the queue is full."""
        if self._worker is None or self._closed:  # off, not open yet, or closed
            if self.settings.sink != "off":
                self._dropped_main += len(result.block)
            return
        if not self._queue.put((result, int(epoch_ns))):
            self._dropped_main += len(result.block)
            self._overflowed = True  # reported by the worker once its sink has taken a batch (see _report_overflow)
        self._queue_peak = max(self._queue_peak, len(self._queue))
        if self._wake_on_block:  # a batch is due: the worker sends it now, in the pause after this block
            self._wake_on_block = False
            self._wake.set()

    def describe_sensor(self, sample_rate_hz: float, range_low: np.ndarray, range_high: np.ndarray) -> None:
        """Static ``sensor/info``: the nominal sample rate and the clipping limits (driver unit).

        With them, ``tiltlink replay FILE.rrd`` rebuilds the same filter and finds the same clipped
        samples, so it gives back the recorded estimate exactly. Call once, after open().
        """
        if self._rec is None or self._closed or self._failed:
            return
        info = rr.AnyValues(
            sample_rate_hz=float(sample_rate_hz),
            range_low=np.asarray(range_low, dtype=np.float64).reshape(3),
            range_high=np.asarray(range_high, dtype=np.float64).reshape(3),
        )
        with self._rec_lock:  # the worker may be starting a new segment (which logs it too)
            self._sensor_info = info
            try:
                self._rec.log("sensor/info", info, static=True)
            except (RuntimeError, ValueError) as exc:
                self._report_failure(exc)

    def log_vibration(self, t_mono_ns: int, epoch_ns: int, report: VibrationReport) -> None:
        """Queues a vibration report (entities under ``vibration/``); never blocks, dropped when the queue is full."""
        if self._worker is None or self._closed:
            return
        item = _Vibration(
            int(t_mono_ns),
            int(epoch_ns),
            np.asarray(report.level_m_s2, np.float64).copy(),
            np.asarray(report.freq_hz, np.float64).copy(),
            np.asarray(report.clip_count, np.float64).copy(),
            float(report.cutoff_hz),
            1e3 * float(report.delay_s),
        )
        if not self._queue.put(item):
            self._dropped_events += 1

    def event(self, t_mono_ns: int, level: str, text: str) -> None:
        """Queues a text event (level "info", "warning" or "error"); never blocks."""
        if level not in EVENT_LEVELS:
            raise ValueError(f"event level {level!r}: must be one of {', '.join(EVENT_LEVELS)}")
        if self._worker is None or self._closed:
            return
        if not self._queue.put(_Event(int(t_mono_ns), level, str(text))):
            self._dropped_events += 1

    def discard(self) -> None:
        """Closes and deletes the files this logger wrote: a run that stops at start (a setting that
        does not fit the sensor, exit 2) leaves no recording behind."""
        self.close()
        for path in self._segments:
            with contextlib.suppress(OSError):
                path.unlink()
        self._segments = []

    def close(self) -> None:
        """Sends what is queued, flushes and disconnects, so the .rrd is complete. Idempotent."""
        if self._closed:
            return
        self._closed = True
        worker = self._worker
        if worker is None or self._rec is None:
            return
        self._stop.set()
        self._wake.set()
        worker.join(timeout=_CLOSE_TIMEOUT_S)
        rec = self._rec
        if worker.is_alive():
            _log.error(
                "Rerun logger: the worker did not finish in %.0f s; the recording may be incomplete", _CLOSE_TIMEOUT_S
            )
        else:
            self._worker = None
            self._count_leftovers()
        if not self._sink_broken:
            try:
                rec.flush(timeout_sec=_FLUSH_TIMEOUT_S)
            except RuntimeError as exc:
                self._report_failure(exc)
        self._disconnect(rec)
        if self._dropped_events:
            # After a reported sink failure or overflow this is part of it (the same full queue).
            _log.log(
                logging.INFO if self._failed or self._overflow_reported else logging.WARNING,
                "Rerun logger: %d events dropped (queue full)",
                self._dropped_events,
            )
        if len(self._segments) > 1:
            _log.info(
                "Rerun log: %d files of this run kept: %s",
                len(self._segments),
                ", ".join(p.name for p in self._segments),
            )

    def _disconnect(self, rec: rr.RecordingStream) -> None:
        """rec.disconnect() (writes the footer), on a helper thread so that close() always returns.

        rerun 0.41: when its file writer dies (disk full, I/O error) while a flush is pending, the
        sink is wedged: disconnect(), set_sinks() and rerun's own atexit shutdown wait forever. The
        helper thread keeps the recording referenced (its __del__ would wait too), and rerun's atexit
        handler is unregistered so that the process can still exit.
        """
        closer = threading.Thread(target=rec.disconnect, name="tiltlink-rerun-close", daemon=True)
        closer.start()
        closer.join(timeout=_BROKEN_CLOSE_TIMEOUT_S if self._sink_broken else _CLOSE_TIMEOUT_S)
        if closer.is_alive():
            _log.log(
                logging.INFO if self._failed else logging.WARNING,  # a failure already reported: a detail of it
                "Rerun sink did not close (its writer has failed); abandoning it so that the process can exit",
            )
            rr.unregister_shutdown()

    def __enter__(self) -> RerunLogger:
        self.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ open helpers

    def _prepare_file(self) -> Path:
        """The first file's path; a missing folder is created. OutputError names the folder and the setting."""
        key = "[rerun] path" if self.settings.path else "[rerun] dir"
        folder = Path(self.settings.path).parent if self.settings.path else Path(self.settings.dir)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{folder}: cannot create the Rerun log folder ({key}): {exc.strerror or exc}") from exc
        if not folder.is_dir():
            raise OutputError(f"{folder}: the Rerun log folder ({key}) is not a directory")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise OutputError(f"{folder}: the Rerun log folder ({key}) is not writable")
        return Path(self.settings.path) if self.settings.path else self._unique_name(folder)

    def _new_stream(self) -> rr.RecordingStream:
        return rr.RecordingStream(self.recording_name, recording_id=self._recording_id)

    def _start_file(self, path: Path, rec: rr.RecordingStream | None = None) -> rr.RecordingStream:
        """A recording streaming to ``path`` with the blueprint and every static entity (sensor/info too).

        With ``rec`` (a rotation), that stream moves to the new file: rerun finishes the old file
        (footer and all) before ``save`` returns, and keeps it when the new one cannot be created.
        One stream for the whole run, because rerun 0.41 never ends a Python stream's threads
        (rerun-io/rerun#2116: disconnected, never dropped); a new stream per segment leaked 4
        threads at every rotation in the 30-minute soak.
        """
        reuse = rec is not None
        rec = rec if rec is not None else self._new_stream()
        try:
            try:
                self._save(rec, path)
            except (RuntimeError, OSError) as exc:
                raise OutputError(
                    f"{path}: cannot write the Rerun recording ([rerun] {'path' if self.settings.path else 'dir'}): "
                    f"{_one_line(exc)}"
                ) from exc
            rec.send_recording_name(path.stem)
            rec.send_recording_start_time_nanos(time.time_ns())
            self._log_static(rec)
            if self._sensor_info is not None:
                rec.log("sensor/info", self._sensor_info, static=True)
        except BaseException:
            if not reuse:
                rec.disconnect()
            raise
        return rec

    def _save(self, rec: rr.RecordingStream, path: Path) -> None:
        """``rec.save(path, default_blueprint=default_blueprint())``, without a new blueprint stream per file.

        rerun 0.41's save() builds the blueprint in a new blueprint stream, and a stream's two
        threads never end (rerun-io/rerun#2116): two threads more at every rotation. One blueprint
        stream for the run, given a fresh memory sink and the blueprint again for each file, stores
        the same blueprint. This is rerun's private API (pyproject pins rerun-sdk to 0.41.x); a test
        checks that every segment holds the blueprint and that rotations leave no thread behind.
        """
        import rerun_bindings
        from rerun.recording_stream import RecordingStream

        if self._blueprint_stream is None:
            self._blueprint_stream = RecordingStream._from_native(
                rerun_bindings.new_blueprint(
                    application_id=self.recording_name,
                    make_default=False,
                    make_thread_default=False,
                    default_enabled=True,
                )
            )
        stream = self._blueprint_stream
        memory = stream.memory_recording()
        stream.set_time("blueprint", sequence=0)
        default_blueprint().to_blueprint()._log_to_stream(stream)
        rerun_bindings.save(
            path=str(path), default_blueprint=memory.storage, recording=rec.to_native(), write_footer=True
        )

    def _segment_path(self) -> Path:
        """The next segment: a fresh timestamped name in [rerun] dir, or <stem>-<n>.rrd beside [rerun] path."""
        if self.settings.path:
            first = Path(self.settings.path)
            return first.with_name(f"{first.stem}-{self._segments_started + 1}{first.suffix or '.rrd'}")
        return self._unique_name(Path(self.settings.dir))

    @staticmethod
    def _unique_name(folder: Path) -> Path:
        path = folder / f"tiltlink-{_utc_stamp()}.rrd"
        n = 1
        while path.exists():  # two recordings within a second: do not overwrite the first
            n += 1
            path = folder / f"tiltlink-{_utc_stamp()}-{n}.rrd"
        return path

    def _rotation_due(self) -> bool:
        if self.path is None or self._failed:
            return False
        s = self.settings
        if s.rotate_min > 0 and time.monotonic() - self._segment_started >= s.rotate_min * 60:
            return True
        if s.rotate_mb > 0:
            try:
                return self.path.stat().st_size >= s.rotate_mb * _MB
            except OSError:
                return False
        return False

    def _rotate(self) -> None:
        """Worker: closes the current segment (footer) and goes on in a new file; then applies the size cap."""
        rec = self._rec
        assert rec is not None
        path = self._segment_path()
        try:
            with self._rec_lock:
                self._start_file(path, rec)
        except OutputError as exc:
            self._report_failure(exc)  # the current segment is kept and closed at close()
            return
        with contextlib.suppress(OSError):  # closed, footer and all: what the next segment will weigh too
            self._largest_segment = max(self._largest_segment, self.path.stat().st_size)
        _log.info("Rerun log: %s closed, continuing in %s", self.path, path.name)
        self.path = path
        self._segments.append(path)
        self._segments_started += 1
        self._segment_started = time.monotonic()
        self._styled.clear()  # per-entity styles are static data of each segment
        self._prune()

    def _prune(self) -> None:
        """Deletes the oldest recordings while the folder's total exceeds [rerun] max_total_mb.

        Only files tiltlink names (tiltlink-<UTC>.rrd in [rerun] dir; with [rerun] path, the segments
        of this run), never the current one.
        """
        cap = self.settings.max_total_mb * _MB
        if cap <= 0 or self.path is None:
            return
        folder = self.path.parent
        if self.settings.path:
            candidates = [p for p in self._segments if p != self.path]
        else:
            try:
                candidates = [p for p in folder.iterdir() if _SEGMENT_NAME.fullmatch(p.name) and p != self.path]
            except OSError as exc:
                _log.warning("Rerun log: cannot list %s to keep it under [rerun] max_total_mb: %s", folder, exc)
                return
        sized = []
        for p in candidates:
            try:
                st = p.stat()
            except OSError:
                continue
            sized.append((st.st_mtime_ns, p.name, p, st.st_size))
        sized.sort()
        try:
            current = self.path.stat().st_size
        except OSError:
            return
        # Room is kept for the current segment to grow as big as the others (rotate_mb, plus the layout,
        # static data and footer every segment carries, ~0.1 MB), so the total stays under the cap.
        budget = cap - max(current, self.settings.rotate_mb * _MB, self._largest_segment)
        total = sum(size for *_, size in sized)
        deleted = []
        for _mtime, _name, p, size in sized:
            if total <= budget:
                break
            try:
                p.unlink()
            except OSError as exc:
                _log.warning("Rerun log: cannot delete %s (over [rerun] max_total_mb): %s", p, exc)
                continue
            total -= size
            deleted.append(p.name)
        if deleted:
            self._segments = [p for p in self._segments if p.name not in deleted]
            _log.info(
                "Rerun log: deleted %d oldest recording(s) to stay under [rerun] max_total_mb = %g: %s",
                len(deleted),
                self.settings.max_total_mb,
                ", ".join(deleted),
            )

    def _start_live(self) -> rr.RecordingStream:
        rec = self._new_stream()
        try:
            self._serve(rec, default_blueprint())
            rec.send_recording_name(self.recording_name)
            rec.send_recording_start_time_nanos(time.time_ns())
            self._log_static(rec)
        except BaseException:
            rec.disconnect()
            raise
        return rec

    def _serve(self, rec: rr.RecordingStream, blueprint: rrb.Blueprint) -> None:
        address = f"{self.settings.bind}:{self.settings.port}"
        # rerun binds its gRPC server on a background thread and only logs a failure to listen;
        # try the address first so that a busy port is an OutputError here.
        family = socket.AF_INET6 if ":" in self.settings.bind else socket.AF_INET
        try:
            with socket.socket(family, socket.SOCK_STREAM) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                probe.bind((self.settings.bind, self.settings.port))
        except OSError as exc:
            raise OutputError(f"{address}: cannot serve Rerun: {exc.strerror or exc}") from exc
        try:
            # A viewer that never connects: the server buffers at most live_memory_mb (rerun's default is 1 GiB).
            server = rr.GrpcServerSink(
                bind_ip=self.settings.bind,
                port=self.settings.port,
                server_memory_limit=f"{round(self.settings.live_memory_mb * _MB)}B",
            )
            rec.set_sinks(server, default_blueprint=blueprint)
        except (RuntimeError, ValueError) as exc:
            raise OutputError(f"{address}: cannot serve Rerun: {_one_line(exc)}") from exc
        _log.info("Rerun live at %s", server.uri)

    @staticmethod
    def _log_static(rec: rr.RecordingStream) -> None:
        xyz = rr.SeriesLines(names=["x", "y", "z"], colors=_RGB)
        for path in ("sensor/raw", "accel/tilt", "accel/filtered"):
            rec.log(path, xyz, static=True)
        styles = {
            "health/norm": "|m|",
            "angles/paper/pitch_deg": "paper pitch (α3)",
            "angles/paper/roll_deg": "paper roll (β3)",
            "angles/mav/pitch_deg": "MAVLink pitch",
            "angles/mav/roll_deg": "MAVLink roll",
            "rates/roll_deg_s": "roll rate",
            "rates/pitch_deg_s": "pitch rate",
        }
        for path, name in styles.items():
            rec.log(path, rr.SeriesLines(names=name), static=True)
        # 3D: world is the level frame, NED-like (x north/forward at zero yaw, z down); world/sensor
        # is the body (FRD), rotated by the tick quaternion.
        rec.log("world", rr.ViewCoordinates.FRD, static=True)
        rec.log(
            "world/level",
            rr.Arrows3D(vectors=np.eye(3) * 1.2, colors=[[120, 120, 120]] * 3, labels=["N", "E", "D"]),
            static=True,
        )
        rec.log(
            "world/sensor/board",
            rr.Boxes3D(half_sizes=[[0.5, 0.35, 0.04]], colors=[[40, 120, 60]], fill_mode="solid"),
            static=True,
        )
        rec.log(
            "world/sensor/axes",
            rr.Arrows3D(vectors=np.eye(3) * 0.8, colors=_RGB, labels=["F", "R", "D"]),
            static=True,
        )
        rec.log("world/sensor/gravity", rr.Arrows3D.from_fields(colors=[[240, 200, 0]], labels=["g"]), static=True)

    # ------------------------------------------------------------------ worker

    def _run(self) -> None:
        """Worker loop: wake every poll interval (or at close), take what is queued, send batches.

        Polling rather than a blocking get() keeps log() cheap: a put with no waiting consumer
        does not have to wake a thread. A batch that is due waits for the main loop's next block
        (log() wakes the worker then, or poll_s passes): the main loop has just sent its MAVLink
        and its next read is not due for a while, so the batch's Python work (~5 ms) does not hold
        the GIL while a block is processed (the interpreter hands it over in 5 ms slices, which
        added up to 5 ms to the latency of the ~1 % of blocks that overlapped a batch). A backlog
        (a source faster than real time) is sent as it is taken, as it comes.
        """
        batch_ns = int(self.settings.batch_s * 1e9)
        poll_s = min(_POLL_S, self.settings.batch_s / 4)
        pending: list[tuple[BlockResult, int]] = []
        events: list[_Event] = []
        first_wall = 0.0  # host time the oldest unsent item was taken
        first_t: int | None = None  # sample time of the oldest pending sample
        last_t = 0
        held = False  # a batch was due at the last wake: send it at this one
        while True:
            self._wake.wait(poll_s)
            self._wake.clear()
            stopping = self._stop.is_set()
            send_now = stopping or held
            while True:
                item = self._queue.take()
                if item is None:
                    break
                if not pending and not events:
                    first_wall = time.monotonic()
                if isinstance(item, (_Event, _Vibration)):
                    events.append(item)  # type: ignore[arg-type]
                    continue
                result, epoch_ns = item  # type: ignore[misc]
                pending.append((result, epoch_ns))
                self._epoch_ns = epoch_ns
                t = result.block.t_mono_ns
                if len(t):
                    first_t = int(t[0]) if first_t is None else first_t
                    last_t = int(t[-1])
                covered = first_t is not None and last_t - first_t >= batch_ns  # the batch covers batch_s
                if covered and (send_now or len(self._queue)):
                    self._send_pending(pending, events)
                    pending, events, first_t = [], [], None
                    held = False
            # Send on close, when the batch covers batch_s, or when the oldest item has waited batch_s
            # (slow data or an idle queue). Events wait for the run's epoch (carried by the first
            # block) so that they land on the same "t" as the samples; at close they go out anyway.
            covered = first_t is not None and last_t - first_t >= batch_ns
            due = covered or bool((pending or events) and time.monotonic() - first_wall >= self.settings.batch_s)
            if stopping or (due and (send_now or not pending)):
                send_events = stopping or self._epoch_ns is not None
                self._send_pending(pending, events if send_events else [])
                pending, first_t = [], None
                if send_events:
                    events = []
                held = False
            elif due:
                held = True
                self._wake_on_block = True
            if stopping:
                return

    def _send_pending(self, pending: list[tuple[BlockResult, int]], events: list[_Event]) -> None:
        if not pending and not events:
            return
        samples = sum(len(result.block) for result, _ in pending)
        if self._failed:
            self._dropped_worker += samples
            return
        if samples and self._rotation_due():  # before a batch, so that no segment is left without samples
            self._rotate()
            if self._failed:
                self._dropped_worker += samples
                return
        try:
            self._send_batch(pending, events)
        except Exception as exc:  # the worker boundary: a sink error ends Rerun logging, never the run
            self._report_failure(exc)
            self._dropped_worker += samples
            return
        self._logged += samples
        if self._overflowed and not self._overflow_reported:
            self._report_overflow()
        if self.path is not None:
            self._check_free_space(self.path.parent)

    def _report_overflow(self) -> None:
        """Once per run, after a batch that did reach the sink: a slow sink, not a dead one.

        A sink that dies makes the queue overflow too, while the worker waits on it; then only the
        failure is reported (``_report_failure``), so that one fault gives one message.
        """
        self._overflow_reported = True
        _log.warning(
            "Rerun log %s cannot keep up (slow disk?): its queue of %d blocks was full; samples are "
            "dropped from the log (counted) until it catches up, MAVLink is not affected",
            self.path or "sink",
            self.settings.queue_blocks,
        )
        self._notices.append(("warning", "Rerun log behind: samples dropped"))

    def _file_cannot_grow(self) -> str | None:
        """Why the current file cannot take another byte, or None (it may be a slow disk)."""
        if self.path is None:
            return None
        try:
            size = self.path.stat().st_size
            free = _free_bytes(self.path.parent)
        except OSError:
            return None
        limit, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
        if limit != resource.RLIM_INFINITY and size >= limit:
            return f"the file is at the process's file size limit ({limit} bytes)"
        if free < _FULL_BYTES:
            return f"the disk is full ({free} bytes free)"
        return None

    def _check_free_space(self, folder: Path) -> None:
        """Stops logging, with a complete file, before the disk is full (a full disk wedges rerun 0.41)."""
        try:
            free = _free_bytes(folder)
        except OSError:
            return  # the flush just succeeded; a failing statvfs is no reason to stop
        if free < _MIN_FREE_BYTES:
            self._failed = True
            _log.error(
                "Rerun log %s: only %.0f MiB free on its disk; Rerun logging stopped (the file stays complete), "
                "samples from here on are counted as dropped",
                self.path,
                free / 2**20,
            )
            self._notices.append(("error", "Rerun log stopped: disk nearly full"))

    def _report_failure(self, exc: BaseException) -> None:
        self._sink_broken = True
        if self._failed:
            return
        self._failed = True
        self._overflow_reported = True  # an overflow while waiting on a dying sink is part of this
        where = self.path if self.path is not None else f"{self.settings.bind}:{self.settings.port}"
        _log.error(
            "Rerun sink %s failed (%s: %s); Rerun logging stopped, samples from here on are counted as dropped",
            where,
            type(exc).__name__,
            _one_line(exc),
        )
        self._notices.append(("error", "Rerun log stopped: write failed"))

    def _send_batch(self, pending: list[tuple[BlockResult, int]], events: list[_Event]) -> None:
        """Sends one batch as columns, then flushes: a flush error is how a dead sink shows up."""
        rec = self._rec
        assert rec is not None
        if pending:
            self._send_samples(rec, pending)
            self._send_ticks(rec, pending)
        vibrations = [e for e in events if isinstance(e, _Vibration)]
        events = [e for e in events if not isinstance(e, _Vibration)]
        if events:
            self._send_events(rec, events)
        if vibrations:
            self._send_vibrations(rec, vibrations)
        self._flush(rec)

    def _flush(self, rec: rr.RecordingStream) -> None:
        """rec.flush() in slices of _FLUSH_SLICE_S, up to _FLUSH_TIMEOUT_S in all.

        Between slices, a file that cannot grow (at the process's RLIMIT_FSIZE, or on a disk with
        almost nothing free) is a failure at once: when rerun 0.41's writer dies during a flush, that
        flush only ever times out, and a slow disk would look the same for the whole timeout.
        """
        deadline = time.monotonic() + _FLUSH_TIMEOUT_S
        while True:
            started = time.monotonic()
            slice_s = max(0.01, min(_FLUSH_SLICE_S, deadline - started))
            try:
                rec.flush(timeout_sec=slice_s)
                return
            except RuntimeError as exc:
                if "timed out" not in str(exc).lower() or time.monotonic() >= deadline:
                    raise
                full = self._file_cannot_grow()
                if full is not None:
                    raise RuntimeError(f"{_one_line(exc)}: {full}") from exc
                time.sleep(max(0.0, started + slice_s - time.monotonic()))  # never a busy loop

    def _send_vibrations(self, rec: rr.RecordingStream, items: list[_Vibration]) -> None:
        """vibration/level (VIBE x, y, z, m/s^2), vibration/lines_hz (tracked lines), vibration/clipped
        (samples at the rails per sensor axis, since start), vibration/cutoff_hz and vibration/delay_ms."""
        t_mono = np.array([v.t_mono_ns for v in items], dtype=np.int64)
        indexes = self._indexes(t_mono, np.array([v.epoch_ns for v in items], dtype=np.int64))
        levels = np.stack([v.level_m_s2 for v in items])
        rec.send_columns("vibration/level", indexes, [_scalar_column(levels)])
        width = max(len(v.lines_hz) for v in items)
        if width:
            lines = np.full((len(items), width), np.nan)
            for i, v in enumerate(items):
                lines[i, : len(v.lines_hz)] = v.lines_hz
            rec.send_columns("vibration/lines_hz", indexes, [_scalar_column(lines)])
        clipped = np.stack([v.clip_count for v in items])
        rec.send_columns("vibration/clipped", indexes, [_scalar_column(clipped)])
        rec.send_columns("vibration/cutoff_hz", indexes, [_scalar_column([v.cutoff_hz for v in items])])
        rec.send_columns("vibration/delay_ms", indexes, [_scalar_column([v.delay_ms for v in items])])

    @staticmethod
    def _indexes(t_mono_ns: np.ndarray, epoch_ns: np.ndarray) -> list[rr.TimeColumn]:
        t_ns = (t_mono_ns - epoch_ns).astype("timedelta64[ns]")
        return [rr.TimeColumn(TIMELINE_T, duration=t_ns), rr.TimeColumn(TIMELINE_MONO, sequence=t_mono_ns)]

    def _send_samples(self, rec: rr.RecordingStream, pending: list[tuple[BlockResult, int]]) -> None:
        blocks = [result.block for result, _ in pending]
        t_mono = np.concatenate([b.t_mono_ns for b in blocks])
        if not len(t_mono):
            return
        epoch = np.concatenate([np.full(len(r.block), e, dtype=np.int64) for r, e in pending])
        indexes = self._indexes(t_mono, epoch)
        raw = np.concatenate([b.accel_raw for b in blocks]).astype(np.float64, copy=False)
        rec.send_columns("sensor/raw", indexes, [_scalar_column(raw)])
        tilt = np.concatenate([np.asarray(r.accel_tilt_g, np.float64).reshape(-1, 3) for r, _ in pending])
        rec.send_columns("accel/tilt", indexes, [_scalar_column(tilt)])
        filtered = np.concatenate([np.asarray(r.filtered_tilt_g, np.float64).reshape(-1, 3) for r, _ in pending])
        rec.send_columns("accel/filtered", indexes, [_scalar_column(filtered)])
        with_temp = [(r.block, e) for r, e in pending if r.block.temp_c is not None and len(r.block)]
        if with_temp:
            t_temp = np.concatenate([b.t_mono_ns for b, _ in with_temp])
            e_temp = np.concatenate([np.full(len(b), e, dtype=np.int64) for b, e in with_temp])
            temp = np.concatenate([b.temp_c for b, _ in with_temp])
            if "sensor/temp_c" not in self._styled:  # no entity at all when the driver has no thermometer
                rec.log("sensor/temp_c", rr.SeriesLines(names="temperature"), static=True)
                self._styled.add("sensor/temp_c")
            rec.send_columns("sensor/temp_c", self._indexes(t_temp, e_temp), [_scalar_column(temp)])

    def _send_ticks(self, rec: rr.RecordingStream, pending: list[tuple[BlockResult, int]]) -> None:
        ticks = [r.ticks for r, _ in pending]
        t_mono = np.concatenate([np.asarray(k.t_mono_ns, np.int64).reshape(-1) for k in ticks])
        if not len(t_mono):
            return
        epoch = np.concatenate([np.full(len(r.ticks), e, dtype=np.int64) for r, e in pending])

        def cat(name: str, width: int = 0) -> np.ndarray:
            shape = (-1, width) if width else (-1,)
            return np.concatenate([np.asarray(getattr(k, name)).reshape(shape) for k in ticks])

        norm = cat("norm").astype(np.float64)
        valid = cat("valid").astype(bool)
        reason = cat("reason").astype(str)

        rec.send_columns("health/norm", self._indexes(t_mono, epoch), [_scalar_column(norm)])
        if np.any(valid):
            at_valid = self._indexes(t_mono[valid], epoch[valid])  # one index for the six series of valid ticks
            rates = np.degrees(cat("rate_frd_rad_s", 3).astype(np.float64)[valid])
            for path, values in (
                ("angles/paper/pitch_deg", cat("pitch_deg").astype(np.float64)[valid]),
                ("angles/paper/roll_deg", cat("roll_deg").astype(np.float64)[valid]),
                ("angles/mav/roll_deg", np.degrees(cat("mav_roll_rad").astype(np.float64)[valid])),
                ("angles/mav/pitch_deg", np.degrees(cat("mav_pitch_rad").astype(np.float64)[valid])),
                ("rates/roll_deg_s", rates[:, 0]),
                ("rates/pitch_deg_s", rates[:, 1]),
            ):
                rec.send_columns(path, at_valid, [_scalar_column(values)])
        for name in sorted(set(reason[~valid].tolist())):
            rows = (~valid) & (reason == name)
            label = name or "unknown"
            path = f"health/rejected/{label}"
            if path not in self._styled:  # points, named after the reason, so the legend says why
                rec.log(path, rr.SeriesPoints(names=label, markers="cross", marker_sizes=4.0), static=True)
                self._styled.add(path)
            rec.send_columns(path, self._indexes(t_mono[rows], epoch[rows]), [_scalar_column(norm[rows])])
        self._send_orientation(rec, t_mono, epoch, valid, cat("quaternion", 4), cat("m_tilt", 3))

    def _send_orientation(
        self,
        rec: rr.RecordingStream,
        t_mono: np.ndarray,
        epoch: np.ndarray,
        valid: np.ndarray,
        quaternion_wxyz: np.ndarray,
        m_tilt: np.ndarray,
    ) -> None:
        """world/sensor and its gravity arrow, from valid ticks, at most one per 1/orientation_hz slot."""
        period_ns = int(1e9 / self.settings.orientation_hz)
        rows = np.flatnonzero(valid)
        if not len(rows):
            return
        bucket = t_mono[rows] // period_ns
        if bucket[0] < self._orientation_bucket:  # the clock went back (a new source): start over
            self._orientation_bucket = -1
        first_in_bucket = np.r_[True, bucket[1:] != bucket[:-1]] & (bucket > self._orientation_bucket)
        rows = rows[first_in_bucket]
        if not len(rows):
            return
        self._orientation_bucket = int(bucket[first_in_bucket][-1])
        indexes = self._indexes(t_mono[rows], epoch[rows])
        q = np.asarray(quaternion_wxyz[rows], dtype=np.float64)
        xyzw = q[:, [1, 2, 3, 0]]  # ours is (w, x, y, z); rerun wants (x, y, z, w)
        rec.send_columns("world/sensor", indexes, rr.Transform3D.columns(quaternion=xyzw))
        # m_tilt is the specific force in FLU; gravity in the body FRD frame is -(mx, -my, -mz).
        m = np.asarray(m_tilt[rows], dtype=np.float64)
        gravity_frd = np.column_stack([-m[:, 0], m[:, 1], m[:, 2]])
        rec.send_columns("world/sensor/gravity", indexes, rr.Arrows3D.columns(vectors=gravity_frd))

    def _send_events(self, rec: rr.RecordingStream, events: list[_Event]) -> None:
        t_mono = np.array([e.t_mono_ns for e in events], dtype=np.int64)
        # Events carry no epoch; use the run's (the last block's), or the first event's before any block.
        epoch_ns = self._epoch_ns if self._epoch_ns is not None else int(t_mono.min())
        indexes = self._indexes(t_mono, np.full(len(events), epoch_ns, dtype=np.int64))
        levels = [str(EVENT_LEVELS[e.level]) for e in events]
        rec.send_columns("events", indexes, rr.TextLog.columns(text=[e.text for e in events], level=levels))

    def _count_leftovers(self) -> None:
        """After the worker has stopped: blocks queued after its last look count as dropped."""
        while True:
            item = self._queue.take()
            if item is None:
                return
            if isinstance(item, tuple):
                self._dropped_worker += len(item[0].block)


__all__ = ["EVENT_LEVELS", "RerunLogger", "default_blueprint"]
