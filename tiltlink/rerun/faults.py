"""A Rerun sink's faults: a dead, slow or nearly full sink found, and each reported once (a log line, a notice).

The logger's worker asks after each batch (``flush``, ``check_free_space``); the flags it reads
(``failed``, ``sink_broken``) say what is left to do. Lines go to the logger's own ``logging.Logger``.
"""

from __future__ import annotations

import logging
import resource
import shutil
import time
from collections import deque
from pathlib import Path

import rerun as rr

from tiltlink.config import RerunSettings
from tiltlink.rerun.recording import one_line

FLUSH_SLICE_S = 0.5  # a flush waits in slices this long, checking for a file that cannot grow (see flush)
FULL_BYTES = 2**20  # less free than this on the file's disk while a flush waits: the disk is full
MIN_FREE_BYTES = 64 * 2**20  # the file sink stops, with a complete file, below this much free disk


def free_bytes(folder: Path) -> int:
    return shutil.disk_usage(folder).free


class SinkFaults:
    """What has gone wrong with the sink, and the notices for the MAVLink side (one STATUSTEXT each)."""

    def __init__(self, settings: RerunSettings, log: logging.Logger) -> None:
        self.settings = settings
        self.log = log
        self.failed = False  # nothing more is sent (the sink failed, or the disk is nearly full)
        self.sink_broken = False  # rerun's sink itself failed: its disconnect may never return
        self.notices: deque[tuple[str, str]] = deque(maxlen=8)  # from any thread; see take_notices()
        self.overflowed = False  # main thread: the queue was full at least once
        self.overflow_reported = False  # worker: said so (or the sink failed, which says more)

    def take_notices(self) -> list[tuple[str, str]]:
        """(severity, text of at most 50 characters) for each problem since the last call, once each."""
        taken = []
        while self.notices:
            taken.append(self.notices.popleft())
        return taken

    def report_overflow(self, path: Path | None) -> None:
        """Once per run, after a batch that did reach the sink: a slow sink, not a dead one.

        A sink that dies makes the queue overflow too, while the worker waits on it; then only the
        failure is reported (``report_failure``), so that one fault gives one message.
        """
        self.overflow_reported = True
        self.log.warning(
            "Rerun log %s cannot keep up (slow disk?): its queue of %d blocks was full; samples are "
            "dropped from the log (counted) until it catches up, MAVLink is not affected",
            path or "sink",
            self.settings.queue_blocks,
        )
        self.notices.append(("warning", "Rerun log behind: samples dropped"))

    @staticmethod
    def file_cannot_grow(path: Path | None) -> str | None:
        """Why the current file cannot take another byte, or None (it may be a slow disk)."""
        if path is None:
            return None
        try:
            size = path.stat().st_size
            free = free_bytes(path.parent)
        except OSError:
            return None
        limit, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
        if limit != resource.RLIM_INFINITY and size >= limit:
            return f"the file is at the process's file size limit ({limit} bytes)"
        if free < FULL_BYTES:
            return f"the disk is full ({free} bytes free)"
        return None

    def check_free_space(self, path: Path) -> None:
        """Stops logging, with a complete file, before the disk is full (a full disk wedges rerun 0.41)."""
        try:
            free = free_bytes(path.parent)
        except OSError:
            return  # the flush just succeeded; a failing statvfs is no reason to stop
        if free < MIN_FREE_BYTES:
            self.failed = True
            self.log.error(
                "Rerun log %s: only %.0f MiB free on its disk; Rerun logging stopped (the file stays complete), "
                "samples from here on are counted as dropped",
                path,
                free / 2**20,
            )
            self.notices.append(("error", "Rerun log stopped: disk nearly full"))

    def report_failure(self, exc: BaseException, path: Path | None) -> None:
        """The sink failed: logging stops, reported once (an ERROR and a notice); later failures are details."""
        self.sink_broken = True
        if self.failed:
            return
        self.failed = True
        self.overflow_reported = True  # an overflow while waiting on a dying sink is part of this
        where = path if path is not None else f"{self.settings.bind}:{self.settings.port}"
        self.log.error(
            "Rerun sink %s failed (%s: %s); Rerun logging stopped, samples from here on are counted as dropped",
            where,
            type(exc).__name__,
            one_line(exc),
        )
        self.notices.append(("error", "Rerun log stopped: write failed"))

    def flush(self, rec: rr.RecordingStream, path: Path | None, timeout_s: float) -> None:
        """rec.flush() in slices of FLUSH_SLICE_S, up to ``timeout_s`` in all.

        Between slices, a file that cannot grow (at the process's RLIMIT_FSIZE, or on a disk with
        almost nothing free) is a failure at once: when rerun 0.41's writer dies during a flush, that
        flush only ever times out, and a slow disk would look the same for the whole timeout.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            started = time.monotonic()
            slice_s = max(0.01, min(FLUSH_SLICE_S, deadline - started))
            try:
                rec.flush(timeout_sec=slice_s)
                return
            except RuntimeError as exc:
                if "timed out" not in str(exc).lower() or time.monotonic() >= deadline:
                    raise
                full = self.file_cannot_grow(path)
                if full is not None:
                    raise RuntimeError(f"{one_line(exc)}: {full}") from exc
                time.sleep(max(0.0, started + slice_s - time.monotonic()))  # never a busy loop


__all__ = ["SinkFaults", "free_bytes"]
