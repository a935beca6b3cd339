"""The streaming loop's cost cuts keep its output: the sim's read-ahead and reads aligned to output ticks.

No timing is asserted here (benchmarks measure cost: `tiltlink bench`); these check that the cheaper
paths give exactly what the plain ones give.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from tiltlink.drivers import sim as sim_module
from tiltlink.drivers.sim import SimSensor

from tiltlink.app.run import _read_s
from tiltlink.config import Config, SensorSettings, SimSettings, config_from_dict
from tiltlink.core.pipeline import Pipeline


class _Clock:
    """A fake host clock for a paced sim: sleeping moves it on, plus a scheduling delay per wake-up."""

    def __init__(self, late_ns: list[int]) -> None:
        self.now_ns = 5_000_000_000
        self._late = iter(late_ns)

    def __call__(self) -> int:
        return self.now_ns

    def sleep(self, seconds: float) -> None:
        self.now_ns += int(seconds * 1e9) + next(self._late, 0)


def _paced_reads(settings: SimSettings, readahead_s: float, monkeypatch: pytest.MonkeyPatch) -> list[np.ndarray]:
    """Reads of 10 ms with stalls, a move_to and a close/reopen, as the run loop and calibrate --live do."""
    monkeypatch.setattr(sim_module, "_READAHEAD_S", readahead_s)
    late = np.random.default_rng(1).integers(0, 4_000_000, 2000).tolist()
    clock = _Clock(late)
    sim = SimSensor(settings, clock_ns=clock, sleep=clock.sleep)
    out = []
    for _cycle in range(2):
        sim.open()
        for i in range(300):
            if i == 100:
                clock.now_ns += 400_000_000  # a stall: the next read catches up
            if i == 200:
                sim.move_to(40.0, -25.0, rate_deg_s=60.0)
            block = sim.read(0.01)
            out += [block.t_mono_ns - sim._start_ns, block.accel_raw]
            if block.temp_c is not None:
                out.append(block.temp_c)
        sim.close()
    return out


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"rate_hz": 3200.0},
        {"report_temp": True, "temp_end_c": 40.0, "offset_temp_g": (1e-3, -2e-3, 5e-4)},
        {"misalignment": (0.01, 0.0, 0.02), "ext_accel_every_s": 2.0},
        {"profile": "static", "noise_density_ug": 0.0},
    ],
)
def test_sim_read_ahead_gives_the_samples_of_reading_each_block_alone(changes, monkeypatch) -> None:
    settings = dataclasses.replace(SimSettings(), **changes)
    plain = _paced_reads(settings, 0.0, monkeypatch)  # 0: every read generates exactly its own samples
    ahead = _paced_reads(settings, 0.25, monkeypatch)
    assert len(plain) == len(ahead)
    for a, b in zip(plain, ahead, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(("sensor_hz", "output_hz"), [(400.0, 50.0), (1000.0, 50.0), (3200.0, 50.0), (1000.0, 7.0)])
def test_aligned_reads_end_on_the_sample_of_each_tick(sensor_hz: float, output_hz: float) -> None:
    """With align_reads, every read after the first ends on the sample that makes a tick (sent at once)."""
    config = config_from_dict({"sensor": {"sim": {"rate_hz": sensor_hz}}, "output": {"rate_hz": output_hz}})
    assert config.sensor.align_reads
    sim = SimSensor(config.sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    pipeline = Pipeline(config, sensor_hz)
    last_ns = None
    ticks_seen = ticks_at_end = longest = 0
    for n in range(400):
        block = sim.read(_read_s(config.sensor, pipeline, last_ns, sensor_hz))
        last_ns = int(block.t_mono_ns[-1])
        ticks = pipeline.process(block).ticks
        assert len(ticks) <= 1
        if n and len(ticks):  # the first read starts the tick grid on its first sample
            ticks_seen += 1
            ticks_at_end += int(ticks.t_mono_ns[-1] == block.t_mono_ns[-1])
        longest = max(longest, len(block))
    reads_per_tick = math.ceil(round(1 / output_hz / config.sensor.block_s, 9))  # block_s is the longest read
    assert ticks_seen >= 400 / reads_per_tick - 2
    assert ticks_at_end == ticks_seen
    assert longest == round(min(config.sensor.block_s, 1 / output_hz) * sensor_hz)


def test_reads_are_block_s_when_not_aligned_or_before_the_first_sample() -> None:
    config = Config()
    pipeline = Pipeline(config, 1000.0)
    assert _read_s(config.sensor, pipeline, None, 1000.0) == config.sensor.block_s
    off = SensorSettings(align_reads=False)
    assert _read_s(off, pipeline, 123, 1000.0) == off.block_s


def test_the_run_keeps_its_start_up_objects_out_of_full_collections() -> None:
    """A full collection of everything loaded (pymavlink's dialect, rerun, pyarrow) held the loop ~50 ms.

    run() freezes what exists once it has started (gc.freeze: collections skip it) and unfreezes at
    the end; the samples go on flowing meanwhile (MAVLink to a real local socket).
    """
    import gc
    import socket
    import threading
    import time

    from tiltlink.app.run import run

    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(5.0)
    config = config_from_dict(
        {"mavlink": {"connect": f"udpout:127.0.0.1:{listener.getsockname()[1]}"}, "rerun": {"sink": "off"}}
    )
    before = gc.get_freeze_count()
    stop = threading.Event()
    summary = []
    worker = threading.Thread(target=lambda: summary.append(run(config, stop=stop)), daemon=True)
    worker.start()
    try:
        listener.recv(1024)  # running: heartbeats flow
        deadline = time.monotonic() + 10.0
        frozen = gc.get_freeze_count()
        while frozen <= before and time.monotonic() < deadline:
            time.sleep(0.01)
            frozen = gc.get_freeze_count()
        assert frozen - before > 10_000  # the loaded modules' objects, not a handful
        gc.collect()  # a full collection now skips them, and the run goes on
        listener.recv(1024)
    finally:
        stop.set()
        worker.join(10.0)
        listener.close()
    assert not worker.is_alive() and summary and summary[0].heartbeats >= 1
    assert gc.get_freeze_count() == before
