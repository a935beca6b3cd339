"""The tracked filter (issue 8): notches on the vibration lines found by an FFT, then an adaptive low-pass.

SPEC §6's low-pass at the sensor rate becomes, when ``[filter] notch`` or ``adaptive_cutoff`` is on:

    m_tilt -> notch bank (one notch per tracked line and harmonic) -> Butterworth low-pass -> ...

* The lines come from ``vibration.PeakTracker`` on the input (raw, normalised, mounted samples),
  one analysis every half FFT window. Each analysis's lines, strongest first, take the notch
  slot nearest in |ln f_new / f_old| (a free one when none is within a factor e^0.5), so a slot
  follows its line as it moves; a slot whose line is not seen for ``_HOLD_FRAMES`` analyses is
  switched off (an identity section). A notch is ArduPilot's (NotchFilter::calculate, with the
  bandwidth as a ratio of the centre: Q = 1 / notch_bandwidth_ratio):
  b = (1 + alpha A^2, -2 cos w0, 1 - alpha A^2), a = (1 + alpha, -2 cos w0, 1 - alpha) / (1 + alpha),
  alpha = sin(w0) / 2Q, A = 10^(-attenuation_dB / 40).
* The low-pass cutoff, with ``adaptive_cutoff``, follows the VIBE level L of the notched signal
  (what the low-pass still has to remove): fc = ceiling (L_calm / L)^(1/order), clipped to
  [floor, ceiling] and rounded to a grid of 1/8 octave (coefficients cached per grid step). For
  an order-n low-pass the residual of a line at f is about L (fc / f)^n, so this keeps the
  residual at most what it is at the calm level with the ceiling cutoff.
* Coefficients change only on the analysis grid (every half window, counted in samples), through
  ``filters.VaryingSos``, which carries each section's input/output history across a change:
  no jump in the output, and a block gives exactly what its samples one by one would.

The group delay at DC of the chain in use (notches plus low-pass) is known for every sample
(``delay_s_rows``), for lag compensation and for the report.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from reference.filters import VaryingSos, butterworth_sos, group_delay_dc_sos_s
from reference.vibration import PeakTracker, VibeLevel
from tiltlink.config import FilterSettings

_HOLD_FRAMES = 4  # a slot keeps its notch this many analyses after its line was last seen
_NEW_SLOT_COST = 0.5  # |ln f ratio| beyond which a line takes a free slot rather than an occupied one
_RETUNE_RTOL = 5e-3  # notch centres that moved less than this (relative) keep their coefficients
_GRID_PER_OCTAVE = 8
_IDENTITY = np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])


def notch_sos(
    freq_hz: ArrayLike, bandwidth_ratio: float, attenuation_db: float, sample_rate_hz: float, min_hz: float = 0.0
) -> np.ndarray:
    """(K, 6) second-order sections of ArduPilot's notch at each frequency; identity where off.

    Off: NaN, <= min_hz, or within 2 % of Nyquist (where the notch would cut the band edge only).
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
    sos[~on] = _IDENTITY
    return sos


class TrackedFilter:
    """Tracked notches + (adaptive) Butterworth low-pass over (N, channels) blocks, streaming."""

    def __init__(self, settings: FilterSettings, sample_rate_hz: float, channels: int = 3) -> None:
        self.settings = settings
        self.sample_rate_hz = fs = float(sample_rate_hz)
        self.channels = channels
        s = settings
        self.hop = s.fft_length // 2
        self._tracker: PeakTracker | None = None
        self._notch: VaryingSos | None = None
        self._slots = np.full(s.notch_peaks, np.nan)  # the tracked line of each slot, Hz
        self._slot_amp = np.zeros(s.notch_peaks)
        self._slot_age = np.zeros(s.notch_peaks, dtype=np.int64)
        self._centres = np.full(s.notch_peaks * s.notch_harmonics, np.nan)
        if s.notch:
            self._tracker = PeakTracker(
                fs,
                fft_length=s.fft_length,
                peaks=s.notch_peaks,
                min_hz=s.track_min_hz,
                max_hz=s.track_max_hz,
                snr_db=s.track_snr_db,
                channels=channels,
            )
            self._notch = VaryingSos(np.tile(_IDENTITY, (len(self._centres), 1)), channels)
        self._level = VibeLevel(fs, channels) if s.adaptive_cutoff else None
        self.level_m_s2 = 0.0  # VIBE of the notched signal (vector norm over axes), at the last analysis
        self._sos_cache: dict[int, np.ndarray] = {}
        if s.adaptive_cutoff:
            self._grid = self._grid_step(min(max(s.cutoff_hz, s.cutoff_floor_hz), s.cutoff_ceiling_hz))
        else:
            self._grid = None
        self.cutoff_hz = self._grid_cutoff(self._grid) if self._grid is not None else s.cutoff_hz
        self._lowpass = VaryingSos(self._lowpass_sos(self._grid), channels)
        self._count = 0
        self._last_y: np.ndarray | None = None
        self.delay_s = self._chain_delay_s()
        self._delay_rows = np.zeros(0)

    # ------------------------------------------------------------------ streaming

    def reset(self) -> None:
        """Forget everything (tracking, state); the next sample starts again."""
        self.__init__(self.settings, self.sample_rate_hz, self.channels)

    def process(self, block: ArrayLike) -> np.ndarray:
        x = np.asarray(block, dtype=np.float64).reshape(-1, self.channels)
        n = x.shape[0]
        start = self._count
        self._count += n
        if n == 0:
            self._delay_rows = np.zeros(0)
            return x.copy()
        notch_sos_now = self._notch.sos if self._notch is not None else None
        lp_sos_now = self._lowpass.sos
        notched = x
        if self._tracker is not None and self._notch is not None:
            frames = self._tracker.process(x)
            centres = [self._next_notches(frames.freq_hz[i], frames.amplitude_g[i]) for i in range(len(frames))]
            changes = self._notch_designs(centres)
            notched = _run(self._notch, x, frames.position, changes)
            positions = frames.position
        else:
            positions = _grid_positions(start, n, self.hop)
            changes = [None] * len(positions)
        lp_changes: list[np.ndarray | None] = [None] * len(positions)
        if self._level is not None:
            level = self._level.process(notched)
            for i, p in enumerate(positions):
                self.level_m_s2 = float(np.linalg.norm(level[p - 1]))
                lp_changes[i] = self._next_lowpass(self.level_m_s2)
        y = _run(self._lowpass, notched, positions, lp_changes)
        self._last_y = y[-1].copy()
        # The chain's delay per row: it changes after each analysis that changed a coefficient.
        rows = np.full(n, self.delay_s)
        for i, p in enumerate(positions):
            if changes[i] is None and lp_changes[i] is None:
                continue
            notch_sos_now = notch_sos_now if changes[i] is None else changes[i]
            lp_sos_now = lp_sos_now if lp_changes[i] is None else lp_changes[i]
            self.delay_s = self._chain_delay_s(notch_sos_now, lp_sos_now)
            rows[p:] = self.delay_s
        self._delay_rows = rows
        return y

    @property
    def last_output(self) -> np.ndarray | None:
        """The last output row (channels,), None before any sample."""
        return None if self._last_y is None else self._last_y.copy()

    def start_settled(self, value: ArrayLike) -> None:
        """Every stage settled on ``value`` (a constant input forever: the notches and low-pass pass it as is)."""
        v = np.asarray(value, dtype=np.float64).reshape(self.channels)
        if self._notch is not None:
            self._notch.start_settled(v)
        self._lowpass.start_settled(v)
        self._last_y = v.copy()

    def retune(self, settings: FilterSettings) -> None:
        """New settings of the same structure (see pipeline._filter_structure), without a jump.

        The notch centres are kept and redesigned with the new width and depth, the cutoff is
        clipped into the new [floor, ceiling] (or set to cutoff_hz when fixed), the tracker takes
        the new band and threshold and keeps its window; every change goes through VaryingSos.
        """
        old, self.settings = self.settings, settings
        s = settings
        if self._tracker is not None:
            tracker = PeakTracker(
                self.sample_rate_hz,
                fft_length=s.fft_length,
                peaks=s.notch_peaks,
                min_hz=s.track_min_hz,
                max_hz=s.track_max_hz,
                snr_db=s.track_snr_db,
                channels=self.channels,
            )
            tracker.continue_from(self._tracker)
            self._tracker = tracker
        if self._notch is not None:
            self._notch.set_sos(
                notch_sos(
                    self._centres, s.notch_bandwidth_ratio, s.notch_attenuation_db, self.sample_rate_hz, s.track_min_hz
                )
            )
        self._sos_cache.clear()
        if s.adaptive_cutoff:
            self._grid = self._grid_step(min(max(self.cutoff_hz, s.cutoff_floor_hz), s.cutoff_ceiling_hz))
            self.cutoff_hz = self._grid_cutoff(self._grid)
        else:
            self.cutoff_hz = s.cutoff_hz
        if s != old:
            self._lowpass.set_sos(self._lowpass_sos(self._grid))
        self.delay_s = self._chain_delay_s()

    def delay_s_rows(self) -> np.ndarray:
        """(N,) the chain's group delay at DC for each row of the last block, s."""
        return self._delay_rows

    def transform_state(self, matrix: ArrayLike) -> None:
        """A new mount trim: every linear state follows the rotated samples (see LowPass.transform_state)."""
        a = np.asarray(matrix, dtype=np.float64)
        self._lowpass.transform_state(a)
        if self._notch is not None:
            self._notch.transform_state(a)
        if self._tracker is not None:
            self._tracker.transform_buffer(a)
        if self._level is not None:
            self._level.transform_state(a)

    @property
    def lines_hz(self) -> np.ndarray:
        """The tracked line of each notch slot (NaN: free), Hz."""
        return self._slots.copy()

    @property
    def lines_amplitude_g(self) -> np.ndarray:
        return self._slot_amp.copy()

    # ------------------------------------------------------------------ decisions at each analysis

    def _next_notches(self, freq_hz: np.ndarray, amplitude_g: np.ndarray) -> np.ndarray | None:
        """Matches one analysis's lines to the slots; the new notch centres, or None when none moved.

        Greedy, strongest line first: the free slot nearest in |ln f_new / f_old| when within
        _NEW_SLOT_COST, else an empty slot, else the nearest free one. Plain floats: a handful of
        slots per analysis, where numpy's per-call cost would dominate.
        """
        s = self.settings
        slots, amps, ages = self._slots.tolist(), self._slot_amp.tolist(), self._slot_age.tolist()
        free = list(range(len(slots)))
        for f, a in zip(freq_hz.tolist(), amplitude_g.tolist()):
            if f != f or not free:  # NaN: no more lines in this analysis
                break
            near = min(free, key=lambda j: abs(math.log(f / slots[j])) if slots[j] == slots[j] else math.inf)
            if not (slots[near] == slots[near] and abs(math.log(f / slots[near])) <= _NEW_SLOT_COST):
                empty = [j for j in free if slots[j] != slots[j]]
                near = empty[0] if empty else near
            free.remove(near)
            slots[near], amps[near], ages[near] = f, a, -1
        for j in range(len(slots)):
            ages[j] += 1
            if ages[j] > _HOLD_FRAMES:
                slots[j], amps[j] = math.nan, 0.0
        self._slots = np.array(slots)
        self._slot_amp = np.array(amps)
        self._slot_age = np.array(ages, dtype=np.int64)
        fs = self.sample_rate_hz
        centres = []
        for f in slots:
            for h in range(1, s.notch_harmonics + 1):
                g = f * h
                centres.append(abs(g - fs * round(g / fs)) if g == g else math.nan)
        old = self._centres.tolist()
        if all(
            (c != c and o != o) or (c == c and o == o and abs(c - o) <= _RETUNE_RTOL * c) for c, o in zip(centres, old)
        ):
            return None
        self._centres = np.array(centres)
        return self._centres

    def _notch_designs(self, centres: list[np.ndarray | None]) -> list[np.ndarray | None]:
        """The notch sections for each analysis that moved a centre (designed together), None for the others."""
        s = self.settings
        moved = [i for i, c in enumerate(centres) if c is not None]
        out: list[np.ndarray | None] = [None] * len(centres)
        if moved:
            stacked = np.concatenate([centres[i] for i in moved])
            sos = notch_sos(
                stacked, s.notch_bandwidth_ratio, s.notch_attenuation_db, self.sample_rate_hz, s.track_min_hz
            )
            per = len(self._centres)
            for j, i in enumerate(moved):
                out[i] = sos[j * per : (j + 1) * per]
        return out

    def _next_lowpass(self, level_m_s2: float) -> np.ndarray | None:
        s = self.settings
        ratio = s.calm_level_m_s2 / max(level_m_s2, 1e-12)
        cutoff = min(s.cutoff_ceiling_hz, max(s.cutoff_floor_hz, s.cutoff_ceiling_hz * ratio ** (1.0 / s.order)))
        step = self._grid_step(cutoff)
        if step == self._grid:
            return None
        self._grid = step
        self.cutoff_hz = self._grid_cutoff(step)
        return self._lowpass_sos(step)

    # ------------------------------------------------------------------ helpers

    def _grid_step(self, cutoff_hz: float) -> int:
        return int(round(_GRID_PER_OCTAVE * np.log2(cutoff_hz / self.settings.cutoff_floor_hz)))

    def _grid_cutoff(self, step: int) -> float:
        s = self.settings
        return float(min(s.cutoff_ceiling_hz, s.cutoff_floor_hz * 2.0 ** (step / _GRID_PER_OCTAVE)))

    def _lowpass_sos(self, step: int | None) -> np.ndarray:
        if step is None:
            return butterworth_sos(self.settings, self.sample_rate_hz)
        if step not in self._sos_cache:
            settings = FilterSettings(cutoff_hz=self._grid_cutoff(step), order=self.settings.order)
            self._sos_cache[step] = butterworth_sos(settings, self.sample_rate_hz)
        return self._sos_cache[step]

    def _chain_delay_s(self, notch: np.ndarray | None = None, lowpass: np.ndarray | None = None) -> float:
        """Group delay at DC of notches + low-pass (the ones in use when not given), s."""
        parts = [self._lowpass.sos if lowpass is None else lowpass]
        if self._notch is not None:
            parts.append(self._notch.sos if notch is None else notch)
        return group_delay_dc_sos_s(np.vstack(parts), self.sample_rate_hz)


def _grid_positions(start_count: int, n: int, hop: int) -> np.ndarray:
    """In-block positions after which the analysis grid (every ``hop`` samples) falls."""
    first = (start_count // hop + 1) * hop
    return np.arange(first, start_count + n + 1, hop, dtype=np.int64) - start_count


def _run(stage: VaryingSos, x: np.ndarray, positions: np.ndarray, changes: list) -> np.ndarray:
    """Filters x through stage, switching to changes[i] (when not None) after row positions[i]."""
    cuts = [(int(p), c) for p, c in zip(positions, changes) if c is not None]
    if not cuts:
        return stage.process(x)
    out = np.empty_like(x)
    prev = 0
    for p, sos in cuts:
        if p > prev:
            out[prev:p] = stage.process(x[prev:p])
        stage.set_sos(sos)
        prev = p
    if prev < len(x):
        out[prev:] = stage.process(x[prev:])
    return out
