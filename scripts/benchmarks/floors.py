"""What the chosen dependencies' compiled code and this machine allow, whatever tiltlink's Python does.

Three floors, each measured in this process beside the figure it bounds:

  kernels   the compiled calls the default pipeline cannot do without, on the default sim's samples
            in blocks of 16384 (scipy's biquad over three axes at the sensor rate; at each 50 Hz tick
            the angles' and quaternion's hypot/arctan2/cos/sin and the Kalman rates' lfilter over
            six states), with nothing else: samples/s, and its ratio to ahrs.filters.Tilt on the same
            samples. The pipeline cannot beat this ratio; the issue's target is 2.5.
  wake      CPU % of one core of a loop that sleeps 20 ms and wakes (50 times a second, as
            `tiltlink run` does), doing nothing / sending one 160-byte UDP datagram to a local reader.
  cold      the first numpy call after a 20 ms sleep against the same call warm, microseconds.

    python scripts/benchmarks/floors.py
"""

from __future__ import annotations

import dataclasses
import resource
import socket
import statistics
import time

import numpy as np

from tiltlink import kernels
from tiltlink.bench import Plan, _ThroughputCase, udp_reader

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


def main() -> None:
    # the bench's throughput case: the default sim's first 1 M samples, and ahrs Tilt timed on them
    case = _ThroughputCase(dataclasses.replace(Plan.make(quick=False), throughput_samples=1_000_000))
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
    idle = [wake_loop(8.0, send=False) for _ in range(2)]
    sending = [wake_loop(8.0, send=True) for _ in range(2)]
    print("wake: a loop that sleeps 20 ms and wakes, CPU % of one core (2 runs each):")
    for name, values in (("doing nothing", idle), ("one UDP datagram per wake", sending)):
        print(f"  {name:30s}  {statistics.median(values):.2f} %  ({', '.join(f'{v:.2f}' for v in values)})")
    cold, warm = cold_call_us()
    print(f"cold: np.arctan2 on 3 values after a 20 ms sleep {cold:.1f} us, back to back {warm:.2f} us")


if __name__ == "__main__":
    main()
