"""What a new user runs into (issue 16, defect 10): each as a real ``tiltlink`` process where that is what they do.

Outputs that would overwrite the input, ``--out -``, unwritable outputs, Ctrl-C and SIGHUP, the
status line, a missing serial port, the flags after the subcommand, an all-rejected replay, and the
first things a stranger types (no arguments, a folder where a file goes).
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from installed import tiltlink_argv as _tiltlink
from tiltlink.drivers.serial_bridge import SerialSensor
from tiltlink.drivers.sim import SimSensor

from tiltlink.app.cli import build_parser, main
from tiltlink.app.health import Health
from tiltlink.app.status_line import StatusLine
from tiltlink.config import Config, SerialSettings, SimSettings, config_from_dict
from tiltlink.core.pipeline import Pipeline
from tiltlink.errors import DriverError
from tiltlink.samples import SampleBlock

RATE_HZ = 400.0


def _write_sim_csv(path: Path, seconds: float = 2.0, scale: float | None = None) -> Path:
    """The default sim's samples: volts, as the default [calibration] expects, or ``scale`` units per g."""
    sim = SimSensor(SimSettings(), realtime=False, clock_ns=lambda: 0)
    sim.open()
    block = sim.read(seconds)
    raw = block.accel_raw
    if scale is not None:
        c = Config().calibration
        raw = (raw - np.asarray(c.offset)) / np.asarray(c.gain) * scale  # in g, then in the new unit
    data = np.column_stack([block.t_mono_ns / 1e9, raw])
    np.savetxt(path, data, delimiter=",", header="time_s,x,y,z", comments="", fmt="%.17g")
    return path


def _run(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(_tiltlink(*args), capture_output=True, text=True, timeout=timeout, cwd=cwd)


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert "Traceback" not in stderr
    return lines[0]


# ----------------------------------------------------------------------------- replay X --out X


def test_replay_refuses_to_overwrite_its_input_in_a_real_process(tmp_path):
    csv_path = _write_sim_csv(tmp_path / "in.csv", 0.5)
    before = csv_path.read_bytes()
    done = _run("replay", "in.csv", "--out", "in.csv", cwd=tmp_path)
    assert done.returncode == 2
    line = _one_line(done.stderr)
    assert line.startswith("tiltlink: error: in.csv: --out is the same file as INPUT")
    assert csv_path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv"]


@pytest.mark.parametrize("how", ["spelled differently", "symlink", "hard link"])
def test_replay_refuses_an_output_that_is_the_input_under_another_name(tmp_path, capsys, how):
    csv_path = _write_sim_csv(tmp_path / "in.csv", 0.5)
    before = csv_path.read_bytes()
    if how == "spelled differently":
        out = tmp_path / "sub" / ".." / "in.csv"
        (tmp_path / "sub").mkdir()
    elif how == "symlink":
        out = tmp_path / "out.csv"
        out.symlink_to(csv_path)
    else:
        out = tmp_path / "out.csv"
        os.link(csv_path, out)
    assert main(["replay", str(csv_path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "is the same file as INPUT" in _one_line(err) and str(out) in err
    assert csv_path.read_bytes() == before


def test_replay_refuses_an_rrd_output_that_is_the_input_or_the_csv(tmp_path, capsys):
    csv_path = _write_sim_csv(tmp_path / "in.csv", 0.5)
    rrd = tmp_path / "in.rrd"
    assert main(["replay", str(csv_path), "--out", str(tmp_path / "a.csv"), "--rrd", str(rrd)]) == 0
    recorded = rrd.read_bytes()
    capsys.readouterr()
    assert main(["replay", str(rrd), "--out", str(tmp_path / "b.csv"), "--rrd", str(rrd)]) == 2
    assert "--rrd is the same file as INPUT" in _one_line(capsys.readouterr().err)
    assert rrd.read_bytes() == recorded
    out = tmp_path / "c.csv"
    out.write_text("kept\n")
    assert main(["replay", str(csv_path), "--out", str(out), "--rrd", str(out)]) == 2
    assert "--rrd is the same file as --out" in _one_line(capsys.readouterr().err)
    assert out.read_text() == "kept\n"


# ----------------------------------------------------------------------------- --out -


def test_replay_out_dash_writes_the_csv_to_stdout_and_only_logs_to_stderr(tmp_path):
    csv_path = _write_sim_csv(tmp_path / "in.csv", 1.0)
    to_file = _run("replay", "in.csv", "--out", "file.csv", cwd=tmp_path)
    assert to_file.returncode == 0, to_file.stderr
    done = _run("replay", "in.csv", "--out", "-", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout == (tmp_path / "file.csv").read_text()  # the same rows, byte for byte
    assert done.stdout.startswith("time_s,pitch_deg,") and len(done.stdout.splitlines()) == 1 + 50
    assert "INFO" in done.stderr and "-> stdout" in done.stderr and "time_s" not in done.stderr
    assert not (tmp_path / "-").exists() and not list(tmp_path.glob("*.partial"))
    assert csv_path.exists()


def test_replay_out_dash_into_a_closed_pipe_has_no_traceback(tmp_path):
    _write_sim_csv(tmp_path / "in.csv", 30.0)  # 1500 rows, more than a pipe holds
    with subprocess.Popen(
        _tiltlink("replay", "in.csv", "--out", "-"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
    ) as proc:
        assert proc.stdout is not None and proc.stderr is not None
        first = proc.stdout.readline()  # what `| head -1` does: one line, then close
        proc.stdout.close()
        err = proc.stderr.read().decode()
        assert proc.wait(timeout=60) == 0
    assert first.startswith(b"time_s,")
    assert "Traceback" not in err and "BrokenPipe" not in err, err


# ----------------------------------------------------------------------------- unwritable outputs


@pytest.mark.parametrize("where", ["no folder", "a folder", "not creatable"])
@pytest.mark.parametrize("option", ["--rrd", "--out"])
def test_an_unwritable_replay_output_is_exit_2_with_one_line_naming_it(tmp_path, where, option):
    _write_sim_csv(tmp_path / "in.csv", 0.5)
    target = {"no folder": "nodir/x.out", "a folder": str(tmp_path), "not creatable": "/proc/tiltlink-x.out"}[where]
    args = ["replay", "in.csv", "--out", "ok.csv", "--rrd", "ok.rrd"]
    args[args.index(option) + 1] = target
    done = _run(*args, cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    line = _one_line(done.stderr)
    assert line.startswith(f"tiltlink: error: {target}: ")
    assert not (tmp_path / "ok.csv").exists() and not (tmp_path / "ok.rrd").exists()  # refused before any work
    assert not list(tmp_path.rglob("*.partial")) and not Path(str(tmp_path) + ".partial").exists()


# ----------------------------------------------------------------------------- all ticks rejected


@pytest.mark.parametrize(
    ("scale", "config", "cause"),
    [
        (9.80665, "[calibration]\noffset = [0, 0, 0]\ngain = [1, 1, 1]\n", "units: |m| ~ 9.8"),
        (9.80665, None, "units: the samples look like m/s^2"),
        (1.0, None, "units: the samples look like g "),
        (1000.0, None, "units: the samples look like mg"),
        (1.0, "[calibration]\noffset = [0, 0, 0.3]\ngain = [1, 1, 1]\n", "calibration: |m| ~"),
    ],
    ids=["m/s2 with gain 1", "m/s2 with volt calibration", "g", "mg", "wrong offset"],
)
def test_a_replay_with_every_tick_rejected_warns_with_counts_and_the_likely_cause(tmp_path, scale, config, cause):
    _write_sim_csv(tmp_path / "in.csv", 1.0, scale=scale)
    args = ["replay", "in.csv", "--out", "out.csv", "-q"]  # -q: only warnings and errors on stderr
    if config is not None:
        (tmp_path / "cal.toml").write_text(config)
        args += ["--config", "cal.toml"]
    done = _run(*args, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    line = _one_line(done.stderr)
    assert "WARNING" in line and "every tick was rejected (50 ticks: norm_" in line, line
    assert f"likely cause: {cause}" in line, line
    valid = [row.split(",")[6] for row in (tmp_path / "out.csv").read_text().splitlines()[1:]]
    assert valid == ["0"] * 50


def test_a_normal_replay_gives_no_warning(tmp_path):
    _write_sim_csv(tmp_path / "in.csv", 3.0)  # longer than the start-up and the motion gate's 1 s window
    done = _run("replay", "in.csv", "--out", "out.csv", "-q", cwd=tmp_path)
    assert done.returncode == 0 and done.stderr == ""


# ----------------------------------------------------------------------------- Ctrl-C


def _fifo_feed(path: Path, rows: int, done: threading.Event) -> threading.Thread:
    """Writes a header and ``rows`` samples into the FIFO, then keeps it open (no EOF) until ``done``."""

    def feed() -> None:
        with contextlib.suppress(BrokenPipeError), open(path, "w", encoding="utf-8") as f:
            f.write("time_s,x,y,z\n")
            f.write("".join(f"{i / RATE_HZ:.4f},1.502,1.497,1.813\n" for i in range(rows)))
            f.flush()
            done.wait(120)  # the reader stops first (Ctrl-C): the rest of the rows meet a broken pipe

    thread = threading.Thread(target=feed, daemon=True)
    thread.start()
    return thread


def test_ctrl_c_in_replay_exits_130_keeping_complete_rows_and_the_rrd_footer(tmp_path):
    fifo = tmp_path / "live.csv"
    os.mkfifo(fifo)
    done = threading.Event()
    feeder = _fifo_feed(fifo, 200_000, done)  # > 2 chunks of the CSV reader; then the read blocks
    proc = subprocess.Popen(
        _tiltlink("replay", str(fifo), "--out", "out.csv", "--rrd", "new.rrd"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        partial = tmp_path / "out.csv.partial"
        while proc.poll() is None and not (partial.exists() and partial.stat().st_size > 100_000):
            threading.Event().wait(0.05)  # polling for the state to reach, not a timed assertion
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        done.set()
        if proc.poll() is None:
            proc.kill()
        feeder.join(5)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "tiltlink: interrupted", err
    assert "interrupted: out.csv has the first" in err
    lines = (tmp_path / "out.csv").read_text().splitlines()
    assert lines[0].startswith("time_s,") and len(lines) > 1000
    assert all(len(line.split(",")) == 10 for line in lines)  # complete rows only
    times = [float(line.split(",")[0]) for line in lines[1:]]
    assert times == sorted(times) and times[1] - times[0] == pytest.approx(0.02)
    store = rr.chunk.RrdReader(tmp_path / "new.rrd").store()  # needs the footer (its manifest)
    assert store is not None
    entities = {c.entity_path for c in rr.chunk.RrdReader(tmp_path / "new.rrd").stream()}
    assert "/sensor/raw" in entities and any(e.startswith("/replay/") for e in entities)
    assert not list(tmp_path.glob("*.partial"))


def _read_until(stream: io.TextIOBase, text: str) -> str:
    seen = ""
    while text not in seen:
        char = stream.read(1)
        assert char, f"the process ended before printing {text!r}: {seen!r}"
        seen += char
    return seen


def test_ctrl_c_in_calibrate_live_exits_130_and_keeps_the_accepted_poses(tmp_path):
    record = tmp_path / "poses.csv"
    (tmp_path / "still.toml").write_text("[sensor.sim]\nvibration_rms_g = 0.0\next_accel = false\n")
    args = ["calibrate", "poses", "--live", "--count", "6", "--record", str(record), "--config", "still.toml"]
    proc = subprocess.Popen(
        _tiltlink(*args, "--average-s", "0.3", "--settle-s", "0.2"),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    assert proc.stdin is not None and proc.stdout is not None
    seen = ""
    try:
        seen = _read_until(proc.stdout, "[1/6]")
        proc.stdin.write("\n")  # the sim puts itself into the first pose
        proc.stdin.flush()
        seen += _read_until(proc.stdout, "[2/6]")
        proc.send_signal(signal.SIGINT)  # waiting for Enter at the second pose
        # A Ctrl-C at a terminal leaves stdin open: wait for the exit before communicate() closes it, or
        # on a loaded machine the prompt's read can see end-of-file before Python runs the SIGINT handler.
        proc.wait(timeout=60)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == "tiltlink: interrupted"
    assert f"interrupted: the 1 accepted pose(s) are in {record}" in seen + out
    rows = record.read_text().splitlines()
    assert rows[0] == "time_s,x,y,z,temp_c,pose" or rows[0] == "time_s,x,y,z,pose"
    assert len(rows) > 10 and all(r.endswith(",level") for r in rows[1:])


def test_ctrl_c_in_bench_exits_130_without_a_traceback(tmp_path):
    from tiltlink.bench.report import missing_extra

    if missing_extra():
        pytest.skip(f"bench extra not installed: {missing_extra()}")
    proc = subprocess.Popen(
        _tiltlink("bench", "--quick", "--out", "b"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    assert proc.stdout is not None
    try:
        first = proc.stdout.readline()  # the bench has started its work
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert first.startswith("tiltlink bench --quick:")
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "tiltlink: interrupted", err


# ----------------------------------------------------------------------------- SIGHUP


def test_sighup_stops_run_cleanly_with_the_recording_footer(tmp_path):
    rrd = tmp_path / "hup.rrd"
    (tmp_path / "hup.toml").write_text(f'[rerun]\npath = "{rrd}"\n')
    proc = subprocess.Popen(
        _tiltlink("run", "--config", "hup.toml", "--connect", "udpout:127.0.0.1:9"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    assert proc.stderr is not None
    try:
        seen = []
        while not any("reading sim" in line for line in seen):  # the run loop has started
            line = proc.stderr.readline()
            assert line, seen
            seen.append(line)
        proc.send_signal(signal.SIGHUP)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "SIGHUP: stopping" in err and "stopped after" in err, err
    assert rr.chunk.RrdReader(rrd).store() is not None  # the footer's manifest is there
    assert "/sensor/raw" in {c.entity_path for c in rr.chunk.RrdReader(rrd).stream()}


# ----------------------------------------------------------------------------- the flags after the subcommand


def test_run_dash_v_after_the_subcommand_in_a_real_process(tmp_path):
    (tmp_path / "s.toml").write_text('[sensor]\ndriver = "serial"\n[sensor.serial]\nport = "/dev/ttyNOPE0"\n')
    args = ["--config", "s.toml", "--duration", "0.5", "--connect", "udpout:127.0.0.1:9"]
    done = _run("run", "-v", *args, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert " DEBUG tiltlink.app.run: sensor open failed" in done.stderr and "Traceback" not in done.stderr
    quiet = _run("run", *args, "-q", cwd=tmp_path)
    assert quiet.returncode == 0 and " INFO " not in quiet.stderr and " DEBUG " not in quiet.stderr


_SUBCOMMANDS = {
    "run": ["run"],
    "replay": ["replay", "in.csv", "--out", "o.csv"],
    "watch": ["watch"],
    "calibrate": ["calibrate", "level", "in.csv"],
    "bench": ["bench"],
    "sensors": ["sensors"],
}


@pytest.mark.parametrize("command", sorted(_SUBCOMMANDS))
@pytest.mark.parametrize(
    ("before", "after", "level"),
    [
        ([], ["-v"], "debug"),
        ([], ["--verbose"], "debug"),
        ([], ["-q"], "warning"),
        ([], ["--log-level", "error"], "error"),
        (["-v"], [], "debug"),  # before the subcommand: not undone by the subcommand's default
        (["-q"], [], "warning"),
        (["-q"], ["-v"], "debug"),  # the last one wins
        ([], [], "info"),
    ],
)
def test_the_logging_flags_are_accepted_after_every_subcommand(command, before, after, level):
    args = build_parser().parse_args([*before, *_SUBCOMMANDS[command], *after])
    assert args.command == command and args.log_level == level


# ----------------------------------------------------------------------------- status line


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _block(t0_ns: int, n: int, m_tilt_g: tuple[float, float, float]) -> SampleBlock:
    c = Config().calibration
    raw = np.asarray(c.offset) + np.asarray(c.gain) * np.asarray(m_tilt_g)  # FLU mount: tilt = sensor frame
    t = t0_ns + np.arange(n, dtype=np.int64) * round(1e9 / RATE_HZ)
    return SampleBlock(t_mono_ns=t, accel_raw=np.tile(raw, (n, 1)), temp_c=None, range_low=None, range_high=None)


def test_the_status_line_shows_dashes_and_the_reason_while_no_tick_is_valid():
    config = config_from_dict({"validity": {"motion_gate": False}})  # the first second valid: no window to fill
    pipeline = Pipeline(config, RATE_HZ)
    health = Health(config.mavlink, 0)
    term = _Terminal()
    line = StatusLine(term, None)
    shown: list[str] = []

    def refresh(now_ns: int) -> str:
        line.update(now_ns, pipeline, health)
        text = term.getvalue().rsplit("\r\x1b[K", 1)[-1]
        shown.append(text)
        return text

    assert "---  (starting)" in refresh(0)  # no tick yet
    level = pipeline.process(_block(0, 400, (0.0, 0.0, 1.0))).ticks
    assert level.valid[-1]
    assert "pitch   +0.00°  roll   +0.00°" in refresh(1_000_000_000)
    heavy = pipeline.process(_block(1_000_000_000, 400, (0.0, 0.5, 1.5))).ticks  # |m| ~ 1.58 g: norm_high
    assert heavy.valid.any() and not heavy.valid[len(heavy) // 2 :].any()  # valid while the filter moves
    assert "pitch " in refresh(2_000_000_000)  # a valid tick since the last refresh: its angles
    late = pipeline.process(_block(2_000_000_000, 400, (0.0, 0.5, 1.5))).ticks
    assert not late.valid.any()
    assert "---  (norm_high)" in refresh(3_000_000_000)  # not the last good angles
    assert all("nan" not in s for s in shown)
    assert len({s.index("rejected") for s in shown}) == 1  # the columns stay put


# ----------------------------------------------------------------------------- a missing serial port


def test_a_missing_serial_port_names_its_full_path_and_suggests_tiltlink_sensors(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for port, full in [("ttyNOPE9", f"{tmp_path}/ttyNOPE9"), ("/dev/ttyNOPE9", "/dev/ttyNOPE9")]:
        with pytest.raises(DriverError) as exc:
            SerialSensor(SerialSettings(port=port)).open()
        assert str(exc.value) == f"serial port {full} does not exist (`tiltlink sensors` lists the ports found)"
    with pytest.raises(DriverError) as exc:  # a bare name of a device that is under /dev
        SerialSensor(SerialSettings(port="null")).open()
    assert str(exc.value) == (
        f"serial port {tmp_path}/null does not exist (did you mean /dev/null? `tiltlink sensors` lists the ports found)"
    )


def test_run_with_a_missing_serial_port_logs_the_full_path_and_the_hint(tmp_path):
    (tmp_path / "s.toml").write_text(
        '[sensor]\ndriver = "serial"\n[sensor.serial]\nport = "/dev/serial/by-id/usb-NOPE"\n'
    )
    done = _run("run", "--config", "s.toml", "--duration", "1", "--connect", "udpout:127.0.0.1:9", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    lost = [line for line in done.stderr.splitlines() if "CRITICAL" in line]
    assert len(lost) == 1, done.stderr
    assert "sensor lost: serial port /dev/serial/by-id/usb-NOPE does not exist" in lost[0]
    assert "`tiltlink sensors`" in lost[0]


# ----------------------------------------------------------------------------- first tries


def test_tiltlink_with_no_arguments_lists_the_commands(tmp_path):
    done = _run(cwd=tmp_path)
    assert done.returncode == 2 and done.stdout == ""
    assert all(c in done.stderr for c in _SUBCOMMANDS) and "Traceback" not in done.stderr


def test_an_unknown_subcommand_is_exit_2_naming_the_choices(tmp_path):
    done = _run("replya", "in.csv", cwd=tmp_path)
    assert done.returncode == 2
    assert "invalid choice: 'replya'" in done.stderr and "'replay'" in done.stderr


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["bench", "--out", "/proc/tiltlink-bench"], "--out /proc/tiltlink-bench: cannot create the folder"),
        (["sensors", "--root", "nodir"], "--root nodir: no such folder"),
        (["replay", "in.csv", "--out", "o.csv", "--config", "nope.toml"], "nope.toml: no such config file"),
        (["replay", ".", "--out", "o.csv"], ".: a folder, not a regular file"),
        (["replay", "header.csv", "--out", "o.csv"], "header.csv: needs at least 2 samples"),
        (["replay", "empty.csv", "--out", "o.csv"], "empty.csv: empty file"),
        (["replay", "in.csv", "--out", "o.csv", "--rrd", "-"], "--rrd -: the Rerun recording goes to a file"),
        (["run", "--duration", "1", "--latency-out", "/proc/nodir/x.npy"], "--latency-out /proc/nodir/x.npy: no such"),
        (["replay", "in.rrd", "--out", "o.csv"], "in.rrd: not a readable Rerun recording: Failed to read RRD file"),
    ],
)
def test_first_mistakes_are_one_line_and_exit_2(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    _write_sim_csv(tmp_path / "in.csv", 0.2)
    (tmp_path / "header.csv").write_text("time_s,x,y,z\n")
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "in.rrd").write_text("time_s,x,y,z\n")  # a CSV named .rrd
    assert main(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("tiltlink: error: ") and message in line, line
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "-").exists()


# ----------------------------------------------------------------------------- calibrate --write comments

_STALE_CONFIG = """\
[sensor.sim]
realtime = false
vibration_rms_g = 0.0
ext_accel = false

[calibration]
# nominal values from the datasheet until calibrated
offset = [1.5, 1.5, 1.5]  # nominal values from the datasheet
gain = [0.3, 0.3, 0.3]  # nominal values from the datasheet
# m = T @ ((U - a) / b): what the keys below mean, still true after a fit
delta_u = 0.03  # a guess

[mount]
trim_roll_deg = 0.0  # not levelled yet
"""


def test_calibrate_write_replaces_the_comments_the_fit_made_wrong(tmp_path):
    config = tmp_path / "tiltlink.toml"
    config.write_text(_STALE_CONFIG)
    args = ["--config", "tiltlink.toml", "--average-s", "0.3", "--settle-s", "0.2", "--record", "three.csv"]
    recorded = subprocess.run(
        _tiltlink("calibrate", "three", "--live", *args),
        input="\n\n\n",
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert recorded.returncode == 0, recorded.stderr
    done = _run("calibrate", "three", "three.csv", "--config", "tiltlink.toml", "--write", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    report = {line.split()[0]: line for line in done.stdout.splitlines() if "(u = " in line}
    text = config.read_text()
    lines = {line.split(" = ")[0]: line for line in text.splitlines() if " = " in line}
    today = _utc_date()
    by = f"fitted by `tiltlink calibrate three` on {today} from three.csv, u = "
    assert "nominal" not in lines["offset"] and f"# a, zero-g output: {by}" in lines["offset"]
    assert "nominal" not in lines["gain"] and f"# b, output per g: {by}" in lines["gain"]
    u_a = lines["offset"].split("u = ")[1].split(", ")
    assert [float(x) for x in u_a] == pytest.approx(
        [float(report[f"a_{axis}"].split("(u = ")[1].rstrip(")")) for axis in "xyz"], rel=0.05
    )  # the report's uncertainties, to their 2 digits
    assert f"fitted by `tiltlink calibrate three` on {today} from three.csv" in lines["delta_u"]
    assert "# T, cross-axis: identity, not fitted by `tiltlink calibrate three`" in lines["misalignment"]
    assert f"# before `tiltlink calibrate three` on {today}: nominal values from the datasheet until calibrated" in text
    assert "# m = T @ ((U - a) / b): what the keys below mean, still true after a fit" in text  # not provenance
    assert "trim_roll_deg = 0.0  # not levelled yet" in text  # a key the fit did not set


def _utc_date() -> str:
    import datetime

    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")


def test_the_status_line_on_a_real_terminal_never_shows_nan(tmp_path):
    """`tiltlink run` with stderr on a pseudo-terminal and every tick rejected: ``---  (norm_high)``, no ``nan``."""
    import pty

    (tmp_path / "bad.toml").write_text("[calibration]\noffset = [0, 0, 0]\ngain = [1, 1, 1]\n[rerun]\nsink = 'off'\n")
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        _tiltlink("run", "--config", "bad.toml", "--duration", "2", "--connect", "udpout:127.0.0.1:9"),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=slave,
        cwd=tmp_path,
    )
    os.close(slave)
    chunks = []
    try:
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # EIO: the process has closed the terminal
                break
            if not chunk:
                break
            chunks.append(chunk)
        assert proc.wait(timeout=60) == 0
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    text = b"".join(chunks).decode(errors="replace")
    status = [part for part in text.split("\r\x1b[K") if " Hz  " in part]
    assert status, text
    assert "---  (norm_high)" in text and "nan" not in text, status


def test_replay_into_a_fifo_writes_through_it_and_leaves_it_a_fifo(tmp_path):
    """--out naming a FIFO (or /dev/null): written as it is; a file renamed over it would replace it."""
    import select
    import stat

    _write_sim_csv(tmp_path / "in.csv", 2.0)
    assert _run("replay", "in.csv", "--out", "file.csv", cwd=tmp_path).returncode == 0
    fifo = tmp_path / "rows.fifo"
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # open first, so the replay's open for writing succeeds
    got = bytearray()
    try:
        proc = subprocess.Popen(
            _tiltlink("replay", "in.csv", "--out", str(fifo)),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            cwd=tmp_path,
        )
        while True:
            finished = proc.poll() is not None
            select.select([reader], [], [], 0.05)  # wake when there is something to read (or the writer closed)
            try:
                chunk = os.read(reader, 65536)
            except BlockingIOError:
                chunk = b""
            got += chunk
            if finished and not chunk:
                break
        assert proc.stderr is not None
        err = proc.stderr.read().decode()
        proc.stderr.close()
    finally:
        os.close(reader)
    assert proc.returncode == 0, err
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert bytes(got) == (tmp_path / "file.csv").read_bytes()
    assert not list(tmp_path.glob("*.partial"))
