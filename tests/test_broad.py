"""tiltlink.bench.broad: reading BROAD's HDF5 as published and scoring ticks against its optical truth."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tiltlink.bench import broad
from tiltlink.errors import InputError

DATA = Path(__file__).parent / "data" / "broad"
ROTATION = DATA / "02_undisturbed_slow_rotation_B_36-46s.hdf5"
TRANSLATION = DATA / "16_undisturbed_fast_translation_B_31-39s.hdf5"


def test_reads_a_slice_as_published():
    trial = broad.read_broad(ROTATION)
    assert trial.name == ROTATION.stem
    assert trial.sample_rate_hz == pytest.approx(285.714, abs=1e-3)
    assert trial.accel_ms2.shape == (2857, 3) and trial.up_truth.shape == (2857, 3)
    assert trial.moving.dtype == bool and int(trial.moving.sum()) == 1694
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


def test_bench_broad_prints_and_writes_the_tables_beside_the_script(tmp_path, capsys):
    import shutil

    from tiltlink.app.cli import main

    data = tmp_path / "broad"
    data.mkdir()
    shutil.copy(Path(__file__).parent / "data" / "broad" / "16_undisturbed_fast_translation_B_31-39s.hdf5", data)
    out = tmp_path / "out"
    (out).mkdir()
    (out / "report.md").write_text("# tiltlink bench\n\n## Accuracy\n\nkept\n", encoding="utf-8")
    assert main(["bench", "--broad", str(data), "--out", str(out)]) == 0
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
    # a second run replaces the section, not appends it
    assert main(["bench", "--broad", str(data), "--out", str(out)]) == 0
    assert (out / "report.md").read_text(encoding="utf-8").count("## Real recordings (BROAD)") == 1


def test_bench_broad_on_a_folder_without_trials_is_one_line(tmp_path, capsys):
    from tiltlink.app.cli import main

    assert main(["bench", "--broad", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--broad {tmp_path}: no BROAD trials (*.hdf5) there" in err[0]
