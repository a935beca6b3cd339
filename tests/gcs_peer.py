"""A ground station made of pymavlink's MAVLink 2 packer/parser and a real UDP socket (test helper).

It listens like a GCS (``udpin``) and answers to whoever last sent it a datagram, so tiltlink can
``udpout`` to it. Independent of tiltlink's code: only pymavlink encodes and decodes.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class GcsPeer:
    def __init__(self, port: int = 0, system_id: int = 255, component_id: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.peer: tuple[str, int] | None = None
        self.received: list[Any] = []

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> GcsPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, msg: Any) -> None:
        assert self.peer is not None, "no datagram from tiltlink yet"
        self.sock.sendto(msg.pack(self.mav), self.peer)
        self.mav.seq = (self.mav.seq + 1) % 256

    def heartbeat(self) -> None:
        self.send(
            self.mav.heartbeat_encode(
                mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE
            )
        )

    def pump(self) -> list[Any]:
        """Reads what is waiting; returns the new messages (also kept in ``received``).

        The first read waits up to the socket timeout; after a datagram, only what has already
        arrived is read, so that a steady stream (tiltlink at 50 Hz, a datagram every few ms)
        cannot keep one pump going for as long as it lasts.
        """
        new: list[Any] = []
        timeout_s = self.sock.gettimeout()
        try:
            while True:
                try:
                    data, address = self.sock.recvfrom(65535)
                except (TimeoutError, BlockingIOError):
                    break
                self.sock.settimeout(0.0)
                self.peer = address
                for msg in self.mav.parse_buffer(data) or []:
                    if msg.get_type() != "BAD_DATA":
                        new.append(msg)
        finally:
            self.sock.settimeout(timeout_s)
        self.received.extend(new)
        return new

    def wait_for(
        self, predicate: Callable[[Any], bool], step: Callable[[], None] | None = None, timeout_s: float = 10.0
    ) -> Any | None:
        """The first new message matching predicate, calling step() (e.g. tiltlink's poll) meanwhile."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if step is not None:
                step()
            for msg in self.pump():
                if predicate(msg):
                    return msg
        return None


_ATTITUDE_ID = mavlink2.MAVLINK_MSG_ID_ATTITUDE.to_bytes(3, "little")


class AttitudeWatch:
    """A GCS socket that keeps up with a flood: ATTITUDE arrivals (time, time_boot_ms), the rest parsed on demand.

    tiltlink writes a tick's messages in one datagram, ATTITUDE first; only those datagrams (and
    HEARTBEATs, to learn tiltlink's port) are parsed by pymavlink while ``parse_all`` is off, so
    that thousands of PARAM_VALUE/COMMAND_ACK answers a second cannot make the test the bottleneck.
    """

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.peer: tuple[str, int] | None = None
        self.attitude: list[tuple[float, int]] = []  # (arrival, monotonic s; time_boot_ms)
        self.other_datagrams = 0
        self.parse_all = False
        self.messages: list[Any] = []  # with parse_all: every message but ATTITUDE

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> AttitudeWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, msg: Any) -> None:
        assert self.peer is not None, "no datagram from tiltlink yet"
        self.sock.sendto(msg.pack(self.mav), self.peer)
        self.mav.seq = (self.mav.seq + 1) % 256

    def pump(self, seconds: float) -> None:
        """Reads for this long (at least one read)."""
        end = time.monotonic() + seconds
        while True:
            try:
                data, address = self.sock.recvfrom(65535)
            except TimeoutError:
                data = b""
            now = time.monotonic()
            if data:
                self.peer = address
                self._datagram(data, now)
            if now >= end:
                return

    def _datagram(self, data: bytes, now: float) -> None:
        is_attitude = data[:1] == b"\xfd" and data[7:10] == _ATTITUDE_ID
        is_heartbeat = data[:1] == b"\xfd" and data[7:10] == b"\0\0\0"
        if not (is_attitude or is_heartbeat or self.parse_all):
            self.other_datagrams += 1
            return
        for msg in self.parser.parse_buffer(data) or []:
            kind = msg.get_type()
            if kind == "ATTITUDE":
                self.attitude.append((now, msg.time_boot_ms))
            elif kind != "BAD_DATA" and self.parse_all:
                self.messages.append(msg)

    def wait_attitude(self, timeout_s: float = 20.0) -> bool:
        """Pumps until an ATTITUDE has arrived (tiltlink is up and valid) or timeout_s."""
        deadline = time.monotonic() + timeout_s
        while not self.attitude and time.monotonic() < deadline:
            self.pump(0.05)
        return bool(self.attitude)
