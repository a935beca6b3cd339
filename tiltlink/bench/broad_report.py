"""`tiltlink bench --broad DIR`: tiltlink (defaults) beside the script and the gyro anchors on BROAD, report.md.

Every trial (tiltlink.bench.broad) goes through the real Pipeline with the defaults (the motion gate
on) and through the twenty-line script on the same samples and ticks. Tables per trial, per half
(the gate was chosen on half A and checked on half B) and pooled; the issue 18 targets on the pooled
trials; two plots: one trial's error over time with the valid ticks marked, and availability against
RMSE of the valid moving ticks for a sweep of tiltlink's motion_max_deg and of the script's |a| gate.
With the trials' gyro: tiltlink fused (defaults, [gyro] use = "auto") beside VQF, Madgwick, Fusion
and a complementary filter (tiltlink.bench.anchors) at tiltlink's ticks, the RMSE over every moving
tick per trial, per half and the mean of the trials; issue 19's targets; the cost per sample of each.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from tiltlink.bench import anchors as anchor_runs
from tiltlink.bench import broad
from tiltlink.errors import InputError

HALF_A = ("02", "16", "25", "33")  # the gate's settings were chosen on these (scripts/research/motion_gate.py)
HALF_B = ("07", "11", "27", "30")  # ... and checked on these
GATE_SWEEP_DEG = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0)  # [validity] motion_max_deg
SCRIPT_SWEEP = (0.01, 0.02, 0.03, 0.05, 0.10, 0.20)  # the script's |a| gate, fraction of 1 g
SECTION = "## Real recordings (BROAD)"
# Issue 18's Done-when, pooled trials, defaults
TARGET_MOVING_RMSE_DEG = 3.0
TARGET_MOVING_FAR_OFF = 0.10
TARGET_MOVING_VALID = 0.05
TARGET_REST_VALID = 0.95
TARGET_REST_RMSE_DEG = 0.5
TARGET_FUSED_RMSE_DEG = 0.7  # issue 19's Done-when: the mean over the trials, every moving tick, defaults
COST_SAMPLES = 5000  # the cost per sample is timed on this many samples of the first trial ...
COST_REPEATS = 5  # ... the median of this many runs
QUICK_COST = (1000, 1)  # --quick: samples, runs
FUSED = "tiltlink fused"


@dataclass
class TrialResult:
    key: str  # the two-digit trial number
    trial: broad.BroadTrial
    tiltlink: broad.Scored
    script: broad.Scored
    run: broad.TrialRun  # tiltlink's ticks (the error plot)
    fused: dict[str, broad.MovingScore] = field(default_factory=dict)  # FUSED and each anchor -> its figure
    fused_run: broad.TrialRun | None = None  # tiltlink fused's ticks (the error plot)


@dataclass
class BroadReport:
    trials: list[TrialResult]
    sweep: list[tuple[str, float, broad.PhaseScore]] = field(default_factory=list)  # (estimator, setting, moving)
    targets: list[tuple[str, str, bool]] = field(default_factory=list)  # (target, measured, met)
    estimators: list[str] = field(default_factory=list)  # FUSED and the anchors that ran, the fused table's columns
    notes: list[str] = field(default_factory=list)  # why an anchor (or the fused table) was left out
    fused_targets: list[tuple[str, str, bool]] = field(default_factory=list)
    cost: list[tuple[str, float]] = field(default_factory=list)  # (estimator, median µs per sample)
    cost_samples: int = 0  # ... timed on this many samples of the first trial
    cost_repeats: int = 0  # ... the median of this many runs


def broad_files(data_dir: str | Path) -> list[Path]:
    """The BROAD trials (*.hdf5) of a folder; InputError naming it when there are none."""
    folder = Path(data_dir)
    if not folder.is_dir():
        raise InputError(f"--broad {folder}: not a directory")
    files = sorted(folder.glob("*.hdf5"))
    if not files:
        raise InputError(f"--broad {folder}: no BROAD trials (*.hdf5) there")
    return files


def groups(keys: list[str]) -> dict[str, list[str]]:
    """half A, half B (those present) and all trials pooled."""
    out = {name: [k for k in half if k in keys] for name, half in (("half A", HALF_A), ("half B", HALF_B))}
    out = {name: members for name, members in out.items() if members}
    out[f"pooled ({len(keys)})"] = list(keys)
    return out


def targets(pooled: broad.Scored) -> list[tuple[str, str, bool]]:
    m, r = pooled.phase(True), pooled.phase(False)
    return [
        (f"moving: RMSE of valid ticks <= {TARGET_MOVING_RMSE_DEG:g}°", f"{m.rmse_deg:.2f}°", m.rmse_deg <= 3.0),
        (
            f"moving: <= {TARGET_MOVING_FAR_OFF:.0%} of valid ticks > {broad.FAR_OFF_DEG:g}° off",
            f"{100 * m.far_off_share:.1f} %",
            m.far_off_share <= TARGET_MOVING_FAR_OFF,
        ),
        (f"moving: >= {TARGET_MOVING_VALID:.0%} valid", f"{100 * m.valid_share:.1f} %", m.valid_share >= 0.05),
        (f"at rest: >= {TARGET_REST_VALID:.0%} valid", f"{100 * r.valid_share:.1f} %", r.valid_share >= 0.95),
        (
            f"at rest: RMSE <= {TARGET_REST_RMSE_DEG:g}°",
            f"{r.rmse_deg:.2f}°",
            r.rmse_deg <= TARGET_REST_RMSE_DEG,
        ),
    ]


def fused_targets(report: BroadReport) -> list[tuple[str, str, bool]]:
    """Issue 19's Done-when on the mean of the trials."""
    keys = [r.key for r in report.trials]
    mean = {e: broad.MovingScore.mean([r.fused[e] for r in report.trials]) for e in report.estimators}
    fused = mean[FUSED]
    lowest_valid = min(r.fused[FUSED].valid_share for r in report.trials)
    out = [
        (
            f"mean over the {len(keys)} trials of the RMSE over every moving tick <= {TARGET_FUSED_RMSE_DEG:g}°",
            f"{fused.rmse_deg:.3f}°",
            fused.rmse_deg <= TARGET_FUSED_RMSE_DEG,
        ),
        (
            "every moving tick valid once converged, in every trial",
            f"lowest share {_share(lowest_valid)}",
            lowest_valid == 1.0,
        ),
    ]
    vqf = anchor_runs.ANCHORS[0].name
    if vqf in mean:
        v = mean[vqf].rmse_deg
        out.append((f"beats {vqf} on the same ticks", f"{fused.rmse_deg:.3f}° against {v:.3f}°", fused.rmse_deg < v))
    return out


def _score_fused(result: TrialResult, runners: list[anchor_runs.Anchor]) -> None:
    """tiltlink fused (the defaults with the gyro) and each anchor at tiltlink's ticks."""
    trial = result.trial
    result.fused_run = run = broad.run_pipeline(trial, gyro=True)
    result.fused = {FUSED: broad.score_moving(trial, run)}
    for anchor in runners:
        result.fused[anchor.name] = broad.score_moving(trial, broad.at_ticks(anchor.run(trial), run.sample_index))


def run_broad(
    data_dir: str | Path,
    *,
    sweep: bool = True,
    gyro: bool = True,
    cost_samples: int = COST_SAMPLES,
    cost_repeats: int = COST_REPEATS,
    stream: TextIO | None = None,
) -> BroadReport:
    """Reads, runs and scores every trial of data_dir; with ``sweep`` the availability-vs-RMSE points; with
    ``gyro`` tiltlink fused beside the anchors and the cost per sample (the first ``cost_samples`` samples
    of the first trial, the median of ``cost_repeats`` runs; 0: no cost)."""
    say = stream.write if stream is not None else (lambda _text: None)
    runners, notes = anchor_runs.available() if gyro else ([], [])
    results = []
    for path in broad_files(data_dir):
        trial = broad.read_broad(path)
        run = broad.run_pipeline(trial)  # the defaults: the motion gate on
        script = broad.run_script(trial, run.sample_index)
        key = trial.name[:2]
        results.append(TrialResult(key, trial, broad.score(trial, run), broad.score(trial, script), run))
        if gyro and trial.gyro_rad_s is not None:
            _score_fused(results[-1], runners)
        say(f"  {trial.name}: {len(trial.moving)} samples at {trial.sample_rate_hz:g} Hz\n")
    report = BroadReport(results, notes=notes)
    report.targets = targets(broad.pool([r.tiltlink for r in results]))
    if gyro:
        without = [r.trial.name for r in results if not r.fused]
        if without:
            report.notes.append(f"the gyro-aided table is left out: no imu_gyr in {', '.join(without)}")
        else:
            report.estimators = [FUSED, *(a.name for a in runners)]
            report.fused_targets = fused_targets(report)
            if cost_repeats > 0:
                first = results[0].trial
                cut = slice(0, min(cost_samples, len(first.moving)))
                sample = broad.BroadTrial(
                    first.name, first.sample_rate_hz, first.accel_ms2[cut], first.up_truth[cut], first.moving[cut],
                    first.gyro_rad_s[cut],
                )  # fmt: skip
                report.cost = anchor_runs.cost_per_sample(sample, runners, cost_repeats)
                report.cost_samples, report.cost_repeats = cut.stop, cost_repeats
    if sweep:
        for max_deg in GATE_SWEEP_DEG:
            config = broad.broad_config({"validity": {"motion_max_deg": max_deg}})
            scores = [broad.score(r.trial, broad.run_pipeline(r.trial, config)) for r in results]
            report.sweep.append(("tiltlink, motion_max_deg", max_deg, broad.pool(scores).phase(True)))
        for gate in SCRIPT_SWEEP:
            scores = [broad.score(r.trial, broad.run_script(r.trial, r.run.sample_index, gate)) for r in results]
            report.sweep.append(("the script, |a| gate", gate, broad.pool(scores).phase(True)))
    return report


def _row(name: str, estimator: str, s: broad.Scored) -> str:
    m, r = s.phase(True), s.phase(False)

    def pct(x: float) -> str:
        return "–" if np.isnan(x) else f"{100 * x:.1f} %"

    def deg(x: float) -> str:
        return "–" if np.isnan(x) else f"{x:.2f}°"

    cells = [name, estimator, pct(m.valid_share), deg(m.rmse_deg), pct(m.far_off_share), pct(r.valid_share)]
    return "| " + " | ".join([*cells, deg(r.rmse_deg)]) + " |"


def fused_rows(report: BroadReport) -> list[tuple[str, dict[str, broad.MovingScore]]]:
    """The gyro-aided table's rows: each trial, then each half and the mean of all the trials."""
    by_key = {r.key: r for r in report.trials}
    rows = [(r.trial.name, r.fused) for r in report.trials]
    for name, members in groups([r.key for r in report.trials]).items():
        label = f"mean of the {len(members)}" if name.startswith("pooled") else name
        rows.append(
            (label, {e: broad.MovingScore.mean([by_key[k].fused[e] for k in members]) for e in report.estimators})
        )
    return rows


def _share(x: float) -> str:
    """A share in %, rounded down (never 100.00 % unless every tick)."""
    return "–" if np.isnan(x) else f"{math.floor(x * 1e4) / 100:.2f} %"


def _fused_lines(report: BroadReport) -> list[str]:
    lines = ["", "### Gyro-aided: tiltlink fused beside the anchors", ""]
    if report.estimators:
        lines += [
            'tiltlink with its defaults and the trials\' gyro (`[gyro] use = "auto"`) beside the anchors on the same',
            "samples, each anchor with its package's defaults, scored at tiltlink's 50 Hz ticks: the inclination",
            "RMSE over every moving tick with truth, valid or not (BROAD's figure); a group's figure is the mean",
            "of its trials'. \"valid\" is tiltlink's share of moving ticks valid from its first valid tick on.",
            "",
            "| trial | " + " | ".join([f"{FUSED}: RMSE", f"{FUSED}: valid", *report.estimators[1:]]) + " |",
            "|" + "---|" * (len(report.estimators) + 2),
        ]
        for name, scores in fused_rows(report):
            bold = name if name in (r.trial.name for r in report.trials) else f"**{name}**"
            f = scores[FUSED]
            cells = [bold, f"{f.rmse_deg:.3f}°", _share(f.valid_share)]
            cells += [f"{scores[e].rmse_deg:.3f}°" for e in report.estimators[1:]]
            lines.append("| " + " | ".join(cells) + " |")
    if report.notes:
        lines += ["", *[f"Skipped: {note}." for note in report.notes]]
    if report.fused_targets:
        lines += ["", f"Targets (issue 19, the mean of {len(report.trials)} trials, defaults):", ""]
        lines += [f"- {'met' if ok else 'NOT met'}: {what} (measured {v})" for what, v, ok in report.fused_targets]
    if report.cost:
        lines += [
            "",
            f"Cost per sample on the first {report.cost_samples} samples of {report.trials[0].trial.name}: process CPU",
            f"time, the median of {report.cost_repeats} runs. Fusion's and Madgwick's figures are mostly Python's:",
            "imufusion is C called once per sample, ahrs' Madgwick numpy per sample; VQF is C++ over the batch.",
            "",
            "| estimator | µs per sample |",
            "|---|---|",
        ]
        lines += [f"| {name} | {us:.2f} |" for name, us in report.cost]
    return lines


def render_section(report: BroadReport, plots: list[str]) -> str:
    """The report.md section: tables, targets, plots."""
    keys = [r.key for r in report.trials]
    by_key = {r.key: r for r in report.trials}
    header = "| trial | estimator | moving: valid | moving: RMSE | moving: > 5° off | at rest: valid | at rest: RMSE |"
    lines = [
        SECTION,
        "",
        "BROAD (Laidig et al., *Data* 6(7):72, 2021, CC-BY-4.0): IMU recordings with optical motion-capture",
        "truth. tiltlink with its defaults (the motion gate on: `[validity]`) beside the script (2nd-order",
        f"Butterworth at {broad.SCRIPT_CUTOFF_HZ:g} Hz, atan2, |a| within ±{broad.SCRIPT_GATE:.0%}) on the same",
        "samples and 50 Hz ticks. RMSE and the share more than 5° off are of the valid ticks. The gate's",
        "settings were chosen on half A and checked on half B.",
        "",
        header,
        "|" + "---|" * 7,
    ]
    for r in report.trials:
        lines += [_row(r.trial.name, "tiltlink", r.tiltlink), _row("", "the script", r.script)]
    for name, members in groups(keys).items():
        lines.append(_row(f"**{name}**", "tiltlink", broad.pool([by_key[k].tiltlink for k in members])))
        lines.append(_row("", "the script", broad.pool([by_key[k].script for k in members])))
    lines += ["", f"Targets (issue 18, pooled {len(keys)} trials, defaults):", ""]
    lines += [f"- {'met' if ok else 'NOT met'}: {what} (measured {value})" for what, value, ok in report.targets]
    if report.sweep:
        lines += ["", "Availability against accuracy, moving ticks pooled:", ""]
        lines += ["| estimator | setting | valid | RMSE of valid | > 5° off |", "|---|---|---|---|---|"]
        for estimator, value, m in report.sweep:
            lines.append(
                f"| {estimator} | {value:g} | {100 * m.valid_share:.1f} % | {m.rmse_deg:.2f}° |"
                f" {100 * m.far_off_share:.1f} % |"
            )
    if report.estimators or report.notes:
        lines += _fused_lines(report)
    lines.append("")
    lines += [f"![{name}]({name})" for name in plots]
    return "\n".join(lines) + "\n"


def print_summary(report: BroadReport, stream: TextIO) -> None:
    keys = [r.key for r in report.trials]
    by_key = {r.key: r for r in report.trials}
    stream.write(f"\n{'':24} {'moving: valid':>14} {'RMSE':>7} {'> 5° off':>9} {'rest: valid':>12} {'RMSE':>7}\n")

    def line(name: str, s: broad.Scored) -> None:
        m, r = s.phase(True), s.phase(False)
        stream.write(
            f"{name:24} {100 * m.valid_share:13.1f} % {m.rmse_deg:6.2f}° {100 * m.far_off_share:7.1f} %"
            f" {100 * r.valid_share:10.1f} % {r.rmse_deg:6.2f}°\n"
        )

    for r in report.trials:
        line(f"{r.key} tiltlink", r.tiltlink)
        line(f"{r.key} the script", r.script)
    for name, members in groups(keys).items():
        line(f"{name} tiltlink", broad.pool([by_key[k].tiltlink for k in members]))
        line(f"{name} the script", broad.pool([by_key[k].script for k in members]))
    met = all(ok for _, _, ok in report.targets)
    stream.write(f"\ntargets (pooled {len(keys)} trials, defaults): {'met' if met else 'not met'}\n")
    for what, value, ok in report.targets:
        stream.write(f"  {'met' if ok else 'NOT met':8} {what}: {value}\n")
    if report.estimators:
        stream.write("\ngyro-aided, RMSE over every moving tick, degrees (a group: the mean of its trials)\n")
        stream.write(f"{'':40} {'tiltlink valid':>15}" + "".join(f" {e:>21}" for e in report.estimators) + "\n")
        for name, scores in fused_rows(report):
            stream.write(
                f"{name:40} {_share(scores[FUSED].valid_share):>15}"
                + "".join(f" {scores[e].rmse_deg:21.3f}" for e in report.estimators)
                + "\n"
            )
    for note in report.notes:
        stream.write(f"skipped: {note}\n")
    if report.fused_targets:
        met = all(ok for _, _, ok in report.fused_targets)
        stream.write(f"\ntargets (issue 19, the mean of {len(keys)} trials): {'met' if met else 'not met'}\n")
        for what, value, ok in report.fused_targets:
            stream.write(f"  {'met' if ok else 'NOT met':8} {what}: {value}\n")
    if report.cost:
        stream.write(f"\ncost per sample, median of {report.cost_repeats} runs on {report.cost_samples} samples:\n")
        for name, us in report.cost:
            stream.write(f"  {name:48} {us:8.2f} us\n")


def write_section(report_md: Path, section: str) -> None:
    """report.md with this section: replaces an earlier BROAD section, keeps everything else."""
    text = report_md.read_text(encoding="utf-8") if report_md.exists() else "# tiltlink bench\n\n"
    pattern = re.compile(re.escape(SECTION) + r".*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub("", text).rstrip("\n") + "\n\n"
    report_md.write_text(text + section, encoding="utf-8")


def bench_broad(
    data_dir: str | Path, out_dir: str | Path, *, quick: bool = False, stream: TextIO | None = None
) -> BroadReport:
    """Runs the BROAD part: prints the tables and the targets, writes out_dir/report.md's section and the plots.

    ``quick``: the cost per sample from one short run (QUICK_COST), for CI; the figures are the same."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if stream is not None:
        stream.write(f"BROAD recordings in {data_dir}:\n")
    samples, repeats = QUICK_COST if quick else (COST_SAMPLES, COST_REPEATS)
    report = run_broad(data_dir, cost_samples=samples, cost_repeats=repeats, stream=stream)
    from tiltlink.bench.broad_plots import plots  # (it reads this module's labels and targets)

    names = plots(report, out)
    write_section(out / "report.md", render_section(report, names))
    if stream is not None:
        print_summary(report, stream)
        stream.write(f"\nwrote {out / 'report.md'}\n")
    return report


__all__ = [
    "COST_REPEATS",
    "COST_SAMPLES",
    "FUSED",
    "GATE_SWEEP_DEG",
    "HALF_A",
    "HALF_B",
    "QUICK_COST",
    "SCRIPT_SWEEP",
    "SECTION",
    "TARGET_FUSED_RMSE_DEG",
    "TARGET_MOVING_FAR_OFF",
    "TARGET_MOVING_RMSE_DEG",
    "TARGET_MOVING_VALID",
    "TARGET_REST_RMSE_DEG",
    "TARGET_REST_VALID",
    "BroadReport",
    "TrialResult",
    "bench_broad",
    "broad_files",
    "fused_rows",
    "fused_targets",
    "groups",
    "print_summary",
    "render_section",
    "run_broad",
    "targets",
    "write_section",
]
