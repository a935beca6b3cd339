"""What the chosen dependencies' compiled code and this machine allow, whatever tiltlink's Python does.

Each part is measured in this process beside the figure it bounds:

  kernels   the compiled calls the default pipeline cannot do without, on the default sim's samples
            in blocks of 16384 (scipy's biquad over three axes at the sensor rate; at each 50 Hz tick
            the angles' and quaternion's hypot/arctan2/cos/sin and the Kalman rates' lfilter over
            six states), with nothing else: samples/s, and its ratio to ahrs.filters.Tilt on the same
            samples. The pipeline cannot beat this ratio; the issue's target is 2.5.
  parts     the default pipeline beside itself with `[filter] lag_compensation = false`, and with the
            rate estimator's update replaced by zeros as well (a measurement device, not a setting):
            what the Kalman rates and the lag prediction cost, as samples/s and ratios to ahrs.
  wake      CPU % of one core of a loop that sleeps 20 ms and wakes (50 times a second, as
            `tiltlink run` does), doing nothing / sending one 160-byte UDP datagram to a local reader.
  cold      the first numpy call after a 20 ms sleep against the same call warm, microseconds; and
            the work of a streaming read, Pipeline.process on the sim's 20 samples (1 kHz) and 64
            samples (3.2 kHz) with the VIBE level on (as with Rerun on), and a pure-Python loop of
            the same kind (the plain-float low-pass on 20 samples), in thread CPU microseconds after
            sleeps of 0, 1, 5 and 20 ms, in rounds of 10 calls per sleep: how much slower this
            machine runs the same code after the loop's 20 ms sleep.

    python scripts/benchmarks/floors.py
"""

from __future__ import annotations

import dataclasses
import resource
import socket
import statistics
import time

import numpy as np

from tiltlink import kernels, rates
from tiltlink.bench.cost import ThroughputCase, udp_reader
from tiltlink.bench.scenarios import Plan
from tiltlink.config import Config
from tiltlink.filters import LowPass
from tiltlink.pipeline import Pipeline
from tiltlink.samples import SampleBlock

BLOCK = 16384


def kernels_only(m: np.ndarray, fs: float, output_hz: float = 50.0) -> float:
    """Samples/s of the unavoidable compiled calls alone (see the module docstring)."""
    sos = kernels.butter_lowpass_sos(2, 5.0, fs)
    per_tick = round(fs / output_hz)
    den = np.array([1.0, -1.9, 0.9])
    one = np.array([1.0])
    rows_all = np.ascontiguousarray(m.T)
    start = time.perf_counter()
    zi = np.zeros((3, sos.shape[0], 2))
    zr = np.zeros((6, 2))
    for i in range(0, m.shape[0], BLOCK):
        rows = rows_all[:, i : i + BLOCK].copy()
        kernels.sosfilt_inplace(sos, rows, zi)  # the low-pass, at the sensor rate
        mx, my, mz = rows[:, ::per_tick]  # the ticks
        y, zr = kernels.lfilter(one, den, np.concatenate([rows[:, ::per_tick]] * 2), -1, zr)  # the rates
        alpha2 = np.arctan2(mx, np.hypot(my, mz))  # eq. 9-12 and SPEC 5
        np.arctan2(my, np.hypot(mx, mz))
        roll = np.arctan2(my, mz)
        np.cos(roll / 2), np.sin(roll / 2), np.cos(alpha2 / 2), np.sin(alpha2 / 2)  # the quaternion
    return m.shape[0] / (time.perf_counter() - start)


def parts(case: ThroughputCase, repeats: int = 5) -> dict[str, float]:
    """Median samples/s of the default pipeline, without lag prediction, and without the rates too (interleaved)."""
    update = rates.RateEstimator.update
    default = case.config
    no_lag = dataclasses.replace(default, filter=dataclasses.replace(default.filter, lag_compensation=False))
    got: dict[str, list[float]] = {"default": [], "no lag prediction": [], "no lag prediction, rates zero": []}
    try:
        for _ in range(repeats):
            case.config = default
            got["default"].append(case.pipeline(BLOCK))
            case.config = no_lag
            got["no lag prediction"].append(case.pipeline(BLOCK))
            rates.RateEstimator.update = lambda self, dt_s, m_tilt, valid: np.zeros((len(valid), 3))
            got["no lag prediction, rates zero"].append(case.pipeline(BLOCK))
            rates.RateEstimator.update = update
    finally:
        rates.RateEstimator.update = update
        case.config = default
    return {k: statistics.median(v) for k, v in got.items()}


def _thread_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_THREAD)
    return usage.ru_utime + usage.ru_stime


def wake_loop(seconds: float, send: bool) -> float:
    """CPU % of one core of this thread over a 50 Hz sleep-and-wake loop (optionally one datagram per wake)."""
    with udp_reader() as (port, _), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        address, payload = ("127.0.0.1", port), bytes(160)
        cpu0, t0 = _thread_cpu_s(), time.monotonic()
        while time.monotonic() - t0 < seconds:
            time.sleep(0.02)
            if send:
                sender.sendto(payload, address)
        return 100.0 * (_thread_cpu_s() - cpu0) / (time.monotonic() - t0)


def cold_call_us(gap_s: float = 0.02, n: int = 100) -> tuple[float, float]:
    """(cold, warm) median microseconds of np.arctan2 on three values, after a sleep of gap_s and back to back."""
    x, y = [0.1, 0.2, 0.3], [0.9, 0.8, 0.7]
    cold = []
    for _ in range(n):
        time.sleep(gap_s)
        a = time.perf_counter_ns()
        np.arctan2(x, y).tolist()
        cold.append(time.perf_counter_ns() - a)
    a = time.perf_counter_ns()
    for _ in range(n):
        np.arctan2(x, y).tolist()
    return statistics.median(cold) / 1e3, (time.perf_counter_ns() - a) / n / 1e3


GAPS_S = (0.0, 0.001, 0.005, 0.02)


def cold_work_us(rate_hz: float, reads: int = 1600) -> dict[str, dict[float, float]]:
    """Median thread-CPU us of a streaming read's Pipeline.process and of a pure-Python loop, per sleep before it."""
    from tiltlink.drivers.sim import SimSensor

    config = Config()
    sim = SimSensor(dataclasses.replace(config.sensor.sim, rate_hz=rate_hz), realtime=False, clock_ns=lambda: 0)
    sim.open()
    size = round(rate_hz / config.output.rate_hz)  # a read per output tick, as `tiltlink run` reads
    whole = sim.samples(0, size * (reads + 100))
    low, high = whole.range_low, whole.range_high
    blocks = [
        SampleBlock(whole.t_mono_ns[i : i + size], whole.accel_raw[i : i + size], range_low=low, range_high=high)
        for i in range(0, size * (reads + 100), size)
    ]
    pipeline = Pipeline(config, sim.sample_rate_hz)
    pipeline.enable_vibration_report()
    lowpass = LowPass(config.filter, sim.sample_rate_hz)
    plain = [tuple(row) for row in whole.accel_raw[:20].tolist()]
    for block in blocks[:100]:
        pipeline.process(block)
        lowpass.process_samples(plain)
    got: dict[str, dict[float, list[int]]] = {"process": {g: [] for g in GAPS_S}, "python": {g: [] for g in GAPS_S}}
    work = {"process": lambda block: pipeline.process(block), "python": lambda block: lowpass.process_samples(plain)}
    rest = iter(blocks[100:])
    for _ in range(reads // (len(GAPS_S) * 2 * 10)):  # rounds of 10 calls per gap and kind, so load hits all alike
        for gap in GAPS_S:
            for what, call in work.items():
                for k in range(10):
                    block = next(rest)
                    if gap:
                        time.sleep(gap)
                    a = time.thread_time_ns()
                    call(block)
                    if k >= 2:  # the first two settle from the previous gap
                        got[what][gap].append(time.thread_time_ns() - a)
    return {what: {g: statistics.median(v) / 1e3 for g, v in by_gap.items()} for what, by_gap in got.items()}


def main() -> None:
    # the bench's throughput case: the default sim's first 1 M samples, and ahrs Tilt timed on them
    case = ThroughputCase(dataclasses.replace(Plan.make(quick=False), throughput_samples=1_000_000))
    m, fs = case.m_tilt, case.fs
    runs: dict[str, list[float]] = {"kernels": [], "ahrs quaternion": [], "ahrs angles": []}
    for _ in range(5):  # interleaved, so load changes hit all alike
        runs["kernels"].append(kernels_only(m, fs))
        runs["ahrs quaternion"].append(case.ahrs("quaternion"))
        runs["ahrs angles"].append(case.ahrs("angles"))
    med = {k: statistics.median(v) for k, v in runs.items()}
    print(f"kernels only, {fs:g} Hz sensor, blocks of {BLOCK}, median of 5:")
    print(f"  the unavoidable compiled calls  {med['kernels'] / 1e6:6.2f} M samples/s")
    for name in ("ahrs quaternion", "ahrs angles"):
        print(f"  {name:30s}  {med[name] / 1e6:6.2f} M samples/s   kernels / it = {med['kernels'] / med[name]:.2f}")
    print(f"parts: the pipeline, {fs:g} Hz sensor, blocks of {BLOCK}, median of 5:")
    for name, rate in parts(case).items():
        q, a = med["ahrs quaternion"], med["ahrs angles"]
        print(f"  {name:30s}  {rate / 1e6:6.2f} M samples/s   x ahrs quaternion {rate / q:.2f}, angles {rate / a:.2f}")
    idle = [wake_loop(8.0, send=False) for _ in range(2)]
    sending = [wake_loop(8.0, send=True) for _ in range(2)]
    print("wake: a loop that sleeps 20 ms and wakes, CPU % of one core (2 runs each):")
    for name, values in (("doing nothing", idle), ("one UDP datagram per wake", sending)):
        print(f"  {name:30s}  {statistics.median(values):.2f} %  ({', '.join(f'{v:.2f}' for v in values)})")
    cold, warm = cold_call_us()
    print(f"cold: np.arctan2 on 3 values after a 20 ms sleep {cold:.1f} us, back to back {warm:.2f} us")
    print("cold: thread CPU us after a sleep of " + ", ".join(f"{g * 1e3:g}" for g in GAPS_S) + " ms (median):")
    rows = []
    for rate in (1000.0, 3200.0):
        work = cold_work_us(rate)
        rows.append((f"Pipeline.process, {round(rate / 50)} samples ({rate:g} Hz)", work["process"]))
        if rate == 1000.0:
            rows.append(("plain-float low-pass, 20 samples", work["python"]))
    for name, us in rows:
        line = "  ".join(f"{us[g]:7.1f}" for g in GAPS_S)
        print(f"  {name:38s} {line}   20 ms / back to back = {us[0.02] / us[0.0]:.1f}")


if __name__ == "__main__":
    main()
