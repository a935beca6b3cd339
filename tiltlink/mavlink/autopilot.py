"""What tiltlink knows about the autopilot on its link: which source it is, its vehicle type, armed, in air.

Pure (no I/O, no pymavlink): the MAVLink input (output.py ``_dispatch``) feeds it the fields of
HEARTBEAT and EXTENDED_SYS_STATE with their host arrival time, and the main loop asks
``airborne(now)`` before each block. In flight the accelerometer measures thrust, not gravity, so
accel-only ticks are then rejected (docs/design.md §3, [validity] airborne).

The autopilot is the source whose HEARTBEAT names a real autopilot (autopilot field not
MAV_AUTOPILOT_INVALID) and a vehicle type: on [mavlink] system_id when that is set, component 1
(MAV_COMP_ID_AUTOPILOT1) preferred over another component of the same system. tiltlink itself, a
GCS and other companions send MAV_AUTOPILOT_INVALID (or a peripheral's type) and never count.
Everything it said is forgotten after ``stale_s`` without its HEARTBEAT (and another source may
then be taken).
"""

from __future__ import annotations

from dataclasses import dataclass

# MAVLink common.xml values (the numbers are the protocol's; names as in MAV_TYPE, MAV_AUTOPILOT, ...)
MAV_AUTOPILOT_INVALID = 8  # "not a flight controller": GCS, companion computers, peripherals
MAV_MODE_FLAG_SAFETY_ARMED = 128  # base_mode bit
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_MISSIONPLANNER = 190  # ground stations' component id (QGroundControl, MAVSDK)
MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4
_LANDED_AIRBORNE = frozenset((MAV_LANDED_STATE_IN_AIR, MAV_LANDED_STATE_TAKEOFF, MAV_LANDED_STATE_LANDING))

# MAV_TYPE of vehicles that fly: their accelerometer reads thrust in flight.
FLYING_TYPES = {
    1: "FIXED_WING",
    2: "QUADROTOR",
    3: "COAXIAL",
    4: "HELICOPTER",
    7: "AIRSHIP",
    8: "FREE_BALLOON",
    9: "ROCKET",
    13: "HEXAROTOR",
    14: "OCTOROTOR",
    15: "TRICOPTER",
    16: "FLAPPING_WING",
    17: "KITE",
    19: "VTOL_DUOROTOR",  # VTOL_TAILSITTER_DUOROTOR
    20: "VTOL_QUADROTOR",  # VTOL_TAILSITTER_QUADROTOR
    21: "VTOL_TILTROTOR",
    22: "VTOL_RESERVED2",  # VTOL_FIXEDROTOR
    23: "VTOL_RESERVED3",  # VTOL_TAILSITTER
    24: "VTOL_RESERVED4",  # VTOL_TILTWING
    25: "VTOL_RESERVED5",
    28: "PARAFOIL",
    29: "DODECAROTOR",
    35: "DECAROTOR",
    43: "GENERIC_MULTIROTOR",
    47: "VTOL_GYRODYNE",
}
# MAV_TYPE of vehicles that do not fly: the guard stays off (0 GENERIC: unknown, not assumed to fly).
GROUND_TYPES = {
    0: "GENERIC",
    5: "ANTENNA_TRACKER",
    10: "GROUND_ROVER",
    11: "SURFACE_BOAT",
    12: "SUBMARINE",
    45: "SPACECRAFT_ORBITER",  # no thrust-along-z hover: free fall reads near 0 g (eq. 13 rejects it)
    46: "GROUND_QUADRUPED",
}
# MAV_TYPE of things that are never the autopilot, whatever their autopilot field says.
NOT_A_VEHICLE_TYPES = {
    6: "GCS",
    18: "ONBOARD_CONTROLLER",
    26: "GIMBAL",
    27: "ADSB",
    30: "CAMERA",
    31: "CHARGING_STATION",
    32: "FLARM",
    33: "SERVO",
    34: "ODID",
    36: "BATTERY",
    37: "PARACHUTE",
    38: "LOG",
    39: "OSD",
    40: "IMU",
    41: "GPS",
    42: "WINCH",
    44: "ILLUMINATOR",
    48: "GRIPPER",
}

DEFAULT_STALE_S = 3.5  # HEARTBEAT is 1 Hz: three missed ones and a margin


@dataclass(frozen=True)
class AutopilotView:
    """The autopilot as last heard (diagnostics): its source, MAV_TYPE, armed, landed_state (None: not sent)."""

    system_id: int
    component_id: int
    mav_type: int
    armed: bool
    landed_state: int | None


class AutopilotState:
    """The autopilot heard on the link (see the module docstring); times are host monotonic ns of arrival."""

    def __init__(
        self, system_id: int = 0, own: tuple[int, int] | None = None, stale_s: float = DEFAULT_STALE_S
    ) -> None:
        """``system_id``: only this system's autopilot (0: any); ``own``: tiltlink's (system, component)."""
        self._system_id = system_id
        self._own = own
        self._stale_ns = round(stale_s * 1e9)
        self._source: tuple[int, int] | None = None
        self._mav_type = 0
        self._armed = False
        self._heartbeat_ns = 0
        self._landed_state = MAV_LANDED_STATE_UNDEFINED
        self._landed_ns: int | None = None

    def set_own(self, own: tuple[int, int], *, same_system: bool = False) -> None:
        """tiltlink's own (system, component) now; ``same_system``: its system id is known (set or
        adopted), so only that system's autopilot counts."""
        self._own = own
        if same_system:
            self._system_id = own[0]

    def heartbeat(self, system: int, component: int, mav_type: int, autopilot: int, base_mode: int, t_ns: int) -> bool:
        """A HEARTBEAT's fields; returns whether it came from (and updated) the autopilot."""
        source = (system, component)
        if autopilot == MAV_AUTOPILOT_INVALID or mav_type in NOT_A_VEHICLE_TYPES or system == 0 or source == self._own:
            return False
        if component == MAV_COMP_ID_MISSIONPLANNER:
            return False  # a ground station's component, whatever its HEARTBEAT says
        if self._system_id and system != self._system_id:
            return False
        current = self._source
        if current is not None and current != source and self.fresh(t_ns):
            better = system == current[0] and component == MAV_COMP_ID_AUTOPILOT1 != current[1]
            if not better:
                return False  # another autopilot-like source (a second vehicle, a peripheral): not ours
        if current != source:
            self._landed_ns = None  # another source: what the old one said about landing does not apply
        self._source = source
        self._mav_type = int(mav_type)
        self._armed = bool(int(base_mode) & MAV_MODE_FLAG_SAFETY_ARMED)
        self._heartbeat_ns = t_ns
        return True

    def extended_sys_state(self, system: int, component: int, landed_state: int, t_ns: int) -> bool:
        """An EXTENDED_SYS_STATE's landed_state; taken from the autopilot only (returns whether it was)."""
        if not self.is_autopilot(system, component, t_ns):
            return False
        self._landed_state = int(landed_state)
        self._landed_ns = t_ns
        return True

    def is_autopilot(self, system: int, component: int, t_ns: int) -> bool:
        """Whether (system, component) is the autopilot, heard within stale_s (for its ATTITUDE, issue 20)."""
        return self._source == (system, component) and self.fresh(t_ns)

    def fresh(self, t_ns: int) -> bool:
        """An autopilot's HEARTBEAT arrived within stale_s."""
        return self._source is not None and t_ns - self._heartbeat_ns <= self._stale_ns

    def airborne(self, t_ns: int) -> bool:
        """A flying vehicle type that is armed, or whose landed_state (fresh) is in air, taking off or landing."""
        if not self.fresh(t_ns) or self._mav_type not in FLYING_TYPES:
            return False
        landed_fresh = self._landed_ns is not None and t_ns - self._landed_ns <= self._stale_ns
        return self._armed or (landed_fresh and self._landed_state in _LANDED_AIRBORNE)

    def view(self, t_ns: int) -> AutopilotView | None:
        """The autopilot as last heard, or None when none is (or no longer) heard."""
        if not self.fresh(t_ns):
            return None
        assert self._source is not None
        landed_fresh = self._landed_ns is not None and t_ns - self._landed_ns <= self._stale_ns
        return AutopilotView(
            self._source[0], self._source[1], self._mav_type, self._armed, self._landed_state if landed_fresh else None
        )


__all__ = ["FLYING_TYPES", "GROUND_TYPES", "NOT_A_VEHICLE_TYPES", "AutopilotState", "AutopilotView"]
