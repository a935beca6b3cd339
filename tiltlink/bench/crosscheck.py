"""The cross-check on real recordings (issue 20): figures of the valid-tick difference, and BROAD as a case.

The PX4 log has its own autopilot (EKF2, ``tiltlink.bench.px4``). A BROAD trial has none; its
optical truth stands in for one: "up" in the IMU frame at ``attitude_hz``, as aeronautical roll
and pitch (docs/design.md §5), timed by the trial's own clock. Samples where the optical
tracking was lost are no ATTITUDE at all, so the cross-check sees the autopilot go stale there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltlink.bench.broad import BroadTrial, TrialRun
from tiltlink.config import CrosscheckSettings
from tiltlink.core.crosscheck import CrossCheck, CrossCheckOutput, crosscheck_recorded

BROAD_ATTITUDE_HZ = 50.0  # the stand-in autopilot's ATTITUDE rate on BROAD


@dataclass(frozen=True)
class DifferenceFigures:
    """The valid-tick difference over a set of ticks: ticks, how many were compared, median, p95, max (deg),
    and the longest stretch of compared ticks above ``warn_deg`` (s): what ``hold_s`` has to outlast."""

    ticks: int
    compared: int
    median_deg: float
    p95_deg: float
    max_deg: float
    longest_above_warn_s: float

    @classmethod
    def of(cls, out: CrossCheckOutput, warn_deg: float, where: np.ndarray | None = None) -> DifferenceFigures:
        """Figures of ``out``'s ticks (those in ``where``, (K,) bool, if given)."""
        scope = np.ones(len(out), bool) if where is None else np.asarray(where, bool)
        d = out.difference_deg[out.compared & scope]
        longest = longest_above_s(out.t_ns, out.difference_deg, out.compared & scope, warn_deg)
        if not d.size:
            return cls(int(scope.sum()), 0, float("nan"), float("nan"), float("nan"), longest)
        median, p95, most = (float(v) for v in np.percentile(d, [50, 95, 100]))
        return cls(int(scope.sum()), int(d.size), median, p95, most, longest)


def longest_above_s(t_ns: np.ndarray, difference_deg: np.ndarray, compared: np.ndarray, level_deg: float) -> float:
    """Longest time from the first to the last of a run of consecutive compared ticks above ``level_deg``, s.

    A tick not compared (or at or below the level) ends a run, as it restarts the state machine's hold.
    """
    above = np.asarray(compared, bool) & (np.nan_to_num(np.asarray(difference_deg), nan=-1.0) > level_deg)
    if not above.any():
        return 0.0
    edges = np.diff(np.concatenate([[0], above.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    t = np.asarray(t_ns, dtype=np.int64)
    return float(np.max(t[stops] - t[starts]) / 1e9)


def broad_attitude(trial: BroadTrial, attitude_hz: float = BROAD_ATTITUDE_HZ) -> tuple[np.ndarray, ...]:
    """The stand-in autopilot: (times ns, roll rad, pitch rad) of the optical truth at ``attitude_hz``; NaN: lost."""
    step = max(1, round(trial.sample_rate_hz / attitude_hz))
    index = np.arange(0, len(trial.moving), step)
    up = trial.up_truth[index]
    roll = np.arctan2(up[:, 1], up[:, 2])
    pitch = np.arctan2(up[:, 0], np.hypot(up[:, 1], up[:, 2]))
    return trial.t_ns[index], roll, pitch


def crosscheck_broad(
    trial: BroadTrial, run: TrialRun, settings: CrosscheckSettings, attitude_hz: float = BROAD_ATTITUDE_HZ
) -> tuple[CrossCheckOutput, CrossCheck, np.ndarray]:
    """A pipeline run on a trial against its optical truth: the cross-check's output, checker and (K,) moving flags."""
    ap_t, roll, pitch = broad_attitude(trial, attitude_hz)
    tick_t = trial.t_ns[run.sample_index]
    out, checker = crosscheck_recorded(settings, ap_t, roll, pitch, tick_t, run.gravity, run.valid)
    return out, checker, trial.moving[run.sample_index[: len(out)]]


__all__ = [
    "BROAD_ATTITUDE_HZ",
    "DifferenceFigures",
    "broad_attitude",
    "crosscheck_broad",
    "longest_above_s",
]
