"""The sim's kinematics: orientation, angular rate, position and acceleration at any time, from the motion plan.

The specific force is always f = R^T (a - g) for the sensor's orientation R (body to world, z up)
and its acceleration a; each profile gives them from its kinematics:

    handheld   swings (minimum-jerk) about a pivot at lever_arm_m: a = alpha x r + omega x (omega x r)
    translate  the tour's rotations plus horizontal back-and-forth strokes (minimum-jerk)
    turn       a level vehicle at constant speed through turns: a = omega x v, steady in the body
    flight     a multirotor along a minimum-snap path: its thrust axis is along a - g + k v (rotor
               drag k in the rotor plane), so f is along body z plus the drag, whatever the tilt
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from tiltlink.drivers.sim_profiles import G0_M_S2, LINEAR, MotionPlan, shape

from tiltlink.config import SimSettings

__all__ = ["Motion"]

_EXT_RAMP_S = 0.15  # raised-cosine onset/offset of an external-acceleration episode
_RATE_STEP_S = 1e-4  # profile "flight": half-step of the central difference that gives the body rate


class Motion:
    """What the vehicle does, as a deterministic function of time; ``move_to`` takes over from the profile."""

    def __init__(self, settings: SimSettings, profile_rng: np.random.Generator, ext_rng: np.random.Generator) -> None:
        self.settings = settings
        self.plan = MotionPlan(settings, profile_rng, ext_rng)
        self._posed = False  # move_to() took over: the profile's own acceleration stops
        self._move_cache: tuple | None = None
        self._segment_cache: tuple | None = None  # (key, segment list, arrays) for _segment_arrays

    def move_to(self, t_now: float, roll_deg: float, pitch_deg: float, yaw_deg: float, rate_deg_s: float) -> float:
        """From t_now: turn to (roll, pitch, yaw) (docs/design.md §5) at rate_deg_s and hold; returns when reached."""
        rot_now, _ = self.body_to_world(np.array([t_now]))
        target = Rotation.from_euler("ZYX", [yaw_deg, -pitch_deg, roll_deg], degrees=True)
        t_reached = self.plan.pose(t_now, rot_now[0], target, np.radians(rate_deg_s))
        self._posed = True
        return t_reached

    def body_to_world(self, t_s: np.ndarray) -> tuple[Rotation, np.ndarray]:
        """Orientation at each time and the index of its segment (flight: of its move)."""
        t_s = np.asarray(t_s, dtype=np.float64)
        if self._track_orientation():
            *_, index = self._move_state(t_s)
            return self._flight_rotation(t_s), index
        rot, index, _, _ = self._segment_motion(t_s)
        return rot, index

    def gravity_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """The true gravity direction (unit specific force at rest) in the tilt frame, (N, 3)."""
        rot, _ = self.body_to_world(np.atleast_1d(t_s))
        return rot.inv().apply(np.array([0.0, 0.0, 1.0]))

    def rate_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """True body angular rate in the tilt frame (FLU), rad/s, (N, 3): what a perfect gyro on FLU axes reads.

        Flight: from the orientation by a central difference over 2 _RATE_STEP_S (error ~1e-9 rad/s).
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if self._track_orientation():
            before, after = self._flight_rotation(t_s - _RATE_STEP_S), self._flight_rotation(t_s + _RATE_STEP_S)
            return (before.inv() * after).as_rotvec() / (2 * _RATE_STEP_S)
        rot, _, omega_world, _ = self._segment_motion(t_s)
        return rot.inv().apply(omega_world)

    def position_world_m(self, t_s: np.ndarray) -> np.ndarray:
        """The sensor's position, world (z up), m, (N, 3): "handheld" (from the pivot), "translate", "flight".

        The track's, until move_to() (which stops the profile's own motion).
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        profile = self.settings.profile
        if profile == "handheld":
            rot, _ = self.body_to_world(t_s)
            return rot.apply(np.asarray(self.settings.lever_arm_m, dtype=np.float64))
        if profile in ("translate", "flight"):
            return self._move_state(t_s)[0]
        raise ValueError(f"sim profile {profile!r} has no position track")

    def in_hold(self, t_s: np.ndarray) -> np.ndarray:
        """True where the vehicle is still (a hold segment; translate: and no stroke; flight: hovering)."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if self._track_orientation() or (self.settings.profile == "translate" and not self._posed):
            *_, index = self._move_state(t_s)
            still = np.array([not np.any(self.plan.moves[i].delta_m) for i in index], dtype=bool)
            if self._track_orientation():
                return still
        else:
            still = np.ones(t_s.shape, dtype=bool)
        _, index = self.body_to_world(t_s)
        return still & np.array([not np.any(self.plan.segments[i].rotvec) for i in index], dtype=bool)

    def time_in_segment_s(self, t_s: np.ndarray) -> np.ndarray:
        """Time since the current hold or rotation began (translate, flight: or the current pause or move), s.

        Benchmarks skip the settling after a jump.
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        since_move = np.full(t_s.shape, np.inf)
        if self.settings.profile in ("translate", "flight") and not self._posed:
            *_, index = self._move_state(t_s)
            since_move = t_s - self._move_cache[1][0][index]
            if self._track_orientation():
                return since_move
        _, index = self.body_to_world(t_s)
        return np.minimum(t_s - np.array([seg.t0 for seg in self.plan.segments])[index], since_move)

    def external_accel_world(self, t_s: np.ndarray) -> np.ndarray:
        """The sensor's (non-gravity) acceleration in the world frame (z up), g, (N, 3).

        tour, static, rotate: the ext_accel episodes. handheld: alpha x r + omega x (omega x r), r the
        lever arm in the world. translate, flight: the track's. turn: omega x v, v forward at speed.
        After move_to() the new profiles' own acceleration stops (the episodes go on).
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        s = self.settings
        out = np.zeros((t_s.shape[0], 3))
        if t_s.size == 0:
            return out
        if s.profile in ("handheld", "translate", "turn", "flight"):
            if self._posed:
                return out
            if s.profile in ("translate", "flight"):
                return self._move_state(t_s)[2] / G0_M_S2
            rot, _, omega, alpha = self._segment_motion(t_s)
            if s.profile == "turn":
                velocity = rot.apply(np.array([s.turn_speed_m_s, 0.0, 0.0]))
                return np.cross(omega, velocity) / G0_M_S2
            lever = rot.apply(np.asarray(s.lever_arm_m, dtype=np.float64))
            return (np.cross(alpha, lever) + np.cross(omega, np.cross(omega, lever))) / G0_M_S2
        if not s.ext_accel:
            return out
        self.plan.ensure_episodes(float(t_s.max()))
        for episode in self.plan.episodes:
            t0, t1 = episode.t0, episode.t1
            if t0 > t_s[-1] or t1 < t_s[0]:
                continue
            inside = (t_s >= t0) & (t_s <= t1)
            if not inside.any():
                continue
            tt = t_s[inside]
            edge = np.minimum(tt - t0, t1 - tt)
            envelope = np.where(edge >= _EXT_RAMP_S, 1.0, 0.5 - 0.5 * np.cos(np.pi * edge / _EXT_RAMP_S))
            out[inside] += envelope[:, None] * episode.peak_g
        return out

    def specific_force_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """The true specific force R^T (a - g) in the tilt frame, g, (N, 3): what a perfect accelerometer reads."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        rot, _ = self.body_to_world(t_s)
        force_world = self.external_accel_world(t_s) + np.array([0.0, 0.0, 1.0])
        return rot.inv().apply(force_world)

    def _track_orientation(self) -> bool:
        """The orientation follows the position track (profile "flight", until move_to())."""
        return self.settings.profile == "flight" and not self._posed

    def _move_state(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position (m), velocity (m/s), acceleration (m/s^2), world, (N, 3); heading (rad) and move index, (N,)."""
        self.plan.ensure_moves(float(np.max(t_s, initial=0.0)))
        key = (len(self.plan.moves), id(self.plan.moves))
        if self._move_cache is None or self._move_cache[0] != key:
            moves = self.plan.moves
            arrays = tuple(
                np.array([getattr(move, name) for move in moves])
                for name in ("t0", "t1", "start_m", "delta_m", "shape", "yaw0_rad", "delta_yaw_rad")
            )
            self._move_cache = (key, arrays)
        starts, ends, start_m, delta_m, shapes, yaw0, delta_yaw = self._move_cache[1]
        index = np.clip(np.searchsorted(starts, t_s, side="right") - 1, 0, len(starts) - 1)
        duration = np.maximum(ends[index] - starts[index], 1e-12)
        tau = np.clip((t_s - starts[index]) / duration, 0.0, 1.0)
        frac, dfrac, ddfrac = shape(shapes[index], tau)
        delta = delta_m[index]
        position = start_m[index] + delta * frac[:, None]
        velocity = delta * (dfrac / duration)[:, None]
        accel = delta * (ddfrac / duration**2)[:, None]
        return position, velocity, accel, yaw0[index] + delta_yaw[index] * frac, index

    def _flight_rotation(self, t_s: np.ndarray) -> Rotation:
        """Profile "flight": body z along the thrust, a - g + k v_rotor-plane (differential flatness), x at the heading.

        With rotor drag -k (v - (z.v) z) in the rotor plane, m a = T z - m g - m k (v - (z.v) z)
        gives a + g_up + k v = (T/m + k z.v) z: z is the direction of a + g_up + k v.
        """
        _, velocity, accel, yaw, _ = self._move_state(t_s)
        thrust = accel + velocity * self.settings.flight_drag_per_s + np.array([0.0, 0.0, G0_M_S2])
        z_body = thrust / np.linalg.norm(thrust, axis=1, keepdims=True)
        heading = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
        y_body = np.cross(z_body, heading)
        y_body /= np.linalg.norm(y_body, axis=1, keepdims=True)
        x_body = np.cross(y_body, z_body)
        return Rotation.from_matrix(np.stack([x_body, y_body, z_body], axis=2))

    def _segment_motion(self, t_s: np.ndarray) -> tuple[Rotation, np.ndarray, np.ndarray, np.ndarray]:
        """Orientation, segment index, angular velocity (rad/s) and acceleration (rad/s^2) in the world frame."""
        self.plan.ensure_segments(float(np.max(t_s, initial=0.0)))
        starts, ends, rotvecs, start_rotations, shapes = self._segment_arrays()
        index = np.clip(np.searchsorted(starts, t_s, side="right") - 1, 0, len(self.plan.segments) - 1)
        t0 = starts[index]
        t1 = ends[index]
        frac = np.clip((t_s - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)
        duration = np.maximum(t1 - t0, 1e-12)
        dfrac, ddfrac = np.ones_like(frac), np.zeros_like(frac)
        kind = shapes[index]
        if np.any(kind != LINEAR):
            frac, dfrac, ddfrac = shape(kind, frac)
        rotvec = rotvecs[index]
        omega_world = rotvec / duration[:, None] * dfrac[:, None]
        alpha_world = rotvec / (duration * duration)[:, None] * ddfrac[:, None]
        rot = Rotation.from_rotvec(rotvec * frac[:, None]) * start_rotations[index]
        return rot, index, omega_world, alpha_world

    def _segment_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, Rotation, np.ndarray]:
        """The segments as arrays (t0, t1, rotvec, start, shape), rebuilt only when the segment list changes."""
        segs = self.plan.segments
        key = (id(segs), len(segs))
        cached = self._segment_cache
        if cached is None or cached[0] != key or cached[1] is not segs:
            arrays = (
                np.array([seg.t0 for seg in segs]),
                np.array([seg.t1 for seg in segs]),
                np.stack([seg.rotvec for seg in segs]),
                Rotation.from_quat(np.stack([seg.start.as_quat() for seg in segs])),
                np.array([seg.shape for seg in segs]),
            )
            self._segment_cache = (key, segs, arrays)
            return arrays
        return cached[2]
