"""The tracked filter's decisions (issue 8): which notches and which low-pass cutoff, at each analysis.

With ``[filter] notch`` or ``adaptive_cutoff`` on, the kernel runs

    m_tilt -> notch cascade (one notch per tracked line and harmonic) -> Butterworth low-pass -> ...

and stops every half FFT window (counted in filter samples) for an analysis, where this module
designs new coefficients:

* The lines come from ``vibration.PeakTracker`` on the filter's input. Each analysis's lines,
  strongest first, take the notch slot nearest in |ln f_new / f_old| (a free one when none is
  within a factor e^0.5), so a slot follows its line as it moves; a slot whose line is not seen
  for ``_HOLD_FRAMES`` analyses is switched off (an identity section).
* The low-pass cutoff, with ``adaptive_cutoff``, follows the VIBE level L of the notched signal
  (the kernel's ``notched_vibe``): fc = ceiling (L_calm / L)^(1/order), clipped to
  [floor, ceiling] and rounded to a grid of 1/8 octave (coefficients cached per grid step). For an
  order-n low-pass the residual of a line at f is about L (fc / f)^n, so this keeps the residual
  at most what it is at the calm level with the ceiling cutoff.

The kernel carries each section's input/output history across a change (``tl_cascade_change``),
so the output never jumps. ``delay_s`` is the group delay at DC of the chain in use.
"""

from __future__ import annotations

import math

import numpy as np

from tiltlink.config import FilterSettings
from tiltlink.core.design import IDENTITY_SECTION, butterworth_sos, group_delay_dc_sos_s, notch_sos
from tiltlink.core.vibration import PeakTracker

_HOLD_FRAMES = 4  # a slot keeps its notch this many analyses after its line was last seen
_NEW_SLOT_COST = 0.5  # |ln f ratio| beyond which a line takes a free slot rather than an occupied one
_RETUNE_RTOL = 5e-3  # notch centres that moved less than this (relative) keep their coefficients
_GRID_PER_OCTAVE = 8


def filter_structure(f: FilterSettings) -> tuple:
    """The settings that shape the tracked filter's state (a change of any starts a new one)."""
    return (f.notch, f.adaptive_cutoff, f.order, f.notch_peaks, f.notch_harmonics, f.fft_length)


class FilterTracking:
    """Notch slots, the peak tracker and the adaptive cutoff: the coefficients the kernel runs."""

    def __init__(self, settings: FilterSettings, sample_rate_hz: float) -> None:
        self.settings = s = settings
        self.sample_rate_hz = float(sample_rate_hz)
        self.hop = s.fft_length // 2
        self.first_analysis = s.fft_length if s.notch else self.hop  # filter samples
        self.tracker = self._new_tracker() if s.notch else None
        self._slots = np.full(s.notch_peaks, np.nan)  # the tracked line of each slot, Hz
        self._slot_amp = np.zeros(s.notch_peaks)
        self._slot_age = np.zeros(s.notch_peaks, dtype=np.int64)
        self._centres = np.full(s.notch_peaks * s.notch_harmonics, np.nan)
        self.notch_sos = np.tile(IDENTITY_SECTION, (len(self._centres), 1)) if s.notch else np.zeros((0, 6))
        self.level_m_s2 = 0.0  # VIBE of the notched signal (vector norm over axes), at the last analysis
        self._sos_cache: dict[int, np.ndarray] = {}
        if s.adaptive_cutoff:
            self._grid: int | None = self._grid_step(min(max(s.cutoff_hz, s.cutoff_floor_hz), s.cutoff_ceiling_hz))
            self.cutoff_hz = self._grid_cutoff(self._grid)
        else:
            self._grid = None
            self.cutoff_hz = s.cutoff_hz
        self.lowpass_sos = self._lowpass_sos(self._grid)
        self.delay_s = self._chain_delay_s()

    def _new_tracker(self) -> PeakTracker:
        s = self.settings
        return PeakTracker(
            self.sample_rate_hz,
            fft_length=s.fft_length,
            peaks=s.notch_peaks,
            min_hz=s.track_min_hz,
            max_hz=s.track_max_hz,
            snr_db=s.track_snr_db,
        )

    @property
    def lines_hz(self) -> np.ndarray:
        """The tracked line of each notch slot (NaN: free), Hz."""
        return self._slots.copy()

    @property
    def lines_amplitude_g(self) -> np.ndarray:
        return self._slot_amp.copy()

    def feed(self, filter_input: np.ndarray) -> np.ndarray | None:
        """The filter's input samples since the last call: the new notch sections when an analysis moved them."""
        if self.tracker is None:
            return None
        frames = self.tracker.process(filter_input)
        new = None
        for i in range(len(frames)):
            centres = self._next_notches(frames.freq_hz[i], frames.amplitude_g[i])
            if centres is not None:
                s = self.settings
                new = self.notch_sos = notch_sos(
                    centres, s.notch_bandwidth_ratio, s.notch_attenuation_db, self.sample_rate_hz, s.track_min_hz
                )
        return new

    def analyse_level(self, notched_level_m_s2: np.ndarray) -> np.ndarray | None:
        """The new low-pass sections when the notched signal's VIBE level moves the cutoff to another grid step."""
        if self._grid is None:
            return None
        self.level_m_s2 = float(np.linalg.norm(notched_level_m_s2))
        s = self.settings
        ratio = s.calm_level_m_s2 / max(self.level_m_s2, 1e-12)
        cutoff = min(s.cutoff_ceiling_hz, max(s.cutoff_floor_hz, s.cutoff_ceiling_hz * ratio ** (1.0 / s.order)))
        step = self._grid_step(cutoff)
        if step == self._grid:
            return None
        self._grid = step
        self.cutoff_hz = self._grid_cutoff(step)
        self.lowpass_sos = self._lowpass_sos(step)
        return self.lowpass_sos

    def changed(self) -> None:
        """After new sections: the chain's delay follows."""
        self.delay_s = self._chain_delay_s()

    def retune(self, settings: FilterSettings) -> tuple[np.ndarray, np.ndarray | None]:
        """New settings of the same structure: (notch sections, low-pass sections or None when unchanged).

        The notch centres are kept and redesigned with the new width and depth, the cutoff is
        clipped into the new [floor, ceiling] (or set to cutoff_hz when fixed), the tracker takes
        the new band and threshold and keeps its window.
        """
        old, self.settings = self.settings, settings
        s = settings
        if self.tracker is not None:
            tracker = self._new_tracker()
            tracker.continue_from(self.tracker)
            self.tracker = tracker
            self.notch_sos = notch_sos(
                self._centres, s.notch_bandwidth_ratio, s.notch_attenuation_db, self.sample_rate_hz, s.track_min_hz
            )
        self._sos_cache.clear()
        if s.adaptive_cutoff:
            self._grid = self._grid_step(min(max(self.cutoff_hz, s.cutoff_floor_hz), s.cutoff_ceiling_hz))
            self.cutoff_hz = self._grid_cutoff(self._grid)
        else:
            self.cutoff_hz = s.cutoff_hz
        lowpass = None
        if s != old:
            lowpass = self.lowpass_sos = self._lowpass_sos(self._grid)
        self.delay_s = self._chain_delay_s()
        return self.notch_sos, lowpass

    def _next_notches(self, freq_hz: np.ndarray, amplitude_g: np.ndarray) -> np.ndarray | None:
        """Matches one analysis's lines to the slots; the new notch centres, or None when none moved.

        Greedy, strongest line first: the free slot nearest in |ln f_new / f_old| when within
        _NEW_SLOT_COST, else an empty slot, else the nearest free one.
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

    def _chain_delay_s(self) -> float:
        """Group delay at DC of notches + low-pass in use, s."""
        return group_delay_dc_sos_s(np.vstack([self.lowpass_sos, self.notch_sos]), self.sample_rate_hz)


__all__ = [
    "FilterTracking",
    "filter_structure",
]
