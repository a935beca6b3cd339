"""`tiltlink bench`: runs every part, checks the targets, writes report.md and its plots."""

from __future__ import annotations

import os
import platform
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from tiltlink.bench.cost import (
    ReplayCost,
    StageCost,
    StreamCost,
    default_loop,
    measure_replay,
    measure_stages,
    measure_stream,
)
from tiltlink.bench.filter_table import FilterRow, filter_table
from tiltlink.bench.markdown import (
    fused_source,
    md_accuracy,
    md_configurations,
    md_filters,
    md_fused,
    md_replay,
    md_serial,
    md_stages,
    md_streams,
    md_targets,
    md_throughput,
    render,
    spread,
)
from tiltlink.bench.plan import Plan
from tiltlink.bench.plots import plots
from tiltlink.bench.ranking import best_configuration, default_configuration
from tiltlink.bench.scenarios import ADAPTIVE, FIXED, ScenarioResult, run_scenario, scenarios
from tiltlink.bench.serial_stream import (
    FUSED,
    TILTLINK,
    TILTLINK_RERUN,
    FusedCase,
    FusedCost,
    SerialStreamCase,
    SerialStreamCost,
    measure_fused_stream,
    measure_serial_stream,
)
from tiltlink.bench.throughput import Throughput, measure_configuration_throughput, measure_throughput


@dataclass
class BenchReport:
    plan: Plan
    machine: str
    accuracy: list[ScenarioResult]
    notes: list[str]
    throughput: Throughput
    replay: ReplayCost
    streams: list[StreamCost]
    stages: list[StageCost]
    filters: dict[float, list[FilterRow]]
    targets: list[tuple[str, str, bool]]  # (target, measured, met)
    serial: list[SerialStreamCost] = field(default_factory=list)
    fused: list[FusedCost] = field(default_factory=list)  # the fused path's streaming cost beside accel-only
    elapsed_s: float = 0.0
    config_throughput: dict[str, float] = field(default_factory=dict)  # configuration -> samples/s


def missing_extra(names: tuple[str, ...] = ("ahrs", "matplotlib")) -> list[str]:
    """The packages of the ``bench`` extra (those named) that cannot be found (without importing them)."""
    import importlib.util

    missing = []
    for name in names:
        try:
            found = importlib.util.find_spec(name) is not None
        except ImportError:  # a finder that refuses it
            found = False
        if not found:
            missing.append(name)
    return missing


def machine_line() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:  # no /proc/cpuinfo: keep platform's name
        pass
    versions = f"Python {platform.python_version()}, numpy {np.__version__}"
    return f"{cpu}, {os.cpu_count()} CPUs, Linux {platform.release()}, {versions}"


def bench(out_dir: str | Path, *, quick: bool = False, stream: TextIO | None = None) -> BenchReport:
    """Runs everything, writes out_dir/report.md and its PNG plots, prints each section's table."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plan = Plan.make(quick)
    say = _Printer(stream)
    started = time.perf_counter()
    say(f"tiltlink bench{' --quick' if quick else ''}: {machine_line()}\n")

    from tiltlink.app.run import frozen_heap  # (pymavlink and rerun: only now, not for `import tiltlink.bench`)

    scenario_list, notes = scenarios(plan)
    accuracy = [run_scenario(s) for s in scenario_list]
    with frozen_heap():  # the accuracy runs' objects out of the collector's way while timing
        config_throughput = measure_configuration_throughput(plan)
    say(md_accuracy(accuracy, notes) + md_configurations(accuracy, config_throughput))

    with frozen_heap():  # the accuracy runs' objects out of the collector's way while timing
        throughput = measure_throughput(plan)
    say(md_throughput(throughput))

    with tempfile.TemporaryDirectory(prefix="tiltlink-bench-") as tmp:
        work = Path(tmp)
        replay = measure_replay(plan, work)
        say(md_replay(replay))
        streams = []
        for rate in plan.stream_rates_hz:
            for rerun in (True, False):
                streams.append(measure_stream(plan, work, rate, rerun))
        for rate, block_s, aligned in plan.stream_block_variants:
            streams.append(measure_stream(plan, work, rate, True, block_s, aligned))
        stages = [measure_stages(rate) for rate in plan.stream_rates_hz]
        say(md_streams(streams, plan) + md_stages(stages))
        serial = [
            measure_serial_stream(
                SerialStreamCase(fmt, rate),
                work / "serial",
                seconds=plan.serial_s,
                warmup_s=plan.serial_warmup_s,
                rounds=plan.serial_rounds,
            )
            for fmt, rate in plan.serial_cases
        ]
        say(md_serial(serial, plan))
        fused = [
            measure_fused_stream(
                FusedCase(source, rate),
                work / "fused",
                seconds=plan.fused_s,
                warmup_s=plan.serial_warmup_s,
                rounds=plan.fused_rounds,
                variants=plan.fused_variants,
            )
            for source, rate in plan.fused_cases
        ]
        say(md_fused(fused, plan))

    filters = {fs: filter_table(fs) for fs in (400.0, 1000.0)}
    say(md_filters(filters))

    report = BenchReport(plan, machine_line(), accuracy, notes, throughput, replay, streams, stages, filters, [])
    report.config_throughput = config_throughput
    report.serial = serial
    report.fused = fused
    report.targets = _targets(report)
    say(md_targets(report.targets))
    report.elapsed_s = time.perf_counter() - started
    plots(report, out)
    (out / "report.md").write_text(render(report), encoding="utf-8")
    from tiltlink.bench.crosscheck_report import bench_crosscheck  # (pyulog, h5py: the bench extra)

    bench_crosscheck(out, stream=stream)  # its section (the PX4 log against EKF2, BROAD) after the rest
    say(f"\nwrote {out / 'report.md'} ({report.elapsed_s:.0f} s)\n")
    return report


class _Printer:
    def __init__(self, stream: TextIO | None) -> None:
        self._stream = stream

    def __call__(self, text: str) -> None:
        if self._stream is not None:
            self._stream.write(text if text.endswith("\n") else text + "\n")
            self._stream.flush()


def _targets(r: BenchReport) -> list[tuple[str, str, bool]]:
    out = []
    best_block, best = max(r.throughput.block_samples.items(), key=lambda kv: kv[1])
    ratio_a = best / r.throughput.ahrs_angles
    ratio_s = best / r.throughput.numpy_script
    out.append(('pipeline ≥ 2.5 × ahrs Tilt (representation="angles")', f"{ratio_a:.2f} ×", ratio_a >= 2.5))
    out.append(("pipeline ≥ 2 × the numpy script (sosfilt, atan2, gate)", f"{ratio_s:.2f} ×", ratio_s >= 2.0))
    replay_target = 1.0 * r.replay.samples / 1_000_000
    out.append(
        (
            f"replay of {r.replay.samples:,} samples ≤ {replay_target:g} s, start-up included",
            f"{r.replay.median_s:.2f} s ({r.replay.startup_s:.2f} s of it process start-up)",
            r.replay.median_s <= replay_target,
        )
    )
    for s in r.serial:
        where = f"serial {s.case.fmt} {s.case.rate_hz:g} Hz"
        for estimator, limit, rerun in ((TILTLINK, 1.0, "off"), (TILTLINK_RERUN, 1.5, "on")):
            ratio = s.ratio(estimator)
            measured = f"{ratio:.2f} × (rounds {spread(s.ratio_rounds(estimator))})"
            out.append((f"{where}: CPU ≤ {limit:.1f} × the paced script, Rerun {rerun}", measured, ratio <= limit))
    for f in r.fused:
        where = f"{fused_source(f.case)} {f.case.rate_hz:g} Hz"
        ratio = f.ratio(FUSED)
        measured = f"{ratio:.2f} × (rounds {spread(f.ratio_rounds(FUSED))})"
        out.append((f"{where}: fused CPU ≤ 1.20 × accel-only, Rerun off", measured, ratio <= 1.20))
    defaults = [s for s in r.streams if default_loop(s)]
    off = [s for s in r.streams if not s.rerun] or r.streams
    rss = max(s.peak_rss_mb for s in off)
    out.append(("RSS ≤ 150 MB, Rerun off", f"{rss:.0f} MB (largest run)", rss <= 150))
    p99 = max(s.latency_ms["p99"] for s in defaults or r.streams)
    out.append(("p99 processing latency ≤ 1 ms", f"{p99:.2f} ms (worst run, default loop)", p99 <= 1.0))
    by_key = {a.scenario.key: a for a in r.accuracy}
    if "vibration_3g" in by_key:
        sc = by_key["vibration_3g"].scored
        t, a, b = sc["tiltlink"].rms_deg, sc["ahrs Tilt (a)"].rms_deg, sc["script (b)"].rms_deg
        out.append(("3 g vibration: RMS ≤ 1/10 of baseline (a)", f"{t:.2f}° vs {a:.2f}° ({a / t:.0f} ×)", t <= a / 10))
        # the same Butterworth as (b): equal within rounding counts as no worse
        out.append(("3 g vibration: RMS no worse than baseline (b)", f"{t:.3f}° vs {b:.3f}°", t <= b * (1 + 1e-3)))
    for key in ("sweep_1g_rotate_30", "sweep_3g_rotate_30"):
        if key in by_key and by_key[key].configs:
            res = by_key[key]
            a, f = res.configs[ADAPTIVE].scored.rms_deg, res.configs[FIXED].scored.rms_deg
            b = res.scored["script (b)"].rms_deg
            out.append(
                (
                    f"{key}: {ADAPTIVE} RMS < fixed 5 Hz and < baseline (b)",
                    f"{a:.3f}° vs {f:.3f}° and {b:.3f}°",
                    a < f and a < b,
                )
            )
    if "rotate_5_x" in by_key and by_key["rotate_5_x"].configs:
        c = by_key["rotate_5_x"].configs
        lag_a, lag_f = c[ADAPTIVE].lag_deg, c[FIXED].lag_deg
        out.append(
            (
                f"calm 5 °/s rotation: {ADAPTIVE} lag ≤ 1/2 of fixed 5 Hz",
                f"{lag_a:.3f}° vs {lag_f:.3f}°",
                abs(lag_a) <= 0.5 * abs(lag_f),
            )
        )
    if any(res.configs for res in r.accuracy):
        best, default = best_configuration(r.accuracy, r.config_throughput or None), default_configuration()
        out.append(("defaults = best configuration overall", f"best {best}; defaults {default}", best == default))
    for key in ("push_horizontal", "push_any"):
        if key in by_key:
            fa = by_key[key].scored["tiltlink"].false_accept_pct
            out.append((f"{key.replace('_', ' ')}: false accepts ≤ 5 %", f"{fa:.1f} %", fa <= 5.0))
    return out


__all__ = ["BenchReport", "bench", "machine_line", "missing_extra"]
