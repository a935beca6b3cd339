"""`tiltlink watch`: a ground-station view of every tiltlink component on a MAVLink link (MAVSDK).

MAVSDK connects as a ground station. Its Telemetry plugin keys attitude by *system*, so on a
vehicle where tiltlink shares the autopilot's system id it would show the autopilot's ATTITUDE.
Instead every message is taken raw (MAVSDK's MavlinkDirect plugin, one subscription per system),
with its source component, and a component counts as tiltlink when its HEARTBEAT has type
ONBOARD_CONTROLLER and autopilot INVALID (what tiltlink sends). Only those components' ATTITUDE,
NAMED_VALUE_FLOAT TILT_PITCH/TILT_ROLL/TILT_DIFF, STATUSTEXT and HEARTBEAT are shown as tiltlink's.
The autopilot (as tiltlink/mavlink/autopilot.py identifies it: a HEARTBEAT with a real autopilot
type, component 1 preferred) is shown beside it, labelled as the autopilot's, for the cross-check
(issue 20); everything else is listed as "not tiltlink".

Shown per component: aeronautical roll/pitch (ATTITUDE) and the paper's full-range roll/pitch
(TILT_ROLL/TILT_PITCH), the autopilot's roll/pitch (its ATTITUDE) and tiltlink's difference to it
(TILT_DIFF, with its age: tiltlink sends it only while it compares), a text attitude indicator,
the ATTITUDE rate against the output rate (TILT_RATE_HZ, read once with PARAM_REQUEST_READ) and
the share of ticks not published (rejected by eq. 13, or lost on the link), link state (time
since the last HEARTBEAT), sensor state (HEARTBEAT system_status), and the last STATUSTEXTs.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np

from tiltlink.config import RerunSettings
from tiltlink.errors import InputError, OutputError
from tiltlink.mavlink.autopilot import AutopilotState

logger = logging.getLogger(__name__)

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_NAMES = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL", 6: "EMERGENCY"}
MAV_STATE_ACTIVE = 4
LINK_LOST_AFTER_S = 3.0  # no HEARTBEAT for this long: the link is shown as lost
RATE_WINDOW_S = 2.0  # ATTITUDE rate and not-published share over this window
STATUSTEXTS_SHOWN = 4
DIFF_WAIT_S = 3.0  # --once beside an autopilot: waits this long after tiltlink's first ATTITUDE for a TILT_DIFF
DIFF_STALE_S = 2.0  # TILT_DIFF comes at 1-5 Hz while tiltlink compares: older than this, it is not comparing now
_GCS_SYSTEM_ID = 245  # MAVSDK's ground-station ids
_GCS_COMPONENT_ID = 190


def mavsdk_url(connect: str) -> str:
    """A pymavlink connection string (udpin:HOST:PORT, udpout:, tcp:, tcpin:, DEV,BAUD) as a MAVSDK URL.

    MAVSDK URLs (udpin://HOST:PORT, tcpout://, serial:///dev/X:BAUD) are passed through.
    """
    if "://" in connect:
        return connect
    if connect.startswith("/"):
        device, _, baud = connect.partition(",")
        return f"serial://{device}:{baud or 115200}"
    scheme, sep, rest = connect.partition(":")
    schemes = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcpout", "tcpin": "tcpin"}
    if not sep or scheme not in schemes or ":" not in rest:
        raise InputError(
            f"--connect {connect!r}: must be udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
            "DEVICE,BAUD or a MAVSDK URL (udpin://0.0.0.0:14550)"
        )
    return f"{schemes[scheme]}://{rest}"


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


# ----------------------------------------------------------------------------- drawing


def attitude_indicator(roll_rad: float, pitch_rad: float, width: int = 33, height: int = 9) -> list[str]:
    """An artificial horizon in text: sky ' ', ground '.', horizon '=', the aircraft '-o-' in the middle.

    Aeronautical signs: right wing down (positive roll) tilts the horizon up on the right; nose up
    (positive pitch) moves it down. Each row is 10 deg of pitch; characters are about twice as
    tall as wide, which the slope allows for. Upside down (|roll| > 90 deg) swaps sky and ground.
    """
    deg_per_row = 10.0
    cx, cy = (width - 1) / 2, (height - 1) / 2
    slope = math.tan(roll_rad) / 2.0  # rows per column
    shift = math.degrees(pitch_rad) / deg_per_row
    inverted = math.cos(roll_rad) < 0
    rows = []
    for r in range(height):
        line = []
        for c in range(width):
            horizon_row = cy + shift - slope * (c - cx) * (-1 if inverted else 1)
            below = r > horizon_row + 0.5
            above = r < horizon_row - 0.5
            ground = below if not inverted else above
            line.append("=" if not (below or above) else ("." if ground else " "))
        rows.append("".join(line))
    mid = rows[int(cy)]
    c0 = int(cx) - 1
    rows[int(cy)] = mid[:c0] + "-o-" + mid[c0 + 3 :]
    return ["|" + row + "|" for row in rows]


def _deg(value: float | None) -> str:
    return "    ---" if value is None else f"{math.degrees(value):+7.2f}"


def autopilot_of(tiltlink: ComponentState, states: list[ComponentState]) -> ComponentState | None:
    """The autopilot a tiltlink component compares with: its own system's, else the only one heard."""
    autopilots = [s for s in states if s.is_autopilot and not s.is_tiltlink]
    same = [s for s in autopilots if s.system_id == tiltlink.system_id]
    if same:
        return same[0]
    return autopilots[0] if len(autopilots) == 1 else None


def _age(now_s: float, then_s: float | None) -> str:
    return "" if then_s is None else f"  ({now_s - then_s:.1f} s ago)"


def crosscheck_lines(s: ComponentState, autopilot: ComponentState | None, now_s: float) -> list[str]:
    """The autopilot's attitude (its ATTITUDE, as its own) and tiltlink's TILT_DIFF to it, with their ages."""
    if autopilot is None:
        lines = [f"  autopilot (ATTITUDE)     ---  (no autopilot HEARTBEAT heard on system {s.system_id})"]
    else:
        heard = autopilot.last_heartbeat_s is not None and now_s - autopilot.last_heartbeat_s <= LINK_LOST_AFTER_S
        where = f"system {autopilot.system_id} component {autopilot.component_id}"
        lines = [
            f"  autopilot (ATTITUDE)     roll {_deg(autopilot.roll_rad)} deg  pitch {_deg(autopilot.pitch_rad)} deg"
            f"  ({where}{'' if heard else ', link LOST'})" + _age(now_s, autopilot.attitude_s)
        ]
    if s.tilt_diff_deg is None:
        lines.append("  difference (TILT_DIFF)       ---  (not sent: no valid tick beside a fresh autopilot ATTITUDE)")
    else:
        age = now_s - (s.tilt_diff_s if s.tilt_diff_s is not None else now_s)
        state = "" if age <= DIFF_STALE_S else ", STALE: not comparing now"
        lines.append(f"  difference (TILT_DIFF)   {s.tilt_diff_deg:7.2f} deg  ({age:.1f} s ago{state})")
    return lines


def render(states: list[ComponentState], now_s: float, where: str) -> str:
    """The snapshot text: one block per tiltlink component, then the components that are not tiltlink."""
    tiltlinks = [s for s in states if s.is_tiltlink]
    others = [s for s in states if not s.is_tiltlink]
    lines = [f"tiltlink watch on {where}: {len(tiltlinks)} tiltlink component(s), {len(others)} other(s)"]
    for s in tiltlinks:
        age = None if s.last_heartbeat_s is None else now_s - s.last_heartbeat_s
        link = "LOST" if age is None or age > LINK_LOST_AFTER_S else "OK"
        sensor = "OK" if s.system_status == MAV_STATE_ACTIVE else "NO VALID TILT"
        status = MAV_STATE_NAMES.get(s.system_status, str(s.system_status))
        lines.append("")
        lines.append(
            f"system {s.system_id} component {s.component_id} (tiltlink)  link {link}"
            + (f" (heartbeat {age:.1f} s ago)" if age is not None else "")
            + f"  sensor {sensor} ({status})"
        )
        rate = s.attitude_rate_hz(now_s)
        missing = s.not_published_percent(now_s)
        of = f" of {s.output_rate_hz:g} Hz" if s.output_rate_hz else ""
        lines.append(
            f"  ATTITUDE {rate:5.1f} Hz{of}  not published (rejected or lost) "
            + ("  ---" if missing is None else f"{missing:5.1f} %")
        )
        lines.append(f"  aeronautical (ATTITUDE)  roll {_deg(s.roll_rad)} deg  pitch {_deg(s.pitch_rad)} deg")
        fr_roll, fr_pitch = s.full_range_deg.get("TILT_ROLL"), s.full_range_deg.get("TILT_PITCH")
        lines.append(
            "  full range (paper)       roll "
            + ("    ---" if fr_roll is None else f"{fr_roll:+7.2f}")
            + " deg  pitch "
            + ("    ---" if fr_pitch is None else f"{fr_pitch:+7.2f}")
            + " deg"
        )
        lines.extend(crosscheck_lines(s, autopilot_of(s, states), now_s))
        if s.vibration_m_s2 is None:
            lines.append("  VIBRATION                ---  (tiltlink sends it with [mavlink] vibration_hz > 0)")
        else:
            vx, vy, vz = s.vibration_m_s2
            lines.append(
                f"  VIBRATION (VIBE, m/s²)   x {vx:6.2f}  y {vy:6.2f}  z {vz:6.2f}  clipped samples {s.clipping}"
                + (f"  ({now_s - s.vibration_s:.1f} s ago)" if s.vibration_s is not None else "")
            )
        if s.roll_rad is not None and s.pitch_rad is not None:
            lines.extend("  " + row for row in attitude_indicator(s.roll_rad, s.pitch_rad))
        for text in s.statustexts:
            lines.append(f"  STATUSTEXT {text}")
    for s in others:
        lines.append(
            f"not tiltlink: system {s.system_id} component {s.component_id} (HEARTBEAT type {s.mav_type}, "
            f"autopilot {s.autopilot})" + (": the autopilot" if s.is_autopilot else "")
        )
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- MAVSDK


class _Link:
    """MAVSDK as a ground station: one MavlinkDirect subscription per system seen."""

    def __init__(self, url: str, watch: Watch) -> None:
        import mavsdk  # here: the CLI's other commands do not need the native library

        self._mavsdk = mavsdk
        from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage

        self._direct_cls, self._message_cls = MavlinkDirect, MavlinkMessage
        self._watch = watch
        mavsdk.log_subscribe(_mavsdk_log)  # MAVSDK's own log lines into logging, not over the screen
        self._configuration = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        self._gcs = mavsdk.Mavsdk(self._configuration)
        self._systems: dict[int, tuple[Any, Any]] = {}
        result = self._gcs.add_any_connection(url)
        if result != mavsdk.ConnectionResult.SUCCESS:
            self.close()
            raise OutputError(f"--connect {url}: MAVSDK cannot open it: {result.name}")

    def poll(self) -> None:
        """Subscribes to new systems; asks each new tiltlink component for TILT_RATE_HZ once."""
        for system in self._gcs.get_systems():
            sid = system.get_system_id()
            if sid in self._systems:
                system.destroy()
                continue
            direct = self._direct_cls(system)
            direct.subscribe_message("", self._on_message)
            self._systems[sid] = (system, direct)
        for state in self._watch.snapshot():
            if state.is_tiltlink and state.output_rate_hz is None and state.system_id in self._systems:
                self._request_rate(state)

    def _request_rate(self, state: ComponentState) -> None:
        key = (state.system_id, state.component_id)
        if not self._watch.should_ask_rate(key):  # again each second: a lossy link may drop the answer
            return
        _, direct = self._systems[state.system_id]
        fields = {
            "target_system": state.system_id,
            "target_component": state.component_id,
            "param_id": "TILT_RATE_HZ",
            "param_index": -1,
        }
        message = self._message_cls(
            message_name="PARAM_REQUEST_READ",
            system_id=_GCS_SYSTEM_ID,
            component_id=_GCS_COMPONENT_ID,
            target_system_id=state.system_id,
            target_component_id=state.component_id,
            fields_json=json.dumps(fields),
        )
        try:
            direct.send_message(message)
        except self._mavsdk.MavsdkError as exc:
            logger.debug("PARAM_REQUEST_READ to %s: %s", key, exc)

    def _on_message(self, message: Any, _user: Any) -> None:
        try:
            fields = json.loads(message.fields_json)
        except ValueError:
            return
        self._watch.on_message(message.message_name, message.system_id, message.component_id, fields)

    def close(self) -> None:
        for system, direct in self._systems.values():
            direct.destroy()
            system.destroy()
        self._systems.clear()
        self._gcs.destroy()
        self._configuration.destroy()
        self._mavsdk.log_unsubscribe()


def _mavsdk_log(level: Any, message: str, file: str | None, line: int) -> bool:
    """MAVSDK log callback: its errors as warnings, the rest (retries, discovery) as debug."""
    logger.log(logging.WARNING if level.name in ("ERR", "ERROR") else logging.DEBUG, "MAVSDK: %s", message)
    return True


class _RerunStream:
    """--rerun: what the first tiltlink component sends, as ticks on tiltlink's own entity paths (live),
    with the autopilot's ATTITUDE (angles/autopilot/) and TILT_DIFF (crosscheck/difference_deg).

    Both on tiltlink's clock (its time_boot_ms): the autopilot's ATTITUDE is placed by its arrival,
    less tiltlink's boot time on the host clock (the smallest arrival - time_boot_ms of its ATTITUDE
    seen, so one link delay early at most).
    """

    def __init__(self, settings: RerunSettings | None = None) -> None:
        from tiltlink.rerun.logger import RerunLogger

        self._logger = RerunLogger(settings or RerunSettings(sink="live"), recording_name="tiltlink-watch")
        self._logger.open()
        self._key: tuple[int, int] | None = None
        self._autopilot_key: tuple[int, int] | None = None
        self._boot_ns: int | None = None  # tiltlink's time_boot 0 on the host clock

    def __call__(self, state: ComponentState, name: str, fields: dict[str, Any], arrival_s: float) -> None:
        key = (state.system_id, state.component_id)
        if state.is_autopilot and not state.is_tiltlink:
            if name == "ATTITUDE":
                self._autopilot_attitude(key, fields, arrival_s)
            return
        if name == "NAMED_VALUE_FLOAT" and key == self._key and str(fields.get("name", "")).startswith("TILT_DIFF"):
            nan = np.full(1, np.nan)
            t_ns = np.array([int(fields["time_boot_ms"]) * 1_000_000], dtype=np.int64)
            self._logger.log_crosscheck(t_ns, 0, nan, nan, np.array([float(fields["value"])]))
            return
        if name != "ATTITUDE":
            return
        if self._key is None:
            self._key = key
        if key != self._key:
            return
        boot_ns = round(arrival_s * 1e9) - int(fields["time_boot_ms"]) * 1_000_000
        self._boot_ns = boot_ns if self._boot_ns is None else min(self._boot_ns, boot_ns)
        from tiltlink.core import tilt
        from tiltlink.samples import BlockResult, SampleBlock, TickBatch

        roll, pitch = np.array([float(fields["roll"])]), np.array([float(fields["pitch"])])
        m = tilt.gravity_from_roll_pitch(roll, pitch)
        pitch_deg, roll_deg = tilt.seed_angles_deg(m)
        for axis, field_name in (("TILT_PITCH", "pitch"), ("TILT_ROLL", "roll")):
            if axis in state.full_range_deg:  # the paper's angles as sent (ATTITUDE cannot carry |pitch| > 90)
                (pitch_deg if field_name == "pitch" else roll_deg)[0] = state.full_range_deg[axis]
        t_ns = np.array([int(fields["time_boot_ms"]) * 1_000_000], dtype=np.int64)
        rates = np.array([[float(fields["rollspeed"]), float(fields["pitchspeed"]), 0.0]])
        ticks = TickBatch(
            t_mono_ns=t_ns,
            m_tilt=m,
            pitch_deg=pitch_deg,
            roll_deg=roll_deg,
            mav_roll_rad=roll,
            mav_pitch_rad=pitch,
            quaternion=tilt.zero_yaw_quaternion(roll, pitch),
            rate_frd_rad_s=rates,
            norm=np.ones(1),
            valid=np.ones(1, dtype=bool),
            reason=np.array([""], dtype=object),
        )
        empty = SampleBlock(np.zeros(0, np.int64), np.zeros((0, 3)))
        self._logger.log(BlockResult(empty, np.zeros((0, 3)), np.zeros((0, 3)), ticks), epoch_ns=0)

    def _autopilot_attitude(self, key: tuple[int, int], fields: dict[str, Any], arrival_s: float) -> None:
        """The autopilot's ATTITUDE at its arrival on tiltlink's clock (once tiltlink's ATTITUDE gave the offset)."""
        if self._key is None or self._boot_ns is None:
            return
        if self._autopilot_key is None or (self._autopilot_key[0] != self._key[0] and key[0] == self._key[0]):
            self._autopilot_key = key  # its own system's autopilot preferred
        if key != self._autopilot_key:
            return
        t_ns = np.array([round(arrival_s * 1e9) - self._boot_ns], dtype=np.int64)
        roll, pitch = (np.array([math.degrees(float(fields[f]))]) for f in ("roll", "pitch"))
        self._logger.log_crosscheck(t_ns, 0, roll, pitch, np.full(1, np.nan))

    def close(self) -> None:
        self._logger.close()


def _ready(s: ComponentState, states: list[ComponentState], now_s: float) -> bool:
    """--once: a second of ATTITUDE and the output rate; beside an autopilot, its ATTITUDE and a TILT_DIFF too."""
    if s.first_attitude_s is None or now_s - s.first_attitude_s < 1.0 or not s.output_rate_hz:
        return False
    autopilot = autopilot_of(s, states)
    if autopilot is None or s.tilt_diff_deg is not None:
        return True
    return now_s - s.first_attitude_s >= DIFF_WAIT_S  # tiltlink may not hear that autopilot: not for ever


def watch(
    connect: str,
    *,
    once: bool = False,
    timeout_s: float = 5.0,
    rerun: bool = False,
    out: TextIO,
    stop: threading.Event | None = None,
    refresh_s: float = 0.5,
) -> int:
    """Runs the view. --once: waits until every tiltlink component heard has sent a second of ATTITUDE
    (and, beside an autopilot, a TILT_DIFF), or timeout_s passes; prints one snapshot and returns 0,
    or 1 when no tiltlink component was heard."""
    url = mavsdk_url(connect)
    stop = stop or threading.Event()
    state = Watch()
    stream = _RerunStream() if rerun else None
    if stream is not None:
        state.listeners.append(stream)
    link = _Link(url, state)
    try:
        start = time.monotonic()
        next_draw = start
        while not stop.is_set():
            link.poll()
            now = time.monotonic()
            if once:
                snapshot = state.snapshot()
                tiltlinks = [s for s in snapshot if s.is_tiltlink]
                ready = tiltlinks and all(_ready(s, snapshot, now) for s in tiltlinks)
                if ready or now - start >= timeout_s:
                    out.write(render(snapshot, now, url))
                    out.flush()
                    if not tiltlinks:
                        logger.error("no tiltlink component (HEARTBEAT type ONBOARD_CONTROLLER) heard on %s", url)
                        return 1
                    return 0
            elif now >= next_draw:
                out.write("\x1b[H\x1b[2J" + render(state.snapshot(), now, url))
                out.flush()
                next_draw = now + refresh_s
            time.sleep(0.05)
        return 0
    finally:
        link.close()
        if stream is not None:
            stream.close()


__all__ = ["ComponentState", "Watch", "attitude_indicator", "mavsdk_url", "render", "watch"]
