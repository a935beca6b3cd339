"""MAVLink output: HEARTBEAT, ATTITUDE, ATTITUDE_QUATERNION, NAMED_VALUE_FLOAT and STATUSTEXT (docs/design.md §5, §7).

The only module of tiltlink that imports pymavlink. The link is any pymavlink connection string
(``udpout:``, ``udpin:``, ``tcp:``, ``tcpin:``, serial ``DEV,BAUD`` or ``DEV``); pymavlink opens it,
and this module owns everything after that:

* **MAVLink 2 always.** pymavlink picks the wire version from ``os.environ["MAVLINK20"]`` and, when
  it first receives a MAVLink 2 byte, *writes* that variable and rebuilds ``conn.mav`` (losing its
  system id). Instead, ``conn.mav`` is replaced by a ``dialects.v20.common.MAVLink`` parser/packer
  and ``conn.WIRE_PROTOCOL_VERSION`` is set to ``"2.0"`` so the switch never runs. Importing
  ``pymavlink.mavutil`` itself sets ``os.environ["MAVLINK_DIALECT"]`` when unset, so it is imported
  in ``open()`` rather than when this module is imported.
* **Writes never raise and never block for long.** Bytes are written by ``_Link`` (not by
  pymavlink's ``write``, which prints, hides failures or retries); each write has an outcome that
  lands in ``MavlinkCounters``. A serial write waits at most ``serial_write_timeout_s``; after one
  times out, serial writes are skipped for ``_SERIAL_HOLDOFF_S`` so an unread port costs the main
  loop at most one timeout per holdoff.
* **A serial port or a ``tcp:`` peer that goes away comes back by itself.** Missing at open() or
  lost later (a write or read fails with the device gone, the peer closes), the link is down:
  sends count as ``link_down``, STATUSTEXTs wait in their bounded queue, and poll() reconnects
  after ``[mavlink] reconnect_min_s``, doubling to ``reconnect_max_s`` (a TCP connect waits at
  most ``_TCP_CONNECT_TIMEOUT_S``).
* **MAVLink 2 signing** when ``[mavlink] signing_key`` or ``signing_key_file`` is set
  (tiltlink/mavlink/signing.py reads it): every message sent is signed (link id 0, timestamp never behind
  the wall clock, +1 per message), and a message received counts only when signed with that key,
  newer than its stream's last one (``_SigningMAVLink``); the others are counted in
  ``counters.signature_rejected`` and logged at most once per 10 s. The key is never logged.
* **No packet stops the loop** (issue 16). Input takes at most ``_POLL_BUDGET_NS`` (20 % of a
  tick, 1-4 ms) per tick period, shared by that period's polls, the apply of parameter sets
  included (reading stops early by the last apply's time), and ``_MAX_MESSAGES_PER_POLL`` messages
  per poll; the rest waits in the socket (a flood is shed by the kernel, not by the attitude). A
  handler that raises is logged (one line, at most one per 10 s), counted in
  ``counters.input_errors`` and answered (COMMAND_ACK FAILED, or the parameter's unchanged
  PARAM_VALUE); PARAM_SETs of one poll rebuild the filters once (``ParamTable.begin_batch``). The
  counters keep the longest poll, apply and ATTITUDE interval, so a stall can be placed. A
  ``udpin:`` port another process has bound is an error, not shared.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import hmac
import logging
import select
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import numpy as np
import serial
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.config import MavlinkSettings
from tiltlink.core.vibration import VibrationReport
from tiltlink.errors import OutputError
from tiltlink.mavlink.autopilot import AutopilotState
from tiltlink.mavlink.commands import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MSG_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_HEARTBEAT,
    MSG_MESSAGE_INTERVAL,
    MSG_NAMED_VALUE_FLOAT,
    TICK_MESSAGES,
    Commands,
    MessageIntervals,
)
from tiltlink.mavlink.params import LogThrottle, ParamTable
from tiltlink.mavlink.signing import load_signing_key, signing_timestamp_now
from tiltlink.samples import TickBatch

logger = logging.getLogger(__name__)

STATUSTEXT_MAX_BYTES = 50  # STATUSTEXT.text is char[50], not NUL-terminated when full
STATUSTEXT_PREFIX = "tiltlink: "
STATUSTEXT_QUEUE = 8  # pending STATUSTEXTs kept while rate-limited; the oldest is dropped beyond this
SEVERITIES = {
    "info": mavlink2.MAV_SEVERITY_INFO,
    "notice": mavlink2.MAV_SEVERITY_NOTICE,
    "warning": mavlink2.MAV_SEVERITY_WARNING,
    "error": mavlink2.MAV_SEVERITY_ERROR,
    "critical": mavlink2.MAV_SEVERITY_CRITICAL,
}
DEFAULT_SYSTEM_ID = 1  # used until an autopilot's HEARTBEAT is heard (settings.system_id == 0)

_UINT32_MAX = 2**32 - 1
_SERIAL_HOLDOFF_S = 1.0  # after a serial write timeout, skip serial writes for this long
_ERROR_LOG_INTERVAL_S = 10.0  # at most one log line per this interval for write/read errors
_TCP_CONNECT_TIMEOUT_S = 0.2  # a tcp: (client) connect attempt never stalls the main loop longer than this
_MAX_MESSAGES_PER_POLL = 1000  # poll() stops draining after this many, so a flood cannot stall the loop
_POLL_BUDGET_NS = (1_000_000, 4_000_000)  # ... or after 20 % of a tick period, within these bounds; the rest waits
_PARAM_REQUEST_KINDS = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")
_COMMAND_KINDS = ("COMMAND_LONG", "COMMAND_INT")
_HANDLED_KINDS = frozenset((*_PARAM_REQUEST_KINDS, *_COMMAND_KINDS))
_AUTOPILOT_KINDS = frozenset(("HEARTBEAT", "EXTENDED_SYS_STATE", "ATTITUDE"))  # what is heard from the autopilot
_AUTOPILOT_ATTITUDES = 1024  # the autopilot's ATTITUDEs kept between take_autopilot_attitudes() calls

# Outcomes of one write.
_SENT = "sent"
_NO_PEER = "no_peer"  # udpin/tcpin before any peer: nowhere to send
_SKIPPED = "skipped"  # serial link in holdoff after a write timeout
_FAILED = "failed"


_EARLY_REQUESTS = 32  # PARAM/COMMAND requests kept while the services are not attached yet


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
    poll_max_ns: int = 0  # one poll() by the wall clock: reading, handling, applying parameter sets
    poll_max_cpu_ns: int = 0  # one poll() in this thread's CPU time (wall - CPU: the machine's other load)
    apply_max_ns: int = 0  # applying one poll's parameter sets (filter redesign, pipeline reconfigure), wall
    apply_max_cpu_ns: int = 0  # the same in CPU time
    attitude_interval_max_ns: int = 0  # between two writes of a tick's ATTITUDE (stalls, rejected ticks, link down)
    attitude_interval_cpu_ns: int = 0  # this thread's CPU time in that interval (far less: it was not running)


class _Link:
    """One open pymavlink connection: writes with an outcome, reads one message at a time."""

    def __init__(self, conn: Any, kind: str, udp_destination: tuple[str, int] | None, description: str) -> None:
        self.conn = conn
        self.kind = kind  # "serial" | "udp_client" | "udp_server" | "tcp_client" | "tcp_server" | "other"
        self.description = description
        self.last_error = ""
        self.peer_closed = False
        self.lost = False  # the device or the TCP peer is gone: the output reconnects
        self._udp_destination = udp_destination
        self._serial_holdoff_until = 0.0
        # UDP: a zero-timeout poll of the socket says whether to read at all; pymavlink's recv_msg
        # pays a recvfrom and an EAGAIN exception for each empty look (poll() looks 50 times a second).
        self._readable: select.poll | None = None
        if kind in ("udp_client", "udp_server"):
            self._readable = select.poll()
            self._readable.register(conn.port.fileno(), select.POLLIN)
        if kind == "tcp_client":
            # pymavlink's mavtcp print()s on EOF/reset and, without autoreconnect, does nothing
            # else, so a closed peer would print on every poll. Record it once instead.
            conn.handle_eof = self._on_peer_closed
            conn.handle_disconnect = self._on_peer_closed

    def _on_peer_closed(self) -> None:
        self.peer_closed = True
        self.lost = True
        self.last_error = "the TCP peer closed the connection"

    def write(self, buf: bytes) -> str:
        """Writes whole packets (one or more); returns _SENT, _NO_PEER, _SKIPPED or _FAILED (reason in last_error)."""
        if self.kind == "serial":
            return self._write_serial(buf)
        conn = self.conn
        try:
            if self.kind == "udp_client":
                conn.port.sendto(buf, self._udp_destination)
            elif self.kind == "udp_server":
                clients = tuple(conn.clients)
                if not clients:
                    return _NO_PEER
                for address in clients:
                    conn.port.sendto(buf, address)
            elif self.kind == "tcp_server":
                if conn.port is None:
                    return _NO_PEER
                return self._write_stream(conn.port, buf)
            elif self.kind == "tcp_client":
                if self.peer_closed:
                    self.last_error = "the TCP peer closed the connection"
                    return _FAILED
                return self._write_stream(conn.port, buf)
            else:
                conn.write(buf)  # another pymavlink transport: its write() reports nothing
        except OSError as exc:
            self.last_error = str(exc)
            if self.kind == "tcp_server" and exc.errno in (errno.EPIPE, errno.ECONNRESET):
                self._drop_tcp_client()
            if self.kind == "tcp_client" and exc.errno in (errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN):
                self.lost = True
            return _FAILED
        return _SENT

    def _write_stream(self, sock: socket.socket, buf: bytes) -> str:
        written = sock.send(buf)  # non-blocking socket: may be partial, raises when the buffer is full
        if written != len(buf):
            self.last_error = f"partial write ({written} of {len(buf)} bytes)"
            return _FAILED
        return _SENT

    def _drop_tcp_client(self) -> None:
        # What pymavlink's mavtcpin.write does on EPIPE: back to listening for the next client.
        self.conn.port.close()
        self.conn.port = None
        self.conn.fd = self.conn.listen.fileno()

    def _write_serial(self, buf: bytes) -> str:
        if time.monotonic() < self._serial_holdoff_until:
            return _SKIPPED
        try:
            self.conn.port.write(buf)  # bounded by the port's write_timeout
        except serial.SerialTimeoutException:
            self._serial_holdoff_until = time.monotonic() + _SERIAL_HOLDOFF_S
            self.last_error = f"write timed out (nobody reading?); skipping writes for {_SERIAL_HOLDOFF_S:g} s"
            return _FAILED
        except OSError as exc:  # serial.SerialException is an OSError: the device is gone (EIO, unplugged)
            self.last_error = str(exc)
            self.lost = True
            return _FAILED
        return _SENT

    def recv(self) -> Any:
        """The next parsed message, or None when nothing is waiting. Raises OSError on a read failure."""
        if self.peer_closed:
            return None
        if self._readable is not None and not self.conn.mav.buf_len() and not self._readable.poll(0):
            return None  # no datagram waiting and no bytes left in the parser: what recv_msg would return
        return self.conn.recv_msg()

    def close(self) -> None:
        if self.kind == "tcp_client" and self.conn.port is None:
            return
        self.conn.close()


def _bounded_tcp_class(mavutil: Any) -> type:
    """pymavlink's mavtcp with a connect that waits at most _TCP_CONNECT_TIMEOUT_S (its own blocks)."""

    class BoundedTcp(mavutil.mavtcp):
        def do_connect(self) -> None:
            self.port = socket.create_connection(self.destination_addr, timeout=_TCP_CONNECT_TIMEOUT_S)
            self.port.setblocking(False)
            self.port.setsockopt(socket.SOL_TCP, socket.TCP_NODELAY, 1)

    return BoundedTcp


def _refuse_shared_udp_port(connect: str) -> None:
    """Raises OutputError if another socket has the ``udpin:``/``udp:`` address bound (issue 16).

    pymavlink binds with SO_REUSEADDR, so a second tiltlink (or anything else binding that way)
    would share the port without an error, each getting some of the datagrams. A bind without
    SO_REUSEADDR fails when the address is taken; pymavlink then binds it, and _connect clears
    SO_REUSEADDR on that socket so that no later one shares it either.
    """
    host, sep, port = connect.split(":", 1)[1].rpartition(":")
    if not sep or not port.isdigit():
        return  # malformed: pymavlink's own error names it
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, int(port)))
    except OverflowError:
        return  # a port beyond 65535: pymavlink's own error names it
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE:
            return  # not ours to judge (a name that does not resolve...): pymavlink reports it
        raise OutputError(
            f"[mavlink] connect = {connect!r}: cannot open: UDP port {port} is already in use by another process"
        ) from exc
    finally:
        probe.close()


def _keep_nothing(msg: Any) -> None:
    """pymavlink's post_message hook: what the connection would remember of a message; nothing."""


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _fit_utf8(text: str, max_bytes: int) -> bytes:
    """UTF-8 bytes of text, cut to at most max_bytes without splitting a character."""
    data = text.encode("utf-8")
    if len(data) <= max_bytes:
        return data
    return data[:max_bytes].decode("utf-8", errors="ignore").encode("utf-8")


def statustext_bytes(text: str) -> bytes:
    """The STATUSTEXT payload for text: whitespace collapsed, prefixed when that fits, <= 50 bytes UTF-8."""
    clean = " ".join(text.replace("\x00", " ").split())
    prefixed = STATUSTEXT_PREFIX + clean
    if len(prefixed.encode("utf-8")) <= STATUSTEXT_MAX_BYTES:
        return prefixed.encode("utf-8")
    return _fit_utf8(clean, STATUSTEXT_MAX_BYTES)


def _param_name(param_id: Any) -> str:
    """PARAM_* param_id as text: char[16], NUL-padded, not terminated when 16 long (bytes or str from pymavlink)."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return str(param_id).split("\x00", 1)[0]


def time_boot_ms(t_mono_ns: np.ndarray, epoch_ns: int) -> np.ndarray:
    """MAVLink time_boot_ms: (t - epoch) // 1 ms, clamped to uint32 (0 .. 2**32 - 1)."""
    elapsed_ms = (np.asarray(t_mono_ns, dtype=np.int64) - np.int64(epoch_ns)) // 1_000_000
    return np.clip(elapsed_ms, 0, _UINT32_MAX)


def _boot_ms(t_mono_ns: int, epoch_ns: int) -> int:
    """time_boot_ms of one tick, in Python ints (the same floor division and clamp)."""
    return min(max((t_mono_ns - epoch_ns) // 1_000_000, 0), _UINT32_MAX)


_ATTITUDE = mavlink2.MAVLink_attitude_message
_ATTITUDE_QUATERNION = mavlink2.MAVLink_attitude_quaternion_message
_NAMED_VALUE_FLOAT = mavlink2.MAVLink_named_value_float_message
_ALL_TICK_MESSAGES = frozenset(TICK_MESSAGES)
_V2_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink_header.pack for MAVLink 2
_CRC = struct.Struct("<H")


# Per tick message class: (payload packer, message id low 16 bits, high 8 bits, crc_extra as one byte).
_WIRE = {
    cls: (cls.unpacker.pack, cls.id & 0xFFFF, cls.id >> 16, bytes((cls.crc_extra,)))
    for cls in (_ATTITUDE, _ATTITUDE_QUATERNION, _NAMED_VALUE_FLOAT)
}
_MCRF4XX = getattr(mavlink2, "mcrf4xx", None)  # the fastcrc function pymavlink's x25crc uses, when installed


def _crc_x25(data: bytes, crc_extra: bytes) -> int:
    """pymavlink's x25crc over data, then over crc_extra."""
    if _MCRF4XX is not None:
        return _MCRF4XX(crc_extra, _MCRF4XX(data, 0xFFFF))
    crc = mavlink2.x25crc(data)
    crc.accumulate(crc_extra)
    return crc.crc


class _TickMessage:
    """A per-tick message whose pack() gives the bytes pymavlink's does, with fewer Python calls.

    pymavlink builds a message, a header object and a bytearray for every message (most of the
    ~10 us each costs here). This packs the payload with the message class's own struct (fields
    in wire order), trims trailing zero bytes as MAVLink 2 does (at least one kept), and takes
    pymavlink's CRC (``x25crc`` over header and payload, then the class's crc_extra). A signed
    link packs through pymavlink, which adds the signature. ``args`` are the class's constructor
    arguments, ``wire`` its payload values in wire order (when they differ).
    """

    __slots__ = ("_cls", "_args", "_wire")

    def __init__(self, cls: type, args: tuple, wire: tuple | None = None) -> None:
        self._cls, self._args, self._wire = cls, args, args if wire is None else wire

    def get_type(self) -> str:
        return self._cls.msgname

    def pack(self, mav: mavlink2.MAVLink) -> bytes:
        cls = self._cls
        if mav.signing.sign_outgoing:
            return cls(*self._args).pack(mav)
        pack_payload, id_low, id_high, crc_extra = _WIRE[cls]
        payload = pack_payload(*self._wire)
        payload = payload.rstrip(b"\0") or payload[:1]
        buf = _V2_HEADER.pack(
            mavlink2.PROTOCOL_MARKER_V2, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, id_low, id_high
        ) + payload  # fmt: skip
        return buf + _CRC.pack(_crc_x25(buf[1:], crc_extra))


class _SigningMAVLink(mavlink2.MAVLink):
    """pymavlink's MAVLink 2 parser/packer with the incoming signature check done in the spec's order.

    pymavlink 2.4 ``check_signature`` stores a packet's timestamp as its stream's newest *before*
    checking the signature, so one forged packet with a far-future timestamp (any key) would make
    every genuine packet of that stream look replayed. Here the signature (SHA-256 of key + packet,
    first 6 bytes, compared in constant time) is checked first; then the timestamp must be newer
    than the stream's last one (link id, system, component), or, for a stream not seen before, at
    most one minute behind our own timestamp, which is never behind the wall clock. ``bad_key`` and
    ``replayed`` count the rejections; unsigned packets are rejected by pymavlink itself.
    """

    NEW_STREAM_WINDOW = 6_000_000  # 60 s in signing units (10 us), as the MAVLink spec and pymavlink

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.bad_key = 0
        self.replayed = 0

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        signing = self.signing
        assert signing.secret_key is not None
        expected = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            self.bad_key += 1
            return False
        link_id = msgbuf[-13]
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (link_id, srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream)
        if last is not None:
            fresh = timestamp > last
        else:
            now = max(signing.timestamp, signing_timestamp_now())
            fresh = timestamp + self.NEW_STREAM_WINDOW >= now
        if not fresh:
            self.replayed += 1
            return False
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True


class MavlinkOutput:
    """Sends tiltlink's MAVLink over one pymavlink connection; ``counters`` says what happened.

    Synchronous. After open(), no call raises on a link failure or waits longer than one serial
    write timeout. Calling poll()/send_*() before open() is a programming error (RuntimeError).
    """

    def __init__(self, settings: MavlinkSettings) -> None:
        self._settings = settings
        self._link: _Link | None = None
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
        self._signature_log_s: float | None = None
        self._signature_rejected_since_log = 0
        # Services (attach()): parameters and commands addressed to us, answered from poll().
        self._params: ParamTable | None = None
        self._commands: Commands | None = None
        # Requests that came before attach() (the sensor not open yet): answered on attach().
        self._early: deque[Any] = deque(maxlen=_EARLY_REQUESTS)
        self.intervals = MessageIntervals()  # per-tick message rates (MAV_CMD_SET_MESSAGE_INTERVAL)
        self._gcs_sources: set[tuple[int, int]] = set()  # (system, component) that sent a GCS HEARTBEAT
        self._last_tick: tuple[TickBatch, int, int] | None = None  # the last valid tick: (batch, index, epoch)
        self._last_attitude: tuple[int, int] | None = None  # a tick's ATTITUDE last written: (monotonic, CPU) ns
        self._last_critical = False
        self._tick_period_us = 0
        self._budget_start_ns = 0  # the input budget's tick period: when it began, and what polls spent of it
        self._budget_used_ns = 0
        self._apply_reserve_ns = 0  # the last apply of parameter sets took this long (at most half the budget)
        self._reconnect_at_s = 0.0  # while the link is down: when to try again
        self._reconnect_delay_s = settings.reconnect_min_s
        self._listed: set[tuple[int, int]] = set()  # sources whose PARAM_REQUEST_LIST this poll answered
        self._input_log = LogThrottle()  # handler failures
        self._refused_log = LogThrottle()  # refused PARAM_SETs
        self.autopilot = AutopilotState(settings.system_id)  # its type, armed, landed state (the airborne guard)
        self._autopilot_attitudes: deque[tuple[int, float, float]] = deque(maxlen=_AUTOPILOT_ATTITUDES)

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
        if self._signing_key is None:
            mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        else:
            mav = _SigningMAVLink(None, srcSystem=system_id, srcComponent=component_id)
            mav.signing.secret_key = self._signing_key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = 0
            mav.signing.timestamp = signing_timestamp_now()  # and never behind the wall clock (_send)
            mav.signing.allow_unsigned_callback = None  # unsigned messages are rejected
        mav.robust_parsing = True  # bad bytes become BAD_DATA messages, not exceptions
        try:
            link = self._connect(mav)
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
                logger.debug("MAVLink %s: closing the lost link: %s", link.description, _one_line(exc))
        self._reconnect_delay_s = self._settings.reconnect_min_s
        self._reconnect_at_s = time.monotonic() + self._reconnect_delay_s
        logger.warning("MAVLink %s: link down (%s); reconnecting", self._settings.connect, reason)

    def _maybe_reconnect(self) -> None:
        now = time.monotonic()
        if now < self._reconnect_at_s or self._mav is None:
            return
        try:
            self._link = self._connect(self._mav)
        except OutputError as exc:
            self._reconnect_delay_s = min(2 * self._reconnect_delay_s, self._settings.reconnect_max_s)
            self._reconnect_at_s = time.monotonic() + self._reconnect_delay_s
            logger.debug("%s; next try in %.2f s", exc, self._reconnect_delay_s)
            return
        self.counters.reconnects += 1
        logger.warning("MAVLink %s: link back", self._settings.connect)

    def _connect(self, mav: mavlink2.MAVLink) -> _Link:
        from pymavlink import mavutil  # here, not at import: importing mavutil writes os.environ

        connect = self._settings.connect
        system_id = self.system_id
        component_id = self._settings.component_id
        try:
            if connect.startswith("/"):
                # A device path, opened directly: mavlink_connection() takes any string with a ':' for UDP
                # (/dev/serial/by-path/...-usb-0:1.2:1.0-port0) and an existing regular file for a log.
                device, baud = self._split_serial(connect)
                conn = mavutil.mavserial(device, baud=baud, source_system=system_id, source_component=component_id)
            elif connect.startswith("tcp:"):  # one bounded connect attempt: we reconnect ourselves, from poll()
                conn = _bounded_tcp_class(mavutil)(
                    connect[4:], source_system=system_id, source_component=component_id, retries=0
                )
            else:  # retries=0: one TCP connect attempt, not pymavlink's default of 3 with a print and 1 s sleep each
                if connect.startswith(("udpin:", "udp:")):
                    _refuse_shared_udp_port(connect)
                conn = mavutil.mavlink_connection(
                    connect, source_system=system_id, source_component=component_id, retries=0, autoreconnect=False
                )
        except (OSError, ValueError) as exc:  # serial.SerialException and socket.gaierror are OSErrors
            raise OutputError(f"[mavlink] connect = {connect!r}: cannot open: {_one_line(exc)}") from exc

        udp_destination = None
        if isinstance(conn, mavutil.mavserial):
            kind = "serial"
            conn.port.write_timeout = self._settings.serial_write_timeout_s
        elif isinstance(conn, mavutil.mavudp) and conn.udp_server:
            kind = "udp_server"
            conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 0)  # and nobody binds it after us
        elif isinstance(conn, mavutil.mavudp) and not conn.broadcast:
            kind = "udp_client"
            host, port = conn.destination_addr
            try:
                udp_destination = (socket.gethostbyname(host), int(port))
            except OSError as exc:
                conn.close()
                reason = f"cannot resolve {host!r}: {_one_line(exc)}"
                raise OutputError(f"[mavlink] connect = {connect!r}: {reason}") from exc
        elif isinstance(conn, mavutil.mavtcpin):
            kind = "tcp_server"
        elif isinstance(conn, mavutil.mavtcp):
            kind = "tcp_client"
        else:
            kind = "other"

        # MAVLink 2 without os.environ: our own v2 MAVLink object, wired as mavutil wires its own
        # (one object for the whole run, so the sequence number goes on across reconnects).
        mav.file = conn
        conn.mav = mav
        conn.WIRE_PROTOCOL_VERSION = "2.0"  # so mavfile.auto_mavlink_version never sets MAVLINK20
        conn.first_byte = False
        # mavfile.post_message keeps the last message of every type per source system and per instance
        # value: a fuzzing peer leaves tens of thousands, and every full garbage collection walks them
        # (43 ms of CPU after 35 000 fuzzed messages, one 104 ms ATTITUDE gap in issue 16's long fuzz).
        # tiltlink reads none of it.
        conn.post_message = _keep_nothing
        logger.info("MAVLink 2 on %s (%s) as system %d, component %d", connect, kind, system_id, component_id)
        return _Link(conn, kind, udp_destination, connect)

    @staticmethod
    def _split_serial(connect: str) -> tuple[str, int]:
        device, sep, baud = connect.rpartition(",")
        if not sep:
            return connect, 115200  # pymavlink's default baud rate
        if not baud.strip().isdigit():
            raise ValueError(f"baud rate {baud!r} of {device} must be a positive integer")
        return device, int(baud)

    def close(self) -> None:
        """Closes the connection. Pending STATUSTEXTs are discarded. Idempotent."""
        link, self._link, self._mav = self._link, None, None
        self._pending.clear()
        if link is not None:
            try:
                link.close()
            except OSError as exc:
                logger.warning("MAVLink %s: error while closing: %s", link.description, _one_line(exc))

    def __enter__(self) -> MavlinkOutput:
        self.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ state

    @property
    def system_id(self) -> int:
        """Source system id of our messages: settings.system_id, else the autopilot's once heard, else 1."""
        if self._settings.system_id != 0:
            return self._settings.system_id
        if self._adopted_system_id is not None:
            return self._adopted_system_id
        return DEFAULT_SYSTEM_ID

    def _require_open(self) -> tuple[_Link | None, mavlink2.MAVLink]:
        """(the link, None while it is down and reconnecting; the MAVLink packer)."""
        if self._mav is None:
            raise RuntimeError("MavlinkOutput is not open (call open() or use it as a context manager)")
        return self._link, self._mav

    # ------------------------------------------------------------------ receiving

    def poll(self) -> None:
        """Reads every message waiting (bounded), adopts the autopilot's system id, flushes STATUSTEXT."""
        link, _ = self._require_open()
        if link is None:
            self._maybe_reconnect()
            link = self._link
            if link is None:
                return  # pending STATUSTEXTs wait for the link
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

    def _drain(self, link: _Link, deadline_ns: int) -> None:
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
                self._log_error("read", _one_line(exc))
                if self._reconnectable:
                    self._link_lost(_one_line(exc))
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
                _one_line(exc),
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
            logger.debug("MAVLink %s: the answer failed too: %s", kind, _one_line(answer_exc))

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

    def request_message(self, message_id: int, params: Any = ()) -> int:
        """MAV_CMD_REQUEST_MESSAGE: sends one instance of message_id now; returns the MAV_RESULT."""
        _, mav = self._require_open()
        if message_id == MSG_HEARTBEAT:
            self.send_heartbeat(self._last_critical)
            return MAV_RESULT_ACCEPTED
        if message_id == MSG_MESSAGE_INTERVAL:
            of = int(params[0]) if len(params) else 0
            self._send(mav.message_interval_encode(of, self.intervals.interval_us(of, self._tick_period_us)))
            return MAV_RESULT_ACCEPTED
        if message_id not in TICK_MESSAGES:
            return MAV_RESULT_DENIED
        if self._last_tick is None:
            return MAV_RESULT_TEMPORARILY_REJECTED
        ticks, i, epoch_ns = self._last_tick
        for msg in self._tick_messages(ticks, i, _boot_ms(int(ticks.t_mono_ns[i]), epoch_ns), {message_id}):
            self._send(msg)
        return MAV_RESULT_ACCEPTED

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

    # ------------------------------------------------------------------ sending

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
        if outcome == _SENT:
            sent = self.counters.sent
            for msg in messages:
                name = msg.get_type()
                sent[name] = sent.get(name, 0) + 1
            return True
        if outcome == _NO_PEER:
            self.counters.unsent += n
        elif outcome == _SKIPPED:
            self.counters.skipped += n
            self._errors_since_log += n
        else:
            self.counters.write_errors += n
            self._errors_since_log += n - 1  # _log_error counts one
            self._log_error("write", link.last_error)
            if link.lost:
                self._link_lost(link.last_error)
        return False

    def _signature_rejected(self) -> None:
        """Counts a message ignored by signing; logs at most one warning per _ERROR_LOG_INTERVAL_S."""
        self.counters.signature_rejected += 1
        self._signature_rejected_since_log += 1
        now = time.monotonic()
        if self._signature_log_s is not None and now - self._signature_log_s < _ERROR_LOG_INTERVAL_S:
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

    def _log_error(self, what: str, reason: str) -> None:
        """Logs at most one warning per _ERROR_LOG_INTERVAL_S, with the number of failures in between."""
        self._errors_since_log += 1
        now = time.monotonic()
        if self._last_error_log_s is not None and now - self._last_error_log_s < _ERROR_LOG_INTERVAL_S:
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

    def send_heartbeat(self, critical: bool) -> None:
        """HEARTBEAT as an onboard controller: MAV_STATE_CRITICAL if critical, else MAV_STATE_ACTIVE."""
        _, mav = self._require_open()
        status = mavlink2.MAV_STATE_CRITICAL if critical else mavlink2.MAV_STATE_ACTIVE
        self._last_critical = critical
        self._send(
            mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, status)
        )

    def send_ticks(self, ticks: TickBatch, epoch_ns: int) -> int:
        """ATTITUDE, ATTITUDE_QUATERNION and NAMED_VALUE_FLOAT TILT_PITCH/TILT_ROLL (deg) per valid tick.

        time_boot_ms = (t_mono_ns - epoch_ns) // 1 ms, clamped to uint32. Invalid ticks send nothing.
        A tick's messages go out together, in this order, in one datagram or write (_send_together).
        Returns the number of ticks whose messages were written.
        """
        self._require_open()
        valid = np.flatnonzero(np.asarray(ticks.valid, dtype=bool))
        if valid.size == 0:
            return 0
        self._last_tick = (ticks, int(valid[-1]), epoch_ns)  # a batch's arrays are never changed later
        published = 0
        t_mono_ns = ticks.t_mono_ns
        intervals = self.intervals
        for i in valid.tolist():
            t_ns = int(t_mono_ns[i])
            due = _ALL_TICK_MESSAGES  # no interval set (the usual case): all due, and due() records nothing
            if intervals.intervals_us:
                due = {m for m in TICK_MESSAGES if intervals.due(m, t_ns)}
            messages = self._tick_messages(ticks, i, _boot_ms(t_ns, epoch_ns), due)
            if messages and self._send_together(messages):  # the tick's messages in one datagram or write
                published += 1
                if messages[0].get_type() == "ATTITUDE":  # first when it is sent at all
                    self._attitude_written()
        return published

    def _attitude_written(self) -> None:
        now = (time.monotonic_ns(), time.thread_time_ns())
        last, self._last_attitude = self._last_attitude, now
        c = self.counters
        if last is not None and now[0] - last[0] > c.attitude_interval_max_ns:
            c.attitude_interval_max_ns, c.attitude_interval_cpu_ns = now[0] - last[0], now[1] - last[1]

    def _tick_messages(self, ticks: TickBatch, i: int, ms: int, due: set[int] | frozenset[int]) -> list[Any]:
        """The per-tick messages of tick i that are switched on and in ``due`` (message ids)."""
        self._require_open()
        settings = self._settings
        roll_rate, pitch_rate, _ = ticks.rate_frd_rad_s[i].tolist()
        messages = []
        if settings.send_attitude and MSG_ATTITUDE in due:
            roll, pitch = float(ticks.mav_roll_rad[i]), float(ticks.mav_pitch_rad[i])
            messages.append(_TickMessage(_ATTITUDE, (ms, roll, pitch, 0.0, roll_rate, pitch_rate, 0.0)))
        if settings.send_quaternion and MSG_ATTITUDE_QUATERNION in due:
            w, x, y, z = ticks.quaternion[i].tolist()
            args = (ms, w, x, y, z, roll_rate, pitch_rate, 0.0, (0.0, 0.0, 0.0, 0.0))
            messages.append(_TickMessage(_ATTITUDE_QUATERNION, args, (*args[:8], 0.0, 0.0, 0.0, 0.0)))
        if settings.send_named_values and MSG_NAMED_VALUE_FLOAT in due:
            for name, value in ((b"TILT_PITCH", ticks.pitch_deg[i]), (b"TILT_ROLL", ticks.roll_deg[i])):
                value = float(value)
                messages.append(_TickMessage(_NAMED_VALUE_FLOAT, (ms, name, value), (ms, value, name)))
        return messages

    def send_vibration(self, report: VibrationReport, t_mono_ns: int, epoch_ns: int) -> bool:
        """VIBRATION (id 241) from tiltlink's component (issue 8): VIBE per tilt-frame axis, m/s^2, and clipping.

        time_usec: since the run's epoch (like time_boot_ms). clipping_0: samples of tiltlink's one
        accelerometer with any axis at its rails since start; clipping_1/2 (other accelerometers): 0.
        A level not measured (NaN) is sent as 0. Returns whether it was written.
        """
        _, mav = self._require_open()
        usec = max(0, (int(t_mono_ns) - int(epoch_ns)) // 1000)
        x, y, z = (float(v) if np.isfinite(v) else 0.0 for v in report.level_m_s2)
        clip = min(int(report.clip_total), 2**32 - 1)
        return self._send(mav.vibration_encode(usec, x, y, z, clip, 0, 0))

    def send_tilt_diff(self, t_mono_ns: int, epoch_ns: int, difference_deg: float) -> bool:
        """NAMED_VALUE_FLOAT TILT_DIFF: tiltlink's tilt against the autopilot's, deg (issue 20); whether written."""
        _, mav = self._require_open()
        ms = _boot_ms(int(t_mono_ns), int(epoch_ns))
        return self._send(mav.named_value_float_encode(ms, b"TILT_DIFF", float(difference_deg)))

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


__all__ = ["MavlinkCounters", "MavlinkOutput", "SEVERITIES", "statustext_bytes", "time_boot_ms"]
