"""The sim's motion plan, drawn from the seed: holds and rotations, the position track, external-acceleration episodes.

A vehicle moving through a seeded profile of holds and slow rotations that covers the whole
sphere (upside-down included). External-acceleration episodes (climbs, descents, bumps) are
mainly vertical in the world, the kind eq. 13 catches: an acceleration perpendicular to gravity
changes |m| only to second order. The other profiles (``profile``) make the motion that eq. 13
cannot catch; ``tiltlink.drivers.sim_motion`` turns the plan into kinematics.

The plan grows on demand (``ensure_*`` up to a time), each part from its own random stream, so
it is the same however far ahead it is asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from tiltlink.config import SimSettings

__all__ = [
    "EASE_IN",
    "EASE_OUT",
    "G0_M_S2",
    "LINEAR",
    "MIN_JERK",
    "MIN_SNAP",
    "Episode",
    "MotionPlan",
    "Move",
    "Segment",
    "shape",
]

G0_M_S2 = 9.80665  # standard gravity: the sim's 1 g
_HOLD_FOREVER_S = 1e12  # end of the hold that pose() appends
_TURN_EASE_S = 1.0  # profile "turn": the yaw rate eases in and out over this long (raised cosine)
_FLIGHT_YAW_RAD = np.pi / 2  # profile "flight": a move turns the heading by up to this, either way
_EXT_HORIZONTAL = 0.25  # horizontal part of an episode, relative to its vertical part

# Normalised motion shapes on tau in [0, 1], s(0) = 0 and s(1) = 1 (each with s' and s'').
LINEAR, MIN_JERK, MIN_SNAP, EASE_IN, EASE_OUT = range(5)
_MIN_JERK_PEAK_RATE = 1.875  # max s' of 10 t^3 - 15 t^4 + 6 t^5
_MIN_JERK_PEAK_ACCEL = 10.0 / np.sqrt(3.0)  # max |s''|
_MIN_SNAP_PEAK_ACCEL = 84.0 / (5.0 * np.sqrt(5.0))  # max |s''| of 35 t^4 - 84 t^5 + 70 t^6 - 20 t^7

# Canonical orientations visited first (roll, pitch, yaw in degrees, intrinsic ZYX), so that a
# short run already covers level, both vertical attitudes and upside-down; then random ones.
_FIRST_TARGETS = [
    (0, 0, 0),
    (0, 30, 0),
    (25, 0, 0),
    (0, -60, 20),
    (-90, 0, 0),
    (180, 0, 0),
    (0, 90, 0),
    (120, 40, 60),
    (90, 0, 0),
    (0, -90, 0),
]


@dataclass(frozen=True)
class Segment:
    """A rotation over [t0, t1] about a fixed world axis, shaped; a zero rotvec is a hold."""

    t0: float
    t1: float
    start: Rotation  # body -> world at t0
    rotvec: np.ndarray  # world-frame rotation applied over [t0, t1]
    shape: int = LINEAR  # how the angle goes from 0 to |rotvec| (a fixed world axis throughout)


@dataclass(frozen=True)
class Move:
    """A translation over [t0, t1] (profiles "translate", "flight"), shaped; a zero delta is a pause."""

    t0: float
    t1: float
    start_m: np.ndarray  # world position at t0, m
    delta_m: np.ndarray  # world displacement over the move, m
    shape: int = MIN_JERK
    yaw0_rad: float = 0.0  # "flight": heading at t0
    delta_yaw_rad: float = 0.0  # "flight": heading change over the move (the same shape)


@dataclass(frozen=True)
class Episode:
    """An external acceleration over [t0, t1] with raised-cosine edges, peaking at peak_g (world, z up)."""

    t0: float
    t1: float
    peak_g: np.ndarray


def shape(code: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s(tau), s'(tau), s''(tau) of each sample's shape code; tau in [0, 1]."""
    s, ds, dds = tau.copy(), np.ones_like(tau), np.zeros_like(tau)
    for kind in np.unique(code):
        at = code == kind
        x = tau[at]
        if kind == MIN_JERK:  # 10 x^3 - 15 x^4 + 6 x^5: rest to rest, acceleration continuous
            s[at] = x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
            ds[at] = 30.0 * x * x * (1.0 - x) ** 2
            dds[at] = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)
        elif kind == MIN_SNAP:  # 35 x^4 - 84 x^5 + 70 x^6 - 20 x^7: jerk continuous too
            s[at] = x**4 * (35.0 - 84.0 * x + 70.0 * x * x - 20.0 * x**3)
            ds[at] = 140.0 * x**3 * (1.0 - x) ** 3
            dds[at] = 420.0 * x * x * (1.0 - x) ** 2 * (1.0 - 2.0 * x)
        elif kind == EASE_IN:  # rate (1 - cos pi x): from rest to twice the mean rate
            s[at] = x - np.sin(np.pi * x) / np.pi
            ds[at] = 1.0 - np.cos(np.pi * x)
            dds[at] = np.pi * np.sin(np.pi * x)
        elif kind == EASE_OUT:  # rate (1 + cos pi x): from twice the mean rate to rest
            s[at] = x + np.sin(np.pi * x) / np.pi
            ds[at] = 1.0 + np.cos(np.pi * x)
            dds[at] = -np.pi * np.sin(np.pi * x)
    return s, ds, dds


class MotionPlan:
    """The segments (orientation), moves (position) and episodes (external acceleration) of one sim.

    The segments are drawn from ``profile_rng``; the moves and the episodes from ``ext_rng``.
    """

    def __init__(self, settings: SimSettings, profile_rng: np.random.Generator, ext_rng: np.random.Generator) -> None:
        self.settings = settings
        self._profile_rng = profile_rng
        self._ext_rng = ext_rng
        self.segments: list[Segment] = []
        self.moves: list[Move] = []  # profiles "translate" and "flight": the position track
        self.episodes: list[Episode] = []
        self._targets_used = 0

    def ensure_segments(self, t_max: float) -> None:
        """The segments reach past t_max."""
        s = self.settings
        rng = self._profile_rng
        if s.profile == "rotate":
            self._ensure_rotation(t_max)
            return
        if s.profile == "turn":
            self._ensure_turns(t_max)
            return
        handheld = s.profile == "handheld"
        while not self.segments or self.segments[-1].t1 <= t_max:
            t0, current = self._end_of_segments()
            hold = rng.uniform(*(s.handheld_hold_s if handheld else s.hold_s))
            self.segments.append(Segment(t0, t0 + hold, current, np.zeros(3)))
            if self._targets_used < len(_FIRST_TARGETS):
                roll, pitch, yaw = _FIRST_TARGETS[self._targets_used]
                target = Rotation.from_euler("ZYX", [yaw, -pitch, roll], degrees=True)
            else:
                target = Rotation.from_quat(_random_unit_quaternion(rng))
            self._targets_used += 1
            delta = (target * current.inv()).as_rotvec()
            angle = float(np.linalg.norm(delta))
            rate = np.radians(rng.uniform(*(s.handheld_rate_deg_s if handheld else s.rotation_deg_s)))
            if s.profile == "static":  # a jump to the next pose: a zero-length segment, never sampled
                self.segments.append(Segment(t0 + hold, t0 + hold, current, delta))
            elif handheld and angle > 1e-9:  # a swing: minimum-jerk, peaking at the drawn rate
                duration = _MIN_JERK_PEAK_RATE * angle / rate
                self.segments.append(Segment(t0 + hold, t0 + hold + duration, current, delta, MIN_JERK))
            elif angle > 1e-9:
                self.segments.append(Segment(t0 + hold, t0 + hold + angle / rate, current, delta))

    def _end_of_segments(self) -> tuple[float, Rotation]:
        """Where the segments end: the time and the orientation there (the start: 0 s, level)."""
        if not self.segments:
            return 0.0, Rotation.identity()
        last = self.segments[-1]
        return last.t1, Rotation.from_rotvec(last.rotvec) * last.start

    def _ensure_rotation(self, t_max: float) -> None:
        """Profile "rotate": from level, full turns at rotation_deg_s[0] about the body axis rotation_axis."""
        s = self.settings
        axis = np.eye(3)["xyz".index(s.rotation_axis)]
        turn_s = 360.0 / s.rotation_deg_s[0]
        while not self.segments or self.segments[-1].t1 <= t_max:
            t0 = self.segments[-1].t1 if self.segments else 0.0
            self.segments.append(Segment(t0, t0 + turn_s, Rotation.identity(), axis * 2 * np.pi))

    def _ensure_turns(self, t_max: float) -> None:
        """Profile "turn": level, a straight (hold_s), then a turn about world z: ease in, constant rate, ease out.

        The constant rate is a / speed for the drawn centripetal acceleration a; each ease takes
        _TURN_EASE_S (shorter if the turn is too small for both) and turns half of what the
        constant rate would in that time.
        """
        s = self.settings
        rng = self._profile_rng
        while not self.segments or self.segments[-1].t1 <= t_max:
            t0, current = self._end_of_segments()
            hold = rng.uniform(*s.hold_s)
            self.segments.append(Segment(t0, t0 + hold, current, np.zeros(3)))
            rate = rng.uniform(*s.turn_accel_g) * G0_M_S2 / s.turn_speed_m_s  # rad/s
            angle = np.radians(rng.uniform(*s.turn_angle_deg))
            axis = np.array([0.0, 0.0, rng.choice([-1.0, 1.0])])
            ease_s = min(_TURN_EASE_S, angle / rate)
            steady_s = (angle - rate * ease_s) / rate
            t = t0 + hold
            for duration, turned, kind in (
                (ease_s, rate * ease_s / 2, EASE_IN),
                (steady_s, rate * steady_s, LINEAR),
                (ease_s, rate * ease_s / 2, EASE_OUT),
            ):
                if duration > 1e-9:
                    self.segments.append(Segment(t, t + duration, current, axis * turned, kind))
                    current = Rotation.from_rotvec(axis * turned) * current
                    t += duration

    def ensure_moves(self, t_max: float) -> None:
        """The position track ("translate": stroke episodes hold_s apart; "flight": hover, move) reaches past t_max."""
        s = self.settings
        rng = self._ext_rng
        while not self.moves or self.moves[-1].t1 <= t_max:
            if self.moves:
                last = self.moves[-1]
                t0, position, yaw = last.t1, last.start_m + last.delta_m, last.yaw0_rad + last.delta_yaw_rad
            else:
                t0, position, yaw = 0.0, np.zeros(3), 0.0
            pause = rng.uniform(*s.hold_s)
            self.moves.append(Move(t0, t0 + pause, position, np.zeros(3), LINEAR, yaw))
            t0 += pause
            heading = rng.uniform(0, 2 * np.pi)
            direction = np.array([np.cos(heading), np.sin(heading), 0.0])
            if s.profile == "flight":
                length = rng.uniform(*s.flight_move_m)
                peak_m_s2 = G0_M_S2 * np.tan(np.radians(rng.uniform(*s.flight_tilt_deg)))
                duration = np.sqrt(_MIN_SNAP_PEAK_ACCEL * length / peak_m_s2)
                turn = rng.uniform(-_FLIGHT_YAW_RAD, _FLIGHT_YAW_RAD)
                self.moves.append(Move(t0, t0 + duration, position, direction * length, MIN_SNAP, yaw, turn))
                continue
            for stroke in range(rng.integers(s.translate_strokes[0], s.translate_strokes[1] + 1)):
                length = rng.uniform(*s.translate_stroke_m)
                peak_m_s2 = G0_M_S2 * rng.uniform(*s.translate_accel_g)
                duration = np.sqrt(_MIN_JERK_PEAK_ACCEL * length / peak_m_s2)
                delta = direction * length * (1.0 if stroke % 2 == 0 else -1.0)  # back and forth
                self.moves.append(Move(t0, t0 + duration, position, delta, MIN_JERK, yaw))
                t0, position = t0 + duration, position + delta

    def ensure_episodes(self, t_max: float) -> None:
        """The external-acceleration episodes (profiles tour, static, rotate) reach past t_max."""
        s = self.settings
        rng = self._ext_rng
        while not self.episodes or self.episodes[-1].t1 <= t_max:
            if self.episodes:
                t0 = self.episodes[-1].t1 + rng.exponential(s.ext_accel_every_s) + 1.0
            else:  # the first comes early, so that a short run already shows one
                t0 = rng.uniform(3.0, 6.0)
            duration = rng.uniform(*s.ext_accel_s)
            vertical = rng.uniform(*s.ext_accel_g) * rng.choice([-1.0, 1.0])
            heading = rng.uniform(0, 2 * np.pi)
            horizontal = abs(vertical) * _EXT_HORIZONTAL * rng.uniform(0, 1)
            peak = np.array([horizontal * np.cos(heading), horizontal * np.sin(heading), vertical])
            if s.ext_accel_direction == "horizontal":  # a push: |peak| in the horizontal plane
                peak = abs(vertical) * np.array([np.cos(heading), np.sin(heading), 0.0])
            elif s.ext_accel_direction == "any":  # |peak| in a uniformly random direction
                direction = rng.normal(size=3)
                peak = abs(vertical) * direction / np.linalg.norm(direction)
            self.episodes.append(Episode(t0, t0 + duration, peak))

    def pose(self, t_now: float, current: Rotation, target: Rotation, rate_rad_s: float) -> float:
        """Replaces the segments from t_now on: turn from ``current`` to ``target`` about a fixed axis, then hold.

        Returns the time at which the pose is reached.
        """
        kept = [seg for seg in self.segments if seg.t0 < t_now]
        if kept and kept[-1].shape == LINEAR:  # a shaped segment is left whole: the next one starts at t_now
            last = kept[-1]
            frac = min(1.0, (t_now - last.t0) / max(last.t1 - last.t0, 1e-12))
            kept[-1] = Segment(last.t0, t_now, last.start, last.rotvec * frac)
        delta = (target * current.inv()).as_rotvec()
        angle = float(np.linalg.norm(delta))
        t_reached = t_now
        if angle > 1e-9:
            t_reached = t_now + angle / rate_rad_s
            kept.append(Segment(t_now, t_reached, current, delta))
        kept.append(Segment(t_reached, _HOLD_FOREVER_S, target, np.zeros(3)))
        self.segments = kept
        return t_reached


def _random_unit_quaternion(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed orientation (a normalised 4-D Gaussian), scipy-version independent."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)
