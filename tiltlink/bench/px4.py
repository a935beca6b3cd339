"""The PX4 sample log as a cross-check case (issue 20): tiltlink's ticks against EKF2's attitude on the log's clock.

A PX4 ULog (pyulog's test log, real hardware moved by hand) has ``sensor_combined`` with the
accelerometer (``accelerometer_m_s2[0..2]``, FRD body frame, m/s²) and ``vehicle_attitude`` with
EKF2's quaternion ``q[0..3]`` (w, x, y, z; FRD body -> NED). The accelerometer runs through the
real pipeline (``[mount] axes = "FRD"``, eq. 8 with a = 0, b = 9.80665, the log's sample rate);
EKF2's roll and pitch (docs/design.md §5) stand in for the autopilot's ATTITUDE, their log
timestamps for host arrival times. pyulog (the ``bench`` extra) is imported lazily.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from tiltlink.bench.crosscheck import DifferenceFigures
from tiltlink.config import Config, CrosscheckSettings, config_from_dict
from tiltlink.core.crosscheck import CrossCheck, CrossCheckOutput, crosscheck_recorded
from tiltlink.core.pipeline import Pipeline
from tiltlink.errors import InputError
from tiltlink.samples import SampleBlock

STANDARD_GRAVITY_MS2 = 9.80665
MOVING_RATE_DEG_S = 10.0  # a tick is "moving" where the log's gyro, low-passed, turns faster than this
_RATE_SMOOTH_S = 0.5  # the gyro's magnitude is averaged over this long for the phase
_BLOCK_SAMPLES = 4096  # the pipeline gives the same ticks for any split; this only bounds memory per call
_ACCEL = [f"accelerometer_m_s2[{i}]" for i in range(3)]
_GYRO = [f"gyro_rad[{i}]" for i in range(3)]
_QUAT = [f"q[{i}]" for i in range(4)]


@dataclass(frozen=True)
class Px4Log:
    """The two topics the cross-check needs, on the log's clock (ns from the log's boot)."""

    name: str
    sample_rate_hz: float  # from the median accelerometer interval
    accel_t_ns: np.ndarray  # (N,) int64
    accel_frd_ms2: np.ndarray  # (N, 3) specific force, FRD body frame
    gyro_frd_rad_s: np.ndarray  # (N, 3) body rate, FRD
    attitude_t_ns: np.ndarray  # (M,) int64
    roll_rad: np.ndarray  # (M,) EKF2's aeronautical roll and pitch (docs/design.md §5)
    pitch_rad: np.ndarray


def roll_pitch_from_quat_wxyz(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Aeronautical roll and pitch (ZYX sequence, rad) of FRD -> NED quaternions (w, x, y, z), rows (M, 4)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    _, pitch, roll = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_euler("ZYX").T
    return roll, pitch


def read_px4(path: str | Path) -> Px4Log:
    """Reads ``sensor_combined`` and ``vehicle_attitude`` of a ULog. Raises InputError naming the file and topic."""
    from pyulog import ULog
    from pyulog.exceptions import ULogException

    path = Path(path)
    try:
        with path.open("rb") as file:  # pyulog leaves a file it opened itself open when parsing fails
            ulog = ULog(file, ["sensor_combined", "vehicle_attitude"])
    except (OSError, ULogException, ValueError, IndexError) as exc:  # missing, not a ULog, truncated
        raise InputError(f"{path}: cannot read as a ULog: {exc}") from exc
    topics = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    for topic, fields in (("sensor_combined", ["timestamp", *_ACCEL, *_GYRO]), ("vehicle_attitude", _QUAT)):
        if topic not in topics:
            raise InputError(f"{path}: no {topic} topic in the log")
        missing = [f for f in fields if f not in topics[topic]]
        if missing:
            raise InputError(f"{path}: {topic} lacks {', '.join(missing)}")
    sensors, attitude = topics["sensor_combined"], topics["vehicle_attitude"]
    t = np.asarray(sensors["timestamp"], dtype=np.int64) * 1000
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise InputError(f"{path}: sensor_combined timestamps are not increasing")
    q = np.column_stack([attitude[f] for f in _QUAT])
    roll, pitch = roll_pitch_from_quat_wxyz(q)
    return Px4Log(
        name=path.stem,
        sample_rate_hz=float(1e9 / np.median(np.diff(t))),
        accel_t_ns=t,
        accel_frd_ms2=np.column_stack([sensors[f] for f in _ACCEL]).astype(np.float64),
        gyro_frd_rad_s=np.column_stack([sensors[f] for f in _GYRO]).astype(np.float64),
        attitude_t_ns=np.asarray(attitude["timestamp"], dtype=np.int64) * 1000,
        roll_rad=roll,
        pitch_rad=pitch,
    )


def px4_config(overrides: dict | None = None) -> Config:
    """The config for a PX4 log: mount FRD, eq. 8 with a = 0 and b = 9.80665 for m/s²; ``overrides`` by section."""
    data: dict = {"mount": {"axes": "FRD"}, "calibration": {"offset": [0.0] * 3, "gain": [STANDARD_GRAVITY_MS2] * 3}}
    for section, table in (overrides or {}).items():
        data[section] = {**data.get(section, {}), **table}
    return config_from_dict(data)


@dataclass(frozen=True)
class Px4Run:
    """The pipeline's ticks on the log, their cross-check against EKF2 and their motion phase."""

    tick_t_ns: np.ndarray  # (K,) int64, log clock
    m_tilt: np.ndarray  # (K, 3)
    valid: np.ndarray  # (K,) bool
    moving: np.ndarray  # (K,) bool: the gyro's smoothed rate above MOVING_RATE_DEG_S
    crosscheck: CrossCheckOutput  # the ticks judged (all but those still waiting at the end)
    checker: CrossCheck  # counters, state


def run_px4(log: Px4Log, config: Config | None = None, settings: CrosscheckSettings | None = None) -> Px4Run:
    """The log through ``tiltlink.core.pipeline.Pipeline`` in blocks, then the cross-check against EKF2."""
    config = config or px4_config()
    pipeline = Pipeline(config, log.sample_rate_hz)
    t = log.accel_t_ns
    ticks_t, m, valid = [], [], []
    for i in range(0, len(t), _BLOCK_SAMPLES):
        part = slice(i, i + _BLOCK_SAMPLES)
        ticks = pipeline.process(SampleBlock(t_mono_ns=t[part], accel_raw=log.accel_frd_ms2[part])).ticks
        ticks_t.append(ticks.t_mono_ns)
        m.append(ticks.m_tilt)
        valid.append(ticks.valid)
    tick_t, m_tilt, ok = np.concatenate(ticks_t), np.concatenate(m), np.concatenate(valid)
    out, checker = crosscheck_recorded(
        settings or config.crosscheck, log.attitude_t_ns, log.roll_rad, log.pitch_rad, tick_t, m_tilt, ok
    )
    return Px4Run(tick_t, m_tilt, ok, _moving_at(log, tick_t), out, checker)


def _moving_at(log: Px4Log, tick_t_ns: np.ndarray) -> np.ndarray:
    """The motion phase at each tick: |gyro| averaged over _RATE_SMOOTH_S (centred) above MOVING_RATE_DEG_S."""
    rate = np.degrees(np.linalg.norm(log.gyro_frd_rad_s, axis=1))
    width = max(1, round(_RATE_SMOOTH_S * log.sample_rate_hz))
    smooth = np.convolve(rate, np.ones(width) / width, mode="same")
    index = np.clip(np.searchsorted(log.accel_t_ns, tick_t_ns), 0, len(smooth) - 1)
    return smooth[index] > MOVING_RATE_DEG_S


def figures(run: Px4Run, warn_deg: float) -> dict[str, DifferenceFigures]:
    """Difference figures of the whole log, of its still phase and of its moving phase."""
    out = run.crosscheck
    moving = run.moving[: len(out)]
    return {
        "all": DifferenceFigures.of(out, warn_deg),
        "still": DifferenceFigures.of(out, warn_deg, ~moving),
        "moving": DifferenceFigures.of(out, warn_deg, moving),
    }


__all__ = [
    "Px4Log",
    "Px4Run",
    "figures",
    "px4_config",
    "read_px4",
    "roll_pitch_from_quat_wxyz",
    "run_px4",
]
