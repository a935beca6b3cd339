"""The bench's filter design table: delay and attenuation of each Butterworth order and cutoff."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from tiltlink.config import FilterSettings
from tiltlink.core.design import butterworth_sos, group_delay_dc_sos_s

# ----------------------------------------------------------------------------- filter design


@dataclass
class FilterRow:
    order: int
    cutoff_hz: float
    delay_ms: float
    attenuation_db: dict[float, float]  # frequency -> dB (positive: attenuation)
    lag_deg: dict[float, float]  # rotation rate deg/s -> lag error deg


FILTER_ORDERS = (1, 2, 3, 4, 6, 8)
FILTER_CUTOFFS_HZ = (2.0, 3.0, 5.0, 10.0, 20.0)
ATTENUATION_AT_HZ = (50.0, 100.0, 200.0)
LAG_AT_DEG_S = (5.0, 30.0)


def filter_table(sample_rate_hz: float) -> list[FilterRow]:
    """Group delay at DC and attenuation of each Butterworth the [filter] section offers (a grid)."""
    rows = []
    for order in FILTER_ORDERS:
        for cutoff in FILTER_CUTOFFS_HZ:
            settings = FilterSettings(cutoff_hz=cutoff, order=order)
            sos = butterworth_sos(settings, sample_rate_hz)
            delay = group_delay_dc_sos_s(sos, sample_rate_hz)
            freqs = [f for f in ATTENUATION_AT_HZ if f <= sample_rate_hz / 2]
            _, h = signal.sosfreqz(sos, worN=np.array(freqs), fs=sample_rate_hz)
            with np.errstate(divide="ignore"):
                att = {f: float(-20 * np.log10(max(abs(x), 1e-300))) for f, x in zip(freqs, h)}
            rows.append(FilterRow(order, cutoff, 1e3 * delay, att, {r: r * delay for r in LAG_AT_DEG_S}))
    return rows


__all__ = [
    "ATTENUATION_AT_HZ",
    "FILTER_CUTOFFS_HZ",
    "FILTER_ORDERS",
    "LAG_AT_DEG_S",
    "FilterRow",
    "filter_table",
]
