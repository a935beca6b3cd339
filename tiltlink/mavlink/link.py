"""The link: a pymavlink connection opened (udpin, udpout, tcp, tcpin, serial), written with an outcome, read.

The link is any pymavlink connection string (``udpout:``, ``udpin:``, ``tcp:``, ``tcpin:``, serial
``DEV,BAUD`` or ``DEV``); pymavlink opens it and ``open_link`` gives it our MAVLink 2 object
(tiltlink/mavlink/wire.py), so pymavlink's switch of wire version, which *writes*
``os.environ["MAVLINK20"]`` and rebuilds ``conn.mav`` (losing its system id), never runs. Importing
``pymavlink.mavutil`` itself sets ``os.environ["MAVLINK_DIALECT"]`` when unset, so it is imported
in ``open_link()`` rather than when this module is imported.

**Writes never raise and never block for long.** Bytes are written by ``Link`` (not by pymavlink's
``write``, which prints, hides failures or retries); each write has an outcome (``SENT``,
``NO_PEER``, ``SKIPPED``, ``FAILED``). A serial write waits at most ``serial_write_timeout_s``;
after one times out, serial writes are skipped for ``_SERIAL_HOLDOFF_S`` so an unread port costs
the main loop at most one timeout per holdoff. A ``tcp:`` connect waits at most
``_TCP_CONNECT_TIMEOUT_S``. A ``udpin:`` port another process has bound is an error, not shared.
"""

from __future__ import annotations

import errno
import logging
import select
import socket
import time
from typing import Any

import serial
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.config import MavlinkSettings
from tiltlink.errors import OutputError

logger = logging.getLogger(__name__)

_SERIAL_HOLDOFF_S = 1.0  # after a serial write timeout, skip serial writes for this long
_TCP_CONNECT_TIMEOUT_S = 0.2  # a tcp: (client) connect attempt never stalls the main loop longer than this

# Outcomes of one write.
SENT = "sent"
NO_PEER = "no_peer"  # udpin/tcpin before any peer: nowhere to send
SKIPPED = "skipped"  # serial link in holdoff after a write timeout
FAILED = "failed"


class Link:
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
        """Writes whole packets (one or more); returns SENT, NO_PEER, SKIPPED or FAILED (reason in last_error)."""
        if self.kind == "serial":
            return self._write_serial(buf)
        conn = self.conn
        try:
            if self.kind == "udp_client":
                conn.port.sendto(buf, self._udp_destination)
            elif self.kind == "udp_server":
                clients = tuple(conn.clients)
                if not clients:
                    return NO_PEER
                for address in clients:
                    conn.port.sendto(buf, address)
            elif self.kind == "tcp_server":
                if conn.port is None:
                    return NO_PEER
                return self._write_stream(conn.port, buf)
            elif self.kind == "tcp_client":
                if self.peer_closed:
                    self.last_error = "the TCP peer closed the connection"
                    return FAILED
                return self._write_stream(conn.port, buf)
            else:
                conn.write(buf)  # another pymavlink transport: its write() reports nothing
        except OSError as exc:
            self.last_error = str(exc)
            if self.kind == "tcp_server" and exc.errno in (errno.EPIPE, errno.ECONNRESET):
                self._drop_tcp_client()
            if self.kind == "tcp_client" and exc.errno in (errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN):
                self.lost = True
            return FAILED
        return SENT

    def _write_stream(self, sock: socket.socket, buf: bytes) -> str:
        written = sock.send(buf)  # non-blocking socket: may be partial, raises when the buffer is full
        if written != len(buf):
            self.last_error = f"partial write ({written} of {len(buf)} bytes)"
            return FAILED
        return SENT

    def _drop_tcp_client(self) -> None:
        # What pymavlink's mavtcpin.write does on EPIPE: back to listening for the next client.
        self.conn.port.close()
        self.conn.port = None
        self.conn.fd = self.conn.listen.fileno()

    def _write_serial(self, buf: bytes) -> str:
        if time.monotonic() < self._serial_holdoff_until:
            return SKIPPED
        try:
            self.conn.port.write(buf)  # bounded by the port's write_timeout
        except serial.SerialTimeoutException:
            self._serial_holdoff_until = time.monotonic() + _SERIAL_HOLDOFF_S
            self.last_error = f"write timed out (nobody reading?); skipping writes for {_SERIAL_HOLDOFF_S:g} s"
            return FAILED
        except OSError as exc:  # serial.SerialException is an OSError: the device is gone (EIO, unplugged)
            self.last_error = str(exc)
            self.lost = True
            return FAILED
        return SENT

    def idle(self) -> bool:
        """Known to have nothing to read: a UDP link with no datagram waiting and no bytes left in the parser.

        False where it cannot be known without reading (serial, TCP: their recv reads what is there).
        """
        return self._readable is not None and not self.conn.mav.buf_len() and not self._readable.poll(0)

    def recv(self) -> Any:
        """The next parsed message, or None when nothing is waiting. Raises OSError on a read failure."""
        if self.peer_closed or self.idle():
            return None  # nothing waiting: what recv_msg would return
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
    SO_REUSEADDR fails when the address is taken; pymavlink then binds it, and open_link clears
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


def one_line(exc: BaseException) -> str:
    """An exception as one line: its message with whitespace collapsed, else its type's name."""
    return " ".join(str(exc).split()) or type(exc).__name__


def open_link(settings: MavlinkSettings, mav: mavlink2.MAVLink, system_id: int) -> Link:
    """Opens settings.connect as system_id with mav as its packer; raises OutputError (one line) on failure."""
    from pymavlink import mavutil  # here, not at import: importing mavutil writes os.environ

    connect = settings.connect
    component_id = settings.component_id
    try:
        if connect.startswith("/"):
            # A device path, opened directly: mavlink_connection() takes any string with a ':' for UDP
            # (/dev/serial/by-path/...-usb-0:1.2:1.0-port0) and an existing regular file for a log.
            device, baud = _split_serial(connect)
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
        raise OutputError(f"[mavlink] connect = {connect!r}: cannot open: {one_line(exc)}") from exc

    udp_destination = None
    if isinstance(conn, mavutil.mavserial):
        kind = "serial"
        conn.port.write_timeout = settings.serial_write_timeout_s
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
            reason = f"cannot resolve {host!r}: {one_line(exc)}"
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
    return Link(conn, kind, udp_destination, connect)


def _split_serial(connect: str) -> tuple[str, int]:
    device, sep, baud = connect.rpartition(",")
    if not sep:
        return connect, 115200  # pymavlink's default baud rate
    if not baud.strip().isdigit():
        raise ValueError(f"baud rate {baud!r} of {device} must be a positive integer")
    return device, int(baud)


__all__ = ["FAILED", "Link", "NO_PEER", "SENT", "SKIPPED", "one_line", "open_link"]
