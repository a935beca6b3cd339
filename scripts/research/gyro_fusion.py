"""Gyro-aided tilt on the BROAD trials: the reference estimator beside VQF, Madgwick, Fusion and accel-only.

Each trial is BROAD's own HDF5, read by ``tiltlink.bench.broad.read_broad``. The runtime,
``tiltlink.core.pipeline.Pipeline`` with the gyro (the bench's config, [gyro] use = "auto", blocks
of 4096 samples as `replay` feeds it), gives the 50 Hz ticks; every other estimator runs causally
over all samples of a trial and is taken at the same ticks (``broad.at_ticks``). The score is the
bench's (``broad.score_moving``, the one implementation `tiltlink bench --broad` reports): BROAD's
inclination error, the angle between the estimate's "up" in the IMU frame and the truth's
R(opt_quat)⁻¹·[0, 0, 1], as an RMSE over every moving tick with truth; a group's figure is the mean
over its trials (BROAD's averaging). Parameters are chosen on half A and checked on half B. The
anchors are ``tiltlink.bench.anchors``'; the kernel's cost per sample is measured against accel-only.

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

from tiltlink.bench import anchors, broad
from tiltlink.bench.broad_report import HALF_A, HALF_B

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests"))
from reference.gyro_fusion import GyroFusion  # noqa: E402

STANDARD_GRAVITY = broad.STANDARD_GRAVITY_MS2


def load_trial(directory: str, trial: str) -> broad.BroadTrial:
    """One BROAD file by its two-digit number."""
    (path,) = glob.glob(os.path.join(directory, f"{trial}_*.hdf5"))
    return broad.read_broad(path)


def _acc_g(trial: broad.BroadTrial) -> np.ndarray:
    return trial.accel_ms2 / STANDARD_GRAVITY


def run_ours(trial: broad.BroadTrial, sample_index: np.ndarray) -> broad.TrialRun:
    """The numpy reference (tests/reference/gyro_fusion.py) at the given ticks, with its validity."""
    t = np.arange(len(trial.moving)) / trial.sample_rate_hz
    up, _rates, valid, _reason = GyroFusion().process(t, _acc_g(trial), trial.gyro_rad_s)
    return broad.TrialRun(sample_index, up[sample_index], valid[sample_index])


def kernel_cost_us(trial: broad.BroadTrial, block: int, seconds: float = 2.0) -> tuple[float, float]:
    """Process CPU per sample of the runtime Pipeline, accel-only and fused, in blocks of ``block`` samples."""
    from tiltlink.config import config_from_dict
    from tiltlink.core.pipeline import Pipeline
    from tiltlink.samples import SampleBlock

    config = config_from_dict({"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}})
    rate = trial.sample_rate_hz
    acc, gyr = _acc_g(trial), trial.gyro_rad_s
    n = len(acc)
    t_ns = np.round(np.arange(n) * (1e9 / rate)).astype(np.int64)
    blocks = [(slice(i, i + block)) for i in range(0, n - block + 1, block)]
    out = []
    for gyro in (False, True):
        made = [SampleBlock(t_ns[p], acc[p], gyro_rad_s=gyr[p] if gyro else None) for p in blocks]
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


def stage_cost_us(trial: broad.BroadTrial, block: int = 4096, repeat: int = 5) -> float:
    """Process CPU per sample of the kernel's fusion stage alone (tiltlink.core.fusion), blocks of ``block``."""
    from tiltlink.core.fusion import GyroFusion as KernelFusion

    t = np.arange(len(trial.moving)) / trial.sample_rate_hz
    acc, gyr = _acc_g(trial), trial.gyro_rad_s
    best = math.inf
    for _ in range(repeat):
        fusion = KernelFusion()
        start = time.process_time()
        for i in range(0, len(t), block):
            fusion.process(t[i : i + block], acc[i : i + block], gyr[i : i + block])
        best = min(best, (time.process_time() - start) / len(t) * 1e6)
    return best


def run_accel_only(trial: broad.BroadTrial) -> np.ndarray:
    """butter(2, 5 Hz) on the accelerometer, started settled on the first sample: up per sample."""
    acc = _acc_g(trial)
    b, a = butter(2, 5.0 / (trial.sample_rate_hz / 2))
    return lfilter(b, a, acc - acc[0], axis=0) + acc[0]


def cost_per_sample_us(trial: broad.BroadTrial, n: int = 20000, block: int = 64) -> float:
    t = np.arange(n) / trial.sample_rate_hz
    acc, gyr = _acc_g(trial)[:n], trial.gyro_rad_s[:n]
    fusion = GyroFusion()
    start = time.process_time()
    for i in range(0, n, block):
        fusion.process(t[i : i + block], acc[i : i + block], gyr[i : i + block])
    return (time.process_time() - start) / n * 1e6


RUNNERS = {
    "vqf": anchors.run_vqf,
    "madgwick": anchors.run_madgwick,
    "complementary": anchors.run_complementary,
    "fusion": anchors.run_fusion,
    "accel_only": run_accel_only,
}


def score_trial(trial: broad.BroadTrial, runners: dict = RUNNERS) -> dict[str, broad.MovingScore]:
    """The runtime pipeline, the reference and each runner at the pipeline's ticks, scored as the bench does."""
    pipeline = broad.run_pipeline(trial, gyro=True)
    ticks = pipeline.sample_index
    row = {"pipeline": broad.score_moving(trial, pipeline), "ours": broad.score_moving(trial, run_ours(trial, ticks))}
    for name, run in runners.items():
        try:
            row[name] = broad.score_moving(trial, broad.at_ticks(run(trial), ticks))
        except ImportError as exc:
            print(f"note: {name} skipped ({exc})")
            row[name] = broad.MovingScore(0, math.nan, math.nan, math.nan)
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory", nargs="?", default=os.path.join("..", "shared", "data", "broad"))
    parser.add_argument("--skip-fusion", action="store_true", help="leave out imufusion (a slow Python loop)")
    parser.add_argument("--pipeline-only", action="store_true", help="only the runtime Pipeline and its cost")
    args = parser.parse_args()
    if args.pipeline_only:
        return pipeline_main(args.directory)
    runners = dict(RUNNERS)
    if args.skip_fusion:
        del runners["fusion"]
    names = ["pipeline", "ours", *runners]
    rows: dict[str, dict[str, broad.MovingScore]] = {}
    for trial_id in HALF_A + HALF_B:
        trial = load_trial(args.directory, trial_id)
        rows[trial_id] = row = score_trial(trial, runners)
        ours = row["ours"]
        print(
            f"{trial.name:38s} "
            + " ".join(f"{k} {v.rmse_deg:6.3f}" for k, v in row.items())
            + f" | ours: valid moving {ours.valid_share:.4f}, first valid {ours.first_valid_s:.1f} s",
            flush=True,
        )
    print("\nInclination RMSE over moving 50 Hz ticks, degrees (group: mean over trials)")
    print(f"{'trial':8s}" + "".join(f"{n:>15s}" for n in names) + f"{'ours valid':>12s}")
    for trial_id, row in rows.items():
        print(
            f"{trial_id:8s}" + "".join(f"{row[n].rmse_deg:15.3f}" for n in names) + f"{row['ours'].valid_share:12.4f}"
        )
    for label, group in (("half A", HALF_A), ("half B", HALF_B), ("all 8", HALF_A + HALF_B)):
        means = [broad.MovingScore.mean([rows[t][n] for t in group]).rmse_deg for n in names]
        valid = min(rows[t]["ours"].valid_share for t in group)
        print(f"{label:8s}" + "".join(f"{m:15.3f}" for m in means) + f"{valid:12.4f}")
    trial = load_trial(args.directory, HALF_A[0])
    print(f"\ncost of the Python reference: {cost_per_sample_us(trial):.1f} us per sample (process CPU, blocks of 64)")
    return 0


def pipeline_main(directory: str) -> int:
    """The eight trials through the runtime Pipeline with the gyro, and the kernel's cost per sample."""
    rows = {}
    for trial_id in HALF_A + HALF_B:
        trial = load_trial(directory, trial_id)
        rows[trial_id] = row = broad.score_moving(trial, broad.run_pipeline(trial, gyro=True))
        print(
            f"{trial.name:38s} pipeline {row.rmse_deg:6.3f} deg | valid moving after the first valid tick "
            f"{row.valid_share:.4f}, first valid {row.first_valid_s:.2f} s",
            flush=True,
        )
    for label, group in (("half A", HALF_A), ("half B", HALF_B), ("all 8", HALF_A + HALF_B)):
        mean = broad.MovingScore.mean([rows[t] for t in group]).rmse_deg
        valid = min(rows[t].valid_share for t in group)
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
