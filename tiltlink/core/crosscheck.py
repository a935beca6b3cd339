"""Cross-check (issue 20): tiltlink's gravity direction against the autopilot's ATTITUDE. Streaming, no I/O.

The autopilot's ATTITUDE is the FRD body attitude with aeronautical roll and pitch
(docs/design.md §5); its gravity direction in tiltlink's tilt frame (FLU) is
m = (sin θ, sin φ cos θ, cos φ cos θ). The difference is the angle between that direction and
tiltlink's own m_tilt: inclination only, since yaw is not observable from gravity.

Time alignment. ``time_boot_ms`` clocks of the two differ, so both streams are put on the host
clock: an ATTITUDE by its host arrival time, a tick by its sample time (``TickBatch.t_mono_ns``).
A tick is compared with the autopilot's direction interpolated (great-circle) between the two
messages around it, so a tick waits for the next ATTITUDE before it is judged. The alignment
error is at most ω·Δ/2 + ω·(L + J): ω the angular rate perpendicular to gravity, Δ the
autopilot's message period, L the transport latency of ATTITUDE (its arrival is later than its
measurement) and J the jitter of that latency. For example 50 Hz ATTITUDE (Δ = 20 ms) at 30°/s
gives up to 0.3° from the interpolation, and each 10 ms of latency 0.3° more; at rest all of it
is 0, and a constant rate about a horizontal axis is interpolated exactly.

A tick is compared only while it is valid and the autopilot is fresh: the two messages around it
are at most ``stale_s`` apart. A WARNING is raised once the difference has stayed above
``warn_deg`` for ``hold_s``; a recovery notice once it has stayed below ``RECOVER_RATIO ·
warn_deg`` for ``hold_s``. A tick that is not compared (invalid, stale) restarts both holds. At
most one message per ``min_interval_s``: a change due earlier waits (the state always is what
the pilot was last told). There is never a CRITICAL state: tiltlink cannot know which of the
two is wrong.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.config import CrosscheckSettings
from tiltlink.core.tilt import gravity_from_roll_pitch
from tiltlink.samples import TickBatch

RECOVER_RATIO = 0.8  # hysteresis: recovered below this share of warn_deg
_MAX_ATTITUDES = 4096  # ATTITUDE messages kept while ticks lag behind (only those still needed are kept)


@dataclass(frozen=True)
class CrossCheckEvent:
    """A state change to tell the pilot: a STATUSTEXT (``text`` is at most 40 characters)."""

    t_ns: int  # the tick at which it happened, host clock
    severity: str  # "warning" (disagreement) | "notice" (agreement again)
    text: str
    difference_deg: float


@dataclass(frozen=True)
class CrossCheckOutput:
    """The ticks judged by one ``process`` call, in order (they can include earlier calls' ticks).

    t_ns (K,) int64           the tick times
    difference_deg (K,)       angle between the two gravity directions, deg; NaN where not compared
    autopilot_tilt (K, 3)     the autopilot's interpolated gravity direction, tilt frame; NaN where stale
    compared (K,) bool        valid tick and fresh autopilot
    events                    warnings and recoveries, in order
    reports                   (t_ns, difference_deg) due for NAMED_VALUE_FLOAT TILT_DIFF
    """

    t_ns: np.ndarray
    difference_deg: np.ndarray
    autopilot_tilt: np.ndarray
    compared: np.ndarray
    events: tuple[CrossCheckEvent, ...]
    reports: tuple[tuple[int, float], ...]

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass
class CrossCheckCounters:
    """Diagnostics: what became of the ticks and the ATTITUDE messages."""

    compared: int = 0
    invalid: int = 0  # tiltlink's tick was not valid
    stale: int = 0  # no ATTITUDE around the tick within stale_s
    attitudes: int = 0  # ATTITUDE messages taken
    attitudes_dropped: int = 0  # non-finite, or older than the last one taken
    warnings: int = 0
    recoveries: int = 0


def angle_between_deg(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Angle between directions a and b (rows (N, 3) or (3,)), degrees: atan2(|a × b|, a · b), accurate near 0."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def slerp_directions(g0: ArrayLike, g1: ArrayLike, fraction: ArrayLike) -> np.ndarray:
    """Great-circle interpolation of unit directions (rows (N, 3)): fraction 0 gives g0, 1 gives g1.

    g = (sin((1 - f) Ω) g0 + sin(f Ω) g1) / sin Ω, Ω the angle between them; nearly equal
    directions are interpolated linearly and normalised. Directions nearly opposite (no unique
    great circle) give the nearer end.
    """
    g0 = np.atleast_2d(np.asarray(g0, dtype=np.float64))
    g1 = np.atleast_2d(np.asarray(g1, dtype=np.float64))
    f = np.asarray(fraction, dtype=np.float64).reshape(-1, 1)
    omega = np.radians(angle_between_deg(g0, g1)).reshape(-1, 1)
    sin_omega = np.sin(omega)
    wide = sin_omega > 1e-6
    safe = np.where(wide, sin_omega, 1.0)
    curved = (np.sin((1.0 - f) * omega) * g0 + np.sin(f * omega) * g1) / safe
    straight = g0 + f * (g1 - g0)
    out = np.where(wide, curved, straight)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    opposite = (~wide) & (np.sum(g0 * g1, axis=1, keepdims=True) < 0)
    out = np.where(opposite | (length < 1e-9), np.where(f < 0.5, g0, g1), out / np.maximum(length, 1e-300))
    return out


class CrossCheck:
    """The cross-check, streaming: ``attitude`` takes ATTITUDE messages, ``process`` ticks and gives the results.

    Feed both in host-time order as they arrive (the ATTITUDEs received before a read, then the
    read's ticks). Splitting either stream into calls differently gives the same results.
    """

    def __init__(self, settings: CrosscheckSettings) -> None:
        self.settings = settings
        self._stale_ns = round(settings.stale_s * 1e9)
        self._hold_ns = round(settings.hold_s * 1e9)
        self._interval_ns = round(settings.min_interval_s * 1e9)
        self._report_ns = round(1e9 / settings.report_hz)
        self.reset()

    def reset(self) -> None:
        """Forgets both streams and the warning state (a new autopilot, a new pipeline)."""
        self.counters = CrossCheckCounters()
        self._ap_t = np.zeros(0, dtype=np.int64)
        self._ap_up = np.zeros((0, 3))
        self._pending_t = np.zeros(0, dtype=np.int64)
        self._pending_m = np.zeros((0, 3))
        self._pending_valid = np.zeros(0, dtype=bool)
        self._now_ns: int | None = None  # the newest tick time seen
        self.warning = False  # the state the pilot was last told
        self._since_ns: int | None = None  # start of the current run above (or, warning, below) the threshold
        self._last_event_ns: int | None = None
        self._next_report_ns: int | None = None
        self.last_difference_deg = float("nan")  # the newest compared tick's difference

    @property
    def heard(self) -> bool:
        """An autopilot ATTITUDE is held, so a tick may be compared (before any, every tick is stale)."""
        return bool(self._ap_t.size)

    # ------------------------------------------------------------------ input

    def attitude(self, t_ns: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike) -> None:
        """ATTITUDE message(s): host arrival time(s), ns, and the autopilot's roll and pitch, rad (§5)."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        roll = np.atleast_1d(np.asarray(roll_rad, dtype=np.float64))
        pitch = np.atleast_1d(np.asarray(pitch_rad, dtype=np.float64))
        if not (t.shape == roll.shape == pitch.shape) or t.ndim != 1:
            raise ValueError(f"attitude: times {t.shape}, roll {roll.shape} and pitch {pitch.shape} must be (N,)")
        last = int(self._ap_t[-1]) if self._ap_t.size else None
        keep = np.isfinite(roll) & np.isfinite(pitch)
        for i, ti in enumerate(t.tolist()):  # keep a strictly increasing time line
            if not keep[i]:
                continue
            if last is not None and ti <= last:
                keep[i] = False
            else:
                last = ti
        self.counters.attitudes += int(keep.sum())
        self.counters.attitudes_dropped += int((~keep).sum())
        if keep.any():
            self._ap_t = np.concatenate([self._ap_t, t[keep]])
            self._ap_up = np.concatenate([self._ap_up, gravity_from_roll_pitch(roll[keep], pitch[keep])])
            if self._ap_t.size > _MAX_ATTITUDES:
                self._ap_t, self._ap_up = self._ap_t[-_MAX_ATTITUDES:], self._ap_up[-_MAX_ATTITUDES:]

    def process(self, t_ns: ArrayLike, m_tilt: ArrayLike, valid: ArrayLike) -> CrossCheckOutput:
        """Ticks (K,) host ns, (K, 3) tiltlink's m_tilt, (K,) valid; the ticks that can be judged now are."""
        t = np.asarray(t_ns, dtype=np.int64)
        m = np.asarray(m_tilt, dtype=np.float64).reshape(-1, 3)
        ok = np.asarray(valid, dtype=bool)
        t, ok = (t.reshape(1) if t.ndim == 0 else t), (ok.reshape(1) if ok.ndim == 0 else ok)  # np.atleast_1d
        if not (t.shape[0] == m.shape[0] == ok.shape[0]):
            raise ValueError(f"process: {t.shape[0]} times, {m.shape[0]} directions and {ok.shape[0]} flags")
        if t.size:
            newest = max(t.tolist())  # a tick or two: numpy's reduction costs more than the list
            self._now_ns = newest if self._now_ns is None else max(self._now_ns, newest)
        if not self._ap_t.size:  # no ATTITUDE heard, so none waits (see _judge): each tick is decided now
            return self._unheard(t, ok)
        if t.size:
            if self._pending_t.size:
                self._pending_t = np.concatenate([self._pending_t, t])
                self._pending_m = np.concatenate([self._pending_m, m])
                self._pending_valid = np.concatenate([self._pending_valid, ok])
            else:  # copies: the caller may reuse its arrays
                self._pending_t, self._pending_m, self._pending_valid = t.copy(), m.copy(), ok.copy()
        return self._judge()

    def process_ticks(self, ticks: TickBatch) -> CrossCheckOutput:
        """``process`` of a ``tiltlink.samples.TickBatch``."""
        return self.process(ticks.t_mono_ns, ticks.m_tilt, ticks.valid)

    # ------------------------------------------------------------------ judging

    def _unheard(self, t: np.ndarray, ok: np.ndarray) -> CrossCheckOutput:
        """Ticks while no ATTITUDE has been heard: each is invalid or stale, none compared."""
        k = t.shape[0]
        n_valid = ok.tolist().count(True)  # a tick or two: a list, not numpy
        self.counters.invalid += k - n_valid
        self.counters.stale += n_valid
        if k:
            self._since_ns = None
        difference, up, compared = _UNCOMPARED[k] if k < len(_UNCOMPARED) else _uncompared(k)
        return CrossCheckOutput(t.copy(), difference, up, compared, (), ())  # a copy: the caller may reuse t

    def _judge(self) -> CrossCheckOutput:
        """The pending ticks that can be judged against the ATTITUDEs heard (at least one)."""
        t, m, ok = self._pending_t, self._pending_m, self._pending_valid
        ap_t, ap_up = self._ap_t, self._ap_up
        n_ap = ap_t.size
        j = np.searchsorted(ap_t, t, side="left")  # first message at or after each tick
        has_next = j < n_ap
        exact = has_next & (ap_t[np.minimum(j, n_ap - 1)] == t)
        i = j - 1  # last message before
        has_prev = i >= 0
        t0 = np.where(has_prev, ap_t[np.maximum(i, 0)], 0)
        t1 = np.where(has_next, ap_t[np.minimum(j, n_ap - 1)], 0)
        now = self._now_ns if self._now_ns is not None else 0
        bracketed = has_prev & has_next & (t1 - t0 <= self._stale_ns)
        fresh = exact | bracketed
        # Stale for good: no message before it, a gap wider than stale_s, or none since for stale_s.
        gone = ~exact & (
            ~has_prev | (has_next & (t1 - t0 > self._stale_ns)) | (~has_next & (now - t0 > self._stale_ns))
        )
        decided = ~ok | fresh | gone
        waiting = np.flatnonzero(~decided)
        k = int(waiting[0]) if waiting.size else t.size  # judged in order: up to the first undecided tick
        t, m, ok, fresh = t[:k], m[:k], ok[:k], fresh[:k]
        up = np.full((k, 3), np.nan)
        if k and fresh.any():
            sel = np.flatnonzero(fresh)
            jj, ii = j[:k][sel], np.maximum(i[:k][sel], 0)
            span = (t1[:k][sel] - t0[:k][sel]).astype(np.float64)
            frac = np.where(exact[:k][sel], 1.0, (t[sel] - t0[:k][sel]) / np.where(span > 0, span, 1.0))
            g0 = np.where(exact[:k][sel, None], ap_up[np.minimum(jj, n_ap - 1)], ap_up[ii])
            up[sel] = slerp_directions(g0, ap_up[np.minimum(jj, n_ap - 1)], frac)
        compared = ok & fresh
        difference = np.full(k, np.nan)
        if compared.any():
            difference[compared] = angle_between_deg(m[compared], up[compared])
        self.counters.compared += int(compared.sum())
        self.counters.invalid += int((~ok).sum())
        self.counters.stale += int((ok & ~fresh).sum())
        events, reports = self._advance(t, difference, compared)
        self._pending_t = self._pending_t[k:]
        self._pending_m = self._pending_m[k:]
        self._pending_valid = self._pending_valid[k:]
        self._trim_attitudes()
        return CrossCheckOutput(t, difference, up, compared, tuple(events), tuple(reports))

    def _advance(
        self, t: np.ndarray, difference: np.ndarray, compared: np.ndarray
    ) -> tuple[list[CrossCheckEvent], list[tuple[int, float]]]:
        """The warn / recover state machine and the TILT_DIFF reports over judged ticks, in order."""
        s = self.settings
        recover_deg = RECOVER_RATIO * s.warn_deg
        events: list[CrossCheckEvent] = []
        reports: list[tuple[int, float]] = []
        for ti, di, ci in zip(t.tolist(), difference.tolist(), compared.tolist()):
            if not ci:
                self._since_ns = None
                continue
            self.last_difference_deg = di
            if self._next_report_ns is None or ti >= self._next_report_ns:
                reports.append((ti, di))
                self._next_report_ns = ti + self._report_ns
            beyond = di < recover_deg if self.warning else di > s.warn_deg
            if not beyond:
                self._since_ns = None
                continue
            if self._since_ns is None:
                self._since_ns = ti
            if ti - self._since_ns < self._hold_ns:
                continue
            if self._last_event_ns is not None and ti - self._last_event_ns < self._interval_ns:
                continue  # rate limit: the change waits, the hold goes on
            self.warning = not self.warning
            self._since_ns = None
            self._last_event_ns = ti
            if self.warning:
                self.counters.warnings += 1
                events.append(CrossCheckEvent(ti, "warning", f"tilt differs from autopilot by {di:.1f} deg", di))
            else:
                self.counters.recoveries += 1
                events.append(CrossCheckEvent(ti, "notice", f"tilt agrees with autopilot: {di:.1f} deg", di))
        return events, reports

    def _trim_attitudes(self) -> None:
        """Keeps the messages still needed: from the last one at or before the oldest waiting (or newest) tick."""
        if self._ap_t.size <= 1 or self._now_ns is None:
            return
        oldest = int(self._pending_t[0]) if self._pending_t.size else self._now_ns
        first = max(0, int(np.searchsorted(self._ap_t, oldest, side="right")) - 1)
        if first:
            self._ap_t, self._ap_up = self._ap_t[first:], self._ap_up[first:]


def _uncompared(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """difference_deg, autopilot_tilt and compared of ``k`` ticks not compared (read-only)."""
    arrays = np.full(k, np.nan), np.full((k, 3), np.nan), np.zeros(k, dtype=bool)
    for array in arrays:
        array.flags.writeable = False
    return arrays


_UNCOMPARED = [_uncompared(k) for k in range(5)]  # a read holds a tick or two: these are shared


def crosscheck_recorded(
    settings: CrosscheckSettings,
    attitude_t_ns: ArrayLike,
    roll_rad: ArrayLike,
    pitch_rad: ArrayLike,
    tick_t_ns: ArrayLike,
    m_tilt: ArrayLike,
    valid: ArrayLike,
    *,
    chunk_ns: int = 1_000_000_000,
) -> tuple[CrossCheckOutput, CrossCheck]:
    """Two recorded streams on one clock through ``CrossCheck`` as they would have arrived, in ``chunk_ns`` steps.

    Returns every tick's result (one CrossCheckOutput over the whole recording) and the checker
    (its counters and final state). Ticks still waiting at the end are left out.
    """
    ap_t = np.asarray(attitude_t_ns, dtype=np.int64)
    roll, pitch = np.asarray(roll_rad, dtype=np.float64), np.asarray(pitch_rad, dtype=np.float64)
    tick_t = np.asarray(tick_t_ns, dtype=np.int64)
    m, ok = np.asarray(m_tilt, dtype=np.float64).reshape(-1, 3), np.asarray(valid, dtype=bool)
    check = CrossCheck(settings)
    parts: list[CrossCheckOutput] = []
    if tick_t.size:
        a = b = 0
        for end in range(int(tick_t[0]) + chunk_ns, int(tick_t[-1]) + 2 * chunk_ns, chunk_ns):
            a_end = int(np.searchsorted(ap_t, end, side="left"))
            check.attitude(ap_t[a:a_end], roll[a:a_end], pitch[a:a_end])
            b_end = int(np.searchsorted(tick_t, end, side="left"))
            parts.append(check.process(tick_t[b:b_end], m[b:b_end], ok[b:b_end]))
            a, b = a_end, b_end
    return concatenate_outputs(parts), check


def concatenate_outputs(parts: Sequence[CrossCheckOutput]) -> CrossCheckOutput:
    """One CrossCheckOutput of several calls' in order."""
    if not parts:
        return CrossCheckOutput(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros(0, bool), (), ())
    return CrossCheckOutput(
        np.concatenate([p.t_ns for p in parts]),
        np.concatenate([p.difference_deg for p in parts]),
        np.concatenate([p.autopilot_tilt for p in parts]),
        np.concatenate([p.compared for p in parts]),
        tuple(e for p in parts for e in p.events),
        tuple(r for p in parts for r in p.reports),
    )


__all__ = [
    "RECOVER_RATIO",
    "CrossCheck",
    "CrossCheckCounters",
    "CrossCheckEvent",
    "CrossCheckOutput",
    "CrosscheckSettings",
    "angle_between_deg",
    "concatenate_outputs",
    "crosscheck_recorded",
    "slerp_directions",
]
