"""The cross-check end to end (issue 20): a real `tiltlink run` on the calm sim beside a fake autopilot
(pymavlink, its own UDP socket on 127.0.0.1) whose ATTITUDE is the sim's truth.

The autopilot puts tiltlink's sample clock on its own from tiltlink's ATTITUDE (arrival minus
time_boot_ms, the smallest seen), so its ATTITUDE agrees with tiltlink within noise. Then, by
phase (seconds from tiltlink's first ATTITUDE):

  agree      0.0-1.5  truth                                   no warning
  depart     1.5-3.0  roll + 10 deg                           a WARNING within hold_s + 0.5 s
  agree      3.0-4.5  truth                                   a recovery notice
  stale      4.5-6.0  roll + 10 deg, one message a second     no warning (stale_s = 0.5 s)
  invalid    6.0-8.5  armed quadrotor: tiltlink's accel-only  no warning
                      ticks are rejected as airborne; roll
                      + 10 deg from 6.5 to 8.0 at 50 Hz
  agree      8.5-     disarmed, truth                         no warning
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from autopilot_peer import AutopilotPeer
from installed import tiltlink_argv
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import load_config

pytestmark = pytest.mark.slow

RUN_S = 12.0
HOLD_S = 0.5
DEPART_DEG = 10.0
CONFIG = f"""
[sensor.sim]
vibration_rms_g = 0.0
ext_accel = false
profile = "static"  # a still pose for the whole run: tiltlink's ticks valid, so the hold runs uninterrupted
hold_s = [60.0, 60.0]
[crosscheck]
warn_deg = 5.0
hold_s = {HOLD_S}
stale_s = 0.5
min_interval_s = 0.5
"""


def _phase(t_s: float) -> tuple[float, float, bool]:
    """(roll offset deg, ATTITUDE period s, armed) at t_s after tiltlink's first ATTITUDE."""
    if 1.5 <= t_s < 3.0:
        return DEPART_DEG, 0.02, False
    if 4.5 <= t_s < 6.0:
        return DEPART_DEG, 1.0, False
    if 6.0 <= t_s < 8.5:
        return (DEPART_DEG if 6.5 <= t_s < 8.0 else 0.0), 0.02, True
    return 0.0, 0.02, False


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """{peer, returncode, stderr, start (host s of tiltlink's first ATTITUDE)}."""
    tmp = tmp_path_factory.mktemp("crosscheck")
    config_path = Path(tmp / "tiltlink.toml")
    rrd = tmp / "run.rrd"
    config_path.write_text(f'[rerun]\npath = "{rrd}"\n' + CONFIG)
    sim = SimSensor(load_config(config_path).sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    peer = AutopilotPeer()
    argv = tiltlink_argv(
        "run", "--config", str(config_path), "--duration", str(RUN_S), "--connect", f"udpout:127.0.0.1:{peer.port}"
    )
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp, text=True)
    epoch_s = start_s = None  # tiltlink's time_boot 0 on our clock; its first ATTITUDE
    next_heartbeat_s = next_attitude_s = 0.0
    deadline = time.monotonic() + RUN_S + 40
    while proc.poll() is None and time.monotonic() < deadline:
        for arrival, msg in peer.pump():
            if msg.get_type() == "ATTITUDE" and msg.get_srcComponent() == 191:
                estimate = arrival - msg.time_boot_ms / 1000
                epoch_s = estimate if epoch_s is None else min(epoch_s, estimate)
                start_s = arrival if start_s is None else start_s
        now = time.monotonic()
        offset_deg, period_s, peer.armed = _phase(now - start_s) if start_s is not None else (0.0, 0.02, False)
        if now >= next_heartbeat_s:
            peer.heartbeat()
            next_heartbeat_s = now + 0.2
        if epoch_s is not None and now >= next_attitude_s:
            roll_deg, pitch_deg = sim.truth_mav_deg(np.array([now - epoch_s]))
            roll = np.radians(roll_deg[0] + offset_deg)
            peer.send(
                peer.mav.attitude_encode(round((now - epoch_s) * 1000), roll, np.radians(pitch_deg[0]), 0, 0, 0, 0)
            )
            next_attitude_s = now + period_s
    if proc.poll() is None:
        proc.kill()
    _, err = proc.communicate(timeout=10)
    for _ in range(20):
        peer.pump()
    peer.close()
    return {
        "peer": peer,
        "returncode": proc.returncode,
        "stderr": err,
        "start": start_s,
        "rrd": rrd,
        "config": config_path,
    }


def _rrd_series(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(t timeline ns, values (N, K)) of an entity's scalars, in time order (rerun's reader, not tiltlink's)."""
    times, rows = [], []
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path == "/" + entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            times.append(batch.column("t").cast(pa.int64()).to_numpy())
            column = batch.column("Scalars:scalars")
            rows.append(column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), -1))
    assert times, f"{entity} not in {path}"
    t = np.concatenate(times)
    order = np.argsort(t, kind="stable")
    return t[order], np.concatenate(rows)[order]


def _rrd_values(path: Path, entity: str) -> np.ndarray:
    """Every scalar of an entity in the recording, in file order."""
    rows = []
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path == "/" + entity and not chunk.is_static:
            rows.append(chunk.to_record_batch().column("Scalars:scalars").flatten().to_numpy(zero_copy_only=False))
    return np.concatenate(rows) if rows else np.zeros(0)


def _crosscheck_texts(run) -> list[tuple[float, str]]:
    """(phase time s, text) of the cross-check's STATUSTEXTs."""
    return [(t - run["start"], m.text) for t, m in run["peer"].of_type("STATUSTEXT") if "autopilot" in m.text]


def test_the_run_ends_cleanly(run):
    assert run["returncode"] == 0, run["stderr"]
    assert run["start"] is not None, run["stderr"]


def test_a_10_deg_departure_warns_within_hold_s_and_recovers_when_it_comes_back(run):
    texts = _crosscheck_texts(run)
    warnings = [(t, text) for t, text in texts if "differs" in text]
    recoveries = [(t, text) for t, text in texts if "agrees" in text]
    assert len(warnings) == 1 and len(recoveries) == 1, texts
    # Issue 20: within hold_s + 0.5 s. STATUSTEXT is limited to one a second on the link ([mavlink]
    # statustext_min_interval_s), so any other STATUSTEXT just before would hold the warning back; none is
    # due here (the motion gate's start-up window is not a rejection to warn of: tiltlink/app/health.py).
    assert 1.5 <= warnings[0][0] <= 1.5 + HOLD_S + 0.5, texts
    assert 3.0 <= recoveries[0][0] <= 4.5, texts


def test_no_warning_while_agreeing_stale_or_invalid(run):
    texts = _crosscheck_texts(run)
    assert [text for t, text in texts if not 1.5 <= t <= 4.5] == [], texts
    # The invalid phase was invalid: tiltlink sent no ATTITUDE while the autopilot said armed.
    mid_invalid = [t - run["start"] for t, m in run["peer"].of_type("ATTITUDE") if m.get_srcComponent() == 191]
    assert not [t for t in mid_invalid if 6.6 <= t <= 8.3]
    assert "airborne" in run["stderr"]


def test_tilt_diff_reads_the_agreement_and_the_departure(run):
    reports = [
        (t - run["start"], m.value) for t, m in run["peer"].of_type("NAMED_VALUE_FLOAT") if m.name == "TILT_DIFF"
    ]
    agreeing = [v for t, v in reports if 0.3 <= t <= 1.4 or 3.3 <= t <= 4.4]
    departed = [v for t, v in reports if 1.8 <= t <= 2.9]
    assert len(agreeing) >= 2 and len(departed) >= 2, reports
    assert max(agreeing) < 1.0, agreeing
    assert all(abs(v - DEPART_DEG) < 1.5 for v in departed), departed
    assert not [v for t, v in reports if 4.7 <= t <= 5.9 or 6.6 <= t <= 8.3], reports  # stale, invalid: none


def test_the_recording_carries_the_autopilots_angles_and_the_difference(run):
    roll = _rrd_values(run["rrd"], "angles/autopilot/roll_deg").ravel()
    pitch = _rrd_values(run["rrd"], "angles/autopilot/pitch_deg").ravel()
    difference = _rrd_values(run["rrd"], "crosscheck/difference_deg").ravel()
    assert len(roll) == len(pitch) > 200 and len(difference) > 200  # 50 Hz ticks over seconds of each phase
    assert np.all(np.isfinite(roll)) and np.all(np.isfinite(difference))
    assert np.median(difference) < 1.0 and abs(np.max(difference) - DEPART_DEG) < 1.0


def test_the_recording_holds_the_attitudes_as_heard(run):
    t, values = _rrd_series(run["rrd"], "autopilot/attitude_rad")
    assert values.shape[1] == 2 and len(t) > 300  # 50 Hz over most of the run
    assert np.all(np.diff(t) > 0)
    departed = values[:, 0] > np.radians(DEPART_DEG / 2)  # the sim's roll is near 0: only the departures
    assert departed.any() and not departed.all()


def test_replay_of_the_recording_recomputes_the_live_difference(run, tmp_path):
    """`tiltlink replay run.rrd` with the run's config: the same ATTITUDEs at the same arrival times and
    the same ticks through the same cross-check, so the same difference on every tick compared live.

    The one difference by design: the replay does not know the autopilot's armed state, so the
    ticks live rejected as `airborne` are valid in the replay, and compared there (the autopilot
    was fresh). No alignment error is added: the replay uses the recorded arrival times.
    """
    out = tmp_path / "replay.csv"
    new_rrd = tmp_path / "replay.rrd"
    argv = tiltlink_argv(
        "replay", str(run["rrd"]), "--out", str(out), "--config", str(run["config"]), "--rrd", str(new_rrd)
    )
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = np.genfromtxt(out, delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert rows.dtype.names[-1] == "tilt_diff_deg"
    replay_t = np.round(rows["time_s"] * 1e9).astype(np.int64)
    replay_difference = rows["tilt_diff_deg"].astype(np.float64)
    live_t, live_difference = _rrd_series(run["rrd"], "crosscheck/difference_deg")
    assert len(live_t) > 200
    at = np.searchsorted(replay_t, live_t)
    assert np.array_equal(replay_t[at], live_t)  # every tick compared live is a replayed tick
    np.testing.assert_allclose(replay_difference[at], live_difference[:, 0], rtol=0, atol=1e-9)
    assert abs(np.max(replay_difference[at]) - DEPART_DEG) < 1.0  # the departure is in it
    # Compared in the replay only: the ticks live rejected as airborne (and no other).
    airborne_t, _ = _rrd_series(run["rrd"], "health/rejected/airborne")
    extra = np.setdiff1d(replay_t[np.isfinite(replay_difference)], live_t)
    assert np.all(np.isin(extra, airborne_t)), extra
    # The new recording: the recorded difference and the replayed one, and the ATTITUDEs to replay it again.
    recorded_t, recorded = _rrd_series(new_rrd, "recorded/crosscheck/difference_deg")
    assert np.array_equal(recorded_t, live_t) and np.array_equal(recorded, live_difference)
    replayed_t, replayed = _rrd_series(new_rrd, "replay/crosscheck/difference_deg")
    np.testing.assert_allclose(replayed[np.isin(replayed_t, live_t), 0], live_difference[:, 0], rtol=0, atol=1e-9)
    assert len(_rrd_series(new_rrd, "autopilot/attitude_rad")[0]) == len(
        _rrd_series(run["rrd"], "autopilot/attitude_rad")[0]
    )


def test_replay_with_the_cross_check_off_has_no_difference_column(run, tmp_path):
    config = tmp_path / "off.toml"
    config.write_text("[crosscheck]\nenabled = false\n")
    out = tmp_path / "replay.csv"
    argv = tiltlink_argv("replay", str(run["rrd"]), "--out", str(out), "--config", str(config))
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert out.read_text().splitlines()[0].split(",")[-1] == "pitch_rate_deg_s"
