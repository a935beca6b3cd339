"""The [filter] configurations ranked over the accuracy scenarios: RMS ratios, the best one, the defaults'."""

from __future__ import annotations

import dataclasses

import numpy as np

from tiltlink.bench.scenarios import CONFIGURATIONS, FIXED, ScenarioResult
from tiltlink.config import FilterSettings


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


__all__ = ["CHEAP_RATIO", "best_accuracy", "best_configuration", "default_configuration", "overall"]
