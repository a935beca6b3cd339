"""The block Kalman path (RateEstimator) equals filterpy's KalmanFilter tick by tick (FilterpyRateEstimator)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from tiltlink.config import RatesSettings
from tiltlink.rates import FilterpyRateEstimator, RateEstimator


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


@pytest.mark.parametrize("pattern", ["all", "random", "bursts"])
@pytest.mark.parametrize("jitter", [False, True])
def test_block_path_equals_filterpy_tick_by_tick(pattern: str, jitter: bool) -> None:
    rng = np.random.default_rng(7)
    k = 1500
    dt, m = _ticks(rng, k, 0.02, jitter)
    valid = _valid(rng, k, pattern)
    settings = RatesSettings()
    reference = FilterpyRateEstimator(settings).update(dt, m, valid)
    fast = RateEstimator(settings)
    # uneven blocks, including empty and single-tick ones
    cuts = np.sort(rng.integers(0, k, size=25))
    pieces = [fast.update(dt[a:b], m[a:b], valid[a:b]) for a, b in zip(np.r_[0, cuts], np.r_[cuts, k])]
    got = np.concatenate(pieces)
    assert got.shape == reference.shape
    assert np.max(np.abs(got - reference)) < 1e-12 * max(1.0, np.max(np.abs(reference)))
    assert np.any(reference != 0)


def test_steady_path_is_used_and_agrees_over_long_runs() -> None:
    rng = np.random.default_rng(3)
    k = 20_000
    dt, m = _ticks(rng, k, 0.02, jitter=False)
    valid = _valid(rng, k, "bursts")
    valid[k // 2 :] = True  # a long valid run: P reaches its fixed point
    settings = RatesSettings()
    reference = FilterpyRateEstimator(settings).update(dt, m, valid)
    fast = RateEstimator(settings)
    got = fast.update(dt, m, valid)
    assert fast.steady_ticks > k // 2  # most ticks took the fixed-point (lfilter) path
    np.testing.assert_allclose(got, reference, rtol=0, atol=1e-12)


def test_reset_restarts_on_the_next_valid_tick() -> None:
    rng = np.random.default_rng(5)
    dt, m = _ticks(rng, 200, 0.02, jitter=False)
    valid = np.ones(200, dtype=bool)
    fast, reference = RateEstimator(RatesSettings()), FilterpyRateEstimator(RatesSettings())
    for est in (fast, reference):
        est.update(dt[:100], m[:100], valid[:100])
        est.reset()
    got = fast.update(dt[100:], m[100:], valid[100:])
    np.testing.assert_allclose(got, reference.update(dt[100:], m[100:], valid[100:]), rtol=0, atol=1e-12)


def test_block_rates_are_perpendicular_rate_bit_for_bit() -> None:
    from tiltlink.rates import _rates
    from tiltlink.tilt import perpendicular_rate, tilt_to_frd

    rng = np.random.default_rng(11)
    m, dm = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    m[0] = 0.0
    np.testing.assert_array_equal(_rates(m, dm), tilt_to_frd(perpendicular_rate(m, dm)))


def test_row_layout_rates_are_the_same_bits() -> None:
    """_rates_rows (the block path's (3, K) layout) gives _rates's bits, NaNs and signed zeros included."""
    from tiltlink.rates import _rates, _rates_rows

    rng = np.random.default_rng(12)
    m, dm = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    m[0], m[1, 2], dm[2, 0], m[3] = 0.0, np.nan, np.inf, -0.0
    have = rng.random(500) > 0.1
    expected = _rates(m, dm)
    expected[~have] = 0.0
    got = _rates_rows(np.ascontiguousarray(m.T), np.ascontiguousarray(dm.T), have)
    np.testing.assert_array_equal(got.view(np.int64), expected.view(np.int64))


@pytest.mark.parametrize("pattern", ["random", "bursts"])
def test_cached_covariances_and_gains_are_the_bits_computed_afresh(pattern: str) -> None:
    """Covariances and gains come from caches after the first reject run: the bits are those of a cold estimator.

    Each block is run through a warm estimator and through a copy of it with its caches emptied just before,
    so every tick taken from a cache is compared with the same tick computed without.
    """
    rng = np.random.default_rng(5)
    k = 4000
    dt, m = _ticks(rng, k, 0.02, jitter=False)
    valid = _valid(rng, k, pattern)
    settings = RatesSettings()
    warm = RateEstimator(settings)
    for start in range(0, k, 500):
        cold = copy.deepcopy(warm)
        cold._schedules, cold._predictions = {}, {}  # (the fixed point per dt is state: kept)
        stop = start + 500
        expected = cold.update(dt[start:stop], m[start:stop], valid[start:stop])
        np.testing.assert_array_equal(warm.update(dt[start:stop], m[start:stop], valid[start:stop]), expected)
    assert len(warm._predictions) < (~valid).sum()  # reject runs shared cached covariances


@pytest.mark.parametrize("pattern", ["all", "bursts"])
def test_one_tick_blocks_give_the_bits_of_one_block(pattern: str) -> None:
    """Streaming hands over a tick per block: that path (plain floats inside a steady run) is bit-identical."""
    rng = np.random.default_rng(11)
    k = 3000
    dt, m = _ticks(rng, k, 0.02, jitter=False)
    dt[700::900] += 3e-4  # a few ticks at another interval: the steady run ends and is found again
    valid = _valid(rng, k, pattern)
    settings = RatesSettings()
    whole = RateEstimator(settings).update(dt, m, valid)
    one_by_one = RateEstimator(settings)
    ticks = [one_by_one.update(dt[i : i + 1], m[i : i + 1], valid[i : i + 1]) for i in range(k)]
    assert one_by_one.steady_ticks > k // 3
    np.testing.assert_array_equal(np.vstack(ticks), whole)
