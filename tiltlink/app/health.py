"""State changes worth telling a person about, derived from the ticks: no I/O.

``Health.update(ticks, now_ns)`` returns the events that happened (rejection rate rising above
or falling back below the threshold, valid output lost or regained); ``critical(now_ns)`` says
whether HEARTBEAT should report MAV_STATE_CRITICAL (no valid sample published for a while).

Ticks rejected as ``starting`` (a fresh pipeline: no filtered sample yet, or the motion gate's
window not yet full once; docs/design.md §3) are its warm-up, not a rejection of the data: they
are left out of the rejected share (they still count towards ``critical``).
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

from tiltlink.config import MavlinkSettings
from tiltlink.samples import REASON_STARTING, TickBatch


@dataclass(frozen=True)
class Event:
    severity: str  # "info" | "notice" | "warning" | "error" | "critical"
    text: str  # short: it becomes a STATUSTEXT (<= 50 characters)


class Health:
    def __init__(self, settings: MavlinkSettings, start_ns: int) -> None:
        self.settings = settings
        self._window_ns = round(settings.reject_window_s * 1e9)
        self._critical_ns = round(settings.critical_after_s * 1e9)
        self._start_ns = start_ns
        self._last_valid_ns = start_ns  # host clock; the grace period starts at start-up
        self._window: deque[tuple[int, int, int]] = deque()  # (host ns, ticks, rejected)
        self._window_reasons: deque[tuple[str, ...]] = deque()  # each block's rejection reasons ("starting" left out)
        self._window_ticks = 0  # running totals over _window (ints: exact, the same as summing it)
        self._window_rejected = 0
        self._rejecting = False
        self._critical = False

    def critical(self, now_ns: int) -> bool:
        return now_ns - self._last_valid_ns > self._critical_ns

    def rejected_percent(self) -> float:
        ticks = self._window_ticks
        return 100.0 * self._window_rejected / ticks if ticks else 0.0

    def dominant_reason(self) -> str:
        """The most frequent rejection reason over the window ("" when nothing was rejected)."""
        reasons = Counter(reason for block in self._window_reasons for reason in block)
        return reasons.most_common(1)[0][0] if reasons else ""

    def update(self, ticks: TickBatch, now_ns: int) -> list[Event]:
        events: list[Event] = []
        valid = ticks.valid.tolist()  # a block holds a tick or two: plain lists, not numpy on arrays of one
        if valid:
            k, n_valid = len(valid), valid.count(True)
            if n_valid:
                self._last_valid_ns = now_ns
            if n_valid < k:
                rejected = [r for r, v in zip(ticks.reason.tolist(), valid) if not v]
                n_starting = rejected.count(REASON_STARTING)
            else:
                rejected, n_starting = [], 0
            k_judged, n_rejected = k - n_starting, k - n_valid - n_starting
            self._window.append((now_ns, k_judged, n_rejected))
            self._window_ticks += k_judged
            self._window_rejected += n_rejected
            self._window_reasons.append(tuple(r for r in rejected if r != REASON_STARTING) if n_rejected else ())
        window = self._window
        while window and now_ns - window[0][0] > self._window_ns:
            _, old_k, old_rejected = window.popleft()
            self._window_ticks -= old_k
            self._window_rejected -= old_rejected
            self._window_reasons.popleft()

        if self._rejecting or self._window_rejected:  # nothing rejected, nothing was: no share to judge
            share = self.rejected_percent()
            threshold = self.settings.reject_warn_percent
            # Judge the share only once the window holds enough of it (not the filter's first ticks).
            filled = bool(window) and now_ns - self._start_ns >= self._window_ns // 2
            if not self._rejecting and filled and share > threshold:
                self._rejecting = True
                top = self.dominant_reason() or "?"
                events.append(Event("warning", f"rejecting {share:.0f}% ({top})"))
            elif self._rejecting and share < threshold / 2:  # hysteresis: no flapping at the threshold
                self._rejecting = False
                events.append(Event("info", f"rejections back to {share:.0f}%"))

        critical = self.critical(now_ns)
        if critical != self._critical:
            if critical:
                events.append(Event("critical", f"no valid tilt for {self.settings.critical_after_s:g} s"))
            else:
                events.append(Event("notice", "valid tilt again"))
            self._critical = critical
        return events


__all__ = [
    "Event",
    "Health",
]
