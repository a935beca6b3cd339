"""tiltlink.bench.broad: reading BROAD's HDF5 as published and scoring ticks against its optical truth."""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tiltlink.bench import anchors, broad, broad_report
from tiltlink.config import config_from_dict
from tiltlink.core.pipeline import Pipeline
from tiltlink.errors import InputError
from tiltlink.samples import SampleBlock

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).parent / "data" / "broad"
FULL = Path(os.environ.get("TILTLINK_BROAD", ROOT.parent.parent / "shared" / "data" / "broad"))  # the 8 trials
ROTATION = DATA / "02_undisturbed_slow_rotation_B_36-46s.hdf5"
TRANSLATION = DATA / "16_undisturbed_fast_translation_B_31-39s.hdf5"


def test_reads_a_slice_as_published():
    trial = broad.read_broad(ROTATION)
    assert trial.name == ROTATION.stem
    assert trial.sample_rate_hz == pytest.approx(285.714, abs=1e-3)
    assert trial.accel_ms2.shape == (2857, 3) and trial.up_truth.shape == (2857, 3)
    assert trial.moving.dtype == bool and int(trial.moving.sum()) == 1694
    assert trial.gyro_rad_s.shape == (2857, 3)
    with h5py.File(ROTATION) as f:
        np.testing.assert_array_equal(trial.gyro_rad_s, f["imu_gyr"][()])
    np.testing.assert_allclose(np.linalg.norm(trial.up_truth, axis=1), 1.0, atol=1e-12)
    # at rest the accelerometer points along truth "up" (the IMU frame is FLU)
    rest = ~trial.moving
    error = broad.angle_deg(trial.accel_ms2[rest], trial.up_truth[rest])
    assert np.median(error) < 0.5


def test_truth_up_from_the_quaternion():
    # IMU rolled +90 deg about its x axis: ENU up is the IMU's -y... R^-1 (0, 0, 1)
    q_xyzw = Rotation.from_euler("x", 90, degrees=True).as_quat()
    up = broad.up_from_quat_wxyz(np.array([[q_xyzw[3], *q_xyzw[:3]], [np.nan] * 4]))
    np.testing.assert_allclose(up[0], [0.0, 1.0, 0.0], atol=1e-12)
    assert np.all(np.isnan(up[1]))


def test_pipeline_and_script_on_the_slices_give_the_same_figures_every_run():
    rotation = broad.read_broad(ROTATION)
    eq13_only = broad.broad_config({"validity": {"motion_gate": False}})
    run = broad.run_pipeline(rotation, eq13_only)
    assert len(run.sample_index) == 500  # 10 s of 50 Hz ticks
    assert run.filtered.shape == (2857, 3)
    moving, rest = broad.score(rotation, run).phase(True), broad.score(rotation, run).phase(False)
    assert (moving.ticks, moving.valid, rest.ticks, rest.valid) == (296, 172, 203, 203)  # the first: start-up
    assert moving.rmse_deg == pytest.approx(3.0367, abs=1e-4)
    assert moving.far_off_share == pytest.approx(12 / 172)
    assert rest.rmse_deg == pytest.approx(0.2152, abs=1e-4)
    script = broad.score(rotation, broad.run_script(rotation, run.sample_index))
    assert (script.phase(True).valid, script.phase(False).valid) == (204, 204)
    assert script.phase(True).rmse_deg == pytest.approx(3.1900, abs=1e-4)

    translation = broad.read_broad(TRANSLATION)
    moving = broad.score(translation, broad.run_pipeline(translation, eq13_only)).phase(True)
    assert (moving.ticks, moving.valid) == (185, 24)
    assert moving.rmse_deg == pytest.approx(45.84, abs=0.01)  # eq. 13 passes ticks that are far off


def test_the_motion_gate_on_the_slices():
    """The defaults (the gate on): far fewer moving ticks valid, and those close to the truth."""
    rotation = broad.read_broad(ROTATION)
    scored = broad.score(rotation, broad.run_pipeline(rotation))
    moving, rest = scored.phase(True), scored.phase(False)
    # at rest: the first second is "starting" (the gate's window filling) and the gate stays shut for
    # about its window after the motion
    assert (moving.ticks, moving.valid, rest.ticks, rest.valid) == (296, 54, 203, 153)
    assert moving.rmse_deg == pytest.approx(1.8119, abs=1e-4) and moving.far_off_share == 0.0  # eq. 13: 3.04°
    assert rest.rmse_deg == pytest.approx(0.2155, abs=1e-4)
    translation = broad.read_broad(TRANSLATION)
    moving = broad.score(translation, broad.run_pipeline(translation)).phase(True)
    assert (moving.ticks, moving.valid) == (185, 19)
    assert moving.rmse_deg == pytest.approx(2.353, abs=1e-3)  # eq. 13 alone: 45.84°


def test_scorer_on_synthetic_ticks_with_a_known_error():
    rng = np.random.default_rng(7)
    n, fs = 1000, 100.0
    up_all = Rotation.from_rotvec(rng.normal(0, 0.5, (n, 3))).apply([0.0, 0.0, 1.0])
    up = up_all.copy()
    up[900:] = np.nan  # tracking lost: not scored
    moving = np.zeros(n, bool)
    moving[500:] = True
    trial = broad.BroadTrial("synthetic", fs, np.zeros((n, 3)), up, moving)
    index = np.arange(0, n, 2)  # a tick every other sample
    # each tick's estimate tilted off the truth by a known angle about a perpendicular axis
    off_deg = np.where(moving[index], 6.0, 1.0)
    off_deg[(index >= 500) & (index % 4 == 0)] = 2.0  # half the moving ticks 2 deg off, half 6 deg
    axis = np.cross(up_all[index], [1.0, 0.0, 0.0])
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    estimate = Rotation.from_rotvec(axis * np.radians(off_deg)[:, None]).apply(up_all[index]) * 3.0  # any length
    valid = np.ones(len(index), bool)
    valid[(index < 500) & (index % 10 == 0)] = False  # a fifth of the ticks at rest invalid
    scored = broad.score(trial, broad.TrialRun(index, estimate, valid))
    rest, move = scored.phase(False), scored.phase(True)
    assert (rest.ticks, rest.valid) == (250, 200)
    assert rest.valid_share == pytest.approx(0.8)
    assert rest.rmse_deg == pytest.approx(1.0, abs=1e-9)
    assert rest.far_off_share == 0.0
    assert (move.ticks, move.valid) == (200, 200)  # 900..999 have no truth
    assert move.rmse_deg == pytest.approx(np.sqrt((2.0**2 + 6.0**2) / 2), abs=1e-9)
    assert move.far_off_share == pytest.approx(0.5)
    pooled = broad.pool([scored, scored]).phase(True)
    assert (pooled.ticks, pooled.valid, pooled.rmse_deg) == (400, 400, pytest.approx(move.rmse_deg))
    none = broad.score(trial, broad.TrialRun(index, estimate, np.zeros(len(index), bool))).phase(True)
    assert none.valid_share == 0.0 and np.isnan(none.rmse_deg) and np.isnan(none.far_off_share)


def test_config_is_what_run_and_replay_use_on_broad():
    config = broad.broad_config({"calibration": {"delta_u": 0.05}})
    assert config.mount.axes == "FLU"
    assert list(config.calibration.offset) == [0.0] * 3 and list(config.calibration.gain) == [9.80665] * 3
    assert config.calibration.delta_u == 0.05


def test_bad_files_are_named(tmp_path):
    with h5py.File(tmp_path / "partial.hdf5", "w") as f:
        f.create_dataset("imu_acc", data=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"partial\.hdf5: not a BROAD trial \(missing opt_quat, movement, attribute"):
        broad.read_broad(tmp_path / "partial.hdf5")
    (tmp_path / "text.hdf5").write_text("not hdf5")
    with pytest.raises(InputError, match=r"text\.hdf5: cannot read as HDF5"):
        broad.read_broad(tmp_path / "text.hdf5")
    with h5py.File(tmp_path / "short.hdf5", "w") as f:
        f.create_dataset("imu_acc", data=np.zeros((3, 3)))
        f.create_dataset("opt_quat", data=np.zeros((2, 4)))
        f.create_dataset("movement", data=np.zeros(3, bool))
        f.attrs["sampling_rate"] = 100.0
    with pytest.raises(InputError, match=r"short\.hdf5: imu_acc \(3, 3\), opt_quat \(2, 4\) and movement \(3,\)"):
        broad.read_broad(tmp_path / "short.hdf5")
    with h5py.File(tmp_path / "gyro.hdf5", "w") as f:
        f.create_dataset("imu_acc", data=np.zeros((3, 3)))
        f.create_dataset("imu_gyr", data=np.zeros((2, 3)))
        f.create_dataset("opt_quat", data=np.zeros((3, 4)))
        f.create_dataset("movement", data=np.zeros(3, bool))
        f.attrs["sampling_rate"] = 100.0
    with pytest.raises(InputError, match=r"gyro\.hdf5: imu_gyr \(2, 3\) and imu_acc \(3, 3\) disagree"):
        broad.read_broad(tmp_path / "gyro.hdf5")


def test_bench_broad_prints_and_writes_the_tables_beside_the_script(tmp_path, capsys):
    from tiltlink.app.cli import main

    data = tmp_path / "broad"
    data.mkdir()
    shutil.copy(Path(__file__).parent / "data" / "broad" / "16_undisturbed_fast_translation_B_31-39s.hdf5", data)
    out = tmp_path / "out"
    (out).mkdir()
    (out / "report.md").write_text("# tiltlink bench\n\n## Accuracy\n\nkept\n", encoding="utf-8")
    assert main(["bench", "--broad", str(data), "--out", str(out), "--quick"]) == 0
    printed = capsys.readouterr().out
    assert "16 tiltlink" in printed and "16 the script" in printed and "half A tiltlink" in printed
    assert "targets (pooled 1 trials, defaults):" in printed
    assert "moving: RMSE of valid ticks <= 3°" in printed
    report = (out / "report.md").read_text(encoding="utf-8")
    assert "## Accuracy\n\nkept" in report  # the rest of an earlier report stays
    section = report[report.index("## Real recordings (BROAD)") :]
    assert "| 16_undisturbed_fast_translation_B_31-39s | tiltlink |" in section
    assert "| tiltlink, motion_max_deg | 8 |" in section and "| the script, |a| gate | 0.05 |" in section
    for name in ("broad_error_over_time.png", "broad_availability_vs_rmse.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"]({name})" in section
    # the gyro-aided table: tiltlink fused and each anchor that can run here, the cost of each
    available, notes = anchors.available()
    columns = ["tiltlink fused: RMSE", "tiltlink fused: valid", *(a.name for a in available)]
    assert "### Gyro-aided: tiltlink fused beside the anchors" in section
    assert "| trial | " + " | ".join(columns) + " |" in section
    assert "| **mean of the 1** |" in section
    assert all(f"Skipped: {note}." in section for note in notes)
    assert "beats VQF online" in section or any(n.startswith("VQF online:") for n in notes)
    cost = section[section.index("| estimator | µs per sample |") :].split("\n\n")[0].splitlines()[2:]
    costed = [line.split(" | ")[0].lstrip("| ") for line in cost]
    assert costed[:4] == [
        "tiltlink fused, blocks of 6 (one tick)",
        "tiltlink fused, one block of 1000",
        "tiltlink accel-only, blocks of 6 (one tick)",
        "tiltlink accel-only, one block of 1000",
    ]
    assert costed[4:] == [a.name for a in available]
    assert all(float(line.split(" | ")[1].rstrip(" |")) > 0 for line in cost)
    assert "tiltlink fused" in printed and "cost per sample, median of 1 runs on 1000 samples:" in printed
    # a second run replaces the section, not appends it
    assert main(["bench", "--broad", str(data), "--out", str(out), "--quick"]) == 0
    assert (out / "report.md").read_text(encoding="utf-8").count("## Real recordings (BROAD)") == 1


def test_bench_broad_on_a_folder_without_trials_is_one_line(tmp_path, capsys):
    from tiltlink.app.cli import main

    assert main(["bench", "--broad", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--broad {tmp_path}: no BROAD trials (*.hdf5) there" in err[0]


def _independent_fused_rmse(path: Path) -> tuple[float, float]:
    """tiltlink fused on a BROAD file without tiltlink.bench: the Pipeline fed in blocks of 1000 samples
    (in g, the gyro beside), each tick against the truth at its sample, arccos of the normalised dot."""
    with h5py.File(path) as f:
        acc_g = f["imu_acc"][()] / 9.80665
        gyr, quat, moving, rate = (
            f["imu_gyr"][()],
            f["opt_quat"][()],
            f["movement"][()].astype(bool),
            f.attrs["sampling_rate"],
        )
    config = config_from_dict({"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}, "gyro": {"use": "auto"}})
    pipeline = Pipeline(config, rate)
    t_ns = np.round(np.arange(len(acc_g)) * 1e9 / rate).astype(np.int64)
    index, up, valid = [], [], []
    for i in range(0, len(t_ns), 1000):
        ticks = pipeline.process(
            SampleBlock(t_ns[i : i + 1000], acc_g[i : i + 1000], gyro_rad_s=gyr[i : i + 1000])
        ).ticks
        index.append(np.round(ticks.t_mono_ns * rate / 1e9).astype(int))
        up.append(ticks.m_tilt)
        valid.append(ticks.valid)
    index, up, valid = np.concatenate(index), np.concatenate(up), np.concatenate(valid)
    seen = np.all(np.isfinite(quat[index]), axis=1)
    truth = np.full((len(index), 3), np.nan)
    truth[seen] = Rotation.from_quat(quat[index][seen][:, [1, 2, 3, 0]]).inv().apply([0.0, 0.0, 1.0])
    cos = np.sum(up / np.linalg.norm(up, axis=1, keepdims=True) * truth, axis=1)
    error = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    scored = moving[index] & seen
    converged = scored & (np.arange(len(index)) >= np.argmax(valid))
    return float(np.sqrt(np.mean(error[scored] ** 2))), float(np.mean(valid[converged]))


def _independent_complementary(trial: broad.BroadTrial, tau_s: float = 2.0) -> np.ndarray:
    """The complementary filter one rotation at a time (scipy's Rotation per sample)."""
    dt = 1.0 / trial.sample_rate_hz
    acc = trial.accel_ms2 / np.linalg.norm(trial.accel_ms2, axis=1, keepdims=True)
    up, out = acc[0].copy(), np.empty_like(acc)
    for i, w in enumerate(trial.gyro_rad_s):
        up = Rotation.from_rotvec(-w * dt).apply(up)
        up += dt / tau_s * (acc[i] - up)
        out[i] = up = up / np.linalg.norm(up)
    return out


def test_fused_and_anchors_on_a_slice_against_independent_computations(tmp_path):
    data = tmp_path / "broad"
    data.mkdir()
    shutil.copy(ROTATION, data)
    report = broad_report.run_broad(data, sweep=False, cost_repeats=0)
    (result,) = report.trials
    available, notes = anchors.available()
    assert report.estimators == ["tiltlink fused", *(a.name for a in available)]
    assert len(available) + len(notes) == len(anchors.ANCHORS)
    for name in ("ahrs", "vqf", "imufusion"):  # each importable package's anchor ran
        ran = [a.package for a in available]
        assert (name in ran) == (importlib.util.find_spec(name) is not None)
    for name, scored in result.fused.items():
        assert scored.ticks == 296 and np.isfinite(scored.rmse_deg) and 0 < scored.rmse_deg < 10, name
    rmse, valid = _independent_fused_rmse(ROTATION)
    fused = result.fused["tiltlink fused"]
    assert fused.rmse_deg == pytest.approx(rmse, rel=1e-9)
    assert fused.valid_share == pytest.approx(valid) and 0.99 <= valid <= 1.0
    assert 0 < fused.first_valid_s < 5
    # an anchor at the same ticks: the bench's complementary filter against one written independently
    trial = result.trial
    ticks = broad.run_pipeline(trial, gyro=True).sample_index
    np.testing.assert_allclose(anchors.run_complementary(trial), _independent_complementary(trial), atol=1e-9)
    up = _independent_complementary(trial)[ticks]
    moving = trial.moving[ticks]
    error = np.degrees(np.arccos(np.clip(np.sum(up * trial.up_truth[ticks], axis=1), -1, 1)))[moving]
    assert result.fused["complementary τ=2 s"].rmse_deg == pytest.approx(np.sqrt(np.mean(error**2)), rel=1e-6)
    # the means of a group are the means of the trials'
    pair = broad.MovingScore.mean([fused, broad.MovingScore(10, 2.0, 0.5, 1.0)])
    assert (pair.ticks, pair.rmse_deg, pair.valid_share) == (306, pytest.approx((fused.rmse_deg + 2) / 2), 0.75)


def test_an_anchor_that_cannot_run_is_skipped_with_a_note():
    missing = anchors.Anchor("Nothing", "tiltlink_no_such_package", anchors.run_complementary)
    runs, notes = anchors.available((missing, anchors.ANCHORS[2]))
    assert [a.name for a in runs] == ["complementary τ=2 s"]
    assert len(notes) == 1 and notes[0].startswith("Nothing: tiltlink_no_such_package not importable")
    assert "pip install 'tiltlink[bench]'" in notes[0]
    without_gyro = broad.BroadTrial("g", 100.0, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3, bool))
    with pytest.raises(InputError, match="g: no gyro samples"):
        broad.run_pipeline(without_gyro, gyro=True)


@pytest.mark.long
@pytest.mark.skipif(not FULL.is_dir(), reason=f"the eight BROAD trials are not in {FULL}")
def test_the_eight_trials_bench_and_research_script_agree():
    """The full trials: the bench's figures equal the research script's, the fused one an independent computation."""
    spec = importlib.util.spec_from_file_location("gyro_fusion", ROOT / "scripts" / "research" / "gyro_fusion.py")
    research = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(research)
    report = broad_report.run_broad(FULL, sweep=False, cost_repeats=0)
    assert len(report.trials) == 8
    for result in report.trials:
        trial = research.load_trial(str(FULL), result.key)
        row = research.score_trial(trial, {key: research.RUNNERS[key] for key in ("vqf", "madgwick", "complementary")})
        ours = row["pipeline"]
        assert ours == result.fused["tiltlink fused"]
        assert row["complementary"] == result.fused["complementary τ=2 s"]
        for key, name in (("vqf", "VQF online"), ("madgwick", "Madgwick β=0.033")):
            assert name not in result.fused or row[key] == result.fused[name]
        rmse, valid = _independent_fused_rmse(FULL / f"{trial.name}.hdf5")
        assert ours.rmse_deg == pytest.approx(rmse, rel=1e-9) and ours.valid_share == pytest.approx(valid)
        assert all(np.isfinite(s.rmse_deg) for s in result.fused.values())


def test_trials_without_a_gyro_leave_the_gyro_table_out_with_a_note(tmp_path):
    data = tmp_path / "broad"
    data.mkdir()
    with h5py.File(ROTATION) as f, h5py.File(data / "02_no_gyro.hdf5", "w") as g:
        for name in ("imu_acc", "opt_quat", "movement"):
            g.create_dataset(name, data=f[name][()])
        g.attrs["sampling_rate"] = f.attrs["sampling_rate"]
    report = broad_report.run_broad(data, sweep=False)
    assert report.estimators == [] and report.cost == [] and report.trials[0].fused == {}
    assert report.notes[-1] == "the gyro-aided table is left out: no imu_gyr in 02_no_gyro"
    section = broad_report.render_section(report, [])
    assert "Skipped: the gyro-aided table is left out: no imu_gyr in 02_no_gyro." in section
    assert "| trial | tiltlink fused" not in section and "| 02_no_gyro | tiltlink |" in section
