"""The bench's cross-check section (issue 20): tiltlink against an attitude reference on every real recording.

The PX4 sample log against EKF2 (tiltlink.bench.px4) and each BROAD trial against its optical
truth (tiltlink.bench.crosscheck), with the ``[crosscheck]`` defaults: the valid-tick difference
(median, p95, max), the longest stretch above ``warn_deg`` (what ``hold_s`` has to outlast) and
the warnings raised. BROAD's halves are kept apart (a default chosen on half A is checked on half B,
PX4 apart). One plot: EKF2's roll and pitch against tiltlink's on the PX4 log, with the difference
and the valid ticks marked.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from tiltlink.bench import broad
from tiltlink.bench.broad_report import HALF_A, HALF_B
from tiltlink.bench.crosscheck import DifferenceFigures, broad_attitude, crosscheck_broad
from tiltlink.config import Config, CrosscheckSettings
from tiltlink.core.crosscheck import crosscheck_recorded
from tiltlink.core.tilt import mav_roll_pitch_rad

SECTION = "## Cross-check against the autopilot's attitude (real recordings)"
PX4_PLOT = "crosscheck_px4_ekf2.png"
SWEEP_WARN_DEG = (0.5, 1.0, 2.0, 5.0)  # [crosscheck] warn_deg tried: how much margin the defaults keep
SWEEP_HOLD_S = (0.5, 2.0)  # ... with each of these hold_s
GROUPS = ("half A", "half B", "PX4")  # choose on half A, check on half B; PX4 a separate check


@dataclass(frozen=True)
class RecordingCase:
    """One recording's cross-check with the given settings."""

    name: str
    reference: str  # what stands in for the autopilot's ATTITUDE
    group: str  # "PX4", "half A", "half B" or "BROAD" (a trial in neither half)
    figures: DifferenceFigures
    warnings: int
    events: tuple[str, ...]  # the STATUSTEXTs the cross-check would have sent
    streams: tuple[np.ndarray, ...] = field(default=(), repr=False, compare=False)  # crosscheck_recorded's inputs

    def warnings_with(self, settings: CrosscheckSettings) -> int:
        """The warnings the same two streams raise with other settings."""
        return crosscheck_recorded(settings, *self.streams)[1].counters.warnings


@dataclass
class CrosscheckReport:
    settings: CrosscheckSettings
    cases: list[RecordingCase]
    px4_run: object | None = None  # tiltlink.bench.px4.Px4Run, for the plot
    px4_log: object | None = None  # tiltlink.bench.px4.Px4Log
    missing: tuple[str, ...] = ()  # recordings not found (said so in the section)
    sweep: list[tuple[float, float, dict[str, tuple[int, int]]]] = field(default_factory=list)
    # (warn_deg, hold_s, {group: (recordings that warn, recordings)})


def shared_data_dir() -> Path | None:
    """``shared/data`` beside the repository (or its parent folder), as the tests find it; None if absent."""
    here = Path(__file__).resolve()
    for base in (*here.parents[2:4], *Path.cwd().resolve().parents[:2]):
        candidate = base / "shared" / "data"
        if candidate.is_dir():
            return candidate
    return None


def _installed(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


def _group(key: str) -> str:
    return "half A" if key in HALF_A else "half B" if key in HALF_B else "BROAD"


def run_crosscheck(
    px4_log: Path | None, broad_dir: Path | None, settings: CrosscheckSettings | None = None, *, sweep: bool = True
) -> CrosscheckReport:
    """The PX4 log (if given and present) and every BROAD trial of broad_dir (if present) through the cross-check;
    with ``sweep``, the warnings of other warn_deg and hold_s too."""
    settings = settings or Config().crosscheck
    report = CrosscheckReport(settings, [])
    missing = []
    if px4_log is not None and px4_log.is_file() and not _installed("pyulog"):
        missing.append(f"the PX4 log ({px4_log}: pyulog, of the bench extra, is not installed)")
    elif px4_log is not None and px4_log.is_file():
        from tiltlink.bench import px4  # pyulog: the bench extra

        log = px4.read_px4(px4_log)
        run = px4.run_px4(log, settings=settings)
        events = tuple(e.text for e in run.crosscheck.events)
        figures = DifferenceFigures.of(run.crosscheck, settings.warn_deg)
        streams = (log.attitude_t_ns, log.roll_rad, log.pitch_rad, run.tick_t_ns, run.m_tilt, run.valid)
        warnings = run.checker.counters.warnings
        report.cases.append(RecordingCase(f"PX4 {log.name}", "EKF2", "PX4", figures, warnings, events, streams))
        report.px4_run, report.px4_log = run, log
    else:
        missing.append(f"the PX4 log ({px4_log})")
    files = sorted(broad_dir.glob("*.hdf5")) if broad_dir is not None and broad_dir.is_dir() else []
    if files and not _installed("h5py"):
        missing.append(f"the BROAD trials ({broad_dir}: h5py, of the bench extra, is not installed)")
        files = []
    elif not files:
        missing.append(f"the BROAD trials ({broad_dir})")
    for path in files:
        trial = broad.read_broad(path)
        run = broad.run_pipeline(trial)
        out, checker, _ = crosscheck_broad(trial, run, settings)
        figures = DifferenceFigures.of(out, settings.warn_deg)
        events = tuple(e.text for e in out.events)
        streams = (*broad_attitude(trial), trial.t_ns[run.sample_index], run.gravity, run.valid)
        group, warnings = _group(trial.name[:2]), checker.counters.warnings
        report.cases.append(
            RecordingCase(f"BROAD {trial.name}", "optical truth", group, figures, warnings, events, streams)
        )
    report.missing = tuple(missing)
    if sweep:
        report.sweep = sweep_settings(report)
    return report


def sweep_settings(report: CrosscheckReport) -> list[tuple[float, float, dict[str, tuple[int, int]]]]:
    """For each warn_deg x hold_s of the sweep (other settings as given): per set, how many recordings warn."""
    out = []
    for warn_deg in SWEEP_WARN_DEG:
        for hold_s in SWEEP_HOLD_S:
            settings = dataclasses.replace(report.settings, warn_deg=warn_deg, hold_s=hold_s)
            counts = {}
            for group in GROUPS:
                cases = [c for c in report.cases if c.group == group]
                if cases:
                    counts[group] = (sum(c.warnings_with(settings) > 0 for c in cases), len(cases))
            out.append((warn_deg, hold_s, counts))
    return out


def _deg(x: float) -> str:
    return "–" if np.isnan(x) else f"{x:.2f}°"


def render_section(report: CrosscheckReport, plots: list[str]) -> str:
    """The report.md section: the defaults check table, the verdict, the PX4 plot."""
    s = report.settings
    lines = [
        SECTION,
        "",
        "tiltlink's tick against an attitude reference standing in for the autopilot's ATTITUDE, through the",
        "cross-check (`tiltlink/core/crosscheck.py`) as the link would have delivered it: the PX4 sample log",
        "(real hardware moved by hand) against EKF2, and each BROAD trial against its optical truth at 50 Hz.",
        f"Defaults: `[crosscheck] warn_deg = {s.warn_deg:g}`, `hold_s = {s.hold_s:g}`, `stale_s = {s.stale_s:g}`.",
        "The difference is the angle between the two gravity directions on the ticks compared (tiltlink's",
        "tick valid, the reference fresh); the longest stretch above warn_deg is what hold_s has to outlast.",
        "",
    ]
    if report.missing:
        lines += [f"Not found, so not in the table: {', '.join(report.missing)}.", ""]
    lines += [
        "| recording | reference | set | compared ticks | valid-tick median | p95 | max |"
        " longest above warn_deg | warnings with the defaults |",
        "|" + "---|" * 9,
    ]
    for c in report.cases:
        f = c.figures
        lines.append(
            f"| {c.name} | {c.reference} | {c.group} | {f.compared} of {f.ticks} | {_deg(f.median_deg)} |"
            f" {_deg(f.p95_deg)} | {_deg(f.max_deg)} | {f.longest_above_warn_s:.2f} s | {c.warnings} |"
        )
    lines.append("")
    warned = [c for c in report.cases if c.warnings]
    if warned:
        lines.append(f"**The defaults raise a warning on {', '.join(c.name for c in warned)}.**")
        lines += [f"- {c.name}: {'; '.join(c.events)}" for c in warned]
        lines.append("")
        lines += _margin_lines(report)
    elif report.cases:
        lines += _margin_lines(report)
    lines += _sweep_lines(report)
    lines += [f"![{name}]({name})" for name in plots]
    return "\n".join(lines) + "\n"


def _sweep_lines(report: CrosscheckReport) -> list[str]:
    """The sweep as a table (recordings that warn, of those in the set), and the lowest warn_deg without a
    warning on half A at the default hold_s, checked on half B and PX4."""
    if not report.sweep:
        return []
    groups = [g for g in GROUPS if g in report.sweep[0][2]]
    lines = [
        "Recordings that would warn with other settings (of the recordings in the set):",
        "",
        "| warn_deg | hold_s | " + " | ".join(groups) + " |",
        "|" + "---|" * (2 + len(groups)),
    ]
    for warn_deg, hold_s, counts in report.sweep:
        cells = [f"{counts[g][0]} of {counts[g][1]}" for g in groups]
        lines.append(f"| {warn_deg:g} | {hold_s:g} | " + " | ".join(cells) + " |")
    lines.append("")
    hold = report.settings.hold_s
    at_hold = [(w, counts) for w, h, counts in report.sweep if h == hold]
    quiet_a = [w for w, counts in at_hold if counts.get("half A", (1, 1))[0] == 0]
    if quiet_a:
        lowest = min(quiet_a)
        counts = dict(at_hold)[lowest]
        checked = ", ".join(f"{g} {counts[g][0]} of {counts[g][1]} warn" for g in groups if g != "half A")
        lines += [
            f"Chosen on half A: the lowest warn_deg tried without a warning at hold_s = {hold:g} s is {lowest:g}°;",
            f"checked with it: {checked}. That is the defaults' margin, not a proposal: these",
            "references are near-truth (a real EKF adds its own error), and the recordings' disagreements are",
            "short, so hold_s is what keeps them quiet.",
            "",
        ]
    return lines


def _margin_lines(report: CrosscheckReport) -> list[str]:
    """hold_s's margin: the longest stretch above warn_deg on half A (where a default would be chosen), on
    half B (where it is checked) and on the PX4 log (a separate check)."""
    out = []
    for group in ("half A", "half B", "PX4"):
        cases = [c for c in report.cases if c.group == group]
        if cases:
            longest = max(c.figures.longest_above_warn_s for c in cases)
            top = max(c.figures.max_deg for c in cases)
            out.append(
                f"- {group}: longest above {report.settings.warn_deg:g}° {longest:.2f} s"
                f" (hold_s = {report.settings.hold_s:g} s), largest valid-tick difference {_deg(top)}"
            )
    if not any(c.warnings for c in report.cases):
        out.insert(0, "No recording raises a warning with the defaults; the margin hold_s keeps:")
    return [*out, ""]


def plot_px4(report: CrosscheckReport, out: Path) -> list[str]:
    """EKF2's roll and pitch against tiltlink's on the PX4 log, the difference, the valid ticks marked."""
    run, log = report.px4_run, report.px4_log
    if run is None or log is None:
        return []
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    t0 = int(run.tick_t_ns[0])
    t_s = (run.tick_t_ns - t0) / 1e9
    roll, pitch = (np.degrees(a) for a in mav_roll_pitch_rad(run.m_tilt))
    ap_t = (log.attitude_t_ns - t0) / 1e9
    ap_roll, ap_pitch = np.degrees(log.roll_rad), np.degrees(log.pitch_rad)
    valid = run.valid
    cc = run.crosscheck
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    for ax, name, mine, theirs in ((axes[0], "roll", roll, ap_roll), (axes[1], "pitch", pitch, ap_pitch)):
        ax.plot(ap_t, theirs, color="0.55", lw=1.6, label=f"EKF2 {name} (vehicle_attitude)")
        ax.plot(t_s, np.where(valid, mine, np.nan), color="C0", lw=0.8, label=f"tiltlink {name}, valid ticks")
        ax.plot(t_s[~valid], mine[~valid], "x", color="C3", ms=3, label="tiltlink, invalid ticks")
        ax.set_ylabel(f"{name}, deg")
        ax.legend(fontsize=7, loc="upper right")
    k = len(cc)
    d_s = (cc.t_ns - t0) / 1e9
    ax = axes[2]
    ax.plot(d_s[cc.compared], cc.difference_deg[cc.compared], ".", ms=2, color="C0", label="difference, compared ticks")
    invalid = ~valid[:k]
    ax.plot(d_s[invalid], np.zeros(invalid.sum()), "|", color="C3", ms=8, label="invalid tick (not compared)")
    ax.axhline(report.settings.warn_deg, color="C3", lw=0.8, ls="--", label=f"warn_deg {report.settings.warn_deg:g}°")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set(xlabel="time on the log, s", ylabel="difference, deg")
    ax.legend(fontsize=7, loc="upper right")
    figures = next(c.figures for c in report.cases if c.group == "PX4")
    fig.suptitle(
        f"PX4 {log.name}: tiltlink against EKF2 — valid-tick difference median {figures.median_deg:.2f}°, "
        f"p95 {figures.p95_deg:.2f}°, max {figures.max_deg:.2f}°",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(out / PX4_PLOT, dpi=90)
    plt.close(fig)
    return [PX4_PLOT]


def write_section(report_md: Path, section: str) -> None:
    """report.md with this section: replaces an earlier cross-check section, keeps everything else."""
    text = report_md.read_text(encoding="utf-8") if report_md.exists() else "# tiltlink bench\n\n"
    pattern = re.compile(re.escape(SECTION) + r".*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub("", text).rstrip("\n") + "\n\n"
    report_md.write_text(text + section, encoding="utf-8")


def print_summary(report: CrosscheckReport, stream: TextIO) -> None:
    stream.write("\ncross-check against an attitude reference (defaults):\n")
    for c in report.cases:
        f = c.figures
        stream.write(
            f"  {c.name:48} median {f.median_deg:5.2f}°  max {f.max_deg:6.2f}°"
            f"  above warn_deg {f.longest_above_warn_s:4.2f} s  warnings {c.warnings}\n"
        )
    for what in report.missing:
        stream.write(f"  not found: {what}\n")


def bench_crosscheck(
    out_dir: str | Path,
    *,
    px4_log: Path | None = None,
    broad_dir: Path | None = None,
    stream: TextIO | None = None,
) -> CrosscheckReport:
    """Runs the cross-check part: writes out_dir/report.md's section and the PX4 plot. Without paths the
    recordings are looked for in ``shared/data`` beside the repository (shared_data_dir)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = shared_data_dir()
    if px4_log is None and data is not None:
        px4_log = data / "px4" / "sample.ulg"
    if broad_dir is None and data is not None:
        broad_dir = data / "broad"
    report = run_crosscheck(px4_log, broad_dir)
    plots = plot_px4(report, out)
    write_section(out / "report.md", render_section(report, plots))
    if stream is not None:
        print_summary(report, stream)
    return report


__all__ = [
    "CrosscheckReport",
    "RecordingCase",
    "bench_crosscheck",
    "plot_px4",
    "render_section",
    "run_crosscheck",
    "shared_data_dir",
    "write_section",
]
