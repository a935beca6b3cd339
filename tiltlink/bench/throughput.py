"""The bench's throughput part: the pipeline in memory against ahrs Tilt and the numpy script, per configuration."""

from __future__ import annotations

import dataclasses
import statistics
import time
from dataclasses import dataclass, field

import numpy as np

from tiltlink.bench.plan import Plan
from tiltlink.bench.scenarios import CONFIGURATIONS
from tiltlink.config import Config, mount_matrix
from tiltlink.core import tilt
from tiltlink.core.pipeline import Pipeline
from tiltlink.samples import SampleBlock


@dataclass
class Throughput:
    samples: int
    block_samples: dict[int, float]  # block size -> median samples/s of the pipeline
    ahrs_quaternion: float  # median samples/s, ahrs.filters.Tilt default (quaternion) output
    ahrs_angles: float  # ... representation="angles"
    numpy_script: float  # median samples/s of the obvious numpy script (sosfilt, atan2, gate) on the same samples
    runs: dict[str, list[float]]
    # sensor rate Hz -> median samples/s of (tiltlink in blocks of 16384, ahrs quaternion, ahrs angles): the
    # same default settings at other sensor rates (more samples per 50 Hz tick), informational
    by_rate: dict[float, tuple[float, ...]] = field(default_factory=dict)


class ThroughputCase:
    """The default settings on the default sim's samples at one sensor rate, and ahrs Tilt on the same samples."""

    def __init__(self, plan: Plan, rate_hz: float | None = None) -> None:
        from tiltlink.drivers.sim import SimSensor

        self.config = Config()
        settings = self.config.sensor.sim
        if rate_hz is not None:
            settings = dataclasses.replace(settings, rate_hz=rate_hz)
        self.base = min(plan.throughput_samples, 1_000_000)
        sim = SimSensor(settings, realtime=False, clock_ns=lambda: 0)
        sim.open()
        self.block = sim.samples(0, self.base)
        self.fs = sim.sample_rate_hz
        self.repeats = plan.throughput_samples // self.base
        rotation = tilt.mount_rotation(mount_matrix(self.config.mount.axes))
        cal = self.config.calibration
        self.m_tilt = tilt.to_tilt_frame(tilt.normalise(self.block.accel_raw, cal.offset, cal.gain), rotation)

    def pipeline(self, bsize: int) -> float:
        pipeline = Pipeline(self.config, self.fs)
        block, base = self.block, self.base
        u, t0 = block.accel_raw, block.t_mono_ns
        low, high = block.range_low, block.range_high
        period_ns = int(round(base * 1e9 / self.fs))
        start = time.perf_counter()
        for r in range(self.repeats):
            t = t0 + r * period_ns
            for i in range(0, base, bsize):
                pipeline.process(SampleBlock(t[i : i + bsize], u[i : i + bsize], range_low=low, range_high=high))
        return self.repeats * base / (time.perf_counter() - start)

    def numpy_script(self) -> float:
        """The obvious numpy script on the same samples, in one call: eq. 8, sosfilt, a tick every
        period, atan2 roll and pitch, a ±5 % |m| gate. Its best case (one block, no state carried)."""
        from scipy import signal

        cal = self.config.calibration
        sos = signal.butter(2, 5.0, fs=self.fs, output="sos")
        step = max(1, round(self.fs / self.config.output.rate_hz))
        offset, gain = np.asarray(cal.offset), np.asarray(cal.gain)
        start = time.perf_counter()
        for _ in range(self.repeats):
            m = (self.block.accel_raw - offset) / gain
            f = signal.sosfilt(sos, m, axis=0)[step - 1 :: step]
            norm = np.sqrt(np.einsum("ij,ij->i", f, f))
            keep = np.abs(norm - 1.0) < 0.05
            np.arctan2(f[keep, 1], f[keep, 2])
            np.arctan2(f[keep, 0], np.hypot(f[keep, 1], f[keep, 2]))
        return self.repeats * self.base / (time.perf_counter() - start)

    def ahrs(self, representation: str) -> float:
        from ahrs.filters import Tilt

        start = time.perf_counter()
        for _ in range(self.repeats):
            Tilt(acc=self.m_tilt, representation=representation)
        return self.repeats * self.base / (time.perf_counter() - start)


THROUGHPUT_RATES_HZ = (1000.0, 3200.0)  # other sensor rates in the throughput section (the default sim's is first)


def measure_throughput(plan: Plan, block_sizes: tuple[int, ...] = (4096, 16384)) -> Throughput:
    """Samples/s of Pipeline.process over ``plan.throughput_samples`` samples, and of ahrs Tilt on them.

    The default sim (400 Hz) in blocks of each size; then, in blocks of 16384, the same settings at
    THROUGHPUT_RATES_HZ (more samples per output tick, so less tick work per sample).
    """
    cases = {None: ThroughputCase(plan), **{rate: ThroughputCase(plan, rate) for rate in THROUGHPUT_RATES_HZ}}
    default = cases[None]
    runs: dict[str, list[float]] = {f"tiltlink/{b}": [] for b in block_sizes}
    runs["ahrs quaternion"] = []
    runs["ahrs angles"] = []
    runs["numpy script"] = []
    for rate in THROUGHPUT_RATES_HZ:
        runs.update({f"{rate:g} Hz tiltlink": [], f"{rate:g} Hz ahrs quaternion": [], f"{rate:g} Hz ahrs angles": []})
    for _ in range(plan.throughput_repeats):  # interleaved, so load changes hit all alike
        for b in block_sizes:
            runs[f"tiltlink/{b}"].append(default.pipeline(b))
        runs["ahrs quaternion"].append(default.ahrs("quaternion"))
        runs["ahrs angles"].append(default.ahrs("angles"))
        runs["numpy script"].append(default.numpy_script())
        for rate in THROUGHPUT_RATES_HZ:
            case = cases[rate]
            runs[f"{rate:g} Hz tiltlink"].append(case.pipeline(16384))
            runs[f"{rate:g} Hz ahrs quaternion"].append(case.ahrs("quaternion"))
            runs[f"{rate:g} Hz ahrs angles"].append(case.ahrs("angles"))
    med = {k: statistics.median(v) for k, v in runs.items()}
    by_rate: dict[float, tuple[float, ...]] = {}
    if 16384 in block_sizes:
        by_rate[default.fs] = (med["tiltlink/16384"], med["ahrs quaternion"], med["ahrs angles"])
    for rate in THROUGHPUT_RATES_HZ:
        by_rate[rate] = tuple(med[f"{rate:g} Hz {what}"] for what in ("tiltlink", "ahrs quaternion", "ahrs angles"))
    return Throughput(
        samples=default.repeats * default.base,
        block_samples={b: med[f"tiltlink/{b}"] for b in block_sizes},
        ahrs_quaternion=med["ahrs quaternion"],
        ahrs_angles=med["ahrs angles"],
        numpy_script=med["numpy script"],
        runs=runs,
        by_rate=by_rate,
    )


def measure_configuration_throughput(plan: Plan, block: int = 16384) -> dict[str, float]:
    """Median samples/s of Pipeline.process for each of CONFIGURATIONS on the default sim's samples.

    Interleaved runs in the same process, so the ratios to the fixed filter hold under load.
    """
    from tiltlink.drivers.sim import SimSensor

    config = Config()
    n = 1_000_000 if not plan.quick else 100_000
    sim = SimSensor(config.sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    samples = sim.samples(0, n)
    fs = sim.sample_rate_hz
    runs: dict[str, list[float]] = {name: [] for name in CONFIGURATIONS}
    for _ in range(3):
        for name, overrides in CONFIGURATIONS.items():
            pipeline = Pipeline(dataclasses.replace(config, filter=dataclasses.replace(config.filter, **overrides)), fs)
            start = time.perf_counter()
            for i in range(0, n, block):
                pipeline.process(
                    SampleBlock(
                        samples.t_mono_ns[i : i + block],
                        samples.accel_raw[i : i + block],
                        range_low=samples.range_low,
                        range_high=samples.range_high,
                    )
                )
            runs[name].append(n / (time.perf_counter() - start))
    return {name: statistics.median(v) for name, v in runs.items()}


__all__ = [
    "THROUGHPUT_RATES_HZ",
    "Throughput",
    "ThroughputCase",
    "measure_configuration_throughput",
    "measure_throughput",
]
