"""The low-pass: the kernel's biquad cascade is sosfilt, starts settled; the design's response and delay."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal
from tiltlink.core._kernel import ffi, lib

from tiltlink.config import FilterSettings
from tiltlink.core.design import butterworth_sos, group_delay_dc_s, group_delay_dc_sos_s


def _cascade(sos: np.ndarray) -> object:
    from tiltlink.core.pipeline import _cascade_settings

    cascade = ffi.new("tl_cascade *")
    cascade.settings = _cascade_settings(sos)[0]
    lib.tl_cascade_reset(cascade)
    return cascade


def _run(cascade: object, x: np.ndarray) -> np.ndarray:
    """The kernel's cascade (filters.c tl_cascade_step) sample by sample."""
    y = np.empty_like(x)
    for j, row in enumerate(np.ascontiguousarray(x, dtype=np.float64)):
        out = ffi.new("double[3]")
        lib.tl_cascade_step(cascade, ffi.from_buffer("double[]", row), out)
        y[j] = list(out)
    return y


@pytest.mark.parametrize("order", [1, 2, 3, 4, 7])
def test_kernel_cascade_is_sosfilt_started_settled_bit_for_bit(order):
    settings = FilterSettings(cutoff_hz=4.0, order=order)
    x = np.random.default_rng(order).normal(size=(1500, 3)) + [0.1, -0.2, 1.0]
    sos = butterworth_sos(settings, 400.0)
    expected, _ = signal.sosfilt(sos, x, axis=0, zi=signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :])
    got = _run(_cascade(sos), x)
    np.testing.assert_array_equal(got.view(np.uint64), expected.view(np.uint64))


def test_starts_settled_on_the_first_sample():
    constant = np.tile([0.3, -0.4, 0.866], (200, 1))
    y = _run(_cascade(butterworth_sos(FilterSettings(), 400.0)), constant)
    np.testing.assert_allclose(y, constant, atol=1e-12)


def test_reset_forgets_the_state():
    cascade = _cascade(butterworth_sos(FilterSettings(), 400.0))
    _run(cascade, np.zeros((100, 3)))
    lib.tl_cascade_reset(cascade)
    np.testing.assert_allclose(_run(cascade, np.ones((5, 3))), 1.0, atol=1e-12)


def test_response_is_the_designed_butterworth():
    settings = FilterSettings(cutoff_hz=5.0, order=2)
    sos = butterworth_sos(settings, 400.0)
    w, h = signal.sosfreqz(sos, worN=[5.0, 80.0], fs=400.0)
    assert abs(h[0]) == pytest.approx(1 / np.sqrt(2), rel=1e-6)  # -3 dB at the cutoff
    assert abs(h[1]) < 0.005  # a motor line at 80 Hz is attenuated > 46 dB
    # Group delay at DC of a 2nd-order Butterworth is sqrt(2) / (2 pi fc).
    assert group_delay_dc_s(settings, 400.0) == pytest.approx(np.sqrt(2) / (2 * np.pi * 5.0), rel=0.02)


def _step_delay_s(sos: np.ndarray, sample_rate_hz: float, seconds: float) -> float:
    """Numerical group delay at DC from the step response: sum_n (1 - s[n]) = sum_n n h[n] (unit DC gain)."""
    step = signal.sosfilt(sos, np.ones(int(seconds * sample_rate_hz)))
    assert step[-1] == pytest.approx(1.0, abs=1e-9)  # settled: the tail adds nothing
    return float(np.sum(1.0 - step)) / sample_rate_hz


def test_group_delay_at_dc_matches_the_analytic_butterworth_value():
    # An analog Butterworth of order n has tau(0) = 1 / (2 pi fc sin(pi / 2n)); for n = 2: sqrt(2) / (2 pi fc).
    # The bilinear transform keeps it to well under 0.1 % this far below Nyquist.
    settings = FilterSettings(cutoff_hz=5.0, order=2)
    assert group_delay_dc_s(settings, 1000.0) == pytest.approx(np.sqrt(2) / (2 * np.pi * 5.0), rel=1e-3)


@pytest.mark.parametrize("order, cutoff_hz, rate_hz", [(8, 2.0, 1000.0), (6, 2.0, 3200.0), (8, 3.0, 400.0)])
def test_group_delay_at_dc_is_right_at_high_order_and_low_cutoff(order, cutoff_hz, rate_hz):
    # Through sos2tf this gave -25.6 ms for order 8 at 2 Hz on 1 kHz; summed per section it is right.
    settings = FilterSettings(cutoff_hz=cutoff_hz, order=order)
    sos = butterworth_sos(settings, rate_hz)
    delay_s = group_delay_dc_s(settings, rate_hz)
    assert delay_s > 0
    assert delay_s == group_delay_dc_sos_s(sos, rate_hz)
    assert delay_s == pytest.approx(_step_delay_s(sos, rate_hz, seconds=30.0), rel=1e-6)
    analog_s = 1.0 / (2 * np.pi * cutoff_hz * np.sin(np.pi / (2 * order)))
    assert delay_s == pytest.approx(analog_s, rel=2e-3)
