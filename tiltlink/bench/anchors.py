"""Gyro-aided anchors on a BROAD trial: VQF, Madgwick (ahrs), x-io Fusion (imufusion), a complementary filter.

Each runs causally over every sample of a trial (accelerometer and gyro in the IMU frame) and gives
the earth's up in the IMU frame per sample, to be scored at tiltlink's ticks (tiltlink.bench.broad).
The packages are the ``bench`` extra, imported lazily; one that is not importable is skipped with a
note saying why (``vqf`` has no aarch64 wheel on PyPI).
"""

from __future__ import annotations

import importlib
import math
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from tiltlink.bench.broad import STANDARD_GRAVITY_MS2, BroadTrial, broad_config, up_from_quat_wxyz

MADGWICK_BETA = 0.033  # ahrs' default gain without a magnetometer (Madgwick 2010)
COMPLEMENTARY_TAU_S = 2.0


def _gyro(trial: BroadTrial) -> np.ndarray:
    if trial.gyro_rad_s is None:
        raise ValueError(f"{trial.name}: no gyro samples (imu_gyr)")
    return np.ascontiguousarray(trial.gyro_rad_s, np.float64)


def run_vqf(trial: BroadTrial) -> np.ndarray:
    """VQF online (Laidig & Seel 2023), 6D (no magnetometer), defaults: ``VQF(Ts).updateBatch(gyr, acc)``."""
    from vqf import VQF

    out = VQF(1.0 / trial.sample_rate_hz).updateBatch(_gyro(trial), np.ascontiguousarray(trial.accel_ms2, np.float64))
    return up_from_quat_wxyz(out["quat6D"])


def run_madgwick(trial: BroadTrial, beta: float = MADGWICK_BETA) -> np.ndarray:
    """Madgwick's IMU filter, ``ahrs.filters.Madgwick`` with gain β (``beta``)."""
    from ahrs.filters import Madgwick

    q = Madgwick(gyr=_gyro(trial), acc=trial.accel_ms2, frequency=trial.sample_rate_hz, gain=beta).Q
    return up_from_quat_wxyz(q)


def run_fusion(trial: BroadTrial) -> np.ndarray:
    """x-io Fusion with its defaults (``imufusion.Ahrs()``), the sample period set; deg/s and g in."""
    import imufusion

    ahrs = imufusion.Ahrs()
    ahrs.set_sample_period(1.0 / trial.sample_rate_hz)
    gyr_deg_s = np.degrees(_gyro(trial))
    acc_g = np.ascontiguousarray(trial.accel_ms2 / STANDARD_GRAVITY_MS2)
    out = np.empty((len(acc_g), 4))
    for i in range(len(acc_g)):
        ahrs.update_no_magnetometer(gyr_deg_s[i], acc_g[i])
        out[i] = ahrs.get_quaternion()
    return up_from_quat_wxyz(out)


def run_complementary(trial: BroadTrial, tau_s: float = COMPLEMENTARY_TAU_S) -> np.ndarray:
    """A plain complementary filter: up <- R(-ω dt) up, then up += dt/τ (a/|a| - up), renormalised."""
    dt = 1.0 / trial.sample_rate_hz
    acc = trial.accel_ms2 / np.linalg.norm(trial.accel_ms2, axis=1, keepdims=True)
    # R(-ω dt) of each sample at once; the recursion below is then one matrix product per sample
    step = Rotation.from_rotvec(-_gyro(trial) * dt).as_matrix()
    k = dt / tau_s
    up = acc[0].copy()
    out = np.empty_like(acc)
    for i in range(len(acc)):
        up = step[i] @ up
        up += k * (acc[i] - up)
        up /= math.sqrt(up @ up)
        out[i] = up
    return out


@dataclass(frozen=True)
class Anchor:
    """One estimator to score beside tiltlink: its column name, what it needs, how it runs."""

    name: str
    package: str | None  # the import it needs; None: numpy only
    run: Callable[[BroadTrial], np.ndarray]  # (N, 3) up per sample

    def unavailable(self) -> str | None:
        """Why this anchor cannot run here (a note for the report), or None."""
        if self.package is None:
            return None
        try:
            importlib.import_module(self.package)
        except ImportError as exc:
            if self.package == "vqf" and platform.machine() != "x86_64":
                return f"{self.name}: no wheel for {platform.machine()} (the bench extra installs vqf on x86_64 only)"
            return f"{self.name}: {self.package} not importable ({exc}); pip install 'tiltlink[bench]'"
        return None


ANCHORS = (
    Anchor("VQF online", "vqf", run_vqf),
    Anchor(f"Madgwick β={MADGWICK_BETA:g}", "ahrs", run_madgwick),
    Anchor(f"complementary τ={COMPLEMENTARY_TAU_S:g} s", None, run_complementary),
    Anchor("Fusion defaults", "imufusion", run_fusion),
)


def available(anchors: tuple[Anchor, ...] = ANCHORS) -> tuple[list[Anchor], list[str]]:
    """The anchors that can run here, and a note for each one that cannot."""
    notes = [note for a in anchors if (note := a.unavailable()) is not None]
    return [a for a in anchors if a.unavailable() is None], notes


def median_us_per_sample(
    run: Callable[[object], object], samples: int, repeats: int, setup: Callable[[], object] = lambda: None
) -> float:
    """Median process CPU time of ``repeats`` calls of ``run(setup())`` (each over ``samples`` samples), µs per
    sample; ``setup`` (a fresh estimator) is not timed. CPU time, not wall time: on a shared machine the wall
    time counts the other programs too."""
    times = []
    for _ in range(max(1, repeats)):
        state = setup()
        start = time.process_time()
        run(state)
        times.append(time.process_time() - start)
    return statistics.median(times) / samples * 1e6


def _pipeline_cost(trial: BroadTrial, block: int, gyro: bool, repeats: int) -> float:
    from tiltlink.core.pipeline import Pipeline
    from tiltlink.samples import SampleBlock

    config = broad_config()
    t = trial.t_ns
    rates = trial.gyro_rad_s if gyro else None
    blocks = [
        SampleBlock(
            t[i : i + block], trial.accel_ms2[i : i + block], gyro_rad_s=None if rates is None else rates[i : i + block]
        )
        for i in range(0, len(t), block)
    ]

    def stream(pipeline: Pipeline) -> None:
        for b in blocks:
            pipeline.process(b)

    return median_us_per_sample(stream, len(t), repeats, lambda: Pipeline(config, trial.sample_rate_hz))


def cost_per_sample(trial: BroadTrial, anchors: list[Anchor], repeats: int = 5) -> list[tuple[str, float]]:
    """(estimator, median µs per sample) on the trial's samples: tiltlink fused and accel-only, per tick's block
    (as `run` calls the pipeline: a driver wakes once per output tick) and in one block, then each anchor."""
    per_tick = max(1, round(trial.sample_rate_hz / broad_config().output.rate_hz))
    rows = []
    for gyro, what in ((True, "tiltlink fused"), (False, "tiltlink accel-only")):
        rows.append((f"{what}, blocks of {per_tick} (one tick)", _pipeline_cost(trial, per_tick, gyro, repeats)))
        rows.append(
            (f"{what}, one block of {len(trial.moving)}", _pipeline_cost(trial, len(trial.moving), gyro, repeats))
        )
    for anchor in anchors:
        rows.append((anchor.name, median_us_per_sample(lambda _, a=anchor: a.run(trial), len(trial.moving), repeats)))
    return rows


__all__ = [
    "ANCHORS",
    "COMPLEMENTARY_TAU_S",
    "MADGWICK_BETA",
    "Anchor",
    "available",
    "cost_per_sample",
    "median_us_per_sample",
    "run_complementary",
    "run_fusion",
    "run_madgwick",
    "run_vqf",
]
