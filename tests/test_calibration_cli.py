"""`tiltlink calibrate`: file mode, live guided mode on the sim, reports, refusals (each with its message,
the config left byte-identical), --write keeping comments with a backup."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from calibration_data import (
    SIX_POSES,
    TILTED_POSES,
    blocks_from_sim,
    hold,
    make_sim,
    random_truth,
    with_,
    write_csv,
)

import tiltlink.calibration as cal
from tiltlink.app.calibrate import plan
from tiltlink.app.cli import main
from tiltlink.config import Config, load_config
from tiltlink.errors import InputError

TILTLINK = Path(sys.executable).with_name("tiltlink")

CONFIG_TEXT = """\
# my drone's tiltlink settings
[sensor.sim]
realtime = false  # as fast as read
offset = [1.531, 1.472, 1.508]  # this chip's true zero-g outputs
gain = [0.309, 0.291, 0.301]  # its true sensitivities
misalignment = [0.006, -0.004, 0.008]  # its true cross-axis terms
vibration_rms_g = 0.0  # motors off while calibrating
ext_accel = false

[calibration]
# nominal datasheet values until calibrated
offset = [1.5, 1.5, 1.5]  # volts
gain = [0.3, 0.3, 0.3]  # volts per g

[output]
rate_hz = 25.0  # a setting the calibration must not touch
"""


@pytest.fixture
def config_file(tmp_path: Path) -> Path:
    path = tmp_path / "tiltlink.toml"
    path.write_text(CONFIG_TEXT, encoding="utf-8")
    return path


def _truth():
    return random_truth(np.random.default_rng(77))


def _refused(capsys, argv, config_file: Path, message: str) -> None:
    before = config_file.read_bytes()
    assert main(argv + ["--config", str(config_file), "--write"]) == 2
    out, err = capsys.readouterr()
    assert "verdict: REFUSED" in out or "error" in err
    assert message in out + err, out + err
    assert err.startswith("tiltlink: error: ") and err.count("\n") == 1
    assert config_file.read_bytes() == before
    assert list(config_file.parent.glob("*.bak")) == []


# ----------------------------------------------------------------------------- file mode


def test_poses_from_a_file_writes_the_config_keeping_comments(tmp_path, config_file, capsys):
    truth = _truth()
    data = tmp_path / "poses.csv"
    write_csv(data, blocks_from_sim(make_sim(truth), SIX_POSES + TILTED_POSES))
    assert main(["calibrate", "poses", str(data)]) == 0  # without --write: report only
    out, _ = capsys.readouterr()
    assert "verdict: accepted" in out and "not written" in out
    for key in ("a_x", "b_z", "t_xy", "residual per pose", "delta_u", "worst-case angle error"):
        assert key in out
    before = config_file.read_text()
    assert main(["calibrate", "poses", str(data), "--config", str(config_file), "--write"]) == 0
    after = config_file.read_text()
    assert "# my drone's tiltlink settings" in after
    assert "# before `tiltlink calibrate poses` on " in after  # the old provenance line, kept as history
    assert ": nominal datasheet values until calibrated\n" in after
    assert "rate_hz = 25.0  # a setting the calibration must not touch" in after
    (backup,) = tmp_path.glob("tiltlink.toml.*.bak")
    assert backup.read_text() == before
    cal_settings = load_config(config_file).calibration
    assert cal_settings.offset == pytest.approx(truth.offset, abs=1e-4)
    assert cal_settings.gain == pytest.approx(truth.gain, abs=1e-4)
    xy, xz, yz = truth.misalignment
    assert np.array(cal_settings.misalignment) == pytest.approx(
        np.array([[1, xy, xz], [xy, 1, yz], [xz, yz, 1]]), abs=5e-4
    )
    assert 0.005 < cal_settings.delta_u < 0.02


def test_three_sweep_level_temperature_from_files(tmp_path, config_file, capsys):
    truth = with_(_truth(), misalignment=(0.0, 0.0, 0.0))
    sim = make_sim(truth)
    three = tmp_path / "three.csv"
    write_csv(three, blocks_from_sim(sim, [("level", 0, 0), ("pitch90", 0, 90), ("roll90", 90, 0)]))
    assert main(["calibrate", "three", str(three), "--config", str(config_file), "--write"]) == 0
    assert load_config(config_file).calibration.offset == pytest.approx(truth.offset, abs=2e-3)

    sweep = tmp_path / "sweep.csv"
    blocks = []
    for a in range(-90, 91, 15):
        blocks.append((f"p{a}", hold(sim, 0, a, 0.3).accel_raw, None, {"alpha_deg": a, "beta_deg": 0}))
    for b in range(-90, 91, 15):
        blocks.append((f"r{b}", hold(sim, b, 0, 0.3).accel_raw, None, {"alpha_deg": 0, "beta_deg": b}))
    write_csv(sweep, blocks, extra_columns=("alpha_deg", "beta_deg"))
    assert main(["calibrate", "sweep", str(sweep), "--config", str(config_file), "--write"]) == 0
    assert load_config(config_file).calibration.gain == pytest.approx(truth.gain, abs=2e-4)

    # Level: the chip sits 2 deg rolled and 1 deg pitched on a level vehicle.
    level = tmp_path / "level.csv"
    write_csv(level, blocks_from_sim(sim, [("level", 2.0, -1.0)]))
    assert main(["calibrate", "level", str(level), "--config", str(config_file), "--write"]) == 0
    mount = load_config(config_file).mount
    assert (mount.trim_roll_deg, mount.trim_pitch_deg) == pytest.approx((2.0, -1.0), abs=0.05)

    hot = with_(
        truth, report_temp=True, temp_start_c=15, temp_end_c=40, temp_ramp_s=60, offset_temp_g=(1e-3, 1e-3, 1e-3)
    )
    temp = tmp_path / "temp.csv"
    write_csv(temp, blocks_from_sim(make_sim(hot), [("level", 0, 0)], hold_s=60))
    assert main(["calibrate", "temperature", str(temp), "--config", str(config_file), "--write"]) == 0
    c = load_config(config_file).calibration
    assert c.offset_temp_coeffs[0][0] == pytest.approx(1e-3 * truth.gain[0], rel=0.1)
    out, _ = capsys.readouterr()
    assert out.count("verdict: accepted") == 4


# ----------------------------------------------------------------------------- refusals


def _poses_file(tmp_path, truth, plan_, name="poses.csv", hold_s=1.0, tweak=None):
    blocks = blocks_from_sim(make_sim(truth), plan_, hold_s)
    if tweak:
        blocks = tweak(blocks)
    path = tmp_path / name
    write_csv(path, blocks)
    return str(path)


def test_refused_too_few_distinct_poses(tmp_path, config_file, capsys):
    data = _poses_file(tmp_path, _truth(), SIX_POSES[:5] + [("again", 0, 5)])
    _refused(capsys, ["calibrate", "poses", data], config_file, "too few distinct poses: 5")


def test_refused_misalignment_asked_with_six_poses(tmp_path, config_file, capsys):
    data = _poses_file(tmp_path, _truth(), SIX_POSES)
    _refused(
        capsys, ["calibrate", "poses", data, "--misalignment"], config_file, "too few distinct poses for the cross-axis"
    )


def test_refused_ill_conditioned(tmp_path, config_file, capsys):
    near_level = [
        (f"p{i}", r, p)
        for i, (r, p) in enumerate(
            [(0, 0), (30, 0), (-30, 0), (0, 30), (0, -30), (21, 21), (-21, 21), (21, -21), (-21, -21)]
        )
    ]
    data = _poses_file(tmp_path, _truth(), near_level)
    _refused(capsys, ["calibrate", "poses", data], config_file, "the poses are not spread enough: the fit is ill-cond")


def test_refused_gain_near_zero(tmp_path, config_file, capsys):
    data = _poses_file(tmp_path, with_(_truth(), gain=(0.3, 0.006, 0.3)), SIX_POSES + TILTED_POSES)
    _refused(capsys, ["calibrate", "poses", data], config_file, "gain b_y = ")


def test_refused_residual_above_threshold(tmp_path, config_file, capsys):
    truth = _truth()

    def bump(blocks):  # someone leans on the table during one pose: 0.05 g extra along z
        label, u, temp, extra = blocks[0]  # level: along gravity
        blocks[0] = (label, u + 0.05 * np.array(truth.gain) * np.array([0, 0, 1]), temp, extra)
        return blocks

    data = _poses_file(tmp_path, truth, SIX_POSES + TILTED_POSES, tweak=bump)
    _refused(capsys, ["calibrate", "poses", data], config_file, "residual")


def test_refused_misalignment_of_several_degrees(tmp_path, config_file, capsys):
    data = _poses_file(tmp_path, with_(_truth(), misalignment=(0.1, 0.0, 0.0)), SIX_POSES + TILTED_POSES)
    _refused(capsys, ["calibrate", "poses", data], config_file, "cross-axis term t_xy = +0.10")


def test_refused_three_with_a_pose_set_up_wrong(tmp_path, config_file, capsys):
    data = _poses_file(tmp_path, _truth(), [("level", 0, 0), ("pitch90", 0, 90), ("roll90", 78, 0)])
    _refused(capsys, ["calibrate", "three", data], config_file, "deg away from its nominal direction")


def test_refused_sweep_that_does_not_tilt_enough(tmp_path, config_file, capsys):
    sim = make_sim(_truth())
    blocks = [
        (f"p{a}", hold(sim, 0, a, 0.2).accel_raw, None, {"alpha_deg": a, "beta_deg": 0}) for a in range(-10, 11, 5)
    ]
    blocks += [
        (f"r{b}", hold(sim, b, 0, 0.2).accel_raw, None, {"alpha_deg": 0, "beta_deg": b}) for b in range(-10, 11, 5)
    ]
    path = tmp_path / "sweep.csv"
    write_csv(path, blocks, extra_columns=("alpha_deg", "beta_deg"))
    _refused(capsys, ["calibrate", "sweep", str(path)], config_file, "the sweep does not tilt the x axis enough")


def test_refused_sweep_with_wrong_reference_angles(tmp_path, config_file, capsys):
    sim = make_sim(_truth())
    blocks = [
        (f"p{a}", hold(sim, 0, a, 0.2).accel_raw, None, {"alpha_deg": a + 20, "beta_deg": 0})
        for a in range(-90, 91, 30)
    ]
    blocks += [
        (f"r{b}", hold(sim, b, 0, 0.2).accel_raw, None, {"alpha_deg": 0, "beta_deg": b}) for b in range(-90, 91, 30)
    ]
    path = tmp_path / "sweep.csv"
    write_csv(path, blocks, extra_columns=("alpha_deg", "beta_deg"))
    _refused(capsys, ["calibrate", "sweep", str(path), "--paper"], config_file, "RMS residual")


def test_refused_temperature_span_too_small(tmp_path, config_file, capsys):
    warm = with_(_truth(), report_temp=True, temp_start_c=20, temp_end_c=25, temp_ramp_s=10)
    data = _poses_file(tmp_path, warm, [("level", 0, 0)], hold_s=10)
    _refused(capsys, ["calibrate", "temperature", data], config_file, "the temperature spans only 5.0 deg C")


def test_refused_temperature_gain_from_one_pose(tmp_path, config_file, capsys):
    warm = with_(_truth(), report_temp=True, temp_start_c=10, temp_end_c=40, temp_ramp_s=20)
    data = _poses_file(tmp_path, warm, [("level", 0, 0)], hold_s=20)
    _refused(capsys, ["calibrate", "temperature", data, "--temp-gain"], config_file, "cannot be told apart")


def test_refused_level_on_a_vehicle_that_is_not_level(tmp_path, config_file, capsys):
    data = _poses_file(tmp_path, _truth(), [("level", 60, 0)])
    _refused(capsys, ["calibrate", "level", data], config_file, "a trim must be within 45 deg")


@pytest.mark.parametrize(
    ("content", "argv_extra", "message"),
    [
        ("x,y,z\n1,2,3\n", ["poses"], "missing column(s) pose"),
        ("x,y,z,pose\n1,2,oops,a\n", ["poses"], ":2: column z: 'oops' is not a number"),
        ("x,y,z,pose\n1,2,3\n", ["poses"], ":2: 3 fields, the header has 4"),
        ("x,y,z,pose\n", ["poses"], "no data rows"),
        ("x,y,z,pose\n1,2,3,a\n1,2,3,a\n", ["poses"], "1 pose(s) given; the fit needs at least 6"),
        ("x,y,z,pose\n1,2,3,upside\n1,2,3,upside\n", ["three"], "pose 'upside' is not one of level, pitch90, roll90"),
        ("x,y,z\n1,2,3\n", ["temperature"], "missing column(s) temp_c"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, content, argv_extra, message):
    path = tmp_path / "bad.csv"
    path.write_text(content, encoding="utf-8")
    assert main(["calibrate", argv_extra[0], str(path), *argv_extra[1:]]) == 2
    _, err = capsys.readouterr()
    assert message in err and err.count("\n") == 1


def test_usage_errors(tmp_path, capsys):
    assert main(["calibrate", "poses"]) == 2
    assert "give either INPUT.csv or --live" in capsys.readouterr().err
    assert main(["calibrate", "poses", "x.csv", "--write"]) == 2
    assert "--write: needs --config FILE" in capsys.readouterr().err
    assert main(["calibrate", "poses", str(tmp_path / "none.csv")]) == 2
    assert "no such file" in capsys.readouterr().err


# ----------------------------------------------------------------------------- live, guided


def test_live_poses_on_the_sim_subprocess_writes_and_records(tmp_path, config_file):
    """The real process: prompts on stdout, Enter on stdin; the sim turns itself into each pose."""
    record = tmp_path / "rec.csv"
    proc = subprocess.run(
        [
            str(TILTLINK),
            "calibrate",
            "poses",
            "--live",
            "--config",
            str(config_file),
            "--record",
            str(record),
            "--write",
        ],
        input="\n" * 12,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("  accepted\n") == 12
    assert "[12/12] tilt6" in proc.stdout and "averaging [" in proc.stdout and "verdict: accepted" in proc.stdout
    c = load_config(config_file).calibration
    assert c.offset == pytest.approx((1.531, 1.472, 1.508), abs=2e-4)
    assert c.misalignment[0][1] == pytest.approx(0.006, abs=5e-4)
    # The recording redoes the same fit from the file.
    again = subprocess.run(
        [str(TILTLINK), "calibrate", "poses", str(record)], capture_output=True, text=True, timeout=60
    )
    assert again.returncode == 0
    assert (
        again.stdout.split("calibration: poses")[1]
        == proc.stdout.split("calibration: poses")[1].split("wrote")[0]
        + "not written (add --write --config FILE to update the config)\n"
    )


class _Person:
    """Stands in for the person handling the vehicle: turns the sim as asked, or not (a test double
    of the human, around a real SimSensor). ``script`` per prompt: "ok", "forget" (does not move it,
    so it repeats the previous pose) or "fidget" (sets it up, then starts turning it while it averages)."""

    def __init__(self, sim, script):
        self.sim = sim
        self.script = list(script)
        self.sample_rate_hz = sim.sample_rate_hz
        self._fidget_at = None
        self._t_s = 0.0  # sim time of the next sample

    def open(self):
        self.sim.open()

    def close(self):
        self.sim.close()

    def describe(self):
        return self.sim.describe()

    def move_to(self, roll, pitch, yaw=0.0, rate_deg_s=90.0):
        action = self.script.pop(0)
        if action == "forget":
            return
        reached = self.sim.move_to(roll, pitch, yaw, rate_deg_s=rate_deg_s)
        if action == "fidget":
            self._fidget_at = (reached + 1.0, roll, pitch + 30)  # while it averages

    def read(self, duration_s):
        block = self.sim.read(duration_s)
        self._t_s += len(block) / self.sample_rate_hz
        if self._fidget_at and self._t_s >= self._fidget_at[0]:
            _, roll, pitch = self._fidget_at
            self._fidget_at = None
            self.sim.move_to(roll, pitch, rate_deg_s=10.0)
        return block


def _live(tmp_path, config_file, method, answers, script, count=6, out=None, extra=()):
    import argparse

    from tiltlink.drivers.sim import SimSensor

    from tiltlink.app.calibrate import add_arguments, command

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        [
            method,
            "--live",
            "--config",
            str(config_file),
            "--record",
            str(tmp_path / "rec.csv"),
            "--count",
            str(count),
            *extra,
        ]
    )
    config = load_config(config_file)
    person = _Person(SimSensor(config.sensor.sim, realtime=False), script)
    out = io.StringIO() if out is None else out
    code = command(args, stdin=io.StringIO(answers), stdout=out, driver=person)
    return code, out.getvalue()


def test_live_rejects_a_repeated_pose_and_a_pose_that_moved(tmp_path, config_file):
    # Pose 2 (left): the person forgets to turn it -> repeats "level"; then does it. Pose 4: fidgets.
    script = ["ok", "forget", "ok", "ok", "fidget", "ok", "ok", "ok"]
    code, out = _live(tmp_path, config_file, "poses", "\n" * 8, script)
    assert code == 0
    assert "rejected: it repeats pose 'level'" in out
    assert "rejected: it moved during averaging" in out
    assert out.count("  accepted") == 6


def test_live_three_and_quit(tmp_path, config_file):
    code, out = _live(tmp_path, config_file, "three", "\n\n\n", ["ok"] * 3)
    assert code == 0 and "verdict: accepted" in out
    with pytest.raises(cal.CalibrationError, match="stopped by the user"):
        _live(tmp_path, config_file, "three", "\nq\n", ["ok"] * 3)
    with pytest.raises(InputError, match="stdin closed"):
        _live(tmp_path, config_file, "three", "\n", ["ok"] * 3)


def test_live_not_still_times_out_and_asks_again(tmp_path, config_file):
    text = config_file.read_text().replace("vibration_rms_g = 0.0", "vibration_rms_g = 0.3")
    config_file.write_text(text)
    out = io.StringIO()
    with pytest.raises(cal.CalibrationError, match="stopped by the user"):
        _live(tmp_path, config_file, "level", "\nq\n", ["ok"] * 2, out=out)
    assert "rejected: not still within 30 s (motors running? keep it still)" in out.getvalue()
    assert out.getvalue().count("[1/1] level") == 2  # asked again


def test_live_plans_follow_the_mount():
    frd = Config(mount=Config().mount.__class__(axes="FRD"))
    level = plan("three", frd)[0]
    assert level.gravity_tilt == pytest.approx([0, 0, -1])  # chip z up on a face-down chip: vehicle upside-down
    assert len(plan("poses", Config(), count=6)) == 6 and len(plan("poses", Config())) == 12


def test_live_sweep_takes_the_typed_reference_angle(tmp_path, config_file):
    from tiltlink.app.calibrate import read_input

    # 7 pitch steps and 7 roll steps of 30 deg; at the second prompt the person types the angle read.
    answers = "\n-61.5\n" + "\n" * 12
    code, out = _live(tmp_path, config_file, "sweep", answers, ["ok"] * 14, extra=("--step-deg", "30"))
    assert code == 0 and "verdict: accepted" in out
    data = read_input(tmp_path / "rec.csv", "sweep")
    assert -61.5 in set(data.alpha_deg.tolist()) and -60.0 not in set(data.alpha_deg.tolist())


def test_live_temperature_records_the_warm_up(tmp_path, config_file):
    text = config_file.read_text().replace(
        "ext_accel = false\n",
        "ext_accel = false\nreport_temp = true\ntemp_start_c = 10.0\ntemp_end_c = 40.0\ntemp_ramp_s = 60.0\n"
        "offset_temp_g = [0.001, 0.001, 0.001]\n",
    )
    config_file.write_text(text)
    code, out = _live(tmp_path, config_file, "temperature", "\n", ["ok"], count=1, extra=("--duration-s", "65"))
    assert code == 0 and "verdict: accepted" in out
    assert "c1_x" in out and "largest offset change" in out


def test_the_calibration_page_worked_example_runs_on_the_sim(tmp_path):
    """docs/calibration.md's walk-through on the sim, step by step, as a user would type it."""
    section = (Path(__file__).resolve().parents[1] / "docs" / "calibration.md").read_text(encoding="utf-8")
    section = section.split("## Worked example on the sim", 1)[1]
    blocks = [b.split("```", 1)[0] for b in section.split("```toml\n")[1:]]
    config = tmp_path / "sim-cal.toml"
    config.write_text(blocks[0], encoding="utf-8")

    def tiltlink(*argv, stdin=""):
        proc = subprocess.run(
            [str(TILTLINK), *argv], input=stdin, capture_output=True, text=True, timeout=300, cwd=tmp_path
        )
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    out = tiltlink("calibrate", "poses", "--live", "--config", "sim-cal.toml", "--record", "poses.csv", stdin="\n" * 12)
    assert "verdict: accepted" in out and "not written" in out
    assert "worst-case angle error over the sphere (3 u) = 0.024 deg" in out  # as the page shows
    tiltlink("calibrate", "poses", "poses.csv", "--config", "sim-cal.toml", "--write")
    assert load_config(config).calibration.offset == pytest.approx((1.531, 1.472, 1.508), abs=1e-4)
    tiltlink("calibrate", "level", "--live", "--config", "sim-cal.toml", "--write", stdin="\n")
    assert abs(load_config(config).mount.trim_roll_deg) < 0.05
    # The page says: add these lines to [sensor.sim] (the first table of the file).
    head, rest = config.read_text().split("\n[calibration]", 1)
    config.write_text(head + "\n" + blocks[1] + "\n[calibration]" + rest)
    out = tiltlink(
        "calibrate", "temperature", "--live", "--config", "sim-cal.toml", "--duration-s", "125", "--write", stdin="\n"
    )
    assert "c1_x            = +0.000309" in out
    assert load_config(config).calibration.offset_temp_coeffs[0][0] == pytest.approx(0.000309, abs=2e-6)


def test_poses_with_temp_c_are_corrected_by_the_configured_temperature_model(tmp_path, config_file, capsys):
    """A drifting chip recorded warm: with the drift in the config, the poses fit gives the 25 degC constants."""
    truth = with_(_truth(), report_temp=True, temp_start_c=35.0, temp_end_c=35.0, offset_temp_g=(1e-3, -1e-3, 1e-3))
    data = tmp_path / "warm.csv"
    write_csv(data, blocks_from_sim(make_sim(truth), SIX_POSES + TILTED_POSES))
    coeffs = [[1e-3 * b * s, 0.0, 0.0] for b, s in zip(truth.gain, (1, -1, 1))]
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in coeffs)
    config_file.write_text(
        config_file.read_text().replace(
            "gain = [0.3, 0.3, 0.3]  # volts per g\n",
            f"gain = [0.3, 0.3, 0.3]  # volts per g\noffset_temp_coeffs = [{rows}]\n",
        )
    )
    assert main(["calibrate", "poses", str(data), "--config", str(config_file), "--write"]) == 0
    c = load_config(config_file).calibration
    assert c.offset == pytest.approx(truth.offset, abs=1e-4)  # not the 10 mg warmer offsets
    assert c.temp_ref_c == 25.0 and c.offset_temp_coeffs[0][0] == pytest.approx(coeffs[0][0])


def test_the_calibrate_package_pins_its_public_names():
    """What the CLI and the tests import from ``tiltlink.app.calibrate``; its modules are an inside matter."""
    import tiltlink.app.calibrate as calibrate

    assert sorted(calibrate.__all__) == [
        "CalibrationData",
        "METHODS",
        "add_arguments",
        "command",
        "fit",
        "fitted_comment",
        "format_gyro_report",
        "format_report",
        "plan",
        "read_input",
        "updates_for",
        "write_config",
        "write_gyro_config",
    ]
    for name in calibrate.__all__:
        assert getattr(calibrate, name) is not None, name
    assert calibrate.METHODS == ("sweep", "three", "poses", "level", "temperature", "gyro", "align")
