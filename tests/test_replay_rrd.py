"""`tiltlink replay FILE.rrd`: record with `tiltlink run` (sim, file sink), replay from the .rrd's raw samples.

Same config -> the recorded estimate back exactly; another cutoff -> a different estimate, still
right against the sim's truth; --rrd NEW.rrd holds the raw samples and both estimates.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from gcs_peer import free_udp_port
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import load_config
from tiltlink.core import tilt

TILTLINK = Path(sys.executable).with_name("tiltlink")
RUN_S = 5.0


def read_entity(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t ns, t_mono_ns, values) of one entity's Scalars, sorted by t_mono_ns (independent of tiltlink's reader)."""
    t, mono, values = [], [], []
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path != "/" + entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        t.append(batch.column("t").cast(pa.int64()).to_numpy())
        mono.append(batch.column("t_mono_ns").to_numpy())
        column = batch.column("Scalars:scalars")
        flat = column.flatten()
        if pa.types.is_fixed_size_list(flat.type) or pa.types.is_list(flat.type):
            flat = flat.flatten()
        values.append(flat.to_numpy(zero_copy_only=False).reshape(len(column), -1))
    assert t, f"{entity} not in {path}"
    mono_all = np.concatenate(mono)
    order = np.argsort(mono_all, kind="stable")
    return np.concatenate(t)[order], mono_all[order], np.concatenate(values)[order]


def read_csv(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    return {name: data[name] for name in data.dtype.names}


def write_config(path: Path, rrd: Path, cutoff_hz: float = 5.0) -> Path:
    path.write_text(
        f'[filter]\ncutoff_hz = {cutoff_hz}\n[rerun]\nsink = "file"\npath = "{rrd}"\n'
        f'[mavlink]\nconnect = "udpout:127.0.0.1:{free_udp_port()}"\n',
        encoding="utf-8",
    )
    return path


def tiltlink(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([str(TILTLINK), *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("rrd")
    rrd = folder / "run.rrd"
    config = write_config(folder / "run.toml", rrd)
    done = tiltlink("run", "--config", str(config), "--duration", str(RUN_S))
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Rerun dropped 0 samples" in done.stderr
    return rrd, config


def test_same_config_gives_the_recorded_estimate_back_exactly(recording, tmp_path: Path) -> None:
    rrd, config = recording
    out = tmp_path / "out.csv"
    done = tiltlink("replay", str(rrd), "--out", str(out), "--config", str(config))
    assert done.returncode == 0, done.stderr
    rows = read_csv(out)
    t_ns = np.round(rows["time_s"] * 1e9).astype(np.int64)
    valid = rows["valid"] == 1
    # the first second is "starting" (the motion gate's window filling), then the sim's first external acceleration
    assert valid.sum() > 0.5 * RUN_S * 50 and (~valid).sum() > 0
    for entity, column in (
        ("angles/paper/pitch_deg", "pitch_deg"),
        ("angles/paper/roll_deg", "roll_deg"),
        ("angles/mav/roll_deg", "mav_roll_deg"),
        ("angles/mav/pitch_deg", "mav_pitch_deg"),
    ):
        t_rec, _, values = read_entity(rrd, entity)
        np.testing.assert_array_equal(t_ns[valid], t_rec)
        np.testing.assert_array_equal(rows[column][valid], values[:, 0])  # bit for bit
    t_rec, _, norm = read_entity(rrd, "health/norm")
    np.testing.assert_array_equal(t_ns, t_rec)
    np.testing.assert_array_equal(rows["norm"], norm[:, 0])


def test_another_cutoff_gives_a_different_estimate_that_is_right(recording, tmp_path: Path) -> None:
    rrd, _ = recording
    config = write_config(tmp_path / "slow.toml", tmp_path / "unused.rrd", cutoff_hz=2.0)
    out = tmp_path / "slow.csv"
    done = tiltlink("replay", str(rrd), "--out", str(out), "--config", str(config))
    assert done.returncode == 0, done.stderr
    rows = read_csv(out)
    valid = rows["valid"] == 1
    t_ns = np.round(rows["time_s"] * 1e9).astype(np.int64)
    t_rec, _, recorded_roll = read_entity(rrd, "angles/mav/roll_deg")
    common, a, b = np.intersect1d(t_ns[valid], t_rec, return_indices=True)
    assert len(common) > 100
    difference = np.abs(rows["mav_roll_deg"][valid][a] - recorded_roll[b, 0])
    assert difference.max() > 0.02  # the 2 Hz filter lags more and smooths more: a different estimate
    # Right against the sim's truth (the run's t timeline is the sim's time).
    sim = SimSensor(load_config(config).sensor.sim, realtime=False, clock_ns=lambda: 0)
    m = tilt.gravity_from_roll_pitch(np.radians(rows["mav_roll_deg"][valid]), np.radians(rows["mav_pitch_deg"][valid]))
    truth = sim.truth_gravity_tilt(t_ns[valid] / 1e9)
    error_deg = np.degrees(np.arccos(np.clip(np.sum(m * truth, axis=1), -1, 1)))
    assert np.sqrt(np.mean(error_deg**2)) < 0.5
    alpha3, beta3 = sim.truth_seed_deg(t_ns[valid] / 1e9)
    wrapped = (rows["pitch_deg"][valid] - alpha3 + 180) % 360 - 180
    assert np.sqrt(np.mean(wrapped**2)) < 1.0


def test_rrd_out_holds_raw_samples_and_both_estimates_on_the_same_timeline(recording, tmp_path: Path) -> None:
    rrd, _ = recording
    config = write_config(tmp_path / "slow.toml", tmp_path / "unused.rrd", cutoff_hz=2.0)
    out, new = tmp_path / "slow.csv", tmp_path / "compare.rrd"
    done = tiltlink("replay", str(rrd), "--out", str(out), "--config", str(config), "--rrd", str(new))
    assert done.returncode == 0, done.stderr
    for a, b in zip(read_entity(rrd, "sensor/raw"), read_entity(new, "sensor/raw"), strict=True):
        np.testing.assert_array_equal(a, b)
    for entity in ("angles/paper/pitch_deg", "angles/mav/roll_deg", "health/norm"):
        for a, b in zip(read_entity(rrd, entity), read_entity(new, "recorded/" + entity), strict=True):
            np.testing.assert_array_equal(a, b)
    rows = read_csv(out)
    valid = rows["valid"] == 1
    t_new, _, replayed = read_entity(new, "replay/angles/mav/roll_deg")
    np.testing.assert_array_equal(np.round(rows["time_s"][valid] * 1e9).astype(np.int64), t_new)
    np.testing.assert_array_equal(rows["mav_roll_deg"][valid], replayed[:, 0])
    assert rr.chunk.RrdReader(new).blueprints(), "no blueprint for the comparison"
    # The new recording replays too (it keeps sensor/raw and sensor/info), giving the 2 Hz estimate again.
    again = tmp_path / "again.csv"
    done = tiltlink("replay", str(new), "--out", str(again), "--config", str(config))
    assert done.returncode == 0, done.stderr
    np.testing.assert_array_equal(read_csv(again)["mav_roll_deg"], rows["mav_roll_deg"])
    rerun_cli = Path(sys.executable).parent / "rerun"
    cli = str(rerun_cli) if rerun_cli.exists() else shutil.which("rerun")
    verify = subprocess.run([cli, "rrd", "verify", str(new)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_bad_rrd_inputs_are_one_line_and_exit_2(tmp_path: Path) -> None:
    not_rrd = tmp_path / "text.rrd"
    not_rrd.write_text("hello", encoding="utf-8")
    empty = tmp_path / "empty.rrd"
    rec = rr.RecordingStream("other")
    rec.save(empty)
    rec.log("something/else", rr.Scalars(1.0))
    rec.disconnect()
    for path, message in (
        (not_rrd, "not a readable Rerun recording"),
        (empty, "no raw samples (entity sensor/raw)"),
        (tmp_path / "missing.rrd", "no such recording"),
    ):
        done = tiltlink("replay", str(path), "--out", str(tmp_path / "o.csv"))
        assert done.returncode == 2, done.stderr
        assert done.stderr.startswith("tiltlink: error: ") and message in done.stderr, done.stderr
        assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
        assert not (tmp_path / "o.csv").exists()
