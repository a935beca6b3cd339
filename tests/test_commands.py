"""COMMAND_LONG -> COMMAND_ACK over a real UDP socket (pymavlink as the GCS); message intervals;
run-time reconfiguration of the pipeline without a jump."""

from __future__ import annotations

import numpy as np
import pytest
from gcs_peer import GcsPeer
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.config import Config, MavlinkSettings, replace
from tiltlink.core import design, tilt
from tiltlink.core.pipeline import Pipeline
from tiltlink.mavlink import commands as cmd
from tiltlink.mavlink.commands import Commands, MessageIntervals
from tiltlink.mavlink.output import MavlinkOutput
from tiltlink.samples import SampleBlock, TickBatch

RATE_HZ = 400.0


def test_constants_equal_pymavlinks() -> None:
    assert cmd.MAV_CMD_PREFLIGHT_CALIBRATION == mavlink2.MAV_CMD_PREFLIGHT_CALIBRATION
    assert cmd.MAV_CMD_SET_MESSAGE_INTERVAL == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
    assert cmd.MAV_CMD_REQUEST_MESSAGE == mavlink2.MAV_CMD_REQUEST_MESSAGE
    for name in ("ACCEPTED", "TEMPORARILY_REJECTED", "DENIED", "UNSUPPORTED", "FAILED"):
        assert getattr(cmd, f"MAV_RESULT_{name}") == getattr(mavlink2, f"MAV_RESULT_{name}")
    assert cmd.MSG_ATTITUDE == mavlink2.MAVLINK_MSG_ID_ATTITUDE
    assert cmd.MSG_ATTITUDE_QUATERNION == mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    assert cmd.MSG_NAMED_VALUE_FLOAT == mavlink2.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT
    assert cmd.MSG_MESSAGE_INTERVAL == mavlink2.MAVLINK_MSG_ID_MESSAGE_INTERVAL
    assert cmd.MSG_HEARTBEAT == mavlink2.MAVLINK_MSG_ID_HEARTBEAT


def test_intervals_decimate_on_the_tick_grid() -> None:
    intervals = MessageIntervals()
    ticks_ns = [i * 20_000_000 for i in range(50)]  # 50 Hz for 1 s
    assert all(intervals.due(cmd.MSG_ATTITUDE, t) for t in ticks_ns)  # default: every tick
    assert intervals.set(cmd.MSG_ATTITUDE, 100_000) == cmd.MAV_RESULT_ACCEPTED  # 10 Hz
    assert sum(intervals.due(cmd.MSG_ATTITUDE, t) for t in ticks_ns) == 10
    assert intervals.set(cmd.MSG_ATTITUDE, -1) == cmd.MAV_RESULT_ACCEPTED
    assert not any(intervals.due(cmd.MSG_ATTITUDE, t) for t in ticks_ns)
    assert intervals.set(cmd.MSG_ATTITUDE, 0) == cmd.MAV_RESULT_ACCEPTED  # back to the default
    assert all(intervals.due(cmd.MSG_ATTITUDE, t) for t in ticks_ns)
    assert intervals.set(cmd.MSG_HEARTBEAT, 100_000) == cmd.MAV_RESULT_DENIED
    assert intervals.set(cmd.MSG_ATTITUDE, -5) == cmd.MAV_RESULT_DENIED


def test_unknown_commands_and_other_calibrations_are_unsupported() -> None:
    commands = Commands(MessageIntervals(), lambda *_: cmd.MAV_RESULT_ACCEPTED, lambda: cmd.MAV_RESULT_ACCEPTED)
    assert commands.handle(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1.0]) == cmd.MAV_RESULT_UNSUPPORTED
    assert commands.handle(cmd.MAV_CMD_PREFLIGHT_CALIBRATION, [1, 0, 0, 0, 0, 0, 0]) == cmd.MAV_RESULT_UNSUPPORTED
    assert commands.handle(cmd.MAV_CMD_PREFLIGHT_CALIBRATION, [0, 0, 0, 0, 1, 0, 0]) == cmd.MAV_RESULT_UNSUPPORTED
    assert commands.handle(cmd.MAV_CMD_PREFLIGHT_CALIBRATION, [0, 0, 0, 0, 2, 0, 0]) == cmd.MAV_RESULT_ACCEPTED
    without = Commands(MessageIntervals(), lambda *_: cmd.MAV_RESULT_ACCEPTED, None)
    assert without.handle(cmd.MAV_CMD_PREFLIGHT_CALIBRATION, [0, 0, 0, 0, 2, 0, 0]) == cmd.MAV_RESULT_UNSUPPORTED


# ----------------------------------------------------------------------------- over UDP, pymavlink as the GCS


def _ticks(roll_deg: np.ndarray, t0_ns: int = 10**12) -> TickBatch:
    roll = np.radians(roll_deg)
    m = tilt.gravity_from_roll_pitch(roll, np.zeros_like(roll))
    k = len(roll)
    mav_roll, mav_pitch = tilt.mav_roll_pitch_rad(m)
    pitch_deg, roll_deg3 = tilt.seed_angles_deg(m)
    return TickBatch(
        t_mono_ns=t0_ns + np.arange(k, dtype=np.int64) * 20_000_000,
        m_tilt=m,
        pitch_deg=pitch_deg,
        roll_deg=roll_deg3,
        mav_roll_rad=mav_roll,
        mav_pitch_rad=mav_pitch,
        quaternion=tilt.zero_yaw_quaternion(mav_roll, mav_pitch),
        rate_frd_rad_s=np.zeros((k, 3)),
        norm=np.ones(k),
        valid=np.ones(k, dtype=bool),
        reason=np.full(k, "", dtype=object),
    )


@pytest.fixture
def link():
    with GcsPeer() as gcs:
        out = MavlinkOutput(MavlinkSettings(connect=f"udpout:127.0.0.1:{gcs.port}"))
        out.open()
        levels: list[int] = []
        commands = Commands(out.intervals, out.request_message, lambda: levels.append(1) or cmd.MAV_RESULT_ACCEPTED)
        out.attach(None, commands, tick_period_us=20_000)
        out.send_heartbeat(critical=False)
        assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", out.poll)
        gcs.heartbeat()
        yield gcs, out, levels
        out.close()


def _command(
    gcs: GcsPeer,
    out: MavlinkOutput | None,
    command: int,
    *params: float,
    target: tuple[int, int] = (1, 191),
    timeout_s: float = 10.0,
):
    p = list(params) + [0.0] * (7 - len(params))
    gcs.send(gcs.mav.command_long_encode(*target, command, 0, *p))
    step = out.poll if out is not None else None
    return gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, step, timeout_s)


def test_set_message_interval_over_udp_changes_what_is_sent(link) -> None:
    gcs, out, _ = link
    ack = _command(gcs, out, cmd.MAV_CMD_SET_MESSAGE_INTERVAL, cmd.MSG_ATTITUDE, 100_000)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    ack = _command(gcs, out, cmd.MAV_CMD_SET_MESSAGE_INTERVAL, cmd.MSG_NAMED_VALUE_FLOAT, -1)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    out.send_ticks(_ticks(np.linspace(0, 10, 50)), epoch_ns=10**12)  # 1 s of 50 Hz ticks
    gcs.received.clear()
    gcs.wait_for(lambda m: False, out.poll, timeout_s=0.5)
    kinds = [m.get_type() for m in gcs.received]
    assert kinds.count("ATTITUDE") == 10 and kinds.count("ATTITUDE_QUATERNION") == 50
    assert "NAMED_VALUE_FLOAT" not in kinds
    # MESSAGE_INTERVAL reports it.
    ack = _command(gcs, out, cmd.MAV_CMD_REQUEST_MESSAGE, cmd.MSG_MESSAGE_INTERVAL, cmd.MSG_ATTITUDE)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    interval = [m for m in gcs.received if m.get_type() == "MESSAGE_INTERVAL"]
    interval = interval or [gcs.wait_for(lambda m: m.get_type() == "MESSAGE_INTERVAL", out.poll)]
    assert (interval[0].message_id, interval[0].interval_us) == (cmd.MSG_ATTITUDE, 100_000)


def test_request_message_sends_the_last_valid_tick(link) -> None:
    gcs, out, _ = link
    ack = _command(gcs, out, cmd.MAV_CMD_REQUEST_MESSAGE, cmd.MSG_ATTITUDE)
    assert ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED  # no tick yet
    out.send_ticks(_ticks(np.array([3.0, 7.5])), epoch_ns=10**12)
    gcs.wait_for(lambda m: False, out.poll, timeout_s=0.2)
    gcs.received.clear()
    ack = _command(gcs, out, cmd.MAV_CMD_REQUEST_MESSAGE, cmd.MSG_ATTITUDE)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    att = [m for m in gcs.received if m.get_type() == "ATTITUDE"]
    assert len(att) == 1 and att[0].roll == pytest.approx(np.radians(7.5), abs=1e-6) and att[0].time_boot_ms == 20
    ack = _command(gcs, out, cmd.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mavlink2.MAV_RESULT_DENIED
    gcs.received.clear()
    ack = _command(gcs, out, cmd.MAV_CMD_REQUEST_MESSAGE, cmd.MSG_HEARTBEAT)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED and any(m.get_type() == "HEARTBEAT" for m in gcs.received)


def test_unknown_command_is_acked_unsupported_and_level_calibration_runs(link) -> None:
    gcs, out, levels = link
    ack = _command(gcs, out, mavlink2.MAV_CMD_NAV_TAKEOFF)
    assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
    ack = _command(gcs, out, mavlink2.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 0, 0, 0, 2, 0, 0)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED and levels == [1]
    # Addressed to the autopilot (component 1) or broadcast to every component: not ours to answer.
    assert _command(gcs, out, mavlink2.MAV_CMD_NAV_TAKEOFF, target=(1, 1), timeout_s=0.5) is None
    assert _command(gcs, out, mavlink2.MAV_CMD_NAV_TAKEOFF, target=(1, 0), timeout_s=0.5) is None


def test_command_from_another_system_that_is_not_a_gcs_is_denied() -> None:
    with GcsPeer(system_id=9, component_id=1) as other:
        out = MavlinkOutput(MavlinkSettings(connect=f"udpout:127.0.0.1:{other.port}"))
        out.open()
        try:
            out.attach(None, Commands(out.intervals, out.request_message, None))
            out.send_heartbeat(critical=False)
            assert other.wait_for(lambda m: m.get_type() == "HEARTBEAT", out.poll)
            ack = _command(other, out, cmd.MAV_CMD_SET_MESSAGE_INTERVAL, cmd.MSG_ATTITUDE, -1)
            assert ack.result == mavlink2.MAV_RESULT_DENIED and out.intervals.intervals_us == {}
        finally:
            out.close()


# ----------------------------------------------------------------------------- reconfiguration, no jump


def _stream(seconds: float, seed: int = 3) -> list[SampleBlock]:
    """A slow roll (3 deg/s) and pitch wobble, with 150 Hz vibration and noise; raw in g (identity calibration)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE_HZ)
    t_s = np.arange(n) / RATE_HZ
    roll = np.radians(-10 + 3.0 * t_s)
    pitch = np.radians(5 * np.sin(0.4 * t_s))
    m = tilt.gravity_from_roll_pitch(roll, pitch)
    m = m + 0.3 * np.sin(2 * np.pi * 150 * t_s)[:, None] * np.array([0.6, 0.3, 1.0]) + rng.normal(0, 0.002, (n, 3))
    t_ns = 10**12 + np.round(t_s * 1e9).astype(np.int64)
    step = 37  # an odd block size, so that changes fall mid-way through the tick grid
    return [SampleBlock(t_ns[i : i + step], m[i : i + step]) for i in range(0, n, step)]


def _config(**sections: dict) -> Config:
    base = replace(Config(), calibration={"offset": (0.0, 0.0, 0.0), "gain": (1.0, 1.0, 1.0)})
    return replace(base, **sections) if sections else base


def _run(pipeline: Pipeline, blocks: list[SampleBlock], change_at: int | None = None, new: Config | None = None):
    out = []
    for i, block in enumerate(blocks):
        if change_at is not None and i == change_at:
            pipeline.reconfigure(new)
        out.append(pipeline.process(block).ticks)
    t = np.concatenate([k.t_mono_ns for k in out])
    roll = np.concatenate([np.degrees(k.mav_roll_rad) for k in out])
    return t, roll, np.concatenate([k.valid for k in out])


def test_a_cutoff_toggled_by_parameter_sets_is_designed_once_per_value() -> None:
    """Issue 16's flood: a rebuild designed the same Butterworth three times (~1.5 ms); now once per value, kept."""
    a, b = _config(filter={"cutoff_hz": 6.0}), _config(filter={"cutoff_hz": 7.0})
    pipeline = Pipeline(_config(), 400.0)
    fresh = Pipeline(b, 400.0)
    design._butter_lowpass_design.cache_clear()
    for i in range(100):
        pipeline.reconfigure(a if i % 2 == 0 else b)
    assert design._butter_lowpass_design.cache_info().misses == 2  # 6 Hz and 7 Hz, one design each
    ours, new = pipeline._state.lowpass.settings, fresh._state.lowpass.settings
    assert [list(row) for row in ours.sos] == [list(row) for row in new.sos]  # what a new pipeline at 7 Hz has
    sos = design.butter_lowpass_sos(2, 6.0, 400.0)
    sos[:] = 0.0  # a copy: the kept design is not changed
    assert np.array_equal(design.butter_lowpass_sos(2, 6.0, 400.0)[0, :3] > 0, [True, True, True])


@pytest.mark.parametrize(
    "change",
    [{"filter": {"cutoff_hz": 1.5}}, {"filter": {"cutoff_hz": 12.0, "order": 4}}, {"output": {"rate_hz": 20.0}}],
)
def test_filter_and_rate_changes_do_not_jump_and_converge_to_the_new_settings(change: dict) -> None:
    blocks = _stream(12.0)
    change_at = len(blocks) // 3  # at 4 s
    # A new output rate is compared with ticks at every sample: lag compensation (issue 8) predicts with the
    # Kalman rate, which depends on the tick rate, so that case pins the fixed low-pass alone.
    pin = {"filter": {"lag_compensation": False}} if "output" in change else {}
    old, new = _config(**pin), _config(**change, **pin)
    t, roll, _ = _run(Pipeline(old, RATE_HZ), blocks, change_at, new)
    t_change = int(blocks[change_at].t_mono_ns[0])
    step_before = np.abs(np.diff(roll[t < t_change]))[-50:].max()
    i = int(np.searchsorted(t, t_change))
    jump = abs(roll[i] - roll[i - 1])
    assert jump < 3 * step_before + 0.05, (jump, step_before)
    # A fresh pipeline with the new settings from the start: the same ticks once the old state has faded.
    # A new output rate starts its grid at the last tick: the reference ticks at every sample instead.
    reference = _config(output={"rate_hz": RATE_HZ}, **pin) if "output" in change else new
    t_ref, roll_ref, _ = _run(Pipeline(reference, RATE_HZ), blocks)
    late = t > t_change + 4_000_000_000
    common, a, b = np.intersect1d(t[late], t_ref, return_indices=True)
    assert len(common) > 50 and len(common) == late.sum()
    np.testing.assert_allclose(roll[late][a], roll_ref[b], atol=1e-6)
    if "output" in change:
        assert np.all(np.diff(t[t > t_change]) == 50_000_000)


def test_trim_change_rotates_the_state_exactly_and_delta_u_applies_at_once() -> None:
    blocks = [SampleBlock(b.t_mono_ns, 1.05 * b.accel_raw) for b in _stream(6.0)]  # |m| = 1.05
    change_at = len(blocks) // 2
    # The fixed low-pass alone (issue 8's lag compensation off): with it the output also depends on the
    # Kalman rate, whose history differs here (no valid tick before the change in one run, all in the other).
    fixed = {"lag_compensation": False}
    new = _config(
        mount={"trim_roll_deg": 4.0},
        calibration={"offset": (0.0,) * 3, "gain": (1.0,) * 3, "delta_u": 0.1},
        filter=fixed,
    )
    t, roll, valid = _run(Pipeline(_config(filter=fixed), RATE_HZ), blocks, change_at, new)
    t_ref, roll_ref, valid_ref = _run(Pipeline(new, RATE_HZ), blocks)
    after = t >= blocks[change_at].t_mono_ns[0]
    # The filter is linear: the rotated state is the state the new trim would have had all along.
    np.testing.assert_allclose(roll[after], roll_ref[after], atol=1e-9)
    assert np.array_equal(valid[after], valid_ref[after])
    assert np.all(valid[after]) and not np.any(valid[~after])  # |m| = 1.05 fails delta_u 0.03, passes 0.1


# ----------------------------------------------------------------------------- on a running `tiltlink run`


# Real processes, ptys and sockets on a shared 2-core machine: a rare load-induced miss is retried.
@pytest.mark.flaky(reruns=2)
def test_commands_and_parameters_on_a_running_tiltlink(tmp_path) -> None:
    """pymavlink as the GCS of a real `tiltlink run`: list, message interval, unknown command, level calibration."""
    import math
    import subprocess
    import sys
    from pathlib import Path

    import tomlkit

    from tiltlink.mavlink.params import PARAMS

    roll_deg, pitch_deg = 3.0, -2.0
    csv, config = tmp_path / "tilted.csv", tmp_path / "tiltlink.toml"  # 60 s: outlasts a slow test body
    m = tilt.gravity_from_roll_pitch(math.radians(roll_deg), math.radians(pitch_deg)).tolist()
    csv.write_text(
        "time_s,x,y,z\n" + "".join(f"{i / RATE_HZ:.6f},{m[0]!r},{m[1]!r},{m[2]!r}\n" for i in range(60 * int(RATE_HZ)))
    )
    config.write_text(
        f'# bench vehicle\n[sensor]\ndriver = "csv"\n[sensor.csv]\npath = "{csv}"\n'
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        "[mount]  # how the board sits\ntrim_roll_deg = 0.0  # set by the level calibration\n"
        '[rerun]\nsink = "off"\n[mavlink]\npersist_params = true\n',
        encoding="utf-8",
    )
    with GcsPeer() as gcs:
        proc = subprocess.Popen(
            [str(Path(sys.executable).with_name("tiltlink")), "run", "--config", str(config)]
            + ["--connect", f"udpout:127.0.0.1:{gcs.port}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191, timeout_s=10)
            gcs.heartbeat()
            # Every parameter, exact count and indices.
            gcs.send(gcs.mav.param_request_list_encode(1, 0))
            seen: dict[int, str] = {}
            while len(seen) < len(PARAMS) and gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE", timeout_s=5.0):
                seen.update({m.param_index: m.param_id for m in gcs.received if m.get_type() == "PARAM_VALUE"})
            seen.update({m.param_index: m.param_id for m in gcs.received if m.get_type() == "PARAM_VALUE"})
            assert seen == {i: p.name for i, p in enumerate(PARAMS)}
            # ATTITUDE at 10 Hz, the quaternion still at every tick.
            ack = _command(gcs, None, cmd.MAV_CMD_SET_MESSAGE_INTERVAL, cmd.MSG_ATTITUDE, 100_000)
            assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
            gcs.received.clear()
            gcs.wait_for(lambda m: False, timeout_s=1.5)
            # Judged on the sender's clock (time_boot_ms), not on arrival: a loaded machine delivers in bursts.
            att_ms = np.array([m.time_boot_ms for m in gcs.received if m.get_type() == "ATTITUDE"])
            quat_ms = np.array([m.time_boot_ms for m in gcs.received if m.get_type() == "ATTITUDE_QUATERNION"])
            assert len(att_ms) >= 5 and np.all(np.diff(att_ms)[1:] == 100), att_ms
            assert len(quat_ms) >= 25 and np.all(np.diff(quat_ms) == 20), quat_ms
            assert _command(gcs, None, mavlink2.MAV_CMD_DO_SET_SERVO, 1, 1500).result == mavlink2.MAV_RESULT_UNSUPPORTED
            # Level calibration: the tilted mount reads level afterwards, and the trim is in the file.
            before = [m for m in gcs.received if m.get_type() == "ATTITUDE"][-1]
            assert math.degrees(before.roll) == pytest.approx(roll_deg, abs=0.01)
            ack = _command(gcs, None, mavlink2.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 0, 0, 0, 2, 0, 0)
            assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
            after = gcs.wait_for(lambda m: m.get_type() == "ATTITUDE" and m.time_boot_ms > before.time_boot_ms + 200)
            assert math.degrees(after.roll) == pytest.approx(0.0, abs=0.01)
            assert math.degrees(after.pitch) == pytest.approx(0.0, abs=0.01)
            announced = {m.param_id: m.param_value for m in gcs.received if m.get_type() == "PARAM_VALUE"}
            assert announced["TILT_TRIM_ROLL"] == pytest.approx(roll_deg, abs=1e-4)
            assert announced["TILT_TRIM_PITCH"] == pytest.approx(pitch_deg, abs=1e-4)
        finally:
            proc.terminate()
            _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    doc = tomlkit.parse(config.read_text(encoding="utf-8"))
    assert doc["mount"]["trim_roll_deg"] == pytest.approx(roll_deg, abs=1e-4)
    assert doc["mount"]["trim_pitch_deg"] == pytest.approx(pitch_deg, abs=1e-4)
    assert "# set by the level calibration" in config.read_text(encoding="utf-8")


def test_requests_before_the_services_exist_are_answered_when_they_start():
    """A GCS that asks while the sensor is not open yet (start-up, or missing) is answered late, not never."""
    with GcsPeer() as gcs:
        out = MavlinkOutput(MavlinkSettings(connect=f"udpout:127.0.0.1:{gcs.port}"))
        out.open()
        try:
            out.send_heartbeat(critical=True)
            assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", out.poll)
            gcs.heartbeat()
            gcs.send(gcs.mav.command_long_encode(1, 191, mavlink2.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0))
            assert gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK", out.poll, timeout_s=0.5) is None
            out.attach(None, Commands(out.intervals, out.request_message, lambda: cmd.MAV_RESULT_ACCEPTED))
            ack = gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK", out.poll)
            assert ack is not None and ack.command == mavlink2.MAV_CMD_DO_SET_SERVO
            assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
        finally:
            out.close()


# ----------------------------------------------------------------------------- hostile commands (issue 16)

NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    ("command", "params"),
    [
        (cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (NAN, 100_000)),
        (cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (cmd.MSG_ATTITUDE, INF)),
        (cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (-INF, 0)),
        (cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (cmd.MSG_ATTITUDE, 3e9)),  # beyond MESSAGE_INTERVAL's int32
        (cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (cmd.MSG_ATTITUDE, -2)),
        (cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (2.0**24, 0)),  # beyond a 24-bit message id
        (cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (30.5, 0)),
        (cmd.MAV_CMD_REQUEST_MESSAGE, (NAN,)),
        (cmd.MAV_CMD_REQUEST_MESSAGE, (INF,)),
        (cmd.MAV_CMD_REQUEST_MESSAGE, (-1,)),
        (cmd.MAV_CMD_REQUEST_MESSAGE, (cmd.MSG_MESSAGE_INTERVAL, -1)),  # MESSAGE_INTERVAL.message_id is uint16
        (cmd.MAV_CMD_REQUEST_MESSAGE, (cmd.MSG_MESSAGE_INTERVAL, 65536)),
        (cmd.MAV_CMD_REQUEST_MESSAGE, (cmd.MSG_MESSAGE_INTERVAL, NAN)),
    ],
)
def test_hostile_command_parameters_are_denied(command: int, params: tuple[float, ...]) -> None:
    asked = []
    commands = Commands(MessageIntervals(), lambda *a: asked.append(a) or cmd.MAV_RESULT_ACCEPTED)
    assert commands.handle(command, params) == cmd.MAV_RESULT_DENIED
    assert asked == [] and commands.intervals.intervals_us == {}


def test_issue_16_commands_are_denied_over_udp_and_the_output_goes_on(link) -> None:
    """Each of these crashed `tiltlink run` (int() of NaN/inf, struct.error packing MESSAGE_INTERVAL)."""
    gcs, out, _ = link
    for params in [(cmd.MSG_ATTITUDE, NAN), (NAN, 0), (INF, 0), (-INF, 0)]:
        assert _command(gcs, out, cmd.MAV_CMD_SET_MESSAGE_INTERVAL, *params).result == mavlink2.MAV_RESULT_DENIED
    for params in [(NAN,), (INF,), (cmd.MSG_MESSAGE_INTERVAL, -1), (cmd.MSG_MESSAGE_INTERVAL, INF)]:
        assert _command(gcs, out, cmd.MAV_CMD_REQUEST_MESSAGE, *params).result == mavlink2.MAV_RESULT_DENIED
    ack = _command(gcs, out, cmd.MAV_CMD_SET_MESSAGE_INTERVAL, cmd.MSG_ATTITUDE, 3e9)
    assert ack.result == mavlink2.MAV_RESULT_DENIED and out.intervals.intervals_us == {}
    ack = _command(gcs, out, cmd.MAV_CMD_REQUEST_MESSAGE, cmd.MSG_MESSAGE_INTERVAL, cmd.MSG_ATTITUDE)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    interval = gcs.wait_for(lambda m: m.get_type() == "MESSAGE_INTERVAL", out.poll, timeout_s=2.0) or next(
        m for m in gcs.received if m.get_type() == "MESSAGE_INTERVAL"
    )
    assert (interval.message_id, interval.interval_us) == (cmd.MSG_ATTITUDE, 20_000)  # the default: every tick
    assert out.counters.input_errors == 0


def test_a_handler_that_raises_is_logged_once_counted_and_acked_failed(caplog) -> None:
    """The last-resort guard of poll(): a bug in any handler never stops the loop (issue 16)."""

    def broken_level() -> int:
        raise ZeroDivisionError("a bug in the level calibration")

    with GcsPeer() as gcs:
        out = MavlinkOutput(MavlinkSettings(connect=f"udpout:127.0.0.1:{gcs.port}"))
        out.open()
        try:
            out.attach(None, Commands(out.intervals, out.request_message, broken_level), tick_period_us=20_000)
            out.send_heartbeat(critical=False)
            assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", out.poll)
            gcs.heartbeat()
            with caplog.at_level("ERROR", logger="tiltlink.mavlink.input"):
                for _ in range(3):
                    ack = _command(gcs, out, cmd.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 0, 0, 0, 2, 0, 0)
                    assert ack.result == mavlink2.MAV_RESULT_FAILED
            errors = [r for r in caplog.records if r.levelname == "ERROR"]
            assert len(errors) == 1, errors  # rate-limited: one line per 10 s
            assert "COMMAND_LONG from 255/190" in errors[0].getMessage()
            assert "ZeroDivisionError: a bug in the level calibration" in errors[0].getMessage()
            assert "\n" not in errors[0].getMessage()
            assert out.counters.input_errors == 3
            # And everything else goes on.
            ack = _command(gcs, out, cmd.MAV_CMD_SET_MESSAGE_INTERVAL, cmd.MSG_ATTITUDE, 100_000)
            assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        finally:
            out.close()


def test_command_int_is_answered_like_command_long(link) -> None:
    """A GCS may send COMMAND_INT (x, y: int32 in place of param5, param6); it gets a COMMAND_ACK too."""
    gcs, out, levels = link

    def command_int(command: int, p1: float = 0, p2: float = 0, x: int = 0, y: int = 0, target=(1, 191)):
        frame = mavlink2.MAV_FRAME_MISSION
        gcs.send(gcs.mav.command_int_encode(*target, frame, command, 0, 0, p1, p2, 0, 0, x, y, 0))
        return gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, out.poll, 5.0)

    assert command_int(cmd.MAV_CMD_SET_MESSAGE_INTERVAL, cmd.MSG_ATTITUDE, 100_000).result == cmd.MAV_RESULT_ACCEPTED
    assert out.intervals.intervals_us == {cmd.MSG_ATTITUDE: 100_000}
    assert command_int(cmd.MAV_CMD_SET_MESSAGE_INTERVAL, NAN, 0).result == cmd.MAV_RESULT_DENIED
    assert command_int(cmd.MAV_CMD_PREFLIGHT_CALIBRATION, x=2).result == cmd.MAV_RESULT_ACCEPTED and levels == [1]
    assert command_int(cmd.MAV_CMD_PREFLIGHT_CALIBRATION, x=2**31 - 1).result == cmd.MAV_RESULT_UNSUPPORTED
    assert command_int(mavlink2.MAV_CMD_NAV_TAKEOFF).result == cmd.MAV_RESULT_UNSUPPORTED
    assert command_int(mavlink2.MAV_CMD_NAV_TAKEOFF, target=(1, 1)) is None  # the autopilot's, not ours
