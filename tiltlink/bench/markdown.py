"""The bench's report.md: each section's markdown table and text, and the whole page, from the measurements."""

from __future__ import annotations

import io
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from tiltlink.bench.baselines import BASELINE_GATE
from tiltlink.bench.cost import ReplayCost, StageCost, StreamCost
from tiltlink.bench.filter_table import ATTENUATION_AT_HZ, LAG_AT_DEG_S, FilterRow
from tiltlink.bench.plan import Plan
from tiltlink.bench.ranking import CHEAP_RATIO, best_accuracy, best_configuration, default_configuration, overall
from tiltlink.bench.scenarios import (
    ESTIMATORS,
    FALSE_ACCEPT_DEG,
    FIXED,
    VIBRATION_HIGHPASS_HZ,
    ScenarioResult,
    Scored,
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
    SerialStreamCost,
)
from tiltlink.bench.throughput import Throughput
from tiltlink.config import Config

if TYPE_CHECKING:
    from tiltlink.bench.report import BenchReport


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def figure(x: float, digits: int = 2) -> str:
    """A figure with ``digits`` decimals, or "n/a" when it is not finite."""
    return "n/a" if not np.isfinite(x) else f"{x:.{digits}f}"


def _scored_cells(s: Scored) -> list[str]:
    """RMS, p95, availability and false accepts: the accuracy columns of a scenario's row."""
    return [figure(s.rms_deg), figure(s.p95_deg), figure(s.availability_pct, 1), figure(s.false_accept_pct, 1)]


def md_accuracy(results: list[ScenarioResult], notes: list[str]) -> str:
    rows = []
    for res in results:
        for name in ESTIMATORS:
            s = res.scored[name]
            rows.append([res.scenario.key, name, *_scored_cells(s)])
    text = "## Accuracy\n\n"
    text += _table(["scenario", "estimator", "RMS °", "p95 °", "available %", "false accepts %"], rows)
    text += "\n" + "\n".join(f"* `{r.scenario.key}`: {r.scenario.title}; {r.ticks} scored ticks" for r in results)
    text += "\n" + "".join(f"* {n}\n" for n in notes)
    return text + "\n"


def md_configurations(results: list[ScenarioResult], throughput: dict[str, float] | None = None) -> str:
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
                    *_scored_cells(sc),
                    figure(c.lag_deg, 3),
                    figure(c.delay_ms, 1),
                    figure(c.attenuation_db, 1),
                    figure(c.cutoff_hz, 1),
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
        rows.append([name, figure(g, 3), figure(w, 3), figure(rate / 1e6), figure(rate / fixed), default])
    text += _table(["configuration", "RMS ratio, geometric mean", "worst", "M samples/s", "× fixed", "defaults"], rows)
    best = best_configuration(results, throughput)
    text += (
        f"\nBest overall (the lowest geometric mean among configurations keeping ≥ {CHEAP_RATIO:.0%} of the fixed "
        f"filter's throughput): **{best}**; most accurate whatever the cost: **{best_accuracy(results)}**.\n\n"
    )
    return text


def md_throughput(t: Throughput) -> str:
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


def md_replay(r: ReplayCost) -> str:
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


def md_streams(streams: list[StreamCost], plan: Plan) -> str:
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


def md_serial(serial: list[SerialStreamCost], plan: Plan) -> str:
    text = (
        "## Streaming on the serial path\n\n`tiltlink run` on a serial bridge, against the paced script a user "
        "would write instead (`tiltlink.bench.paced_script`: sleep to each 50 Hz tick, read what is waiting, "
        "parse, sosfilt with state, atan2, ±3 % gate, pymavlink ATTITUDE). Each reads a pseudo-terminal that a "
        "feed process of its own writes in 2 ms bursts, as USB CDC delivers a bridge's data; MAVLink goes to a "
        f"local UDP reader. {plan.serial_rounds} rounds; in each, tiltlink (Rerun off), tiltlink (Rerun on) and "
        "the script run side by side, each on a stream of its own, so that the machine's load lands on all alike; "
        f"CPU % of one core (each process's CPU-time clock, ns) over the same {plan.serial_s:g} s once all stream "
        "and a warm-up has passed; medians over the rounds. Ratio: tiltlink over the script in the same round "
        "(paired), the median over the rounds; beside it the range of the per-round ratios.\n\n"
    )
    header = ["format", "rate Hz", f"{TILTLINK} %", f"{TILTLINK_RERUN} %", f"{SCRIPT} %"]
    header += ["ratio", "per-round min – max", "ratio, Rerun on", "per-round min – max, Rerun on"]
    rows = []
    for s in serial:
        cpu = s.cpu_pct
        row = [s.case.fmt, f"{s.case.rate_hz:g}", *(f"{cpu[e]:.2f}" for e in (TILTLINK, TILTLINK_RERUN, SCRIPT))]
        for estimator in (TILTLINK, TILTLINK_RERUN):
            row += [f"{s.ratio(estimator):.2f}", spread(s.ratio_rounds(estimator))]
        rows.append(row)
    return text + _table(header, rows) + "\n"


def fused_source(case: FusedCase) -> str:
    return "sim" if case.source == "sim" else f"serial {case.source}"


def spread(ratios: list[float]) -> str:
    """The range of per-round ratios, as min – max."""
    return f"{min(ratios):.2f} – {max(ratios):.2f}"


def md_fused(fused: list[FusedCost], plan: Plan) -> str:
    text = (
        "## Streaming with a gyro (the fused path)\n\n`tiltlink run` Rerun off (and on, where shown) on the same "
        "stream: without a gyro (accel-only); with the gyro sent (ascii `t_us,x,y,z,gx,gy,gz`, binary "
        'gyro frames, the sim\'s gyro) but `[gyro] use = "off"`, which is what reading and carrying it costs; and '
        f"fused. The serial runs read the rocking pty stream of the section above, with `[validity] motion_gate "
        f"= false` in every variant (it rejects most of the rocking, so accel-only would send almost nothing) and "
        f"`[gyro] settle_s = {FUSED_SETTLE_S:g}` (the stream is never at rest): every variant sends every tick. "
        f"The sim runs are its defaults at the rate shown but without external acceleration, and with the motion "
        f"gate off too, so that every variant sends every tick. In each round the variants run side by side, each on a "
        f"stream of its own, so that the machine's load lands on all alike; CPU % of one core (each process's "
        f"CPU-time clock, ns) over the same {plan.fused_s:g} s once all stream and a warm-up has passed; medians of "
        f"{plan.fused_rounds} rounds. Ratio: fused over accel-only with the same Rerun setting in the same round "
        "(paired), the median over the rounds; its spread is the range of the per-round ratios.\n\n"
    )
    shown = [v for v in FUSED_VARIANTS if any(v in f.cpu_pct for f in fused)]
    header = ["source", "rate Hz", *(f"{v} %" for v in shown), "fused / accel-only", "per-round min – max"]
    rerun = FUSED_RERUN in shown and ACCEL_ONLY_RERUN in shown
    header += ["fused / accel-only, Rerun on"] if rerun else []
    header += ["MAVLink kB in the window, accel-only / fused"]
    rows = []
    for f in fused:
        cpu = f.cpu_pct
        row = [fused_source(f.case), f"{f.case.rate_hz:g}", *(f"{cpu[v]:.2f}" for v in shown)]
        row += [f"{f.ratio(FUSED):.2f}", spread(f.ratio_rounds(FUSED))]
        row += [f"{f.ratio(FUSED_RERUN):.2f}"] if rerun else []
        row.append(f"{f.attitude_bytes[ACCEL_ONLY] / 1e3:.1f} / {f.attitude_bytes[FUSED] / 1e3:.1f}")
        rows.append(row)
    return text + _table(header, rows) + "\n"


def md_stages(stages: list[StageCost]) -> str:
    text = (
        "Where the streaming CPU goes, measured in-process at the same block size (mean per block × blocks/s; "
        "the rest is the loop, health, the Rerun thread, sleeping and waking):\n\n"
    )
    rows = [
        [f"{s.rate_hz:g}", f"{s.block_s:g}", f"{s.sim_pct:.2f}", f"{s.pipeline_pct:.2f}", f"{s.mavlink_pct:.2f}"]
        for s in stages
    ]
    return text + _table(["rate Hz", "block s", "sim driver %", "pipeline %", "MAVLink send %"], rows) + "\n"


def md_filters(filters: dict[float, list[FilterRow]]) -> str:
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


def md_targets(targets: list[tuple[str, str, bool]]) -> str:
    rows = [[t, m, "met" if ok else "**not met**"] for t, m, ok in targets]
    return "## Targets\n\n" + _table(["target", "measured", "result"], rows) + "\n"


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
    w(md_targets(r.targets))
    w(md_accuracy(r.accuracy, r.notes))
    w(
        f"Error: angle between estimated and true gravity direction. Published: tiltlink's valid ticks; "
        f"baseline (a) publishes every tick; baseline (b) when |a| is within ±{BASELINE_GATE:.0%} of 1 g. "
        f"False accept: a published tick more than {FALSE_ACCEPT_DEG:g}° off. Ticks in the first second "
        "(and in static poses, the first second after a jump) are not scored.\n\n"
    )
    for res in r.accuracy:
        w(f"![{res.scenario.key}](accuracy_{res.scenario.key}.png)\n\n")
    w(md_configurations(r.accuracy, r.config_throughput))
    w(md_throughput(r.throughput))
    w(md_replay(r.replay))
    w(md_streams(r.streams, r.plan))
    w(md_stages(r.stages))
    w(md_serial(r.serial, r.plan))
    w(md_fused(r.fused, r.plan))
    w("![CPU vs sample rate](cpu_vs_rate.png)\n\n")
    w(md_filters(r.filters))
    w("![filter delay vs attenuation](filter_delay_attenuation.png)\n")
    return buf.getvalue()


__all__ = [
    "figure",
    "fused_source",
    "md_accuracy",
    "md_configurations",
    "md_filters",
    "md_fused",
    "md_replay",
    "md_serial",
    "md_stages",
    "md_streams",
    "md_targets",
    "md_throughput",
    "render",
    "spread",
]
