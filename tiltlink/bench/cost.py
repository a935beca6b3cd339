"""The bench's cost part: pipeline throughput in memory, `tiltlink replay` wall time, `tiltlink run` streaming."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tiltlink.bench.scenarios import CONFIGURATIONS, Plan
from tiltlink.config import Config, config_from_dict, mount_matrix
from tiltlink.core import tilt
from tiltlink.core.pipeline import Pipeline
from tiltlink.samples import SampleBlock

# ----------------------------------------------------------------------------- throughput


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


# ----------------------------------------------------------------------------- replay


@dataclass
class ReplayCost:
    samples: int
    wall_s: list[float]
    ticks: int
    startup_s: float  # the same command on a 2-sample CSV: process start and imports

    @property
    def median_s(self) -> float:
        return statistics.median(self.wall_s)


def measure_replay(plan: Plan, work: Path) -> ReplayCost:
    """Wall time of ``tiltlink replay`` (a child process, start-up included) on a sim CSV."""
    from tiltlink.drivers.sim import SimSensor

    config = Config()
    sim = SimSensor(config.sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    block = sim.samples(0, plan.replay_samples)
    path = work / f"replay_{plan.replay_samples}.csv"
    data = np.column_stack([block.t_mono_ns / 1e9, block.accel_raw])
    with open(path, "w", encoding="utf-8") as f:
        f.write("time_s,x,y,z\n")
        np.savetxt(f, data, fmt=("%.6f", "%.6f", "%.6f", "%.6f"), delimiter=",")
    tiny = work / "replay_2.csv"
    with open(tiny, "w", encoding="utf-8") as f:
        f.write("time_s,x,y,z\n")
        np.savetxt(f, data[:2], fmt=("%.6f", "%.6f", "%.6f", "%.6f"), delimiter=",")
    out = work / "replay_out.csv"

    def wall(csv_path: Path) -> float:
        start = time.perf_counter()
        subprocess.run([_tiltlink_exe(), "replay", str(csv_path), "--out", str(out)], check=True, capture_output=True)
        return time.perf_counter() - start

    startup = statistics.median(wall(tiny) for _ in range(3))
    walls = [wall(path) for _ in range(plan.replay_repeats)]
    with open(out, encoding="utf-8") as f:
        ticks = sum(1 for _ in f) - 1
    return ReplayCost(plan.replay_samples, walls, ticks, startup)


def _tiltlink_exe() -> str:
    return str(Path(sys.executable).with_name("tiltlink"))


# ----------------------------------------------------------------------------- streaming


@dataclass
class StreamCost:
    rate_hz: float
    rerun: bool
    block_s: float
    aligned: bool  # [sensor] align_reads: each read ends on a tick's sample
    duration_s: float
    cpu_pct: float  # steady state: the process's CPU-time clock over wall, after the warm-up
    cpu_pct_lifetime: float  # whole process (start-up included), from wait4
    peak_rss_mb: float  # VmHWM shortly before the end of the run
    latency_ms: dict[str, float]  # processing: read done -> MAVLink sent
    age_ms: dict[str, float]  # newest tick's sample time -> sent (includes waiting for the rest of the block)
    attitude_bytes: int


def default_loop(s: StreamCost) -> bool:
    """A run with the default [sensor] block_s and align_reads (the targets are judged on these)."""
    sensor = Config().sensor
    return s.block_s == sensor.block_s and s.aligned == sensor.align_reads


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, every thread) of a running process: its CPU-time clock (ns), else /proc ticks."""
    try:
        return time.clock_gettime_ns(_process_cpu_clock(pid)) / 1e9
    except (OSError, AttributeError):  # not Linux (no clock_gettime_ns, or no such clock)
        return process_cpu_ticks_s(pid)


def _process_cpu_clock(pid: int) -> int:
    """clock_getcpuclockid(pid) as Linux builds it: ~pid << 3 | CPUCLOCK_SCHED (2), the whole thread group."""
    return (~pid << 3) | 2


def process_cpu_ticks_s(pid: int) -> float:
    """CPU seconds (user + system) of a running process in the OS's clock ticks (10 ms), from /proc/<pid>/stat."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)


@contextlib.contextmanager
def udp_reader() -> Iterator[tuple[int, list[int]]]:
    """A UDP socket on 127.0.0.1 read by a thread until the block ends: (its port, [bytes received so far])."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    received = [0]
    done = threading.Event()

    def drain() -> None:
        while not done.is_set():
            try:
                received[0] += len(sock.recv(65536))
            except TimeoutError:
                continue

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        yield sock.getsockname()[1], received
    finally:
        done.set()
        reader.join()
        sock.close()


def write_stream_config(
    work: Path, tag: str, rate_hz: float, rerun: bool, port: int, block_s: float, aligned: bool
) -> Path:
    """The streaming run's config: the sim at rate_hz, MAVLink to the local port, Rerun to a file in work or off."""
    path = work / f"stream_{tag}.toml"
    path.write_text(
        f"[sensor]\nblock_s = {block_s!r}\nalign_reads = {str(aligned).lower()}\n[sensor.sim]\nrate_hz = {rate_hz!r}\n"
        f'[mavlink]\nconnect = "udpout:127.0.0.1:{port}"\n'
        f'[rerun]\nsink = "{"file" if rerun else "off"}"\npath = "{(work / f"stream_{tag}.rrd").as_posix()}"\n',
        encoding="utf-8",
    )
    return path


def _proc_hwm_mb(pid: int) -> float:
    """Peak RSS (VmHWM) of a running process, MB. Not wait4's ru_maxrss: for a forked child that
    counts the parent's pages from before exec, i.e. the bench's own memory."""
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def measure_stream(
    plan: Plan, work: Path, rate_hz: float, rerun: bool, block_s: float | None = None, aligned: bool | None = None
) -> StreamCost:
    """``tiltlink run`` with the sim at rate_hz for plan.stream_s, MAVLink to a local UDP reader.

    block_s, aligned: [sensor] block_s and align_reads (None: the defaults).
    """
    block_s = Config().sensor.block_s if block_s is None else block_s
    aligned = Config().sensor.align_reads if aligned is None else aligned
    tag = f"{int(rate_hz)}_{'rerun' if rerun else 'norerun'}_{block_s:g}{'' if aligned else '_unaligned'}"
    with udp_reader() as (port, received):
        config_path = write_stream_config(work, tag, rate_hz, rerun, port, block_s, aligned)
        latency_path = work / f"latency_{tag}.npy"
        cmd = [_tiltlink_exe(), "run", "--config", str(config_path), "--duration", str(plan.stream_s)]
        cmd += ["--latency-out", str(latency_path)]
        start = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            time.sleep(plan.stream_warmup_s)
            cpu0, wall0 = process_cpu_s(proc.pid), time.monotonic()
            time.sleep(max(0.5, plan.stream_s - plan.stream_warmup_s - 0.5))
            cpu1, wall1 = process_cpu_s(proc.pid), time.monotonic()
            hwm_mb = _proc_hwm_mb(proc.pid)
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
        finally:
            if proc.returncode is None:
                proc.kill()
                proc.wait()
    wall = time.monotonic() - start
    if proc.returncode != 0:
        raise RuntimeError(f"tiltlink run exited with {proc.returncode}: {' '.join(cmd)}")
    rows = np.load(latency_path)
    processing_ms = (rows[:, 1] - rows[:, 0]) / 1e6
    age_ms = (rows[:, 1] - rows[:, 3]) / 1e6
    return StreamCost(
        rate_hz=rate_hz,
        rerun=rerun,
        block_s=block_s,
        aligned=aligned,
        duration_s=plan.stream_s,
        cpu_pct=100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        cpu_pct_lifetime=100.0 * (usage.ru_utime + usage.ru_stime) / wall,
        peak_rss_mb=hwm_mb,
        latency_ms=_percentiles(processing_ms),
        age_ms=_percentiles(age_ms),
        attitude_bytes=received[0],
    )


@dataclass
class StageCost:
    """In-process cost of each stage of the run loop at the streaming block size, % of one core."""

    rate_hz: float
    block_s: float
    sim_pct: float
    pipeline_pct: float
    mavlink_pct: float


def measure_stages(rate_hz: float, blocks: int = 2000) -> StageCost:
    """Median per-block time of sim.read, Pipeline.process and MavlinkOutput.send_ticks, times blocks/s.

    The sim stands in for a sensor driver; its cost (trajectory, vibration lines, noise) is not
    what a real driver pays, so the streaming CPU figure is shown with this split beside it.
    """
    from tiltlink.drivers.sim import SimSensor
    from tiltlink.mavlink.output import MavlinkOutput

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    config = config_from_dict(
        {"sensor": {"sim": {"rate_hz": rate_hz}}, "mavlink": {"connect": f"udpout:127.0.0.1:{sock.getsockname()[1]}"}}
    )
    block_s = config.sensor.block_s
    sim = SimSensor(config.sensor.sim, realtime=False)
    sim.open()
    pipeline = Pipeline(config, rate_hz)
    times = np.zeros((blocks, 3))
    with MavlinkOutput(config.mavlink) as mav:
        for i in range(blocks):
            t0 = time.perf_counter()
            block = sim.read(block_s)
            t1 = time.perf_counter()
            result = pipeline.process(block)
            t2 = time.perf_counter()
            mav.send_ticks(result.ticks, pipeline.epoch_ns)
            t3 = time.perf_counter()
            times[i] = (t1 - t0, t2 - t1, t3 - t2)
            try:
                while sock.recv(65536):
                    pass
            except BlockingIOError:
                pass
    sock.close()
    mean = times[blocks // 10 :].mean(axis=0)  # mean: ticks fall in every other block or so
    per_s = 100.0 / block_s
    return StageCost(rate_hz, block_s, mean[0] * per_s, mean[1] * per_s, mean[2] * per_s)


def _percentiles(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {k: float("nan") for k in ("p50", "p95", "p99", "max")}
    p50, p95, p99 = np.percentile(x, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(x.max())}
