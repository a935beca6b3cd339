"""The cross-check on real recordings: the PX4 sample log against EKF2, and BROAD slices against optical truth."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tiltlink.bench import broad
from tiltlink.bench.crosscheck import DifferenceFigures, broad_attitude, crosscheck_broad, longest_above_s
from tiltlink.config import Config
from tiltlink.core.crosscheck import CrossCheckOutput
from tiltlink.core.tilt import gravity_from_roll_pitch
from tiltlink.errors import InputError

pytest.importorskip("pyulog", reason="pyulog (the bench and test extras) reads the PX4 log")
from tiltlink.bench import px4  # noqa: E402  (after the skip: px4 imports pyulog only when reading)

ROOT = Path(__file__).resolve().parents[1]
_CANDIDATES = [base / "shared" / "data" / "px4" / "sample.ulg" for base in (ROOT.parent, ROOT.parent.parent)]
PX4_LOG = next((p for p in _CANDIDATES if p.exists()), _CANDIDATES[0])  # ../shared/data/px4 beside the repo
BROAD_SLICES = Path(__file__).parent / "data" / "broad"
DEFAULTS = Config().crosscheck


def test_roll_pitch_of_an_frd_to_ned_quaternion_give_its_gravity_direction():
    """Oracle: up in the tilt frame (FLU) is R^-1 (0, 0, -1) in FRD with its y and z negated."""
    rng = np.random.default_rng(20)
    rotations = Rotation.from_euler("ZYX", rng.uniform([-180, -85, -180], [180, 85, 180], (50, 3)), degrees=True)
    q_xyzw = rotations.as_quat()
    roll, pitch = px4.roll_pitch_from_quat_wxyz(q_xyzw[:, [3, 0, 1, 2]])
    up_frd = rotations.inv().apply([0.0, 0.0, -1.0])
    np.testing.assert_allclose(gravity_from_roll_pitch(roll, pitch), up_frd * [1.0, -1.0, -1.0], atol=1e-12)
    level_nose_up = Rotation.from_euler("ZYX", [30, 10, 0], degrees=True).as_quat()  # yaw does not matter
    r, p = px4.roll_pitch_from_quat_wxyz(level_nose_up[[3, 0, 1, 2]])
    np.testing.assert_allclose(np.degrees([r[0], p[0]]), [0.0, 10.0], atol=1e-12)


@pytest.mark.skipif(not PX4_LOG.exists(), reason=f"the PX4 sample log is not at {PX4_LOG} (shared data)")
def test_px4_log_agrees_with_ekf2_and_gives_no_warning_with_the_defaults():
    log = px4.read_px4(PX4_LOG)
    assert log.sample_rate_hz == pytest.approx(250.0)
    assert log.accel_frd_ms2.shape == (17070, 3) and log.attitude_t_ns.shape == (6461,)
    run = px4.run_px4(log)
    assert run.crosscheck.events == () and run.checker.counters.warnings == 0
    figures = px4.figures(run, DEFAULTS.warn_deg)
    every, still, moving = figures["all"], figures["still"], figures["moving"]
    assert every.compared > 0.9 * every.ticks  # most ticks valid (the motion gate rejects some of the moving ones)
    # Measured with the motion gate: median 0.053, p95 0.10, max 2.94 deg (7.98 with eq. 13 alone); the gate
    # keeps 30 of the 183 moving ticks, median 1.22 deg.
    assert every.median_deg < 0.15 and every.p95_deg < 0.3 and every.max_deg < 12.0
    assert still.p95_deg < 0.25 and still.max_deg < 1.5
    assert 0.5 < moving.median_deg < 4.0 and moving.compared > 20
    assert every.longest_above_warn_s < DEFAULTS.hold_s / 4  # measured 0.12 s above 5 deg
    reports = np.array([t for t, _ in run.crosscheck.reports])
    assert np.all(np.diff(reports) >= 1e9 / DEFAULTS.report_hz)


def test_px4_reader_names_the_file_and_what_is_wrong(tmp_path):
    garbage = tmp_path / "garbage.ulg"
    garbage.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(InputError, match=r"garbage\.ulg: cannot read as a ULog"):
        px4.read_px4(garbage)
    with pytest.raises(InputError, match=r"missing\.ulg: cannot read as a ULog"):
        px4.read_px4(tmp_path / "missing.ulg")


def test_broad_slices_against_optical_truth_give_no_warning_with_the_defaults():
    for name, rest_max_deg in (
        ("02_undisturbed_slow_rotation_B_36-46s", 0.6),
        ("16_undisturbed_fast_translation_B_31-39s", 0.8),
    ):
        trial = broad.read_broad(BROAD_SLICES / f"{name}.hdf5")
        run = broad.run_pipeline(trial)
        out, checker, moving = crosscheck_broad(trial, run, DEFAULTS)
        assert out.events == () and checker.counters.compared > 0
        rest = DifferenceFigures.of(out, DEFAULTS.warn_deg, ~moving)
        assert rest.compared > 0 and rest.max_deg < rest_max_deg
        assert DifferenceFigures.of(out, DEFAULTS.warn_deg).longest_above_warn_s < DEFAULTS.hold_s / 2
        # Against the truth sample each tick was taken at (broad.score), the same ticks give nearly the same angle.
        scored = broad.score(trial, run).error_deg[: len(out)]
        both = out.compared & np.isfinite(scored)
        assert np.median(np.abs(out.difference_deg[both] - scored[both])) < 0.05


def test_the_stand_in_autopilot_goes_stale_where_tracking_was_lost():
    trial = broad.read_broad(BROAD_SLICES / "02_undisturbed_slow_rotation_B_36-46s.hdf5")
    lost = trial.up_truth.copy()
    lost[1000:1500] = np.nan  # 1.75 s without optical tracking
    trial = broad.BroadTrial(trial.name, trial.sample_rate_hz, trial.accel_ms2, lost, trial.moving)
    t, roll, _ = broad_attitude(trial)
    assert np.isnan(roll).sum() > 0 and t.shape == roll.shape
    out, checker, _ = crosscheck_broad(trial, broad.run_pipeline(trial), DEFAULTS)
    gap = (out.t_ns > 1000 / trial.sample_rate_hz * 1e9) & (out.t_ns < 1500 / trial.sample_rate_hz * 1e9)
    assert gap.sum() > 50 and not out.compared[gap].any() and checker.counters.stale > 0


def test_longest_above_measures_runs_of_compared_ticks():
    t = np.arange(10, dtype=np.int64) * 100_000_000
    d = np.array([6, 6, 6, 1, 6, 6, 6, 6, np.nan, 6.0])
    compared = np.isfinite(d)
    assert longest_above_s(t, d, compared, 5.0) == pytest.approx(0.3)
    compared[5] = False
    assert longest_above_s(t, d, compared, 5.0) == pytest.approx(0.2)
    assert longest_above_s(t, d, compared, 7.0) == 0.0
    empty = CrossCheckOutput(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros(0, bool), (), ())
    assert DifferenceFigures.of(empty, 5.0).compared == 0


@pytest.mark.skipif(not PX4_LOG.exists(), reason=f"the PX4 sample log is not at {PX4_LOG} (shared data)")
def test_bench_section_tabulates_every_recording_and_plots_the_px4_log_against_ekf2(tmp_path):
    """The bench's cross-check section on the PX4 log and two BROAD slices, written beside an existing report."""
    from tiltlink.bench.crosscheck_report import PX4_PLOT, SECTION, bench_crosscheck

    report_md = tmp_path / "report.md"
    report_md.write_text("# tiltlink bench\n\n## Targets\n\nkept\n", encoding="utf-8")
    for _ in range(2):  # a second run replaces the section, keeps the rest
        report = bench_crosscheck(tmp_path, px4_log=PX4_LOG, broad_dir=BROAD_SLICES)
    text = report_md.read_text(encoding="utf-8")
    assert text.count(SECTION) == 1 and "## Targets\n\nkept" in text
    assert f"![{PX4_PLOT}]({PX4_PLOT})" in text
    assert (tmp_path / PX4_PLOT).read_bytes().startswith(b"\x89PNG") and (tmp_path / PX4_PLOT).stat().st_size > 20_000
    rows = [line.strip("|").split("|") for line in text.splitlines() if line.startswith("| PX4 ") or "| BROAD " in line]
    cells = {r[0].strip(): [c.strip() for c in r] for r in rows}
    assert set(cells) == {"PX4 sample", *(f"BROAD {p.stem}" for p in sorted(BROAD_SLICES.glob("*.hdf5")))}
    px4_row = cells["PX4 sample"]
    assert px4_row[1:3] == ["EKF2", "PX4"] and px4_row[-1] == "0"  # no warning with the defaults
    median, p95, most = (float(c.rstrip("°")) for c in px4_row[4:7])
    assert median < 0.15 and p95 < 0.3 and most < 12.0  # as test_px4_log_agrees_with_ekf2... measures
    assert all(cells[k][-1] == "0" for k in cells)
    assert "No recording raises a warning with the defaults" in text
    assert [c.warnings for c in report.cases] == [0] * len(cells)
    assert "| warn_deg | hold_s | half A | PX4 |" in text  # the slices: 02 and 16 are both in half A
    assert f"| {DEFAULTS.warn_deg:g} | {DEFAULTS.hold_s:g} | 0 of 2 | 0 of 1 |" in text  # as the defaults' run
    px4_case = next(c for c in report.cases if c.group == "PX4")
    strict = dataclasses.replace(DEFAULTS, warn_deg=0.02, hold_s=0.2)  # below EKF2's 0.05 deg median
    assert px4_case.warnings_with(strict) > 0 and px4_case.warnings_with(DEFAULTS) == 0  # the sweep's re-run warns


def test_bench_section_says_which_recordings_it_did_not_find(tmp_path):
    from tiltlink.bench.crosscheck_report import bench_crosscheck

    report = bench_crosscheck(tmp_path, px4_log=tmp_path / "none.ulg", broad_dir=tmp_path / "no-broad")
    text = (tmp_path / "report.md").read_text(encoding="utf-8")
    assert report.cases == [] and "Not found, so not in the table: the PX4 log" in text and "no-broad" in text
    assert "No recording raises" not in text and ".png" not in text
