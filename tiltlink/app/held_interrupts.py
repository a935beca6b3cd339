"""Ctrl-C (SIGINT) held off while a block of output is written, so that no row batch or footer is cut in half."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


class HeldInterrupts:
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

    def __enter__(self) -> HeldInterrupts:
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


__all__ = ["HeldInterrupts"]
