"""The queue from the main loop to the Rerun worker: a put that never blocks, a take that never waits."""

from __future__ import annotations

import threading
from collections import deque


class BoundedQueue:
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


__all__ = ["BoundedQueue"]
