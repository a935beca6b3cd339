"""The status of `tiltlink run`: one live line on a terminal, a summary line a minute in a log."""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import TextIO

from tiltlink.app.health import Health
from tiltlink.core.pipeline import Pipeline

log = logging.getLogger("tiltlink.app.run")  # the name `tiltlink run` logs under, whichever of its modules logs

_STATUS_PERIOD_NS = 500_000_000  # terminal status line refresh
_LOG_SUMMARY_PERIOD_NS = 60_000_000_000  # periodic summary when not on a terminal


class StatusLine:
    """One live line on a terminal; a periodic log line otherwise.

    The angles shown are those of a valid tick since the last refresh; while none was valid (at
    start, or every tick rejected) they are ``---`` with the reason, e.g. ``---  (norm_high)``.
    """

    def __init__(self, stream: TextIO | None, rrd_path: Path | None) -> None:
        self._stream = stream if stream is not None and stream.isatty() else None
        self._rrd = str(rrd_path) if rrd_path else "off"
        self._next_ns = 0
        self._period_ns = _STATUS_PERIOD_NS if self._stream else _LOG_SUMMARY_PERIOD_NS
        self._last_samples = 0
        self._last_ns: int | None = None
        self._last_valid = 0
        self._last_rejected: Counter[str] = Counter()
        self._shown = False

    def update(self, now_ns: int, pipeline: Pipeline, health: Health) -> None:
        if now_ns < self._next_ns:
            return
        self._next_ns = now_ns + self._period_ns
        c = pipeline.counters
        if c.samples < self._last_samples:  # a new pipeline (the sensor reconnected): count afresh
            self._last_samples, self._last_valid, self._last_rejected = 0, 0, Counter()
        have_rate = self._last_ns is not None and now_ns > self._last_ns
        rate = (c.samples - self._last_samples) * 1e9 / (now_ns - self._last_ns) if have_rate else 0.0
        self._last_samples, self._last_ns = c.samples, now_ns
        top = health.dominant_reason()
        text = (
            f"{rate:7.1f} Hz  {self._angles(pipeline)}  "
            f"rejected {health.rejected_percent():5.1f}%{f' ({top})' if top else ''}  log {self._rrd}"
        )
        if self._stream is not None:
            self._stream.write("\r\x1b[K" + text)
            self._stream.flush()
            self._shown = True
        elif have_rate:  # a service logs a summary line once a minute, from the second one on
            log.info("%s", text)

    def _angles(self, pipeline: Pipeline) -> str:
        """The last valid angles if a tick since the last refresh was valid, else ``---`` and why not."""
        c = pipeline.counters
        new_valid = c.valid - self._last_valid
        new_rejected = c.rejected - self._last_rejected
        self._last_valid, self._last_rejected = c.valid, Counter(c.rejected)
        last = pipeline.last_valid_tick
        if new_valid > 0 and last is not None:
            pitch, roll = last
            return f"pitch {pitch:+7.2f}°  roll {roll:+7.2f}°"
        if new_rejected:
            reason = new_rejected.most_common(1)[0][0]
        else:
            reason = "starting" if not c.ticks else "no new tick"
        return f"---  ({reason})".ljust(29)  # the width of the angles, so the rest of the line stays put

    def finish(self) -> None:
        if self._stream is not None and self._shown:
            self._stream.write("\n")
            self._stream.flush()


__all__ = [
    "StatusLine",
]
