"""docs/design.md §6: driver samples -> eq. 8 -> mount + trim -> low-pass -> ticks -> eq. 13 -> angles.

``Pipeline.process(block)`` takes a SampleBlock (any length, any split of the stream) and returns
a BlockResult with the output ticks that fell in it. No I/O. The work per sample and per tick is
the compiled kernel's (tiltlink/core/pipeline.c), called once per block (and once more after each
analysis of the tracked filter); this class designs the coefficients and owns the kernel's state.
Splitting a stream into blocks differently gives the same ticks, bit for bit.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from tiltlink.calibration import CalibrationModel
from tiltlink.config import Config, mount_matrix
from tiltlink.core import tilt
from tiltlink.core._kernel import ffi, lib
from tiltlink.core.design import butterworth_sos, first_order_alpha, group_delay_dc_s, longest_delay_s, sosfilt_zi
from tiltlink.core.fusion import kernel_settings as fusion_settings
from tiltlink.core.ticks import REASON_OF_CODE, empty_ticks, tick_batch
from tiltlink.core.tracking import FilterTracking, filter_structure
from tiltlink.core.vibration import VIBE_FLOOR_HZ, VIBE_SMOOTH_HZ, VibrationReport
from tiltlink.samples import BlockResult, SampleBlock, TickBatch

_PREDICTION_DELAY_TAU_S = 0.2  # lag compensation follows a change of filter delay with this time constant
_MAX_SECTIONS = 40  # kernel.h tl_cascade_settings.sos's rows
# Start-up (issue 16): a fresh pipeline's filter starts settled on the per-axis median of its first
# _START_SAMPLES finite samples, not on the first one alone (a cut line's tail read at open, a glitch).
_START_SAMPLES = 5
_TICK_FLOATS, _REASONS = lib.TL_TICK_FLOATS, lib.TL_REASONS  # kernel.h's sizes, looked up once
_NO_ROWS = np.zeros((0, 3))  # an empty block's samples (shared, read-only)
_NO_ROWS.flags.writeable = False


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
        self.sample_rate_hz = fs = float(sample_rate_hz)
        self._state = s = ffi.new("tl_pipeline *")
        self._out = ffi.new("tl_output *")
        self._block = ffi.new("tl_block *")
        # What the kernel's tl_block and tl_output point to besides the samples, kept alive while it does; process()
        # sets each only when it differs from the last block's
        self._kept_temp: np.ndarray | None = None
        self._kept_gyro: np.ndarray | None = None
        self._kept_filter_input: np.ndarray | None = None
        self._kept_range: tuple[list[float], list[float]] | None = None
        lib.tl_pipeline_reset(s)
        s.start_samples = _START_SAMPLES
        s.calibration = CalibrationModel.from_settings(config.calibration).kernel_struct()[0]
        mount = config.mount
        self._rotation = tilt.mount_rotation(mount_matrix(mount.axes), mount.trim_roll_deg, mount.trim_pitch_deg)
        _set_matrix(s.mount, self._rotation)
        s.rates.settings.process_var = config.rates.process_noise**2
        s.rates.settings.measurement_var = config.rates.measurement_noise**2
        for vibe in (s.vibe, s.notched_vibe):
            vibe.settings.floor_alpha = first_order_alpha(VIBE_FLOOR_HZ, fs)
            vibe.settings.smooth_alpha = first_order_alpha(VIBE_SMOOTH_HZ, fs)
        self._tracking: FilterTracking | None = None
        self._new_filter(config)
        # Vibration report (issue 8): VIBE of the unfiltered samples; with the tracked filter, or on request.
        s.vibe.enabled = bool(config.filter.adaptive)
        self.counters = PipelineCounters()
        self.epoch_ns: int | None = epoch_ns  # time of the first sample: tick grid origin, time_boot 0
        s.ticks.origin_ns = epoch_ns or 0  # the tick grid: epoch_ns, or the last tick before an output-rate change
        s.ticks.period_ns = round(1e9 / config.output.rate_hz)
        self._airborne = False  # the autopilot says the vehicle flies (set_airborne)
        self._set_tick_settings(config)
        # Gyro fusion (docs/design.md §8): blocks with gyro samples, unless [gyro] use = "off"
        self._use_gyro = config.gyro.use == "auto"
        s.fusion.settings = fusion_settings(config.gyro, self._rotation)[0]
        lib.tl_fusion_reset(ffi.addressof(s.fusion))
        self._motion_ring = None  # the motion gate's ring: memory the kernel's tl_motion points into
        self._set_motion_gate(config)

    # ------------------------------------------------------------------ streaming

    def process(self, block: SampleBlock) -> BlockResult:
        n = block.t_mono_ns.shape[0]
        self.counters.samples += n
        if n == 0:
            return BlockResult(block, _NO_ROWS, _NO_ROWS, empty_ticks())
        s, b, out = self._state, self._block, self._out
        t = block.t_mono_ns
        if self.epoch_ns is None:
            self.epoch_ns = int(t[0])
            s.ticks.origin_ns = self.epoch_ns
        t_c = ffi.from_buffer("int64_t[]", t)
        k_max = lib.tl_pipeline_tick_bound(s, t_c, n)
        # One buffer for the kernel's float outputs: m_tilt, filtered, the tick rows, the ticks' motion_deg
        rows_at, motion_at = 6 * n, 6 * n + k_max * _TICK_FLOATS
        floats = np.empty(motion_at + k_max)
        m_tilt, filtered = floats[: 3 * n].reshape(n, 3), floats[3 * n : rows_at].reshape(n, 3)
        tick_float, tick_motion = floats[rows_at:motion_at].reshape(k_max, _TICK_FLOATS), floats[motion_at:]
        tick_t, tick_code = np.empty(k_max, np.int64), np.empty(k_max, np.int8)
        u = np.ascontiguousarray(block.accel_raw)  # alive until the kernel is done with it
        b.n, b.t_mono_ns, b.accel_raw = n, t_c, ffi.from_buffer("double[]", u)
        # The block's other inputs, set when they differ from the last block's (the usual block: none do)
        if block.temp_c is not None or self._kept_temp is not None:
            temp = None if block.temp_c is None else np.ascontiguousarray(block.temp_c)
            b.temp_c = ffi.NULL if temp is None else ffi.from_buffer("double[]", temp)
            self._kept_temp = temp
        gyro = block.gyro_rad_s if self._use_gyro else None
        if gyro is not None or self._kept_gyro is not None:
            gyro = None if gyro is None else np.ascontiguousarray(gyro)
            b.gyro_rad_s = ffi.NULL if gyro is None else ffi.from_buffer("double[]", gyro)
            self._kept_gyro = gyro
        limits = (block.range_low.tolist(), block.range_high.tolist())
        if limits != self._kept_range:
            b.range_low, b.range_high = self._kept_range = limits
        tracker = self._tracking.tracker if self._tracking is not None else None
        filter_input = np.empty((n, 3)) if tracker is not None else None
        if filter_input is not None or self._kept_filter_input is not None:
            out.filter_input = ffi.NULL if filter_input is None else ffi.from_buffer("double[]", filter_input)
            self._kept_filter_input = filter_input
        out.m_tilt = floats_c = ffi.from_buffer("double[]", floats)
        out.filtered, out.tick_float, out.tick_motion_deg = floats_c + 3 * n, floats_c + rows_at, floats_c + motion_at
        out.tick_t_ns, out.tick_reason = ffi.from_buffer("int64_t[]", tick_t), ffi.from_buffer("int8_t[]", tick_code)
        out.max_ticks = k_max
        fed = 0
        lib.tl_pipeline_process(s, b, 0, out)
        while out.analysis_due:
            if filter_input is not None:
                fed = self._feed_tracker(filter_input, fed)
            self._analyse_level()
            lib.tl_pipeline_process(s, b, out.consumed, out)
        if filter_input is not None:
            self._feed_tracker(filter_input, fed)
        ticks = self._tick_batch(tick_t, tick_code, tick_float, tick_motion)
        return BlockResult(block, m_tilt, filtered, ticks)

    def _tick_batch(
        self, tick_t: np.ndarray, tick_code: np.ndarray, tick_float: np.ndarray, tick_motion: np.ndarray
    ) -> TickBatch:
        """The block's ticks, counted by reason."""
        out, c = self._out, self.counters
        k = out.ticks
        if k == 0:
            return empty_ticks()
        c.ticks += k
        counts = out.reason_count
        valid = counts[0]
        c.valid += valid
        if valid != k:  # some rejected: by reason
            for code, count in enumerate(ffi.unpack(counts, _REASONS)[1:], start=1):
                if count:
                    c.rejected[REASON_OF_CODE[code]] += count
        return tick_batch(tick_t, tick_code, tick_float, tick_motion, k)

    def _feed_tracker(self, filter_input: np.ndarray, fed: int) -> int:
        """The filter input since ``fed`` to the peak tracker; new notches go to the kernel."""
        end = self._out.filter_inputs
        if end > fed:
            sos = self._tracking.feed(filter_input[fed:end])
            if sos is not None:
                lib.tl_cascade_change(ffi.addressof(self._state.notch), _cascade_settings(sos))
                self._tracking.changed()
                self._state.delay_s = self._tracking.delay_s
        return end

    def _analyse_level(self) -> None:
        """At an analysis: the adaptive cutoff from the notched signal's VIBE level."""
        level = np.array(list(self._state.notched_vibe.level_m_s2))
        sos = self._tracking.analyse_level(level)
        if sos is not None:
            lib.tl_cascade_change(ffi.addressof(self._state.lowpass), _cascade_settings(sos))
            self._tracking.changed()
            self._state.delay_s = self._tracking.delay_s

    def set_airborne(self, airborne: bool) -> None:
        """From the next sample on: the vehicle flies (the autopilot's word), so accel-only ticks are
        rejected as ``airborne`` unless [validity] airborne = "ignore"; fused (gyro) ticks are exempt."""
        airborne = bool(airborne)
        if airborne != self._airborne:  # the kernel's flag follows _airborne and the config (_set_tick_settings)
            self._airborne = airborne
            self._state.ticks.airborne = int(airborne and self.config.validity.airborne == "reject")

    # ------------------------------------------------------------------ state and diagnostics

    @property
    def tick_period_ns(self) -> int:
        return int(self._state.ticks.period_ns)

    @property
    def group_delay_s(self) -> float:
        """The filter chain's group delay at DC in use, s."""
        return float(self._state.delay_s)

    @property
    def last_valid_tick(self) -> tuple[float, float] | None:
        """(pitch_deg, roll_deg) of the last valid tick, for status."""
        s = self._state
        return (float(s.last_valid_pitch_deg), float(s.last_valid_roll_deg)) if s.have_last_valid else None

    @property
    def clip_count(self) -> np.ndarray:
        """(3,) samples at or beyond the rails, per sensor axis."""
        return np.array(list(self._state.clip_count), dtype=np.int64)

    @property
    def clip_total(self) -> int:
        """Samples with any axis at or beyond the rails."""
        return int(self._state.clip_total)

    def next_tick_ns(self) -> int | None:
        """The sample time from which on the next output tick is taken (None before the first sample).

        The first sample at or after it becomes the next tick (``process`` puts a tick on the first
        sample of each new tick period), so a read that ends there sends the tick without waiting.
        """
        if self.epoch_ns is None:
            return None
        ticks = self._state.ticks
        return int(ticks.origin_ns + (self._state.last_tick_index + 1) * ticks.period_ns)

    def enable_vibration_report(self) -> None:
        """Computes the VIBE level from the next sample on also with the fixed low-pass (some CPU per sample)."""
        vibe = self._state.vibe
        if not vibe.enabled:
            lib.tl_vibe_reset(ffi.addressof(vibe))
            vibe.enabled = 1

    def vibration_report(self) -> VibrationReport:
        """Vibration level, tracked lines and clip counts after the last sample (issue 8)."""
        s, tracking = self._state, self._tracking
        peaks = self.config.filter.notch_peaks
        return VibrationReport(
            level_m_s2=np.array(list(s.vibe.level_m_s2)) if s.vibe.enabled else np.full(3, np.nan),
            freq_hz=tracking.lines_hz if tracking is not None else np.full(peaks, np.nan),
            amplitude_g=tracking.lines_amplitude_g if tracking is not None else np.zeros(peaks),
            clip_count=self.clip_count,
            clip_total=self.clip_total,
            cutoff_hz=float(tracking.cutoff_hz if tracking is not None else self.config.filter.cutoff_hz),
            delay_s=self.group_delay_s,
        )

    # ------------------------------------------------------------------ configuration

    def reconfigure(self, config: Config) -> None:
        """Applies run-time changes (MAVLink parameters) without a restart and without a jump in the output.

        Changes to [filter] (cutoff, order, notches, adaptive cutoff, lag compensation),
        [calibration].delta_u, [output].rate_hz, [validity] and the [mount] trim take effect from the next
        sample. The filter state is carried across: a new fixed low-pass starts settled on the
        last output; the tracked filter's changes carry each section's history; a new trim rotates
        every state with the samples, so the output moves by exactly the trim change. A new output
        rate starts a new tick grid at the last tick. New [gyro] settings apply to the fused state as
        it is (a change of ``use`` starts it afresh). Other settings (calibration constants, mount
        axes, rates, the initial gyro bias) are taken as they were at start.
        """
        config.check_sample_rate(self.sample_rate_hz)
        old, s = self.config, self._state
        mount = config.mount
        if (mount.trim_roll_deg, mount.trim_pitch_deg) != (old.mount.trim_roll_deg, old.mount.trim_pitch_deg):
            rotation = tilt.mount_rotation(mount_matrix(old.mount.axes), mount.trim_roll_deg, mount.trim_pitch_deg)
            change = np.ascontiguousarray(rotation @ self._rotation.T)
            lib.tl_pipeline_transform(s, ffi.from_buffer("double[]", change))
            if self._tracking is not None and self._tracking.tracker is not None:
                self._tracking.tracker.transform_buffer(change)
            self._rotation = rotation
            _set_matrix(s.mount, rotation)
        f, old_f = config.filter, old.filter
        if f != old_f:
            if not f.adaptive and self._tracking is None:  # the fixed low-pass, retuned
                s.lowpass.settings = _cascade_settings(butterworth_sos(f, self.sample_rate_hz))[0]
                if s.lowpass.started:
                    lib.tl_cascade_start_settled(ffi.addressof(s.lowpass), list(s.lowpass.y_last))
                s.delay_s = group_delay_dc_s(f, self.sample_rate_hz)
            elif filter_structure(f) != filter_structure(old_f) or not f.adaptive:
                last = list(s.lowpass.y_last) if s.lowpass.started else None
                self._new_filter(config)
                if last is not None:  # a different kind of filter: it starts settled on the last output
                    lib.tl_cascade_start_settled(ffi.addressof(s.notch), last)
                    lib.tl_cascade_start_settled(ffi.addressof(s.lowpass), last)
                if f.adaptive and not s.vibe.enabled:
                    self.enable_vibration_report()
            else:
                notch, lowpass = self._tracking.retune(f)
                lib.tl_cascade_change(ffi.addressof(s.notch), _cascade_settings(notch))
                if lowpass is not None:
                    lib.tl_cascade_change(ffi.addressof(s.lowpass), _cascade_settings(lowpass))
                s.delay_s = self._tracking.delay_s
        if config.output.rate_hz != old.output.rate_hz:
            s.ticks.period_ns = round(1e9 / config.output.rate_hz)
            if s.have_last_tick:
                s.ticks.origin_ns = s.last_tick_ns
                s.last_tick_index = 0
        if config.gyro != old.gyro:  # the fused estimator's new settings on its state; a new use starts it afresh
            s.fusion.settings = fusion_settings(config.gyro, self._rotation)[0]
            if config.gyro.use != old.gyro.use:
                self._use_gyro = config.gyro.use == "auto"
                lib.tl_fusion_reset(ffi.addressof(s.fusion))
        self.config = config
        self._set_tick_settings(config)
        self._set_motion_gate(config)

    def _new_filter(self, config: Config) -> None:
        """The fixed low-pass, or the tracked filter when notches or the adaptive cutoff are on; not started."""
        s, f, fs = self._state, config.filter, self.sample_rate_hz
        lib.tl_cascade_reset(ffi.addressof(s.notch))
        lib.tl_cascade_reset(ffi.addressof(s.lowpass))
        lib.tl_vibe_reset(ffi.addressof(s.notched_vibe))
        s.filter_samples = 0
        if f.adaptive:
            self._tracking = tracking = FilterTracking(f, fs)
            s.notch.settings = _cascade_settings(tracking.notch_sos)[0]
            s.lowpass.settings = _cascade_settings(tracking.lowpass_sos)[0]
            s.notched_vibe.enabled = bool(f.adaptive_cutoff)
            s.analysis_hop, s.analysis_first = tracking.hop, tracking.first_analysis
            s.delay_s = tracking.delay_s
        else:
            self._tracking = None
            s.notch.settings.sections = 0
            s.lowpass.settings = _cascade_settings(butterworth_sos(f, fs))[0]
            s.notched_vibe.enabled = 0
            s.analysis_hop = s.analysis_first = 0
            s.delay_s = group_delay_dc_s(f, fs)

    def _set_motion_gate(self, config: Config) -> None:
        """[validity]: the motion gate's settings; a new window keeps the samples the gate holds (filters.c)."""
        g, v = self._state.motion, config.validity
        window = max(1, round(v.motion_window_s * self.sample_rate_hz))
        g.settings.enabled = bool(v.motion_gate)
        g.settings.max_deg = v.motion_max_deg
        if self._motion_ring is None:  # a new pipeline
            self._motion_ring = ffi.new("double[]", 3 * window)
            g.ring, g.capacity, g.settings.window = self._motion_ring, window, window
            lib.tl_motion_reset(ffi.addressof(g))
        elif window != g.settings.window:
            old_ring = self._motion_ring  # alive until the kernel has copied from it
            if window > g.capacity:
                self._motion_ring = ffi.new("double[]", 3 * window)
            lib.tl_motion_resize(ffi.addressof(g), self._motion_ring, len(self._motion_ring) // 3, window)
            del old_ring

    def _set_tick_settings(self, config: Config) -> None:
        """eq. 13's delta_u, the clip holdoff and lag compensation (they follow the tick period)."""
        s, f = self._state, config.filter
        period_ns = s.ticks.period_ns
        s.ticks.delta_u = config.calibration.delta_u
        s.ticks.airborne = int(self._airborne and config.validity.airborne == "reject")
        # After a clipped sample the filter output is wrong for about its settling time.
        s.ticks.clip_holdoff_ns = period_ns + round(2e9 * longest_delay_s(f, self.sample_rate_hz))
        s.lag.enabled = bool(f.lag_compensation)
        s.lag.limit_rad = math.radians(f.lag_limit_deg)
        s.lag.deadband_rad_s = math.radians(f.lag_deadband_deg_s)
        s.lag.settle_ns = round(f.lag_settle_s * 1e9)
        dt = period_ns / 1e9  # the followers over ticks: alpha = dt / (dt + tau)
        s.delay_follower.alpha = dt / (dt + _PREDICTION_DELAY_TAU_S)
        fc = f.lag_rate_smoothing_hz
        s.rate_follower.alpha = dt / (dt + 1.0 / (2 * np.pi * fc)) if fc > 0 else 0.0


def _set_matrix(target: object, matrix: np.ndarray) -> None:
    for i in range(3):
        target[i] = [float(v) for v in matrix[i]]


def _cascade_settings(sos: np.ndarray) -> object:
    """A tl_cascade_settings for second-order sections (K, 6), with their settled state."""
    sos = np.ascontiguousarray(sos, dtype=np.float64).reshape(-1, 6)
    k = sos.shape[0]
    if k > _MAX_SECTIONS:
        raise ValueError(f"filter: {k} sections, the kernel takes at most {_MAX_SECTIONS}")
    settings = ffi.new("tl_cascade_settings *")
    settings.sections = k
    if k:
        ffi.memmove(settings.sos, sos, sos.nbytes)
        zi = np.ascontiguousarray(sosfilt_zi(sos))
        ffi.memmove(settings.zi_unit, zi, zi.nbytes)
    return settings


__all__ = [
    "Pipeline",
    "PipelineCounters",
]
