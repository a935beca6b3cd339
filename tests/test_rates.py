"""The kernel's rate Kalman filter (filters.c tl_rates_step) equals filterpy's KalmanFilter tick by tick."""

from __future__ import annotations

import numpy as np
import pytest
from reference.rates import FilterpyRateEstimator
from tiltlink.core._kernel import ffi, lib

from tiltlink.config import RatesSettings


def _ticks(rng: np.random.Generator, k: int, dt_s: float, jitter: bool) -> tuple[np.ndarray, np.ndarray]:
    """A slowly turning gravity direction with noise, and dt per tick (a few 0 and jittered ones if asked)."""
    t = np.arange(k) * dt_s
    angle = 0.3 * np.sin(0.5 * t) + 0.01 * rng.standard_normal(k)
    m = np.stack([np.sin(angle), 0.2 * np.cos(0.3 * t), np.cos(angle)], axis=1) + 0.002 * rng.standard_normal((k, 3))
    dt = np.full(k, dt_s)
    if jitter:
        dt = dt + rng.choice([0.0, 0.0, 0.0, 2e-4, -3e-4], size=k)
        dt[rng.random(k) < 0.02] = 0.0
    return dt, m


def _valid(rng: np.random.Generator, k: int, pattern: str) -> np.ndarray:
    if pattern == "all":
        return np.ones(k, dtype=bool)
    if pattern == "random":
        return rng.random(k) > 0.3
    # bursts: long valid runs broken by invalid gaps, starting invalid
    valid = np.ones(k, dtype=bool)
    valid[:7] = False
    for start in rng.integers(10, k - 20, size=k // 60):
        valid[start : start + rng.integers(1, 15)] = False
    return valid


def _kernel_rates(settings: RatesSettings) -> object:
    rates = ffi.new("tl_rates *")
    rates.settings.process_var = settings.process_noise**2
    rates.settings.measurement_var = settings.measurement_noise**2
    lib.tl_rates_reset(rates)
    return rates


def _step(rates: object, dt_s: np.ndarray, m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    out = np.empty((len(valid), 3))
    rate = ffi.new("double[3]")
    for i in range(len(valid)):
        lib.tl_rates_step(
            rates, float(dt_s[i]), ffi.from_buffer("double[]", np.ascontiguousarray(m[i])), bool(valid[i]), rate
        )
        out[i] = list(rate)
    return out


@pytest.mark.parametrize("pattern", ["all", "random", "bursts"])
@pytest.mark.parametrize("jitter", [False, True])
def test_kernel_equals_filterpy_tick_by_tick(pattern: str, jitter: bool) -> None:
    rng = np.random.default_rng(hash((pattern, jitter)) % 2**32)
    settings = RatesSettings()
    dt, m = _ticks(rng, 1500, 0.02, jitter)
    valid = _valid(rng, 1500, pattern)
    expected = FilterpyRateEstimator(settings).update(dt, m, valid)
    got = _step(_kernel_rates(settings), dt, m, valid)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    assert np.abs(expected).max() > 0.01  # the rates are there


def test_reset_restarts_on_the_next_valid_tick() -> None:
    rng = np.random.default_rng(5)
    settings = RatesSettings()
    dt, m = _ticks(rng, 200, 0.02, False)
    valid = np.ones(200, dtype=bool)
    rates = _kernel_rates(settings)
    _step(rates, dt[:100], m[:100], valid[:100])
    lib.tl_rates_reset(rates)
    got = _step(rates, dt[100:], m[100:], valid[100:])
    expected = FilterpyRateEstimator(settings).update(dt[100:], m[100:], valid[100:])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    assert np.all(got[0] == 0.0)  # the first valid tick starts the filter
