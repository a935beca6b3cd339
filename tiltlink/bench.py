"""`tiltlink bench`: accuracy against two baselines, cost, and the filter design, in one report.

Accuracy (seeded sim scenarios; every estimator sees the same samples, scored at the same ticks
against the sim's truth):

* **tiltlink**: the pipeline, published (valid) ticks only;
* **baseline (a)**: raw per-sample tilt, ``ahrs.filters.Tilt`` on the eq. 8 normalised sample the
  tick is taken at; every tick published;
* **baseline (b)**: the obvious script: a 2nd-order 5 Hz Butterworth (``scipy.signal.butter`` +
  ``lfilter``, zero initial state) on the normalised samples, roll/pitch by atan2, published when
  the filtered |a| is within ±5 % of 1 g.

The error of a tick is the angle between the estimated and the true gravity direction (degrees),
which needs no convention for roll near pitch ±90° and no angle wrapping.

Filter configurations (issue 8): the same samples also go through the pipeline with each of
``CONFIGURATIONS`` (fixed 5 Hz, with lag compensation, tracked notches, adaptive cutoff), scored
the same way, with the lag (mean error along the motion), the chain's delay and the vibration it
removed (its delay-vs-attenuation point), and each one's throughput; the defaults should be the
best of those that keep the fixed filter's throughput (a target).

Cost: pipeline throughput in memory against ``ahrs.filters.Tilt`` on the same samples (medians of
repeated runs in the same process, as ratios); ``tiltlink replay`` wall time; ``tiltlink run`` as a
child process (CPU from /proc/<pid>/stat over the steady part of the run, peak RSS from wait4,
read-to-MAVLink latency from the run's ``--latency-out`` probe); the filter design table.

matplotlib (Agg) and ahrs are imported here only, lazily: they are the ``bench`` extra.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from scipy import signal

from tiltlink import tilt
from tiltlink.config import Config, FilterSettings, config_from_dict, mount_matrix
from tiltlink.core.design import butterworth_sos, group_delay_dc_sos_s
from tiltlink.pipeline import Pipeline
from tiltlink.samples import SampleBlock

FALSE_ACCEPT_DEG = 2.0  # a published tick further off than this is a false accept
BASELINE_GATE = 0.05  # baseline (b): |a| within 1 +/- 5 %
BASELINE_CUTOFF_HZ = 5.0
BASELINE_ORDER = 2
ESTIMATORS = ("tiltlink", "ahrs Tilt (a)", "script (b)")
_WIDE_PART = {"range_g": 8.0, "gain": (0.18, 0.178, 0.182)}  # a ±8 g part for 3 g RMS vibration (fits the 3 V ADC)


# ----------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class Plan:
    """How long each part runs. ``quick``: a structure check for CI, not figures to quote."""

    quick: bool
    scale_s: float  # accuracy scenario length multiplier
    throughput_samples: int
    throughput_repeats: int
    replay_samples: int
    replay_repeats: int
    stream_s: float
    stream_warmup_s: float
    stream_rates_hz: tuple[float, ...]
    stream_block_variants: tuple[tuple[float, float, bool], ...]  # (rate Hz, [sensor] block_s, align_reads), Rerun on

    @classmethod
    def make(cls, quick: bool) -> Plan:
        if quick:
            return cls(True, 0.1, 1_000_000, 3, 100_000, 1, 3.0, 1.0, (1000.0, 3200.0), ())
        variants = ((1000.0, 0.01, False), (3200.0, 0.01, False))  # the loop before aligned reads: 100 wake-ups/s
        return cls(False, 1.0, 10_000_000, 5, 1_000_000, 3, 60.0, 5.0, (400.0, 1000.0, 3200.0), variants)


# ----------------------------------------------------------------------------- accuracy


@dataclass(frozen=True)
class Scenario:
    key: str
    title: str
    sim: dict[str, Any]
    duration_s: float
    calibration: dict[str, Any] = field(default_factory=dict)
    settle_after_jump_s: float = 0.0  # skip ticks this soon after a segment start (static poses)


def scenarios(plan: Plan) -> tuple[list[Scenario], list[str]]:
    """The scenarios of the issue, and notes on the ones that cannot run."""
    quiet = {"vibration_rms_g": 0.0, "ext_accel": False}
    d = plan.scale_s
    out = [
        Scenario(
            "static",
            "1. static poses over the sphere (upside-down included), no vibration",
            {**quiet, "profile": "static", "hold_s": (4.0, 8.0)},
            300 * d,
            settle_after_jump_s=1.0,
        )
    ]
    for rate in (5.0, 30.0):
        for axis, name in (("x", "roll"), ("y", "pitch")):
            out.append(
                Scenario(
                    f"rotate_{int(rate)}_{axis}",
                    f"2. constant rotation {rate:g} °/s about {axis} ({name}), full turns",
                    {**quiet, "profile": "rotate", "rotation_axis": axis, "rotation_deg_s": (rate, rate)},
                    max(120 * d, 360.0 / rate * (1.0 if plan.quick else 2.0)),
                )
            )
    out.append(
        Scenario(
            "vibration_1g",
            "3. multicopter vibration 1 g RMS (80-250 Hz lines + harmonics), ±3.6 g part",
            {"ext_accel": False, "vibration_rms_g": 1.0},
            300 * d,
        )
    )
    out.append(
        Scenario(
            "vibration_3g",
            "3. multicopter vibration 3 g RMS, ±8 g part (0.18 V/g)",
            {"ext_accel": False, "vibration_rms_g": 3.0, **_WIDE_PART},
            300 * d,
            calibration={"gain": _WIDE_PART["gain"]},
        )
    )
    # Issue 8: moving lines with rotation. 1 kHz: at 400 Hz the 2nd and 3rd harmonics of a line
    # sweeping 80-250 Hz alias through DC on the way, which no estimator can remove.
    sweep = {
        "rate_hz": 1000.0,
        "ext_accel": False,
        "vibration_sweep_s": 20.0,
        "profile": "rotate",
        "rotation_axis": "x",
        "rotation_deg_s": (30.0, 30.0),
    }
    out.append(
        Scenario(
            "sweep_1g_rotate_30",
            "3+2. motor lines sweeping 80-250 Hz (20 s period, + harmonics) at 1 g RMS, 30 °/s roll, 1 kHz",
            {**sweep, "vibration_rms_g": 1.0},
            240 * d,
        )
    )
    out.append(
        Scenario(
            "sweep_3g_rotate_30",
            "3+2. motor lines sweeping 80-250 Hz at 3 g RMS, ±8 g part, 30 °/s roll, 1 kHz",
            {**sweep, "vibration_rms_g": 3.0, **_WIDE_PART},
            240 * d,
            calibration={"gain": _WIDE_PART["gain"]},
        )
    )
    push = {"ext_accel_g": (0.3, 0.3), "ext_accel_s": (0.5, 8.0), "ext_accel_every_s": 6.0}
    out.append(
        Scenario(
            "push_horizontal",
            "4. horizontal pushes 0.3 g, 0.5-8 s (1 g vibration, slow tour)",
            {**push, "ext_accel_direction": "horizontal"},
            300 * d,
        )
    )
    out.append(
        Scenario(
            "push_any",
            "4. pushes 0.3 g in random directions, 0.5-8 s (1 g vibration, slow tour)",
            {**push, "ext_accel_direction": "any"},
            300 * d,
        )
    )
    notes: list[str] = []
    temperature = _temperature_scenario(d)
    if temperature is None:
        notes.append("5. temperature drift: skipped, the calibration model has no temperature terms yet")
    else:
        out.append(temperature)
    return out, notes


def _temperature_scenario(d: float) -> Scenario | None:
    from tiltlink.config import CalibrationSettings, SimSettings

    sim_fields = {f.name for f in dataclasses.fields(SimSettings)}
    cal_fields = {f.name for f in dataclasses.fields(CalibrationSettings)}
    if not {"temp_start_c", "offset_temp_g", "report_temp"} <= sim_fields or "offset_temp_coeffs" not in cal_fields:
        return None
    gain = SimSettings().gain
    drift_g = (1.5e-3, -1.0e-3, 2.0e-3)  # zero-g drift, g/°C (MPU-6050 class)
    gain_drift = (2e-4, -1.5e-4, 1e-4)  # sensitivity drift, 1/°C
    duration = 600 * d
    sim = {
        "vibration_rms_g": 0.0,
        "ext_accel": False,
        "report_temp": True,
        "temp_start_c": 10.0,
        "temp_end_c": 40.0,
        "temp_ramp_s": duration,
        "temp_ref_c": 25.0,
        "offset_temp_g": drift_g,
        "gain_temp": gain_drift,
    }
    calibration = {
        "temp_ref_c": 25.0,
        "offset_temp_coeffs": tuple((b * c, 0.0, 0.0) for b, c in zip(gain, drift_g)),
        "gain_temp_coeffs": tuple((g, 0.0, 0.0) for g in gain_drift),
    }
    return Scenario(
        "temperature",
        "5. temperature ramp 10 → 40 °C (1-2 mg/°C zero-g drift); tiltlink calibrated with temperature terms, "
        "baselines use eq. 8 at 25 °C",
        sim,
        duration,
        calibration=calibration,
    )


@dataclass
class Scored:
    """One estimator in one scenario."""

    rms_deg: float
    p95_deg: float
    availability_pct: float
    false_accept_pct: float
    t_s: np.ndarray  # published, scored ticks
    error_deg: np.ndarray


@dataclass
class ConfigScored:
    """One [filter] configuration of tiltlink in one scenario (issue 8)."""

    scored: Scored
    lag_deg: float  # mean error along the direction of motion (behind: positive), ticks while turning > 1 °/s
    delay_ms: float  # the filter chain's group delay at DC, median over the run
    attenuation_db: float  # vibration (above 15 Hz) in over vibration out, NaN without vibration
    cutoff_hz: float  # low-pass cutoff, median over the run


@dataclass
class ScenarioResult:
    scenario: Scenario
    ticks: int
    scored: dict[str, Scored]
    configs: dict[str, ConfigScored] = field(default_factory=dict)


# [filter] configurations compared on every scenario (issue 8). Every switch is given, so that a
# configuration means the same whatever the defaults are.
_SWITCHES_OFF = {"notch": False, "adaptive_cutoff": False, "lag_compensation": False}
CONFIGURATIONS: dict[str, dict[str, Any]] = {
    "fixed 5 Hz": {**_SWITCHES_OFF, "cutoff_hz": 5.0, "order": 2},
    "fixed 5 Hz + lag comp.": {**_SWITCHES_OFF, "cutoff_hz": 5.0, "order": 2, "lag_compensation": True},
    "notch + 5 Hz + lag comp.": {
        **_SWITCHES_OFF,
        "notch": True,
        "cutoff_hz": 5.0,
        "order": 2,
        "lag_compensation": True,
    },
    "adaptive 5-20 Hz": {
        **_SWITCHES_OFF,
        "notch": True,
        "adaptive_cutoff": True,
        "order": 2,
        "cutoff_floor_hz": 5.0,
        "cutoff_ceiling_hz": 20.0,
    },
    "adaptive 5-10 Hz + lag comp.": {
        **_SWITCHES_OFF,
        "notch": True,
        "adaptive_cutoff": True,
        "order": 2,
        "cutoff_floor_hz": 5.0,
        "cutoff_ceiling_hz": 10.0,
        "lag_compensation": True,
    },
}
FIXED = "fixed 5 Hz"
ADAPTIVE = "adaptive 5-10 Hz + lag comp."  # the configuration the targets are about
VIBRATION_HIGHPASS_HZ = 15.0  # attenuation: vibration is what lies above this (rotation is far below)


def _config_for(scenario: Scenario) -> Config:
    data: dict[str, Any] = {"sensor": {"sim": {k: _toml_value(v) for k, v in scenario.sim.items()}}}
    if scenario.calibration:
        data["calibration"] = {k: _toml_value(v) for k, v in scenario.calibration.items()}
    return config_from_dict(data)


def _toml_value(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_toml_value(x) for x in v]
    return v


def run_scenario(scenario: Scenario) -> ScenarioResult:
    """Runs the pipeline and both baselines over the same seeded sim samples."""
    from tiltlink.drivers.sim import SimSensor

    config = _config_for(scenario)
    sim = SimSensor(config.sensor.sim, mount_axes=config.mount.axes, realtime=False, clock_ns=lambda: 0)
    sim.open()
    fs = sim.sample_rate_hz
    pipeline = Pipeline(config, fs)
    t_parts, u_parts, tick_parts, blocks = [], [], [], []
    remaining = int(round(scenario.duration_s * fs))
    chunk = int(10 * fs)
    while remaining > 0:
        block = sim.read(min(chunk, remaining) / fs)
        remaining -= len(block)
        result = pipeline.process(block)
        t_parts.append(block.t_mono_ns)
        u_parts.append(block.accel_raw)
        tick_parts.append(result.ticks)
        blocks.append(block)
    t_ns = np.concatenate(t_parts)
    u = np.concatenate(u_parts)
    tick_t = np.concatenate([k.t_mono_ns for k in tick_parts])
    tick_m = np.concatenate([k.m_tilt for k in tick_parts])
    tick_valid = np.concatenate([k.valid for k in tick_parts])
    at = np.searchsorted(t_ns, tick_t)
    t_s = tick_t / 1e9

    # The baselines read the same raw samples through plain eq. 8 and the mount (no temperature terms).
    rotation = tilt.mount_rotation(
        mount_matrix(config.mount.axes), config.mount.trim_roll_deg, config.mount.trim_pitch_deg
    )
    cal = config.calibration
    m_raw = tilt.to_tilt_frame(tilt.normalise(u, cal.offset, cal.gain), rotation)
    estimates = {
        "tiltlink": (tick_m, tick_valid),
        "ahrs Tilt (a)": (_ahrs_gravity(m_raw[at]), np.ones(len(at), dtype=bool)),
        "script (b)": _script_baseline(m_raw, fs, at),
    }

    truth = sim.truth_gravity_tilt(t_s)
    scored_mask = t_s >= 1.0  # every estimator's start-up
    if scenario.settle_after_jump_s > 0:
        scored_mask &= sim.time_in_segment_s(t_s) >= scenario.settle_after_jump_s
    scored = {name: _score(g_est, published, truth, scored_mask, t_s) for name, (g_est, published) in estimates.items()}
    configs = {
        name: _run_configuration(config, overrides, blocks, sim, truth, scored_mask, t_s)
        for name, overrides in CONFIGURATIONS.items()
    }
    return ScenarioResult(scenario, int(scored_mask.sum()), scored, configs)


def _score(g_est: np.ndarray, published: np.ndarray, truth: np.ndarray, mask: np.ndarray, t_s: np.ndarray) -> Scored:
    error = _angle_deg(g_est, truth)
    use = mask & published & np.isfinite(error)
    e = error[use]
    return Scored(
        rms_deg=float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
        p95_deg=float(np.percentile(e, 95)) if e.size else float("nan"),
        availability_pct=100.0 * use.sum() / max(1, mask.sum()),
        false_accept_pct=100.0 * float(np.mean(e > FALSE_ACCEPT_DEG)) if e.size else float("nan"),
        t_s=t_s[use],
        error_deg=e,
    )


def _run_configuration(
    config: Config,
    overrides: dict[str, Any],
    blocks: list[SampleBlock],
    sim: Any,
    truth: np.ndarray,
    mask: np.ndarray,
    t_s: np.ndarray,
) -> ConfigScored:
    """The pipeline with other [filter] settings over the same samples, scored like the main run."""
    config = dataclasses.replace(config, filter=dataclasses.replace(config.filter, **overrides))
    pipeline = Pipeline(config, sim.sample_rate_hz)
    tick_m, tick_valid, delays, cutoffs, m_in, m_out = [], [], [], [], [], []
    step = int(sim.sample_rate_hz)  # 1 s pieces: delay and cutoff sampled each second
    for block in blocks:
        for i in range(0, len(block), step):
            piece = SampleBlock(
                block.t_mono_ns[i : i + step],
                block.accel_raw[i : i + step],
                temp_c=None if block.temp_c is None else block.temp_c[i : i + step],
                range_low=block.range_low,
                range_high=block.range_high,
            )
            result = pipeline.process(piece)
            tick_m.append(result.ticks.m_tilt)
            tick_valid.append(result.ticks.valid)
            m_in.append(result.accel_tilt_g)
            m_out.append(result.filtered_tilt_g)
            report = pipeline.vibration_report()
            delays.append(report.delay_s)
            cutoffs.append(report.cutoff_hz)
    g_est = np.concatenate(tick_m)
    scored = _score(g_est, np.concatenate(tick_valid), truth, mask, t_s)
    return ConfigScored(
        scored=scored,
        lag_deg=_lag_deg(g_est, np.concatenate(tick_valid) & mask, truth, sim, t_s),
        delay_ms=1e3 * float(np.median(delays)),
        attenuation_db=_attenuation_db(np.concatenate(m_in), np.concatenate(m_out), sim),
        cutoff_hz=float(np.median(cutoffs)),
    )


def _lag_deg(g_est: np.ndarray, use: np.ndarray, truth: np.ndarray, sim: Any, t_s: np.ndarray) -> float:
    """Mean error along the direction the true gravity direction moves (deg; behind it: positive).

    Only ticks where the truth turns faster than 1 °/s count; NaN when there are none.
    """
    h = 0.01
    tangent = sim.truth_gravity_tilt(t_s + h) - sim.truth_gravity_tilt(np.maximum(t_s - h, 0.0))
    speed = np.linalg.norm(tangent, axis=1)
    moving = use & (speed / (2 * h) > np.radians(1.0)) & np.all(np.isfinite(g_est), axis=1)
    if not moving.any():
        return float("nan")
    unit = g_est[moving] / np.linalg.norm(g_est[moving], axis=1, keepdims=True)
    along = np.sum((unit - truth[moving]) * tangent[moving], axis=1) / speed[moving]
    return float(-np.degrees(np.mean(along)))


def _attenuation_db(m_in: np.ndarray, m_out: np.ndarray, sim: Any) -> float:
    """Vibration the filter removed: RMS above VIBRATION_HIGHPASS_HZ in, over out, dB (NaN when calm)."""
    if sim.settings.vibration_rms_g <= 0:
        return float("nan")
    sos = signal.butter(4, VIBRATION_HIGHPASS_HZ, btype="high", output="sos", fs=sim.sample_rate_hz)
    ok = np.all(np.isfinite(m_in), axis=1) & np.all(np.isfinite(m_out), axis=1)
    skip = int(sim.sample_rate_hz)  # start-up
    vib_in = signal.sosfiltfilt(sos, m_in[ok], axis=0)[skip:]
    vib_out = signal.sosfiltfilt(sos, m_out[ok], axis=0)[skip:]
    return float(20 * np.log10(np.sqrt(np.mean(vib_in**2)) / max(np.sqrt(np.mean(vib_out**2)), 1e-300)))


def _ahrs_gravity(m_tilt: np.ndarray) -> np.ndarray:
    """Baseline (a): ahrs.filters.Tilt per sample; its (roll, pitch) back to a gravity direction.

    ahrs's roll is SPEC §5's roll; its pitch is the negative of SPEC §5's (checked on known attitudes).
    """
    from ahrs.filters import Tilt

    angles = Tilt(acc=m_tilt, representation="angles").Q  # (N, 3) roll, pitch, yaw in radians
    return tilt.gravity_from_roll_pitch(angles[:, 0], -angles[:, 1])


def _script_baseline(m_tilt: np.ndarray, fs: float, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Baseline (b): butter(2, 5 Hz) + lfilter, atan2 roll and pitch, |a| within ±5 % of 1 g."""
    b, a = signal.butter(BASELINE_ORDER, BASELINE_CUTOFF_HZ, fs=fs)
    f = signal.lfilter(b, a, m_tilt, axis=0)[at]
    roll = np.arctan2(f[:, 1], f[:, 2])
    pitch = np.arctan2(f[:, 0], np.hypot(f[:, 1], f[:, 2]))
    norm = np.linalg.norm(f, axis=1)
    return tilt.gravity_from_roll_pitch(roll, pitch), np.abs(norm - 1.0) < BASELINE_GATE


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between the rows of a and b, degrees (atan2 of |cross| and dot: accurate near 0)."""
    with np.errstate(invalid="ignore"):
        cross = np.linalg.norm(np.cross(a, b), axis=1)
        dot = np.sum(a * b, axis=1)
        return np.degrees(np.arctan2(cross, dot))


# ----------------------------------------------------------------------------- throughput


@dataclass
class Throughput:
    samples: int
    block_samples: dict[int, float]  # block size -> median samples/s of the pipeline
    ahrs_quaternion: float  # median samples/s, ahrs.filters.Tilt default (quaternion) output
    ahrs_angles: float  # ... representation="angles"
    runs: dict[str, list[float]]
    # sensor rate Hz -> median samples/s of (tiltlink in blocks of 16384, ahrs quaternion, ahrs angles): the
    # same default settings at other sensor rates (more samples per 50 Hz tick), informational
    by_rate: dict[float, tuple[float, ...]] = field(default_factory=dict)


class _ThroughputCase:
    """The default settings on the default sim's samples at one sensor rate, and ahrs Tilt on the same samples."""

    def __init__(self, plan: Plan, rate_hz: float | None = None) -> None:
        from tiltlink.drivers.sim import SimSensor

        self.config = Config()
        settings = self.config.sensor.sim
        if rate_hz is not None:
            settings = dataclasses.replace(settings, rate_hz=rate_hz)
        self.base = min(plan.throughput_samples, 1_000_000)
        sim = SimSensor(settings, realtime=False, clock_ns=lambda: 0)
        sim.open()
        self.block = sim.samples(0, self.base)
        self.fs = sim.sample_rate_hz
        self.repeats = plan.throughput_samples // self.base
        rotation = tilt.mount_rotation(mount_matrix(self.config.mount.axes))
        cal = self.config.calibration
        self.m_tilt = tilt.to_tilt_frame(tilt.normalise(self.block.accel_raw, cal.offset, cal.gain), rotation)

    def pipeline(self, bsize: int) -> float:
        pipeline = Pipeline(self.config, self.fs)
        block, base = self.block, self.base
        u, t0 = block.accel_raw, block.t_mono_ns
        low, high = block.range_low, block.range_high
        period_ns = int(round(base * 1e9 / self.fs))
        start = time.perf_counter()
        for r in range(self.repeats):
            t = t0 + r * period_ns
            for i in range(0, base, bsize):
                pipeline.process(SampleBlock(t[i : i + bsize], u[i : i + bsize], range_low=low, range_high=high))
        return self.repeats * base / (time.perf_counter() - start)

    def ahrs(self, representation: str) -> float:
        from ahrs.filters import Tilt

        start = time.perf_counter()
        for _ in range(self.repeats):
            Tilt(acc=self.m_tilt, representation=representation)
        return self.repeats * self.base / (time.perf_counter() - start)


THROUGHPUT_RATES_HZ = (1000.0, 3200.0)  # other sensor rates in the throughput section (the default sim's is first)


def measure_throughput(plan: Plan, block_sizes: tuple[int, ...] = (4096, 16384)) -> Throughput:
    """Samples/s of Pipeline.process over ``plan.throughput_samples`` samples, and of ahrs Tilt on them.

    The default sim (400 Hz) in blocks of each size; then, in blocks of 16384, the same settings at
    THROUGHPUT_RATES_HZ (more samples per output tick, so less tick work per sample).
    """
    cases = {None: _ThroughputCase(plan), **{rate: _ThroughputCase(plan, rate) for rate in THROUGHPUT_RATES_HZ}}
    default = cases[None]
    runs: dict[str, list[float]] = {f"tiltlink/{b}": [] for b in block_sizes}
    runs["ahrs quaternion"] = []
    runs["ahrs angles"] = []
    for rate in THROUGHPUT_RATES_HZ:
        runs.update({f"{rate:g} Hz tiltlink": [], f"{rate:g} Hz ahrs quaternion": [], f"{rate:g} Hz ahrs angles": []})
    for _ in range(plan.throughput_repeats):  # interleaved, so load changes hit all alike
        for b in block_sizes:
            runs[f"tiltlink/{b}"].append(default.pipeline(b))
        runs["ahrs quaternion"].append(default.ahrs("quaternion"))
        runs["ahrs angles"].append(default.ahrs("angles"))
        for rate in THROUGHPUT_RATES_HZ:
            case = cases[rate]
            runs[f"{rate:g} Hz tiltlink"].append(case.pipeline(16384))
            runs[f"{rate:g} Hz ahrs quaternion"].append(case.ahrs("quaternion"))
            runs[f"{rate:g} Hz ahrs angles"].append(case.ahrs("angles"))
    med = {k: statistics.median(v) for k, v in runs.items()}
    by_rate: dict[float, tuple[float, ...]] = {}
    if 16384 in block_sizes:
        by_rate[default.fs] = (med["tiltlink/16384"], med["ahrs quaternion"], med["ahrs angles"])
    for rate in THROUGHPUT_RATES_HZ:
        by_rate[rate] = tuple(med[f"{rate:g} Hz {what}"] for what in ("tiltlink", "ahrs quaternion", "ahrs angles"))
    return Throughput(
        samples=default.repeats * default.base,
        block_samples={b: med[f"tiltlink/{b}"] for b in block_sizes},
        ahrs_quaternion=med["ahrs quaternion"],
        ahrs_angles=med["ahrs angles"],
        runs=runs,
        by_rate=by_rate,
    )


def measure_configuration_throughput(plan: Plan, block: int = 16384) -> dict[str, float]:
    """Median samples/s of Pipeline.process for each of CONFIGURATIONS on the default sim's samples.

    Interleaved runs in the same process, so the ratios to the fixed filter hold under load.
    """
    from tiltlink.drivers.sim import SimSensor

    config = Config()
    n = 1_000_000 if not plan.quick else 100_000
    sim = SimSensor(config.sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    samples = sim.samples(0, n)
    fs = sim.sample_rate_hz
    runs: dict[str, list[float]] = {name: [] for name in CONFIGURATIONS}
    for _ in range(3):
        for name, overrides in CONFIGURATIONS.items():
            pipeline = Pipeline(dataclasses.replace(config, filter=dataclasses.replace(config.filter, **overrides)), fs)
            start = time.perf_counter()
            for i in range(0, n, block):
                pipeline.process(
                    SampleBlock(
                        samples.t_mono_ns[i : i + block],
                        samples.accel_raw[i : i + block],
                        range_low=samples.range_low,
                        range_high=samples.range_high,
                    )
                )
            runs[name].append(n / (time.perf_counter() - start))
    return {name: statistics.median(v) for name, v in runs.items()}


# ----------------------------------------------------------------------------- replay


@dataclass
class ReplayCost:
    samples: int
    wall_s: list[float]
    ticks: int
    startup_s: float  # the same command on a 2-sample CSV: process start and imports

    @property
    def median_s(self) -> float:
        return statistics.median(self.wall_s)


def measure_replay(plan: Plan, work: Path) -> ReplayCost:
    """Wall time of ``tiltlink replay`` (a child process, start-up included) on a sim CSV."""
    from tiltlink.drivers.sim import SimSensor

    config = Config()
    sim = SimSensor(config.sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    block = sim.samples(0, plan.replay_samples)
    path = work / f"replay_{plan.replay_samples}.csv"
    data = np.column_stack([block.t_mono_ns / 1e9, block.accel_raw])
    with open(path, "w", encoding="utf-8") as f:
        f.write("time_s,x,y,z\n")
        np.savetxt(f, data, fmt=("%.6f", "%.6f", "%.6f", "%.6f"), delimiter=",")
    tiny = work / "replay_2.csv"
    with open(tiny, "w", encoding="utf-8") as f:
        f.write("time_s,x,y,z\n")
        np.savetxt(f, data[:2], fmt=("%.6f", "%.6f", "%.6f", "%.6f"), delimiter=",")
    out = work / "replay_out.csv"

    def wall(csv_path: Path) -> float:
        start = time.perf_counter()
        subprocess.run([_tiltlink_exe(), "replay", str(csv_path), "--out", str(out)], check=True, capture_output=True)
        return time.perf_counter() - start

    startup = statistics.median(wall(tiny) for _ in range(3))
    walls = [wall(path) for _ in range(plan.replay_repeats)]
    with open(out, encoding="utf-8") as f:
        ticks = sum(1 for _ in f) - 1
    return ReplayCost(plan.replay_samples, walls, ticks, startup)


def _tiltlink_exe() -> str:
    return str(Path(sys.executable).with_name("tiltlink"))


# ----------------------------------------------------------------------------- streaming


@dataclass
class StreamCost:
    rate_hz: float
    rerun: bool
    block_s: float
    aligned: bool  # [sensor] align_reads: each read ends on a tick's sample
    duration_s: float
    cpu_pct: float  # steady state: /proc utime+stime over wall, after the warm-up
    cpu_pct_lifetime: float  # whole process (start-up included), from wait4
    peak_rss_mb: float  # VmHWM shortly before the end of the run
    latency_ms: dict[str, float]  # processing: read done -> MAVLink sent
    age_ms: dict[str, float]  # newest tick's sample time -> sent (includes waiting for the rest of the block)
    attitude_bytes: int


def _default_loop(s: StreamCost) -> bool:
    """A run with the default [sensor] block_s and align_reads (the targets are judged on these)."""
    sensor = Config().sensor
    return s.block_s == sensor.block_s and s.aligned == sensor.align_reads


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, the OS's clock ticks) of a running process, from /proc/<pid>/stat."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)


@contextlib.contextmanager
def udp_reader() -> Iterator[tuple[int, list[int]]]:
    """A UDP socket on 127.0.0.1 read by a thread until the block ends: (its port, [bytes received so far])."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    received = [0]
    done = threading.Event()

    def drain() -> None:
        while not done.is_set():
            try:
                received[0] += len(sock.recv(65536))
            except TimeoutError:
                continue

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        yield sock.getsockname()[1], received
    finally:
        done.set()
        reader.join()
        sock.close()


def write_stream_config(
    work: Path, tag: str, rate_hz: float, rerun: bool, port: int, block_s: float, aligned: bool
) -> Path:
    """The streaming run's config: the sim at rate_hz, MAVLink to the local port, Rerun to a file in work or off."""
    path = work / f"stream_{tag}.toml"
    path.write_text(
        f"[sensor]\nblock_s = {block_s!r}\nalign_reads = {str(aligned).lower()}\n[sensor.sim]\nrate_hz = {rate_hz!r}\n"
        f'[mavlink]\nconnect = "udpout:127.0.0.1:{port}"\n'
        f'[rerun]\nsink = "{"file" if rerun else "off"}"\npath = "{(work / f"stream_{tag}.rrd").as_posix()}"\n',
        encoding="utf-8",
    )
    return path


def _proc_hwm_mb(pid: int) -> float:
    """Peak RSS (VmHWM) of a running process, MB. Not wait4's ru_maxrss: for a forked child that
    counts the parent's pages from before exec, i.e. the bench's own memory."""
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def measure_stream(
    plan: Plan, work: Path, rate_hz: float, rerun: bool, block_s: float | None = None, aligned: bool | None = None
) -> StreamCost:
    """``tiltlink run`` with the sim at rate_hz for plan.stream_s, MAVLink to a local UDP reader.

    block_s, aligned: [sensor] block_s and align_reads (None: the defaults).
    """
    block_s = Config().sensor.block_s if block_s is None else block_s
    aligned = Config().sensor.align_reads if aligned is None else aligned
    tag = f"{int(rate_hz)}_{'rerun' if rerun else 'norerun'}_{block_s:g}{'' if aligned else '_unaligned'}"
    with udp_reader() as (port, received):
        config_path = write_stream_config(work, tag, rate_hz, rerun, port, block_s, aligned)
        latency_path = work / f"latency_{tag}.npy"
        cmd = [_tiltlink_exe(), "run", "--config", str(config_path), "--duration", str(plan.stream_s)]
        cmd += ["--latency-out", str(latency_path)]
        start = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            time.sleep(plan.stream_warmup_s)
            cpu0, wall0 = process_cpu_s(proc.pid), time.monotonic()
            time.sleep(max(0.5, plan.stream_s - plan.stream_warmup_s - 0.5))
            cpu1, wall1 = process_cpu_s(proc.pid), time.monotonic()
            hwm_mb = _proc_hwm_mb(proc.pid)
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
        finally:
            if proc.returncode is None:
                proc.kill()
                proc.wait()
    wall = time.monotonic() - start
    if proc.returncode != 0:
        raise RuntimeError(f"tiltlink run exited with {proc.returncode}: {' '.join(cmd)}")
    rows = np.load(latency_path)
    processing_ms = (rows[:, 1] - rows[:, 0]) / 1e6
    age_ms = (rows[:, 1] - rows[:, 3]) / 1e6
    return StreamCost(
        rate_hz=rate_hz,
        rerun=rerun,
        block_s=block_s,
        aligned=aligned,
        duration_s=plan.stream_s,
        cpu_pct=100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        cpu_pct_lifetime=100.0 * (usage.ru_utime + usage.ru_stime) / wall,
        peak_rss_mb=hwm_mb,
        latency_ms=_percentiles(processing_ms),
        age_ms=_percentiles(age_ms),
        attitude_bytes=received[0],
    )


@dataclass
class StageCost:
    """In-process cost of each stage of the run loop at the streaming block size, % of one core."""

    rate_hz: float
    block_s: float
    sim_pct: float
    pipeline_pct: float
    mavlink_pct: float


def measure_stages(rate_hz: float, blocks: int = 2000) -> StageCost:
    """Median per-block time of sim.read, Pipeline.process and MavlinkOutput.send_ticks, times blocks/s.

    The sim stands in for a sensor driver; its cost (trajectory, vibration lines, noise) is not
    what a real driver pays, so the streaming CPU figure is shown with this split beside it.
    """
    from tiltlink.drivers.sim import SimSensor
    from tiltlink.mavlink_out import MavlinkOutput

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    config = config_from_dict(
        {"sensor": {"sim": {"rate_hz": rate_hz}}, "mavlink": {"connect": f"udpout:127.0.0.1:{sock.getsockname()[1]}"}}
    )
    block_s = config.sensor.block_s
    sim = SimSensor(config.sensor.sim, realtime=False)
    sim.open()
    pipeline = Pipeline(config, rate_hz)
    times = np.zeros((blocks, 3))
    with MavlinkOutput(config.mavlink) as mav:
        for i in range(blocks):
            t0 = time.perf_counter()
            block = sim.read(block_s)
            t1 = time.perf_counter()
            result = pipeline.process(block)
            t2 = time.perf_counter()
            mav.send_ticks(result.ticks, pipeline.epoch_ns)
            t3 = time.perf_counter()
            times[i] = (t1 - t0, t2 - t1, t3 - t2)
            try:
                while sock.recv(65536):
                    pass
            except BlockingIOError:
                pass
    sock.close()
    mean = times[blocks // 10 :].mean(axis=0)  # mean: ticks fall in every other block or so
    per_s = 100.0 / block_s
    return StageCost(rate_hz, block_s, mean[0] * per_s, mean[1] * per_s, mean[2] * per_s)


def _percentiles(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {k: float("nan") for k in ("p50", "p95", "p99", "max")}
    p50, p95, p99 = np.percentile(x, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(x.max())}


# ----------------------------------------------------------------------------- filter design


@dataclass
class FilterRow:
    order: int
    cutoff_hz: float
    delay_ms: float
    attenuation_db: dict[float, float]  # frequency -> dB (positive: attenuation)
    lag_deg: dict[float, float]  # rotation rate deg/s -> lag error deg


FILTER_ORDERS = (1, 2, 3, 4, 6, 8)
FILTER_CUTOFFS_HZ = (2.0, 3.0, 5.0, 10.0, 20.0)
ATTENUATION_AT_HZ = (50.0, 100.0, 200.0)
LAG_AT_DEG_S = (5.0, 30.0)


def filter_table(sample_rate_hz: float) -> list[FilterRow]:
    """Group delay at DC and attenuation of each Butterworth the [filter] section offers (a grid)."""
    rows = []
    for order in FILTER_ORDERS:
        for cutoff in FILTER_CUTOFFS_HZ:
            settings = FilterSettings(cutoff_hz=cutoff, order=order)
            sos = butterworth_sos(settings, sample_rate_hz)
            delay = group_delay_dc_sos_s(sos, sample_rate_hz)
            freqs = [f for f in ATTENUATION_AT_HZ if f <= sample_rate_hz / 2]
            _, h = signal.sosfreqz(sos, worN=np.array(freqs), fs=sample_rate_hz)
            with np.errstate(divide="ignore"):
                att = {f: float(-20 * np.log10(max(abs(x), 1e-300))) for f, x in zip(freqs, h)}
            rows.append(FilterRow(order, cutoff, 1e3 * delay, att, {r: r * delay for r in LAG_AT_DEG_S}))
    return rows


# ----------------------------------------------------------------------------- report


@dataclass
class BenchReport:
    plan: Plan
    machine: str
    accuracy: list[ScenarioResult]
    notes: list[str]
    throughput: Throughput
    replay: ReplayCost
    streams: list[StreamCost]
    stages: list[StageCost]
    filters: dict[float, list[FilterRow]]
    targets: list[tuple[str, str, bool]]  # (target, measured, met)
    elapsed_s: float = 0.0
    config_throughput: dict[str, float] = field(default_factory=dict)  # configuration -> samples/s


def missing_extra() -> list[str]:
    """The packages of the ``bench`` extra that cannot be found (without importing them)."""
    import importlib.util

    missing = []
    for name in ("ahrs", "matplotlib"):
        try:
            found = importlib.util.find_spec(name) is not None
        except ImportError:  # a finder that refuses it
            found = False
        if not found:
            missing.append(name)
    return missing


def machine_line() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:  # no /proc/cpuinfo: keep platform's name
        pass
    versions = f"Python {platform.python_version()}, numpy {np.__version__}"
    return f"{cpu}, {os.cpu_count()} CPUs, Linux {platform.release()}, {versions}"


def bench(out_dir: str | Path, *, quick: bool = False, stream: TextIO | None = None) -> BenchReport:
    """Runs everything, writes out_dir/report.md and its PNG plots, prints each section's table."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plan = Plan.make(quick)
    say = _Printer(stream)
    started = time.perf_counter()
    say(f"tiltlink bench{' --quick' if quick else ''}: {machine_line()}\n")

    from tiltlink.runner import frozen_heap  # (pymavlink and rerun: only now, not for `import tiltlink.bench`)

    scenario_list, notes = scenarios(plan)
    accuracy = [run_scenario(s) for s in scenario_list]
    with frozen_heap():  # the accuracy runs' objects out of the collector's way while timing
        config_throughput = measure_configuration_throughput(plan)
    say(_md_accuracy(accuracy, notes) + _md_configurations(accuracy, config_throughput))

    with frozen_heap():  # the accuracy runs' objects out of the collector's way while timing
        throughput = measure_throughput(plan)
    say(_md_throughput(throughput))

    with tempfile.TemporaryDirectory(prefix="tiltlink-bench-") as tmp:
        work = Path(tmp)
        replay = measure_replay(plan, work)
        say(_md_replay(replay))
        streams = []
        for rate in plan.stream_rates_hz:
            for rerun in (True, False):
                streams.append(measure_stream(plan, work, rate, rerun))
        for rate, block_s, aligned in plan.stream_block_variants:
            streams.append(measure_stream(plan, work, rate, True, block_s, aligned))
        stages = [measure_stages(rate) for rate in plan.stream_rates_hz]
        say(_md_streams(streams, plan) + _md_stages(stages))

    filters = {fs: filter_table(fs) for fs in (400.0, 1000.0)}
    say(_md_filters(filters))

    report = BenchReport(plan, machine_line(), accuracy, notes, throughput, replay, streams, stages, filters, [])
    report.config_throughput = config_throughput
    report.targets = _targets(report)
    say(_md_targets(report.targets))
    report.elapsed_s = time.perf_counter() - started
    _plots(report, out)
    (out / "report.md").write_text(render(report), encoding="utf-8")
    say(f"\nwrote {out / 'report.md'} ({report.elapsed_s:.0f} s)\n")
    return report


class _Printer:
    def __init__(self, stream: TextIO | None) -> None:
        self._stream = stream

    def __call__(self, text: str) -> None:
        if self._stream is not None:
            self._stream.write(text if text.endswith("\n") else text + "\n")
            self._stream.flush()


def _targets(r: BenchReport) -> list[tuple[str, str, bool]]:
    out = []
    best_block, best = max(r.throughput.block_samples.items(), key=lambda kv: kv[1])
    out.append(("pipeline ≥ 5 M samples/s", f"{best / 1e6:.2f} M/s (blocks of {best_block})", best >= 5e6))
    ratio_q = best / r.throughput.ahrs_quaternion
    ratio_a = best / r.throughput.ahrs_angles
    out.append(("≥ 2.5 × ahrs Tilt (quaternion output, its default)", f"{ratio_q:.2f} ×", ratio_q >= 2.5))
    out.append(('≥ 2.5 × ahrs Tilt (representation="angles")', f"{ratio_a:.2f} ×", ratio_a >= 2.5))
    replay_target = 3.0 * r.replay.samples / 1_000_000
    out.append(
        (
            f"replay of {r.replay.samples:,} samples ≤ {replay_target:g} s",
            f"{r.replay.median_s:.2f} s ({r.replay.startup_s:.2f} s of it process start-up)",
            r.replay.median_s <= replay_target,
        )
    )
    defaults = [s for s in r.streams if _default_loop(s)]
    for s in defaults:
        if not s.rerun:
            continue
        limit = {1000.0: 3.0, 3200.0: 6.0}.get(s.rate_hz)
        if limit is not None:
            out.append((f"CPU ≤ {limit:g} % at {s.rate_hz:g} Hz, Rerun on", f"{s.cpu_pct:.1f} %", s.cpu_pct <= limit))
    rss = max(s.peak_rss_mb for s in r.streams)
    out.append(("RSS ≤ 250 MB", f"{rss:.0f} MB (largest run)", rss <= 250))
    p99 = max(s.latency_ms["p99"] for s in defaults or r.streams)
    out.append(("p99 processing latency ≤ 2 ms", f"{p99:.2f} ms (worst run, default loop)", p99 <= 2.0))
    by_key = {a.scenario.key: a for a in r.accuracy}
    if "vibration_3g" in by_key:
        sc = by_key["vibration_3g"].scored
        t, a, b = sc["tiltlink"].rms_deg, sc["ahrs Tilt (a)"].rms_deg, sc["script (b)"].rms_deg
        out.append(("3 g vibration: RMS ≤ 1/10 of baseline (a)", f"{t:.2f}° vs {a:.2f}° ({a / t:.0f} ×)", t <= a / 10))
        # the same Butterworth as (b): equal within rounding counts as no worse
        out.append(("3 g vibration: RMS no worse than baseline (b)", f"{t:.3f}° vs {b:.3f}°", t <= b * (1 + 1e-3)))
    for key in ("sweep_1g_rotate_30", "sweep_3g_rotate_30"):
        if key in by_key and by_key[key].configs:
            res = by_key[key]
            a, f = res.configs[ADAPTIVE].scored.rms_deg, res.configs[FIXED].scored.rms_deg
            b = res.scored["script (b)"].rms_deg
            out.append(
                (
                    f"{key}: {ADAPTIVE} RMS < fixed 5 Hz and < baseline (b)",
                    f"{a:.3f}° vs {f:.3f}° and {b:.3f}°",
                    a < f and a < b,
                )
            )
    if "rotate_5_x" in by_key and by_key["rotate_5_x"].configs:
        c = by_key["rotate_5_x"].configs
        lag_a, lag_f = c[ADAPTIVE].lag_deg, c[FIXED].lag_deg
        out.append(
            (
                f"calm 5 °/s rotation: {ADAPTIVE} lag ≤ 1/2 of fixed 5 Hz",
                f"{lag_a:.3f}° vs {lag_f:.3f}°",
                abs(lag_a) <= 0.5 * abs(lag_f),
            )
        )
    if any(res.configs for res in r.accuracy):
        best, default = best_configuration(r.accuracy, r.config_throughput or None), default_configuration()
        out.append(("defaults = best configuration overall", f"best {best}; defaults {default}", best == default))
    for key in ("push_horizontal", "push_any"):
        if key in by_key:
            fa = by_key[key].scored["tiltlink"].false_accept_pct
            out.append((f"{key.replace('_', ' ')}: false accepts ≤ 5 %", f"{fa:.1f} %", fa <= 5.0))
    return out


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _f(x: float, digits: int = 2) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.{digits}f}"


def _md_accuracy(results: list[ScenarioResult], notes: list[str]) -> str:
    rows = []
    for res in results:
        for name in ESTIMATORS:
            s = res.scored[name]
            rows.append(
                [
                    res.scenario.key,
                    name,
                    _f(s.rms_deg),
                    _f(s.p95_deg),
                    _f(s.availability_pct, 1),
                    _f(s.false_accept_pct, 1),
                ]
            )
    text = "## Accuracy\n\n"
    text += _table(["scenario", "estimator", "RMS °", "p95 °", "available %", "false accepts %"], rows)
    text += "\n" + "\n".join(f"* `{r.scenario.key}`: {r.scenario.title}; {r.ticks} scored ticks" for r in results)
    text += "\n" + "".join(f"* {n}\n" for n in notes)
    return text + "\n"


def overall(results: list[ScenarioResult]) -> dict[str, tuple[float, float]]:
    """Per configuration: geometric mean and worst of its RMS over the fixed 5 Hz filter's, over all scenarios."""
    out = {}
    for name in CONFIGURATIONS:
        ratios = [
            r.configs[name].scored.rms_deg / r.configs[FIXED].scored.rms_deg
            for r in results
            if r.configs and np.isfinite(r.configs[name].scored.rms_deg) and r.configs[FIXED].scored.rms_deg > 0
        ]
        out[name] = (float(np.exp(np.mean(np.log(ratios)))), float(max(ratios))) if ratios else (np.nan, np.nan)
    return out


# A configuration for the defaults keeps at least this share of the fixed filter's throughput: the
# tracked filter's per-analysis Python costs ~5x, lag compensation's per-tick work a few %, and a
# loaded machine moves single figures by 20 % or more, so the line sits between the two.
CHEAP_RATIO = 0.5


def best_configuration(results: list[ScenarioResult], throughput: dict[str, float] | None = None) -> str:
    """The lowest geometric-mean RMS ratio over all scenarios, among the configurations that keep the
    pipeline's throughput (>= CHEAP_RATIO of the fixed filter's in the same run, when measured)."""
    scores = overall(results)
    names = [
        k for k in scores if throughput is None or throughput.get(k, 0.0) >= CHEAP_RATIO * throughput.get(FIXED, 0.0)
    ]
    return min(names or list(scores), key=lambda k: scores[k][0] if np.isfinite(scores[k][0]) else np.inf)


def best_accuracy(results: list[ScenarioResult]) -> str:
    """The lowest geometric-mean RMS ratio whatever it costs."""
    return best_configuration(results, None)


def default_configuration() -> str | None:
    """The name of the configuration the [filter] defaults are, if any."""
    defaults = dataclasses.asdict(FilterSettings())
    for name, overrides in CONFIGURATIONS.items():
        if all(defaults[k] == v for k, v in overrides.items()):
            return name
    return None


def _md_configurations(results: list[ScenarioResult], throughput: dict[str, float] | None = None) -> str:
    if not any(r.configs for r in results):
        return ""
    text = (
        "### Filter configurations (issue 8)\n\n"
        "The pipeline with each `[filter]` configuration on the same samples as above. Lag: mean error along "
        "the direction of motion while turning (behind: positive). Delay: the filter chain's group delay at DC "
        f"(median over the run). Attenuation: vibration above {VIBRATION_HIGHPASS_HZ:g} Hz before over after "
        "the filter (its delay-vs-attenuation point in that scenario). Cutoff: the low-pass cutoff (median).\n\n"
    )
    rows = []
    for res in results:
        for name, c in res.configs.items():
            sc = c.scored
            rows.append(
                [
                    res.scenario.key,
                    name,
                    _f(sc.rms_deg),
                    _f(sc.p95_deg),
                    _f(sc.availability_pct, 1),
                    _f(sc.false_accept_pct, 1),
                    _f(c.lag_deg, 3),
                    _f(c.delay_ms, 1),
                    _f(c.attenuation_db, 1),
                    _f(c.cutoff_hz, 1),
                ]
            )
    header = ["scenario", "configuration", "RMS °", "p95 °", "available %", "false accepts %", "lag °"]
    text += _table(header + ["delay ms", "attenuation dB", "cutoff Hz"], rows)
    scores = overall(results)
    text += (
        "\nOverall: RMS over the fixed 5 Hz filter's, geometric mean and worst over all scenarios (lower is "
        "better); pipeline throughput on the default sim's samples (blocks of 16384, median of 3 interleaved "
        "runs) and its ratio to the fixed filter's in the same run:\n\n"
    )
    rows = []
    for name, (g, w) in scores.items():
        rate = throughput.get(name, float("nan")) if throughput else float("nan")
        fixed = throughput.get(FIXED, float("nan")) if throughput else float("nan")
        default = "yes" if name == default_configuration() else ""
        rows.append([name, _f(g, 3), _f(w, 3), _f(rate / 1e6), _f(rate / fixed), default])
    text += _table(["configuration", "RMS ratio, geometric mean", "worst", "M samples/s", "× fixed", "defaults"], rows)
    best = best_configuration(results, throughput)
    text += (
        f"\nBest overall (the lowest geometric mean among configurations keeping ≥ {CHEAP_RATIO:.0%} of the fixed "
        f"filter's throughput): **{best}**; most accurate whatever the cost: **{best_accuracy(results)}**.\n\n"
    )
    return text


def _md_throughput(t: Throughput) -> str:
    rows = [[f"tiltlink Pipeline, blocks of {b}", f"{v / 1e6:.2f}"] for b, v in t.block_samples.items()]
    rows.append(["ahrs.filters.Tilt, quaternion (default)", f"{t.ahrs_quaternion / 1e6:.2f}"])
    rows.append(['ahrs.filters.Tilt, representation="angles"', f"{t.ahrs_angles / 1e6:.2f}"])
    text = (
        f"## Throughput\n\n{t.samples:,} samples in memory, one core; medians of {len(t.runs['ahrs angles'])} runs.\n\n"
    )
    text += _table(["what", "M samples/s"], rows) + "\n"
    if t.by_rate:
        text += (
            "The same default settings at other sensor rates (blocks of 16384; ahrs on the same samples). The "
            "output rate stays the same, so a faster sensor has more samples per tick and less tick work per sample; "
            "the targets are judged at the default sim's rate, the first row.\n\n"
        )
        tick_hz = Config().output.rate_hz
        rate_rows = [
            [
                f"{rate:g}",
                f"{rate / tick_hz:g}",
                f"{tl / 1e6:.2f}",
                f"{q / 1e6:.2f}",
                f"{tl / q:.2f}",
                f"{a / 1e6:.2f}",
                f"{tl / a:.2f}",
            ]
            for rate, (tl, q, a) in t.by_rate.items()
        ]
        header = ["sensor Hz", "samples per tick", "tiltlink M/s", "ahrs quaternion M/s", "×", "ahrs angles M/s", "×"]
        text += _table(header, rate_rows) + "\n"
    return text


def _md_replay(r: ReplayCost) -> str:
    text = "## Replay\n\n"
    text += (
        "`tiltlink replay` as a child process, start-up included (start-up alone: the same command on 2 samples).\n\n"
    )
    rows = [
        [
            f"{r.samples:,}",
            f"{r.ticks:,}",
            f"{r.median_s:.2f}",
            ", ".join(f"{w:.2f}" for w in r.wall_s),
            f"{r.startup_s:.2f}",
        ]
    ]
    return text + _table(["samples", "ticks", "median wall s", "runs s", "start-up s"], rows) + "\n"


def _md_streams(streams: list[StreamCost], plan: Plan) -> str:
    rows = []
    for s in streams:
        rows.append(
            [
                f"{s.rate_hz:g}",
                "on" if s.rerun else "off",
                f"{s.block_s:g}",
                "yes" if s.aligned else "no",
                f"{s.cpu_pct:.2f}",
                f"{s.cpu_pct_lifetime:.2f}",
                f"{s.peak_rss_mb:.0f}",
                f"{s.latency_ms['p50']:.3f}",
                f"{s.latency_ms['p99']:.3f}",
                f"{s.latency_ms['max']:.2f}",
                f"{s.age_ms['p50']:.1f}",
                f"{s.age_ms['p99']:.1f}",
            ]
        )
    text = (
        "## Streaming\n\n`tiltlink run`, sim sensor, MAVLink 50 Hz to a local UDP reader, "
        f"{plan.stream_s:g} s per run; "
        f"CPU % of one core over the run after a {plan.stream_warmup_s:g} s warm-up (and over the whole process, "
        "start-up included); latency from reading a block to its MAVLink messages being sent (processing only; "
        "the filter's group delay is in the filter table); tick age runs from the newest tick's sample time to "
        "the send, so it adds the wait for the rest of its block. block s is `[sensor] block_s` (the longest "
        "read); aligned is `[sensor] align_reads` (each read ends on the sample of the next 50 Hz tick: one "
        "wake-up per tick and no wait after the tick's sample). The rows with block 0.01 s, not aligned, are "
        "the loop as it was before aligned reads (100 wake-ups/s), for comparison in the same run.\n\n"
    )
    header = ["rate Hz", "Rerun", "block s", "aligned", "CPU %", "CPU % incl. start", "peak RSS MB"]
    header += ["latency p50 ms", "latency p99 ms", "latency max ms", "tick age p50 ms", "tick age p99 ms"]
    return text + _table(header, rows) + "\n"


def _md_stages(stages: list[StageCost]) -> str:
    text = (
        "Where the streaming CPU goes, measured in-process at the same block size (mean per block × blocks/s; "
        "the rest is the loop, health, the Rerun thread, sleeping and waking):\n\n"
    )
    rows = [
        [f"{s.rate_hz:g}", f"{s.block_s:g}", f"{s.sim_pct:.2f}", f"{s.pipeline_pct:.2f}", f"{s.mavlink_pct:.2f}"]
        for s in stages
    ]
    return text + _table(["rate Hz", "block s", "sim driver %", "pipeline %", "MAVLink send %"], rows) + "\n"


def _md_filters(filters: dict[float, list[FilterRow]]) -> str:
    text = "## Filter design\n\n"
    for fs, rows in filters.items():
        header = ["order", "cutoff Hz", "delay ms"] + [f"att. {f:g} Hz dB" for f in ATTENUATION_AT_HZ]
        header += [f"lag at {r:g} °/s °" for r in LAG_AT_DEG_S]
        body = []
        for row in rows:
            att = []
            for f in ATTENUATION_AT_HZ:
                if f > fs / 2:
                    att.append("above Nyquist")
                elif f == fs / 2 or row.attenuation_db[f] > 300:
                    att.append("∞ (Nyquist zero)")
                else:
                    att.append(f"{row.attenuation_db[f]:.1f}")
            body.append(
                [str(row.order), f"{row.cutoff_hz:g}", f"{row.delay_ms:.1f}", *att]
                + [f"{row.lag_deg[r]:.2f}" for r in LAG_AT_DEG_S]
            )
        text += f"Sensor at {fs:g} Hz:\n\n" + _table(header, body) + "\n"
    return text


def _md_targets(targets: list[tuple[str, str, bool]]) -> str:
    rows = [[t, m, "met" if ok else "**not met**"] for t, m, ok in targets]
    return "## Targets\n\n" + _table(["target", "measured", "result"], rows) + "\n"


PLOTS = ("accuracy_{key}.png", "filter_delay_attenuation.png", "cpu_vs_rate.png")


def _plots(r: BenchReport, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    colours = {"tiltlink": "tab:blue", "ahrs Tilt (a)": "tab:red", "script (b)": "tab:green"}
    for res in r.accuracy:
        fig, ax = plt.subplots(figsize=(9, 3.6))
        for name in ("ahrs Tilt (a)", "script (b)", "tiltlink"):  # tiltlink drawn last, on top
            s = res.scored[name]
            ax.plot(s.t_s, s.error_deg, ".", ms=1.5, color=colours[name], label=f"{name}: RMS {_f(s.rms_deg)}°")
        ax.set_yscale("log")
        ax.set_ylim(1e-3, 180)
        ax.axhline(FALSE_ACCEPT_DEG, color="k", lw=0.6, ls="--")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("tilt error of published ticks (°)")
        ax.set_title(res.scenario.title, fontsize=9)
        ax.legend(fontsize=7, markerscale=6, loc="upper right")
        fig.tight_layout()
        fig.savefig(out / f"accuracy_{res.scenario.key}.png", dpi=90)
        plt.close(fig)

    fig, (ax, ax_cfg) = plt.subplots(1, 2, figsize=(12, 4.2))
    _plot_configuration_points(ax_cfg, r.accuracy)
    rows = r.filters[400.0]
    for order in FILTER_ORDERS:
        sel = [row for row in rows if row.order == order]
        ax.plot([row.delay_ms for row in sel], [row.attenuation_db[100.0] for row in sel], "o-", label=f"order {order}")
        for row in sel:
            ax.annotate(f"{row.cutoff_hz:g}", (row.delay_ms, row.attenuation_db[100.0]), fontsize=6)
    ax.set_xscale("log")
    ax.set_xlabel("group delay at DC (ms)")
    ax.set_ylabel("attenuation at 100 Hz (dB)")
    ax.set_title("Butterworth low-pass at 400 Hz (labels: cutoff Hz)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "filter_delay_attenuation.png", dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for rerun in (True, False):
        sel = sorted((s for s in r.streams if s.rerun == rerun and _default_loop(s)), key=lambda s: s.rate_hz)
        ax.plot([s.rate_hz for s in sel], [s.cpu_pct for s in sel], "o-", label=f"Rerun {'on' if rerun else 'off'}")
    ax.set_xlabel("sensor rate (Hz)")
    ax.set_ylabel("CPU (% of one core)")
    ax.set_title("tiltlink run: CPU vs sample rate", fontsize=9)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "cpu_vs_rate.png", dpi=90)
    plt.close(fig)


def _plot_configuration_points(ax: Any, results: list[ScenarioResult]) -> None:
    """Each configuration's delay-vs-attenuation point in each vibration scenario (issue 8)."""
    markers = "osD^v<>"
    shaken = [r for r in results if r.configs and all(np.isfinite(c.attenuation_db) for c in r.configs.values())]
    for j, res in enumerate(shaken):
        for i, c in enumerate(res.configs.values()):
            ax.plot(c.delay_ms, c.attenuation_db, markers[j % len(markers)], color=f"C{i}", ms=5, alpha=0.8)
    colours = [ax.plot([], [], "s", color=f"C{i}", label=name)[0] for i, name in enumerate(CONFIGURATIONS)]
    shapes = [
        ax.plot([], [], markers[j % len(markers)], color="0.4", label=res.scenario.key)[0]
        for j, res in enumerate(shaken)
    ]
    first = ax.legend(handles=colours, fontsize=6, loc="lower right", title="configuration", title_fontsize=6)
    ax.add_artist(first)
    ax.legend(handles=shapes, fontsize=6, loc="upper left", title="scenario", title_fontsize=6)
    ax.set_xlabel("group delay at DC (ms), median over the run")
    ax.set_ylabel(f"vibration above {VIBRATION_HIGHPASS_HZ:g} Hz removed (dB)")
    ax.set_title("[filter] configurations in the vibration scenarios", fontsize=9)


def render(r: BenchReport) -> str:
    """report.md."""
    buf = io.StringIO()
    w: Callable[[str], int] = buf.write
    w("# tiltlink bench\n\n")
    w(f"* command: `tiltlink bench{' --quick' if r.plan.quick else ''}`\n")
    w(f"* machine: {r.machine}\n")
    w(f"* wall time: {r.elapsed_s:.0f} s\n")
    if r.plan.quick:
        w("* **--quick**: short scenarios and runs, for a structure check; do not quote these figures\n")
    w(
        "* CPU, latency and throughput are medians on a machine other programs may be using; "
        "ratios are taken in the same run\n\n"
    )
    w(_md_targets(r.targets))
    w(_md_accuracy(r.accuracy, r.notes))
    w(
        f"Error: angle between estimated and true gravity direction. Published: tiltlink's valid ticks; "
        f"baseline (a) publishes every tick; baseline (b) when |a| is within ±{BASELINE_GATE:.0%} of 1 g. "
        f"False accept: a published tick more than {FALSE_ACCEPT_DEG:g}° off. Ticks in the first second "
        "(and in static poses, the first second after a jump) are not scored.\n\n"
    )
    for res in r.accuracy:
        w(f"![{res.scenario.key}](accuracy_{res.scenario.key}.png)\n\n")
    w(_md_configurations(r.accuracy, r.config_throughput))
    w(_md_throughput(r.throughput))
    w(_md_replay(r.replay))
    w(_md_streams(r.streams, r.plan))
    w(_md_stages(r.stages))
    w("![CPU vs sample rate](cpu_vs_rate.png)\n\n")
    w(_md_filters(r.filters))
    w("![filter delay vs attenuation](filter_delay_attenuation.png)\n")
    return buf.getvalue()
