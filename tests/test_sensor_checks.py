"""Issue 5: a stuck sensor, a sample rate far from the configured one, clock jumps in device timestamps.

Unit tests of tiltlink/app/stream_checks.py, the default sim checked never to look stuck over a long
run, and `tiltlink run` (the installed console script) reading a serial bridge played into a real
pseudo-terminal (tests/serial_bridge_play.py), heard on a raw UDP socket by pymavlink.
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from installed import tiltlink_argv as _tiltlink
from reference.stream_checks import StuckDetector as ReferenceStuckDetector
from serial_bridge_play import COUNTS_PER_G, BridgePlayer, Pty
from test_reliability import ThreadedListener
from tiltlink.drivers.sim import SimSensor

from tiltlink.app.stream_checks import RateMonitor, SensorWatch, StuckDetector
from tiltlink.config import Config, SensorSettings, SimSettings
from tiltlink.core.tilt import gravity_from_roll_pitch, mav_roll_pitch_rad
from tiltlink.samples import SampleBlock

MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 4, 5

# ----------------------------------------------------------------------------- stuck: units


def _split(n: int, rng: np.random.Generator) -> list[tuple[int, int]]:
    cuts = np.sort(rng.choice(np.arange(1, n), size=min(n - 1, 7), replace=False))
    return list(zip([0, *cuts], [*cuts, n]))


def test_stuck_detector_flags_only_runs_longer_than_stuck_s_however_the_stream_is_split():
    rate_hz = 1000
    n = 3000
    t = np.arange(n, dtype=np.int64) * 1_000_000  # 1 ms
    rng = np.random.default_rng(0)
    u = rng.normal(0, 1, (n, 3))
    u[1000:1400] = u[1000]  # 0.4 s identical: shorter than 0.5 s
    u[2000:2700] = [np.nan, 1.0, -0.0]  # 0.7 s identical, NaN included (bitwise)
    u[2700, 2] = 0.0  # +0.0 differs bitwise from -0.0: the run ends here
    want = np.zeros(n, bool)
    want[2501:2700] = True  # from the first sample more than 0.5 s after the run began
    whole = StuckDetector(0.5).update(t, u)
    np.testing.assert_array_equal(whole, want)
    for _ in range(5):
        detector = StuckDetector(0.5)
        parts = [detector.update(t[a:b], u[a:b]) for a, b in _split(n, rng)]
        np.testing.assert_array_equal(np.concatenate(parts), want)
    assert not StuckDetector(0.0).update(t, np.zeros((n, 3))).any()  # 0: off
    assert rate_hz


def test_stuck_detector_equals_the_reference_on_quantised_streams_in_random_splits():
    # A slow signal quantised to counts repeats for a few samples at a time; runs of 0.05-0.3 s against
    # stuck_s = 0.1 s: every branch (no repeat, short repeats only, a run crossing stuck_s within a block
    # and across blocks, a block that is all one run) against tests/reference/stream_checks.py's.
    rng = np.random.default_rng(4)
    n = 20_000
    t = np.cumsum(rng.integers(900_000, 1_100_000, n)).astype(np.int64)  # ~1 kHz with jitter
    u = np.round(rng.normal(0, 0.6, (n, 3)).cumsum(axis=0) / 4) + [0, 0, 4096]
    for start in rng.choice(n - 400, 25, replace=False):
        u[start : start + int(rng.integers(50, 300))] = u[start]
    u[5000:5100] = [np.nan, -0.0, 1.0]
    for stuck_s in (0.1, 0.02):
        new, old = StuckDetector(stuck_s), ReferenceStuckDetector(stuck_s)
        a = 0
        while a < n:
            b = min(n, a + int(rng.choice([1, 2, 20, 64, 500])))
            np.testing.assert_array_equal(new.update(t[a:b], u[a:b]), old.update(t[a:b], u[a:b]))
            a = b
        assert new._run_start_ns == old._run_start_ns


def _blocks(u: np.ndarray, block: int, rate_hz: float = 1000.0):
    t = (np.arange(len(u)) * 1e9 / rate_hz).astype(np.int64)
    for a in range(0, len(u), block):
        yield SampleBlock(t[a : a + block], u[a : a + block])


def test_sensor_watch_announces_stuck_once_and_back_once_and_withholds_the_stuck_samples():
    rng = np.random.default_rng(1)
    u = rng.normal(0, 1, (4000, 3))
    u[1000:3000] = u[1000]  # stuck for 2 s
    watch = SensorWatch(SensorSettings(stuck_s=0.5), 1000.0, paced=False)
    events, kept, resumed_at, held = [], [], [], 0
    for i, block in enumerate(_blocks(u, 10)):
        step = watch.observe(block, 0)
        events += [(i, e.severity, e.text) for e in step.events]
        kept.append(step.block.t_mono_ns)
        held += step.held_samples
        if step.resumed:
            resumed_at.append(i)
        assert step.hold == step.stuck
    kept_ns = np.concatenate(kept)
    assert [e[1:] for e in events] == [("critical", "sensor lost: stuck (unchanged 0.5 s)"), ("notice", "sensor back")]
    assert events[0][0] == 150  # 0.5 s into the run: block 150 holds sample 1501
    assert resumed_at == [300]  # the block with the first changed sample
    assert held == 3000 - 1501
    processed = set((kept_ns // 1_000_000).tolist())
    assert processed == set(range(1501)) | set(range(3000, 4000))


# ----------------------------------------------------------------------------- stuck: the default never trips


def _longest_identical_run(u: np.ndarray) -> int:
    same = np.all(u[1:] == u[:-1], axis=1)
    best = run = 0
    for s in same:  # short loop: the runs are short
        run = run + 1 if s else 0
        best = max(best, run)
    return best + 1


@pytest.mark.parametrize(
    "changes",
    [{}, {"vibration_rms_g": 0.0, "ext_accel": False}],  # the default sim, and a quiet one (noise only)
    ids=["default", "quiet"],
)
def test_the_sim_never_looks_stuck_over_ten_minutes(changes):
    """The default stuck_s (0.5 s) against 10 minutes of the sim at its 400 Hz (240 000 samples):
    the longest run of bitwise-identical samples is a few samples (the sim's noise, 2.7 mg rms, is
    about one 12-bit ADC step of 2.4 mg), two orders of magnitude below the threshold."""
    settings = SimSettings(**changes)
    sim = SimSensor(settings, realtime=False)
    sim.open()
    watch = SensorWatch(SensorSettings(), sim.sample_rate_hz, paced=False)
    longest = 0
    tail = None
    for _ in range(60):
        block = sim.read(10.0)
        step = watch.observe(block, 0)
        assert not step.events and not step.stuck
        u = block.accel_raw if tail is None else np.vstack([tail, block.accel_raw])
        longest = max(longest, _longest_identical_run(u))
        tail = block.accel_raw[-1:]
    sim.close()
    stuck_samples = SensorSettings().stuck_s * settings.rate_hz
    print(f"\nsim {changes or 'default'}: longest identical run {longest} samples (stuck at > {stuck_samples:g})")
    assert longest < stuck_samples / 20


# ----------------------------------------------------------------------------- rate: units


def _feed(monitor: RateMonitor, rate_hz: float, seconds: float, now_ns: int, block_s: float = 0.01):
    verdicts = []
    for _ in range(round(seconds / block_s)):
        now_ns += round(block_s * 1e9)
        verdict = monitor.update(round(rate_hz * block_s), now_ns)
        if verdict is not None:
            verdicts.append(verdict)
    return verdicts, now_ns


def test_rate_monitor_reports_each_episode_once_and_holds_beyond_the_stop_factor():
    monitor = RateMonitor(1000.0, tolerance=0.2, stop_factor=2.0, window_s=0.5)
    now = 0
    monitor.update(5000, now)  # the first read: a backlog, not counted
    v, now = _feed(monitor, 1000, 3, now)
    assert len(v) == 4 and all(x.event is None for x in v) and not monitor.hold  # the first window: not judged
    assert v[-1].rate_hz == pytest.approx(1000, rel=1e-3)
    v, now = _feed(monitor, 700, 3, now)  # 30 % slow: a warning, once; still published
    assert [x.event for x in v if x.event] == ["off"] and not any(x.hold for x in v)
    assert monitor.text(next(x for x in v if x.event)) == "sample rate 700 Hz, expected 1000 Hz"
    v, now = _feed(monitor, 400, 3, now)  # 2.5x slow: held
    assert [x.event for x in v if x.event] == ["far"] and v[-1].hold and monitor.hold
    assert monitor.text(next(x for x in v if x.event)) == "sample rate 400 Hz, not 1000: tilt held"
    v, now = _feed(monitor, 800, 3, now)  # within the stop factor, not within half the tolerance: no event
    assert [x.event for x in v if x.event] == [] and not monitor.hold
    v, now = _feed(monitor, 1010, 3, now)
    assert [x.event for x in v if x.event] == ["back"]
    v, now = _feed(monitor, 2500, 3, now)  # too fast is as bad as too slow (a window across the change: "off" first)
    assert [x.event for x in v if x.event] in (["far"], ["off", "far"]) and monitor.hold
    assert RateMonitor(1000.0, 0.0, 2.0).update(10, 0) is None  # tolerance 0: off


def test_rate_monitor_a_stalled_reader_is_not_a_rate_episode():
    monitor = RateMonitor(1000.0, tolerance=0.2, stop_factor=2.0, window_s=0.5)
    now = 0
    monitor.update(0, now)
    v, now = _feed(monitor, 1000, 2, now)
    for _ in range(5):  # 0.4 s without a read returning samples, then the backlog at once (a loaded host)
        v, now = _feed(monitor, 0, 0.4, now)
        now += 10_000_000
        monitor.update(410, now)
        w, now = _feed(monitor, 1000, 1.3, now)
        assert not [x.event for x in v + w if x.event] and not monitor.hold


# ----------------------------------------------------------------------------- through a real pty


class ScriptedBridge(BridgePlayer):
    """A bridge whose readings can be frozen (a stuck ADC or firmware), whose real sample rate can
    change while it runs (t_us follows the real sampling), and whose clock can jump."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.frozen = threading.Event()
        self._frozen_counts: np.ndarray | None = None
        self.actual_rate_hz = self.rate_hz
        self.clock_jumps: list[tuple[int, int]] = []  # (at seq, jump in us), applied once when reached
        self._t_us = 0.0
        self._jump_us = 0

    def counts(self, n: int) -> np.ndarray:
        c = super().counts(n)
        if self.frozen.is_set():
            if self._frozen_counts is None:
                self._frozen_counts = c[0].copy()
            return np.repeat(self._frozen_counts[None, :], n, axis=0)
        self._frozen_counts = None
        return c

    def run(self) -> None:
        seq = 0
        next_s = time.monotonic()
        self.first_write_s = next_s
        while not self.stop.is_set() and seq < self.seconds * self.rate_hz:
            c = self.counts(self.chunk)
            parts = []
            for i in range(self.chunk):
                for at, jump in self.clock_jumps:
                    if at == seq:
                        self._jump_us += jump
                parts.append(self._encode(seq, round(self._t_us + self._jump_us) % (1 << 32), c[i]))
                self._t_us += 1e6 / self.actual_rate_hz
                seq += 1
            self._write(b"".join(parts))
            next_s += self.chunk / self.actual_rate_hz
            wait = next_s - time.monotonic()
            if wait > 0:
                time.sleep(wait)


def _run_bridge(tmp_path: Path, bridge: ScriptedBridge, pty: Pty, extra_sensor: str = "", fmt: str = "binary"):
    cfg = tmp_path / "t.toml"
    cfg.write_text(
        f'[sensor]\ndriver = "serial"\n{extra_sensor}'
        f'[sensor.serial]\nport = "{pty.path}"\nformat = "{fmt}"\nscale = {1 / COUNTS_PER_G!r}\n'
        "rate_hz = 1000.0\nprobe_s = 0.1\n"
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        "[mavlink]\nheartbeat_hz = 10.0\nstatustext_min_interval_s = 0.05\n"
        '[rerun]\nsink = "off"\n'
    )
    listener = ThreadedListener()
    listener.start()
    bridge.start()
    proc = subprocess.Popen(
        _tiltlink("run", "--config", str(cfg), "--connect", f"udpout:127.0.0.1:{listener.port}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        text=True,
    )
    deadline = time.monotonic() + 20
    while not listener.of_type("ATTITUDE") and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        time.sleep(0.01)
    assert listener.of_type("ATTITUDE"), "no ATTITUDE at start"
    return proc, listener


def _stop(proc, listener, bridge, pty) -> str:
    proc.terminate()
    try:
        _, err = proc.communicate(timeout=10)
    finally:
        bridge.stop.set()
        bridge.join(2)
        listener.close()
        pty.close()
    return err


def _texts(listener, since: float = 0.0) -> list[tuple[float, str]]:
    return [(t, m.text.removeprefix("tiltlink: ")) for t, m in listener.of_type("STATUSTEXT", since)]


def _tilt(roll_deg: float, pitch_deg: float) -> tuple[np.ndarray, np.ndarray]:
    g = gravity_from_roll_pitch(np.radians(roll_deg), np.radians(pitch_deg))
    return g, np.degrees(mav_roll_pitch_rad(g))


@pytest.mark.flaky(reruns=2)  # a process on a loaded host: timing margins
@pytest.mark.slow
def test_run_stuck_sensor_is_a_lost_sensor_and_publishing_resumes_within_a_second(tmp_path):
    m_sensor, expected_deg = _tilt(15.0, -25.0)
    pty = Pty()
    bridge = ScriptedBridge(pty.master, m_sensor, rate_hz=1000.0, seconds=600.0, noise_g=0.003)
    proc, listener = _run_bridge(tmp_path, bridge, pty, "stuck_s = 0.3\n")
    try:
        time.sleep(1.0)
        frozen_at = time.monotonic()
        bridge.frozen.set()
        time.sleep(1.5)
        bridge.frozen.clear()
        back_at = time.monotonic()
        time.sleep(1.5)
        assert proc.poll() is None
    finally:
        err = _stop(proc, listener, bridge, pty)
    texts = _texts(listener)
    stuck = [t for t, x in texts if "stuck" in x]
    back = [t for t, x in texts if x == "sensor back"]
    assert len(stuck) == 1 and len(back) == 1, texts
    assert frozen_at + 0.3 < stuck[0] < frozen_at + 1.0  # after stuck_s of identical samples
    assert back_at < back[0] < back_at + 1.0
    # No attitude while stuck (from detection, plus the UDP/read latency, until the values change) ...
    held = [t for t, _ in listener.of_type("ATTITUDE") if stuck[0] + 0.05 < t < back_at]
    assert not held, f"{len(held)} ATTITUDE sent while stuck"
    # ... HEARTBEAT critical meanwhile, active before and after ...
    beats = listener.of_type("HEARTBEAT")
    during = [m.system_status for t, m in beats if stuck[0] + 0.15 < t < back_at]
    assert during and set(during) == {MAV_STATE_CRITICAL}
    assert {m.system_status for t, m in beats if t > back[0] + 0.3} == {MAV_STATE_ACTIVE}
    assert {m.system_status for t, m in beats if 0 < t < frozen_at} == {MAV_STATE_ACTIVE}
    # ... and the right attitude again within 1 s of the sensor changing again.
    after = listener.of_type("ATTITUDE", back_at)
    # (1 s, plus the motion gate's window: a stuck sensor's pipeline starts afresh when it moves again)
    window_s = Config().validity.motion_window_s
    assert after and after[0][0] - back_at < 1.0 + window_s, "no ATTITUDE within 1 s + the gate's window"
    print(f"\nstuck detected {stuck[0] - frozen_at:.3f} s after freezing; attitude {after[0][0] - back_at:.3f} s after")
    got = np.array([np.degrees([m.roll, m.pitch]) for _, m in after])
    np.testing.assert_allclose(got, np.broadcast_to(expected_deg, got.shape), atol=1.0)
    assert "stuck" in err


@pytest.mark.flaky(reruns=2)  # a process on a loaded host: timing margins
@pytest.mark.slow
def test_run_sample_rate_far_from_the_configured_one_warns_once_and_holds_the_tilt(tmp_path):
    m_sensor, _ = _tilt(5.0, 10.0)
    pty = Pty()
    bridge = ScriptedBridge(pty.master, m_sensor, rate_hz=1000.0, seconds=600.0)
    proc, listener = _run_bridge(tmp_path, bridge, pty, "rate_window_s = 0.3\nrate_tolerance = 0.25\n")
    try:
        time.sleep(1.2)
        slow_at = time.monotonic()
        bridge.actual_rate_hz = 600.0  # 40 % slow: warned, still published
        time.sleep(2.0)
        far_at = time.monotonic()
        bridge.actual_rate_hz = 300.0  # beyond the factor 2: held
        time.sleep(2.0)
        fine_at = time.monotonic()
        bridge.actual_rate_hz = 1000.0
        time.sleep(2.0)
        assert proc.poll() is None
    finally:
        err = _stop(proc, listener, bridge, pty)
    texts = [x for _, x in _texts(listener)]
    rate_texts = [x for x in texts if x.startswith("sample rate")]
    assert len(rate_texts) == 3, texts
    first = re.fullmatch(r"sample rate (\d+) Hz, expected 1000 Hz", rate_texts[0])
    assert first and 500 < int(first.group(1)) < 750, rate_texts  # a window may straddle the change
    assert rate_texts[1].endswith("Hz, not 1000: tilt held")  # a window may straddle the change
    assert rate_texts[2].startswith("sample rate back: ")
    far_text_at = next(t for t, x in _texts(listener) if x.endswith("tilt held"))
    back_text_at = next(t for t, x in _texts(listener) if x.startswith("sample rate back"))
    attitude = [t for t, _ in listener.of_type("ATTITUDE")]
    assert any(slow_at + 0.8 < t < far_at for t in attitude)  # published while 40 % off
    assert not [t for t in attitude if far_text_at + 0.05 < t < fine_at], "ATTITUDE sent at 300 Hz"
    assert any(t > back_text_at for t in attitude)
    beats = listener.of_type("HEARTBEAT")
    assert {m.system_status for t, m in beats if far_text_at + 0.15 < t < fine_at} == {MAV_STATE_CRITICAL}
    assert "sample rate" in err


# ----------------------------------------------------------------------------- clock jumps


@pytest.mark.flaky(reruns=2)  # a process on a loaded host: timing margins
@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["binary", "ascii"])
def test_run_clock_jumps_in_device_timestamps_never_reach_the_filter(tmp_path, fmt):
    """The bridge's t_us jumps 5 s ahead, later 3 s back, while it samples on at 1 kHz (binary: the
    sequence counter goes on; ascii: no counter, a jump back reads as a restart). ATTITUDE's
    time_boot_ms must go on with the host clock: never back, never a step of the jump's size."""
    m_sensor, expected_deg = _tilt(-30.0, 12.0)
    pty = Pty()
    bridge = ScriptedBridge(pty.master, m_sensor, fmt=fmt, rate_hz=1000.0, seconds=600.0, temp_c=None)
    bridge.clock_jumps = [(10**9, 0)]
    proc, listener = _run_bridge(tmp_path, bridge, pty, fmt=fmt)
    try:
        time.sleep(1.0)
        now_seq = round(bridge._t_us / 1000)
        bridge.clock_jumps = [(now_seq + 200, 5_000_000), (now_seq + 1700, -3_000_000)]
        time.sleep(2.5)
        assert proc.poll() is None
    finally:
        err = _stop(proc, listener, bridge, pty)
    att = listener.of_type("ATTITUDE")
    arrival = np.array([t for t, _ in att])
    boot_s = np.array([m.time_boot_ms for _, m in att]) / 1e3
    assert np.all(np.diff(boot_s) > 0), "time_boot_ms went back or repeated"
    assert np.max(np.diff(boot_s)) < 0.3  # 50 Hz ticks; a jump would show as a step of seconds
    lag = arrival - boot_s  # host arrival minus sample time: constant but for delivery jitter
    assert np.ptp(lag[5:]) < 0.3, f"sample times drifted from the host clock by {np.ptp(lag[5:]):.3f} s"
    got = np.array([np.degrees([m.roll, m.pitch]) for _, m in att])
    np.testing.assert_allclose(got, np.broadcast_to(expected_deg, got.shape), atol=1.0)
    if fmt == "binary":
        assert err.count("sensor clock jumped: sample times resynced") == 2, err[-3000:]
        assert "2 clock jumps" in err
    else:  # ahead: a jump; back: a restart (ascii has no counter to tell them apart)
        assert "sensor clock jumped: sample times resynced" in err and "(device_restart)" in err, err[-3000:]
        assert "1 restarts, 1 clock jumps" in err


@pytest.mark.parametrize("clock", ["realtime", "monotonic"])
def test_iio_timestamp_jumps_are_resynced_never_backwards_or_ahead(tmp_path, clock):
    """An IIO device whose kernel stamps jump: CLOCK_REALTIME (kernels before 4.10) stepped 30 s
    ahead, then 20 s back (NTP, an RTC set); or CLOCK_MONOTONIC stamps going back (a driver bug).
    Every block's times go on from the last and never run ahead of the read."""
    from test_driver_iio import encode_scans, make_device
    from tiltlink.drivers.iio import IioSensor
    from tiltlink.drivers.iio_abi import ScanElement, layout

    from tiltlink.config import IioSettings

    types = {
        "in_accel_x": (0, "le:s16/16>>0"),
        "in_accel_y": (1, "le:s16/16>>0"),
        "in_accel_z": (2, "le:s16/16>>0"),
        "in_timestamp": (3, "le:s64/64>>0"),
    }
    make_device(tmp_path, 0, "lis3dh", types, rate_hz=1000.0, timestamp_clock=clock == "monotonic")
    elements, size = layout([ScanElement.parse(c, i, t) for c, (i, t) in types.items()])
    writer = os.open(tmp_path / "dev" / "iio:device0", os.O_RDWR)
    os.set_blocking(writer, False)
    rng = np.random.default_rng(2)
    driver = IioSensor(IioSettings(root=str(tmp_path), mode="buffered", rate_hz=1000.0, buffer_samples=256))
    now = time.time_ns if clock == "realtime" else time.monotonic_ns
    jumps = {300: 30_000_000_000, 800: -20_000_000_000} if clock == "realtime" else {300: -2_000_000_000}
    stop = threading.Event()

    def kernel():  # 10 scans every 10 ms, stamped by the (jumping) clock
        k, offset = 0, 0
        while not stop.is_set() and k < 1500:
            offset += sum(v for at, v in jumps.items() if k <= at < k + 10)
            t = now() + offset - 1_000_000 * np.arange(9, -1, -1)
            counts = rng.integers(-500, 500, (10, 3))
            values = {f"in_accel_{a}": counts[:, i] for i, a in enumerate("xyz")}
            values["in_timestamp"] = t
            with contextlib.suppress(BlockingIOError):  # nobody reads yet: a full buffer drops scans
                os.write(writer, encode_scans(elements, size, values, rng))
            k += 10
            time.sleep(0.01)

    times, reads, gaps = [], [], []
    thread = threading.Thread(target=kernel, daemon=True)
    try:
        with driver:
            thread.start()
            deadline = time.monotonic() + 10
            while thread.is_alive() and time.monotonic() < deadline:
                block = driver.read(0.02)
                reads.append(time.monotonic_ns())
                times.append(block.t_mono_ns)
                gaps += [g.kind for g in block.gaps]
                if len(block):
                    assert block.t_mono_ns[-1] <= reads[-1], "a sample time later than its read"
    finally:
        stop.set()
        thread.join(2)
        os.close(writer)
    t = np.concatenate(times)
    assert len(t) > 1000
    assert np.all(np.diff(t) > 0)
    assert np.max(np.diff(t)) < 0.2e9  # no step of the jump's size (the reads come every 20 ms)
    assert np.mean(np.diff(t) > 500_000) > 0.98  # spaced as sampled (1 ms), not squeezed behind a stamp gone back
    assert driver.clock_jumps >= len(jumps) and gaps.count("clock_jump") == driver.clock_jumps
    assert driver.clock_jumps <= 2 * len(jumps) + 1  # a jump resyncs a block or two, not every block after it
