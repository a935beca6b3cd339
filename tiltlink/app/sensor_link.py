"""The sensor connection of `tiltlink run`: opened with backoff in its own thread, reopened when lost; gaps counted."""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import time

from tiltlink.app.health import Event
from tiltlink.config import Config
from tiltlink.drivers import Driver, DriverError, create_driver
from tiltlink.mavlink.wire import STATUSTEXT_MAX_BYTES
from tiltlink.samples import GAP_CLOCK_JUMP, Gap

log = logging.getLogger("tiltlink.app.run")  # the name `tiltlink run` logs under, whichever of its modules logs


class SensorLink:
    """Opens the sensor in its own thread, with backoff, so a missing or lost sensor never stops the loop.

    The first driver (created by the caller, so config errors surface at once) is opened at start;
    after a failed open the thread waits ``[sensor] reconnect_min_s``, doubling up to
    ``reconnect_max_s``, and tries a fresh driver. The main thread ``take()``s an opened driver,
    reads it, and gives it back with ``lost()`` when a read fails (it is closed, a new one opened).
    ``error`` is the last open failure since the last success. A ConfigError or InputError while
    opening is not retried: ``take()`` raises it in the main thread (exit 2).
    """

    def __init__(self, config: Config, first: Driver) -> None:
        self._config = config
        self._first: Driver | None = first
        self._lock = threading.Lock()
        self._ready: Driver | None = None
        self._opened = threading.Event()
        self._wanted = threading.Event()
        self._quit = threading.Event()
        self._fatal: BaseException | None = None
        self._attempted = threading.Event()  # the first open has succeeded or failed
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="tiltlink-sensor", daemon=True)

    def __enter__(self) -> SensorLink:
        self._wanted.set()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._quit.set()
        self._wanted.set()
        self._thread.join(self._config.sensor.serial.timeout_s + 5.0)
        with self._lock:
            ready, self._ready = self._ready, None
        if ready is not None:
            ready.close()

    def take(self, timeout_s: float) -> Driver | None:
        self._opened.wait(timeout_s)
        with self._lock:
            if self._fatal is not None:
                raise self._fatal
            driver, self._ready = self._ready, None
            self._opened.clear()
        return driver

    def first_rate_hz(self, timeout_s: float, stop: threading.Event) -> float | None:
        """Waits (at most timeout_s, or until stop) for the first open: the opened sensor's rate, or None
        when it failed or takes longer. Raises the ConfigError or InputError of the open."""
        deadline_s = time.monotonic() + timeout_s
        while not self._attempted.wait(0.05) and not stop.is_set() and time.monotonic() < deadline_s:
            pass
        with self._lock:
            if self._fatal is not None:
                raise self._fatal
            return self._ready.sample_rate_hz if self._ready is not None else None

    def lost(self, driver: Driver) -> None:
        """The driver failed: it is closed and a fresh one opened."""
        self.release(driver)
        self.error = None
        self._wanted.set()

    @staticmethod
    def release(driver: Driver) -> None:
        """Closes a driver taken from ``take()`` (at the end of the run, or when it failed)."""
        try:
            driver.close()
        except DriverError as exc:
            log.debug("closing the sensor: %s", exc)

    def _run(self) -> None:
        settings = self._config.sensor
        delay_s = settings.reconnect_min_s
        while not self._quit.is_set():
            self._wanted.wait()
            if self._quit.is_set():
                return
            driver, self._first = self._first or create_driver(self._config), None
            try:
                driver.open()
            except DriverError as exc:
                with contextlib.suppress(DriverError):
                    driver.close()
                self.error = str(exc)
                self._attempted.set()
                log.debug("sensor open failed, next try in %.2f s: %s", delay_s, exc)
                self._quit.wait(delay_s)
                delay_s = min(2 * delay_s, settings.reconnect_max_s)
                continue
            except BaseException as exc:  # a config or input error: not retried, the main thread raises it
                with self._lock:
                    self._fatal = exc
                self._opened.set()
                self._attempted.set()
                return
            if self._quit.is_set():
                driver.close()
                return
            delay_s = settings.reconnect_min_s
            self._wanted.clear()
            with self._lock:
                self._ready = driver
            self._opened.set()
            self._attempted.set()


class GapLog:
    """Counts the driver's Gap events; a burst (gaps closer than ``burst_s``) gives one warning."""

    def __init__(self, burst_s: float) -> None:
        self._burst_ns = round(burst_s * 1e9)
        self._last_ns: int | None = None
        self.gaps = 0
        self.lost = 0

    def observe(self, gaps: tuple[Gap, ...]) -> Event | None:
        self.gaps += len(gaps)
        self.lost += sum(g.lost for g in gaps)
        new_burst = self._last_ns is None or gaps[0].t_mono_ns - self._last_ns > self._burst_ns
        self._last_ns = max(g.t_mono_ns for g in gaps)
        if not new_burst:
            return None
        lost = sum(g.lost for g in gaps)
        if not lost and all(g.kind == GAP_CLOCK_JUMP for g in gaps):
            return Event("warning", "sensor clock jumped: sample times resynced")
        return Event("warning", f"sensor gap: {lost} samples lost ({gaps[0].kind})")


def lost_text(reason: str) -> str:
    """ "sensor lost: <reason>" in one STATUSTEXT (<= 50 characters): paths shortened, hints dropped."""
    while re.search(r"\([^()]*\)", reason):  # hints in parentheses, nested too
        reason = re.sub(r"\s*\([^()]*\)", "", reason)
    reason = re.sub(r"(?<!\S)/\S*/(\S+)", r"\1", reason)  # /dev/serial/by-id/usb-X -> usb-X
    parts = reason.split(": ")
    room = STATUSTEXT_MAX_BYTES - len("sensor lost: ")
    for first in range(len(parts)):  # the most specific tail that fits
        tail = ": ".join(parts[first:])
        if len(tail) <= room:
            return "sensor lost: " + tail
    last = parts[-1]  # too long even alone: keep its start and its end ("... does not exist")
    head = room // 2
    return "sensor lost: " + last[:head] + "~" + last[len(last) - (room - head - 1) :]


__all__ = [
    "GapLog",
    "SensorLink",
    "lost_text",
]
