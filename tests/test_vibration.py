"""Vibration analysis (issue 8): FFT peak tracker, VIBE level, clip counts and the pipeline's report."""

from __future__ import annotations

import dataclasses
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from tiltlink.core._kernel import ffi, lib
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import Config, config_from_dict
from tiltlink.core.design import first_order_alpha
from tiltlink.core.pipeline import Pipeline
from tiltlink.core.vibration import STANDARD_GRAVITY_M_S2, PeakTracker, alias_hz

FS = 1000.0


def _tracker(**changes: object) -> PeakTracker:
    kw: dict = {"fft_length": 128, "peaks": 4, "min_hz": 20.0, "max_hz": 500.0, "snr_db": 15.0}
    kw.update(changes)
    return PeakTracker(FS, **kw)


def _lines(n: int, lines: list[tuple[float, float]], noise_g: float = 0.002, seed: int = 1) -> np.ndarray:
    t = np.arange(n) / FS
    rng = np.random.default_rng(seed)
    x = np.tile([0.0, 0.0, 1.0], (n, 1)) + rng.normal(0.0, noise_g, (n, 3))
    direction = np.array([0.3, -0.4, 1.0]) / np.linalg.norm([0.3, -0.4, 1.0])
    for f, a in lines:
        x += a * np.sin(2 * np.pi * f * t + 0.7)[:, None] * direction
    return x


@pytest.mark.parametrize("freq", [47.3, 123.4, 250.0, 401.7])
def test_tracker_finds_a_line_between_bins(freq: float) -> None:
    frames = _tracker().process(_lines(2048, [(freq, 0.5)]))
    assert len(frames) == 2048 // 64 - 1  # a frame every half window once the window is full
    f = frames.freq_hz[:, 0]
    bin_hz = FS / 128
    assert np.all(np.abs(f - freq) < 0.15 * bin_hz)
    assert np.all(np.isnan(frames.freq_hz[:, 1:]))  # nothing else stands 15 dB above the floor
    assert np.all(np.abs(frames.amplitude_g[:, 0] - 0.5) < 0.5 * 0.16)  # Hann scalloping is at most -1.4 dB


def test_tracker_orders_lines_by_strength_and_ignores_the_band_outside() -> None:
    x = _lines(1024, [(90.0, 0.2), (180.0, 0.6), (310.0, 0.35), (10.0, 1.0)])
    frames = _tracker(min_hz=30.0).process(x)
    np.testing.assert_allclose(frames.freq_hz[-1, :3], [180.0, 310.0, 90.0], atol=1.2)
    assert np.isnan(frames.freq_hz[-1, 3])  # the 10 Hz line is below min_hz


def test_tracker_noise_only_finds_nothing() -> None:
    frames = _tracker().process(_lines(4096, [], noise_g=0.01))
    assert np.isnan(frames.freq_hz).mean() > 0.99


def test_tracker_frames_fall_on_the_sample_grid_whatever_the_split() -> None:
    x = _lines(3000, [(150.0, 0.3), (77.0, 0.2)])
    whole = _tracker().process(x)
    tracker = _tracker()
    rng = np.random.default_rng(3)
    pos, freq, start = [], [], 0
    while start < len(x):
        n = int(rng.integers(1, 200))
        frames = tracker.process(x[start : start + n])
        pos.extend((frames.position + start).tolist())
        freq.extend(frames.freq_hz.tolist())
        start += n
    assert pos == whole.position.tolist()
    assert pos == list(range(128, 3001, 64))
    np.testing.assert_array_equal(np.array(freq), whole.freq_hz)


def test_tracker_band_needs_bins() -> None:
    with pytest.raises(ValueError, match="fewer than 3 FFT bins"):
        _tracker(min_hz=490.0, max_hz=495.0)


def test_alias() -> None:
    np.testing.assert_allclose(alias_hz([100.0, 600.0, 750.0, 1000.0, 1230.0], FS), [100.0, 400.0, 250.0, 0.0, 230.0])


def _kernel_vibe(x: np.ndarray) -> np.ndarray:
    """The kernel's VIBE stage (filters.c tl_vibe_step) sample by sample: the level after each, m/s^2."""
    vibe = ffi.new("tl_vibe *")
    vibe.settings.floor_alpha = first_order_alpha(5.0, FS)
    vibe.settings.smooth_alpha = first_order_alpha(2.0, FS)
    lib.tl_vibe_reset(vibe)
    levels = []
    for sample in np.ascontiguousarray(x, dtype=np.float64):
        lib.tl_vibe_step(vibe, ffi.from_buffer("double[]", sample))
        levels.append(list(vibe.level_m_s2))
    return np.array(levels)


def test_vibe_level_is_ardupilots_recursion() -> None:
    """The oracle: AP_InertialSensor::calc_vibration_and_clipping, one sample at a time in plain Python."""
    x = _lines(3000, [(60.0, 0.3), (140.0, 0.1)], noise_g=0.01)
    a_floor = first_order_alpha(5.0, FS)
    a_vibe = first_order_alpha(2.0, FS)
    floor = x[0].copy()
    vibe = np.zeros(3)
    expected = []
    for sample in x:
        floor = floor + a_floor * (sample - floor)  # accel_filt = _accel_vibe_floor_filter.apply(accel)
        diff = (sample - floor) * STANDARD_GRAVITY_M_S2
        vibe = vibe + a_vibe * (diff * diff - vibe)  # _accel_vibe_filter.apply(diff squared)
        expected.append(np.sqrt(vibe))
    got = _kernel_vibe(x)
    np.testing.assert_allclose(got, np.array(expected), rtol=1e-9, atol=1e-12)


def test_vibe_level_of_a_sine_is_its_rms_in_m_s2() -> None:
    t = np.arange(20000) / FS
    x = np.column_stack([np.zeros_like(t), 0.5 * np.sin(2 * np.pi * 80.0 * t), np.ones_like(t)])
    level = _kernel_vibe(x)[-1]
    assert level[1] == pytest.approx(0.5 / np.sqrt(2) * STANDARD_GRAVITY_M_S2, rel=0.02)
    assert level[0] == 0 and level[2] < 1e-6


# ----------------------------------------------------------------------------- the pipeline's report


def _sim(config: Config, **changes: object) -> SimSensor:
    sim = SimSensor(dataclasses.replace(config.sensor.sim, **changes), realtime=False, clock_ns=lambda: 0)
    sim.open()
    return sim


def test_pipeline_report_levels_lines_and_clip_counts() -> None:
    config = config_from_dict(
        {
            "sensor": {"sim": {"rate_hz": FS, "vibration_rms_g": 3.0, "ext_accel": False, "range_g": 1.6}},
            "filter": {"notch": True, "adaptive_cutoff": True},
        }
    )
    sim = _sim(config)
    pipeline = Pipeline(config, FS)
    clipped = np.zeros(3, dtype=np.int64)
    any_clipped = 0
    for _ in range(5):
        block = sim.read(1.0)
        pipeline.process(block)
        u = block.accel_raw
        rail = (u <= block.range_low) | (u >= block.range_high)
        clipped += rail.sum(axis=0)
        any_clipped += int(block.clipped().sum())
    report = pipeline.vibration_report()
    assert any_clipped > 0  # 3 g RMS (before the part's RC filter) on a ±1.6 g part clips
    np.testing.assert_array_equal(report.clip_count, clipped)
    assert report.clip_total == any_clipped
    assert np.all(report.level_m_s2 > 1.0) and np.all(np.isfinite(report.level_m_s2))
    # the tracked lines lie where the sim's lines (and their aliased harmonics) are
    lines = report.freq_hz[np.isfinite(report.freq_hz)]
    assert lines.size >= 2
    sim_freqs = [f * k for f, *_ in sim.vibration.lines for k in (1, 2, 3)]
    landed = alias_hz(np.array(sim_freqs), FS)
    assert all(np.min(np.abs(landed - f)) < 6.0 for f in lines), (lines, np.sort(landed))
    assert 5.0 <= report.cutoff_hz <= 20.0 and report.delay_s > 0


def test_fixed_filter_reports_on_request_only() -> None:
    config = Config()
    sim = _sim(config)
    pipeline = Pipeline(config, 400.0)
    pipeline.process(sim.read(1.0))
    assert np.all(np.isnan(pipeline.vibration_report().level_m_s2))  # the fixed path does not pay for VIBE
    pipeline.enable_vibration_report()
    pipeline.process(sim.read(3.0))
    report = pipeline.vibration_report()
    assert np.all(report.level_m_s2 > 0.5)  # 1 g RMS of motor lines
    assert report.cutoff_hz == 5.0 and report.delay_s == pytest.approx(0.045, abs=1e-4)


# ----------------------------------------------------------------------------- outputs: MAVLink, Rerun, watch


def _rrd_values(path: Path, entity: str) -> np.ndarray:
    import pyarrow as pa
    import rerun as rr

    rows = []
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path != "/" + entity or chunk.is_static:
            continue
        column = chunk.to_record_batch().column("Scalars:scalars")
        flat = column.flatten()
        if pa.types.is_fixed_size_list(flat.type):
            flat = flat.flatten()
        rows.append(flat.to_numpy(zero_copy_only=False).reshape(len(column), -1))
    return np.vstack(rows) if rows else np.zeros((0, 0))


@pytest.mark.flaky(reruns=2)
def test_run_sends_vibration_from_its_component_and_logs_it_to_rerun(tmp_path: Path) -> None:
    """A real `tiltlink run` (sim at 1 kHz, 1 g lines): VIBRATION on UDP, vibration/ entities in the .rrd."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    rrd = tmp_path / "vib.rrd"
    config = tmp_path / "tiltlink.toml"
    config.write_text(
        "[sensor.sim]\nrate_hz = 1000.0\next_accel = false\n"
        "[filter]\nnotch = true\nadaptive_cutoff = true\n"
        f'[mavlink]\nconnect = "udpout:127.0.0.1:{sock.getsockname()[1]}"\nvibration_hz = 5.0\n'
        f'[rerun]\nsink = "file"\npath = "{rrd.as_posix()}"\n',
        encoding="utf-8",
    )
    exe = Path(sys.executable).with_name("tiltlink")
    proc = subprocess.Popen(
        [str(exe), "run", "--config", str(config), "--duration", "4"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    vibration = []
    deadline = time.monotonic() + 30
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "VIBRATION":
                    vibration.append((msg.get_srcComponent(), msg))
        _, err = proc.communicate(timeout=20)
    finally:
        sock.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert {c for c, _ in vibration} == {191}
    assert len(vibration) >= 8  # 5 Hz over ~4 s, generous for a loaded machine
    msgs = [m for _, m in vibration]
    assert all(m.vibration_x > 0.5 and m.vibration_z > 0.5 for m in msgs[2:])  # 1 g of motor lines, m/s^2
    assert all(b.time_usec > a.time_usec for a, b in zip(msgs, msgs[1:]))
    assert all(m.clipping_0 == 0 and m.clipping_1 == 0 and m.clipping_2 == 0 for m in msgs)
    level = _rrd_values(rrd, "vibration/level")
    lines = _rrd_values(rrd, "vibration/lines_hz")
    cutoff = _rrd_values(rrd, "vibration/cutoff_hz")
    assert level.shape[1] == 3 and len(level) >= 20  # 10 Hz of sample time
    assert lines.shape == (len(level), 4) and np.isfinite(lines[-1]).sum() >= 2
    assert np.all((cutoff >= 5.0) & (cutoff <= 10.0))
    assert _rrd_values(rrd, "vibration/clipped").shape == (len(level), 3)


def test_watch_shows_tiltlinks_vibration_only() -> None:
    from tiltlink.app.watch_model import Watch
    from tiltlink.app.watch_render import render

    clock = [100.0]
    w = Watch(clock=lambda: clock[0])
    tiltlink_hb = {"type": 18, "autopilot": 8, "system_status": 4}  # ONBOARD_CONTROLLER, INVALID, ACTIVE
    w.on_message("HEARTBEAT", 1, 191, tiltlink_hb)
    w.on_message("HEARTBEAT", 1, 1, {"type": 2, "autopilot": 3, "system_status": 4})
    w.on_message("VIBRATION", 1, 1, {"vibration_x": 99.0, "vibration_y": 99.0, "vibration_z": 99.0, "clipping_0": 7})
    text = render(w.snapshot(), 100.5, "test")
    assert "VIBRATION                ---" in text and "99.00" not in text  # the autopilot's is not tiltlink's
    w.on_message("VIBRATION", 1, 191, {"vibration_x": 1.5, "vibration_y": 2.25, "vibration_z": 12.0, "clipping_0": 3})
    text = render(w.snapshot(), 100.5, "test")
    assert "VIBRATION (VIBE, m/s²)   x   1.50  y   2.25  z  12.00  clipped samples 3  (0.5 s ago)" in text


@pytest.mark.parametrize("adaptive", [False, True], ids=["fixed-low-pass", "tracked-filter"])
def test_a_new_trim_leaves_the_vibe_level_without_a_spike(adaptive: bool) -> None:
    """A trim change rotates the tilt-frame samples; the VIBE floor rotates with them, so no step reaches VIBE.

    Without it, a 10-degree trim would read as a 0.17 g step, about 1.7 m/s^2 of VIBE decaying over a second.
    """
    config = config_from_dict(
        {
            "sensor": {
                "sim": {
                    "rate_hz": FS,
                    "vibration_rms_g": 0.0,
                    "ext_accel": False,
                    "profile": "static",
                    "hold_s": [60.0, 60.0],
                }
            },
            "filter": {"adaptive_cutoff": adaptive},
        }
    )
    sim = _sim(config)
    pipeline = Pipeline(config, FS)
    pipeline.enable_vibration_report()
    pipeline.process(sim.read(5.0))
    before = pipeline.vibration_report().level_m_s2
    pipeline.reconfigure(dataclasses.replace(config, mount=dataclasses.replace(config.mount, trim_roll_deg=10.0)))
    after = []
    for _ in range(50):
        pipeline.process(sim.read(0.02))
        after.append(pipeline.vibration_report().level_m_s2)
    assert before.max() < 0.1  # sensor noise only
    assert np.max(after) < 2 * before.max() + 0.01
