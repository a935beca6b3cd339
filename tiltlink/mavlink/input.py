"""The input side: poll() reads within a time budget, answers parameters and commands, hears the autopilot.

**No packet stops the loop** (issue 16). Input takes at most ``_POLL_BUDGET_NS`` (20 % of a tick,
1-4 ms) per tick period, shared by that period's polls, the apply of parameter sets included
(reading stops early by the last apply's time), and ``_MAX_MESSAGES_PER_POLL`` messages per poll;
the rest waits in the socket (a flood is shed by the kernel, not by the attitude). A handler that
raises is logged (one line, at most one per 10 s), counted in ``counters.input_errors`` and
answered (COMMAND_ACK FAILED, or the parameter's unchanged PARAM_VALUE); PARAM_SETs of one poll
rebuild the filters once (``ParamTable.begin_batch``). The counters keep the longest poll and
apply, so a stall can be placed. With signing on, a message not signed with our key is counted in
``counters.signature_rejected`` and logged at most once per 10 s.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.config import MavlinkSettings
from tiltlink.mavlink.autopilot import AutopilotState
from tiltlink.mavlink.commands import MAV_RESULT_DENIED, MAV_RESULT_FAILED, Commands
from tiltlink.mavlink.connection import ERROR_LOG_INTERVAL_S, MavlinkConnection
from tiltlink.mavlink.link import Link, one_line
from tiltlink.mavlink.params import LogThrottle, ParamTable

logger = logging.getLogger(__name__)

_MAX_MESSAGES_PER_POLL = 1000  # poll() stops draining after this many, so a flood cannot stall the loop
_POLL_BUDGET_NS = (1_000_000, 4_000_000)  # ... or after 20 % of a tick period, within these bounds; the rest waits
_PARAM_REQUEST_KINDS = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")
_COMMAND_KINDS = ("COMMAND_LONG", "COMMAND_INT")
_HANDLED_KINDS = frozenset((*_PARAM_REQUEST_KINDS, *_COMMAND_KINDS))
_AUTOPILOT_KINDS = frozenset(("HEARTBEAT", "EXTENDED_SYS_STATE", "ATTITUDE"))  # what is heard from the autopilot
_AUTOPILOT_ATTITUDES = 1024  # the autopilot's ATTITUDEs kept between take_autopilot_attitudes() calls
_EARLY_REQUESTS = 32  # PARAM/COMMAND requests kept while the services are not attached yet


def _param_name(param_id: Any) -> str:
    """PARAM_* param_id as text: char[16], NUL-padded, not terminated when 16 long (bytes or str from pymavlink)."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return str(param_id).split("\x00", 1)[0]


class MavlinkInput(MavlinkConnection):
    """A connection's input: poll() reads and answers; attach() gives it the parameters and commands to serve.

    Calling poll() before open() is a programming error (RuntimeError).
    """

    def __init__(self, settings: MavlinkSettings) -> None:
        super().__init__(settings)
        self._signature_log_s: float | None = None
        self._signature_rejected_since_log = 0
        # Services (attach()): parameters and commands addressed to us, answered from poll().
        self._params: ParamTable | None = None
        self._commands: Commands | None = None
        # Requests that came before attach() (the sensor not open yet): answered on attach().
        self._early: deque[Any] = deque(maxlen=_EARLY_REQUESTS)
        self._gcs_sources: set[tuple[int, int]] = set()  # (system, component) that sent a GCS HEARTBEAT
        self._tick_period_us = 0
        self._budget_start_ns = 0  # the input budget's tick period: when it began, and what polls spent of it
        self._budget_used_ns = 0
        self._apply_reserve_ns = 0  # the last apply of parameter sets took this long (at most half the budget)
        self._listed: set[tuple[int, int]] = set()  # sources whose PARAM_REQUEST_LIST this poll answered
        self._input_log = LogThrottle()  # handler failures
        self._refused_log = LogThrottle()  # refused PARAM_SETs
        self.autopilot = AutopilotState(settings.system_id)  # its type, armed, landed state (the airborne guard)
        self._autopilot_attitudes: deque[tuple[int, float, float]] = deque(maxlen=_AUTOPILOT_ATTITUDES)

    # ------------------------------------------------------------------ receiving

    def poll(self) -> None:
        """Reads every message waiting (bounded), adopts the autopilot's system id, flushes STATUSTEXT.

        With nothing to read (``Link.idle``) and no STATUSTEXT waiting, it returns at once: no budget
        spent, not timed in the counters.
        """
        link, _ = self._require_open()
        if link is None:
            self._maybe_reconnect()
            link = self._link
            if link is None:
                return  # pending STATUSTEXTs wait for the link
        if not self._pending and link.idle():  # the usual tick: nothing to read, handle, apply or flush
            return
        start_ns, start_cpu_ns = time.monotonic_ns(), time.thread_time_ns()
        deadline_ns = self._input_deadline_ns(start_ns)
        params = self._params
        if params is not None:
            params.begin_batch()  # the poll's parameter sets reach the running process once, at the end
        self._listed.clear()
        try:  # reading stops early enough to leave the apply its time, as the last one took
            self._drain(link, deadline_ns - (self._apply_reserve_ns if params is not None else 0))
        finally:
            if params is not None:
                self._end_batch(params)
        if self._link is not None:
            self._flush_statustext()
        end_ns = time.monotonic_ns()
        self._budget_used_ns += end_ns - start_ns
        c = self.counters
        c.poll_max_ns = max(c.poll_max_ns, end_ns - start_ns)
        c.poll_max_cpu_ns = max(c.poll_max_cpu_ns, time.thread_time_ns() - start_cpu_ns)

    def _input_deadline_ns(self, now_ns: int) -> int:
        """When this poll must stop reading: the input budget is 20 % of a tick (1-4 ms) per tick period.

        Shared by every poll() of one tick period, however often the loop wakes (a short
        ``[sensor] block_s``, the sensor down), and spent by the whole poll: reading, handling,
        applying parameter sets, flushing STATUSTEXT.
        """
        low, high = _POLL_BUDGET_NS
        period_ns = self._tick_period_us * 1000
        budget_ns = min(high, max(low, period_ns // 5))
        if now_ns - self._budget_start_ns >= max(period_ns, budget_ns):  # a new tick period: the whole budget
            self._budget_start_ns, self._budget_used_ns = now_ns, 0
        return now_ns + budget_ns - self._budget_used_ns

    def _drain(self, link: Link, deadline_ns: int) -> None:
        """Reads and handles messages until none is waiting, the message budget is spent or deadline_ns is reached.

        The deadline is checked before every message; a poll whose budget is already spent reads none.
        """
        for n in range(_MAX_MESSAGES_PER_POLL + 1):
            if n == _MAX_MESSAGES_PER_POLL or time.monotonic_ns() >= deadline_ns:
                if n:  # stopped with input (probably) still waiting: it waits for the next poll, or the kernel sheds it
                    self.counters.polls_over_budget += 1
                return
            try:
                msg = link.recv()
            except OSError as exc:
                self.counters.read_errors += 1
                self._log_error("read", one_line(exc))
                if self._reconnectable:
                    self._link_lost(one_line(exc))
                return
            except Exception as exc:  # pymavlink's parser on hostile bytes: never stops the loop
                self._input_failed(None, exc)
                continue
            if link.lost:
                self._link_lost(link.last_error)
                return
            if msg is None:
                return
            self.counters.received += 1
            try:
                self._handle(msg)
            except Exception as exc:  # one message's handler must never stop the loop (issue 16)
                self._input_failed(msg, exc)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            if self._signing_key is not None and msg.reason == "Invalid signature":
                self._signature_rejected()
        elif kind == "HEARTBEAT":
            if msg.type == mavlink2.MAV_TYPE_GCS:
                self._gcs_sources.add((msg.get_srcSystem(), msg.get_srcComponent()))
            self._on_heartbeat(msg)
            self._dispatch(msg)
        elif kind in _HANDLED_KINDS or kind in _AUTOPILOT_KINDS:
            self._dispatch(msg)

    def _end_batch(self, params: ParamTable) -> None:
        start_ns, start_cpu_ns = time.monotonic_ns(), time.thread_time_ns()
        try:
            applied = params.end_batch()
        except Exception as exc:  # applying a set failed: the table is back as it was
            applied = True
            self._input_failed(None, exc)
            for index in range(params.count):  # what every GCS was told is not what runs: correct it
                self._send_param(index)
        if not applied:
            return
        elapsed_ns = time.monotonic_ns() - start_ns
        low, high = _POLL_BUDGET_NS
        self._apply_reserve_ns = min(elapsed_ns, min(high, max(low, self._tick_period_us * 200)) // 2)
        c = self.counters
        c.apply_max_ns = max(c.apply_max_ns, elapsed_ns)
        c.apply_max_cpu_ns = max(c.apply_max_cpu_ns, time.thread_time_ns() - start_cpu_ns)

    def _input_failed(self, msg: Any | None, exc: Exception) -> None:
        """A handler (or the parser) raised: logged (one line, rate-limited), counted, answered; never raised."""
        self.counters.input_errors += 1
        kind = msg.get_type() if msg is not None else "input"
        source = f" from {msg.get_srcSystem()}/{msg.get_srcComponent()}" if msg is not None else ""
        if self._input_log.due():
            logger.error(
                "MAVLink %s%s: handling failed, ignored: %s: %s%s",
                kind,
                source,
                type(exc).__name__,
                one_line(exc),
                self._input_log.suffix(),
            )
        logger.debug("MAVLink %s%s: handler traceback", kind, source, exc_info=exc)
        if msg is None:
            return
        try:
            if kind in _COMMAND_KINDS:
                self._ack(msg, MAV_RESULT_FAILED)
            elif kind == "PARAM_SET" and self._params is not None:
                index = self._params.index_of(_param_name(msg.param_id))
                if index is not None:
                    self._send_param(index)
        except Exception as answer_exc:  # the answer failed too (counted above): nothing more to do
            logger.debug("MAVLink %s: the answer failed too: %s", kind, one_line(answer_exc))

    # ------------------------------------------------------------------ services (params, commands)

    def attach(self, params: ParamTable | None, commands: Commands | None, tick_period_us: int = 0) -> None:
        """Answers the parameter protocol from params and COMMAND_LONG/COMMAND_INT from commands, in poll()."""
        self._params = params
        self._commands = commands
        self._tick_period_us = tick_period_us
        early, self._early = list(self._early), deque(maxlen=_EARLY_REQUESTS)
        for msg in early:  # late rather than never: a GCS that asked during start-up gets its answer
            try:
                self._dispatch(msg)
            except Exception as exc:  # as in poll(): never stops the loop
                self._input_failed(msg, exc)

    def set_tick_period_us(self, tick_period_us: int) -> None:
        self._tick_period_us = tick_period_us

    def _addressed_to_us(self, target_system: int, target_component: int, broadcast_component: bool) -> bool:
        if target_system not in (0, self.system_id):
            return False
        if target_component == self._settings.component_id:
            return True
        return broadcast_component and target_component == mavlink2.MAV_COMP_ID_ALL

    def _may_change(self, msg: Any) -> bool:
        """PARAM_SET and COMMAND_LONG are obeyed from our own system or a GCS, unless any system may.

        A GCS is a source that sent a HEARTBEAT of type GCS, or one with the component id ground
        stations use (MAV_COMP_ID_MISSIONPLANNER, 190: QGroundControl, MAVSDK), whose first
        request may arrive before its first HEARTBEAT.
        """
        if self._settings.accept_commands_from_any_system:
            return True
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        is_gcs = source in self._gcs_sources or source[1] == mavlink2.MAV_COMP_ID_MISSIONPLANNER
        return source[0] == self.system_id or is_gcs

    def _dispatch(self, msg: Any) -> None:
        """Answers the parameter protocol and COMMAND_LONG/COMMAND_INT addressed to us (params: also component 0);
        HEARTBEAT and EXTENDED_SYS_STATE go to ``autopilot``, the autopilot's ATTITUDE to the cross-check."""
        kind = msg.get_type()
        if kind in _AUTOPILOT_KINDS:
            self._hear_autopilot(kind, msg)
            return
        if kind not in _HANDLED_KINDS:
            return
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (self.system_id, self._settings.component_id):
            return  # our own, echoed back by a router
        is_command = kind in _COMMAND_KINDS
        if not self._addressed_to_us(msg.target_system, msg.target_component, broadcast_component=not is_command):
            return
        if is_command:
            if self._commands is not None:
                self._on_command(msg)
            else:
                self._early.append(msg)
            return
        params = self._params
        if params is None:
            self._early.append(msg)
            return
        if kind == "PARAM_REQUEST_LIST":
            source = (msg.get_srcSystem(), msg.get_srcComponent())
            if source in self._listed:
                return  # asked again within one poll: the list just sent answers both
            self._listed.add(source)
            _, mav = self._require_open()
            self._send_together([self._param_value(mav, index) for index in range(params.count)])
            return
        index = params.index_of(_param_name(msg.param_id))
        if kind == "PARAM_REQUEST_READ" and msg.param_index >= 0:
            index = msg.param_index if msg.param_index < params.count else None
        if index is None:
            return  # not ours: with a broadcast target another component may own it
        if kind == "PARAM_SET":
            self._param_set(params, index, msg)
        self._send_param(index)  # PARAM_SET: the value now, changed or (refused) unchanged

    def _hear_autopilot(self, kind: str, msg: Any) -> None:
        """HEARTBEAT / EXTENDED_SYS_STATE to AutopilotState, the autopilot's ATTITUDE kept; host arrival time."""
        state, now_ns = self.autopilot, time.monotonic_ns()
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        known = self._settings.system_id != 0 or self._adopted_system_id is not None
        state.set_own((self.system_id, self._settings.component_id), same_system=known)
        if kind == "HEARTBEAT":
            state.heartbeat(*source, msg.type, msg.autopilot, msg.base_mode, now_ns)
        elif kind == "EXTENDED_SYS_STATE":
            state.extended_sys_state(*source, msg.landed_state, now_ns)
        elif state.is_autopilot(*source, now_ns):  # ATTITUDE: the autopilot's only, never ours or a companion's
            self._autopilot_attitudes.append((now_ns, float(msg.roll), float(msg.pitch)))

    def take_autopilot_attitudes(self) -> list[tuple[int, float, float]]:
        """The autopilot's ATTITUDEs heard since the last call: (host arrival ns, roll rad, pitch rad), in order."""
        taken = list(self._autopilot_attitudes)
        self._autopilot_attitudes.clear()
        return taken

    def _param_set(self, params: ParamTable, index: int, msg: Any) -> None:
        name = params.get(index)[0]
        if not self._may_change(msg):
            reason = f"from system {msg.get_srcSystem()}, not a GCS"
        elif msg.param_type != mavlink2.MAV_PARAM_TYPE_REAL32:  # ours are all REAL32: another type's bytes
            reason = f"param_type {msg.param_type}, not MAV_PARAM_TYPE_REAL32 ({mavlink2.MAV_PARAM_TYPE_REAL32})"
        else:
            outcome = params.set(name, float(msg.param_value))
            assert outcome is not None  # index came from the table
            if outcome.accepted:
                return
            reason = outcome.reason
        self.counters.params_refused += 1
        if self._refused_log.due():
            logger.warning("PARAM_SET %s = %r refused: %s%s", name, msg.param_value, reason, self._refused_log.suffix())

    def _on_command(self, msg: Any) -> None:
        """COMMAND_LONG or COMMAND_INT (x and y, int32, as param5 and param6) -> COMMAND_ACK."""
        assert self._commands is not None
        if msg.get_type() == "COMMAND_INT":
            params7 = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        else:
            params7 = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        result = self._commands.handle(msg.command, params7) if self._may_change(msg) else MAV_RESULT_DENIED
        self._ack(msg, result)

    def _ack(self, msg: Any, result: int) -> None:
        _, mav = self._require_open()
        self._send(mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def send_param(self, index: int) -> None:
        """PARAM_VALUE for one parameter, e.g. after a change made here (level calibration), so every GCS sees it."""
        if self._params is not None:
            self._send_param(index)

    def _send_param(self, index: int) -> None:
        _, mav = self._require_open()
        self._send(self._param_value(mav, index))

    def _param_value(self, mav: mavlink2.MAVLink, index: int) -> Any:
        assert self._params is not None
        name, value = self._params.get(index)
        count = self._params.count
        return mav.param_value_encode(name.encode("ascii"), value, mavlink2.MAV_PARAM_TYPE_REAL32, count, index)

    def _on_heartbeat(self, msg: Any) -> None:
        if self._settings.system_id != 0 or self._adopted_system_id is not None:
            return
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or source[0] == 0:
            return
        if source == (self.system_id, self._settings.component_id):
            return  # our own, echoed back by a router
        self._adopted_system_id = source[0]
        link, mav = self._require_open()
        mav.srcSystem = source[0]
        if link is not None:
            link.conn.source_system = source[0]  # what mavutil would use if it ever rebuilt conn.mav
        logger.info("adopted system id %d from the autopilot's HEARTBEAT (component %d)", source[0], source[1])

    def _signature_rejected(self) -> None:
        """Counts a message ignored by signing; logs at most one warning per ERROR_LOG_INTERVAL_S."""
        self.counters.signature_rejected += 1
        self._signature_rejected_since_log += 1
        now = time.monotonic()
        if self._signature_log_s is not None and now - self._signature_log_s < ERROR_LOG_INTERVAL_S:
            return
        mav = self._mav
        bad_key = getattr(mav, "bad_key", 0)
        replayed = getattr(mav, "replayed", 0)
        logger.warning(
            "MAVLink %s: ignored %d message(s) not signed with our key (so far: %d unsigned, %d other key, "
            "%d replayed)",
            self._settings.connect,
            self._signature_rejected_since_log,
            self.counters.signature_rejected - bad_key - replayed,
            bad_key,
            replayed,
        )
        self._signature_log_s = now
        self._signature_rejected_since_log = 0


__all__ = ["MavlinkInput"]
