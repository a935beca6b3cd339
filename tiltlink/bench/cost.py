"""The bench's child-process cost: `tiltlink replay` wall time, `tiltlink run` streaming on the sim."""

from __future__ import annotations

import contextlib
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tiltlink.bench.plan import Plan
from tiltlink.config import Config, config_from_dict
from tiltlink.core.pipeline import Pipeline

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


__all__ = [
    "ReplayCost",
    "StageCost",
    "StreamCost",
    "default_loop",
    "measure_replay",
    "measure_stages",
    "measure_stream",
    "process_cpu_s",
    "process_cpu_ticks_s",
    "udp_reader",
    "write_stream_config",
]
