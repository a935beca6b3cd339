"""systemd notification (sd_notify(3)) without libsystemd: READY=1, WATCHDOG=1, STOPPING=1.

Under systemd with ``Type=notify`` and ``WatchdogSec=``, the service manager passes
``NOTIFY_SOCKET`` (a unix datagram socket path; a leading ``@`` means the abstract namespace) and
``WATCHDOG_USEC`` (the watchdog interval, microseconds; ``WATCHDOG_PID`` names the process it is
meant for). tiltlink sends ``READY=1`` once it runs, ``WATCHDOG=1`` from its main loop every half
interval (as sd_watchdog_enabled(3) advises), so a hung loop is killed and restarted by systemd,
and ``STOPPING=1`` on the way out. Without ``NOTIFY_SOCKET`` nothing is sent. Sending never raises
and never blocks: a failure is logged once.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


class SystemdNotifier:
    def __init__(self, socket_path: str, watchdog_usec: int | None = None) -> None:
        self.address = "\0" + socket_path[1:] if socket_path.startswith("@") else socket_path
        self.watchdog_period_ns = watchdog_usec * 1000 // 2 if watchdog_usec else None
        self._next_watchdog_ns: int | None = None
        self._failed = False
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.setblocking(False)
        self.sent = 0

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] = os.environ) -> SystemdNotifier | None:
        """A notifier when run under systemd with notify access, else None."""
        path = environ.get("NOTIFY_SOCKET", "")
        if not path or not (path.startswith("/") or path.startswith("@")):
            return None
        usec: int | None = None
        pid = environ.get("WATCHDOG_PID", "")
        if environ.get("WATCHDOG_USEC", "").isdigit() and (not pid or pid == str(os.getpid())):
            usec = int(environ["WATCHDOG_USEC"]) or None
        return cls(path, usec)

    def notify(self, state: str) -> bool:
        try:
            self._sock.sendto(state.encode(), self.address)
        except OSError as exc:
            if not self._failed:
                log.warning("systemd notify socket %s: %s (further failures not logged)", self.address, exc)
                self._failed = True
            return False
        self.sent += 1
        return True

    def ready(self, now_ns: int, status: str = "") -> None:
        self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))
        if self.watchdog_period_ns is not None:
            self.notify("WATCHDOG=1")
            self._next_watchdog_ns = now_ns + self.watchdog_period_ns

    def tick(self, now_ns: int) -> None:
        """From the main loop: WATCHDOG=1 when half the watchdog interval has passed."""
        if self._next_watchdog_ns is None or now_ns < self._next_watchdog_ns:
            return
        self.notify("WATCHDOG=1")
        self._next_watchdog_ns = now_ns + self.watchdog_period_ns  # type: ignore[operator]

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def close(self) -> None:
        self._sock.close()


__all__ = [
    "SystemdNotifier",
]
