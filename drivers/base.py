"""The one interface every sensor driver implements: open, read a block, close."""

from __future__ import annotations

import abc
from types import TracebackType

from tiltlink.errors import DriverError
from tiltlink.samples import SampleBlock

__all__ = ["Driver", "DriverError"]


class Driver(abc.ABC):
    """A source of SampleBlocks in the driver's unit (docs/design.md §2), sensor frame.

    ``sample_rate_hz`` is known after ``open()``. ``read(duration_s)`` returns about that much
    data: a paced driver waits until it is there, an unpaced one returns at once. ``exhausted``
    turns true when a finite source (a file) has nothing more; read then returns empty blocks.
    Library errors become ``DriverError`` at this edge.
    """

    name: str = "driver"
    sample_rate_hz: float = 0.0
    unit: str = ""

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def read(self, duration_s: float) -> SampleBlock: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    @property
    def exhausted(self) -> bool:
        return False

    def describe(self) -> str:
        """One line for people: what this driver reads and at which rate."""
        return f"{self.name} {self.sample_rate_hz:g} Hz"

    def __enter__(self) -> Driver:
        self.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
