"""A stderr nobody reads (a paused terminal, a parent that collects the output only at the end) never
stalls `tiltlink run`: its log lines wait in a bounded queue, or are dropped and counted."""

from __future__ import annotations

import fcntl
import os
import socket
import subprocess
import threading
import time
from pathlib import Path

from installed import tiltlink_argv
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.app.console import ConsoleWriter

F_SETPIPE_SZ = 1031  # fcntl.F_SETPIPE_SZ, named in the fcntl module from Python 3.10 on Linux only


def _small_pipe() -> tuple[int, int]:
    r, w = os.pipe()
    fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", F_SETPIPE_SZ), 4096)
    return r, w


def _fill(fd: int) -> int:
    """Write into ``fd`` until the pipe is full; the number of bytes it took."""
    os.set_blocking(fd, False)
    total = 0
    try:
        while True:
            total += os.write(fd, b"." * 512)
    except BlockingIOError:
        pass
    os.set_blocking(fd, True)
    return total


def _read_all(fd: int) -> bytes:
    chunks = []
    while chunk := os.read(fd, 65536):
        chunks.append(chunk)
    os.close(fd)
    return b"".join(chunks)


def test_console_writer_never_blocks_keeps_the_oldest_lines_and_says_how_many_it_dropped():
    r, w = _small_pipe()
    console = ConsoleWriter(w, limit_bytes=16384)
    os.close(w)  # the writer has its own descriptor
    lines = [f"line {i:05d} {'x' * 89}\n" for i in range(1000)]  # 100 bytes each: 100 kB into a 4 kB pipe

    writer = threading.Thread(target=lambda: [console.write(line) for line in lines])
    writer.start()
    writer.join(30)
    assert not writer.is_alive()  # every write returned although nobody reads the pipe
    assert console.dropped_writes > 500 and console.pending_bytes <= 16384

    reader_out: list[bytes] = []
    reader = threading.Thread(target=lambda: reader_out.append(_read_all(r)))
    reader.start()
    assert console.close(timeout_s=30)  # a reader came: everything queued went out
    reader.join(30)
    got = reader_out[0].decode().splitlines(keepends=True)
    kept = len(lines) - console.dropped_writes
    assert got[:-1] == lines[:kept]  # the oldest lines, whole and in order; the newest were dropped
    assert got[-1] == f"tiltlink: {console.dropped_writes} log writes dropped: stderr was not being read\n"


def test_console_writer_stops_quietly_when_the_reader_is_gone():
    r, w = _small_pipe()
    console = ConsoleWriter(w)
    os.close(w)
    os.close(r)  # EPIPE from now on (Python ignores SIGPIPE)
    for i in range(100):
        console.write(f"line {i}\n")
    assert console.close(timeout_s=30)


def test_tiltlink_run_keeps_sending_attitude_while_nobody_reads_its_stderr(tmp_path: Path):
    """A full stderr pipe from the start: ATTITUDE flows anyway, and the log arrives once someone reads."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    port = sock.getsockname()[1]
    config = tmp_path / "tiltlink.toml"
    config.write_text('[sensor]\ndriver = "sim"\n[rerun]\nsink = "off"\n')
    r, w = _small_pipe()
    _fill(w)  # the first byte tiltlink writes to stderr would block
    proc = subprocess.Popen(
        tiltlink_argv("run", "--config", str(config), "--duration", "30", "--connect", f"udpout:127.0.0.1:{port}"),
        stdout=subprocess.DEVNULL,
        stderr=w,
        cwd=tmp_path,
    )
    os.close(w)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    attitude = 0
    deadline = time.monotonic() + 60
    try:
        while attitude < 150 and time.monotonic() < deadline and proc.poll() is None:
            try:
                data, _ = sock.recvfrom(65536)
            except TimeoutError:
                continue
            attitude += sum(m.get_type() == "ATTITUDE" for m in parser.parse_buffer(data) or [])
        # 3 s of ATTITUDE at 50 Hz while the pipe was full (the old loop stopped at its first log line)
        assert attitude >= 150, attitude
        assert proc.poll() is None
        proc.terminate()  # now read stderr: what was queued comes out, the run ends as usual
        err = _read_all(r).decode()
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
    assert err.startswith(".")  # the pipe's old content first
    text = err.lstrip(".")
    assert "Traceback" not in text
    assert "SIGTERM: stopping" in text and "MAVLink input:" in text  # the start, and the exit lines
