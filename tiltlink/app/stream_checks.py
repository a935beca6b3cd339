"""Checks on the stream a driver delivers that the driver itself cannot make: a stuck sensor and a
sample rate far from the one the pipeline was built for. No I/O; the run loop acts on the results.

* **Stuck** (``[sensor] stuck_s``): every axis bitwise equal to the previous sample for longer than
  ``stuck_s`` of sample time. A working MEMS part never does that: its noise is about one LSB or
  more per axis (the sim: 300 ug/sqrt(Hz) over its 50 Hz RC, 2.7 mg rms against a 2.4 mg LSB;
  ADXL345 full resolution ~1 LSB at 3.9 mg; MPU-6050 ~100 LSB at +/-2 g), so two successive
  samples agree on all three axes with a probability of a few percent at most, and a run of 0.5 s
  (hundreds of samples) has a probability far below 1e-50. A frozen driver, a dead ADC channel mux
  or a bridge repeating its last reading does it for ever. Treated like a lost sensor.
* **Rate** (``[sensor] rate_tolerance``, ``rate_stop_factor``): samples counted per second of host
  time over ``rate_window_s`` windows (the first read and window, which may hold a backlog, not judged),
  against the rate the filter and the Kalman were designed for. The rate over two windows, two such
  rates in a row, decides: a stalled reader (one short window, then one long) is not an episode.
  Off by more than the tolerance: reported once per episode. Off by more than the stop factor (either
  way): attitude is not published until it is back, because the low-pass runs per sample, so its
  cutoff and delay move with the real rate: at twice the rate the 5 Hz filter becomes 10 Hz and lets
  4x more vibration through (order 2 at 80 Hz), at half the rate its delay doubles; the attitude of a
  vehicle at rest is still right (unit DC gain), which is why a moderate error is only a warning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltlink.app.health import Event
from tiltlink.config import SensorSettings
from tiltlink.samples import SampleBlock


def slice_block(block: SampleBlock, start: int, stop: int, *, with_gaps: bool) -> SampleBlock:
    """Samples ``start:stop`` of ``block`` (its gaps kept on one slice only)."""
    return SampleBlock(
        t_mono_ns=block.t_mono_ns[start:stop],
        accel_raw=block.accel_raw[start:stop],
        temp_c=block.temp_c[start:stop] if block.temp_c is not None else None,
        range_low=block.range_low,
        range_high=block.range_high,
        gaps=block.gaps if with_gaps else (),
        gyro_rad_s=block.gyro_rad_s[start:stop] if block.gyro_rad_s is not None else None,
    )


class StuckDetector:
    """Flags the samples of runs of bitwise-identical samples longer than ``stuck_s`` (0: never)."""

    def __init__(self, stuck_s: float) -> None:
        self._stuck_ns = round(stuck_s * 1e9)
        self._last: bytes | None = None  # the bit patterns of the last sample's three axes
        self._run_start_ns = 0  # time of the first sample of the current run of equal samples
        self.flagged = 0  # samples the last update flagged

    @property
    def enabled(self) -> bool:
        return self._stuck_ns > 0

    def update(self, t_mono_ns: np.ndarray, accel_raw: np.ndarray) -> np.ndarray:
        """(N,) bool: True where the sample repeats the one before it and the run has lasted > stuck_s."""
        n = t_mono_ns.shape[0]
        self.flagged = 0
        if self._stuck_ns <= 0 or n == 0:
            return np.zeros(n, dtype=bool)
        # Each sample's three axes as 24 bytes: bitwise equality (NaN == NaN, -0.0 != 0.0), compared in plain
        # Python: a read holds a tick's few samples, and numpy's calls cost more than they save there.
        raw = np.ascontiguousarray(accel_raw, dtype=np.float64).tobytes()
        rows = [raw[i : i + 24] for i in range(0, 24 * n, 24)]
        repeats = [rows[0] == self._last, *map(bytes.__eq__, rows[1:], rows)]
        self._last = rows[-1]
        if True not in repeats:  # every sample differs from the one before it (the usual block): no run goes on
            self._run_start_ns = int(t_mono_ns[-1])
            return np.zeros(n, dtype=bool)
        # The run each sample belongs to starts at the latest sample that differed from its predecessor.
        times = t_mono_ns.tolist()
        if max(times) - min(self._run_start_ns, *times) <= self._stuck_ns:
            # No run can have lasted stuck_s yet (the usual repeat of a slow or quantised signal): only
            # where the last one started is needed.
            if False in repeats:
                self._run_start_ns = times[n - 1 - repeats[::-1].index(False)]  # the last sample that differs
            return np.zeros(n, dtype=bool)
        same = np.array(repeats)
        index = np.arange(n)
        start_index = np.maximum.accumulate(np.where(same, -1, index))
        start_ns = np.where(start_index >= 0, t_mono_ns[np.maximum(start_index, 0)], self._run_start_ns)
        self._run_start_ns = int(start_ns[-1])
        stuck = same & (t_mono_ns - start_ns > self._stuck_ns)
        self.flagged = int(np.count_nonzero(stuck))
        return stuck


@dataclass(frozen=True)
class RateVerdict:
    """A finished window: the measured rate, and what changed (None: nothing to report)."""

    rate_hz: float
    event: str | None  # "off" (beyond the tolerance), "far" (beyond the stop factor), "back"
    hold: bool  # attitude is not to be published until a later window is back within the stop factor


class RateMonitor:
    """Samples per second of host time over windows, against ``nominal_hz`` (see the module docstring)."""

    def __init__(self, nominal_hz: float, tolerance: float, stop_factor: float, window_s: float = 2.0) -> None:
        self.nominal_hz = float(nominal_hz)
        self._tolerance = tolerance
        self._stop_factor = stop_factor
        self._window_ns = round(window_s * 1e9)
        self._start_ns: int | None = None  # the window opens at the end of the first read
        self._count = 0
        self._settling = True  # the first window may still hold reads delayed by start-up: not judged
        self._last_window: tuple[int, int] | None = None  # (samples, ns) of the last window
        self._previous = (False, False, False)  # the last two-window rate was (far, off, back)
        self.state = "ok"  # "ok" | "off" | "far"
        self.hold = False
        self.rate_hz: float | None = None

    def update(self, samples: int, now_ns: int) -> RateVerdict | None:
        """``samples`` delivered by the read that returned at ``now_ns``; a verdict when a window closes."""
        if self._tolerance <= 0:
            return None
        if self._start_ns is None:  # the first read may hold a backlog (a probe's data): not counted
            self._start_ns = now_ns
            return None
        self._count += samples
        elapsed_ns = now_ns - self._start_ns
        if elapsed_ns < self._window_ns:
            return None
        count, self._start_ns, self._count = self._count, now_ns, 0
        if self._settling:
            self._settling = False
            return None
        # The rate over the last two windows: a stalled reader's short window is made up by the next.
        previous, self._last_window = self._last_window, (count, elapsed_ns)
        if previous is None:
            return None
        rate = (count + previous[0]) * 1e9 / (elapsed_ns + previous[1])
        self.rate_hz = rate
        ratio = rate / self.nominal_hz
        now = (
            self._stop_factor > 0 and not (1 / self._stop_factor <= ratio <= self._stop_factor),  # far
            abs(ratio - 1) > self._tolerance,  # off
            abs(ratio - 1) <= self._tolerance / 2,  # back (hysteresis: no flapping at the tolerance)
        )
        # ... and two such rates in a row decide.
        far, off, back = (a and b for a, b in zip(now, self._previous))
        previous_far, self._previous = self._previous[0], now
        event = None
        if far and self.state != "far":
            self.state, event = "far", "far"
        elif off and self.state == "ok":
            self.state, event = "off", "off"
        elif back and self.state != "ok":
            self.state, event = "ok", "back"
        elif self.state == "far" and not now[0] and not previous_far:
            self.state = "off"  # within the stop factor again, not yet within the tolerance
        self.hold = self.state == "far"
        return RateVerdict(rate, event, self.hold)

    def text(self, verdict: RateVerdict) -> str:
        """The STATUSTEXT for a verdict's event (<= 50 characters)."""
        if verdict.event == "back":
            return f"sample rate back: {verdict.rate_hz:.0f} Hz"
        if verdict.event == "far":
            return f"sample rate {verdict.rate_hz:.0f} Hz, not {self.nominal_hz:.0f}: tilt held"
        return f"sample rate {verdict.rate_hz:.0f} Hz, expected {self.nominal_hz:.0f} Hz"


@dataclass(frozen=True)
class WatchStep:
    """What the run loop does with one block (see ``SensorWatch.observe``)."""

    block: SampleBlock  # the samples to process: stuck ones removed
    events: tuple[Event, ...]  # to announce (STATUSTEXT + log), in order
    resumed: bool  # the sensor was stuck and is back: start a fresh pipeline before processing ``block``
    stuck: bool  # stuck after this block (no tilt published, HEARTBEAT critical)
    hold: bool  # publish no attitude for this block (stuck, or the rate beyond the stop factor)
    held_samples: int  # stuck samples withheld from the pipeline


class SensorWatch:
    """The stuck and rate checks for one sensor connection (a new one after each reconnect).

    ``paced``: False for a source read as fast as it goes (sim or csv with realtime = false), whose
    rate per host second means nothing: no rate check. ``live``: False for a source tiltlink makes
    or plays (sim, csv): a recording, or a synthetic one, plays what it holds, constant rows
    included: no stuck check.
    """

    def __init__(self, settings: SensorSettings, nominal_hz: float, *, paced: bool = True, live: bool = True) -> None:
        self._stuck_s = settings.stuck_s
        self._stuck = StuckDetector(settings.stuck_s if live else 0.0)
        tolerance = settings.rate_tolerance if paced else 0.0
        self.rate = RateMonitor(nominal_hz, tolerance, settings.rate_stop_factor, settings.rate_window_s)
        self.stuck = False
        self.stuck_episodes = 0
        self.rate_episodes = 0

    @property
    def down(self) -> bool:
        """No attitude is being published because of a check (HEARTBEAT says CRITICAL)."""
        return self.stuck or self.rate.hold

    def observe(self, block: SampleBlock, now_ns: int) -> WatchStep:
        events: list[Event] = []
        verdict = self.rate.update(len(block), now_ns)
        if verdict is not None and verdict.event is not None:
            if verdict.event != "back":
                self.rate_episodes += 1
            events.append(Event("warning" if verdict.event != "back" else "notice", self.rate.text(verdict)))
        resumed = False
        out = block
        held = 0
        # Off (sim, csv, stuck_s = 0): no mask to build and look at, block after block.
        mask = self._stuck.update(block.t_mono_ns, block.accel_raw) if self._stuck.enabled else None
        flagged = self._stuck.flagged > 0
        if flagged:
            first, last = int(np.argmax(mask)), len(mask) - 1 - int(np.argmax(mask[::-1]))
            if not self.stuck:
                self.stuck = True
                self.stuck_episodes += 1
                events.append(Event("critical", f"sensor lost: stuck (unchanged {self._stuck_s:g} s)"))
            if last + 1 < len(mask):  # changing again within this block: back from the next sample
                out = slice_block(block, last + 1, len(mask), with_gaps=True)
                resumed = True
            elif first > 0 and not resumed:  # the samples before it are good: processed as usual
                out = slice_block(block, 0, first, with_gaps=True)
            else:
                out = slice_block(block, 0, 0, with_gaps=True)
        elif self.stuck and len(block):  # the first sample of this block differs: back
            resumed = True
        if resumed:
            self.stuck = False
            events.append(Event("notice", "sensor back"))
        if flagged:
            held = self._stuck.flagged
        if resumed and out is not block:
            held = len(block) - len(out)  # stuck samples, and good ones before them in the same block (rare)
        return WatchStep(out, tuple(events), resumed, self.stuck, self.down, held)


__all__ = [
    "RateMonitor",
    "RateVerdict",
    "SensorWatch",
    "StuckDetector",
    "WatchStep",
    "slice_block",
]
