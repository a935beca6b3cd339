"""Live capture for ``calibrate --live``: read a driver until it has been still, the progress bar, the recording."""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from tiltlink.errors import InputError
from tiltlink.samples import SampleBlock


class LiveReader:
    """Reads a live driver in windows of ``window_s``, counting the time waited for samples.

    ``read`` raises InputError once ``timeout_s`` has passed and the driver still gives nothing.
    """

    def __init__(self, driver: Any, window_s: float, timeout_s: float) -> None:
        self.driver = driver
        self.window_s = window_s
        self.timeout_s = timeout_s
        self.waited_s = 0.0

    def read(self) -> SampleBlock | None:
        """The next block, or None (its window counted as waited) when the driver has nothing yet."""
        block = self.driver.read(self.window_s)
        if len(block) == 0:  # a driver with nothing yet: count the wait, never spin forever
            self.waited_s += self.window_s
            if self.waited_s > self.timeout_s:
                raise InputError(f"calibrate --live: no samples from {self.driver.describe()} in {self.timeout_s:g} s")
            return None
        self.waited_s += len(block) / self.driver.sample_rate_hz
        return block

    def settle(self, settle_s: float, is_still: Callable[[SampleBlock], bool]) -> bool:
        """Reads until ``is_still`` has held for ``settle_s`` of samples; False when ``timeout_s`` passes first."""
        still_for = 0.0
        while still_for < settle_s:
            block = self.read()
            if block is None:
                continue
            dt = len(block) / self.driver.sample_rate_hz
            still_for = still_for + dt if is_still(block) else 0.0
            if self.waited_s > self.timeout_s:
                return False
        return True


def progress_bar(fraction: float) -> str:
    """``\\r  averaging [####......]  40%``: the line the live modes redraw while they average."""
    n = int(round(30 * min(1.0, fraction)))
    return f"\r  averaging [{'#' * n}{'.' * (30 - n)}] {100 * min(1.0, fraction):3.0f}%"


def write_recording(path: Path, header: list[str], rows: Iterable[list[Any]]) -> None:
    """The accepted samples as a CSV that the file mode reads. Raises InputError naming the file."""
    try:
        with open(path, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(rows)
    except OSError as exc:
        raise InputError(f"{path}: cannot write the recording: {exc.strerror}") from exc


__all__ = [
    "LiveReader",
    "progress_bar",
    "write_recording",
]
