"""The bench's accuracy part: seeded sim scenarios, the baselines, and scoring at the same ticks.

The error of a tick is the angle between the estimated and the true gravity direction (degrees).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import signal

from tiltlink.bench.baselines import ahrs_gravity, script_baseline
from tiltlink.bench.plan import Plan
from tiltlink.config import Config, config_from_dict, mount_matrix
from tiltlink.core import tilt
from tiltlink.core.pipeline import Pipeline
from tiltlink.samples import SampleBlock

FALSE_ACCEPT_DEG = 2.0  # a published tick further off than this is a false accept
ESTIMATORS = ("tiltlink", "ahrs Tilt (a)", "script (b)")
_WIDE_PART = {"range_g": 8.0, "gain": (0.18, 0.178, 0.182)}  # a ±8 g part for 3 g RMS vibration (fits the 3 V ADC)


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
    # Issue 18: the motion that fools eq. 13 on real recordings (drivers/sim.py profiles; |m| stays near 1 g).
    for key, text in (
        ("handheld", "6. hand-held swings about a pivot 0.3 m from the sensor (lever-arm acceleration)"),
        ("translate", "6. horizontal back-and-forth strokes of 0.08-0.22 g, |m| within eq. 13's band"),
        ("turn", "6. a vehicle turning at constant speed: a steady centripetal 0.1-0.25 g"),
    ):
        out.append(Scenario(f"motion_{key}", text, {**quiet, "profile": key}, 300 * d))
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
        "ahrs Tilt (a)": (ahrs_gravity(m_raw[at]), np.ones(len(at), dtype=bool)),
        "script (b)": script_baseline(m_raw, fs, at),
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
    error = angle_deg(g_est, truth)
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
    """The pipeline with other [filter] settings over the same samples, scored like the main run.

    The motion gate is off here: this compares filters (their lag while turning), and the gate would
    close every tick of a steady 30 deg/s turn. The tiltlink row of each scenario keeps the defaults.
    """
    config = dataclasses.replace(
        config,
        filter=dataclasses.replace(config.filter, **overrides),
        validity=dataclasses.replace(config.validity, motion_gate=False),
    )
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


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between the rows of a and b, degrees (atan2 of |cross| and dot: accurate near 0)."""
    with np.errstate(invalid="ignore"):
        cross = np.linalg.norm(np.cross(a, b), axis=1)
        dot = np.sum(a * b, axis=1)
        return np.degrees(np.arctan2(cross, dot))


__all__ = [
    "ADAPTIVE",
    "CONFIGURATIONS",
    "ESTIMATORS",
    "FALSE_ACCEPT_DEG",
    "FIXED",
    "VIBRATION_HIGHPASS_HZ",
    "ConfigScored",
    "Scenario",
    "ScenarioResult",
    "Scored",
    "angle_deg",
    "run_scenario",
    "scenarios",
]
