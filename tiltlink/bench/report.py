"""`tiltlink bench`: runs every part, checks the targets, writes report.md and its plots."""

from __future__ import annotations

import dataclasses
import io
import os
import platform
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from tiltlink.bench.cost import (
    ReplayCost,
    StageCost,
    StreamCost,
    Throughput,
    default_loop,
    measure_configuration_throughput,
    measure_replay,
    measure_stages,
    measure_stream,
    measure_throughput,
)
from tiltlink.bench.filter_table import ATTENUATION_AT_HZ, FILTER_ORDERS, LAG_AT_DEG_S, FilterRow, filter_table
from tiltlink.bench.scenarios import (
    ADAPTIVE,
    BASELINE_GATE,
    CONFIGURATIONS,
    ESTIMATORS,
    FALSE_ACCEPT_DEG,
    FIXED,
    VIBRATION_HIGHPASS_HZ,
    Plan,
    ScenarioResult,
    run_scenario,
    scenarios,
)
from tiltlink.bench.serial_stream import (
    ACCEL_ONLY,
    ACCEL_ONLY_RERUN,
    FUSED,
    FUSED_RERUN,
    FUSED_SETTLE_S,
    FUSED_VARIANTS,
    SCRIPT,
    TILTLINK,
    TILTLINK_RERUN,
    FusedCase,
    FusedCost,
    SerialStreamCase,
    SerialStreamCost,
    measure_fused_stream,
    measure_serial_stream,
)
from tiltlink.config import Config, FilterSettings

# ----------------------------------------------------------------------------- report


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
    say(_md_accuracy(accuracy, notes) + _md_configurations(accuracy, config_throughput))

    with frozen_heap():  # the accuracy runs' objects out of the collector's way while timing
        throughput = measure_throughput(plan)
    say(_md_throughput(throughput))

    with tempfile.TemporaryDirectory(prefix="tiltlink-bench-") as tmp:
        work = Path(tmp)
        replay = measure_replay(plan, work)
        say(_md_replay(replay))
        streams = []
        for rate in plan.stream_rates_hz:
            for rerun in (True, False):
                streams.append(measure_stream(plan, work, rate, rerun))
        for rate, block_s, aligned in plan.stream_block_variants:
            streams.append(measure_stream(plan, work, rate, True, block_s, aligned))
        stages = [measure_stages(rate) for rate in plan.stream_rates_hz]
        say(_md_streams(streams, plan) + _md_stages(stages))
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
        say(_md_serial(serial, plan))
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
        say(_md_fused(fused, plan))

    filters = {fs: filter_table(fs) for fs in (400.0, 1000.0)}
    say(_md_filters(filters))

    report = BenchReport(plan, machine_line(), accuracy, notes, throughput, replay, streams, stages, filters, [])
    report.config_throughput = config_throughput
    report.serial = serial
    report.fused = fused
    report.targets = _targets(report)
    say(_md_targets(report.targets))
    report.elapsed_s = time.perf_counter() - started
    _plots(report, out)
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
        a, b = s.ratio(TILTLINK), s.ratio(TILTLINK_RERUN)
        out.append((f"{where}: CPU ≤ 1.0 × the paced script, Rerun off", f"{a:.2f} ×", a <= 1.0))
        out.append((f"{where}: CPU ≤ 1.5 × the paced script, Rerun on", f"{b:.2f} ×", b <= 1.5))
    for f in r.fused:
        where = f"{_fused_source(f.case)} {f.case.rate_hz:g} Hz"
        ratio = f.ratio(FUSED)
        measured = f"{ratio:.2f} × (rounds {_spread(f.ratio_rounds(FUSED))})"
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


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _f(x: float, digits: int = 2) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.{digits}f}"


def _md_accuracy(results: list[ScenarioResult], notes: list[str]) -> str:
    rows = []
    for res in results:
        for name in ESTIMATORS:
            s = res.scored[name]
            rows.append(
                [
                    res.scenario.key,
                    name,
                    _f(s.rms_deg),
                    _f(s.p95_deg),
                    _f(s.availability_pct, 1),
                    _f(s.false_accept_pct, 1),
                ]
            )
    text = "## Accuracy\n\n"
    text += _table(["scenario", "estimator", "RMS °", "p95 °", "available %", "false accepts %"], rows)
    text += "\n" + "\n".join(f"* `{r.scenario.key}`: {r.scenario.title}; {r.ticks} scored ticks" for r in results)
    text += "\n" + "".join(f"* {n}\n" for n in notes)
    return text + "\n"


def overall(results: list[ScenarioResult]) -> dict[str, tuple[float, float]]:
    """Per configuration: geometric mean and worst of its RMS over the fixed 5 Hz filter's, over all scenarios."""
    out = {}
    for name in CONFIGURATIONS:
        ratios = [
            r.configs[name].scored.rms_deg / r.configs[FIXED].scored.rms_deg
            for r in results
            if r.configs and np.isfinite(r.configs[name].scored.rms_deg) and r.configs[FIXED].scored.rms_deg > 0
        ]
        out[name] = (float(np.exp(np.mean(np.log(ratios)))), float(max(ratios))) if ratios else (np.nan, np.nan)
    return out


# A configuration for the defaults keeps at least this share of the fixed filter's throughput: the
# tracked filter's per-analysis Python costs ~5x, lag compensation's per-tick work a few %, and a
# loaded machine moves single figures by 20 % or more, so the line sits between the two.
CHEAP_RATIO = 0.5


def best_configuration(results: list[ScenarioResult], throughput: dict[str, float] | None = None) -> str:
    """The lowest geometric-mean RMS ratio over all scenarios, among the configurations that keep the
    pipeline's throughput (>= CHEAP_RATIO of the fixed filter's in the same run, when measured)."""
    scores = overall(results)
    names = [
        k for k in scores if throughput is None or throughput.get(k, 0.0) >= CHEAP_RATIO * throughput.get(FIXED, 0.0)
    ]
    return min(names or list(scores), key=lambda k: scores[k][0] if np.isfinite(scores[k][0]) else np.inf)


def best_accuracy(results: list[ScenarioResult]) -> str:
    """The lowest geometric-mean RMS ratio whatever it costs."""
    return best_configuration(results, None)


def default_configuration() -> str | None:
    """The name of the configuration the [filter] defaults are, if any."""
    defaults = dataclasses.asdict(FilterSettings())
    for name, overrides in CONFIGURATIONS.items():
        if all(defaults[k] == v for k, v in overrides.items()):
            return name
    return None


def _md_configurations(results: list[ScenarioResult], throughput: dict[str, float] | None = None) -> str:
    if not any(r.configs for r in results):
        return ""
    text = (
        "### Filter configurations (issue 8)\n\n"
        "The pipeline with each `[filter]` configuration on the same samples as above. Lag: mean error along "
        "the direction of motion while turning (behind: positive). Delay: the filter chain's group delay at DC "
        f"(median over the run). Attenuation: vibration above {VIBRATION_HIGHPASS_HZ:g} Hz before over after "
        "the filter (its delay-vs-attenuation point in that scenario). Cutoff: the low-pass cutoff (median).\n\n"
    )
    rows = []
    for res in results:
        for name, c in res.configs.items():
            sc = c.scored
            rows.append(
                [
                    res.scenario.key,
                    name,
                    _f(sc.rms_deg),
                    _f(sc.p95_deg),
                    _f(sc.availability_pct, 1),
                    _f(sc.false_accept_pct, 1),
                    _f(c.lag_deg, 3),
                    _f(c.delay_ms, 1),
                    _f(c.attenuation_db, 1),
                    _f(c.cutoff_hz, 1),
                ]
            )
    header = ["scenario", "configuration", "RMS °", "p95 °", "available %", "false accepts %", "lag °"]
    text += _table(header + ["delay ms", "attenuation dB", "cutoff Hz"], rows)
    scores = overall(results)
    text += (
        "\nOverall: RMS over the fixed 5 Hz filter's, geometric mean and worst over all scenarios (lower is "
        "better); pipeline throughput on the default sim's samples (blocks of 16384, median of 3 interleaved "
        "runs) and its ratio to the fixed filter's in the same run:\n\n"
    )
    rows = []
    for name, (g, w) in scores.items():
        rate = throughput.get(name, float("nan")) if throughput else float("nan")
        fixed = throughput.get(FIXED, float("nan")) if throughput else float("nan")
        default = "yes" if name == default_configuration() else ""
        rows.append([name, _f(g, 3), _f(w, 3), _f(rate / 1e6), _f(rate / fixed), default])
    text += _table(["configuration", "RMS ratio, geometric mean", "worst", "M samples/s", "× fixed", "defaults"], rows)
    best = best_configuration(results, throughput)
    text += (
        f"\nBest overall (the lowest geometric mean among configurations keeping ≥ {CHEAP_RATIO:.0%} of the fixed "
        f"filter's throughput): **{best}**; most accurate whatever the cost: **{best_accuracy(results)}**.\n\n"
    )
    return text


def _md_throughput(t: Throughput) -> str:
    rows = [[f"tiltlink Pipeline, blocks of {b}", f"{v / 1e6:.2f}"] for b, v in t.block_samples.items()]
    rows.append(["ahrs.filters.Tilt, quaternion (default)", f"{t.ahrs_quaternion / 1e6:.2f}"])
    rows.append(['ahrs.filters.Tilt, representation="angles"', f"{t.ahrs_angles / 1e6:.2f}"])
    rows.append(["the numpy script: eq. 8, sosfilt, atan2, ±5 % gate, one call", f"{t.numpy_script / 1e6:.2f}"])
    text = (
        f"## Throughput\n\n{t.samples:,} samples in memory, one core; medians of {len(t.runs['ahrs angles'])} runs.\n\n"
    )
    text += _table(["what", "M samples/s"], rows) + "\n"
    if t.by_rate:
        text += (
            "The same default settings at other sensor rates (blocks of 16384; ahrs on the same samples). The "
            "output rate stays the same, so a faster sensor has more samples per tick and less tick work per sample; "
            "the targets are judged at the default sim's rate, the first row.\n\n"
        )
        tick_hz = Config().output.rate_hz
        rate_rows = [
            [
                f"{rate:g}",
                f"{rate / tick_hz:g}",
                f"{tl / 1e6:.2f}",
                f"{q / 1e6:.2f}",
                f"{tl / q:.2f}",
                f"{a / 1e6:.2f}",
                f"{tl / a:.2f}",
            ]
            for rate, (tl, q, a) in t.by_rate.items()
        ]
        header = ["sensor Hz", "samples per tick", "tiltlink M/s", "ahrs quaternion M/s", "×", "ahrs angles M/s", "×"]
        text += _table(header, rate_rows) + "\n"
    return text


def _md_replay(r: ReplayCost) -> str:
    text = "## Replay\n\n"
    text += (
        "`tiltlink replay` as a child process, start-up included (start-up alone: the same command on 2 samples).\n\n"
    )
    rows = [
        [
            f"{r.samples:,}",
            f"{r.ticks:,}",
            f"{r.median_s:.2f}",
            ", ".join(f"{w:.2f}" for w in r.wall_s),
            f"{r.startup_s:.2f}",
        ]
    ]
    return text + _table(["samples", "ticks", "median wall s", "runs s", "start-up s"], rows) + "\n"


def _md_streams(streams: list[StreamCost], plan: Plan) -> str:
    rows = []
    for s in streams:
        rows.append(
            [
                f"{s.rate_hz:g}",
                "on" if s.rerun else "off",
                f"{s.block_s:g}",
                "yes" if s.aligned else "no",
                f"{s.cpu_pct:.2f}",
                f"{s.cpu_pct_lifetime:.2f}",
                f"{s.peak_rss_mb:.0f}",
                f"{s.latency_ms['p50']:.3f}",
                f"{s.latency_ms['p99']:.3f}",
                f"{s.latency_ms['max']:.2f}",
                f"{s.age_ms['p50']:.1f}",
                f"{s.age_ms['p99']:.1f}",
            ]
        )
    text = (
        "## Streaming\n\n`tiltlink run`, sim sensor, MAVLink 50 Hz to a local UDP reader, "
        f"{plan.stream_s:g} s per run; "
        f"CPU % of one core over the run after a {plan.stream_warmup_s:g} s warm-up (and over the whole process, "
        "start-up included); latency from reading a block to its MAVLink messages being sent (processing only; "
        "the filter's group delay is in the filter table); tick age runs from the newest tick's sample time to "
        "the send, so it adds the wait for the rest of its block. block s is `[sensor] block_s` (the longest "
        "read); aligned is `[sensor] align_reads` (each read ends on the sample of the next 50 Hz tick: one "
        "wake-up per tick and no wait after the tick's sample). The rows with block 0.01 s, not aligned, are "
        "the loop as it was before aligned reads (100 wake-ups/s), for comparison in the same run.\n\n"
    )
    header = ["rate Hz", "Rerun", "block s", "aligned", "CPU %", "CPU % incl. start", "peak RSS MB"]
    header += ["latency p50 ms", "latency p99 ms", "latency max ms", "tick age p50 ms", "tick age p99 ms"]
    return text + _table(header, rows) + "\n"


def _md_serial(serial: list[SerialStreamCost], plan: Plan) -> str:
    text = (
        "## Streaming on the serial path\n\n`tiltlink run` on a serial bridge, against the paced script a user "
        "would write instead (`tiltlink.bench.paced_script`: sleep to each 50 Hz tick, read what is waiting, "
        "parse, sosfilt with state, atan2, ±3 % gate, pymavlink ATTITUDE). Each reads a pseudo-terminal that a "
        "feed process of its own writes in 2 ms bursts, as USB CDC delivers a bridge's data; MAVLink goes to a "
        f"local UDP reader. CPU % of one core over {plan.serial_s:g} s after start-up and a warm-up; medians of "
        f"{plan.serial_rounds} rounds, the three run in turn in each round.\n\n"
    )
    header = ["format", "rate Hz", f"{TILTLINK} %", f"{TILTLINK_RERUN} %", f"{SCRIPT} %", "ratio", "ratio, Rerun on"]
    rows = [
        [
            s.case.fmt,
            f"{s.case.rate_hz:g}",
            f"{s.cpu_pct[TILTLINK]:.2f}",
            f"{s.cpu_pct[TILTLINK_RERUN]:.2f}",
            f"{s.cpu_pct[SCRIPT]:.2f}",
            f"{s.ratio(TILTLINK):.2f}",
            f"{s.ratio(TILTLINK_RERUN):.2f}",
        ]
        for s in serial
    ]
    return text + _table(header, rows) + "\n"


def _fused_source(case: FusedCase) -> str:
    return "sim" if case.source == "sim" else f"serial {case.source}"


def _spread(ratios: list[float]) -> str:
    """The range of per-round ratios, as min – max."""
    return f"{min(ratios):.2f} – {max(ratios):.2f}"


def _md_fused(fused: list[FusedCost], plan: Plan) -> str:
    text = (
        "## Streaming with a gyro (the fused path)\n\n`tiltlink run` Rerun off (and on, where shown) on the same "
        "stream, in turn: without a gyro (accel-only); with the gyro sent (ascii `t_us,x,y,z,gx,gy,gz`, binary "
        'gyro frames, the sim\'s gyro) but `[gyro] use = "off"`, which is what reading and carrying it costs; and '
        f"fused. The serial runs read the rocking pty stream of the section above, with `[validity] motion_gate "
        f"= false` in every variant (it rejects most of the rocking, so accel-only would send almost nothing) and "
        f"`[gyro] settle_s = {FUSED_SETTLE_S:g}` (the stream is never at rest): every variant sends every tick. "
        f"The sim runs are its defaults at the rate shown. CPU % of one core (the process's CPU-time clock, ns) "
        f"over {plan.fused_s:g} s after start-up and a warm-up, medians of {plan.fused_rounds} rounds, the variants "
        "in turn in each round (the order reversed every other round). Ratio: fused over accel-only with the same "
        "Rerun setting measured in the same round, the median over the rounds, so that the machine's load drift "
        "between rounds cancels; its spread is the range of the per-round ratios.\n\n"
    )
    shown = [v for v in FUSED_VARIANTS if any(v in f.cpu_pct for f in fused)]
    header = ["source", "rate Hz", *(f"{v} %" for v in shown), "fused / accel-only", "per-round min – max"]
    rerun = FUSED_RERUN in shown and ACCEL_ONLY_RERUN in shown
    header += ["fused / accel-only, Rerun on"] if rerun else []
    header += ["MAVLink kB in the window, accel-only / fused"]
    rows = []
    for f in fused:
        cpu = f.cpu_pct
        row = [_fused_source(f.case), f"{f.case.rate_hz:g}", *(f"{cpu[v]:.2f}" for v in shown)]
        row += [f"{f.ratio(FUSED):.2f}", _spread(f.ratio_rounds(FUSED))]
        row += [f"{f.ratio(FUSED_RERUN):.2f}"] if rerun else []
        row.append(f"{f.attitude_bytes[ACCEL_ONLY] / 1e3:.1f} / {f.attitude_bytes[FUSED] / 1e3:.1f}")
        rows.append(row)
    return text + _table(header, rows) + "\n"


def _md_stages(stages: list[StageCost]) -> str:
    text = (
        "Where the streaming CPU goes, measured in-process at the same block size (mean per block × blocks/s; "
        "the rest is the loop, health, the Rerun thread, sleeping and waking):\n\n"
    )
    rows = [
        [f"{s.rate_hz:g}", f"{s.block_s:g}", f"{s.sim_pct:.2f}", f"{s.pipeline_pct:.2f}", f"{s.mavlink_pct:.2f}"]
        for s in stages
    ]
    return text + _table(["rate Hz", "block s", "sim driver %", "pipeline %", "MAVLink send %"], rows) + "\n"


def _md_filters(filters: dict[float, list[FilterRow]]) -> str:
    text = "## Filter design\n\n"
    for fs, rows in filters.items():
        header = ["order", "cutoff Hz", "delay ms"] + [f"att. {f:g} Hz dB" for f in ATTENUATION_AT_HZ]
        header += [f"lag at {r:g} °/s °" for r in LAG_AT_DEG_S]
        body = []
        for row in rows:
            att = []
            for f in ATTENUATION_AT_HZ:
                if f > fs / 2:
                    att.append("above Nyquist")
                elif f == fs / 2 or row.attenuation_db[f] > 300:
                    att.append("∞ (Nyquist zero)")
                else:
                    att.append(f"{row.attenuation_db[f]:.1f}")
            body.append(
                [str(row.order), f"{row.cutoff_hz:g}", f"{row.delay_ms:.1f}", *att]
                + [f"{row.lag_deg[r]:.2f}" for r in LAG_AT_DEG_S]
            )
        text += f"Sensor at {fs:g} Hz:\n\n" + _table(header, body) + "\n"
    return text


def _md_targets(targets: list[tuple[str, str, bool]]) -> str:
    rows = [[t, m, "met" if ok else "**not met**"] for t, m, ok in targets]
    return "## Targets\n\n" + _table(["target", "measured", "result"], rows) + "\n"


PLOTS = ("accuracy_{key}.png", "filter_delay_attenuation.png", "cpu_vs_rate.png")


def _plots(r: BenchReport, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    colours = {"tiltlink": "tab:blue", "ahrs Tilt (a)": "tab:red", "script (b)": "tab:green"}
    for res in r.accuracy:
        fig, ax = plt.subplots(figsize=(9, 3.6))
        for name in ("ahrs Tilt (a)", "script (b)", "tiltlink"):  # tiltlink drawn last, on top
            s = res.scored[name]
            ax.plot(s.t_s, s.error_deg, ".", ms=1.5, color=colours[name], label=f"{name}: RMS {_f(s.rms_deg)}°")
        ax.set_yscale("log")
        ax.set_ylim(1e-3, 180)
        ax.axhline(FALSE_ACCEPT_DEG, color="k", lw=0.6, ls="--")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("tilt error of published ticks (°)")
        ax.set_title(res.scenario.title, fontsize=9)
        ax.legend(fontsize=7, markerscale=6, loc="upper right")
        fig.tight_layout()
        fig.savefig(out / f"accuracy_{res.scenario.key}.png", dpi=90)
        plt.close(fig)

    fig, (ax, ax_cfg) = plt.subplots(1, 2, figsize=(12, 4.2))
    _plot_configuration_points(ax_cfg, r.accuracy)
    rows = r.filters[400.0]
    for order in FILTER_ORDERS:
        sel = [row for row in rows if row.order == order]
        ax.plot([row.delay_ms for row in sel], [row.attenuation_db[100.0] for row in sel], "o-", label=f"order {order}")
        for row in sel:
            ax.annotate(f"{row.cutoff_hz:g}", (row.delay_ms, row.attenuation_db[100.0]), fontsize=6)
    ax.set_xscale("log")
    ax.set_xlabel("group delay at DC (ms)")
    ax.set_ylabel("attenuation at 100 Hz (dB)")
    ax.set_title("Butterworth low-pass at 400 Hz (labels: cutoff Hz)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "filter_delay_attenuation.png", dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for rerun in (True, False):
        sel = sorted((s for s in r.streams if s.rerun == rerun and default_loop(s)), key=lambda s: s.rate_hz)
        ax.plot([s.rate_hz for s in sel], [s.cpu_pct for s in sel], "o-", label=f"Rerun {'on' if rerun else 'off'}")
    ax.set_xlabel("sensor rate (Hz)")
    ax.set_ylabel("CPU (% of one core)")
    ax.set_title("tiltlink run: CPU vs sample rate", fontsize=9)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "cpu_vs_rate.png", dpi=90)
    plt.close(fig)


def _plot_configuration_points(ax: Any, results: list[ScenarioResult]) -> None:
    """Each configuration's delay-vs-attenuation point in each vibration scenario (issue 8)."""
    markers = "osD^v<>"
    shaken = [r for r in results if r.configs and all(np.isfinite(c.attenuation_db) for c in r.configs.values())]
    for j, res in enumerate(shaken):
        for i, c in enumerate(res.configs.values()):
            ax.plot(c.delay_ms, c.attenuation_db, markers[j % len(markers)], color=f"C{i}", ms=5, alpha=0.8)
    colours = [ax.plot([], [], "s", color=f"C{i}", label=name)[0] for i, name in enumerate(CONFIGURATIONS)]
    shapes = [
        ax.plot([], [], markers[j % len(markers)], color="0.4", label=res.scenario.key)[0]
        for j, res in enumerate(shaken)
    ]
    first = ax.legend(handles=colours, fontsize=6, loc="lower right", title="configuration", title_fontsize=6)
    ax.add_artist(first)
    ax.legend(handles=shapes, fontsize=6, loc="upper left", title="scenario", title_fontsize=6)
    ax.set_xlabel("group delay at DC (ms), median over the run")
    ax.set_ylabel(f"vibration above {VIBRATION_HIGHPASS_HZ:g} Hz removed (dB)")
    ax.set_title("[filter] configurations in the vibration scenarios", fontsize=9)


def render(r: BenchReport) -> str:
    """report.md."""
    buf = io.StringIO()
    w: Callable[[str], int] = buf.write
    w("# tiltlink bench\n\n")
    w(f"* command: `tiltlink bench{' --quick' if r.plan.quick else ''}`\n")
    w(f"* machine: {r.machine}\n")
    w(f"* wall time: {r.elapsed_s:.0f} s\n")
    if r.plan.quick:
        w("* **--quick**: short scenarios and runs, for a structure check; do not quote these figures\n")
    w(
        "* CPU, latency and throughput are medians on a machine other programs may be using; "
        "ratios are taken in the same run\n\n"
    )
    w(_md_targets(r.targets))
    w(_md_accuracy(r.accuracy, r.notes))
    w(
        f"Error: angle between estimated and true gravity direction. Published: tiltlink's valid ticks; "
        f"baseline (a) publishes every tick; baseline (b) when |a| is within ±{BASELINE_GATE:.0%} of 1 g. "
        f"False accept: a published tick more than {FALSE_ACCEPT_DEG:g}° off. Ticks in the first second "
        "(and in static poses, the first second after a jump) are not scored.\n\n"
    )
    for res in r.accuracy:
        w(f"![{res.scenario.key}](accuracy_{res.scenario.key}.png)\n\n")
    w(_md_configurations(r.accuracy, r.config_throughput))
    w(_md_throughput(r.throughput))
    w(_md_replay(r.replay))
    w(_md_streams(r.streams, r.plan))
    w(_md_stages(r.stages))
    w(_md_serial(r.serial, r.plan))
    w(_md_fused(r.fused, r.plan))
    w("![CPU vs sample rate](cpu_vs_rate.png)\n\n")
    w(_md_filters(r.filters))
    w("![filter delay vs attenuation](filter_delay_attenuation.png)\n")
    return buf.getvalue()
