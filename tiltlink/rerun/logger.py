"""Logs samples, ticks and events to Rerun (rerun-sdk 0.41), off the real-time path.

The main loop calls ``log()`` once per block; that call only
puts the block on a bounded queue (a put that never waits) and counts the samples it had to drop
when the queue is full. A worker thread gathers blocks until they cover ``batch_s`` of samples (or
the oldest has waited that long), concatenates them and sends each entity as one arrow chunk —
never a per-sample ``rr.log``: a chunk costs about the same whatever its length, so the cost is per batch.

What goes where (timelines, entity paths, styles, the blueprint): ``tiltlink.rerun.schema``. How a batch is
sent, entity by entity: ``tiltlink.rerun.columns``.

Where it goes (a file in segments, or a live server): ``tiltlink.rerun.recording``; how a sink's faults
are found and reported: ``tiltlink.rerun.faults``.

Failures during the run never reach the main loop; each is reported once through ``logging``, once
as a notice the caller sends as STATUSTEXT (``take_notices``), and the logger becomes a counter of
dropped samples:
  * below ``faults.MIN_FREE_BYTES`` free on the file's disk, logging stops while the sink still works,
    so that close() leaves a complete file;
  * a sink that dies anyway (rerun's file writer stops on a write error without raising) is found
    by the worker's ``flush`` after each batch, which raises. When the writer dies during that
    flush, the flush only times out; a file that cannot grow (RLIMIT_FSIZE, a full disk) is then
    found between flush slices within ~0.5 s (``SinkFaults.flush``). close() then never waits on it for long
    (see ``Recording.disconnect`` for the rerun 0.41 hang this avoids);
  * a sink slower than the data (slow disk): the queue fills and log() drops and counts samples;
    reported once, after a batch did get through (a dying sink fills the queue too, and then only
    its failure is reported).

Call ``close()`` on every exit path, SIGTERM included (the CLI turns SIGTERM into a stop of the main loop):
without it the last batch and the footer of the .rrd file are lost.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from types import TracebackType

import numpy as np
import rerun as rr

from tiltlink.config import RerunSettings
from tiltlink.core.vibration import VibrationReport
from tiltlink.errors import OutputError
from tiltlink.rerun.block_queue import BoundedQueue
from tiltlink.rerun.columns import EntityWriter
from tiltlink.rerun.faults import SinkFaults
from tiltlink.rerun.recording import Recording
from tiltlink.rerun.schema import EVENT_LEVELS, CrossCheckRows, Event, Vibration, default_blueprint
from tiltlink.samples import BlockResult

_log = logging.getLogger(__name__)

_FLUSH_TIMEOUT_S = 10.0  # a sink that cannot take one batch in this long is treated as failed
_CLOSE_TIMEOUT_S = 30.0  # close() gives the worker, then rerun's disconnect, this long each
_BROKEN_CLOSE_TIMEOUT_S = 2.0  # ... and a sink that has failed only this long (it may never return)
_POLLS_PER_BATCH = 4  # the worker looks at the queue batch_s / 4 apart, and at once when it is half full


class RerunLogger:
    """Rerun output: ``open()``, then ``log()``/``event()`` from the main loop, then ``close()``.

    ``log()`` and ``event()`` never block and never raise for a sink problem; samples that cannot be
    queued are counted in ``dropped_samples``. ``logged_samples`` counts samples whose batch reached
    the sink (its flush succeeded). After ``close()``, logged + dropped = samples passed to ``log()``.
    """

    def __init__(self, settings: RerunSettings, *, recording_name: str = "tiltlink") -> None:
        self.settings = settings
        self.recording_name = recording_name
        self._queue = BoundedQueue(max(1, settings.queue_blocks))
        self._recording = Recording(settings, recording_name)  # the stream, its files or its server
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()  # ends the worker's wait: close(), or a block logged while a batch is due
        self._wake_on_block = False  # worker: a batch is due, log() should wake it (set back by log())
        self._wake_at = max(1, settings.queue_blocks // 2)  # log() wakes the worker at this many queued items
        self._opened = False
        self._closed = False
        # Counters, each written by one thread only (read from any).
        self._dropped_main = 0  # main thread: queue full, or log() after close()
        self._dropped_worker = 0  # worker (and close() after the join): the sink failed
        self._logged = 0  # worker
        self._dropped_events = 0
        self._queue_peak = 0  # main thread: most blocks/events waiting in the queue at once
        # Worker state.
        self._writer = EntityWriter(settings.orientation_hz)
        self._faults = SinkFaults(settings, _log)  # what went wrong, reported once each; the notices

    # ------------------------------------------------------------------ public

    @property
    def path(self) -> Path | None:
        """The current .rrd file (file sink), else None."""
        return self._recording.path

    @property
    def segments(self) -> list[Path]:
        """The .rrd files this logger has written, oldest first (more than one after a rotation)."""
        return list(self._recording.segments)

    def take_notices(self) -> list[tuple[str, str]]:
        """(severity, text of at most 50 characters) for each problem since the last call, once each.

        The detailed reason has already gone to ``logging``; the caller sends these as STATUSTEXT.
        """
        return self._faults.take_notices()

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
            self._recording.start()
        except OutputError as exc:
            if self.settings.required:
                raise
            self._opened = True  # as sink "off", but every sample is counted as dropped
            _log.warning("%s; running on without Rerun logging ([rerun] required = false)", exc)
            self._faults.notices.append(
                ("warning", "Rerun log off: cannot write it" if sink == "file" else "Rerun live off: cannot serve it")
            )
            return None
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
            self._faults.overflowed = (
                True  # reported by the worker once its sink has taken a batch (see SinkFaults.report_overflow)
            )
        queued = len(self._queue)
        self._queue_peak = max(self._queue_peak, queued)
        # A batch is due: the worker sends it now, in the pause after this block. Half full: it takes them now.
        if self._wake_on_block or queued >= self._wake_at:
            self._wake_on_block = False
            self._wake.set()

    def describe_sensor(self, sample_rate_hz: float, range_low: np.ndarray, range_high: np.ndarray) -> None:
        """Static ``sensor/info``: the nominal sample rate and the clipping limits (driver unit).

        With them, ``tiltlink replay FILE.rrd`` rebuilds the same filter and finds the same clipped
        samples, so it gives back the recorded estimate exactly. Call once, after open().
        """
        if self._recording.rec is None or self._closed or self._faults.failed:
            return
        info = rr.AnyValues(
            sample_rate_hz=float(sample_rate_hz),
            range_low=np.asarray(range_low, dtype=np.float64).reshape(3),
            range_high=np.asarray(range_high, dtype=np.float64).reshape(3),
        )
        try:
            self._recording.log_sensor_info(info)
        except (RuntimeError, ValueError) as exc:
            self._faults.report_failure(exc, self.path)

    def log_vibration(self, t_mono_ns: int, epoch_ns: int, report: VibrationReport) -> None:
        """Queues a vibration report (entities under ``vibration/``); never blocks, dropped when the queue is full."""
        if self._worker is None or self._closed:
            return
        self._queue_event(Vibration.of_report(t_mono_ns, epoch_ns, report))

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
        (``heard``: host arrival ns, roll rad, pitch rad; autopilot/attitude_rad); never blocks, dropped when full.

        Only ticks with the autopilot's angles or a difference are logged: rows with neither (no autopilot
        heard, every tick of a run without one) take no place in the queue.
        """
        empty = np.zeros(0)
        heard_t, heard_roll, heard_pitch = heard if heard is not None else (empty, empty, empty)
        if self._worker is None or self._closed:
            return
        if not len(heard_t) and not (np.isfinite(autopilot_roll_deg).any() or np.isfinite(difference_deg).any()):
            return
        self._queue_event(
            CrossCheckRows.of_arrays(
                t_mono_ns,
                epoch_ns,
                autopilot_roll_deg,
                autopilot_pitch_deg,
                difference_deg,
                heard_t,
                heard_roll,
                heard_pitch,
            )
        )

    def event(self, t_mono_ns: int, level: str, text: str) -> None:
        """Queues a text event (level "info", "warning" or "error"); never blocks."""
        if level not in EVENT_LEVELS:
            raise ValueError(f"event level {level!r}: must be one of {', '.join(EVENT_LEVELS)}")
        if self._worker is None or self._closed:
            return
        self._queue_event(Event(int(t_mono_ns), level, str(text)))

    def _queue_event(self, item: Event | Vibration | CrossCheckRows) -> None:
        if not self._queue.put(item):
            self._dropped_events += 1

    def discard(self) -> None:
        """Closes and deletes the files this logger wrote: a run that stops at start (a setting that
        does not fit the sensor, exit 2) leaves no recording behind."""
        self.close()
        self._recording.delete_files()

    def close(self) -> None:
        """Sends what is queued, flushes and disconnects, so the .rrd is complete. Idempotent."""
        if self._closed:
            return
        self._closed = True
        worker = self._worker
        if worker is None or self._recording.rec is None:
            return
        self._stop.set()
        self._wake.set()
        worker.join(timeout=_CLOSE_TIMEOUT_S)
        rec = self._recording.rec
        if worker.is_alive():
            _log.error(
                "Rerun logger: the worker did not finish in %.0f s; the recording may be incomplete", _CLOSE_TIMEOUT_S
            )
        else:
            self._worker = None
            self._count_leftovers()
        if not self._faults.sink_broken:
            try:
                rec.flush(timeout_sec=_FLUSH_TIMEOUT_S)
            except RuntimeError as exc:
                self._faults.report_failure(exc, self.path)
        self._disconnect()
        if self._dropped_events:
            # After a reported sink failure or overflow this is part of it (the same full queue).
            _log.log(
                logging.INFO if self._faults.failed or self._faults.overflow_reported else logging.WARNING,
                "Rerun logger: %d events dropped (queue full)",
                self._dropped_events,
            )
        segments = self._recording.segments
        if len(segments) > 1:
            _log.info(
                "Rerun log: %d files of this run kept: %s",
                len(segments),
                ", ".join(p.name for p in segments),
            )

    def _disconnect(self) -> None:
        """Disconnects the recording (``Recording.disconnect``); one that does not close in time is abandoned,
        and rerun's atexit handler unregistered (it would wait for the dead writer) so that the process can exit."""
        timeout_s = _BROKEN_CLOSE_TIMEOUT_S if self._faults.sink_broken else _CLOSE_TIMEOUT_S
        if not self._recording.disconnect(timeout_s):
            _log.log(
                logging.INFO if self._faults.failed else logging.WARNING,  # a failure already reported: a detail of it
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

    # ------------------------------------------------------------------ worker

    def _run(self) -> None:
        """Worker loop: wake every poll interval (or at close, or a half-full queue), take what is queued, send batches.

        Polling rather than a blocking get() keeps log() cheap: a put with no waiting consumer
        does not have to wake a thread; each wake-up costs, so they are few (batch_s / 4 apart).
        A batch that is due waits for the main loop's next block (log() wakes the worker then, or
        poll_s passes): the main loop has just sent its MAVLink and its next read is not due for a
        while, so the batch's Python work (a few ms) does not hold the GIL while a block is processed
        (the interpreter hands it over in 5 ms slices, which added up to 5 ms to the latency of the
        ~1 % of blocks that overlapped a batch). A backlog (a source faster than real time) is sent
        as it is taken, as it comes.
        """
        batch_ns = int(self.settings.batch_s * 1e9)
        poll_s = self.settings.batch_s / _POLLS_PER_BATCH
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
        if self._faults.failed:
            self._dropped_worker += samples
            return
        if samples and not self._faults.failed and self._recording.rotation_due():  # before a batch: no empty segment
            try:
                self._recording.rotate()
            except OutputError as exc:
                self._faults.report_failure(exc, self.path)  # the current segment is kept and closed at close()
            else:
                self._writer.new_segment()
            if self._faults.failed:
                self._dropped_worker += samples
                return
        try:
            self._send_batch(pending, events)
        except Exception as exc:  # the worker boundary: a sink error ends Rerun logging, never the run
            self._faults.report_failure(exc, self.path)
            self._dropped_worker += samples
            return
        self._logged += samples
        if self._faults.overflowed and not self._faults.overflow_reported:
            self._faults.report_overflow(self.path)
        if self.path is not None:
            self._faults.check_free_space(self.path)

    def _send_batch(self, pending: list[tuple[BlockResult, int]], events: list[Event]) -> None:
        """Sends one batch as columns, then flushes: a flush error is how a dead sink shows up."""
        rec = self._recording.rec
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
        self._faults.flush(rec, self.path, _FLUSH_TIMEOUT_S)

    def _count_leftovers(self) -> None:
        """After the worker has stopped: blocks queued after its last look count as dropped."""
        while True:
            item = self._queue.take()
            if item is None:
                return
            if isinstance(item, tuple):
                self._dropped_worker += len(item[0].block)


__all__ = ["EVENT_LEVELS", "RerunLogger", "default_blueprint"]
