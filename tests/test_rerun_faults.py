"""Issue 5, Rerun and process faults: `tiltlink run` as a real process, heard on a real UDP socket.

Every test runs the installed console script with a calm sim (no external acceleration, no
vibration: every tick is valid, so ATTITUDE goes out at the configured 50 Hz) and counts the
ATTITUDE messages that arrive on a raw UDP socket decoded by pymavlink's MAVLink 2 parser while
the fault is on. The recordings are real .rrd files, read back with `tiltlink replay` and checked
with `rerun rrd verify`.

Faults: a log folder that cannot be created (error, or run on with ``required = false``); a full
disk (RLIMIT_FSIZE in the child: Python ignores SIGXFSZ, so the writes fail with EFBIG, as on a
full card); a slow disk (the .rrd path is a FIFO this test drains at 20 kB/s: rerun's writer
blocks in write(2) exactly as on a stalled SD card); a live viewer that never connects (the gRPC
server's buffer is capped by ``live_memory_mb``); rotation by size and age with a total cap;
SIGKILL in the middle of a run.
"""

from __future__ import annotations

import os
import re
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from installed import tiltlink_argv as _tiltlink
from pymavlink.dialects.v20 import common as mavlink2

pytestmark = pytest.mark.slow

RATE_HZ = 50.0  # [output] rate_hz (default)
CALM = {"sensor.sim": {"ext_accel": False, "vibration_rms_g": 0.0}}


def _rerun_cli() -> str:
    return str(Path(sys.executable).with_name("rerun"))


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def _write_config(path: Path, sections: dict[str, dict[str, object]]) -> Path:
    lines = []
    for name, values in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


class Listener(threading.Thread):
    """A raw UDP socket on 127.0.0.1; every MAVLink message kept with its arrival time (host monotonic)."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[tuple[float, object]] = []
        self.lock = threading.Lock()
        self.halt = threading.Event()
        self.start()

    def run(self) -> None:
        while not self.halt.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            now = time.monotonic()
            msgs = self.parser.parse_buffer(data) or []
            with self.lock:
                self.received.extend((now, m) for m in msgs)

    def of_type(self, name: str) -> list[tuple[float, object]]:
        with self.lock:
            return [(t, m) for t, m in self.received if m.get_type() == name]

    def statustexts(self) -> list[tuple[float, str]]:
        return [(t, m.text) for t, m in self.of_type("STATUSTEXT")]

    def close(self) -> None:
        self.halt.set()
        self.join(2)
        self.sock.close()


class RssSampler(threading.Thread):
    """The resident memory of a process (VmRSS, KiB), sampled every 0.25 s: (host monotonic, KiB)."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid = pid
        self.samples: list[tuple[float, int]] = []
        self.start()

    def run(self) -> None:
        status = Path(f"/proc/{self.pid}/status")
        while True:
            try:
                text = status.read_text()
            except OSError:
                return
            match = re.search(r"^VmRSS:\s+(\d+) kB", text, re.MULTILINE)
            if match is None:  # a zombie: the process has exited
                return
            self.samples.append((time.monotonic(), int(match.group(1))))
            time.sleep(0.25)

    def growth_mib(self, t_from: float, t_to: float) -> float:
        """Largest RSS in [t_from, t_to] minus the RSS at t_from, MiB."""
        inside = [kib for t, kib in self.samples if t_from <= t <= t_to]
        assert len(inside) >= 4, self.samples
        return (max(inside) - inside[0]) / 1024


def _start(cfg: Path, listener: Listener, duration_s: float, cwd: Path, **popen: object) -> subprocess.Popen:
    return subprocess.Popen(
        _tiltlink(
            "run", "--config", str(cfg), "--duration", str(duration_s), "--connect", f"udpout:127.0.0.1:{listener.port}"
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=cwd,
        text=True,
        **popen,
    )


def _attitude_rate(listener: Listener, t_from: float, t_to: float) -> tuple[float, float, int]:
    """ATTITUDE arrivals in [t_from, t_to]: (rate over the window, largest gap between two, count)."""
    arrivals = np.array([t for t, _ in listener.of_type("ATTITUDE") if t_from <= t <= t_to])
    assert len(arrivals) > 10, f"{len(arrivals)} ATTITUDE in a {t_to - t_from:.1f} s window"
    return len(arrivals) / (t_to - t_from), float(np.max(np.diff(arrivals))), len(arrivals)


def _tiltlink_lines(stderr: str, level: str) -> list[str]:
    """tiltlink's own log lines of a level (rerun's Rust logging has its own format)."""
    return [line for line in stderr.splitlines() if f" {level} tiltlink" in line]


def _logger_problems(stderr: str) -> list[str]:
    """The Rerun logger's WARNING and ERROR lines (each problem must be one line, not one per sample)."""
    return [
        line
        for line in stderr.splitlines()
        if " tiltlink.rerun.logger:" in line and re.search(r" (ERROR|WARNING) ", line)
    ]


def _accounting(stderr: str) -> dict[str, int]:
    match = re.search(r"read (\d+) samples = Rerun logged (\d+) \+ dropped (\d+)", stderr)
    assert match is not None, stderr
    read, logged, dropped = map(int, match.groups())
    return {"read": read, "logged": logged, "dropped": dropped}


def _replay_rows(rrd: Path, out: Path) -> tuple[int, str]:
    done = subprocess.run(_tiltlink("replay", str(rrd), "--out", str(out)), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return len(out.read_text().splitlines()) - 1, done.stderr


def _verify(rrd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([_rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _report(name: str, **figures: object) -> None:
    """Measured figures, printed for the README (pytest -s, or -rA shows them)."""
    print(f"[{name}] " + ", ".join(f"{k}={v}" for k, v in figures.items()))


# ----------------------------------------------------------------------------- log folder at start


def test_a_log_folder_that_cannot_be_made_stops_the_start_or_with_required_false_is_run_without(tmp_path):
    """A regular file where the folder's parent should be: no folder can be made there, root or not."""
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file")
    folder = blocker / "logs"
    required = _write_config(tmp_path / "required.toml", {"rerun": {"dir": str(folder)}, **CALM})
    listener = Listener()
    try:
        done = subprocess.run(
            _tiltlink(
                "run", "--config", str(required), "--duration", "5", "--connect", f"udpout:127.0.0.1:{listener.port}"
            ),
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
        )
        # An output that cannot be written is exit 1 (as an unwritable replay --out), one line, no traceback.
        assert done.returncode == 1, done.stderr
        errors = [line for line in done.stderr.splitlines() if line.startswith("tiltlink: error:")]
        assert len(errors) == 1 and "Traceback" not in done.stderr, done.stderr
        assert str(folder) in errors[0] and "[rerun] dir" in errors[0], errors[0]
        assert listener.of_type("ATTITUDE") == []  # nothing started
    finally:
        listener.close()

    optional = _write_config(tmp_path / "optional.toml", {"rerun": {"dir": str(folder), "required": False}, **CALM})
    listener = Listener()
    try:
        t0 = time.monotonic()
        proc = _start(optional, listener, 6.0, tmp_path)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        warnings = [line for line in _tiltlink_lines(err, "WARNING") if "Rerun" in line]
        assert len(warnings) == 1, err
        assert str(folder) in warnings[0] and "[rerun] dir" in warnings[0] and "running on without" in warnings[0]
        texts = [text for _, text in listener.statustexts() if "Rerun" in text]
        assert texts == ["tiltlink: Rerun log off: cannot write it"], listener.statustexts()
        # MAVLink as usual: from the first ATTITUDE to the end of the run.
        first = listener.of_type("ATTITUDE")[0][0]
        rate, gap, n = _attitude_rate(listener, first + 0.5, t0 + 6.0)
        _report("no log folder", attitude_hz=round(rate, 2), max_gap_s=round(gap, 3), n=n)
        assert abs(rate - RATE_HZ) <= 0.05 * RATE_HZ, rate
        assert not folder.exists()
        assert _accounting(err)["logged"] == 0
    finally:
        listener.close()


# ----------------------------------------------------------------------------- sink faults during a run

FAULT_RUN_S = 14.0
FSIZE_LIMIT = 200_000  # bytes: the default sim writes ~95 kB/s, so the "disk" is full after ~2 s
FIFO_DRAIN_BYTES_S = 20_000  # the slow disk takes a fifth of what tiltlink writes


class SlowDisk(threading.Thread):
    """The reading end of the FIFO tiltlink writes its .rrd to: FIFO_DRAIN_BYTES_S, then as fast as it can.

    Everything read is kept, so that what got through can be checked as a recording.
    """

    def __init__(self, fifo: Path) -> None:
        super().__init__(daemon=True)
        os.mkfifo(fifo)
        self.fd = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # before tiltlink opens it for writing
        self.data = bytearray()
        self.fast = threading.Event()
        self.writer_seen = False
        self.start()

    def run(self) -> None:
        step_s = 0.1
        while True:
            want = 1 << 20 if self.fast.is_set() else int(FIFO_DRAIN_BYTES_S * step_s)
            try:
                got = os.read(self.fd, want)
            except BlockingIOError:  # the writer is there, nothing to read yet
                self.writer_seen = True
                got = None
            if got == b"" and self.writer_seen:  # the writer closed it: the recording is complete
                break
            if got:
                self.writer_seen = True
                self.data.extend(got)
            time.sleep(0.005 if self.fast.is_set() else step_s)
        os.close(self.fd)


def _limit_file_size() -> None:  # in the child, before exec: a "disk" that is full at FSIZE_LIMIT bytes
    resource.setrlimit(resource.RLIMIT_FSIZE, (FSIZE_LIMIT, FSIZE_LIMIT))


@pytest.fixture(scope="module")
def sink_faults(tmp_path_factory):
    """Three runs side by side: full disk, slow disk, live server nobody connects to.

    Returns {name: dict(listener, stderr, returncode, t0, rss, ...)}.
    """
    tmp = tmp_path_factory.mktemp("sink_faults")
    port = _free_port()
    setups = {
        "disk_full": ({"rerun": {"path": str(tmp / "full.rrd")}}, {"preexec_fn": _limit_file_size}),
        "slow_disk": ({"rerun": {"path": str(tmp / "slow.rrd"), "queue_blocks": 64, "rotate_mb": 0.0}}, {}),
        "live": (
            {"rerun": {"sink": "live", "port": port, "live_memory_mb": 0.1}, "sensor.sim": {"rate_hz": 1000.0}},
            {},
        ),
    }
    slow = SlowDisk(tmp / "slow.rrd")
    runs = {}
    for name, (sections, popen) in setups.items():
        sim = {**CALM["sensor.sim"], **sections.get("sensor.sim", {})}
        cfg = _write_config(tmp / f"{name}.toml", {**sections, "sensor.sim": sim})
        listener = Listener()
        t0 = time.monotonic()
        proc = _start(cfg, listener, FAULT_RUN_S, tmp, **popen)
        runs[name] = {"listener": listener, "proc": proc, "t0": t0, "rss": RssSampler(proc.pid)}
    runs["live"]["port"] = port
    # The live run: a viewer connects only at the very end (tiltlink stops at FAULT_RUN_S): it gets
    # what the server kept, no more than live_memory_mb.
    # The full disk: when the file reaches the limit (polled here, while waiting for the others).
    full_rrd, full_watch = tmp / "full.rrd", {}

    def watch_full() -> None:
        end = time.monotonic() + 60
        while time.monotonic() < end and runs["disk_full"]["proc"].poll() is None:
            if full_rrd.exists() and full_rrd.stat().st_size >= FSIZE_LIMIT:
                full_watch["t"] = time.monotonic()
                return
            time.sleep(0.01)

    watcher = threading.Thread(target=watch_full, daemon=True)
    watcher.start()
    # Start-up takes seconds on a loaded host: the run's own clock starts with its first ATTITUDE.
    deadline = time.monotonic() + 60
    for run in runs.values():
        while not run["listener"].of_type("ATTITUDE") and time.monotonic() < deadline:
            time.sleep(0.05)
        attitudes = run["listener"].of_type("ATTITUDE")
        run["t_first"] = attitudes[0][0] if attitudes else time.monotonic()
    late = tmp / "late.rrd"
    time.sleep(max(0.0, runs["live"]["t_first"] + FAULT_RUN_S - 4.0 - time.monotonic()))
    attitudes = runs["live"]["listener"].of_type("ATTITUDE")
    runs["live"]["viewer_at_s"] = attitudes[-1][1].time_boot_ms / 1000 if attitudes else float("nan")
    viewer = subprocess.Popen(
        [
            _rerun_cli(),
            f"rerun+http://127.0.0.1:{port}/proxy",
            "--save",
            str(late),
            # its own local server on a free loopback port (the default is 9876 on all interfaces)
            "--bind",
            "127.0.0.1",
            "--port",
            str(_free_port()),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    time.sleep(max(0.0, runs["slow_disk"]["t_first"] + FAULT_RUN_S - 0.5 - time.monotonic()))
    slow.fast.set()  # tiltlink is closing: let it finish its file
    for run in runs.values():
        _, run["stderr"] = run["proc"].communicate(timeout=90)
        run["returncode"] = run["proc"].returncode
        run["t_end"] = time.monotonic()
        run["listener"].close()
    try:
        viewer.wait(timeout=10)
    except subprocess.TimeoutExpired:
        viewer.send_signal(signal.SIGINT)
        viewer.wait(timeout=10)
    runs["live"]["late_rrd"] = late
    slow.join(30)
    runs["slow_disk"]["received"] = bytes(slow.data)
    runs["slow_disk"]["copy"] = tmp / "slow-copy.rrd"
    runs["slow_disk"]["copy"].write_bytes(slow.data)
    watcher.join(5)
    runs["disk_full"]["rrd"] = full_rrd
    runs["disk_full"]["t_full"] = full_watch.get("t", float("inf"))
    runs["tmp"] = tmp
    return runs


def _rerun_notices(run: dict) -> list[tuple[float, str]]:
    return [(t, text) for t, text in run["listener"].statustexts() if "Rerun" in text]


def _last_attitude(run: dict) -> float:
    return run["listener"].of_type("ATTITUDE")[-1][0]


@pytest.mark.flaky(reruns=1)
def test_disk_full_during_a_run_leaves_mavlink_at_its_rate_and_is_reported_once(sink_faults):
    run = sink_faults["disk_full"]
    err = run["stderr"]
    assert run["returncode"] == 0, err
    notices = _rerun_notices(run)
    assert [text for _, text in notices] == ["tiltlink: Rerun log stopped: write failed"], notices
    problems = _logger_problems(err)
    assert len(problems) == 1 and "full.rrd" in problems[0] and " ERROR " in problems[0], err
    assert "File too large" in err  # rerun's own line: EFBIG, the RLIMIT_FSIZE "disk" is full
    # From the moment the file stopped at the limit (this test watched it) to the end of the run.
    t_full, t_last = run["t_full"], _last_attitude(run)
    assert t_last - t_full > 6.0, "the disk filled too late to measure"
    # Found at the next flush, or (when rerun 0.41's writer died during a flush, which then hangs)
    # between two flush slices, where the file is seen at its size limit.
    assert notices[0][0] - t_full < 3.0
    rate, gap, n = _attitude_rate(run["listener"], t_full, t_last)
    counts = _accounting(err)
    _report(
        "disk full",
        attitude_hz=round(rate, 2),
        max_gap_s=round(gap, 3),
        n=n,
        window_s=round(t_last - t_full, 1),
        reported_after_s=round(notices[0][0] - t_full, 1),
        **counts,
    )
    assert abs(rate - RATE_HZ) <= 0.05 * RATE_HZ, rate
    assert counts["dropped"] > 0 and counts["logged"] + counts["dropped"] == counts["read"]
    # What reached the disk before it filled is still a recording: replay reads it, up to the cut.
    rrd = run["rrd"]
    assert rrd.stat().st_size <= FSIZE_LIMIT
    rows, replay_err = _replay_rows(rrd, sink_faults["tmp"] / "full.csv")
    assert "cut short" in replay_err or "no footer" in replay_err, replay_err
    assert rows >= counts["logged"] // 8 - 2  # 400 Hz -> 50 Hz ticks


@pytest.mark.flaky(reruns=1)
def test_a_slow_disk_leaves_mavlink_at_its_rate_with_a_bounded_queue(sink_faults):
    run = sink_faults["slow_disk"]
    err = run["stderr"]
    assert run["returncode"] == 0, err
    notices = _rerun_notices(run)
    assert [text for _, text in notices] == ["tiltlink: Rerun log behind: samples dropped"], notices
    problems = _logger_problems(err)
    assert len(problems) == 1 and "cannot keep up" in problems[0], err
    t_behind, t_last = notices[0][0], _last_attitude(run)
    assert t_last - t_behind > 6.0
    rate, gap, n = _attitude_rate(run["listener"], t_behind, t_last)
    growth = run["rss"].growth_mib(t_behind, t_last)
    counts = _accounting(err)
    _report(
        "slow disk",
        attitude_hz=round(rate, 2),
        max_gap_s=round(gap, 3),
        n=n,
        rss_growth_mib=round(growth, 1),
        bytes_through=len(run["received"]),
        **counts,
    )
    assert abs(rate - RATE_HZ) <= 0.05 * RATE_HZ, rate
    assert counts["logged"] > 0 and counts["dropped"] > 0.3 * counts["read"]  # the disk took a fraction
    assert counts["logged"] + counts["dropped"] == counts["read"]
    assert re.search(r"queue peak (\d+) of 64", err), err
    assert growth < 16.0, run["rss"].samples
    # What the slow disk took is a complete recording, holding exactly the samples counted as logged.
    copy = run["copy"]
    assert _verify(copy).returncode == 0, _verify(copy).stderr
    from tiltlink.rerun.reader import read_rrd

    assert len(read_rrd(copy).t_mono_ns) == counts["logged"]


@pytest.mark.flaky(reruns=1)
def test_a_live_viewer_that_never_connects_costs_no_mavlink_and_bounded_memory(sink_faults):
    run = sink_faults["live"]
    err = run["stderr"]
    assert run["returncode"] == 0, err
    assert _rerun_notices(run) == []
    first, last = run["listener"].of_type("ATTITUDE")[0][0], _last_attitude(run)
    rate, gap, n = _attitude_rate(run["listener"], first + 1.0, last)
    growth = run["rss"].growth_mib(first + 4.0, last)
    counts = _accounting(err)
    assert counts["dropped"] == 0 and counts["logged"] == counts["read"]
    # The viewer that connected at the end got only what the server kept (live_memory_mb = 0.1).
    from tiltlink.rerun.reader import read_rrd

    late = read_rrd(run["late_rrd"])
    kept_s = (late.t_mono_ns[-1] - late.t_mono_ns[0]) / 1e9
    first_kept_s = (late.t_mono_ns[0] - late.epoch_ns) / 1e9
    _report(
        "live, no viewer",
        attitude_hz=round(rate, 2),
        max_gap_s=round(gap, 3),
        n=n,
        rss_growth_mib=round(growth, 1),
        late_viewer_got_s=round(kept_s, 1),
        first_kept_s=round(first_kept_s, 1),
        viewer_connected_at_s=round(run["viewer_at_s"], 1),
        late_bytes=run["late_rrd"].stat().st_size,
        **counts,
    )
    assert abs(rate - RATE_HZ) <= 0.05 * RATE_HZ, rate
    assert growth < 16.0, run["rss"].samples
    # It connected ~10 s into the run and got the live data from then on, and of the time before, only
    # what the server kept: the last second or two, not the whole run.
    assert run["viewer_at_s"] > 8.0, run["viewer_at_s"]
    assert run["viewer_at_s"] - first_kept_s < 3.0, (run["viewer_at_s"], first_kept_s)


# ----------------------------------------------------------------------------- rotation


def _segment_samples(paths: list[Path]) -> list[np.ndarray]:
    from tiltlink.rerun.reader import read_rrd

    return [read_rrd(p).t_mono_ns for p in paths]


@pytest.mark.flaky(reruns=1)
def test_rotation_by_size_and_age_keeps_complete_segments_under_the_total_cap(tmp_path):
    """By size in [rerun] dir with a cap (and files tiltlink did not write beside them); by age with [rerun] path."""
    logs = tmp_path / "logs"
    logs.mkdir()
    foreign = {
        "notes.rrd": b"not ours",
        "tiltlink-backup.rrd": b"a name tiltlink never gives",
        "flight-20200101T000000Z.rrd": b"someone else's",
    }
    for name, data in foreign.items():
        (logs / name).write_bytes(data)
    old = logs / "tiltlink-20200101T000000Z.rrd"  # an earlier run's recording: the first to go
    old.write_bytes(b"\0" * 300_000)
    os.utime(old, (1577836800, 1577836800))
    cap_mb, rotate_mb = 0.6, 0.15
    # Rotation is checked before each batch: a segment overruns rotate_mb or rotate_min by up to one batch.
    # At batch_s = 1 s that is ~0.1 MB here (the cap then keeps one segment only) and up to 1 s of the 2.4 s
    # span below; batch_s = 0.5 s keeps both as the bounds here were set for.
    size_rerun = {"dir": str(logs), "rotate_mb": rotate_mb, "max_total_mb": cap_mb, "batch_s": 0.5}
    by_size = _write_config(tmp_path / "size.toml", {"rerun": size_rerun, **CALM})
    age_rerun = {"path": str(tmp_path / "aged" / "run.rrd"), "rotate_mb": 0.0, "rotate_min": 0.04, "batch_s": 0.5}
    by_age = _write_config(tmp_path / "age.toml", {"rerun": age_rerun, **CALM})
    run_s = 9.0
    listeners = {"size": Listener(), "age": Listener()}
    t0 = time.monotonic()
    procs = {
        "size": _start(by_size, listeners["size"], run_s, tmp_path),
        "age": _start(by_age, listeners["age"], run_s, tmp_path),
    }
    errs = {}
    for name, proc in procs.items():
        _, errs[name] = proc.communicate(timeout=90)
        listeners[name].close()
        assert proc.returncode == 0, errs[name]
    t_end = time.monotonic()

    # By size: the folder's tiltlink recordings stay under the cap; nobody else's file is touched.
    for name, data in foreign.items():
        assert (logs / name).read_bytes() == data
    assert not old.exists()
    # In writing order: two segments started within one second are tiltlink-<UTC>.rrd and tiltlink-<UTC>-2.rrd,
    # whose names sort the other way round.
    segments = sorted(logs.glob("tiltlink-2*.rrd"), key=lambda p: p.stat().st_mtime_ns)
    total = sum(p.stat().st_size for p in segments)
    deleted = re.findall(r"deleted \d+ oldest recording\(s\)[^:]*: (.*)", errs["size"])
    assert any("tiltlink-20200101T000000Z.rrd" in d for d in deleted), errs["size"]
    assert total <= cap_mb * 1_000_000, [(p.name, p.stat().st_size) for p in segments]
    assert len(segments) >= 2
    for p in segments:
        assert _verify(p).returncode == 0, (p, _verify(p).stderr)
    rows, _ = _replay_rows(segments[-1], tmp_path / "last.csv")
    assert rows > 0  # the last segment may hold only the final batch (a rotation just before the end)
    # Consecutive segments join without a lost sample: the next starts one sample period after the last.
    times = _segment_samples(segments)
    joins_s = [(b[0] - a[-1]) / 1e9 for a, b in zip(times, times[1:])]
    assert all(0 < j < 2.5 / 400 for j in joins_s), joins_s

    # By age: every segment kept (no cap), together exactly the samples logged, each complete.
    aged = sorted((tmp_path / "aged").glob("run*.rrd"), key=lambda p: p.stat().st_mtime_ns)
    assert [p.name for p in aged][:3] == ["run.rrd", "run-2.rrd", "run-3.rrd"], aged
    for p in aged:
        assert _verify(p).returncode == 0, (p, _verify(p).stderr)
    times = _segment_samples(aged)
    counts = _accounting(errs["age"])
    assert sum(len(t) for t in times) == counts["logged"] == counts["read"]
    spans_s = [(t[-1] - t[0]) / 1e9 for t in times[:-1]]
    assert all(2.4 - 0.6 <= s <= 2.4 + 0.6 for s in spans_s), spans_s  # rotate_min = 0.04 min = 2.4 s

    for name, listener in listeners.items():
        first = listener.of_type("ATTITUDE")[0][0]
        rate, gap, n = _attitude_rate(listener, first + 0.5, min(t_end, listener.of_type("ATTITUDE")[-1][0]))
        _report(f"rotation by {name}", attitude_hz=round(rate, 2), max_gap_s=round(gap, 3), n=n)
        assert abs(rate - RATE_HZ) <= 0.05 * RATE_HZ, rate
        assert [t for _, t in listener.statustexts() if "Rerun" in t] == []
    _report(
        "rotation",
        size_segments=[p.stat().st_size for p in segments],
        total=total,
        age_segments=len(aged),
        wall_s=round(t_end - t0, 1),
    )


# ----------------------------------------------------------------------------- SIGKILL


@pytest.mark.flaky(reruns=1)
def test_after_sigkill_the_recording_so_far_replays(tmp_path):
    rrd = tmp_path / "killed.rrd"
    cfg = _write_config(tmp_path / "kill.toml", {"rerun": {"path": str(rrd)}, **CALM})
    listener = Listener()
    try:
        proc = _start(cfg, listener, 60.0, tmp_path)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(listener.of_type("ATTITUDE")) < 250:  # 5 s of output
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=30)
        assert proc.returncode == -signal.SIGKILL
        time.sleep(0.2)
        published = listener.of_type("ATTITUDE")
    finally:
        listener.close()
    assert len(published) >= 250
    assert _verify(rrd).returncode != 0  # no footer: rerun's verify says so, the data is there
    out = tmp_path / "killed.csv"
    rows, err = _replay_rows(rrd, out)
    warnings = [line for line in err.splitlines() if "WARNING" in line]
    assert warnings and all("killed.rrd" in w for w in warnings) and "no footer" in err, err
    # The ticks replayed cover the run up to the last batch (batch_s = 1 s) before the kill.
    last_boot_s = published[-1][1].time_boot_ms / 1000
    replay_last_s = float(out.read_text().splitlines()[-1].split(",")[0])
    _report(
        "sigkill", published=len(published), replayed_rows=rows, missing_tail_s=round(last_boot_s - replay_last_s, 2)
    )
    assert last_boot_s - replay_last_s < 2.0, (last_boot_s, replay_last_s)
    assert rows >= len(published) - 1.5 * RATE_HZ
