"""Streaming cost on the real serial path: tiltlink against the paced script, on the same pty stream.

Each measured process reads a pseudo-terminal that its own feed process (``tiltlink.bench.pty_feed``)
writes at the sensor rate in 2 ms bursts, as USB CDC delivers a bridge's data, and sends MAVLink to
a local UDP reader. CPU is the process's own (/proc/<pid>/stat, user + system) over the steady part
of the run. tiltlink and the paced script (``tiltlink.bench.paced_script``) are run in turn, round
after round, so that the machine's drift lands on both; the figures are medians over rounds.
"""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import time
import tty
from dataclasses import dataclass
from pathlib import Path

from tiltlink.bench.cost import process_cpu_s, udp_reader
from tiltlink.bench.pty_feed import COUNTS_PER_G

_STREAMING_BYTES = 2000  # ATTITUDE is flowing (HEARTBEATs alone would take minutes to send this much)
BURST_MS = 2.0  # USB CDC hands a bridge's data to the host in bursts about this far apart
TILTLINK, TILTLINK_RERUN, SCRIPT = "tiltlink", "tiltlink + Rerun", "paced script"
ESTIMATORS = (TILTLINK, TILTLINK_RERUN, SCRIPT)


@dataclass(frozen=True)
class SerialStreamCase:
    """One stream: the bridge's format and rate."""

    fmt: str  # "ascii" | "binary"
    rate_hz: float


@dataclass
class SerialStreamCost:
    case: SerialStreamCase
    cpu_pct: dict[str, float]  # estimator -> median % of one core over the rounds
    cpu_pct_rounds: dict[str, list[float]]
    attitude_bytes: dict[str, int]  # estimator -> MAVLink bytes received in the last round (it did run)

    def ratio(self, estimator: str) -> float:
        """``estimator``'s CPU over the paced script's (targets: <= 1.0 for tiltlink, <= 1.5 with Rerun on)."""
        return self.cpu_pct[estimator] / self.cpu_pct[SCRIPT]


def _tiltlink_config(work: Path, tag: str, case: SerialStreamCase, rerun: bool, port_path: str, udp_port: int) -> Path:
    path = work / f"serial_{tag}.toml"
    rrd = (work / f"serial_{tag}.rrd").as_posix()
    path.write_text(
        '[sensor]\ndriver = "serial"\n'
        f'[sensor.serial]\nport = "{port_path}"\nformat = "{case.fmt}"\nrate_hz = {case.rate_hz!r}\n'
        f'columns = "{"t_us,x,y,z" if case.fmt == "ascii" else ""}"\nscale = {1.0 / COUNTS_PER_G!r}\n'
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        f'[mavlink]\nconnect = "udpout:127.0.0.1:{udp_port}"\n'
        f'[rerun]\nsink = "{"file" if rerun else "off"}"\npath = "{rrd}"\n',
        encoding="utf-8",
    )
    return path


def _one_run(work: Path, tag: str, estimator: str, case: SerialStreamCase, seconds: float, warmup_s: float):
    """CPU % of one core of ``estimator`` over the steady part of one run, and the MAVLink bytes it sent."""
    master, slave = os.openpty()
    tty.setraw(slave)
    port_path = os.ttyname(slave)
    feed_cmd = [sys.executable, "-m", "tiltlink.bench.pty_feed", "--fd", str(master), "--rate-hz", str(case.rate_hz)]
    run_s = warmup_s + seconds + 60.0  # ended by SIGTERM once measured; start-up may take a while on a loaded machine
    feed_cmd += ["--format", case.fmt, "--seconds", str(run_s + 5.0), "--burst-ms", str(BURST_MS)]
    with udp_reader() as (udp_port, received):
        feed = subprocess.Popen(feed_cmd, pass_fds=(master,), stdout=subprocess.DEVNULL)
        if estimator != SCRIPT:
            config = _tiltlink_config(work, tag, case, estimator == TILTLINK_RERUN, port_path, udp_port)
            exe = str(Path(sys.executable).with_name("tiltlink"))
            cmd = [exe, "run", "--config", str(config), "--duration", str(run_s)]
        else:
            cmd = [sys.executable, "-m", "tiltlink.bench.paced_script", "--port", port_path, "--format", case.fmt]
            cmd += ["--rate-hz", str(case.rate_hz), "--connect", f"udpout:127.0.0.1:{udp_port}"]
            cmd += ["--seconds", str(run_s)]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 60.0
            while received[0] < _STREAMING_BYTES and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)  # start-up (imports, the rate probe) is not what is measured
            time.sleep(warmup_s)
            cpu0, wall0, sent0 = process_cpu_s(proc.pid), time.monotonic(), received[0]
            time.sleep(seconds)
            cpu1, wall1, sent = process_cpu_s(proc.pid), time.monotonic(), received[0] - sent0
            proc.send_signal(signal.SIGTERM)
            _, stderr = proc.communicate(timeout=30)
        finally:
            for p in (proc, feed):
                if p.poll() is None:
                    p.kill()
                    p.wait()
            os.close(master)
            os.close(slave)
    if estimator != SCRIPT and proc.returncode != 0:
        raise RuntimeError(f"{estimator} exited with {proc.returncode}: {stderr.decode(errors='replace')[-500:]}")
    return 100.0 * (cpu1 - cpu0) / (wall1 - wall0), sent


def measure_serial_stream(
    case: SerialStreamCase, work: Path, *, seconds: float = 20.0, warmup_s: float = 4.0, rounds: int = 3
) -> SerialStreamCost:
    """tiltlink (Rerun off, then on) and the paced script in turn, ``rounds`` times, on the same stream; medians."""
    work.mkdir(parents=True, exist_ok=True)
    tag = f"{case.fmt}_{int(case.rate_hz)}"
    per: dict[str, list[float]] = {e: [] for e in ESTIMATORS}
    sent: dict[str, int] = {}
    for _ in range(rounds):
        for estimator in ESTIMATORS:
            pct, sent[estimator] = _one_run(work, f"{tag}_{len(per[estimator])}", estimator, case, seconds, warmup_s)
            per[estimator].append(pct)
    return SerialStreamCost(case, {e: statistics.median(v) for e, v in per.items()}, per, sent)


__all__ = [
    "ESTIMATORS",
    "SCRIPT",
    "TILTLINK",
    "TILTLINK_RERUN",
    "SerialStreamCase",
    "SerialStreamCost",
    "measure_serial_stream",
]
