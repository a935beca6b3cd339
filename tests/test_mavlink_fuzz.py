"""Hostile MAVLink input against a real `tiltlink run` over real UDP (issue 16): fuzz and floods.

tiltlink reads a static tilt from a CSV in real time (every tick valid) and sends to a GCS socket
(``AttitudeWatch``); ``mavlink_attacker.py``, another process with only pymavlink, sends fuzzed or
flooding messages to tiltlink's port. Judged: the process never crashes (exit 0 on SIGTERM, no
traceback, no handler error in its accounting), every tick's ATTITUDE is published (time_boot_ms
steps of 20 ms), ATTITUDE arrives at 50 Hz +- 5 % with a bounded largest gap, and afterwards every
parameter read back (PARAM_REQUEST_LIST) is within its ParamSpec range.

These are behaviour tests under load, not micro-benchmarks. The CI forms are reduced (a few
thousand messages per type, floods of 2000/s) and, on a shared 2-core machine, allow a looser
largest gap; ``pytest -m long`` runs the issue's figures (100 000 messages per type; 10 000/s
floods, no gap over 60 ms).
"""

from __future__ import annotations

import json
import math
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from gcs_peer import AttitudeWatch, free_udp_port
from installed import tiltlink_argv
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.core import tilt
from tiltlink.mavlink.params import PARAMS

pytestmark = pytest.mark.slow

ATTACKER = Path(__file__).with_name("mavlink_attacker.py")
RATE_HZ = 400.0
TICK_MS = 20  # [output] rate_hz = 50
HANDLED = ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET", "COMMAND_LONG", "COMMAND_INT", "HEARTBEAT")
FUZZED = (*HANDLED, "OTHER")  # OTHER: every other message of the common dialect, random fields
CI_GAP_S = 0.25  # CI: the largest ATTITUDE gap allowed on a shared, noisy machine (the long form: 0.06 s)


@dataclass
class Window:
    """The ATTITUDE stream heard while one attack was being sent."""

    sent: dict[str, int]
    start: float
    end: float
    arrivals: np.ndarray = field(default_factory=lambda: np.zeros(0))
    boot_ms: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sends: np.ndarray = field(default_factory=lambda: np.zeros(0))  # tiltlink's own record: when it sent ticks

    @property
    def rate_hz(self) -> float:
        """Arrivals per second over the window (the ticks heard in it, counted from the first)."""
        if len(self.arrivals) < 2:
            return 0.0
        return (len(self.arrivals) - 1) / (self.arrivals[-1] - self.arrivals[0])

    @property
    def largest_gap_s(self) -> float:
        """The longest time without a new ATTITUDE arriving at the GCS (the window's ends included)."""
        return float(np.diff(np.concatenate([[self.start], self.arrivals, [self.end]])).max())

    @property
    def largest_send_gap_s(self) -> float:
        """The longest time between two sends of ticks, by tiltlink's own clock (its --latency-out record)."""
        return float(np.diff(self.sends).max()) if len(self.sends) > 1 else math.inf

    def describe(self) -> str:
        return (
            f"sent {self.sent} in {self.end - self.start:.2f} s: ATTITUDE {len(self.arrivals)} at "
            f"{self.rate_hz:.2f} Hz, largest gap {1000 * self.largest_gap_s:.0f} ms at the GCS, "
            f"{1000 * self.largest_send_gap_s:.0f} ms between tiltlink's sends, "
            f"{int(np.sum(np.diff(self.arrivals) > 0.06))} arrival gaps over 60 ms"
        )


class Tiltlink:
    """`tiltlink run` (CSV, static tilt, real time) sending to an AttitudeWatch; attacks sent to its port."""

    def __init__(self, tmp_path: Path, seconds: float, mavlink: str = "") -> None:
        self.csv, self.config = tmp_path / "static.csv", tmp_path / "tiltlink.toml"
        m = tilt.gravity_from_roll_pitch(math.radians(3.0), math.radians(-2.0)).tolist()
        rows = "".join(f"{i / RATE_HZ:.6f},{m[0]!r},{m[1]!r},{m[2]!r}\n" for i in range(int(seconds * RATE_HZ)))
        self.csv.write_text("time_s,x,y,z\n" + rows)
        self.config.write_text(
            f'[sensor]\ndriver = "csv"\n[sensor.csv]\npath = "{self.csv}"\n'
            "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
            '[output]\nrate_hz = 50.0\n[rerun]\nsink = "off"\n'
            # A fuzzed HEARTBEAT may be an armed quadrotor's autopilot: its guard would rightly reject every
            # tick. The HEARTBEATs still reach AutopilotState (no crash); only the rejection is off here.
            '[validity]\nairborne = "ignore"\n[mavlink]\n' + mavlink,
            encoding="utf-8",
        )
        self.watch = AttitudeWatch()
        self.latency = tmp_path / "latency.npy"  # (read, sent, first tick, last tick) ns per block with ticks
        argv = tiltlink_argv("run", "--config", str(self.config), "--connect", f"udpout:127.0.0.1:{self.watch.port}")
        argv += ["--latency-out", str(self.latency)]
        self.proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.stderr = ""
        self.windows: list[Window] = []
        assert self.watch.wait_attitude(), "no ATTITUDE from tiltlink"
        assert self.watch.peer is not None

    def attack(self, kinds: str, count: int, rate_per_s: float, seed: int = 1) -> Window:
        """Runs the attacker (kinds, count per kind, paced at rate_per_s) while listening; the window it was sent in."""
        assert self.watch.peer is not None
        argv = [sys.executable, str(ATTACKER), str(self.watch.peer[1]), str(rate_per_s), kinds, str(count), str(seed)]
        attacker = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
        while attacker.poll() is None:
            self.watch.pump(0.05)
            assert self.proc.poll() is None, self.finish()
        self.watch.pump(0.1)  # what was on its way
        out = json.loads(attacker.stdout.read().strip().splitlines()[-1])
        attacker.stdout.close()
        window = Window(out["sent"], out["start"], out["end"])
        heard = np.array(self.watch.attitude)
        # Each tick once, at its first arrival: a REQUEST_MESSAGE for ATTITUDE sends the last one again.
        _, first = np.unique(heard[:, 1], return_index=True)
        heard = heard[np.sort(first)]
        inside = (heard[:, 0] >= window.start) & (heard[:, 0] <= window.end)
        window.arrivals, window.boot_ms = heard[inside, 0], heard[inside, 1].astype(np.int64)
        self.windows.append(window)
        return window

    def read_parameters(self) -> dict[str, float]:
        """PARAM_REQUEST_LIST as a GCS, answered in full (retried: a datagram may be lost under load)."""
        self.watch.parse_all = True
        values: dict[str, float] = {}
        for _ in range(5):
            self.watch.messages.clear()
            self.watch.send(self.watch.mav.param_request_list_encode(1, 191))
            self.watch.pump(1.0)
            values.update({m.param_id: m.param_value for m in self.watch.messages if m.get_type() == "PARAM_VALUE"})
            if len(values) == len(PARAMS):
                break
        self.watch.parse_all = False
        return values

    def finish(self) -> str:
        """SIGTERM (once), then the process's stderr."""
        if self.proc.stderr is not None and not self.proc.stderr.closed:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            _, self.stderr = self.proc.communicate(timeout=30)
            self.watch.close()
            if self.latency.exists():
                sent_s = np.load(self.latency)[:, 1] / 1e9
                for window in self.windows:
                    window.sends = sent_s[(sent_s >= window.start) & (sent_s <= window.end)]
        return self.stderr

    def input_accounting(self) -> dict[str, float]:
        """The exit line's MAVLink input counts, and its longest poll, apply and ATTITUDE interval (ms)."""
        line = re.search(
            r"MAVLink input: received (\d+) messages; handler errors (\d+); parameter sets refused (\d+); "
            r"polls over budget (\d+); longest poll ([\d.]+) ms \(CPU ([\d.]+) ms\), parameter apply ([\d.]+) ms "
            r"\(CPU ([\d.]+) ms\); longest ATTITUDE interval ([\d.]+) ms \(CPU ([\d.]+) ms\)",
            self.stderr,
        )
        assert line, self.stderr
        names = ("received", "errors", "refused", "over_budget", "poll_ms", "poll_cpu_ms", "apply_ms", "apply_cpu_ms")
        return dict(zip((*names, "attitude_interval_ms", "attitude_interval_cpu_ms"), map(float, line.groups())))


def _check_attitude(window: Window, max_gap_s: float) -> None:
    """Every tick published, in order; 50 Hz +- 5 % at the GCS; no gap over max_gap_s in tiltlink's sends.

    The gap is judged on tiltlink's own send times: the GCS here is a Python process on the same
    shared machine, whose own stalls would count as tiltlink's (its largest gap is printed, and
    must stay under CI_GAP_S).
    """
    assert len(window.arrivals) >= 20, window.describe()
    steps = np.diff(window.boot_ms)
    assert np.all(steps == TICK_MS), (window.describe(), np.unique(steps))  # every tick published, in order
    assert 47.5 <= window.rate_hz <= 52.5, window.describe()
    assert window.largest_send_gap_s <= max_gap_s, window.describe()
    assert window.largest_gap_s <= max(max_gap_s, CI_GAP_S), window.describe()


def _check_parameters(values: dict[str, float]) -> None:
    assert set(values) == {p.name for p in PARAMS}, values
    for spec in PARAMS:
        value = values[spec.name]
        assert math.isfinite(value) and spec.minimum <= value <= spec.maximum, (spec.name, value)
        if spec.kind in (int, bool):
            assert value == round(value), (spec.name, value)
    assert values["TILT_SEND_ATT"] == 1.0 and values["TILT_RATE_HZ"] == 50.0  # never sent otherwise (attacker)


def _check_exit(link: Tiltlink) -> None:
    stderr = link.finish()
    assert link.proc.returncode == 0, stderr
    assert "Traceback" not in stderr, stderr


def _clean_accounting(link: Tiltlink) -> dict[str, int]:
    stderr = link.finish()
    accounting = link.input_accounting()
    assert accounting["errors"] == 0, stderr  # every input was handled, none by the last-resort guard
    print("tiltlink", accounting)
    # Recorded, so a stall can be placed on any machine (judged by the send times, not by these)
    assert accounting["poll_ms"] > 0 and accounting["poll_cpu_ms"] > 0, stderr
    assert accounting["attitude_interval_ms"] >= TICK_MS / 2, stderr
    return accounting


def _fuzz(tmp_path: Path, count: int, rate_per_s: float, max_gap_s: float, min_handled: float) -> None:
    seconds = 60 + 3 * len(FUZZED) * count / rate_per_s  # the CSV outlasts generating, sending, reading back
    link = Tiltlink(tmp_path, seconds)
    try:
        window = link.attack(",".join(FUZZED), count, rate_per_s)
        values = link.read_parameters()
    finally:
        link.finish()
    print(window.describe())
    assert window.sent == dict.fromkeys(FUZZED, count)
    _check_exit(link)
    accounting = _clean_accounting(link)  # first: a failure below then shows where tiltlink's time went
    _check_attitude(window, max_gap_s)
    _check_parameters(values)
    # Most reached tiltlink: its socket sheds what arrives while its poll budget is spent, which on a
    # loaded machine can be a third (14 000 sent at 2000/s: 94 % handled at load 5, 70 % at load 8).
    assert accounting["received"] >= min_handled * len(FUZZED) * count, accounting


def test_fuzzed_fields_of_every_handled_message_never_crash_or_set_out_of_range(tmp_path: Path) -> None:
    """1000 fuzzed messages of each handled type (and of the others), interleaved, at 1000/s (CI form)."""
    _fuzz(tmp_path, count=1000, rate_per_s=1000.0, max_gap_s=CI_GAP_S, min_handled=0.5)


@pytest.mark.long
def test_fuzzed_fields_long(tmp_path: Path) -> None:
    """The issue's figure: 125 000 fuzzed messages of each type at 1500/s (tiltlink must handle half at least)."""
    _fuzz(tmp_path, count=125_000, rate_per_s=1500.0, max_gap_s=0.06, min_handled=0.5)


def _floods(tmp_path: Path, kinds: list[str], count: int, rate_per_s: float, max_gap_s: float, mavlink: str = ""):
    link = Tiltlink(tmp_path, 60 + len(kinds) * (3 * count / rate_per_s + 5), mavlink)
    windows = []
    try:
        for i, kind in enumerate(kinds):
            windows.append(link.attack(kind, count, rate_per_s, seed=10 + i))
        values = link.read_parameters()
    finally:
        link.finish()
    for window in windows:
        print(window.describe())
    _check_exit(link)
    accounting = _clean_accounting(link)  # first: a failure below then shows where tiltlink's time went
    for window in windows:
        _check_attitude(window, max_gap_s)
    _check_parameters(values)
    if "TOGGLE" in kinds:  # accepted sets were applied: how long that took is recorded
        assert accounting["apply_ms"] > 0 and accounting["apply_cpu_ms"] > 0, link.stderr
    return link, windows, accounting


def test_flood_of_each_handled_type_keeps_attitude_at_50_hz(tmp_path: Path) -> None:
    """2000 messages/s of each handled type in turn (1 s each), then accepted toggling PARAM_SETs (CI form)."""
    _floods(tmp_path, [f"FLOOD_{k}" for k in HANDLED] + ["TOGGLE"], 2000, 2000.0, CI_GAP_S)


@pytest.mark.long
def test_flood_of_each_handled_type_long(tmp_path: Path) -> None:
    """The issue's figures: 10 000 messages/s of each handled type for 10 s each; 50 Hz +- 5 %, no gap over 60 ms."""
    _floods(tmp_path, [f"FLOOD_{k}" for k in HANDLED] + ["TOGGLE"], 100_000, 10_000.0, 0.06)


@pytest.mark.parametrize("rate_per_s", [500.0, 7000.0])
def test_param_set_flood_with_persist_keeps_attitude_and_writes_the_last_value(tmp_path: Path, rate_per_s) -> None:
    """Issue 16, defect 2: accepted sets toggling TILT_LPF_HZ at 500/s and 7000/s for 3 s, persist_params on.

    Before: 20 Hz with a 2.5 s gap at 500/s, nothing for 2-3 s at 7000/s (a filter rebuild and a
    file write per set). After: 50 Hz, one rebuild per poll, one write per 2 s at most, and the
    set made just before SIGTERM is in the file.
    """
    link, windows, _ = _floods(
        tmp_path, ["TOGGLE"], int(3 * rate_per_s), rate_per_s, CI_GAP_S, mavlink="persist_params = true\n"
    )
    text = link.config.read_text(encoding="utf-8")
    assert re.search(r"cutoff_hz = (5|6)\.0", text), text
    writes = re.search(r"parameter changes written to .*: (\d+) writes", link.stderr)
    assert writes and 1 <= int(writes.group(1)) <= 3 / 2 + 3, link.stderr


def test_the_set_made_just_before_sigterm_is_persisted(tmp_path: Path) -> None:
    """persist_params writes at most once per 2 s: a set held back by that limit is written on SIGTERM."""
    link = Tiltlink(tmp_path, 40, mavlink="persist_params = true\n")
    try:
        link.attack("TOGGLE", 200, 1000.0)  # the first set is written at once, the others held back
        link.watch.parse_all = True
        link.watch.send(link.watch.mav.param_set_encode(1, 191, b"TILT_LPF_HZ", 7.5, mavlink2.MAV_PARAM_TYPE_REAL32))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(
            m.get_type() == "PARAM_VALUE" and m.param_value == 7.5 for m in link.watch.messages
        ):
            link.watch.pump(0.05)
    finally:
        stderr = link.finish()
    assert link.proc.returncode == 0 and "Traceback" not in stderr, stderr
    assert "cutoff_hz = 7.5" in link.config.read_text(encoding="utf-8")


def test_a_second_tiltlink_on_the_same_udpin_port_exits_with_one_line(tmp_path: Path) -> None:
    """Issue 16, defect 9. Exit 1, as for any MAVLink link that cannot be opened (a busy tcpin: port too)."""
    port = free_udp_port()
    config = tmp_path / "tiltlink.toml"
    config.write_text('[rerun]\nsink = "off"\n', encoding="utf-8")
    argv = tiltlink_argv("run", "--config", str(config), "--connect", f"udpin:127.0.0.1:{port}")
    first = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and first.poll() is None:
            try:  # bound yet? (a bind without SO_REUSEADDR fails once it is)
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                    probe.bind(("127.0.0.1", port))
            except OSError:
                break
            time.sleep(0.05)
        second = subprocess.run(argv + ["--duration", "5"], capture_output=True, text=True, timeout=60)
    finally:
        first.send_signal(signal.SIGTERM)
        _, first_err = first.communicate(timeout=30)
    assert second.returncode == 1, second.stderr
    assert second.stderr == (
        f"tiltlink: error: [mavlink] connect = 'udpin:127.0.0.1:{port}': cannot open: UDP port {port} is already "
        "in use by another process\n"
    )
    assert first.returncode == 0, first_err
