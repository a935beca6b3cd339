"""`tiltlink bench --broad DIR`: tiltlink (defaults) beside the script on BROAD's recordings, report.md and plots.

Every trial (tiltlink.bench.broad) goes through the real Pipeline with the defaults (the motion gate
on) and through the twenty-line script on the same samples and ticks. Tables per trial, per half
(the gate was chosen on half A and checked on half B) and pooled; the issue 18 targets on the pooled
trials; two plots: one trial's error over time with the valid ticks marked, and availability against
RMSE of the valid moving ticks for a sweep of tiltlink's motion_max_deg and of the script's |a| gate.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from tiltlink.bench import broad
from tiltlink.errors import InputError

HALF_A = ("02", "16", "25", "33")  # the gate's settings were chosen on these (scripts/research/motion_gate.py)
HALF_B = ("07", "11", "27", "30")  # ... and checked on these
GATE_SWEEP_DEG = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0)  # [validity] motion_max_deg
SCRIPT_SWEEP = (0.01, 0.02, 0.03, 0.05, 0.10, 0.20)  # the script's |a| gate, fraction of 1 g
ERROR_TRIAL = "16"  # the trial of the error-over-time plot (fast translation), else the first
SECTION = "## Real recordings (BROAD)"
# Issue 18's Done-when, pooled trials, defaults
TARGET_MOVING_RMSE_DEG = 3.0
TARGET_MOVING_FAR_OFF = 0.10
TARGET_MOVING_VALID = 0.05
TARGET_REST_VALID = 0.95
TARGET_REST_RMSE_DEG = 0.5


@dataclass
class TrialResult:
    key: str  # the two-digit trial number
    trial: broad.BroadTrial
    tiltlink: broad.Scored
    script: broad.Scored
    run: broad.TrialRun  # tiltlink's ticks (the error plot)


@dataclass
class BroadReport:
    trials: list[TrialResult]
    sweep: list[tuple[str, float, broad.PhaseScore]] = field(default_factory=list)  # (estimator, setting, moving)
    targets: list[tuple[str, str, bool]] = field(default_factory=list)  # (target, measured, met)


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


def run_broad(data_dir: str | Path, *, sweep: bool = True, stream: TextIO | None = None) -> BroadReport:
    """Reads, runs and scores every trial of data_dir; with ``sweep`` the availability-vs-RMSE points."""
    say = stream.write if stream is not None else (lambda _text: None)
    results = []
    for path in broad_files(data_dir):
        trial = broad.read_broad(path)
        run = broad.run_pipeline(trial)  # the defaults: the motion gate on
        script = broad.run_script(trial, run.sample_index)
        key = trial.name[:2]
        results.append(TrialResult(key, trial, broad.score(trial, run), broad.score(trial, script), run))
        say(f"  {trial.name}: {len(trial.moving)} samples at {trial.sample_rate_hz:g} Hz\n")
    report = BroadReport(results)
    report.targets = targets(broad.pool([r.tiltlink for r in results]))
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


def _plots(report: BroadReport, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    names = []
    chosen = next((r for r in report.trials if r.key == ERROR_TRIAL), report.trials[0])
    s, t = chosen.tiltlink, chosen.run.sample_index / chosen.trial.sample_rate_hz
    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(t, chosen.script.error_deg, color="0.7", lw=0.8, label="the script, every tick")
    ax.plot(t, s.error_deg, color="C0", lw=0.8, label="tiltlink, every tick")
    ax.scatter(t[s.valid], s.error_deg[s.valid], s=6, color="C3", zorder=3, label="tiltlink, valid ticks")
    moving = s.moving.astype(float)
    ax.fill_between(t, 0, moving * np.nanmax(np.append(s.error_deg, 1.0)), color="C1", alpha=0.08, label="moving")
    ax.set(xlabel="time, s", ylabel="tilt error, deg", title=f"BROAD {chosen.trial.name}: error of the 50 Hz ticks")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    names.append("broad_error_over_time.png")
    fig.savefig(out / names[-1], dpi=90)
    plt.close(fig)
    if report.sweep:
        fig, ax = plt.subplots(figsize=(6, 4))
        for estimator, color in (("tiltlink, motion_max_deg", "C0"), ("the script, |a| gate", "C7")):
            points = [(v, m) for e, v, m in report.sweep if e == estimator]
            x = [100 * m.valid_share for _, m in points]
            y = [m.rmse_deg for _, m in points]
            ax.plot(x, y, "o-", color=color, label=estimator)
            for (v, _), xi, yi in zip(points, x, y):
                ax.annotate(f"{v:g}", (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.axhline(TARGET_MOVING_RMSE_DEG, color="C3", lw=0.8, ls="--", label="target RMSE")
        ax.axvline(100 * TARGET_MOVING_VALID, color="C3", lw=0.8, ls=":", label="target availability")
        ax.set(xlabel="moving ticks valid, %", ylabel="RMSE of valid moving ticks, deg", title="BROAD, pooled")
        ax.legend(fontsize=7)
        fig.tight_layout()
        names.append("broad_availability_vs_rmse.png")
        fig.savefig(out / names[-1], dpi=90)
        plt.close(fig)
    return names


def write_section(report_md: Path, section: str) -> None:
    """report.md with this section: replaces an earlier BROAD section, keeps everything else."""
    text = report_md.read_text(encoding="utf-8") if report_md.exists() else "# tiltlink bench\n\n"
    pattern = re.compile(re.escape(SECTION) + r".*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub("", text).rstrip("\n") + "\n\n"
    report_md.write_text(text + section, encoding="utf-8")


def bench_broad(data_dir: str | Path, out_dir: str | Path, *, stream: TextIO | None = None) -> BroadReport:
    """Runs the BROAD part: prints the tables and the targets, writes out_dir/report.md's section and the plots."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if stream is not None:
        stream.write(f"BROAD recordings in {data_dir}:\n")
    report = run_broad(data_dir, stream=stream)
    names = _plots(report, out)
    write_section(out / "report.md", render_section(report, names))
    if stream is not None:
        print_summary(report, stream)
        stream.write(f"\nwrote {out / 'report.md'}\n")
    return report
