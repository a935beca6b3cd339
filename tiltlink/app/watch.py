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
import threading
import time
from typing import Any, TextIO

from tiltlink.app.watch_model import ComponentState, Watch, autopilot_of
from tiltlink.app.watch_render import render
from tiltlink.app.watch_rerun import RerunStream
from tiltlink.errors import InputError, OutputError

logger = logging.getLogger(__name__)

DIFF_WAIT_S = 3.0  # --once beside an autopilot: waits this long after tiltlink's first ATTITUDE for a TILT_DIFF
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
    stream = RerunStream() if rerun else None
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


__all__ = ["mavsdk_url", "watch"]
