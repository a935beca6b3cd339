"""Streaming filters at the sensor rate. Each: frozen settings in, explicit state, process(block).

``LowPass`` is SPEC §6's vibration filter: a Butterworth low-pass in second-order sections,
per axis, that carries its state from block to block, so a block gives exactly what its samples
one by one would, and that starts settled on the first sample it sees (no start-up transient).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from reference import kernels
from tiltlink.config import FilterSettings


def butterworth_sos(settings: FilterSettings, sample_rate_hz: float) -> np.ndarray:
    """Second-order sections of the digital Butterworth low-pass (scipy.signal.butter's, same bits)."""
    return kernels.butter_lowpass_sos(settings.order, settings.cutoff_hz, sample_rate_hz)


def group_delay_dc_s(settings: FilterSettings, sample_rate_hz: float) -> float:
    """Group delay of the low-pass at DC, seconds: the lag a slow rotation sees."""
    return group_delay_dc_sos_s(butterworth_sos(settings, sample_rate_hz), sample_rate_hz)


def group_delay_dc_sos_s(sos: ArrayLike, sample_rate_hz: float) -> float:
    """Group delay at DC of a filter in second-order sections, seconds, summed over the sections.

    For a polynomial P(z^-1) = sum_k p_k z^-k the group delay at DC is sum_k k p_k / sum_k p_k
    samples (the derivative of the phase at w = 0); a section B/A delays by that of B minus that
    of A, and a cascade by the sum of its sections. Working per section keeps the precision that
    multiplying the sections out (sos2tf) loses at high order and low cutoff: order 8 at 2 Hz on
    1 kHz gave -25.6 ms that way.
    """
    sos = np.asarray(sos, dtype=np.float64).reshape(-1, 6)
    k = np.arange(3)
    b, a = sos[:, :3], sos[:, 3:]
    samples = (b @ k) / b.sum(axis=1) - (a @ k) / a.sum(axis=1)
    return float(samples.sum()) / float(sample_rate_hz)


class LowPass:
    """Butterworth low-pass over the rows of (N, channels) blocks, streaming."""

    def __init__(self, settings: FilterSettings, sample_rate_hz: float, channels: int = 3) -> None:
        self.settings = settings
        self.sample_rate_hz = float(sample_rate_hz)
        self.channels = channels
        self._sos = butterworth_sos(settings, sample_rate_hz)
        self._sos_list = self._sos.tolist()
        self._zi_unit = kernels.sosfilt_zi(self._sos)  # (sections, 2): state of a settled unit step
        # The state once started, (channels, sections, 2): an array (sosfilt's layout), or the same as
        # nested lists of floats after process_samples (the streaming path), converted when needed.
        self._state: np.ndarray | list | None = None
        self._last_y: np.ndarray | list | None = None  # (channels,) the last output, for retune()

    def _state_array(self) -> np.ndarray:
        """The started state as the (channels, sections, 2) array sosfilt updates (from the floats if those hold it)."""
        if isinstance(self._state, list):
            self._state = np.array(self._state, dtype=np.float64)
        return self._state

    @property
    def _zi(self) -> np.ndarray | None:
        """The state as (sections, 2, channels), or None before the first sample."""
        return None if self._state is None else self._state_array().transpose(1, 2, 0)

    @_zi.setter
    def _zi(self, zi: np.ndarray | None) -> None:
        self._state = None if zi is None else np.ascontiguousarray(np.asarray(zi, dtype=np.float64).transpose(2, 0, 1))

    def reset(self) -> None:
        """Forget the state; the next sample starts the filter settled again."""
        self._state = None

    def process(self, block: ArrayLike) -> np.ndarray:
        """Filters a block (N, channels) and returns it filtered; the state carries to the next call."""
        x = np.asarray(block, dtype=np.float64).reshape(-1, self.channels)
        if x.shape[0] == 0:
            return x.copy()
        return self.process_rows(np.array(x.T, dtype=np.float64, order="C")).T

    def process_rows(self, rows: np.ndarray) -> np.ndarray:
        """The same filter on a C-contiguous float64 (channels, N) block, filtered in place and returned.

        What signal.sosfilt(axis=0) does for float64: channels as C-contiguous rows, state
        (channels, sections, 2); ~40 us less per call at streaming block sizes than the public function.
        """
        if rows.shape[1] == 0:
            return rows
        if self._state is None:
            self._zi = self._zi_unit[:, :, None] * rows[:, 0][None, None, :]
        kernels.sosfilt_inplace(self._sos, rows, self._state_array())  # updated in place
        self._last_y = rows[:, -1].copy()
        return rows

    def process_samples(self, samples: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
        """process_rows on a few samples as plain floats, for three channels: the same bits.

        sosfilt's loop written out (per section: y = b0 x + z0; z0 = b1 x - a1 y + z1;
        z1 = b2 x - a2 y), with the state kept as floats between calls. numpy costs microseconds a
        call, and more after the loop has slept (cold caches): at streaming block sizes (tens of
        samples) this is several times cheaper than one sosfilt call with its conversions.
        """
        if not samples:
            return []
        if self._state is None:
            first = samples[0]
            unit = self._zi_unit.tolist()
            self._state = [[[z0 * first[c], z1 * first[c]] for z0, z1 in unit] for c in range(3)]
        elif not isinstance(self._state, list):
            self._state = self._state.tolist()
        columns = []
        for c, state in enumerate(self._state):
            x = [sample[c] for sample in samples]
            for (b0, b1, b2, _, a1, a2), section in zip(self._sos_list, state):
                z0, z1 = section
                y = []
                for v in x:
                    out = b0 * v + z0
                    z0 = b1 * v - a1 * out + z1
                    z1 = b2 * v - a2 * out
                    y.append(out)
                section[0], section[1] = z0, z1
                x = y
            columns.append(x)
        filtered = list(zip(*columns))
        self._last_y = list(filtered[-1])
        return filtered

    def retune(self, settings: FilterSettings) -> None:
        """New cutoff or order at run time, without a jump: the new filter starts settled on the last output.

        The output stays continuous (the next sample moves from the last output as a settled filter
        would), and the new filter's own response follows from there.
        """
        self.settings = settings
        self._sos = butterworth_sos(settings, self.sample_rate_hz)
        self._sos_list = self._sos.tolist()
        self._zi_unit = kernels.sosfilt_zi(self._sos)
        if self._state is not None and self._last_y is not None:
            self._zi = self._zi_unit[:, :, None] * np.asarray(self._last_y, dtype=np.float64)[None, None, :]

    @property
    def last_output(self) -> np.ndarray | None:
        """The last output row (channels,), None before any sample."""
        return None if self._last_y is None else np.array(self._last_y, dtype=np.float64)

    def start_settled(self, value: ArrayLike) -> None:
        """Starts (or restarts) the filter settled on ``value``: as if it had seen that value forever."""
        v = np.asarray(value, dtype=np.float64).reshape(self.channels)
        self._zi = self._zi_unit[:, :, None] * v[None, None, :]
        self._last_y = v.copy()

    def transform_state(self, matrix: ArrayLike) -> None:
        """Applies a linear map to the channels of the state (e.g. a new mount trim: R_new @ R_old.T).

        The filter is linear and the same on every channel, so this equals having filtered the mapped input.
        """
        a = np.asarray(matrix, dtype=np.float64)
        if self._zi is not None:
            self._zi = self._zi @ a.T
        if self._last_y is not None:
            self._last_y = a @ self._last_y

    def step(self, sample: ArrayLike) -> np.ndarray:
        """One sample (channels,): the same as a one-row block."""
        return self.process(np.asarray(sample, dtype=np.float64).reshape(1, self.channels))[0]


def _sosfilt_rows(sos: np.ndarray, x: np.ndarray, zi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """signal.sosfilt(sos, x, axis=0, zi=zi) for float64 (N, channels) x and (sections, 2, channels) zi."""
    rows = np.array(x.T, dtype=np.float64, order="C")
    z = np.ascontiguousarray(zi.transpose(2, 0, 1))
    kernels.sosfilt_inplace(np.ascontiguousarray(sos, dtype=np.float64), rows, z)
    return rows.T, z.transpose(1, 2, 0)


class VaryingSos:
    """A cascade of second-order sections whose coefficients change at run time, streaming, per channel.

    Between changes it is scipy's sosfilt (transposed direct form II, state carried across blocks).
    At a change (``set_sos``) the new coefficients continue from the same past: each section's last
    two inputs and outputs (the direct-form-I history, recovered from the DF2T state and the
    cascade's last two inputs) are kept, and the new DF2T state is the one those samples give
    under the new coefficients. So a change never makes the output jump: for a constant input
    through unit-DC-gain sections the output stays exactly where it was, and for any input the next
    output differs only by the change of coefficients times the recent signal (as in ArduPilot's
    direct-form-I notch). The cascade starts settled on its first sample, like ``LowPass``.

    Sections with a2 = 0 are first-order ones or plain gains (the identity (1, 0, 0, 1, 0, 0) of a
    disabled notch); changes keep the number of sections.
    """

    def __init__(self, sos: ArrayLike, channels: int = 3) -> None:
        self.channels = channels
        self._sos = np.array(sos, dtype=np.float64).reshape(-1, 6)
        self._zi: np.ndarray | None = None  # (sections, 2, channels)
        self._x_hist: np.ndarray | None = None  # (2, channels): the cascade's inputs x[n-1], x[n]

    @property
    def sos(self) -> np.ndarray:
        return self._sos

    @property
    def started(self) -> bool:
        return self._zi is not None

    def reset(self) -> None:
        self._zi = None
        self._x_hist = None

    def process(self, block: ArrayLike) -> np.ndarray:
        x = np.asarray(block, dtype=np.float64).reshape(-1, self.channels)
        n = x.shape[0]
        if n == 0:
            return x.copy()
        if self._zi is None:
            self._zi = kernels.sosfilt_zi(self._sos)[:, :, None] * x[0][None, None, :]
            self._x_hist = np.vstack([x[0], x[0]])
        y, self._zi = _sosfilt_rows(self._sos, x, self._zi)
        self._x_hist = np.vstack([self._x_hist, x[-2:]])[-2:]
        return y

    def start_settled(self, value: ArrayLike) -> None:
        """Starts settled on ``value`` (channels,): as if that input had been there forever."""
        v = np.asarray(value, dtype=np.float64).reshape(self.channels)
        self._zi = kernels.sosfilt_zi(self._sos)[:, :, None] * v[None, None, :]
        self._x_hist = np.vstack([v, v])

    def set_sos(self, sos: ArrayLike) -> None:
        """New coefficients from the next sample on, continuing the same input/output history."""
        new = np.asarray(sos, dtype=np.float64).reshape(-1, 6)
        if new.shape != self._sos.shape:
            raise ValueError(f"VaryingSos: {new.shape[0]} sections given for {self._sos.shape[0]}")
        if self._zi is not None:
            self._zi = _carry_state(self._sos, new, self._zi, self._x_hist)
        self._sos = new.copy()

    def transform_state(self, matrix: ArrayLike) -> None:
        """A linear map of the channels (the same filter on each channel: equal to filtering the mapped input)."""
        a = np.asarray(matrix, dtype=np.float64)
        if self._zi is not None:
            self._zi = self._zi @ a.T
            self._x_hist = self._x_hist @ a.T

    def group_delay_dc_s(self, sample_rate_hz: float) -> float:
        return group_delay_dc_sos_s(self._sos, sample_rate_hz)


def _carry_state(old: np.ndarray, new: np.ndarray, zi: np.ndarray, x_hist: np.ndarray) -> np.ndarray:
    """DF2T state under ``new`` for the direct-form-I history the ``old`` state and inputs imply.

    Per section (a0 = 1), after sample n: z2 = b2 u[n] - a2 y[n], z1 = b1 u[n] + b2 u[n-1] - a1 y[n] - a2 y[n-1],
    solved forward for y[n], y[n-1] from the section input u (the cascade input, then each section's
    output): divisions by a2, which is near 1 for the low-pass and notch sections used here.
    """
    # Plain floats: a handful of sections and channels, where numpy's per-call cost would dominate.
    old_c, new_c = old.tolist(), new.tolist()
    z_all = zi.transpose(2, 0, 1).tolist()  # [channel][section][2]
    out = []
    for c, (u_prev, u_now) in enumerate(x_hist.T.tolist()):
        z_c = z_all[c]
        new_z = []
        for (b0, b1, b2, _a0, a1, a2), (_nb0, nb1, nb2, _na0, na1, na2), (z1, z2) in zip(old_c, new_c, z_c):
            if a2 != 0.0:
                y_now = (b2 * u_now - z2) / a2
                y_prev = (b1 * u_now + b2 * u_prev - a1 * y_now - z1) / a2
            elif a1 != 0.0:  # first order: y[n] from z1; y[n-1] only meets a2, which is 0 here too
                y_now = (b1 * u_now - z1) / a1
                y_prev = y_now
            else:  # a gain (the identity of a disabled notch): y = b0 u
                y_now, y_prev = b0 * u_now, b0 * u_prev
            new_z.append((nb1 * u_now + nb2 * u_prev - na1 * y_now - na2 * y_prev, nb2 * u_now - na2 * y_now))
            u_prev, u_now = y_prev, y_now
        out.append(new_z)
    return np.array(out, dtype=np.float64).transpose(1, 2, 0)
