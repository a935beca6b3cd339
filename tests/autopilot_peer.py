"""A fake autopilot made of pymavlink's MAVLink 2 packer/parser and its own UDP socket on 127.0.0.1 (test helper).

System 1, component 1 (MAV_COMP_ID_AUTOPILOT1), ArduPilot. tiltlink ``udpout:``s to it, as to a
flight controller behind a router; it answers to the port tiltlink's datagrams come from.
Independent of tiltlink's code: only pymavlink encodes and decodes.
"""

from __future__ import annotations

import socket
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class AutopilotPeer:
    def __init__(self, mav_type: int = mavlink2.MAV_TYPE_QUADROTOR) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.005)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=mavlink2.MAV_COMP_ID_AUTOPILOT1)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.mav_type = mav_type
        self.armed = False
        self.peer: tuple[str, int] | None = None
        self.received: list[tuple[float, Any]] = []  # (arrival, time.monotonic() s; message), in arrival order

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> AutopilotPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, msg: Any) -> None:
        if self.peer is None:
            return  # tiltlink's port not known yet
        self.sock.sendto(msg.pack(self.mav), self.peer)
        self.mav.seq = (self.mav.seq + 1) % 256

    def heartbeat(self) -> None:
        base_mode = ARMED if self.armed else DISARMED
        self.send(self.mav.heartbeat_encode(self.mav_type, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode, 0, 4))

    def pump(self) -> list[tuple[float, Any]]:
        """Reads what is waiting (the first read waits up to the socket timeout); returns the new messages."""
        new: list[tuple[float, Any]] = []
        timeout_s = self.sock.gettimeout()
        try:
            while True:
                try:
                    data, self.peer = self.sock.recvfrom(65535)
                except (TimeoutError, BlockingIOError):
                    break
                self.sock.settimeout(0.0)
                now = time.monotonic()
                new += [(now, m) for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        finally:
            self.sock.settimeout(timeout_s)
        self.received.extend(new)
        return new

    def of_type(self, kind: str) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in self.received if m.get_type() == kind]
