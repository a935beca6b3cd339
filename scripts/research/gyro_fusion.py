"""Gyro-aided tilt on the BROAD trials: the reference estimator beside VQF, Madgwick, Fusion and accel-only.

Each trial is BROAD's own HDF5 (imu_acc m/s², imu_gyr rad/s, opt_quat w,x,y,z IMU -> ENU with NaN where
tracking was lost, movement, sampling_rate). Every estimator runs causally over all samples of a trial;
it is scored at 50 Hz ticks (the last sample at or before each tick) by BROAD's inclination error, the
angle between the estimate's "up" in the IMU frame and the truth's R(opt_quat)⁻¹·[0, 0, 1]. A trial's
figure is the RMSE over its moving ticks with truth; a group's figure is the mean over its trials
(BROAD's averaging). Parameters are chosen on half A and checked on half B.

The same trials also go through the real runtime, ``tiltlink.core.pipeline.Pipeline`` with the gyro
(``pipeline``: default config, [gyro] use = "auto", blocks of 4096 samples as `replay` feeds it),
scored on its own 50 Hz ticks (the first sample of each tick period), and the kernel's cost per
sample is measured against accel-only.

    python scripts/research/gyro_fusion.py [DIR] [--skip-fusion] [--pipeline-only]
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import sys
import time

import numpy as np
from scipy.signal import butter, lfilter
from scipy.spatial.transform import Rotation

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests"))
from reference.gyro_fusion import GyroFusion  # noqa: E402

STANDARD_GRAVITY = 9.80665
TICK_RATE_HZ = 50.0
HALF_A = ("02", "16", "25", "33")
HALF_B = ("07", "11", "27", "30")


def load_trial(directory: str, trial: str) -> dict:
    """One BROAD file: acc in g, gyr in rad/s, truth up (N, 3) in the IMU frame (NaN where lost)."""
    import h5py

    (path,) = glob.glob(os.path.join(directory, f"{trial}_*.hdf5"))
    with h5py.File(path, "r") as h5:
        acc = np.asarray(h5["imu_acc"], np.float64) / STANDARD_GRAVITY
        gyr = np.asarray(h5["imu_gyr"], np.float64)
        quat = np.asarray(h5["opt_quat"], np.float64)
        movement = np.asarray(h5["movement"]).astype(bool)
        rate_hz = float(h5.attrs["sampling_rate"])
    up = np.full((len(quat), 3), np.nan)
    seen = np.all(np.isfinite(quat), axis=1)
    up[seen] = Rotation.from_quat(quat[seen][:, [1, 2, 3, 0]]).inv().apply([0.0, 0.0, 1.0])
    return dict(name=os.path.basename(path)[:-5], acc=acc, gyr=gyr, up=up, movement=movement, rate_hz=rate_hz)


def tick_indices(n: int, rate_hz: float) -> np.ndarray:
    """The last sample at or before each 50 Hz tick."""
    k = np.arange(int(math.floor((n - 1) / rate_hz * TICK_RATE_HZ)) + 1)
    return np.floor(k * rate_hz / TICK_RATE_HZ + 1e-9).astype(int)


def inclination_error_deg(up_est: np.ndarray, up_true: np.ndarray) -> np.ndarray:
    up_est = up_est / np.linalg.norm(up_est, axis=1)[:, None]
    return np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1.0, 1.0)))


def score(trial: dict, up_est: np.ndarray, valid: np.ndarray | None = None) -> dict:
    idx = tick_indices(len(trial["up"]), trial["rate_hz"])
    err = inclination_error_deg(up_est[idx], trial["up"][idx])
    moving = trial["movement"][idx] & np.isfinite(trial["up"][idx, 0])
    out = dict(rmse=float(np.sqrt(np.mean(err[moving] ** 2))))
    if valid is not None:
        v = valid[idx]
        out["valid_moving"] = float(np.mean(v[moving]))
        rest = ~trial["movement"][idx] & np.isfinite(trial["up"][idx, 0]) & v
        out["rest_rmse"] = float(np.sqrt(np.mean(err[rest] ** 2)))
        out["first_valid_s"] = float(idx[np.argmax(v)] / trial["rate_hz"]) if v.any() else math.nan
    return out


def up_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """Body -> earth quaternion (w, x, y, z), z up: the earth's up in the body frame."""
    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).inv().apply([0.0, 0.0, 1.0])


def run_ours(trial: dict) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(len(trial["acc"])) / trial["rate_hz"]
    up, _rates, valid, _reason = GyroFusion().process(t, trial["acc"], trial["gyr"])
    return up, valid


def run_pipeline(trial: dict, use: str = "auto") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The trial through the runtime Pipeline with its gyro: (tick sample index, up, valid) per tick."""
    from tiltlink.config import config_from_dict
    from tiltlink.core.pipeline import Pipeline
    from tiltlink.samples import SampleBlock

    config = config_from_dict({"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}, "gyro": {"use": use}})
    rate = trial["rate_hz"]
    t_ns = np.round(np.arange(len(trial["acc"])) * (1e9 / rate)).astype(np.int64)
    pipeline = Pipeline(config, rate)
    ticks_t, up, valid = [], [], []
    for i in range(0, len(t_ns), 4096):
        part = slice(i, i + 4096)
        ticks = pipeline.process(SampleBlock(t_ns[part], trial["acc"][part], gyro_rad_s=trial["gyr"][part])).ticks
        ticks_t.append(ticks.t_mono_ns)
        up.append(ticks.m_tilt)
        valid.append(ticks.valid)
    index = np.round(np.concatenate(ticks_t) * rate / 1e9).astype(int)
    return index, np.concatenate(up), np.concatenate(valid)


def score_ticks(trial: dict, index: np.ndarray, up_est: np.ndarray, valid: np.ndarray) -> dict:
    """As score(), on ticks taken at the given samples; also the share of moving ticks valid after the first valid."""
    err = inclination_error_deg(up_est, trial["up"][index])
    seen = np.isfinite(trial["up"][index, 0])
    moving = trial["movement"][index] & seen
    after = np.arange(len(index)) >= np.argmax(valid)
    return dict(
        rmse=float(np.sqrt(np.mean(err[moving] ** 2))),
        valid_moving=float(np.mean(valid[moving & after])),
        first_valid_s=float(index[np.argmax(valid)] / trial["rate_hz"]),
    )


def kernel_cost_us(trial: dict, block: int, seconds: float = 2.0) -> tuple[float, float]:
    """Process CPU per sample of the runtime Pipeline, accel-only and fused, in blocks of ``block`` samples."""
    from tiltlink.config import config_from_dict
    from tiltlink.core.pipeline import Pipeline
    from tiltlink.samples import SampleBlock

    config = config_from_dict({"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}})
    rate = trial["rate_hz"]
    n = len(trial["acc"])
    t_ns = np.round(np.arange(n) * (1e9 / rate)).astype(np.int64)
    blocks = [(slice(i, i + block)) for i in range(0, n - block + 1, block)]
    out = []
    for gyro in (False, True):
        made = [SampleBlock(t_ns[p], trial["acc"][p], gyro_rad_s=trial["gyr"][p] if gyro else None) for p in blocks]
        best = math.inf
        for _ in range(3):
            pipeline = Pipeline(config, rate)
            done, start = 0, time.process_time()
            for b in made:
                pipeline.process(b)
                done += len(b)
                if time.process_time() - start > seconds:
                    break
            best = min(best, (time.process_time() - start) / done * 1e6)
        out.append(best)
    return out[0], out[1]


def stage_cost_us(trial: dict, block: int = 4096, repeat: int = 5) -> float:
    """Process CPU per sample of the kernel's fusion stage alone (tiltlink.core.fusion), blocks of ``block``."""
    from tiltlink.core.fusion import GyroFusion as KernelFusion

    t = np.arange(len(trial["acc"])) / trial["rate_hz"]
    best = math.inf
    for _ in range(repeat):
        fusion = KernelFusion()
        start = time.process_time()
        for i in range(0, len(t), block):
            fusion.process(t[i : i + block], trial["acc"][i : i + block], trial["gyr"][i : i + block])
        best = min(best, (time.process_time() - start) / len(t) * 1e6)
    return best


def run_vqf(trial: dict) -> np.ndarray:
    from vqf import VQF

    out = VQF(1.0 / trial["rate_hz"]).updateBatch(
        np.ascontiguousarray(trial["gyr"]), np.ascontiguousarray(trial["acc"] * STANDARD_GRAVITY)
    )
    return up_from_quat_wxyz(out["quat6D"])


def run_madgwick(trial: dict) -> np.ndarray:
    from ahrs.filters import Madgwick

    return up_from_quat_wxyz(
        Madgwick(gyr=trial["gyr"], acc=trial["acc"] * STANDARD_GRAVITY, frequency=trial["rate_hz"], gain=0.033).Q
    )


def run_fusion(trial: dict) -> np.ndarray:
    import imufusion

    ahrs = imufusion.Ahrs()
    ahrs.set_sample_period(1.0 / trial["rate_hz"])
    gyr_deg_s = np.degrees(trial["gyr"])
    out = np.empty((len(gyr_deg_s), 4))
    for i in range(len(gyr_deg_s)):
        ahrs.update_no_magnetometer(gyr_deg_s[i], trial["acc"][i])
        out[i] = ahrs.get_quaternion()
    return up_from_quat_wxyz(out)


def run_complementary(trial: dict, tau_s: float = 2.0) -> np.ndarray:
    """up <- R(-omega dt) up, then up += dt/tau (a/|a| - up), renormalised."""
    dt = 1.0 / trial["rate_hz"]
    acc = trial["acc"] / np.linalg.norm(trial["acc"], axis=1)[:, None]
    up = acc[0].copy()
    out = np.empty_like(acc)
    for i, w in enumerate(trial["gyr"]):
        up = Rotation.from_rotvec(-w * dt).apply(up)
        up += dt / tau_s * (acc[i] - up)
        up /= np.linalg.norm(up)
        out[i] = up
    return out


def run_accel_only(trial: dict) -> np.ndarray:
    b, a = butter(2, 5.0 / (trial["rate_hz"] / 2))
    return lfilter(b, a, trial["acc"] - trial["acc"][0], axis=0) + trial["acc"][0]


def cost_per_sample_us(trial: dict, n: int = 20000, block: int = 64) -> float:
    t = np.arange(n) / trial["rate_hz"]
    acc, gyr = trial["acc"][:n], trial["gyr"][:n]
    fusion = GyroFusion()
    start = time.process_time()
    for i in range(0, n, block):
        fusion.process(t[i : i + block], acc[i : i + block], gyr[i : i + block])
    return (time.process_time() - start) / n * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory", nargs="?", default=os.path.join("..", "shared", "data", "broad"))
    parser.add_argument("--skip-fusion", action="store_true", help="leave out imufusion (a slow Python loop)")
    parser.add_argument("--pipeline-only", action="store_true", help="only the runtime Pipeline and its cost")
    args = parser.parse_args()
    if args.pipeline_only:
        return pipeline_main(args.directory)
    estimators = {"ours": None, "vqf": run_vqf, "madgwick": run_madgwick, "complementary": run_complementary}
    if not args.skip_fusion:
        estimators["fusion"] = run_fusion
    estimators["accel_only"] = run_accel_only
    rows = {}
    for trial_id in HALF_A + HALF_B:
        trial = load_trial(args.directory, trial_id)
        up, valid = run_ours(trial)
        ours = score(trial, up, valid)
        row = {"ours": ours["rmse"]}
        for name, run in estimators.items():
            if run is not None:
                try:
                    row[name] = score(trial, run(trial))["rmse"]
                except ImportError as exc:
                    print(f"note: {name} skipped ({exc})")
                    row[name] = math.nan
        row.update(valid_moving=ours["valid_moving"], rest_rmse=ours["rest_rmse"], first_valid_s=ours["first_valid_s"])
        rows[trial_id] = row
        print(
            f"{trial['name']:38s} "
            + " ".join(
                f"{k} {v:6.3f}" for k, v in row.items() if k not in ("valid_moving", "rest_rmse", "first_valid_s")
            )
            + f" | ours: valid moving {row['valid_moving']:.4f}, rest {row['rest_rmse']:.3f}°,"
            f" first valid {row['first_valid_s']:.1f} s",
            flush=True,
        )
    names = list(estimators)
    print("\nInclination RMSE over moving 50 Hz ticks, degrees (group: mean over trials)")
    print(f"{'trial':8s}" + "".join(f"{n:>15s}" for n in names) + f"{'ours valid':>12s}")
    for trial_id, row in rows.items():
        print(f"{trial_id:8s}" + "".join(f"{row[n]:15.3f}" for n in names) + f"{row['valid_moving']:12.4f}")
    for label, group in (("half A", HALF_A), ("half B", HALF_B), ("all 8", HALF_A + HALF_B)):
        means = [np.mean([rows[t][n] for t in group]) for n in names]
        valid = min(rows[t]["valid_moving"] for t in group)
        print(f"{label:8s}" + "".join(f"{m:15.3f}" for m in means) + f"{valid:12.4f}")
    trial = load_trial(args.directory, HALF_A[0])
    print(f"\ncost of the Python reference: {cost_per_sample_us(trial):.1f} us per sample (process CPU, blocks of 64)")
    return 0


def pipeline_main(directory: str) -> int:
    """The eight trials through the runtime Pipeline with the gyro, and the kernel's cost per sample."""
    rows = {}
    for trial_id in HALF_A + HALF_B:
        trial = load_trial(directory, trial_id)
        rows[trial_id] = row = score_ticks(trial, *run_pipeline(trial))
        print(
            f"{trial['name']:38s} pipeline {row['rmse']:6.3f} deg | valid moving after the first valid tick "
            f"{row['valid_moving']:.4f}, first valid {row['first_valid_s']:.2f} s",
            flush=True,
        )
    for label, group in (("half A", HALF_A), ("half B", HALF_B), ("all 8", HALF_A + HALF_B)):
        mean = np.mean([rows[t]["rmse"] for t in group])
        valid = min(rows[t]["valid_moving"] for t in group)
        print(f"{label:8s} mean inclination RMSE {mean:.4f} deg, lowest valid share of moving ticks {valid:.4f}")
    trial = load_trial(directory, HALF_A[0])
    for block in (20, 4096):
        accel_only, fused = kernel_cost_us(trial, block)
        print(
            f"Pipeline.process, blocks of {block}: accel-only {accel_only:.3f} us, fused {fused:.3f} us per sample "
            f"(+{fused - accel_only:.3f} us, {fused / accel_only - 1:+.0%}; process CPU, best of 3)"
        )
    print(f"the fusion stage alone (tl_fusion_process), blocks of 4096: {stage_cost_us(trial):.3f} us per sample")
    return 0


if __name__ == "__main__":
    sys.exit(main())
