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
