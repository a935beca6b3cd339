"""Streaming cost on the real serial path: tiltlink against the paced script, on the same pty stream.

Each measured process reads a pseudo-terminal that its own feed process (``tiltlink.bench.pty_feed``)
writes at the sensor rate in 2 ms bursts, as USB CDC delivers a bridge's data, and sends MAVLink to
a local UDP reader. CPU is the process's own (its CPU-time clock, ns, user + system) over the steady
part of the run.

Both sections measure the same way, round after round: in each round every process runs side by side,
each on a stream of its own, measured over the same window, so that the machine's load (which drifts
from one round to the next) lands on all alike; a ratio is the median over rounds of the two processes'
CPU in the same round (paired), shown with the range of the per-round ratios.

- ``measure_serial_stream``: tiltlink (Rerun off and on) and the paced script (``tiltlink.bench.paced_script``);
  the ratios are tiltlink's over the script's.
- ``measure_fused_stream``: tiltlink on a stream without a gyro, on the same stream with ``gx,gy,gz`` (or gyro
  frames) but ``[gyro] use = "off"`` (what parsing and carrying the gyro costs), and fused; on the serial path
  or the sim; the ratio is fused over accel-only.
"""

from __future__ import annotations

import contextlib
import os
import signal
import statistics
import subprocess
import sys
import time
import tty
from collections.abc import Callable, Iterator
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


class _PairedRounds:
    """Per-round CPU of processes that ran side by side, and ratios paired within each round."""

    cpu_pct_rounds: dict[str, list[float]]  # process -> % of one core in each round

    def _baseline(self, name: str) -> str:
        raise NotImplementedError

    @property
    def cpu_pct(self) -> dict[str, float]:
        """Process -> median % of one core over the rounds."""
        return {v: statistics.median(p) for v, p in self.cpu_pct_rounds.items()}

    def ratio_rounds(self, name: str) -> list[float]:
        """``name``'s CPU over its baseline's, in each round (paired)."""
        base = self.cpu_pct_rounds[self._baseline(name)]
        return [v / b for v, b in zip(self.cpu_pct_rounds[name], base, strict=True)]

    def ratio(self, name: str) -> float:
        """The median of ``ratio_rounds(name)``."""
        return statistics.median(self.ratio_rounds(name))


@dataclass
class SerialStreamCost(_PairedRounds):
    case: SerialStreamCase
    cpu_pct_rounds: dict[str, list[float]]  # estimator -> % of one core in each round
    attitude_bytes: dict[str, int]  # estimator -> MAVLink bytes received over the last round's measured window

    def _baseline(self, name: str) -> str:
        return SCRIPT  # targets: tiltlink <= 1.0 x, with Rerun on <= 1.5 x


# Fused runs: the rocking stream is never at rest, so the fused estimator is told to count itself
# converged after this long ([gyro] settle_s), as accel-only publishes after its first second.
FUSED_SETTLE_S = 1.0
# ... and on the serial stream, accel-only runs without the motion gate, which rejects most of the
# rocking as `moving`: every variant then publishes every tick (the same MAVLink work).
SAME_OUTPUT_TOML = "[validity]\nmotion_gate = false\n"


def _gyro_toml(gyro_use: str | None) -> str:
    """The [gyro] section of a run on a stream with a gyro (None: a stream without)."""
    return "" if gyro_use is None else f'[gyro]\nuse = "{gyro_use}"\nsettle_s = {FUSED_SETTLE_S!r}\n'


def _tiltlink_config(
    work: Path,
    tag: str,
    case: SerialStreamCase,
    rerun: bool,
    port_path: str,
    udp_port: int,
    gyro_use: str | None = None,
    extra_toml: str = "",
) -> Path:
    """tiltlink on the pty; ``gyro_use``: the stream has gx,gy,gz (ascii columns or gyro frames), [gyro] use."""
    path = work / f"serial_{tag}.toml"
    rrd = (work / f"serial_{tag}.rrd").as_posix()
    columns = ("t_us,x,y,z" + (",gx,gy,gz" if gyro_use is not None else "")) if case.fmt == "ascii" else ""
    path.write_text(
        '[sensor]\ndriver = "serial"\n'
        f'[sensor.serial]\nport = "{port_path}"\nformat = "{case.fmt}"\nrate_hz = {case.rate_hz!r}\n'
        f'columns = "{columns}"\nscale = {1.0 / COUNTS_PER_G!r}\n'
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        f'[mavlink]\nconnect = "udpout:127.0.0.1:{udp_port}"\n'
        f'[rerun]\nsink = "{"file" if rerun else "off"}"\npath = "{rrd}"\n' + _gyro_toml(gyro_use) + extra_toml,
        encoding="utf-8",
    )
    return path


@dataclass
class _Running:
    """A measured child process, streaming MAVLink to its own local reader."""

    name: str
    proc: subprocess.Popen
    received: list[int]  # MAVLink bytes received so far
    cmd: list[str]
    check: bool  # a non-zero exit is an error


def _serial_started(
    closing: contextlib.ExitStack,
    work: Path,
    tag: str,
    estimator: str,
    case: SerialStreamCase,
    measured_s: float,
    gyro_use: str | None = None,
    extra_toml: str = "",
) -> contextlib.AbstractContextManager[_Running]:
    """``estimator`` on a pty that a feed process of its own writes (both ended by ``closing``), to be started.

    ``gyro_use`` (tiltlink only): the feed sends the gyro too, and tiltlink's [gyro] use is this;
    ``extra_toml``: more of tiltlink's config.
    """
    master, slave = os.openpty()
    closing.callback(os.close, master)
    closing.callback(os.close, slave)
    tty.setraw(slave)
    port_path = os.ttyname(slave)
    feed_cmd = [sys.executable, "-m", "tiltlink.bench.pty_feed", "--fd", str(master), "--rate-hz", str(case.rate_hz)]
    run_s = measured_s + 60.0  # ended by SIGTERM once measured; start-up may take a while on a loaded machine
    feed_cmd += ["--format", case.fmt, "--seconds", str(run_s + 5.0), "--burst-ms", str(BURST_MS)]
    feed_cmd += ["--gyro"] if gyro_use is not None else []
    # cwd: `python -m` looks in the working folder first, and a checkout there (the repository's root,
    # where a user runs the bench) would shadow the installed package, which alone has tiltlink.drivers
    feed = subprocess.Popen(feed_cmd, pass_fds=(master,), stdout=subprocess.DEVNULL, cwd=work)
    closing.callback(_kill, feed)
    if estimator != SCRIPT:

        def command(udp_port: int) -> list[str]:
            rerun = estimator == TILTLINK_RERUN
            config = _tiltlink_config(work, tag, case, rerun, port_path, udp_port, gyro_use, extra_toml)
            return [_tiltlink_exe(), "run", "--config", str(config), "--duration", str(run_s)]

        return _started(command, estimator, cwd=work)

    def script(udp_port: int) -> list[str]:
        cmd = [sys.executable, "-m", "tiltlink.bench.paced_script", "--port", port_path, "--format", case.fmt]
        cmd += ["--rate-hz", str(case.rate_hz), "--connect", f"udpout:127.0.0.1:{udp_port}"]
        return cmd + ["--seconds", str(run_s)]

    return _started(script, estimator, check=False, cwd=work)


def _tiltlink_exe() -> str:
    return str(Path(sys.executable).with_name("tiltlink"))


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def _started(
    command: Callable[[int], list[str]], name: str, check: bool = True, cwd: Path | None = None
) -> Iterator[_Running]:
    """Runs ``command(udp_port)`` with MAVLink to a local reader (killed on leaving, if still running).

    ``check``: a non-zero exit is an error; ``cwd``: the child's working folder."""
    with udp_reader() as (udp_port, received):
        cmd = command(udp_port)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=cwd)
        try:
            yield _Running(name, proc, received, cmd, check)
        finally:
            _kill(proc)


def _measure_together(runs: list[_Running], seconds: float, warmup_s: float) -> list[tuple[float, int]]:
    """Each run's CPU % of one core over the same ``seconds``, once ATTITUDE flows from all and ``warmup_s``
    more have passed, and the MAVLink bytes each sent meanwhile; then SIGTERM to all."""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and any(r.received[0] < _STREAMING_BYTES and r.proc.poll() is None for r in runs):
        time.sleep(0.05)  # start-up (imports, the rate probe) is not what is measured
    for r in runs:
        if r.received[0] < _STREAMING_BYTES:
            if r.proc.poll() is not None:
                tail = r.proc.communicate()[1].decode(errors="replace")[-500:]
                raise RuntimeError(f"{r.name} exited with {r.proc.returncode} before ATTITUDE flowed: {tail}")
            raise RuntimeError(f"{r.name}: no ATTITUDE within 60 s ({r.received[0]} bytes): {' '.join(r.cmd)}")
    time.sleep(warmup_s)
    first = [(process_cpu_s(r.proc.pid), r.received[0]) for r in runs]
    wall0 = time.monotonic()
    time.sleep(seconds)
    last = [(process_cpu_s(r.proc.pid), r.received[0]) for r in runs]
    wall = time.monotonic() - wall0
    for r in runs:
        r.proc.send_signal(signal.SIGTERM)
    for r in runs:
        _, stderr = r.proc.communicate(timeout=30)
        if r.check and r.proc.returncode != 0:
            raise RuntimeError(f"{r.name} exited with {r.proc.returncode}: {stderr.decode(errors='replace')[-500:]}")
    return [(100.0 * (c1 - c0) / wall, s1 - s0) for (c0, s0), (c1, s1) in zip(first, last, strict=True)]


def _side_by_side(
    names: tuple[str, ...],
    start: Callable[[contextlib.ExitStack, str, str], contextlib.AbstractContextManager[_Running]],
    seconds: float,
    warmup_s: float,
    rounds: int,
) -> tuple[dict[str, list[float]], dict[str, int]]:
    """``rounds`` rounds; in each, ``start(closing, name, tag)`` for every name at once (``tag``: unique to the
    name and round), measured over one window. Name -> CPU % in each round, and MAVLink bytes in the last window."""
    per: dict[str, list[float]] = {name: [] for name in names}
    sent: dict[str, int] = {}
    for n in range(rounds):
        with contextlib.ExitStack() as closing:
            runs = [closing.enter_context(start(closing, name, f"{i}_{n}")) for i, name in enumerate(names)]
            measured = _measure_together(runs, seconds, warmup_s)
        for name, (pct, window_bytes) in zip(names, measured, strict=True):
            per[name].append(pct)
            sent[name] = window_bytes
    return per, sent


def measure_serial_stream(
    case: SerialStreamCase, work: Path, *, seconds: float = 15.0, warmup_s: float = 4.0, rounds: int = 7
) -> SerialStreamCost:
    """tiltlink (Rerun off and on) and the paced script, ``rounds`` times: in each round the three at once, each
    on a stream of its own, measured over the same window (the machine's load lands on all alike)."""
    work.mkdir(parents=True, exist_ok=True)
    prefix = f"{case.fmt}_{int(case.rate_hz)}"

    def start(closing: contextlib.ExitStack, estimator: str, tag: str) -> contextlib.AbstractContextManager[_Running]:
        return _serial_started(closing, work, f"{prefix}_{tag}", estimator, case, warmup_s + seconds)

    per, sent = _side_by_side(ESTIMATORS, start, seconds, warmup_s, rounds)
    return SerialStreamCost(case, per, sent)


# ----------------------------------------------------------------------------- the fused path's cost

ACCEL_ONLY, GYRO_IGNORED, FUSED = "accel-only", 'gyro sent, use = "off"', "fused"
ACCEL_ONLY_RERUN, FUSED_RERUN = "accel-only + Rerun", "fused + Rerun"
FUSED_VARIANTS = (ACCEL_ONLY, GYRO_IGNORED, FUSED, ACCEL_ONLY_RERUN, FUSED_RERUN)
_GYRO_USE = {ACCEL_ONLY: None, GYRO_IGNORED: "off", FUSED: "auto", ACCEL_ONLY_RERUN: None, FUSED_RERUN: "auto"}


@dataclass(frozen=True)
class FusedCase:
    """Where the samples come from: the serial bridge on a pty ("ascii" | "binary") or the sim ("sim")."""

    source: str
    rate_hz: float


@dataclass
class FusedCost(_PairedRounds):
    case: FusedCase
    cpu_pct_rounds: dict[str, list[float]]  # variant -> % of one core in each round
    attitude_bytes: dict[str, int]  # variant -> MAVLink bytes received over the last round's measured window

    def _baseline(self, name: str) -> str:
        return ACCEL_ONLY_RERUN if name == FUSED_RERUN else ACCEL_ONLY

    def ratio_rounds(self, name: str = FUSED) -> list[float]:
        """``name``'s CPU over accel-only's with the same Rerun setting, in each round (paired)."""
        return super().ratio_rounds(name)

    def ratio(self, name: str = FUSED) -> float:
        """The median of ``ratio_rounds(name)`` (target for fused: <= 1.20)."""
        return super().ratio(name)


def _sim_config(work: Path, tag: str, rate_hz: float, rerun: bool, udp_port: int, gyro_use: str | None) -> Path:
    """tiltlink on the sim at rate_hz (its other defaults; no external acceleration and the motion gate off, so
    that every variant sends every tick), with its gyro when ``gyro_use`` is not None."""
    path = work / f"sim_{tag}.toml"
    rrd = (work / f"sim_{tag}.rrd").as_posix()
    path.write_text(
        f"[sensor.sim]\nrate_hz = {rate_hz!r}\next_accel = false\ngyro = {'false' if gyro_use is None else 'true'}\n"
        f'[mavlink]\nconnect = "udpout:127.0.0.1:{udp_port}"\n'
        f'[rerun]\nsink = "{"file" if rerun else "off"}"\npath = "{rrd}"\n' + SAME_OUTPUT_TOML + _gyro_toml(gyro_use),
        encoding="utf-8",
    )
    return path


def _fused_started(
    closing: contextlib.ExitStack, work: Path, tag: str, variant: str, case: FusedCase, measured_s: float
) -> contextlib.AbstractContextManager[_Running]:
    rerun = variant in (ACCEL_ONLY_RERUN, FUSED_RERUN)
    gyro_use = _GYRO_USE[variant]
    if case.source != "sim":
        estimator = TILTLINK_RERUN if rerun else TILTLINK
        serial = SerialStreamCase(case.source, case.rate_hz)
        return _serial_started(closing, work, tag, estimator, serial, measured_s, gyro_use, SAME_OUTPUT_TOML)
    run_s = measured_s + 60.0

    def command(udp_port: int) -> list[str]:
        config = _sim_config(work, tag, case.rate_hz, rerun, udp_port, gyro_use)
        return [_tiltlink_exe(), "run", "--config", str(config), "--duration", str(run_s)]

    return _started(command, f"tiltlink ({variant}, sim)")


def measure_fused_stream(
    case: FusedCase,
    work: Path,
    *,
    seconds: float = 20.0,
    warmup_s: float = 4.0,
    rounds: int = 5,
    variants: tuple[str, ...] = FUSED_VARIANTS,
) -> FusedCost:
    """tiltlink accel-only, with the gyro sent but not used, and fused, ``rounds`` times: in each round every
    variant at once, each on a stream of its own, measured over the same window (the machine's load lands on
    all alike). ACCEL_ONLY and FUSED must be among ``variants``, and ACCEL_ONLY_RERUN with FUSED_RERUN (each
    is paired with the other)."""
    unknown = [v for v in variants if v not in FUSED_VARIANTS]
    unpaired = (FUSED_RERUN in variants) != (ACCEL_ONLY_RERUN in variants)
    if unknown or unpaired or ACCEL_ONLY not in variants or FUSED not in variants:
        raise ValueError(
            f"fused stream variants {variants!r}: each one of {FUSED_VARIANTS!r}, with accel-only and fused "
            "(and the Rerun-on pair both or neither)"
        )
    work.mkdir(parents=True, exist_ok=True)
    prefix = f"fused_{case.source}_{int(case.rate_hz)}"

    def start(closing: contextlib.ExitStack, variant: str, tag: str) -> contextlib.AbstractContextManager[_Running]:
        return _fused_started(closing, work, f"{prefix}_{tag}", variant, case, warmup_s + seconds)

    per, sent = _side_by_side(variants, start, seconds, warmup_s, rounds)
    return FusedCost(case, per, sent)


__all__ = [
    "ACCEL_ONLY",
    "ACCEL_ONLY_RERUN",
    "ESTIMATORS",
    "FUSED",
    "FUSED_RERUN",
    "FUSED_VARIANTS",
    "GYRO_IGNORED",
    "SCRIPT",
    "TILTLINK",
    "TILTLINK_RERUN",
    "FusedCase",
    "FusedCost",
    "SerialStreamCase",
    "SerialStreamCost",
    "measure_fused_stream",
    "measure_serial_stream",
]
