"""The bench's PNG plots: each scenario's error over time, the filter design, CPU against the sensor rate."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tiltlink.bench.cost import default_loop
from tiltlink.bench.filter_table import FILTER_ORDERS
from tiltlink.bench.markdown import figure
from tiltlink.bench.scenarios import CONFIGURATIONS, FALSE_ACCEPT_DEG, VIBRATION_HIGHPASS_HZ, ScenarioResult

if TYPE_CHECKING:
    from tiltlink.bench.report import BenchReport


PLOTS = ("accuracy_{key}.png", "filter_delay_attenuation.png", "cpu_vs_rate.png")


def plots(r: BenchReport, out: Path) -> None:
    """Writes the PLOTS of ``r`` into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    colours = {"tiltlink": "tab:blue", "ahrs Tilt (a)": "tab:red", "script (b)": "tab:green"}
    for res in r.accuracy:
        fig, ax = plt.subplots(figsize=(9, 3.6))
        for name in ("ahrs Tilt (a)", "script (b)", "tiltlink"):  # tiltlink drawn last, on top
            s = res.scored[name]
            ax.plot(s.t_s, s.error_deg, ".", ms=1.5, color=colours[name], label=f"{name}: RMS {figure(s.rms_deg)}°")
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


__all__ = ["PLOTS", "plots"]
