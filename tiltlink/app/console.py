"""stderr that never stalls the loop: a paused terminal or an unread pipe costs log lines, not ticks.

`tiltlink run` logs and draws its status line on stderr. A write to a terminal paused with Ctrl-S,
or to a pipe nobody reads (a parent that collects the output only at the end), blocks until
someone reads. Written from the loop, that would stop the ATTITUDE stream. So the loop hands its
text to a :class:`ConsoleWriter`, which queues it (up to ``limit_bytes``) for a thread that does
the blocking writes. When the queue is full, whole writes are dropped and counted, and a line
saying how many goes out once the reader catches up.
"""

from __future__ import annotations

import collections
import errno
import os
import select
import threading

DEFAULT_LIMIT_BYTES = 256 * 1024


class ConsoleWriter:
    """A text stream for stderr (or any fd) whose ``write`` never blocks; a thread does the writing."""

    def __init__(self, fd: int = 2, *, limit_bytes: int = DEFAULT_LIMIT_BYTES) -> None:
        self._fd = os.dup(fd)  # our own descriptor: no lock shared with sys.stderr, so exit never waits on it
        self._tty = os.isatty(self._fd)
        self._limit = limit_bytes
        self._pending: collections.deque[bytes] = collections.deque()
        self._pending_bytes = 0
        self._cond = threading.Condition()
        self._closing = False
        self._broken = False  # the reader is gone (EPIPE, EBADF): text is discarded from then on
        self._unreported = 0  # writes dropped since the last note about it
        self.dropped_writes = 0
        self._thread = threading.Thread(target=self._drain, name="tiltlink-console", daemon=True)
        self._thread.start()

    # --- the file-like side, for logging.StreamHandler and the status line

    def write(self, text: str) -> int:
        data = text.encode("utf-8", "replace")
        with self._cond:
            if self._broken or self._closing:
                return len(text)
            if self._pending_bytes + len(data) > self._limit:
                self.dropped_writes += 1
                self._unreported += 1
                return len(text)
            self._pending.append(data)
            self._pending_bytes += len(data)
            self._cond.notify()
        return len(text)

    def flush(self) -> None:
        """Nothing to do here: the thread writes as soon as it can (a flush must not wait for a reader)."""

    def isatty(self) -> bool:
        return self._tty

    @property
    def pending_bytes(self) -> int:
        with self._cond:
            return self._pending_bytes

    # --- shutting down

    def close(self, timeout_s: float = 2.0) -> bool:
        """Write what is queued, waiting at most ``timeout_s`` for a reader; True if all of it went out."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout_s)
        done = not self._thread.is_alive()
        if done:
            os.close(self._fd)
        # else the thread is still blocked in a write on our descriptor: leave both to the process exit
        return done

    # --- the writing thread

    def _drain(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closing:
                    self._cond.wait()
                if not self._pending and not self._unreported:  # closing, and nothing left to say
                    return
                chunks = list(self._pending)
                taken = self._pending_bytes
                self._pending.clear()
                if self._unreported:
                    note = f"tiltlink: {self._unreported} log writes dropped: stderr was not being read\n"
                    chunks.append(note.encode())
                    self._unreported = 0
            data = b"".join(chunks)
            ok = self._write_all(data)
            with self._cond:
                self._pending_bytes -= taken
                if not ok:
                    self._broken = True
                    self._pending.clear()
                    self._pending_bytes = 0
                    return

    def _write_all(self, data: bytes) -> bool:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._fd, view)
            except BlockingIOError:  # someone made the descriptor non-blocking: wait until it can take more
                select.select([], [self._fd], [], 1.0)
                continue
            except OSError as exc:
                if exc.errno in (errno.EPIPE, errno.EBADF, errno.EIO):
                    return False
                raise
            view = view[n:]
        return True


__all__ = ["DEFAULT_LIMIT_BYTES", "ConsoleWriter"]
