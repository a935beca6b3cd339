"""tiltlink.kernels gives scipy.signal's results bit for bit, and the pipeline starts without importing scipy.signal."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from scipy import signal

from tiltlink import kernels
from tiltlink.config import RatesSettings
from tiltlink.rates import axis_q

RATES_HZ = (50.0, 100.0, 400.0, 1000.0, 3200.0, 8000.0)


@pytest.mark.parametrize("order", range(1, 9))
def test_butter_design_is_scipys_bit_for_bit(order: int) -> None:
    designs = 0
    for fs in RATES_HZ:
        for fc in [*np.geomspace(0.05, 0.49 * fs, 40).tolist(), 1.0, 2.0, 5.0, 10.0, 20.0]:
            if fc >= fs / 2:
                continue
            ours = kernels.butter_lowpass_sos(order, fc, fs)
            theirs = signal.butter(order, fc, btype="low", output="sos", fs=fs)
            assert np.array_equal(ours, theirs), (order, fs, fc)
            assert np.array_equal(kernels.sosfilt_zi(ours), signal.sosfilt_zi(theirs)), (order, fs, fc)
            designs += 1
    assert designs > 250


def test_butter_refuses_a_cutoff_outside_nyquist() -> None:
    with pytest.raises(ValueError, match="cutoff"):
        kernels.butter_lowpass_sos(2, 200.0, 400.0)


def test_lfilter_zi_is_scipys() -> None:
    rng = np.random.default_rng(3)
    for n in (2, 3, 5):
        b = rng.normal(size=n)
        a = np.concatenate([[1.5], 0.1 * rng.normal(size=n - 1)])
        assert np.array_equal(kernels.lfilter_zi(b, a), signal.lfilter_zi(b, a))
    assert np.array_equal(kernels.lfilter_zi([0.2], [1.0, -0.8]), signal.lfilter_zi([0.2], [1.0, -0.8]))


def test_compiled_loops_are_scipys_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    x = rng.normal(size=(5000, 3))
    sos = kernels.butter_lowpass_sos(4, 7.0, 400.0)
    zi = rng.normal(size=(sos.shape[0], 2, 3))
    y_ref, zf_ref = signal.sosfilt(sos, x, axis=0, zi=zi)
    rows = np.ascontiguousarray(x.T)
    z = np.ascontiguousarray(zi.transpose(2, 0, 1))
    kernels.sosfilt_inplace(sos, rows, z)
    assert np.array_equal(rows.T, y_ref)
    assert np.array_equal(z.transpose(1, 2, 0), zf_ref)

    b, a = np.array([0.1]), np.array([1.0, -0.9])
    zi1 = rng.normal(size=(1, 3))
    y_ref, zf_ref = signal.lfilter(b, a, x, axis=0, zi=zi1)
    y, zf = kernels.lfilter(b, a, x, 0, zi1)
    assert np.array_equal(y, y_ref) and np.array_equal(zf, zf_ref)
    den = np.array([1.0, -1.7, 0.72])
    zi2 = rng.normal(size=(3, 2))
    y_ref, zf_ref = signal.lfilter([1.0], den, x.T, axis=-1, zi=zi2)
    y, zf = kernels.lfilter(np.array([1.0]), den, np.ascontiguousarray(x.T), -1, zi2)
    assert np.array_equal(y, y_ref) and np.array_equal(zf, zf_ref)


def test_rate_model_q_is_filterpys_bit_for_bit() -> None:
    settings = RatesSettings()
    for dt in (0.02, 0.0025, 1 / 3, 0.1, 1e-4):
        q = Q_discrete_white_noise(dim=2, dt=dt, var=settings.process_noise**2)
        assert axis_q(settings, dt) == (q[0, 0], q[0, 1], q[1, 1])


def test_pipeline_and_replay_start_without_scipy_signal_or_filterpy(tmp_path) -> None:
    """The ~1 s imports stay out of start-up: the fixed low-pass path uses only the two compiled extensions."""
    code = (
        "import sys, tiltlink.app.replay, tiltlink.pipeline\n"
        "from tiltlink.config import Config\n"
        "from tiltlink.pipeline import Pipeline\n"
        "Pipeline(Config(), 400.0)\n"
        "print(sorted(m for m in sys.modules if m in ('scipy.signal', 'scipy.stats', 'filterpy')))\n"
    )
    # (Not from the repository: `python -c` puts its working directory first on sys.path, and the repository's
    # tiltlink/ folder has no drivers/ in it; the installed package has.)
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=tmp_path).stdout
    assert out.strip() == "[]"


def test_without_the_extensions_the_public_scipy_signal_gives_the_same_ticks(monkeypatch) -> None:
    """Should a scipy release move the compiled modules, the fallback (scipy.signal itself) gives the same bits."""
    from tiltlink.drivers.sim import SimSensor

    from tiltlink.config import Config
    from tiltlink.pipeline import Pipeline

    config = Config()
    sim = SimSensor(config.sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    block = sim.samples(0, 40_000)
    direct = Pipeline(config, sim.sample_rate_hz).process(block).ticks
    monkeypatch.setattr(kernels, "_sosfilt_loop", None)
    monkeypatch.setattr(kernels, "_linear_filter", None)
    fallback = Pipeline(config, sim.sample_rate_hz).process(block).ticks
    for name in ("m_tilt", "rate_frd_rad_s", "quaternion", "valid"):
        np.testing.assert_array_equal(getattr(fallback, name), getattr(direct, name), name)
