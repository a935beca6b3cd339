"""`tiltlink watch`'s model: what each (system, component) has sent, from MAVLink messages taken raw."""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from tiltlink.mavlink.autopilot import AutopilotState

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_NAMES = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL", 6: "EMERGENCY"}
MAV_STATE_ACTIVE = 4
LINK_LOST_AFTER_S = 3.0  # no HEARTBEAT for this long: the link is shown as lost
RATE_WINDOW_S = 2.0  # ATTITUDE rate and not-published share over this window
STATUSTEXTS_SHOWN = 4
DIFF_STALE_S = 2.0  # TILT_DIFF comes at 1-5 Hz while tiltlink compares: older than this, it is not comparing now


@dataclass
class ComponentState:
    """What has been heard from one (system, component)."""

    system_id: int
    component_id: int
    mav_type: int = -1
    autopilot: int = -1
    system_status: int = 0
    last_heartbeat_s: float | None = None
    roll_rad: float | None = None
    pitch_rad: float | None = None
    time_boot_ms: int | None = None
    full_range_deg: dict[str, float] = field(default_factory=dict)  # TILT_PITCH, TILT_ROLL
    attitude_times_s: deque[float] = field(default_factory=deque)
    statustexts: deque[str] = field(default_factory=lambda: deque(maxlen=STATUSTEXTS_SHOWN))
    output_rate_hz: float | None = None  # TILT_RATE_HZ
    rate_asked_s: float | None = None  # when TILT_RATE_HZ was last asked for
    first_attitude_s: float | None = None
    vibration_m_s2: tuple[float, float, float] | None = None  # VIBRATION x, y, z (issue 8)
    clipping: int | None = None  # VIBRATION clipping_0: samples at the rails since tiltlink started
    vibration_s: float | None = None  # when the last VIBRATION came
    is_autopilot: bool = False  # its HEARTBEAT made it its system's autopilot (tiltlink/mavlink/autopilot.py)
    attitude_s: float | None = None  # when the last ATTITUDE came (host clock)
    tilt_diff_deg: float | None = None  # NAMED_VALUE_FLOAT TILT_DIFF: tiltlink's tilt against the autopilot's
    tilt_diff_s: float | None = None  # when it came

    @property
    def is_tiltlink(self) -> bool:
        return self.mav_type == MAV_TYPE_ONBOARD_CONTROLLER and self.autopilot == MAV_AUTOPILOT_INVALID

    def attitude_rate_hz(self, now_s: float) -> float:
        times = [t for t in self.attitude_times_s if now_s - t <= RATE_WINDOW_S]
        if self.first_attitude_s is None or len(times) < 2:
            return 0.0
        span = min(RATE_WINDOW_S, now_s - self.first_attitude_s)
        return len(times) / span if span > 0 else 0.0

    def not_published_percent(self, now_s: float) -> float | None:
        if not self.output_rate_hz:
            return None
        rate = self.attitude_rate_hz(now_s)
        return max(0.0, 100.0 * (1.0 - rate / self.output_rate_hz))


class Watch:
    """Collects messages from MAVSDK's callback threads into ComponentStates (under a lock)."""

    def __init__(self, clock: Any = time.monotonic) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self.components: dict[tuple[int, int], ComponentState] = {}
        self._autopilots: dict[int, AutopilotState] = {}  # by system id
        self.listeners: list[Any] = []  # called with (state, name, fields, arrival s): tiltlink and autopilot

    def on_message(self, name: str, system_id: int, component_id: int, fields: dict[str, Any]) -> None:
        now = self._clock()
        with self._lock:
            key = (system_id, component_id)
            state = self.components.get(key)
            if state is None:
                state = self.components[key] = ComponentState(system_id, component_id)
            t_ns = round(now * 1e9)
            if name == "HEARTBEAT":
                state.mav_type = int(fields.get("type", -1))
                state.autopilot = int(fields.get("autopilot", -1))
                state.system_status = int(fields.get("system_status", 0))
                state.last_heartbeat_s = now
                autopilots = self._autopilots.setdefault(system_id, AutopilotState(system_id))
                autopilots.heartbeat(
                    system_id, component_id, state.mav_type, state.autopilot, int(fields.get("base_mode", 0)), t_ns
                )
                for other in self.components.values():
                    if other.system_id == system_id:
                        other.is_autopilot = autopilots.is_autopilot(system_id, other.component_id, t_ns)
                return
            if name == "STATUSTEXT":  # kept for every component: tiltlink's first one precedes its HEARTBEAT
                state.statustexts.append(str(fields.get("text", "")).rstrip("\x00"))
            if state.is_autopilot and not state.is_tiltlink:
                if name != "ATTITUDE":
                    return
                state.roll_rad = float(fields["roll"])  # shown as the autopilot's, never as tiltlink's
                state.pitch_rad = float(fields["pitch"])
                state.time_boot_ms = int(fields["time_boot_ms"])
                state.attitude_s = now
            elif not state.is_tiltlink:
                return  # anyone else's ATTITUDE is never shown
            elif name == "ATTITUDE":
                state.roll_rad = float(fields["roll"])
                state.pitch_rad = float(fields["pitch"])
                state.time_boot_ms = int(fields["time_boot_ms"])
                state.attitude_s = now
                state.attitude_times_s.append(now)
                if state.first_attitude_s is None:
                    state.first_attitude_s = now
                while state.attitude_times_s and now - state.attitude_times_s[0] > RATE_WINDOW_S:
                    state.attitude_times_s.popleft()
            elif name == "NAMED_VALUE_FLOAT" and str(fields.get("name", "")).rstrip("\x00") == "TILT_DIFF":
                state.tilt_diff_deg = float(fields["value"])
                state.tilt_diff_s = now
            elif name == "NAMED_VALUE_FLOAT" and str(fields.get("name", "")).startswith("TILT_"):
                state.full_range_deg[str(fields["name"])] = float(fields["value"])
            elif name == "VIBRATION":
                state.vibration_m_s2 = tuple(float(fields[f"vibration_{a}"]) for a in "xyz")  # type: ignore[assignment]
                state.clipping = int(fields["clipping_0"])
                state.vibration_s = now
            elif name == "PARAM_VALUE" and fields.get("param_id") == "TILT_RATE_HZ":
                state.output_rate_hz = float(fields["param_value"])
            listeners = list(self.listeners)
        for listener in listeners:
            listener(state, name, fields, now)

    def should_ask_rate(self, key: tuple[int, int], every_s: float = 1.0) -> bool:
        """True (and noted) when TILT_RATE_HZ is unknown and was not asked for within every_s."""
        now = self._clock()
        with self._lock:
            state = self.components[key]
            if state.output_rate_hz is not None:
                return False
            if state.rate_asked_s is not None and now - state.rate_asked_s < every_s:
                return False
            state.rate_asked_s = now
            return True

    def snapshot(self) -> list[ComponentState]:
        with self._lock:
            return [
                dataclass_copy(s) for s in sorted(self.components.values(), key=lambda s: (s.system_id, s.component_id))
            ]


def dataclass_copy(state: ComponentState) -> ComponentState:
    copy = ComponentState(**{k: v for k, v in state.__dict__.items()})
    copy.attitude_times_s = deque(state.attitude_times_s)
    copy.statustexts = deque(state.statustexts, maxlen=STATUSTEXTS_SHOWN)
    copy.full_range_deg = dict(state.full_range_deg)
    return copy


def autopilot_of(tiltlink: ComponentState, states: list[ComponentState]) -> ComponentState | None:
    """The autopilot a tiltlink component compares with: its own system's, else the only one heard."""
    autopilots = [s for s in states if s.is_autopilot and not s.is_tiltlink]
    same = [s for s in autopilots if s.system_id == tiltlink.system_id]
    if same:
        return same[0]
    return autopilots[0] if len(autopilots) == 1 else None


__all__ = [
    "DIFF_STALE_S",
    "LINK_LOST_AFTER_S",
    "MAV_AUTOPILOT_INVALID",
    "MAV_STATE_ACTIVE",
    "MAV_STATE_NAMES",
    "MAV_TYPE_ONBOARD_CONTROLLER",
    "RATE_WINDOW_S",
    "STATUSTEXTS_SHOWN",
    "ComponentState",
    "Watch",
    "autopilot_of",
    "dataclass_copy",
]
