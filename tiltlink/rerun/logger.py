"""Logs samples, ticks and events to Rerun (rerun-sdk 0.41), off the real-time path.

The only module that imports rerun. The main loop calls ``log()`` once per block; that call only
puts the block on a bounded queue (a put that never waits) and counts the samples it had to drop
when the queue is full. A worker thread gathers blocks until they cover ``batch_s`` of samples (or
the oldest has waited that long), concatenates them and sends each entity as one ``send_columns``
call — never a per-sample ``rr.log`` (~50-100 us each, where a column costs ~100 us per call
whatever its length).

What goes where (timelines, entity paths, styles, the blueprint): ``tiltlink.rerun.schema``.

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
import resource
import shutil
import socket
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from types import TracebackType

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from tiltlink.config import RerunSettings
from tiltlink.core.vibration import VibrationReport
from tiltlink.errors import OutputError
from tiltlink.rerun.files import MB, first_path, prune, segment_path
from tiltlink.rerun.schema import (
    EVENT_LEVELS,
    CrossCheckRows,
    EntityWriter,
    Event,
    Vibration,
    default_blueprint,
    log_static,
)
from tiltlink.samples import BlockResult

_log = logging.getLogger(__name__)

_FLUSH_TIMEOUT_S = 10.0  # a sink that cannot take one batch in this long is treated as failed
_FLUSH_SLICE_S = 0.5  # ... checked this often for a file that cannot grow (see _flush)
_FULL_BYTES = 2**20  # less free than this on the file's disk while a flush waits: the disk is full
_CLOSE_TIMEOUT_S = 30.0  # close() gives the worker, then rerun's disconnect, this long each
_BROKEN_CLOSE_TIMEOUT_S = 2.0  # ... and a sink that has failed only this long (it may never return)
_MIN_FREE_BYTES = 64 * 2**20  # the file sink stops, with a complete file, below this much free disk
_POLL_S = 0.125  # the worker looks at the queue this often, at most batch_s / 4 (0.05: +0.3 % of a core at 50 Hz)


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


def _free_bytes(folder: Path) -> int:
    return shutil.disk_usage(folder).free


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
        self._writer = EntityWriter(settings.orientation_hz)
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
                path = first_path(self.settings)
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
        item = Vibration(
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

    def log_crosscheck(
        self,
        t_mono_ns: np.ndarray,
        epoch_ns: int,
        autopilot_roll_deg: np.ndarray,
        autopilot_pitch_deg: np.ndarray,
        difference_deg: np.ndarray,
        heard: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Queues judged cross-check ticks (angles/autopilot/, crosscheck/) and the ATTITUDEs taken
        (``heard``: host arrival ns, roll rad, pitch rad; autopilot/attitude_rad); never blocks, dropped when full."""
        empty = np.zeros(0)
        heard_t, heard_roll, heard_pitch = heard if heard is not None else (empty, empty, empty)
        if self._worker is None or self._closed or not (len(t_mono_ns) or len(heard_t)):
            return
        item = CrossCheckRows(
            np.asarray(t_mono_ns, np.int64).copy(),
            int(epoch_ns),
            np.asarray(autopilot_roll_deg, np.float64).copy(),
            np.asarray(autopilot_pitch_deg, np.float64).copy(),
            np.asarray(difference_deg, np.float64).copy(),
            np.asarray(heard_t, np.int64).copy(),
            np.asarray(heard_roll, np.float64).copy(),
            np.asarray(heard_pitch, np.float64).copy(),
        )
        if not self._queue.put(item):
            self._dropped_events += 1

    def event(self, t_mono_ns: int, level: str, text: str) -> None:
        """Queues a text event (level "info", "warning" or "error"); never blocks."""
        if level not in EVENT_LEVELS:
            raise ValueError(f"event level {level!r}: must be one of {', '.join(EVENT_LEVELS)}")
        if self._worker is None or self._closed:
            return
        if not self._queue.put(Event(int(t_mono_ns), level, str(text))):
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
            log_static(rec)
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

    def _rotation_due(self) -> bool:
        if self.path is None or self._failed:
            return False
        s = self.settings
        if s.rotate_min > 0 and time.monotonic() - self._segment_started >= s.rotate_min * 60:
            return True
        if s.rotate_mb > 0:
            try:
                return self.path.stat().st_size >= s.rotate_mb * MB
            except OSError:
                return False
        return False

    def _rotate(self) -> None:
        """Worker: closes the current segment (footer) and goes on in a new file; then applies the size cap."""
        rec = self._rec
        assert rec is not None
        path = segment_path(self.settings, self._segments_started)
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
        self._writer.new_segment()
        self._prune()

    def _prune(self) -> None:
        """Deletes the oldest recordings while the folder's total exceeds [rerun] max_total_mb (``files.prune``)."""
        if self.path is None:
            return
        deleted = prune(self.settings, self.path, self._segments, self._largest_segment)
        if deleted:
            self._segments = [p for p in self._segments if p.name not in deleted]

    def _start_live(self) -> rr.RecordingStream:
        rec = self._new_stream()
        try:
            self._serve(rec, default_blueprint())
            rec.send_recording_name(self.recording_name)
            rec.send_recording_start_time_nanos(time.time_ns())
            log_static(rec)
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
                server_memory_limit=f"{round(self.settings.live_memory_mb * MB)}B",
            )
            rec.set_sinks(server, default_blueprint=blueprint)
        except (RuntimeError, ValueError) as exc:
            raise OutputError(f"{address}: cannot serve Rerun: {_one_line(exc)}") from exc
        _log.info("Rerun live at %s", server.uri)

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
        events: list[Event] = []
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
                if isinstance(item, (Event, Vibration, CrossCheckRows)):
                    events.append(item)  # type: ignore[arg-type]
                    continue
                result, epoch_ns = item  # type: ignore[misc]
                pending.append((result, epoch_ns))
                self._writer.epoch_ns = epoch_ns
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
                send_events = stopping or self._writer.epoch_ns is not None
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

    def _send_pending(self, pending: list[tuple[BlockResult, int]], events: list[Event]) -> None:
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

    def _send_batch(self, pending: list[tuple[BlockResult, int]], events: list[Event]) -> None:
        """Sends one batch as columns, then flushes: a flush error is how a dead sink shows up."""
        rec = self._rec
        assert rec is not None
        if pending:
            self._writer.samples(rec, pending)
            self._writer.ticks(rec, pending)
        vibrations = [e for e in events if isinstance(e, Vibration)]
        crosschecks = [e for e in events if isinstance(e, CrossCheckRows)]
        events = [e for e in events if isinstance(e, Event)]
        if events:
            self._writer.events(rec, events)
        if vibrations:
            self._writer.vibrations(rec, vibrations)
        if crosschecks:
            self._writer.crosscheck(rec, crosschecks)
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

    def _count_leftovers(self) -> None:
        """After the worker has stopped: blocks queued after its last look count as dropped."""
        while True:
            item = self._queue.take()
            if item is None:
                return
            if isinstance(item, tuple):
                self._dropped_worker += len(item[0].block)


__all__ = ["EVENT_LEVELS", "RerunLogger", "default_blueprint"]
