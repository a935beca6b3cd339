"""The Rerun recording stream and where it goes: a file in segments with their size cap, or a live server.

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

Works around rerun 0.41 where it must (one stream and one blueprint stream for the whole run: see
``_start_file`` and ``_save``). The logger's worker (``tiltlink.rerun.logger``) owns the policy: when
to rotate, what a failure means.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
import uuid
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from tiltlink.config import RerunSettings
from tiltlink.errors import OutputError
from tiltlink.rerun.files import MB, first_path, prune, segment_path
from tiltlink.rerun.schema import default_blueprint, log_static

_log = logging.getLogger(__name__)

_BATCHER_TICK_S = 10.0  # the stream's chunk batcher flushes on its own this often (static data; see _new_stream)


def one_line(text: object) -> str:
    """An exception's text on one line, for a log line or an error message."""
    return " ".join(str(text).split())


class Recording:
    """The stream (``rec``) and its sink: ``start()``, then ``rotate()`` as due, ``log_sensor_info()``.

    Rotation: every segment is a complete recording of its own (static data, blueprint, footer), all
    with one recording id so that a viewer opening several merges them into one timeline.
    """

    def __init__(self, settings: RerunSettings, recording_name: str) -> None:
        self.settings = settings
        self.recording_name = recording_name
        self.rec: rr.RecordingStream | None = None  # kept: a collected stream closes its sinks
        self.path: Path | None = None  # the current file (file sink)
        self.segments: list[Path] = []  # the files of this run still there, oldest first
        self.lock = threading.Lock()  # the worker moves rec to a new file; the caller logs sensor/info
        self._recording_id = str(uuid.uuid4())
        self._blueprint_stream: rr.RecordingStream | None = None  # one for the run (see _save)
        self._sensor_info: rr.AnyValues | None = None
        self._segment_started = 0.0  # host monotonic time the current segment was opened
        self._started_count = 0  # files this run has begun (numbers the [rerun] path segments)
        self._largest_segment = 0  # bytes of the largest finished segment (room kept for the current one)

    def start(self) -> None:
        """Starts the file sink (the first segment, then the size cap) or the live server. Raises OutputError."""
        if self.settings.sink == "file":
            path = first_path(self.settings)
            rec = self._start_file(path)
            self.path = path
            self.segments.append(path)
            self._started_count = 1
            self._segment_started = time.monotonic()
            self.prune()
        else:
            rec = self._start_live()
        self.rec = rec

    def log_sensor_info(self, info: rr.AnyValues) -> None:
        """Static ``sensor/info``, logged now and again at the start of every later segment.

        Raises RuntimeError or ValueError when rerun refuses it (the sink failed).
        """
        assert self.rec is not None
        with self.lock:  # the worker may be starting a new segment (which logs it too)
            self._sensor_info = info
            self.rec.log("sensor/info", info, static=True)

    def disconnect(self, timeout_s: float) -> bool:
        """rec.disconnect() (writes the footer) on a helper thread, waited ``timeout_s``; False if it did not return.

        rerun 0.41: when its file writer dies (disk full, I/O error) while a flush is pending, the
        sink is wedged: disconnect(), set_sinks() and rerun's own atexit shutdown wait forever. The
        helper thread keeps the recording referenced (its __del__ would wait too).
        """
        assert self.rec is not None
        closer = threading.Thread(target=self.rec.disconnect, name="tiltlink-rerun-close", daemon=True)
        closer.start()
        closer.join(timeout=timeout_s)
        return not closer.is_alive()

    def delete_files(self) -> None:
        """Deletes the files this recording wrote (a run that stopped at start leaves none behind)."""
        for path in self.segments:
            with contextlib.suppress(OSError):
                path.unlink()
        self.segments = []

    def rotation_due(self) -> bool:
        """The current file has reached [rerun] rotate_mb or rotate_min."""
        if self.path is None:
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

    def rotate(self) -> None:
        """Worker: closes the current segment (footer) and goes on in a new file; then applies the size cap.

        Raises OutputError when the new file cannot be started (the current one is kept, and closed at the end).
        """
        rec = self.rec
        assert rec is not None
        path = segment_path(self.settings, self._started_count)
        with self.lock:
            self._start_file(path, rec)
        with contextlib.suppress(OSError):  # closed, footer and all: what the next segment will weigh too
            self._largest_segment = max(self._largest_segment, self.path.stat().st_size)
        _log.info("Rerun log: %s closed, continuing in %s", self.path, path.name)
        self.path = path
        self.segments.append(path)
        self._started_count += 1
        self._segment_started = time.monotonic()
        self.prune()

    def prune(self) -> None:
        """Deletes the oldest recordings while the folder's total exceeds [rerun] max_total_mb (``files.prune``)."""
        if self.path is None:
            return
        deleted = prune(self.settings, self.path, self.segments, self._largest_segment)
        if deleted:
            self.segments = [p for p in self.segments if p.name not in deleted]

    def _new_stream(self) -> rr.RecordingStream:
        """The run's stream. Its chunk batcher only ever holds static data (columns bypass it), and the worker
        flushes after every batch: the batcher's timer need not wake every 0.2 s (rerun's default)."""
        batcher = rr.ChunkBatcherConfig(flush_tick=_BATCHER_TICK_S)
        return rr.RecordingStream(self.recording_name, recording_id=self._recording_id, batcher_config=batcher)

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
                    f"{one_line(exc)}"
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
            raise OutputError(f"{address}: cannot serve Rerun: {one_line(exc)}") from exc
        _log.info("Rerun live at %s", server.uri)


__all__ = ["Recording", "one_line"]
