"""The connection: one link kept open, lost and reconnected, written to and counted (MavlinkCounters).

**After open(), no write raises.** Each message's outcome lands in ``MavlinkCounters``; failures
are logged at most once per ``ERROR_LOG_INTERVAL_S``. **A serial port or a ``tcp:`` peer that goes
away comes back by itself.** Missing at open() or lost later (a write or read fails with the device
gone, the peer closes), the link is down: sends count as ``link_down``, STATUSTEXTs wait in their
bounded queue, and the input side's poll() reconnects after ``[mavlink] reconnect_min_s``, doubling
to ``reconnect_max_s``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.config import MavlinkSettings
from tiltlink.errors import OutputError
from tiltlink.mavlink.link import NO_PEER, SENT, SKIPPED, Link, one_line, open_link
from tiltlink.mavlink.signing import load_signing_key, signing_timestamp_now
from tiltlink.mavlink.wire import new_mavlink, statustext_bytes

logger = logging.getLogger(__name__)

STATUSTEXT_QUEUE = 8  # pending STATUSTEXTs kept while rate-limited; the oldest is dropped beyond this
SEVERITIES = {
    "info": mavlink2.MAV_SEVERITY_INFO,
    "notice": mavlink2.MAV_SEVERITY_NOTICE,
    "warning": mavlink2.MAV_SEVERITY_WARNING,
    "error": mavlink2.MAV_SEVERITY_ERROR,
    "critical": mavlink2.MAV_SEVERITY_CRITICAL,
}
DEFAULT_SYSTEM_ID = 1  # used until an autopilot's HEARTBEAT is heard (settings.system_id == 0)
ERROR_LOG_INTERVAL_S = 10.0  # at most one log line per this interval for write/read errors


@dataclass
class MavlinkCounters:
    """What the output did since it was created: diagnostics, kept apart from the messages; never raised."""

    sent: dict[str, int] = field(default_factory=dict)  # messages written to the link, by type name
    unsent: int = 0  # messages not written: no peer yet (udpin, tcpin before a client connects)
    write_errors: int = 0  # messages in writes that failed, timed out or were partial (a tick's are one write)
    skipped: int = 0  # messages not written to serial during the holdoff after a timeout
    statustext_dropped: int = 0  # pending STATUSTEXTs dropped (oldest first) because the queue was full
    received: int = 0  # messages parsed from the link
    read_errors: int = 0  # reads that raised (device gone, connection reset)
    link_down: int = 0  # messages not written because the serial port or TCP peer was gone (reconnecting)
    reconnects: int = 0  # times a lost (or missing at start) serial port or TCP peer was connected again
    signature_rejected: int = 0  # signing on: messages ignored (unsigned, wrong key or replayed)
    input_errors: int = 0  # received messages whose handler raised (logged, answered FAILED; the loop goes on)
    params_refused: int = 0  # PARAM_SETs refused (out of range, not a REAL32, not from a GCS, config check)
    polls_over_budget: int = 0  # polls that stopped at the time or message budget with input still waiting
    # Where the main loop's time goes under input (issue 16's flood): the longest of each since start, ns.
    poll_max_ns: int = 0  # one poll() with input, by the wall clock: reading, handling, applying parameter sets
    poll_max_cpu_ns: int = 0  # one poll() in this thread's CPU time (wall - CPU: the machine's other load)
    apply_max_ns: int = 0  # applying one poll's parameter sets (filter redesign, pipeline reconfigure), wall
    apply_max_cpu_ns: int = 0  # the same in CPU time
    attitude_interval_max_ns: int = 0  # between two writes of a tick's ATTITUDE (stalls, rejected ticks, link down)
    attitude_interval_cpu_ns: int = 0  # this thread's CPU time in that interval (far less: it was not running)


class MavlinkConnection:
    """One MAVLink 2 connection: open, close, reconnect, write messages with their outcome counted; STATUSTEXT.

    Synchronous. After open(), no call raises on a link failure or waits longer than one serial
    write timeout. Writing before open() is a programming error (RuntimeError).
    """

    def __init__(self, settings: MavlinkSettings) -> None:
        self._settings = settings
        self._link: Link | None = None
        self._mav: mavlink2.MAVLink | None = None
        self._adopted_system_id: int | None = None
        self._pending: deque[tuple[int, bytes]] = deque()
        self._last_statustext_s: float | None = None
        self._last_error_log_s: float | None = None
        self._errors_since_log = 0
        self.counters = MavlinkCounters()
        # MAVLink 2 signing: the key (None: off), read now so a bad key or key file is a ConfigError
        # (exit 2) before anything is opened. Never logged.
        self._signing_key = load_signing_key(settings.signing_key, settings.signing_key_file)
        self._reconnect_at_s = 0.0  # while the link is down: when to try again
        self._reconnect_delay_s = settings.reconnect_min_s

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Opens the connection. Raises OutputError (one line, naming the connection) on failure.

        A serial device or a ``tcp:`` peer that is missing is not an error: the output starts with
        the link down and reconnects from poll() (``[mavlink] reconnect_min_s`` doubling to
        ``reconnect_max_s``), as it does when that link is lost later.
        """
        if self._mav is not None:
            raise RuntimeError("MavlinkOutput is already open")
        system_id = self.system_id
        component_id = self._settings.component_id
        mav = new_mavlink(system_id, component_id, self._signing_key)
        try:
            link = open_link(self._settings, mav, system_id)
        except OutputError as exc:
            if not self._reconnectable or isinstance(exc.__cause__, ValueError):  # a malformed string: no retry
                raise
            self._mav = mav
            self._link_lost(str(exc))
            return
        self._mav, self._link = mav, link

    @property
    def _reconnectable(self) -> bool:
        """A serial device or a TCP peer we connect to: when it goes away, we connect again."""
        connect = self._settings.connect
        return connect.startswith("/") or connect.startswith("tcp:")

    @property
    def link_up(self) -> bool:
        return self._link is not None

    def _link_lost(self, reason: str) -> None:
        link, self._link = self._link, None
        if link is not None:
            try:
                link.close()
            except OSError as exc:
                logger.debug("MAVLink %s: closing the lost link: %s", link.description, one_line(exc))
        self._reconnect_delay_s = self._settings.reconnect_min_s
        self._reconnect_at_s = time.monotonic() + self._reconnect_delay_s
        logger.warning("MAVLink %s: link down (%s); reconnecting", self._settings.connect, reason)

    def _maybe_reconnect(self) -> None:
        now = time.monotonic()
        if now < self._reconnect_at_s or self._mav is None:
            return
        try:
            self._link = open_link(self._settings, self._mav, self.system_id)
        except OutputError as exc:
            self._reconnect_delay_s = min(2 * self._reconnect_delay_s, self._settings.reconnect_max_s)
            self._reconnect_at_s = time.monotonic() + self._reconnect_delay_s
            logger.debug("%s; next try in %.2f s", exc, self._reconnect_delay_s)
            return
        self.counters.reconnects += 1
        logger.warning("MAVLink %s: link back", self._settings.connect)

    def close(self) -> None:
        """Closes the connection. Pending STATUSTEXTs are discarded. Idempotent."""
        link, self._link, self._mav = self._link, None, None
        self._pending.clear()
        if link is not None:
            try:
                link.close()
            except OSError as exc:
                logger.warning("MAVLink %s: error while closing: %s", link.description, one_line(exc))

    # ------------------------------------------------------------------ state

    @property
    def system_id(self) -> int:
        """Source system id of our messages: settings.system_id, else the autopilot's once heard, else 1."""
        if self._settings.system_id != 0:
            return self._settings.system_id
        if self._adopted_system_id is not None:
            return self._adopted_system_id
        return DEFAULT_SYSTEM_ID

    def _require_open(self) -> tuple[Link | None, mavlink2.MAVLink]:
        """(the link, None while it is down and reconnecting; the MAVLink packer)."""
        if self._mav is None:
            raise RuntimeError("MavlinkOutput is not open (call open() or use it as a context manager)")
        return self._link, self._mav

    # ------------------------------------------------------------------ writing

    def _send(self, msg: Any) -> bool:
        return self._send_together((msg,))

    def _send_together(self, messages: tuple | list) -> bool:
        """Packs the messages and writes them in one piece: one UDP datagram, one write to a stream or port.

        MAVLink on UDP, TCP and serial carries any number of whole packets per datagram or write
        (parsers read them as a byte stream; pymavlink's and MAVSDK's are tested), and a tick's four
        messages then cost one system call instead of four. The counters count messages, as they did
        one by one.
        """
        link, mav = self._require_open()
        if link is None:
            self.counters.link_down += len(messages)
            return False
        if self._signing_key is not None:  # monotonic (pack adds 1 per message), never behind wall time at
            # the write's first message (the others follow it by one 10 us unit each)
            mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp_now())
        packets = []
        for msg in messages:
            packets.append(msg.pack(mav))  # what MAVLink.send() does, keeping the write's outcome
            mav.seq = (mav.seq + 1) % 256
        outcome = link.write(b"".join(packets))
        n = len(messages)
        if outcome == SENT:
            sent = self.counters.sent
            for msg in messages:
                name = msg.get_type()
                sent[name] = sent.get(name, 0) + 1
            return True
        if outcome == NO_PEER:
            self.counters.unsent += n
        elif outcome == SKIPPED:
            self.counters.skipped += n
            self._errors_since_log += n
        else:
            self.counters.write_errors += n
            self._errors_since_log += n - 1  # _log_error counts one
            self._log_error("write", link.last_error)
            if link.lost:
                self._link_lost(link.last_error)
        return False

    def _log_error(self, what: str, reason: str) -> None:
        """Logs at most one warning per ERROR_LOG_INTERVAL_S, with the number of failures in between."""
        self._errors_since_log += 1
        now = time.monotonic()
        if self._last_error_log_s is not None and now - self._last_error_log_s < ERROR_LOG_INTERVAL_S:
            return
        logger.warning(
            "MAVLink %s %s failed: %s (%d failed or skipped since the last report)",
            self._settings.connect,
            what,
            reason,
            self._errors_since_log,
        )
        self._last_error_log_s = now
        self._errors_since_log = 0

    def send_statustext(self, severity: str, text: str) -> None:
        """Queues a STATUSTEXT (<= 50 bytes UTF-8) and sends it now if the rate limit allows, else from poll().

        severity: "info" | "notice" | "warning" | "error" | "critical". At most one STATUSTEXT per
        settings.statustext_min_interval_s; up to STATUSTEXT_QUEUE wait, the oldest dropped beyond that.
        """
        if severity not in SEVERITIES:
            raise ValueError(f"STATUSTEXT severity {severity!r}: must be one of {', '.join(SEVERITIES)}")
        self._require_open()
        if len(self._pending) >= STATUSTEXT_QUEUE:
            self._pending.popleft()
            self.counters.statustext_dropped += 1
        self._pending.append((SEVERITIES[severity], statustext_bytes(text)))
        self._flush_statustext()

    def _flush_statustext(self) -> None:
        link, mav = self._require_open()
        if link is None:
            return  # kept (bounded queue) until the link is back
        interval_s = self._settings.statustext_min_interval_s
        while self._pending:
            now = time.monotonic()
            if self._last_statustext_s is not None and now - self._last_statustext_s < interval_s:
                return
            severity, text = self._pending.popleft()
            self._last_statustext_s = now
            self._send(mav.statustext_encode(severity, text))

    def update_settings(self, settings: MavlinkSettings) -> None:
        """Run-time changes (message switches, thresholds); the connection and ids stay as opened."""
        self._settings = dataclasses.replace(
            settings,
            connect=self._settings.connect,
            system_id=self._settings.system_id,
            component_id=self._settings.component_id,
            signing_key=self._settings.signing_key,
            signing_key_file=self._settings.signing_key_file,
        )


__all__ = [
    "DEFAULT_SYSTEM_ID",
    "ERROR_LOG_INTERVAL_S",
    "SEVERITIES",
    "STATUSTEXT_QUEUE",
    "MavlinkConnection",
    "MavlinkCounters",
]
