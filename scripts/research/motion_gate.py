"""Motion-gate research on BROAD (issue 18): tiltlink today, the script, and tiltlink + the reference gate.

    .venv/bin/python scripts/research/motion_gate.py ../shared/data/broad [--csv curve.csv]

Every trial goes once through the real Pipeline (tiltlink.bench.broad.run_pipeline) and the script; the
gate (tests/reference/motion_gate.py) runs on the pipeline's own low-passed samples and closes
ticks the pipeline called valid. Thresholds are chosen on half A and checked on half B; the pooled
eight are the issue's Done-when. The availability-vs-RMSE data (moving ticks, pooled) is printed
and, with --csv, written for the bench report's plot.
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

from reference.motion_gate import MotionGate, MotionGateSettings  # noqa: E402

from tiltlink.bench import broad  # noqa: E402

HALF_A = ("02", "16", "25", "33")  # choose here: one rotation, one translation, one disturbed, one magnet
HALF_B = ("07", "11", "27", "30")  # check here
DEFAULT = MotionGateSettings()
GOALS = "moving: RMSE <= 3.0 deg, <= 10 % of valid > 5 deg off, >= 5 % valid; at rest: >= 95 % valid, RMSE <= 0.5 deg"
GATE_WINDOWS_S = (0.5, 1.0, 2.0)
GATE_MAX_DEG = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0)
SCRIPT_GATES = (0.01, 0.02, 0.03, 0.05, 0.10, 0.20)
DELTA_U = (0.01, 0.02, 0.03, 0.05, 0.10)


@dataclass
class Trial:
    trial: broad.BroadTrial
    run: broad.TrialRun  # the pipeline, defaults

    @property
    def key(self) -> str:
        return self.trial.name[:2]


def gated(t: Trial, settings: MotionGateSettings, samples: np.ndarray | None = None) -> np.ndarray:
    """The pipeline's valid ticks that the gate also passes (the gate on ``samples``, default the filtered ones)."""
    gate = MotionGate(settings, t.trial.sample_rate_hz)
    motion = gate.process(t.run.filtered if samples is None else samples)
    return t.run.valid & gate.steady(motion)[t.run.sample_index]


def row(name: str, s: broad.Scored) -> list[str]:
    m, r = s.phase(True), s.phase(False)
    return [
        name,
        f"{100 * m.valid_share:.1f} %",
        f"{m.rmse_deg:.2f}°",
        f"{100 * m.far_off_share:.1f} %",
        f"{100 * r.valid_share:.1f} %",
        f"{r.rmse_deg:.2f}°",
    ]


def meets(s: broad.Scored) -> bool:
    m, r = s.phase(True), s.phase(False)
    return (
        m.rmse_deg <= 3.0
        and m.far_off_share <= 0.10
        and m.valid_share >= 0.05
        and r.valid_share >= 0.95
        and r.rmse_deg <= 0.5
    )


def table(title: str, scores: dict[str, broad.Scored]) -> str:
    header = ["", "moving: valid", "moving: RMSE", "moving: > 5° off", "rest: valid", "rest: RMSE"]
    rows = [row(k, v) for k, v in scores.items()]
    groups = {"half A": HALF_A, "half B": HALF_B, "pooled 8": HALF_A + HALF_B}
    for name, keys in groups.items():
        pooled = broad.pool([scores[k] for k in keys if k in scores])
        rows.append(row(f"**{name}**", pooled) + [])
        rows[-1][0] += " ✓" if meets(pooled) else ""
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def curve_point(label: str, setting: str, value: float, scores: dict[str, broad.Scored]) -> dict:
    out = {"estimator": label, "setting": setting, "value": value}
    for name, keys in (("A", HALF_A), ("B", HALF_B), ("pooled", HALF_A + HALF_B)):
        p = broad.pool([scores[k] for k in keys])
        m, r = p.phase(True), p.phase(False)
        out |= {
            f"{name}_moving_valid_pct": 100 * m.valid_share,
            f"{name}_moving_rmse_deg": m.rmse_deg,
            f"{name}_moving_far_off_pct": 100 * m.far_off_share,
            f"{name}_rest_valid_pct": 100 * r.valid_share,
            f"{name}_rest_rmse_deg": r.rmse_deg,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, help="directory with BROAD's .hdf5 trials")
    parser.add_argument("--csv", type=Path, help="write the availability-vs-RMSE points here")
    args = parser.parse_args(argv)
    files = sorted(args.data.glob("*.hdf5"))
    trials = [Trial(tr, broad.run_pipeline(tr)) for tr in map(broad.read_broad, files)]
    keys = [t.key for t in trials]
    if sorted(keys) != sorted(HALF_A + HALF_B):
        print(f"{args.data}: expected trials {sorted(HALF_A + HALF_B)}, found {keys}", file=sys.stderr)
        return 2

    def scores(valid_of) -> dict[str, broad.Scored]:
        return {t.key: broad.score(t.trial, t.run, valid_of(t)) for t in trials}

    def script_scores(gate: float) -> dict[str, broad.Scored]:
        return {t.key: broad.score(t.trial, broad.run_script(t.trial, t.run.sample_index, gate)) for t in trials}

    print(f"Goals (pooled 8, defaults): {GOALS}\n")
    print(f"Gate: window {DEFAULT.window_s:g} s, max {DEFAULT.max_deg:g}° RMS about the mean direction\n")
    print(table("tiltlink today (eq. 13, defaults)", scores(lambda t: t.run.valid)))
    print(table(f"the script (butter 2 / 5 Hz, |a| within ±{broad.SCRIPT_GATE:.0%})", script_scores(broad.SCRIPT_GATE)))
    print(table("tiltlink + motion gate (defaults)", scores(lambda t: gated(t, DEFAULT))))
    raw = scores(lambda t: gated(t, DEFAULT, t.trial.accel_ms2 / broad.STANDARD_GRAVITY_MS2))
    print(table("tiltlink + the same gate on the unfiltered samples (for comparison)", raw))

    points = []
    for window_s in GATE_WINDOWS_S:
        for max_deg in GATE_MAX_DEG:
            settings = MotionGateSettings(window_s=window_s, max_deg=max_deg)
            points.append(
                curve_point(
                    f"tiltlink + gate, {window_s:g} s",
                    "motion_max_deg",
                    max_deg,
                    scores(lambda t, s=settings: gated(t, s)),
                )
            )
    for gate in SCRIPT_GATES:
        points.append(curve_point("the script", "abs_a_gate", gate, script_scores(gate)))
    for delta_u in DELTA_U:
        config = broad.broad_config({"calibration": {"delta_u": delta_u}})
        runs = {t.key: broad.run_pipeline(t.trial, config) for t in trials}
        points.append(
            curve_point(
                "tiltlink, eq. 13 only", "delta_u", delta_u, {t.key: broad.score(t.trial, runs[t.key]) for t in trials}
            )
        )
    print("### Availability vs RMSE, moving ticks (half A | half B | pooled 8): valid %, RMSE °, > 5° off %\n")
    print("| estimator | setting | half A | half B | pooled 8 |\n|---|---|---|---|---|")
    for p in points:
        cells = [
            f"{p[f'{h}_moving_valid_pct']:.1f} / {p[f'{h}_moving_rmse_deg']:.2f} / {p[f'{h}_moving_far_off_pct']:.1f}"
            for h in ("A", "B", "pooled")
        ]
        print(f"| {p['estimator']} | {p['setting']} = {p['value']:g} | " + " | ".join(cells) + " |")
    if args.csv:
        with open(args.csv, "w", newline="", encoding="utf-8") as out:
            writer = csv.DictWriter(out, fieldnames=list(points[0]))
            writer.writeheader()
            writer.writerows(points)
        print(f"\nwrote {args.csv}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
