"""scipy's compiled filter loops and the Butterworth design, without importing ``scipy.signal``.

``import scipy.signal`` costs about a second (its package imports scipy.stats, scipy.interpolate
and parses docstrings), which was a third of ``tiltlink replay``'s wall time on 1 M samples and
most of ``tiltlink run``'s start-up. The pipeline needs only two compiled loops from it, the
second-order-section filter (``_sosfilt``) and the direct-form-II-transposed filter behind
``lfilter`` (``_sigtools._linear_filter``), plus ``butter`` and ``sosfilt_zi`` at start. The two
extension modules are loaded here straight from their files (each imports only numpy), and the
design functions are scipy's own code for this one case, so the coefficients are the same bits
(tests/test_kernels.py compares them with ``scipy.signal`` for every order and a grid of
cutoffs). Should a scipy release move the extensions, the public ``scipy.signal`` is used.

Filter design adapted from scipy.signal._filter_design and _signaltools (BSD-3-Clause,
Copyright (c) 2001-2002 Enthought, Inc., 2003-2024 SciPy Developers).
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import os
from types import ModuleType

import numpy as np


def _extension(name: str) -> ModuleType | None:
    """scipy.signal's compiled module ``name`` loaded from its file (not through the package), or None."""
    import scipy

    folder = os.path.join(os.path.dirname(scipy.__file__), "signal")
    full = f"scipy.signal.{name}"
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = os.path.join(folder, name + suffix)
        if os.path.exists(path):
            try:
                spec = importlib.util.spec_from_file_location(full, path)
                module = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(module)
            except (ImportError, AttributeError, OSError):  # pragma: no cover - a scipy built differently
                return None
            return module
    return None  # pragma: no cover


_sosfilt_module = _extension("_sosfilt")
_sigtools_module = _extension("_sigtools")
_sosfilt_loop = getattr(_sosfilt_module, "_sosfilt", None)
_linear_filter = getattr(_sigtools_module, "_linear_filter", None)


def _signal() -> ModuleType:
    return importlib.import_module("scipy.signal")


def sosfilt_inplace(sos: np.ndarray, rows: np.ndarray, zi: np.ndarray) -> None:
    """Filters C-contiguous float64 ``rows`` (channels, N) in place; ``zi`` (channels, sections, 2) is updated.

    The loop inside ``scipy.signal.sosfilt`` (transposed direct form II per section), without its
    per-call checks and copies.
    """
    if _sosfilt_loop is not None:
        _sosfilt_loop(sos, rows, zi)
        return
    y, zf = _signal().sosfilt(sos, rows, axis=-1, zi=zi.transpose(1, 0, 2))
    rows[:] = y
    zi[:] = zf.transpose(1, 0, 2)


def lfilter(b: np.ndarray, a: np.ndarray, x: np.ndarray, axis: int, zi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``scipy.signal.lfilter(b, a, x, axis, zi)`` for float64 arrays with ``zi`` of exactly the expected shape.

    The same compiled call lfilter makes for len(a) > 1 (same bits), without its argument handling.
    """
    if _linear_filter is not None:
        return _linear_filter(b, a, x, axis, zi)
    return _signal().lfilter(b, a, x, axis=axis, zi=zi)


def butter_lowpass_sos(order: int, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """``scipy.signal.butter(order, cutoff_hz, btype="low", output="sos", fs=sample_rate_hz)``, the same bits."""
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
    return _zpk2sos_nearest(z_z, p_z, k_z)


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
