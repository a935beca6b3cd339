"""tiltlink.core.design gives scipy.signal's designs bit for bit; the pipeline starts without scipy.signal."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy import signal

from tiltlink.core import design

RATES_HZ = (50.0, 100.0, 400.0, 1000.0, 3200.0, 8000.0)


@pytest.mark.parametrize("order", range(1, 9))
def test_butter_design_is_scipys_bit_for_bit(order: int) -> None:
    designs = 0
    for fs in RATES_HZ:
        for fc in [*np.geomspace(0.05, 0.49 * fs, 40).tolist(), 1.0, 2.0, 5.0, 10.0, 20.0]:
            if fc >= fs / 2:
                continue
            ours = design.butter_lowpass_sos(order, fc, fs)
            theirs = signal.butter(order, fc, btype="low", output="sos", fs=fs)
            assert np.array_equal(ours, theirs), (order, fs, fc)
            assert np.array_equal(design.sosfilt_zi(ours), signal.sosfilt_zi(theirs)), (order, fs, fc)
            designs += 1
    assert designs > 250


def test_butter_refuses_a_cutoff_outside_nyquist() -> None:
    with pytest.raises(ValueError, match="cutoff"):
        design.butter_lowpass_sos(2, 200.0, 400.0)


def test_lfilter_zi_is_scipys() -> None:
    rng = np.random.default_rng(3)
    for n in (2, 3, 5):
        b = rng.normal(size=n)
        a = np.concatenate([[1.5], 0.1 * rng.normal(size=n - 1)])
        assert np.array_equal(design.lfilter_zi(b, a), signal.lfilter_zi(b, a))
    assert np.array_equal(design.lfilter_zi([0.2], [1.0, -0.8]), signal.lfilter_zi([0.2], [1.0, -0.8]))


def test_sosfilt_zi_and_notch_are_scipys() -> None:
    for order in (1, 2, 5, 8):
        sos = design.butter_lowpass_sos(order, 7.0, 400.0)
        assert np.array_equal(design.sosfilt_zi(sos), signal.sosfilt_zi(sos))
    # ArduPilot's notch: unit gain at DC, 40 dB down at its centre
    sos = design.notch_sos([80.0], 0.25, 40.0, 1000.0)
    _, h = signal.sosfreqz(sos, worN=[0.0, 80.0], fs=1000.0)
    assert abs(h[0]) == pytest.approx(1.0, abs=1e-12) and abs(h[1]) == pytest.approx(0.01, rel=1e-9)


def test_pipeline_and_replay_start_without_scipy_signal_or_filterpy(tmp_path) -> None:
    """The ~1 s imports stay out of start-up: the design is closed form on numpy, the loops are the kernel's."""
    code = (
        "import sys, tiltlink.app.replay, tiltlink.core.pipeline\n"
        "from tiltlink.config import Config\n"
        "from tiltlink.core.pipeline import Pipeline\n"
        "Pipeline(Config(), 400.0)\n"
        "print(sorted(m for m in sys.modules if m in ('scipy.signal', 'scipy.stats', 'filterpy')))\n"
    )
    # (Not from the repository: `python -c` puts its working directory first on sys.path, and the repository's
    # tiltlink/ folder has no drivers/ in it; the installed package has.)
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=tmp_path).stdout
    assert out.strip() == "[]"
