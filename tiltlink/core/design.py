"""Filter design for the kernel's biquad cascades: Butterworth, ArduPilot's notch, settled states, group delay.

Closed-form designs on numpy only: ``import scipy.signal`` costs ~1 s on a quiet machine (3.5-6 s
measured here under load), more than a whole ``tiltlink replay`` of 1 M samples should take. The
Butterworth design is scipy's own code for this one case (butter -> zpk2sos), so the coefficients
are scipy's bits; tests/test_design.py compares every function with ``scipy.signal``.

Butterworth design adapted from scipy.signal._filter_design and _signaltools (BSD-3-Clause,
Copyright (c) 2001-2002 Enthought, Inc., 2003-2024 SciPy Developers).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.config import FilterSettings

IDENTITY_SECTION = np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])  # a disabled notch


def butterworth_sos(settings: FilterSettings, sample_rate_hz: float) -> np.ndarray:
    """Second-order sections of the low-pass of ``settings`` (cutoff_hz, order) at sample_rate_hz."""
    return butter_lowpass_sos(settings.order, settings.cutoff_hz, sample_rate_hz)


def group_delay_dc_s(settings: FilterSettings, sample_rate_hz: float) -> float:
    """Group delay of the low-pass at DC, seconds: the lag a slow rotation sees."""
    return group_delay_dc_sos_s(butterworth_sos(settings, sample_rate_hz), sample_rate_hz)


def longest_delay_s(settings: FilterSettings, sample_rate_hz: float) -> float:
    """The low-pass's delay at its lowest cutoff (the adaptive floor): how long a clipped sample lingers."""
    f = settings
    lowest = min(f.cutoff_hz, f.cutoff_floor_hz) if f.adaptive_cutoff else f.cutoff_hz
    return group_delay_dc_s(dataclasses.replace(f, cutoff_hz=lowest), sample_rate_hz)


def group_delay_dc_sos_s(sos: ArrayLike, sample_rate_hz: float) -> float:
    """Group delay at DC of a filter in second-order sections, seconds, summed over the sections.

    For a polynomial P(z^-1) = sum_k p_k z^-k the group delay at DC is sum_k k p_k / sum_k p_k
    samples (the derivative of the phase at w = 0); a section B/A delays by that of B minus that
    of A, and a cascade by the sum of its sections. Working per section keeps the precision that
    multiplying the sections out (sos2tf) loses at high order and low cutoff.
    """
    sos = np.asarray(sos, dtype=np.float64).reshape(-1, 6)
    k = np.arange(3)
    b, a = sos[:, :3], sos[:, 3:]
    samples = (b @ k) / b.sum(axis=1) - (a @ k) / a.sum(axis=1)
    return float(samples.sum()) / float(sample_rate_hz)


def notch_sos(
    freq_hz: ArrayLike, bandwidth_ratio: float, attenuation_db: float, sample_rate_hz: float, min_hz: float = 0.0
) -> np.ndarray:
    """(K, 6) sections of ArduPilot's notch (NotchFilter::calculate, Q = 1 / bandwidth_ratio) at each frequency.

    b = (1 + alpha A^2, -2 cos w0, 1 - alpha A^2), a = (1 + alpha, -2 cos w0, 1 - alpha), over 1 + alpha;
    alpha = sin(w0) / 2Q, A = 10^(-attenuation_dB / 40). Identity where off: NaN, <= min_hz, or
    within 2 % of Nyquist (where the notch would cut the band edge only).
    """
    f = np.atleast_1d(np.asarray(freq_hz, dtype=np.float64))
    on = np.isfinite(f) & (f > min_hz) & (f < 0.49 * sample_rate_hz)
    w0 = 2 * np.pi * np.where(on, f, 0.25 * sample_rate_hz) / sample_rate_hz
    alpha = np.sin(w0) * bandwidth_ratio / 2.0
    a_sq = 10.0 ** (-attenuation_db / 20.0)  # A^2
    c = -2.0 * np.cos(w0)
    a0 = 1.0 + alpha
    sos = np.column_stack(
        [(1 + alpha * a_sq) / a0, c / a0, (1 - alpha * a_sq) / a0, np.ones_like(f), c / a0, (1 - alpha) / a0]
    )
    sos[~on] = IDENTITY_SECTION
    return sos


def first_order_alpha(cutoff_hz: float, sample_rate_hz: float) -> float:
    """ArduPilot's LowPassFilter gain: alpha = dt / (dt + 1 / (2 pi fc)); y += alpha (x - y)."""
    dt = 1.0 / sample_rate_hz
    return dt / (dt + 1.0 / (2 * math.pi * cutoff_hz))


def butter_lowpass_sos(order: int, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """``scipy.signal.butter(order, cutoff_hz, btype="low", output="sos", fs=sample_rate_hz)``, the same bits.

    The last 64 designs are kept (a copy is returned): one is ~1 ms of Python, and a run's
    parameter sets (a GCS toggling TILT_LPF_HZ, issue 16) and the tracked filter ask for the
    same few again and again.
    """
    return _butter_lowpass_design(int(order), float(cutoff_hz), float(sample_rate_hz)).copy()


@functools.lru_cache(maxsize=64)
def _butter_lowpass_design(order: int, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    if not 0 < cutoff_hz < sample_rate_hz / 2:
        raise ValueError(f"cutoff {cutoff_hz} Hz must be in (0, {sample_rate_hz / 2}) Hz")
    wn = np.asarray(cutoff_hz, dtype=np.float64) / (float(sample_rate_hz) / 2)
    fs = 2.0
    warped = float(2 * fs * np.tan(np.pi * wn / fs))
    # buttap: the analog prototype
    m = np.arange(-order + 1, order, 2, dtype=np.float64)
    p = -np.exp(1j * np.pi * m / (2 * order))
    z = np.asarray([], dtype=np.float64)
    # lp2lp_zpk
    degree = p.shape[0] - z.shape[0]
    z, p, k = warped * z, warped * p, 1.0 * warped**degree
    # bilinear_zpk
    fs2 = 2.0 * fs
    z_z = (fs2 + z) / (fs2 - z)
    p_z = (fs2 + p) / (fs2 - p)
    z_z = np.concatenate((z_z, -np.ones(degree)))
    k_z = k * np.real(np.prod(fs2 - z) / np.prod(fs2 - p))
    sos = _zpk2sos_nearest(z_z, p_z, k_z)
    sos.flags.writeable = False  # kept: never changed in place
    return sos


def _zpk2sos_nearest(z: np.ndarray, p: np.ndarray, k: float) -> np.ndarray:
    """scipy.signal.zpk2sos(z, p, k) for a digital filter (pairing "nearest")."""
    p = np.concatenate((p, np.zeros(max(len(z) - len(p), 0))))
    z = np.concatenate((z, np.zeros(max(len(p) - len(z), 0))))
    n_sections = (max(len(p), len(z)) + 1) // 2
    if len(p) % 2 == 1:
        p = np.concatenate((p, [0.0]))
        z = np.concatenate((z, [0.0]))
    z = np.concatenate(_cplxreal(z))
    p = np.concatenate(_cplxreal(p))
    k = np.asarray(k).real

    def idx_worst(v: np.ndarray) -> int:
        return int(np.argmin(np.abs(1 - np.abs(v))))

    sos = np.zeros((n_sections, 6))
    for si in range(n_sections - 1, -1, -1):
        p1_idx = idx_worst(p)
        p1 = p[p1_idx]
        p = np.delete(p, p1_idx)
        if np.isreal(p1) and np.isreal(p).sum() == 0:
            z1_idx = _nearest_idx(z, p1, "real")
            z1 = z[z1_idx]
            z = np.delete(z, z1_idx)
            sos[si] = _single_zpksos([z1, 0], [p1, 0], 1)
        elif len(p) + 1 == len(z) and not np.isreal(p1) and np.isreal(p).sum() == 1 and np.isreal(z).sum() == 1:
            z1_idx = _nearest_idx(z, p1, "complex")
            z1 = z[z1_idx]
            z = np.delete(z, z1_idx)
            sos[si] = _single_zpksos([z1, z1.conj()], [p1, p1.conj()], 1)
        else:
            if np.isreal(p1):
                prealidx = np.flatnonzero(np.isreal(p))
                p2_idx = prealidx[idx_worst(p[prealidx])]
                p2 = p[p2_idx]
                p = np.delete(p, p2_idx)
            else:
                p2 = p1.conj()
            if len(z) > 0:
                z1_idx = _nearest_idx(z, p1, "any")
                z1 = z[z1_idx]
                z = np.delete(z, z1_idx)
                if not np.isreal(z1):
                    sos[si] = _single_zpksos([z1, z1.conj()], [p1, p2], 1)
                elif len(z) > 0:
                    z2_idx = _nearest_idx(z, p1, "real")
                    z2 = z[z2_idx]
                    z = np.delete(z, z2_idx)
                    sos[si] = _single_zpksos([z1, z2], [p1, p2], 1)
                else:
                    sos[si] = _single_zpksos([z1], [p1, p2], 1)
            else:
                sos[si] = _single_zpksos([], [p1, p2], 1)
    sos[0][:3] *= k
    return sos


def _poly(zeros: list | np.ndarray) -> np.ndarray:
    """scipy.signal._polyutils.poly: the monic polynomial with these roots, real when they pair up."""
    roots = np.atleast_1d(np.asarray(zeros))
    if roots.shape[0] == 0:
        return np.asarray(1.0, dtype=np.real(roots).dtype)
    a = np.ones((1,), dtype=roots.dtype)
    one = np.ones_like(roots[0])
    for zero in roots:
        a = np.convolve(a, np.stack((one, -zero)), mode="full")
    if np.iscomplexobj(a):
        c = np.asarray(roots, dtype=np.complex128)
        if np.all(np.sort(np.imag(c)) == np.sort(np.imag(np.conj(c)))):
            a = np.real(a).copy()
    return a


def _single_zpksos(z: list, p: list, k: float) -> np.ndarray:
    """One second-order section from up to two zeros and poles (scipy's zpk2tf, then padded)."""
    sos = np.zeros(6)
    z_arr, p_arr = np.asarray(z), np.asarray(p)
    kk = np.asarray(k, dtype=np.result_type(np.real(z_arr), np.real(p_arr), k))
    if kk.dtype.kind in "iu":
        kk = kk.astype(np.float64)
    b = np.multiply(np.atleast_1d(kk), _poly(z_arr))
    a = np.atleast_1d(_poly(p_arr))
    sos[3 - len(b) : 3] = b
    sos[6 - len(a) : 6] = a
    return sos


def _nearest_idx(fro: np.ndarray, to: complex, which: str) -> int:
    order = np.argsort(np.abs(fro - to))
    if which == "any":
        return int(order[0])
    mask = np.isreal(fro[order])
    if which == "complex":
        mask = ~mask
    return int(order[np.nonzero(mask)[0][0]])


def _cplxreal(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scipy.signal._filter_design._cplxreal: complex roots (one of each pair, averaged) and real roots."""
    z = np.atleast_1d(z)
    if z.size == 0:
        return z, z
    tol = 100 * np.finfo((1.0 * z).dtype).eps
    z = z[np.lexsort((abs(z.imag), z.real))]
    real_indices = abs(z.imag) <= tol * abs(z)
    zr = z[real_indices].real
    if len(zr) == len(z):
        return np.array([]), zr
    z = z[~real_indices]
    zp = z[z.imag > 0]
    zn = z[z.imag < 0]
    if len(zp) != len(zn):  # pragma: no cover - Butterworth poles always pair up
        raise ValueError("Array contains complex value with no matching conjugate.")
    same_real = np.diff(zp.real) <= tol * abs(zp[:-1])
    diffs = np.diff(np.concatenate(([0], same_real, [0])))
    run_starts = np.nonzero(diffs > 0)[0]
    run_stops = np.nonzero(diffs < 0)[0]
    for i in range(len(run_starts)):
        start = run_starts[i]
        stop = run_stops[i] + 1
        for chunk in (zp[start:stop], zn[start:stop]):
            chunk[...] = chunk[np.lexsort([abs(chunk.imag)])]
    zc = (zp + zn.conj()) / 2
    return zc, zr


def lfilter_zi(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """scipy.signal.lfilter_zi: the state of a filter settled on a unit step (same bits)."""
    b = np.atleast_1d(np.asarray(b, dtype=np.float64))
    a = np.atleast_1d(np.asarray(a, dtype=np.float64))
    while a.shape[0] > 1 and a[0] == 0.0:
        a = a[1:]
    if a[0] != 1.0:
        b = b / a[0]
        a = a / a[0]
    n = max(a.shape[0], b.shape[0])
    if a.shape[0] < n:
        a = np.concatenate((a, np.zeros(n - a.shape[0], dtype=a.dtype)))
    elif b.shape[0] < n:
        b = np.concatenate((b, np.zeros(n - b.shape[0], dtype=b.dtype)))
    companion = np.zeros((n - 1, n - 1), dtype=(1.0 * a[0]).dtype)  # scipy.linalg.companion(a)
    companion[0] = -a[1:] / (1.0 * a[0])
    companion[list(range(1, n - 1)), list(range(0, n - 2))] = 1
    i_minus_a = np.eye(n - 1) - companion.T
    rhs = b[1:] - a[1:] * b[0]
    return np.linalg.solve(i_minus_a, rhs)


def sosfilt_zi(sos: np.ndarray) -> np.ndarray:
    """scipy.signal.sosfilt_zi: (sections, 2) state of the cascade settled on a unit step (same bits)."""
    sos = np.asarray(sos, dtype=np.float64)
    zi = np.empty((sos.shape[0], 2), dtype=sos.dtype)
    scale = 1.0
    for section in range(sos.shape[0]):
        b, a = sos[section, :3], sos[section, 3:]
        zi[section, ...] = scale * lfilter_zi(b, a)
        scale *= np.sum(b) / np.sum(a)
    return zi


__all__ = [
    "IDENTITY_SECTION",
    "butter_lowpass_sos",
    "butterworth_sos",
    "first_order_alpha",
    "group_delay_dc_s",
    "group_delay_dc_sos_s",
    "lfilter_zi",
    "longest_delay_s",
    "notch_sos",
    "sosfilt_zi",
]
