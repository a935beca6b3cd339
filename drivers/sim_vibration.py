"""The sim's motor vibration: lines and harmonics drawn clear of aliasing, fixed or swept, through the output RC filter.

Motor vibration is ``motors`` lines drawn in [vibration_min_hz, vibration_max_hz], each with
2nd and 3rd harmonics and a slow +/-2 % wander, scaled to ``vibration_rms_g`` at the mount. The
lines are drawn so that no harmonic aliases below 20 Hz at the sample rate: a line aliased onto
DC is a bias no downstream filter can remove, a choice of sample rate, not of the estimator.
"""

from __future__ import annotations

import logging

import numpy as np

from tiltlink.config import SimSettings

__all__ = ["MotorLine", "Vibration"]

log = logging.getLogger(__name__)

_HARMONICS = ((1, 1.0), (2, 0.4), (3, 0.2))  # (multiple, relative amplitude) of each motor line
_WANDER = 0.02  # relative frequency wander of the motor lines
_SWEEP_SPREAD = 0.04  # swept lines: each motor's fixed relative offset from the common frequency, at most
_MIN_ALIAS_HZ = 20.0

# A motor line: (frequency Hz, amplitude g, wander period s, phase, direction in the tilt frame).
MotorLine = tuple[float, float, float, float, np.ndarray]


class Vibration:
    """The motor lines of one sim, drawn once from ``rng``; ``force_tilt`` is their specific force at any time."""

    def __init__(self, settings: SimSettings, sample_rate_hz: float, rng: np.random.Generator) -> None:
        self.settings = settings
        self.sample_rate_hz = sample_rate_hz
        self.lines = self._draw_lines(rng)
        self._line_terms: list[list[tuple[int, float, float]]] | None = None  # per line: (multiple, gain, phase)

    def _draw_lines(self, rng: np.random.Generator) -> list[MotorLine]:
        """Motor lines: (frequency Hz, amplitude g, wander period s, phase, direction in tilt frame)."""
        s = self.settings
        lines = []
        for _ in range(s.motors):
            for _attempt in range(200):
                f = rng.uniform(s.vibration_min_hz, s.vibration_max_hz)
                if self._aliases_clear(f):
                    break
            else:
                log.warning(
                    "sim: no motor frequency in [%g, %g] Hz avoids aliasing near DC at %g Hz",
                    s.vibration_min_hz,
                    s.vibration_max_hz,
                    self.sample_rate_hz,
                )
            direction = rng.normal(size=3) * np.array([0.4, 0.4, 1.0])  # mostly along the thrust axis
            direction /= np.linalg.norm(direction)
            lines.append((f, 1.0, rng.uniform(5, 20), rng.uniform(0, 2 * np.pi), direction))
        power = sum(0.5 * (amp * rel) ** 2 for _f, amp, *_ in lines for _m, rel in _HARMONICS)
        scale = s.vibration_rms_g / np.sqrt(power) if power > 0 else 0.0
        return [(f, amp * scale, period, phase, d) for f, amp, period, phase, d in lines]

    def _aliases_clear(self, f: float) -> bool:
        fs = self.sample_rate_hz
        for multiple, _rel in _HARMONICS:
            for g in (f * multiple * (1 - _WANDER), f * multiple, f * multiple * (1 + _WANDER)):
                alias = abs(g - fs * round(g / fs))
                if alias < _MIN_ALIAS_HZ:
                    return False
        return True

    def force_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """The vibration's specific force in the tilt frame, g, (N, 3), after the output RC filter."""
        s = self.settings
        out = np.zeros((t_s.shape[0], 3))
        if s.vibration_rms_g <= 0:
            return out
        if self._line_terms is None:  # the output RC filter's response at each harmonic, once
            self._line_terms = []
            for f, amp, _period, _phase0, _direction in self.lines:
                terms = []
                for multiple, rel in _HARMONICS:
                    response = 1.0 / (1.0 + 1j * (f * multiple) / s.bandwidth_hz)  # output RC filter
                    terms.append((multiple, amp * rel * np.abs(response), np.angle(response)))
                self._line_terms.append(terms)
        if s.vibration_sweep_s > 0:
            return self._swept_force_tilt(t_s)
        for (f, _amp, period, phase0, direction), terms in zip(self.lines, self._line_terms):
            # Phase of a line whose frequency wanders as f(1 + w sin(2 pi t / P)): 2 pi times its integral.
            cycles = f * t_s - f * _WANDER * period / (2 * np.pi) * np.cos(2 * np.pi * t_s / period)
            phase = 2 * np.pi * cycles + phase0
            for multiple, gain, response_phase in terms:
                wave = gain * np.sin(multiple * phase + response_phase)
                out += wave[:, None] * direction
        return out

    def _swept_force_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """Moving motor lines (``vibration_sweep_s`` > 0): a throttle sweep that all motors follow.

        The common fundamental moves between vibration_min_hz and vibration_max_hz as
        f(t) = f_mid - f_half cos(2 pi t / P); motor i runs at (1 + d_i) f(t) with a fixed offset
        d_i in +/- _SWEEP_SPREAD (attitude control), the sweep range shrunk so that every motor
        stays inside [min, max]. Harmonics and the output RC filter as for fixed lines (the RC
        response taken at the instantaneous frequency). At a sample rate below 2 x 3 x max, some
        harmonics alias through DC during the sweep: bench scenarios with sweeps use 1 kHz.
        """
        s = self.settings
        out = np.zeros((t_s.shape[0], 3))
        offsets = np.random.default_rng([s.seed, 8]).uniform(-_SWEEP_SPREAD, _SWEEP_SPREAD, size=len(self.lines))
        low, high = s.vibration_min_hz * (1 + _SWEEP_SPREAD), s.vibration_max_hz / (1 + _SWEEP_SPREAD)
        mid, half, period = 0.5 * (low + high), 0.5 * max(high - low, 0.0), s.vibration_sweep_s
        w = 2 * np.pi / period
        f_common = mid - half * np.cos(w * t_s)
        cycles_common = mid * t_s - half / w * np.sin(w * t_s)  # integral of f_common
        for (_f, amp, _period, phase0, direction), d in zip(self.lines, offsets):
            phase = 2 * np.pi * (1 + d) * cycles_common + phase0
            f_line = (1 + d) * f_common
            for multiple, rel in _HARMONICS:
                response = 1.0 / (1.0 + 1j * (f_line * multiple) / s.bandwidth_hz)
                wave = amp * rel * np.abs(response) * np.sin(multiple * phase + np.angle(response))
                out += wave[:, None] * direction
        return out
