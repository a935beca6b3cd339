"""The reference: the numpy pipeline before the compiled kernel (tiltlink.core.pipeline), its general path only.

SPEC §6: driver samples -> eq. 8 -> mount + trim -> low-pass -> decimate -> eq. 13 -> angles.

``Pipeline.process(block)`` takes a SampleBlock (any length, any split of the stream) and
returns a BlockResult with the output ticks that fell in it. No I/O. Splitting a stream into
blocks differently gives the same ticks (a test asserts it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from reference import kernels, tilt
from reference.filters import LowPass, group_delay_dc_s
from reference.motion_gate import MotionGate, MotionGateSettings
from reference.notch import TrackedFilter
from reference.rates import FilterpyRateEstimator as RateEstimator
from reference.vibration import VibeLevel, VibrationReport
from tiltlink.calibration import CalibrationModel
from tiltlink.config import Config, FilterSettings, mount_matrix
from tiltlink.samples import (
    REASON_AIRBORNE,
    REASON_CLIPPED,
    REASON_MOVING,
    REASON_NONFINITE,
    REASON_NORM_HIGH,
    REASON_NORM_LOW,
    REASON_STARTING,
    REASON_VALID,
    BlockResult,
    SampleBlock,
    TickBatch,
)

_NEVER = np.iinfo(np.int64).min // 2
_NO_CONTEXT = contextlib.nullcontext()
# Validity reasons as small integers inside _ticks (indexes of _REASON_OF_CODE)
(
    _CODE_VALID,
    _CODE_NONFINITE,
    _CODE_CLIPPED,
    _CODE_NORM_LOW,
    _CODE_NORM_HIGH,
    _CODE_STARTING,
    _CODE_MOVING,
    _CODE_AIRBORNE,
) = range(8)
_REASON_OF_CODE = np.array(
    [
        REASON_VALID,
        REASON_NONFINITE,
        REASON_CLIPPED,
        REASON_NORM_LOW,
        REASON_NORM_HIGH,
        REASON_STARTING,
        REASON_MOVING,
        REASON_AIRBORNE,
    ],
    object,
)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


# One-tick batches share these (read-only): valid, and reason by code
_ONE_VALID = {flag: _read_only(np.array([flag])) for flag in (False, True)}
_ONE_REASON = [_read_only(_REASON_OF_CODE[code : code + 1].copy()) for code in range(len(_REASON_OF_CODE))]
_RAD_PER_DEG = math.pi / 180.0  # np.radians(x) is x * this, np.degrees(x) x * _DEG_PER_RAD (the same bits)
_DEG_PER_RAD = 180.0 / math.pi
_PREDICTION_DELAY_TAU_S = 0.2  # lag compensation follows a change of filter delay with this time constant
_START_SAMPLES = 5  # the filter starts settled on the median of the first finite samples (issue 16)


@dataclass
class PipelineCounters:
    """Diagnostics: how many samples went in and what became of the ticks."""

    samples: int = 0
    ticks: int = 0
    valid: int = 0
    rejected: Counter = field(default_factory=Counter)  # reason -> ticks

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


class Pipeline:
    """The whole estimator, streaming. Construct once the sensor rate is known."""

    def __init__(self, config: Config, sample_rate_hz: float, *, epoch_ns: int | None = None) -> None:
        """``epoch_ns``: continue an earlier pipeline's time_boot epoch and tick grid (a reconnected sensor)."""
        config.check_sample_rate(sample_rate_hz)
        self.config = config
        self.sample_rate_hz = float(sample_rate_hz)
        cal, mount = config.calibration, config.mount
        # The full model (issue 3): cross-axis matrix, temperature terms when the block has temp_c.
        self._calibration = CalibrationModel.from_settings(cal)
        self._eq8 = bool(np.array_equal(self._calibration.misalignment, np.eye(3)))  # m = (U - a) / b
        self._offset_col = self._calibration.offset.reshape(3, 1).astype(np.float64)
        self._gain_col = self._calibration.gain.reshape(3, 1).astype(np.float64)
        self._delta_u = cal.delta_u
        self._airborne = False  # set_airborne: every tick is rejected as airborne ([validity] airborne = "reject")
        self._rotation = tilt.mount_rotation(mount_matrix(mount.axes), mount.trim_roll_deg, mount.trim_pitch_deg)
        self._lowpass: LowPass | TrackedFilter = _make_filter(config, sample_rate_hz)
        self._rates = RateEstimator(config.rates)
        self.tick_period_ns = round(1e9 / config.output.rate_hz)
        self.group_delay_s = _filter_delay_s(self._lowpass)
        # Vibration report (issue 8): VIBE of the unfiltered samples and clip counts; with the tracked filter only
        # (the fixed low-pass path keeps its cost), or on request (``enable_vibration_report``).
        self._vibe: VibeLevel | None = VibeLevel(sample_rate_hz) if config.filter.adaptive else None
        self.clip_count = np.zeros(3, dtype=np.int64)  # samples at/over the rails, per sensor axis
        self.clip_total = 0  # samples with any axis at/over the rails
        # lag compensation's rate smoother (1, 3) and delay follower (1, 1): arrays, or nested lists of
        # floats after one-tick blocks (_one_tick), the same values
        self._rate_zi: np.ndarray | list[list[float]] | None = None
        self._delay_zi: np.ndarray | list[list[float]] | None = None
        self._last_invalid_tick_ns: int | None = None  # ... and its settling (the first tick counts as a reject)
        # After a clipped sample the filter output is wrong for about its settling time.
        self._clip_holdoff_ns = self.tick_period_ns + round(2e9 * _longest_delay_s(config, sample_rate_hz))
        self.counters = PipelineCounters()
        self.epoch_ns: int | None = epoch_ns  # time of the first sample: tick grid origin, time_boot 0
        self._grid_origin_ns = epoch_ns or 0  # the tick grid: epoch_ns, or the last tick before an output-rate change
        self.last_valid_tick: tuple[float, float] | None = None  # (pitch_deg, roll_deg), for status
        self._last_tick_index = -1
        self._last_tick_ns: int | None = None
        self._hold: np.ndarray | list[float] | None = None  # last finite tilt-frame sample
        self._last_nonfinite_ns = _NEVER
        self._last_clip_ns = _NEVER
        self._start_run: list[np.ndarray] | None = []  # the first finite tilt samples; None once the filter started
        self._gate = MotionGate(_gate_settings(config), sample_rate_hz)  # the motion gate (beyond the paper)
        self._gate_filled = False  # its window has been full once

    def process(self, block: SampleBlock) -> BlockResult:
        n = len(block)
        t = block.t_mono_ns
        self.counters.samples += n
        if n == 0:
            empty = np.zeros((0, 3))
            return BlockResult(block, empty, empty, _empty_ticks())
        if self.epoch_ns is None:
            self.epoch_ns = int(t[0])
            self._grid_origin_ns = self.epoch_ns
        starting = self._start_run is not None
        rows = self._tilt_rows(block)  # (3, N): normalised and mounted, a contiguous row per axis
        tracked = isinstance(self._lowpass, TrackedFilter)
        # (N, 3) for the paths that work on samples as rows: C-contiguous for those that filter, since
        # numpy's reductions add in another order along a strided axis, and a block split must not matter.
        m_tilt = np.ascontiguousarray(rows.T) if tracked or self._vibe is not None else rows.T
        # Fast paths (same results): a block with no non-finite and no clipped sample, the usual case,
        # is checked with whole-block min/max instead of per-row tests.
        all_finite = bool(np.isfinite(rows.min()) and np.isfinite(rows.max()))
        delay_rows: np.ndarray | None = None  # per-sample filter delay (the tracked filter's changes)
        filtered_rows: np.ndarray | None = None  # (3, N) when the fixed low-pass filtered the whole block
        started = np.ones(n, dtype=bool)  # the samples the filter took (a filtered value)
        if all_finite and not starting:  # what _hold_nonfinite does for an all-finite block
            self._hold = rows[:, -1].copy()
            if tracked:
                filtered = self._lowpass.process(m_tilt)
                delay_rows = self._lowpass.delay_s_rows()
            else:
                filtered_rows = self._lowpass.process_rows(rows.copy())
                filtered = filtered_rows.T
            if self._vibe is not None:
                self._vibe.process(m_tilt)
        else:
            m_tilt = np.ascontiguousarray(m_tilt)
            finite = np.all(np.isfinite(m_tilt), axis=1)
            filled = self._hold_nonfinite(m_tilt, finite)
            started = ~np.isnan(filled[:, 0])
            if starting:
                started &= self._start_filter(m_tilt, finite)
            filtered = np.full_like(filled, np.nan)
            if tracked:
                delay_rows = np.full(n, self._lowpass.delay_s)
            if started.any():
                filtered[started] = self._lowpass.process(filled[started])
                if tracked:
                    delay_rows[started] = self._lowpass.delay_s_rows()
                if self._vibe is not None:
                    self._vibe.process(filled[started])
        if tracked:
            self.group_delay_s = self._lowpass.delay_s

        at = self._tick_samples(t)
        last_nonfinite = self._running_last(t, None if all_finite else ~finite, "_last_nonfinite_ns", at)
        inside = self._inside_rails(block, *self._raw_min_max)
        if not inside:
            self._count_clips(block)
        last_clip = self._running_last(t, None if inside else block.clipped(), "_last_clip_ns", at)
        delay_s = delay_rows[at] if delay_rows is not None else np.full(at.shape, self.group_delay_s)
        m_at = filtered_rows[:, at] if filtered_rows is not None else np.ascontiguousarray(filtered[at].T)
        motion = self._gate.process(filtered)
        gate_full = self._gate_filled | (np.cumsum(np.isfinite(motion)) > 0)
        self._gate_filled = bool(gate_full[-1])
        gate = (motion[at], started[at], gate_full[at])
        ticks = self._ticks(t[at], m_at, last_nonfinite, last_clip, delay_s, gate)
        return BlockResult(block, m_tilt, filtered, ticks)

    def _start_filter(self, m_tilt: np.ndarray, finite: np.ndarray) -> np.ndarray:
        """Start-up: which rows of the block the filter takes (from the _START_SAMPLES-th finite sample on)."""
        run = self._start_run
        index = np.flatnonzero(finite)
        need = _START_SAMPLES - len(run)
        run.extend(m_tilt[index[:need]])
        if index.size < need:
            return np.zeros(finite.shape[0], dtype=bool)
        self._lowpass.start_settled(np.median(np.array(run), axis=0))
        self._start_run = None
        return np.arange(finite.shape[0]) >= index[need - 1]

    def _tick_samples(self, t: np.ndarray) -> np.ndarray:
        """Indexes of the samples that become ticks: each the first whose tick period is past every earlier one's.

        Samples in time order (the usual case) and fewer new periods than samples: the first sample at
        or after each new period's start, by bisection (t >= origin + j period is period index >= j).
        Otherwise (time going back, a gap of many periods) every sample's period index. The same ticks.
        """
        origin, period, n = self._grid_origin_ns, self.tick_period_ns, t.shape[0]
        first, last = self._last_tick_index + 1, (int(t[-1]) - origin) // period
        if last - first < n and (n == 1 or bool((t[1:] >= t[:-1]).all())):
            if last < first:
                return np.zeros(0, dtype=np.intp)
            at = np.searchsorted(t, origin + np.arange(first, last + 1, dtype=np.int64) * period)
            self._last_tick_index = last
            return at[np.concatenate(([True], at[1:] != at[:-1]))]
        tick_index = (t - origin) // period
        previous = np.concatenate([[self._last_tick_index], tick_index[:-1]])
        at = np.flatnonzero(tick_index > np.maximum.accumulate(previous))
        if at.size:
            self._last_tick_index = int(tick_index[at[-1]])
        return at

    @staticmethod
    def _inside_rails(block: SampleBlock, lo: float, hi: float) -> bool:
        """True when no sample is clipped: all finite and strictly inside every axis's rails (a sufficient test).

        ``lo``, ``hi``: the block's smallest and largest raw value. The rails as plain floats: cheaper
        than numpy's max and min after the loop has slept.
        """
        return lo > max(block.range_low.tolist()) and hi < min(block.range_high.tolist())

    def _tilt_rows(self, block: SampleBlock) -> np.ndarray:
        """eq. 8 (or the full calibration model), then the mount: (3, N) C-contiguous, a row per tilt-frame axis.

        Rows rather than (N, 3): numpy's loops then run along the samples, not along three columns
        (eq. 8 on a 16384-sample block: ~4 ns a sample instead of ~16). The same arithmetic per element.
        """
        u = block.accel_raw
        lo, hi = float(u.min()), float(u.max())
        self._raw_min_max = (lo, hi)  # for _inside_rails
        if self._eq8 and (block.temp_c is None or not self._calibration.has_temperature):
            m_sensor = np.empty((3, u.shape[0]))
            np.subtract(u.T, self._offset_col, out=m_sensor)
            np.divide(m_sensor, self._gain_col, out=m_sensor)
        else:
            m_sensor = np.ascontiguousarray(self._calibration.normalise(u, block.temp_c).T)
        # The mount as three multiply-adds per row, not a matmul: BLAS sums a single column (a one-sample
        # block) in another order than a wide block, and any split of the stream must give the same bits.
        r = self._rotation
        out = np.empty_like(m_sensor)
        with np.errstate(invalid="ignore") if not (math.isfinite(lo) and math.isfinite(hi)) else _NO_CONTEXT:
            for i in range(3):
                np.multiply(m_sensor[0], r[i, 0], out=out[i])
                out[i] += m_sensor[1] * r[i, 1]
                out[i] += m_sensor[2] * r[i, 2]
        return out

    def next_tick_ns(self) -> int | None:
        """The sample time from which on the next output tick is taken (None before the first sample).

        The first sample at or after it becomes the next tick (``process`` puts a tick on the first
        sample of each new tick period), so a read that ends there sends the tick without waiting.
        """
        if self.epoch_ns is None:
            return None
        return self._grid_origin_ns + (self._last_tick_index + 1) * self.tick_period_ns

    def set_airborne(self, airborne: bool) -> None:
        """The vehicle flies (the autopilot's word): from the next sample on, ticks are rejected as airborne."""
        self._airborne = bool(airborne)

    def reconfigure(self, config: Config) -> None:
        """Applies run-time changes (MAVLink parameters) without a restart and without a jump in the output.

        Changes to [filter] (cutoff, order), [calibration].delta_u, [output].rate_hz and the
        [mount] trim take effect from the next sample. The low-pass state is carried across: a new
        filter starts settled on the last output (``LowPass.retune``); a new trim rotates the state
        with the samples (``LowPass.transform_state``), so the output moves by exactly the trim
        change, with no transient. A new output rate starts a new tick grid at the last tick.
        Other settings (calibration constants, mount axes, rates) are taken as they were at start.
        """
        config.check_sample_rate(self.sample_rate_hz)
        old = self.config
        mount = config.mount
        if (mount.trim_roll_deg, mount.trim_pitch_deg) != (old.mount.trim_roll_deg, old.mount.trim_pitch_deg):
            rotation = tilt.mount_rotation(mount_matrix(old.mount.axes), mount.trim_roll_deg, mount.trim_pitch_deg)
            change = rotation @ self._rotation.T
            self._lowpass.transform_state(change)
            self._rates.transform_state(change)
            if self._vibe is not None:  # the VIBE floor follows the rotated samples, as the low-pass does
                self._vibe.transform_state(change)
            if self._rate_zi is not None:  # FRD rates: the same rotation seen through FRD = diag(1, -1, -1) FLU
                frd = np.diag([1.0, -1.0, -1.0])
                self._rate_zi = np.asarray(self._rate_zi, dtype=np.float64) @ (frd @ change @ frd).T
            if self._hold is not None:
                self._hold = change @ self._hold
            if self._start_run is not None:
                self._start_run = [change @ v for v in self._start_run]
            self._gate._history = self._gate._history @ change.T  # the stored directions turn with the samples
            self._rotation = rotation
        if config.filter != old.filter:
            if not config.filter.adaptive and isinstance(self._lowpass, LowPass):
                self._lowpass.retune(config.filter)
            elif _filter_structure(config.filter) != _filter_structure(old.filter) or not config.filter.adaptive:
                # A different kind of filter: the new one starts settled on the last output (as retune does).
                last = self._lowpass.last_output
                self._lowpass = _make_filter(config, self.sample_rate_hz)
                if last is not None:
                    self._lowpass.start_settled(last)
                if config.filter.adaptive and self._vibe is None:
                    self._vibe = VibeLevel(self.sample_rate_hz)
            else:
                self._lowpass.retune(config.filter)
            self.group_delay_s = _filter_delay_s(self._lowpass)
        if config.output.rate_hz != old.output.rate_hz:
            self.tick_period_ns = round(1e9 / config.output.rate_hz)
            if self._last_tick_ns is not None:
                self._grid_origin_ns = self._last_tick_ns
                self._last_tick_index = 0
        self._clip_holdoff_ns = self.tick_period_ns + round(2e9 * _longest_delay_s(config, self.sample_rate_hz))
        self._delta_u = config.calibration.delta_u
        self._reconfigure_gate(config)
        self.config = config

    def _reconfigure_gate(self, config: Config) -> None:
        """[validity]: a new window keeps the last (old window - 1) samples, NaN before them."""
        history = self._gate._history
        self._gate = MotionGate(_gate_settings(config), self.sample_rate_hz)
        keep = min(len(history), len(self._gate._history))
        self._gate._history[len(self._gate._history) - keep :] = history[len(history) - keep :]

    def enable_vibration_report(self) -> None:
        """Computes the VIBE level from the next sample on also with the fixed low-pass (some CPU per sample)."""
        if self._vibe is None:
            self._vibe = VibeLevel(self.sample_rate_hz)

    def vibration_report(self) -> VibrationReport:
        """Vibration level, tracked lines and clip counts after the last sample (issue 8)."""
        f = self._lowpass
        tracked = isinstance(f, TrackedFilter)
        peaks = self.config.filter.notch_peaks
        return VibrationReport(
            level_m_s2=self._vibe.level_m_s2.copy() if self._vibe is not None else np.full(3, np.nan),
            freq_hz=f.lines_hz if tracked else np.full(peaks, np.nan),
            amplitude_g=f.lines_amplitude_g if tracked else np.zeros(peaks),
            clip_count=self.clip_count.copy(),
            clip_total=int(self.clip_total),
            cutoff_hz=float(f.cutoff_hz if tracked else f.settings.cutoff_hz),
            delay_s=float(self.group_delay_s),
        )

    # ------------------------------------------------------------------ helpers

    def _smoothed_rates(self, rates: np.ndarray) -> np.ndarray:
        """The rate used for lag compensation: the Kalman rate through a first-order low-pass over ticks.

        ArduPilot's LowPassFilter form (alpha = dt / (dt + 1 / 2 pi fc), dt the tick period), state
        carried across blocks and starting on the first tick; lag_rate_smoothing_hz 0: the rate as is.
        """
        fc = self.config.filter.lag_rate_smoothing_hz
        if fc <= 0 or len(rates) == 0:
            return rates
        alpha = self._follower_alpha(1.0 / (2 * np.pi * fc))
        zi = (1.0 - alpha) * rates[:1] if self._rate_zi is None else np.asarray(self._rate_zi, dtype=np.float64)
        out, self._rate_zi = kernels.lfilter(np.array([alpha]), np.array([1.0, alpha - 1.0]), rates, 0, zi)
        return out

    def _follower_alpha(self, tau_s: float) -> float:
        """The first-order low-pass over ticks with time constant tau_s: alpha = dt / (dt + tau), dt a tick."""
        dt = self.tick_period_ns / 1e9
        return dt / (dt + tau_s)

    def _prediction_delay_s(self, delay_s: np.ndarray) -> np.ndarray:
        """The delay lag compensation predicts over: the filter's, through a first-order low-pass over ticks.

        After a change of coefficients (a new cutoff, the adaptive cutoff's steps) the output's
        actual lag moves to the new group delay over the filter's settling, not at once; following
        it with a time constant of _PREDICTION_DELAY_TAU_S keeps the prediction, and so the output,
        free of a step (rate x change of delay).
        """
        alpha = self._follower_alpha(_PREDICTION_DELAY_TAU_S)
        d = np.asarray(delay_s, dtype=np.float64).reshape(-1, 1)
        zi = (1.0 - alpha) * d[:1] if self._delay_zi is None else np.asarray(self._delay_zi, dtype=np.float64)
        out, self._delay_zi = kernels.lfilter(np.array([alpha]), np.array([1.0, alpha - 1.0]), d, 0, zi)
        return out[:, 0]

    def _valid_long_enough(self, valid: np.ndarray, t: np.ndarray) -> np.ndarray:
        """1.0 for ticks that end at least lag_settle_s of valid ticks, else 0.0 (carried across blocks).

        After rejected ticks (an external acceleration, clipping) the Kalman rate holds what it had,
        then jumps with the first valid ticks: the rate is not a rotation to predict with until it settles.
        """
        if self._last_invalid_tick_ns is None:
            self._last_invalid_tick_ns = int(t[0])
        start = np.where(valid, _NEVER, t)  # the latest invalid tick up to each tick
        last_invalid = np.maximum(np.maximum.accumulate(start), self._last_invalid_tick_ns)
        self._last_invalid_tick_ns = int(last_invalid[-1])
        settled = valid & (t - last_invalid >= round(self.config.filter.lag_settle_s * 1e9))
        return settled.astype(np.float64)

    def _count_clips(self, block: SampleBlock) -> None:
        u = block.accel_raw
        with np.errstate(invalid="ignore"):
            at_rail = np.isfinite(u) & ((u <= block.range_low) | (u >= block.range_high))
        self.clip_count += at_rail.sum(axis=0)
        self.clip_total += int(np.any(at_rail, axis=1).sum())

    def _hold_nonfinite(self, m_tilt: np.ndarray, finite: np.ndarray) -> np.ndarray:
        """Non-finite samples never reach the filter: they repeat the last finite one (NaN before any)."""
        if finite.all():
            self._hold = m_tilt[-1].copy()
            return m_tilt
        index = np.where(finite, np.arange(len(finite)), -1)
        index = np.maximum.accumulate(index)
        source = np.vstack([self._hold if self._hold is not None else np.full(3, np.nan), m_tilt])
        filled = source[index + 1]
        self._hold = filled[-1].copy()
        return filled

    def _running_last(self, t: np.ndarray, flag: np.ndarray | None, attr: str, at: np.ndarray) -> np.ndarray:
        """At the samples ``at``, the time of the latest flagged sample up to each (carried across blocks).

        ``flag`` None: no sample of the block is flagged.
        """
        if flag is None:  # the same value for every sample
            return np.full(at.shape, getattr(self, attr), dtype=np.int64)
        last = np.maximum.accumulate(np.where(flag, t, _NEVER))
        last = np.maximum(last, getattr(self, attr))
        setattr(self, attr, int(last[-1]))
        return last[at]

    def _ticks(
        self,
        t: np.ndarray,
        m_rows: np.ndarray,
        last_nonfinite: np.ndarray,
        last_clip: np.ndarray,
        delay_s: np.ndarray,
        gate: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> TickBatch:
        """The output ticks from the filtered samples they were taken at, ``m_rows`` (3, K) C-contiguous.

        ``gate``: at the tick samples, the motion statistic, whether the filter has started, whether the
        gate's window has been full once.
        """
        k = t.shape[0]
        if k == 0:
            return _empty_ticks()
        mx, my, mz = m_rows
        with np.errstate(invalid="ignore", over="ignore"):
            norm = np.sqrt(mx * mx + my * my + mz * mz)  # eq. 13 on the filtered sample, before any prediction
            finite = np.isfinite(mx) & np.isfinite(my) & np.isfinite(mz)
            # tilt.validity_reason as codes (tests/test_pipeline.py compares): strict bounds, nonfinite first
            code = (norm <= 1.0 - self._delta_u).astype(np.int8) * _CODE_NORM_LOW
            code += (norm >= 1.0 + self._delta_u).astype(np.int8) * _CODE_NORM_HIGH
        code[~finite] = _CODE_NONFINITE
        first = self._last_tick_ns is None
        previous_tick = np.concatenate([[t[0] if first else self._last_tick_ns], t[:-1]])
        # A tick's window is the samples after the previous tick up to and including its own
        # (for the very first tick: just its own sample).
        window_start = previous_tick.copy()
        if first:
            window_start[0] = t[0] - 1
        code[(t - last_clip < self._clip_holdoff_ns) & (code != _CODE_NONFINITE)] = _CODE_CLIPPED
        raw_nonfinite = last_nonfinite > window_start
        code[raw_nonfinite] = _CODE_NONFINITE
        if self._airborne and self.config.validity.airborne == "reject":  # pipeline.c tick_reason: airborne first
            code[:] = _CODE_AIRBORNE
        # pipeline.c motion_gate_reason: nonfinite > starting (no filtered sample) > clipped > eq. 13 >
        # starting (the gate's window not yet full) > moving
        motion_deg, started, filled = gate
        code[~raw_nonfinite & ~started] = _CODE_STARTING
        if self.config.validity.motion_gate:
            open_ = code == _CODE_VALID
            code[open_ & ~filled] = _CODE_STARTING
            with np.errstate(invalid="ignore"):
                code[open_ & filled & ~self._gate.steady(motion_deg)] = _CODE_MOVING
        reason = _REASON_OF_CODE[code]
        valid = code == _CODE_VALID

        dt_s = (t - previous_tick) / 1e9
        rates = self._rates.update(dt_s, m_rows.T, valid)
        f = self.config.filter
        if f.lag_compensation:
            tau = self._prediction_delay_s(delay_s) * self._valid_long_enough(valid, t)
            m_rows = _predict_rows(m_rows, self._smoothed_rates(rates), tau, f.lag_limit_deg, f.lag_deadband_deg_s)
        pitch_deg, roll_deg, mav_roll, mav_pitch, quaternion = tilt.tick_angles(m_rows)
        self._last_tick_ns = int(t[-1])

        counts = np.bincount(code, minlength=len(_REASON_OF_CODE))
        if counts[_CODE_VALID]:
            last = int(np.flatnonzero(valid)[-1])
            self.last_valid_tick = (float(pitch_deg[last]), float(roll_deg[last]))
        c = self.counters
        c.ticks += k
        c.valid += int(counts[_CODE_VALID])
        for index in np.flatnonzero(counts[1:]).tolist():
            c.rejected[_REASON_OF_CODE[index + 1]] += int(counts[index + 1])
        return TickBatch(
            t_mono_ns=t.copy(),
            m_tilt=m_rows.T,
            pitch_deg=pitch_deg,
            roll_deg=roll_deg,
            mav_roll_rad=mav_roll,
            mav_pitch_rad=mav_pitch,
            quaternion=quaternion,
            rate_frd_rad_s=rates,
            norm=norm,
            valid=valid,
            reason=reason,
            motion_deg=motion_deg,
        )


def _gate_settings(config: Config) -> MotionGateSettings:
    v = config.validity
    return MotionGateSettings(enabled=v.motion_gate, window_s=v.motion_window_s, max_deg=v.motion_max_deg)


def predict_forward(
    m_tilt: np.ndarray,
    rate_frd_rad_s: np.ndarray,
    delay_s: np.ndarray,
    limit_deg: float,
    deadband_deg_s: float = 0.0,
) -> np.ndarray:
    """Lag compensation: m turned forward by the body rate over the filter delay, at most limit_deg.

    dm/dt = -omega x m = m x omega (tilt.perpendicular_rate), so over a delay tau the gravity
    direction moves by theta = |omega| tau about -omega_hat: m cos theta + (m x omega_hat) sin theta
    (Rodrigues, omega perpendicular to m), which keeps |m|. (K, 3) rows; omega in FRD, rad/s.
    Below ``deadband_deg_s`` w0 the rate is taken as noise: |omega| is shrunk to
    |omega| (1 - (w0 / |omega|)^2), zero at and below w0 (a soft threshold, ~4 % less at 5 w0).
    """
    m = np.asarray(m_tilt, dtype=np.float64)
    rows = np.ascontiguousarray(np.atleast_2d(m).T)
    rates = np.atleast_2d(np.asarray(rate_frd_rad_s, dtype=np.float64))
    out = _predict_rows(rows, rates, np.atleast_1d(np.asarray(delay_s, dtype=np.float64)), limit_deg, deadband_deg_s)
    return out.T.reshape(m.shape)


def _predict_rows(
    m_rows: np.ndarray, rate_frd_rad_s: np.ndarray, delay_s: np.ndarray, limit_deg: float, deadband_deg_s: float
) -> np.ndarray:
    """predict_forward's rotation on (3, K) rows of m (the pipeline's tick layout; rates (K, 3) FRD)."""
    wx, wy, wz = rate_frd_rad_s[:, 0], -rate_frd_rad_s[:, 1], -rate_frd_rad_s[:, 2]  # tilt_to_frd
    speed = np.sqrt(wx * wx + wy * wy + wz * wz)
    w0 = np.radians(deadband_deg_s)
    if w0 > 0:
        above = speed > w0
        shrunk = np.where(above, speed - w0 * w0 / np.where(above, speed, 1.0), 0.0)
    else:
        shrunk = speed
    theta = np.minimum(shrunk * np.asarray(delay_s, dtype=np.float64), np.radians(limit_deg))
    safe = np.where(speed > 0, speed, 1.0)
    ax, ay, az = wx / safe, wy / safe, wz / safe
    mx, my, mz = m_rows
    cos, sin = np.cos(theta), np.sin(theta)
    out = np.empty_like(m_rows)
    np.add(mx * cos, (my * az - mz * ay) * sin, out=out[0])
    np.add(my * cos, (mz * ax - mx * az) * sin, out=out[1])
    np.add(mz * cos, (mx * ay - my * ax) * sin, out=out[2])
    return out


def _make_filter(config: Config, sample_rate_hz: float) -> LowPass | TrackedFilter:
    """The fixed low-pass (SPEC §6 as it was), or the tracked filter when notches or the adaptive cutoff are on."""
    if config.filter.adaptive:
        return TrackedFilter(config.filter, sample_rate_hz)
    return LowPass(config.filter, sample_rate_hz)


def _filter_delay_s(f: LowPass | TrackedFilter) -> float:
    if isinstance(f, TrackedFilter):
        return f.delay_s
    return group_delay_dc_s(f.settings, f.sample_rate_hz)


def _longest_delay_s(config: Config, sample_rate_hz: float) -> float:
    """The low-pass's delay at its lowest cutoff (the adaptive floor): how long a clipped sample lingers."""
    f = config.filter
    lowest = min(f.cutoff_hz, f.cutoff_floor_hz) if f.adaptive_cutoff else f.cutoff_hz
    return group_delay_dc_s(dataclasses.replace(f, cutoff_hz=lowest), sample_rate_hz)


def _filter_structure(f: FilterSettings) -> tuple:
    """The settings that shape the tracked filter's state (a change of any rebuilds it)."""
    return (f.notch, f.adaptive_cutoff, f.order, f.notch_peaks, f.notch_harmonics, f.fft_length)


def _empty_ticks() -> TickBatch:
    z = np.zeros(0)
    return TickBatch(
        t_mono_ns=np.zeros(0, dtype=np.int64),
        m_tilt=np.zeros((0, 3)),
        pitch_deg=z,
        roll_deg=z,
        mav_roll_rad=z,
        mav_pitch_rad=z,
        quaternion=np.zeros((0, 4)),
        rate_frd_rad_s=np.zeros((0, 3)),
        norm=z,
        valid=np.zeros(0, dtype=bool),
        reason=np.zeros(0, dtype=object),
    )
