"""Calibration test data straight from the sim's sensor model (not through real-time paths).

A SimSensor with realtime off, vibration and external acceleration off (a calibration is done
with the motors off), random true constants in realistic ranges for an ADXL330 read by a 12-bit
ADC: zero-g output 1.5 V +/- 0.05 V, 300 mV/g +/- 5 %, cross-axis terms up to +/- 0.01 (0.6 deg).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from tiltlink.drivers.sim import SimSensor

from tiltlink.calibration import Pose
from tiltlink.config import SimSettings

# ArduPilot's six, then tilted poses that load two or three axes (roll, pitch) in degrees.
SIX_POSES = [
    ("level", 0, 0),
    ("left", -90, 0),
    ("right", 90, 0),
    ("nose_down", 0, -90),
    ("nose_up", 0, 90),
    ("upside_down", 180, 0),
]
TILTED_POSES = [("t1", 45, 35), ("t2", -45, 35), ("t3", 135, -35), ("t4", -135, -35), ("t5", 45, -35), ("t6", -45, -35)]


def random_truth(rng: np.random.Generator, misalignment: bool = True, **extra) -> SimSettings:
    return SimSettings(
        seed=int(rng.integers(1 << 30)),
        realtime=False,
        offset=tuple(1.5 + rng.uniform(-0.05, 0.05, 3)),
        gain=tuple(0.3 * (1 + rng.uniform(-0.05, 0.05, 3))),
        misalignment=tuple(rng.uniform(-0.01, 0.01, 3)) if misalignment else (0.0, 0.0, 0.0),
        vibration_rms_g=0.0,
        ext_accel=False,
        **extra,
    )


def make_sim(settings: SimSettings, mount_axes: str = "FLU") -> SimSensor:
    sim = SimSensor(settings, mount_axes=mount_axes, realtime=False)
    sim.open()
    return sim


def hold(sim: SimSensor, roll_deg: float, pitch_deg: float, hold_s: float, yaw_deg: float = 0.0):
    """Put the sim in a pose at once and return the block of samples read while it holds there."""
    sim.move_to(roll_deg, pitch_deg, yaw_deg, rate_deg_s=1e12)
    sim.read(0.01)  # the sample at the switch is still in the old pose
    return sim.read(hold_s)


def poses_from_sim(sim: SimSensor, plan, hold_s: float = 2.0) -> list[Pose]:
    out = []
    for label, roll, pitch in plan:
        block = hold(sim, roll, pitch, hold_s)
        out.append(Pose.from_samples(label, block.accel_raw, block.temp_c))
    return out


def truth_model_values(settings: SimSettings) -> dict[str, float]:
    a, b, (xy, xz, yz) = settings.offset, settings.gain, settings.misalignment
    values = {f"a_{k}": v for k, v in zip("xyz", a)} | {f"b_{k}": v for k, v in zip("xyz", b)}
    return values | {"t_xy": xy, "t_xz": xz, "t_yz": yz}


def with_(settings: SimSettings, **changes) -> SimSettings:
    return dataclasses.replace(settings, **changes)


def write_csv(path, blocks, extra_columns=()) -> None:
    """A calibration CSV: blocks is [(label, u (N,3), temp_c (N,) or None, {column: value})]."""
    has_temp = any(b[2] is not None for b in blocks)
    header = ["time_s", "x", "y", "z"] + (["temp_c"] if has_temp else []) + ["pose"] + list(extra_columns)
    lines = [",".join(header)]
    t = 0.0
    for label, u, temp, extra in blocks:
        for i, row in enumerate(np.asarray(u)):
            cells = [f"{t:.4f}", *(repr(float(v)) for v in row)]
            if has_temp:
                cells.append(repr(float(temp[i])))
            cells.append(label)
            cells += [str(extra[c]) for c in extra_columns]
            lines.append(",".join(cells))
            t += 0.0025
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def blocks_from_sim(sim, plan, hold_s=1.0):
    out = []
    for label, roll, pitch in plan:
        b = hold(sim, roll, pitch, hold_s)
        out.append((label, b.accel_raw, b.temp_c, {}))
    return out
