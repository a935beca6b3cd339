"""BROAD recordings (Laidig et al., *Data* 6(7):72, 2021, CC-BY-4.0): read, run, score against optical truth.

A BROAD trial is one HDF5 file as published: ``imu_acc`` (N, 3) m/s² in the IMU frame (+9.81 on z
lying flat, so mount FLU: the IMU frame is the tilt frame), ``imu_gyr`` (N, 3) rad/s in the same
frame, ``opt_quat`` (N, 4) w, x, y, z from the IMU frame to ENU (NaN where tracking was lost),
``movement`` (N,) and the ``sampling_rate`` attribute. Truth "up" in the IMU frame is
R(q)⁻¹ · (0, 0, 1). The error of a tick is the angle between its gravity direction and that vector;
a tick is scored against the truth sample it was taken at, and counts as moving where ``movement``
is 1 there. Accel-only ticks are scored on the valid ones (issue 18); a gyro-aided estimator on
every moving tick, valid or not (issue 19; BROAD's own figure, a group's being the mean over its
trials), with tiltlink's share valid once converged beside. h5py (the ``bench`` extra) is imported lazily.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal
from scipy.spatial.transform import Rotation

from tiltlink.config import Config, config_from_dict
from tiltlink.core.pipeline import Pipeline
from tiltlink.errors import InputError
from tiltlink.samples import SampleBlock

STANDARD_GRAVITY_MS2 = 9.80665
FAR_OFF_DEG = 5.0  # a valid tick further off than this is counted (the "> 5° off")
SCRIPT_CUTOFF_HZ = 5.0  # the script: 2nd-order Butterworth, atan2, |a| within 1 ± 5 %
SCRIPT_ORDER = 2
SCRIPT_GATE = 0.05
_BLOCK_SAMPLES = 4096  # the pipeline gives the same ticks for any split; this only bounds memory per call


@dataclass(frozen=True)
class BroadTrial:
    """One BROAD trial: the accelerometer, the truth and the scored phase, one row per sample."""

    name: str
    sample_rate_hz: float
    accel_ms2: np.ndarray  # (N, 3) specific force, IMU frame = tilt frame (FLU)
    up_truth: np.ndarray  # (N, 3) unit "up" in the IMU frame; NaN rows where tracking was lost
    moving: np.ndarray  # (N,) bool, BROAD's movement phase
    gyro_rad_s: np.ndarray | None = None  # (N, 3) angular rate, IMU frame; None where the file has no imu_gyr

    @property
    def t_ns(self) -> np.ndarray:
        """(N,) int64 sample times from 0, nanoseconds."""
        return np.round(np.arange(len(self.moving)) * (1e9 / self.sample_rate_hz)).astype(np.int64)

    def sample_at(self, t_ns: np.ndarray) -> np.ndarray:
        """Index of the sample at (nearest to) each time."""
        index = np.round(np.asarray(t_ns, np.float64) * self.sample_rate_hz / 1e9).astype(np.int64)
        return np.clip(index, 0, len(self.moving) - 1)


def up_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """Truth "up" in the IMU frame from BROAD's IMU-to-ENU quaternions (w, x, y, z); NaN rows stay NaN."""
    q = np.asarray(q, np.float64).reshape(-1, 4)
    up = np.full((len(q), 3), np.nan)
    ok = np.all(np.isfinite(q), axis=1) & (np.linalg.norm(q, axis=1) > 0)
    if ok.any():
        up[ok] = Rotation.from_quat(q[ok][:, [1, 2, 3, 0]]).inv().apply([0.0, 0.0, 1.0])
    return up


def read_broad(path: str | Path) -> BroadTrial:
    """Reads a BROAD HDF5 file as published. Raises InputError naming the file and the dataset."""
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("imu_acc", "opt_quat", "movement") if k not in f]
            if missing or "sampling_rate" not in f.attrs:
                what = ", ".join(missing + ([] if "sampling_rate" in f.attrs else ["attribute sampling_rate"]))
                raise InputError(f"{path}: not a BROAD trial (missing {what})")
            accel = np.asarray(f["imu_acc"][()], np.float64)
            quat = np.asarray(f["opt_quat"][()], np.float64)
            moving = np.asarray(f["movement"][()]).astype(bool).reshape(-1)
            rate = float(f.attrs["sampling_rate"])
            gyro = np.asarray(f["imu_gyr"][()], np.float64) if "imu_gyr" in f else None
    except OSError as exc:
        raise InputError(f"{path}: cannot read as HDF5: {exc}") from exc
    n = len(moving)
    if accel.shape != (n, 3) or quat.shape != (n, 4):
        raise InputError(f"{path}: imu_acc {accel.shape}, opt_quat {quat.shape} and movement ({n},) disagree")
    if gyro is not None and gyro.shape != (n, 3):
        raise InputError(f"{path}: imu_gyr {gyro.shape} and imu_acc {accel.shape} disagree")
    if not rate > 0:
        raise InputError(f"{path}: sampling_rate {rate} must be > 0")
    return BroadTrial(path.stem, rate, accel, up_from_quat_wxyz(quat), moving, gyro)


def broad_config(overrides: dict | None = None) -> Config:
    """The config `run` and `replay` use on BROAD: mount FLU, identity eq. 8 for m/s²; ``overrides`` by section."""
    data: dict = {"mount": {"axes": "FLU"}, "calibration": {"offset": [0.0] * 3, "gain": [STANDARD_GRAVITY_MS2] * 3}}
    for section, table in (overrides or {}).items():
        data[section] = {**data.get(section, {}), **table}
    return config_from_dict(data)


@dataclass(frozen=True)
class TrialRun:
    """An estimator's 50 Hz ticks on a trial: where they were taken, the gravity direction, published or not."""

    sample_index: np.ndarray  # (K,) int64, the trial sample each tick was taken at
    gravity: np.ndarray  # (K, 3) estimated up (tilt frame), any length
    valid: np.ndarray  # (K,) bool
    filtered: np.ndarray | None = None  # (N, 3) the pipeline's low-passed samples (sensor rate), for the gate study


def run_pipeline(trial: BroadTrial, config: Config | None = None, *, gyro: bool = False) -> TrialRun:
    """The trial through ``tiltlink.core.pipeline.Pipeline`` in blocks, as `replay` feeds it.

    ``gyro``: the blocks carry the trial's gyro too, so [gyro] use = "auto" fuses it (accel-only without).
    """
    config = config or broad_config()
    if gyro and trial.gyro_rad_s is None:
        raise InputError(f"{trial.name}: no gyro samples (imu_gyr) to fuse")
    pipeline = Pipeline(config, trial.sample_rate_hz)
    t = trial.t_ns
    ticks_t, gravity, valid, filtered = [], [], [], []
    for i in range(0, len(t), _BLOCK_SAMPLES):
        part = slice(i, i + _BLOCK_SAMPLES)
        rates = trial.gyro_rad_s[part] if gyro else None
        result = pipeline.process(SampleBlock(t_mono_ns=t[part], accel_raw=trial.accel_ms2[part], gyro_rad_s=rates))
        ticks_t.append(result.ticks.t_mono_ns)
        gravity.append(result.ticks.m_tilt)
        valid.append(result.ticks.valid)
        filtered.append(result.filtered_tilt_g)
    return TrialRun(
        trial.sample_at(np.concatenate(ticks_t)),
        np.concatenate(gravity),
        np.concatenate(valid),
        np.concatenate(filtered),
    )


def at_ticks(up_per_sample: np.ndarray, sample_index: np.ndarray) -> TrialRun:
    """A per-sample estimate (an anchor's) taken at the given ticks; it has no validity: every tick counts."""
    return TrialRun(sample_index, np.asarray(up_per_sample, np.float64)[sample_index], np.ones(len(sample_index), bool))


def run_script(trial: BroadTrial, sample_index: np.ndarray, gate: float = SCRIPT_GATE) -> TrialRun:
    """The twenty-line script on the same samples and ticks: butter(2, 5 Hz) sosfilt, atan2, |a| within 1 ± gate.

    The filter starts settled on the first sample (sosfilt_zi), as the pipeline's does.
    """
    m = trial.accel_ms2 / STANDARD_GRAVITY_MS2
    sos = signal.butter(SCRIPT_ORDER, SCRIPT_CUTOFF_HZ, fs=trial.sample_rate_hz, output="sos")
    zi = signal.sosfilt_zi(sos)[:, :, None] * m[0]
    f = signal.sosfilt(sos, m, axis=0, zi=zi)[0][sample_index]
    roll = np.arctan2(f[:, 1], f[:, 2])
    pitch = np.arctan2(f[:, 0], np.hypot(f[:, 1], f[:, 2]))
    up = np.column_stack([np.sin(pitch), np.cos(pitch) * np.sin(roll), np.cos(pitch) * np.cos(roll)])
    return TrialRun(sample_index, up, np.abs(np.linalg.norm(f, axis=1) - 1.0) < gate)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between the rows of a and b, degrees (atan2 of |cross| and dot: accurate near 0); NaN rows give NaN."""
    with np.errstate(invalid="ignore"):
        return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1)))


@dataclass(frozen=True)
class PhaseScore:
    """One phase (moving or at rest) of one or more trials: ticks with truth, valid share, RMSE, far-off share."""

    ticks: int
    valid: int
    rmse_deg: float  # of the valid ticks; NaN when none
    far_off_share: float  # share of the valid ticks more than FAR_OFF_DEG off; NaN when none

    @property
    def valid_share(self) -> float:
        return self.valid / self.ticks if self.ticks else float("nan")


@dataclass(frozen=True)
class Scored:
    """Per-tick error and flags of one run, so that trials pool by concatenation."""

    error_deg: np.ndarray  # (K,) NaN where truth is missing
    valid: np.ndarray  # (K,) bool
    moving: np.ndarray  # (K,) bool

    def phase(self, moving: bool) -> PhaseScore:
        scored = np.isfinite(self.error_deg) & (self.moving == moving)
        e = self.error_deg[scored & self.valid]
        return PhaseScore(
            ticks=int(scored.sum()),
            valid=int(e.size),
            rmse_deg=float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
            far_off_share=float(np.mean(e > FAR_OFF_DEG)) if e.size else float("nan"),
        )


def score(trial: BroadTrial, run: TrialRun, valid: np.ndarray | None = None) -> Scored:
    """Each tick against the truth sample it was taken at; ``valid`` overrides the run's (a gate study)."""
    i = run.sample_index
    return Scored(
        angle_deg(np.asarray(run.gravity, np.float64), trial.up_truth[i]),
        np.asarray(run.valid if valid is None else valid, bool),
        trial.moving[i],
    )


def pool(scores: list[Scored]) -> Scored:
    """Trials pooled tick by tick."""
    return Scored(*(np.concatenate([getattr(s, name) for s in scores]) for name in ("error_deg", "valid", "moving")))


@dataclass(frozen=True)
class MovingScore:
    """Issue 19's figure of one trial: the inclination RMSE over every moving tick with truth, valid or not."""

    ticks: int  # moving ticks with truth
    rmse_deg: float  # NaN when there are none
    valid_share: float  # of the moving ticks from the first valid tick on (once converged); 1 without validity
    first_valid_s: float  # time of the first valid tick from the trial's start; NaN if none

    @staticmethod
    def mean(scores: list[MovingScore]) -> MovingScore:
        """A group of trials: the mean of their figures (BROAD's averaging), ticks summed."""
        return MovingScore(
            sum(s.ticks for s in scores),
            *(float(np.mean([getattr(s, f) for s in scores])) for f in ("rmse_deg", "valid_share", "first_valid_s")),
        )


def score_moving(trial: BroadTrial, run: TrialRun) -> MovingScore:
    """Every moving tick of ``run`` against the truth sample it was taken at (issue 19's metric)."""
    i = run.sample_index
    error = angle_deg(np.asarray(run.gravity, np.float64), trial.up_truth[i])
    moving = trial.moving[i] & np.isfinite(error)
    valid = np.asarray(run.valid, bool)
    first = int(np.argmax(valid)) if valid.any() else len(valid)
    converged = moving & (np.arange(len(valid)) >= first)
    e = error[moving]
    return MovingScore(
        ticks=int(moving.sum()),
        rmse_deg=float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
        valid_share=float(np.mean(valid[converged])) if converged.any() else float("nan"),
        first_valid_s=float(i[first] / trial.sample_rate_hz) if first < len(valid) else float("nan"),
    )


__all__ = [
    "FAR_OFF_DEG",
    "SCRIPT_CUTOFF_HZ",
    "SCRIPT_GATE",
    "SCRIPT_ORDER",
    "STANDARD_GRAVITY_MS2",
    "BroadTrial",
    "MovingScore",
    "PhaseScore",
    "Scored",
    "TrialRun",
    "angle_deg",
    "at_ticks",
    "broad_config",
    "pool",
    "read_broad",
    "run_pipeline",
    "run_script",
    "score",
    "score_moving",
    "up_from_quat_wxyz",
]
