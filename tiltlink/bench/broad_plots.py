"""`tiltlink bench --broad`'s plots: one trial's error over time, availability against RMSE for the gates."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tiltlink.bench import broad
from tiltlink.bench.broad_report import FUSED, TARGET_MOVING_RMSE_DEG, TARGET_MOVING_VALID, BroadReport

ERROR_TRIAL = "16"  # the trial of the error-over-time plot (fast translation), else the first


def plots(report: BroadReport, out: Path) -> list[str]:
    """Writes the BROAD plots into ``out``; their file names."""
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
    if chosen.fused_run is not None:
        fused = broad.score(chosen.trial, chosen.fused_run).error_deg
        ax.plot(
            chosen.fused_run.sample_index / chosen.trial.sample_rate_hz,
            fused,
            color="C2",
            lw=0.8,
            label=f"{FUSED}, every tick",
        )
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


__all__ = ["ERROR_TRIAL", "plots"]
