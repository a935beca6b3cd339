"""`tiltlink replay`'s cross-check: a recording's autopilot ATTITUDEs and the replayed ticks, as met live."""

from __future__ import annotations

import dataclasses

import numpy as np

from tiltlink.config import CrosscheckSettings
from tiltlink.samples import TickBatch


class ReplayCrossCheck:
    """The recorded ATTITUDEs and the replayed ticks through the live cross-check (tiltlink/core/crosscheck.py).

    Both are fed as they would have arrived: the ATTITUDEs that arrived up to a tick, then the
    ticks, in steps of at most ``STEP_NS`` (so that the checker's message buffer never overflows).
    The same arrival times, the same ticks and the same settings give the live run's difference.
    """

    STEP_NS = 1_000_000_000

    def __init__(
        self, settings: CrosscheckSettings, t_ns: np.ndarray, roll_rad: np.ndarray, pitch_rad: np.ndarray
    ) -> None:
        from tiltlink.core.crosscheck import CrossCheck  # only a .rrd with the autopilot's ATTITUDEs needs it

        self.check = CrossCheck(settings)
        self._t = np.asarray(t_ns, dtype=np.int64)
        self._roll, self._pitch = np.asarray(roll_rad, np.float64), np.asarray(pitch_rad, np.float64)
        self._fed = 0  # ATTITUDEs given to the checker so far
        self._waiting: list[TickBatch] = []  # ticks given to the checker, not yet judged, in order

    def ticks(self, ticks: TickBatch) -> list[tuple[TickBatch, np.ndarray]]:
        """A block's ticks in; out the ticks judged now (earlier blocks' too), each with its difference, deg."""
        ready: list[tuple[TickBatch, np.ndarray]] = []
        t = ticks.t_mono_ns
        start = 0
        while start < len(t):
            stop = int(np.searchsorted(t, int(t[start]) + self.STEP_NS, side="left"))
            self._feed_until(int(t[stop - 1]))
            part = _slice_ticks(ticks, start, stop)
            self._waiting.append(part)
            ready += self._take(self.check.process(part.t_mono_ns, part.m_tilt, part.valid).difference_deg)
            start = stop
        return ready

    def finish(self) -> list[tuple[TickBatch, np.ndarray]]:
        """The rest of the ATTITUDEs; ticks still waiting (no ATTITUDE after them) are not compared (NaN)."""
        self._feed_until(None)
        ready = self._take(
            self.check.process(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, bool)).difference_deg
        )
        ready += [(batch, np.full(len(batch), np.nan)) for batch in self._waiting if len(batch)]
        self._waiting = []
        return ready

    def _feed_until(self, t_ns: int | None) -> None:
        end = len(self._t) if t_ns is None else int(np.searchsorted(self._t, t_ns, side="right"))
        if end > self._fed:
            part = slice(self._fed, end)
            self.check.attitude(self._t[part], self._roll[part], self._pitch[part])
            self._fed = end

    def _take(self, difference: np.ndarray) -> list[tuple[TickBatch, np.ndarray]]:
        """Pairs the judged differences (in tick order) with the oldest waiting ticks."""
        ready: list[tuple[TickBatch, np.ndarray]] = []
        done = 0
        while done < len(difference):
            batch = self._waiting[0]
            n = min(len(batch), len(difference) - done)
            ready.append((_slice_ticks(batch, 0, n), difference[done : done + n]))
            self._waiting[0] = _slice_ticks(batch, n, len(batch))
            if not len(self._waiting[0]):
                self._waiting.pop(0)
            done += n
        return ready


def _slice_ticks(ticks: TickBatch, start: int, stop: int) -> TickBatch:
    return TickBatch(**{f.name: getattr(ticks, f.name)[start:stop] for f in dataclasses.fields(TickBatch)})


__all__ = ["ReplayCrossCheck"]
