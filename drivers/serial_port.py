"""The serial bridge's port: open it, wait for bytes, take what is waiting; pyserial's errors as DriverError."""

from __future__ import annotations

import fcntl
import logging
import os
import select
import termios
from collections.abc import Callable
from typing import Any

from tiltlink.drivers.base import DriverError

from tiltlink.errors import ConfigError

__all__ = ["BridgePort"]

log = logging.getLogger(__name__)

_MOST_BYTES = 1 << 16  # one read's most: a tick of the fastest bridge is a few KiB


class BridgePort:
    """One open port (pyserial, ``timeout=0``), or a stand-in from ``serial_factory(port, baud)``.

    Counts its wake-ups for the tests (not time): ``waits``, blocking waits (a select with a
    timeout, or the caller's sleep), and ``reads``, reads from the port.
    """

    def __init__(self, port: str, baud: int, serial_factory: Callable[..., Any] | None = None) -> None:
        self.port = port
        self.baud = baud
        self._serial_factory = serial_factory
        self._serial: Any = None
        self._fd = -1  # the open port's file descriptor (non-blocking, as pyserial opens it)
        self.waits = 0
        self.reads = 0

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    def open(self) -> None:
        """Opens the port and throws away what it buffered before we listened (stale bytes)."""
        if not self.port:
            raise ConfigError("[sensor.serial] port is empty: name the bridge's port (`tiltlink sensors` lists them)")
        if self._serial_factory is None and not os.path.exists(self.port):
            raise DriverError(missing_port_text(self.port))
        try:
            if self._serial_factory is not None:
                self._serial = self._serial_factory(self.port, self.baud)
            else:
                import serial  # pyserial

                self._serial = serial.Serial(self.port, self.baud, timeout=0)
            self._serial.reset_input_buffer()
            self._fd = self._serial.fileno()
        except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
            raise DriverError(f"serial port {self.port}: cannot open: {reason(exc)}") from exc

    def close(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except OSError:
                log.debug("serial %s: close failed (already gone)", self.port)
            self._serial = None
            self._fd = -1

    def wait_readable(self, timeout_s: float) -> bool:
        """Whether bytes arrived within ``timeout_s`` (a closed or unplugged port raises DriverError)."""
        self.waits += 1
        try:
            ready, _, _ = select.select([self._serial.fileno()], [], [], timeout_s)
        except (OSError, ValueError, TypeError) as exc:  # a closed port
            raise DriverError(f"serial port {self.port}: device gone: {reason(exc)}") from exc
        return bool(ready)

    def read_waiting(self) -> bytes:
        """Everything the port holds now (up to 64 KiB), without waiting (a hung-up port raises DriverError).

        One ``read(2)`` of the non-blocking descriptor (pyserial's ``read`` adds an ioctl for the count
        waiting and a ``select`` before it). A read that finds nothing asks ``select`` whether the port is
        readable and, if so, reads again, as pyserial does: bytes that came meanwhile are returned, and a
        port readable with nothing to read, or failing (EIO), is gone."""
        self.reads += 1
        data = self._read()
        if data:
            return data
        try:
            readable = select.select([self._fd], [], [], 0)[0]
        except (OSError, ValueError) as exc:
            raise DriverError(f"serial port {self.port}: device gone: {reason(exc)}") from exc
        if not readable:
            return b""
        data = self._read()
        if not data:  # a hung-up tty reads as end of file; asked for its count waiting, it says why (EIO)
            try:
                fcntl.ioctl(self._fd, termios.FIONREAD, b"\0\0\0\0")
            except OSError as exc:
                raise DriverError(f"serial port {self.port}: device gone: {reason(exc)}") from exc
            raise DriverError(f"serial port {self.port}: device gone: ready to read but no data")
        return data

    def _read(self) -> bytes:
        try:
            return os.read(self._fd, _MOST_BYTES)
        except (BlockingIOError, InterruptedError):  # nothing waiting (EAGAIN), a signal
            return b""
        except OSError as exc:  # EIO (a pty's other end closed, a USB bridge unplugged), EBADF (closed)
            raise DriverError(f"serial port {self.port}: device gone: {reason(exc)}") from exc

    def wait_and_read(self, timeout_s: float) -> bytes:
        """Waits up to ``timeout_s`` for bytes and reads what is there (b"" on timeout)."""
        return self.read_waiting() if self.wait_readable(timeout_s) else b""


def missing_port_text(port: str) -> str:
    """A port that does not exist, by its full path; a bare name (``ttyUSB0``) is most likely meant under /dev."""
    full = os.path.abspath(port)
    hint = "`tiltlink sensors` lists the ports found"
    under_dev = os.path.join("/dev", port)
    if not os.path.isabs(port) and os.path.exists(under_dev):
        return f"serial port {full} does not exist (did you mean {under_dev}? {hint})"
    return f"serial port {full} does not exist ({hint})"


def reason(exc: BaseException) -> str:
    return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
