"""Test helper: a serial bridge's firmware played into a real pseudo-terminal by a thread.

``BridgePlayer`` writes a sensor at a known, fixed tilt (plus seeded white noise) into the
master side of a pty at a fixed sample rate on the host clock, in ``chunk`` samples per write,
as ascii lines or binary frames (drivers/PROTOCOL.md), with a gyro at a fixed rate when given
(``gyro_rad_s``: gx,gy,gz columns or gyro frames, GYRO_COUNTS_PER_RAD_S). Optional damage: noise bytes between
frames, frames skipped (the counter still advances, as a bridge whose transmit buffer is full
does), frames with a flipped payload byte (bad CRC), garbage ascii lines. Writes never block: when
nobody reads the port (before tiltlink opens it), bytes are dropped as a UART would drop them.
"""

from __future__ import annotations

import errno
import fcntl
import os
import threading
import time
import tty

import numpy as np
from tiltlink.drivers.serial_bridge import encode_frame

COUNTS_PER_G = 4096  # the played part: int16 counts, 4096 per g (+-8 g)
GYRO_COUNTS_PER_RAD_S = 1000  # its gyro: int16 mrad/s ([sensor.serial] gyro_scale = 0.001, the default)


class Pty:
    """A pseudo-terminal pair; ``path`` is the port tiltlink opens (the slave side)."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line editing before pyserial configures it
        self.path = os.ttyname(self.slave)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError as exc:
                if exc.errno != errno.EBADF:
                    raise


class BridgePlayer(threading.Thread):
    def __init__(
        self,
        master_fd: int,
        m_sensor: np.ndarray,
        *,
        fmt: str = "binary",
        rate_hz: float = 1000.0,
        chunk: int = 10,
        seconds: float = 10.0,
        noise_g: float = 0.002,
        temp_c: float | None = 24.5,
        columns: str = "t_us,x,y,z",
        damage: bool = False,
        seed: int = 7,
        start: threading.Event | None = None,
        drift_ppm: float = 0.0,
        gyro_rad_s: np.ndarray | None = None,
        gyro_noise_rad_s: float = 0.01,
    ) -> None:
        super().__init__(daemon=True)
        self.fd = master_fd
        self.m_sensor = np.asarray(m_sensor, dtype=np.float64)
        self.fmt = fmt
        self.rate_hz = rate_hz
        self.chunk = chunk
        self.seconds = seconds
        self.noise_g = noise_g
        self.temp_c = temp_c
        self.columns = columns
        self.damage = damage
        self.rng = np.random.default_rng(seed)
        self.start_event = start
        self.drift_ppm = drift_ppm
        self.gyro_rad_s = None if gyro_rad_s is None else np.asarray(gyro_rad_s, dtype=np.float64)
        self.gyro_noise_rad_s = gyro_noise_rad_s
        self.sent_gyro: dict[int, tuple[int, int, int]] = {}  # seq -> gyro counts, for the samples in sent
        self.stop = threading.Event()
        self.sent: dict[int, tuple[int, tuple[int, int, int]]] = {}  # seq -> (t_us, counts), frames sent whole
        self.skipped: list[int] = []  # seq of frames never sent
        self.corrupted: list[int] = []  # seq of frames sent with a bad CRC
        self.dropped_bytes = 0  # bytes a full pty buffer refused
        self.first_write_s: float | None = None
        self.samples_written = 0  # samples handed to the pty so far (in order: seq < samples_written)

    def counts(self, n: int) -> np.ndarray:
        g = self.m_sensor + self.rng.normal(0.0, self.noise_g, (n, 3))
        return np.round(g * COUNTS_PER_G).astype(np.int64)

    def gyro_counts(self, n: int) -> np.ndarray | None:
        if self.gyro_rad_s is None:
            return None
        w = self.gyro_rad_s + self.rng.normal(0.0, self.gyro_noise_rad_s, (n, 3))
        return np.round(w * GYRO_COUNTS_PER_RAD_S).astype(np.int64)

    def _encode(self, seq: int, t_us: int, c: np.ndarray, gc: np.ndarray | None = None) -> bytes:
        xyz = (int(c[0]), int(c[1]), int(c[2]))
        gyro = None if gc is None else (int(gc[0]), int(gc[1]), int(gc[2]))
        if gyro is not None:
            self.sent_gyro[seq] = gyro  # read only for the seqs in sent
        if self.fmt == "binary":
            frame = encode_frame(seq, t_us, xyz, self.temp_c, gyro=gyro)
            if self.damage:
                roll = self.rng.random()
                if roll < 0.01:
                    self.skipped.append(seq)
                    return b""
                if roll < 0.02:
                    self.corrupted.append(seq)
                    damaged = bytearray(frame)
                    damaged[int(self.rng.integers(3, len(frame)))] ^= 1 << int(self.rng.integers(0, 8))
                    return bytes(damaged)
                if roll < 0.04:
                    noise = self.rng.integers(0, 256, int(self.rng.integers(1, 12)), dtype=np.uint8).tobytes()
                    if self.rng.random() < 0.5:
                        noise += b"\xa5\x5a" + bytes([12])  # a false sync with a plausible length
                    self.sent[seq] = (t_us, xyz)
                    return noise + frame
            self.sent[seq] = (t_us, xyz)
            return frame
        fields = {"t_us": str(t_us), "x": str(xyz[0]), "y": str(xyz[1]), "z": str(xyz[2])}
        fields["temp_c"] = f"{self.temp_c:.2f}" if self.temp_c is not None else "nan"
        if gyro is not None:
            fields.update(gx=str(gyro[0]), gy=str(gyro[1]), gz=str(gyro[2]))
        line = ",".join(fields[c] for c in self.columns.split(",")) + "\n"
        if self.damage:
            roll = self.rng.random()
            if roll < 0.01:  # a line damaged on the wire: a lost sample
                self.corrupted.append(seq)
                return line[: len(line) // 2].replace(",", ";").encode() + b"\n"
            if roll < 0.02:
                line = "# bridge note\n" + line
        self.sent[seq] = (t_us, xyz)
        return line.encode()

    def run(self) -> None:
        if self.start_event is not None:
            self.start_event.wait(10)
        period = 1.0 / self.rate_hz
        device_period_us = 1e6 / self.rate_hz * (1 + self.drift_ppm * 1e-6)
        t0 = time.monotonic()
        self.first_write_s = t0
        total = int(self.seconds * self.rate_hz)
        seq = 0
        while seq < total and not self.stop.is_set():
            n = min(self.chunk, total - seq)
            c = self.counts(n)
            gc = self.gyro_counts(n)
            data = b"".join(
                self._encode(
                    seq + i, round((seq + i) * device_period_us) % (1 << 32), c[i], None if gc is None else gc[i]
                )
                for i in range(n)
            )
            seq += n
            self._write(data)
            self.samples_written = seq
            wait = t0 + seq * period - time.monotonic()
            if wait > 0:
                time.sleep(wait)

    def _write(self, data: bytes) -> None:
        try:
            flags = fcntl.fcntl(self.fd, fcntl.F_GETFL)
            fcntl.fcntl(self.fd, fcntl.F_SETFL, flags | os.O_NONBLOCK)
            written = os.write(self.fd, data)
        except BlockingIOError:
            written = 0
        except OSError:  # the test closed the pty (an unplugged cable)
            self.stop.set()
            return
        self.dropped_bytes += len(data) - written


class ReplugPlayer(threading.Thread):
    """An ascii ``x,y,z`` bridge (no t_us) at ``rate_hz`` behind a stable link, unplugged and plugged back.

    Every write is a random piece of the stream (cut anywhere, inside lines too), so tiltlink opens
    the port in the middle of a line as often as not. Every ``session_s`` the pty is closed (the
    port hangs up), the link is gone for ``down_s`` (the cable is out: nothing is sent, the samples
    of that time are never taken), then a new pty is made and linked at ``link`` (as udev does for a
    USB bridge) and the bridge streams on into it. ``replugs`` counts the replugs done.
    """

    def __init__(
        self,
        link: str,
        m_sensor: np.ndarray,
        *,
        replugs: int,
        session_s: float = 2.0,  # longer than the motion gate's window (1 s), which a fresh session must fill
        down_s: float = 0.0,
        rate_hz: float = 1000.0,
        noise_g: float = 0.001,
        seed: int = 16,
    ) -> None:
        super().__init__(daemon=True)
        self.link = link
        self.m_sensor = np.asarray(m_sensor, dtype=np.float64)
        self.target = replugs
        self.session_s = session_s
        self.down_s = down_s
        self.rate_hz = rate_hz
        self.noise_g = noise_g
        self.rng = np.random.default_rng(seed)
        self.stop = threading.Event()
        self.replugs = 0
        self.pieces = 0  # writes
        self.cut_pieces = 0  # writes that did not end at a line end
        self.pty = self._plug()

    def _plug(self) -> Pty:
        pty = Pty()
        tmp = self.link + ".new"
        os.symlink(pty.path, tmp)
        os.replace(tmp, self.link)  # atomic: the link always names a live pty or the last one
        return pty

    def _line(self) -> bytes:
        c = np.round((self.m_sensor + self.rng.normal(0.0, self.noise_g, 3)) * COUNTS_PER_G).astype(np.int64)
        return b"%d,%d,%d\n" % (c[0], c[1], c[2])

    def run(self) -> None:
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        session_end = t0 + self.session_s
        pending = b""
        seq = 0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= session_end:
                if self.replugs >= self.target:
                    break
                old = self.pty
                if self.down_s > 0:
                    os.unlink(self.link)
                    old.close()  # the cable comes out: the open port hangs up, and the port is gone
                    self.stop.wait(self.down_s)
                    self.pty = self._plug()
                    pending = b""  # what the bridge had not sent when it lost power
                    now = time.monotonic()
                    t0 = now - seq / self.rate_hz  # the samples of the down time are never taken
                else:
                    self.pty = self._plug()
                    old.close()  # the cable comes out: the open port hangs up
                self.replugs += 1
                session_end = now + self.session_s
            due = int((now - t0) * self.rate_hz) + 1
            while seq < due:
                pending += self._line()
                seq += 1
            cut = int(self.rng.integers(1, len(pending) + 1)) if pending else 0  # a random split
            piece, pending = pending[:cut], pending[cut:]
            if piece:
                written = self._write(piece)
                pending = piece[written:] + pending  # a full buffer: the rest goes with the next write
                self.pieces += written > 0
                self.cut_pieces += written > 0 and not piece[:written].endswith(b"\n")
            time.sleep(max(0.0, min(0.004, t0 + seq * period - time.monotonic())) + 0.001)
        self.pty.close()

    def _write(self, data: bytes) -> int:
        try:
            flags = fcntl.fcntl(self.pty.master, fcntl.F_GETFL)
            fcntl.fcntl(self.pty.master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
            return os.write(self.pty.master, data)
        except BlockingIOError:
            return 0
