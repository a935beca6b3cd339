#!/usr/bin/env python3
"""Soak test: `tiltlink run` with the sim at 1 kHz and Rerun file logging for a long time (issue 5).

Runs the installed ``tiltlink`` console script as a child process, with a pymavlink listener on a
real UDP socket on 127.0.0.1 counting what it sends, samples the child's resident memory
(``VmRSS`` in /proc/PID/status), thread count and open file descriptors every ``--sample-s``
seconds, and at the end checks:

* **memory growth < 5 %**: the highest and the lowest RSS of the last ``--window-min`` minutes
  against those of the ``--window-min`` minutes right after the warm-up (``--warmup-min``: the
  filters settle, Rerun's batcher and the allocator reach their working set); growth is the larger
  of the two changes. RSS is a sawtooth with Rerun file logging: rerun keeps each chunk's index
  entry until it writes the file's footer, and a rotation (``[rerun] rotate_min``, 10 min) frees it.
  A window of one rotation period (the default, 10 min) holds a whole tooth, so the sawtooth
  compares like with like and a leak raises both its peaks and its troughs. The median growth and
  the least-squares RSS slope after the warm-up (MiB/h) are reported too, and the sawtooth's height.
* **queues bounded**: the Rerun queue peak reported by the run is <= ``[rerun] queue_blocks``,
  threads and file descriptors do not grow after the warm-up.
* **every sample and tick accounted for**: from the run's ``accounting:`` log line at exit,
  read = Rerun logged + dropped, ticks = accepted + rejected, and published <= accepted.
* the run exits 0 and the MAVLink ATTITUDE rate seen by the listener matches the tick rate.

Prints a report and writes ``soak.json`` in ``--out``. Exit code 0 when every check passes, 1 if not.

    python scripts/soak.py --minutes 30 --out /tmp/soak
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

GROWTH_LIMIT = 0.05  # memory growth allowed after the warm-up (issue 5)
ACCOUNTING = re.compile(
    r"accounting: read (?P<read>\d+) samples = Rerun logged (?P<logged>\d+) \+ dropped (?P<dropped>\d+) "
    r"\(queue peak (?P<peak>\d+) of (?P<capacity>\d+)\); (?P<ticks>\d+) ticks = accepted (?P<accepted>\d+) "
    r"\+ rejected (?P<rejected>\d+); published (?P<published>\d+); MAVLink sent (?P<sent>\d+), "
    r"not sent (?P<not_sent>\d+); gap-lost (?P<gap_lost>\d+) samples"
)


def tiltlink_executable() -> Path:
    """The installed console script beside this interpreter (not ``python -m``: see tests)."""
    return Path(sys.executable).with_name("tiltlink")


def proc_status(pid: int) -> dict[str, int]:
    """VmRSS (KiB), Threads and the number of open file descriptors of a live process, from /proc."""
    fields: dict[str, int] = {}
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "Threads"):
                fields[key] = int(value.split()[0])
    fields["fds"] = len(os.listdir(f"/proc/{pid}/fd"))
    return fields


class Listener(threading.Thread):
    """The GCS end of the link: a UDP socket on 127.0.0.1, pymavlink parsing, counts by message type."""

    def __init__(self) -> None:
        super().__init__(name="soak-listener", daemon=True)
        from pymavlink.dialects.v20 import common as mavlink2

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self.counts: dict[str, int] = {}
        self.first_s: float | None = None
        self.last_s: float | None = None
        self._quit = threading.Event()

    def run(self) -> None:
        while not self._quit.is_set():
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.monotonic()
            for msg in self._mav.parse_buffer(data) or []:
                kind = msg.get_type()
                self.counts[kind] = self.counts.get(kind, 0) + 1
                if kind == "ATTITUDE":
                    self.first_s = self.first_s if self.first_s is not None else now
                    self.last_s = now

    def stop(self) -> None:
        self._quit.set()
        self.join(2.0)
        self.sock.close()


def write_config(
    out: Path, port: int, rate_hz: float, output_hz: float, sink: str = "file", rerun_extra: tuple[str, ...] = ()
) -> Path:
    config = out / "soak.toml"
    config.write_text(
        "# written by scripts/soak.py\n"
        f'[sensor]\ndriver = "sim"\n[sensor.sim]\nrate_hz = {rate_hz!r}\nrealtime = true\n'
        f"[output]\nrate_hz = {output_hz!r}\n"
        f'[mavlink]\nconnect = "udpout:127.0.0.1:{port}"\n'
        f'[rerun]\nsink = "{sink}"\ndir = "{out / "logs"}"\n' + "".join(f"{item}\n" for item in rerun_extra),
        encoding="utf-8",
    )
    return config


def slope_per_hour(t_s: list[float], y: list[float]) -> float:
    """Least-squares slope of y against t, per hour."""
    n = len(t_s)
    if n < 2:
        return 0.0
    mt, my = sum(t_s) / n, sum(y) / n
    var = sum((t - mt) ** 2 for t in t_s)
    return 3600.0 * sum((t - mt) * (v - my) for t, v in zip(t_s, y, strict=True)) / var if var else 0.0


def soak(args: argparse.Namespace) -> dict[str, Any]:
    out = Path(args.out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    duration_s = args.minutes * 60.0
    listener = Listener()
    listener.start()
    config = write_config(out, listener.port, args.rate_hz, args.output_hz, args.rerun_sink, tuple(args.rerun))
    log_path = out / "tiltlink.log"
    samples: list[dict[str, float]] = []
    started = time.monotonic()
    with open(log_path, "w", encoding="utf-8") as log:
        proc = subprocess.Popen(
            [str(tiltlink_executable()), "run", "--config", str(config), "--duration", f"{duration_s:g}"],
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
        try:
            next_s = started
            while proc.poll() is None:
                now = time.monotonic()
                if now >= next_s:
                    try:
                        status = proc_status(proc.pid)
                    except (FileNotFoundError, ProcessLookupError):
                        break  # it has just ended
                    samples.append({"t_s": now - started, **status})
                    next_s += args.sample_s
                time.sleep(min(0.5, max(0.0, next_s - time.monotonic())))
            returncode = proc.wait(timeout=duration_s + 120)
        except BaseException:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
            raise
        finally:
            listener.stop()
    wall_s = time.monotonic() - started
    text = log_path.read_text(encoding="utf-8")
    return evaluate(args, samples, text, returncode, wall_s, listener.counts, out)


def evaluate(
    args: argparse.Namespace,
    samples: list[dict[str, float]],
    log_text: str,
    returncode: int,
    wall_s: float,
    counts: dict[str, int],
    out: Path,
) -> dict[str, Any]:
    checks: dict[str, bool] = {"exit code 0": returncode == 0}
    warmup_s, window_s = args.warmup_min * 60.0, args.window_min * 60.0
    after = [s for s in samples if s["t_s"] >= warmup_s]
    early = [s["VmRSS"] for s in after if s["t_s"] < warmup_s + window_s]
    late = [s["VmRSS"] for s in after if s["t_s"] >= samples[-1]["t_s"] - window_s] if samples else []
    report: dict[str, Any] = {
        "minutes": args.minutes,
        "rate_hz": args.rate_hz,
        "output_hz": args.output_hz,
        "wall_s": round(wall_s, 1),
        "returncode": returncode,
        "rss_samples": len(samples),
        "rss_first_kib": samples[0]["VmRSS"] if samples else None,
        "rss_peak_kib": max(s["VmRSS"] for s in samples) if samples else None,
    }
    if early and late:
        base, end = statistics.median(early), statistics.median(late)
        peak_growth = (max(late) - max(early)) / max(early)
        trough_growth = (min(late) - min(early)) / min(early)
        growth = max(peak_growth, trough_growth)
        report.update(
            rss_after_warmup_kib=base,
            rss_end_kib=end,
            rss_growth_percent=round(100 * growth, 2),
            rss_peak_growth_percent=round(100 * peak_growth, 2),
            rss_trough_growth_percent=round(100 * trough_growth, 2),
            rss_median_growth_percent=round(100 * (end - base) / base, 2),
            rss_sawtooth_kib=[max(early) - min(early), max(late) - min(late)],
            rss_slope_mib_per_h=round(slope_per_hour([s["t_s"] for s in after], [s["VmRSS"] / 1024 for s in after]), 2),
            threads=[min(s["Threads"] for s in after), max(s["Threads"] for s in after)],
            fds=[min(s["fds"] for s in after), max(s["fds"] for s in after)],
        )
        checks[f"memory growth < {100 * GROWTH_LIMIT:g} %"] = growth < GROWTH_LIMIT
        checks["threads do not grow"] = max(s["Threads"] for s in after) <= after[0]["Threads"] + 1
        checks["file descriptors do not grow"] = max(s["fds"] for s in after) <= after[0]["fds"] + 2
    else:
        checks["enough RSS samples after the warm-up"] = False
    match = ACCOUNTING.search(log_text)
    if match is None:
        checks["accounting line at exit"] = False
    else:
        a = {k: int(v) for k, v in match.groupdict().items()}
        report["accounting"] = a
        checks["read = Rerun logged + dropped"] = a["read"] == a["logged"] + a["dropped"]
        checks["ticks = accepted + rejected"] = a["ticks"] == a["accepted"] + a["rejected"]
        checks["published <= accepted"] = a["published"] <= a["accepted"]
        checks["Rerun queue peak <= capacity"] = a["peak"] <= a["capacity"]
        received = counts.get("ATTITUDE", 0)  # UDP on loopback: a datagram lost under load is allowed for
        checks["listener got >= 99 % of the published ATTITUDE"] = received >= 0.99 * a["published"]
        expected_reads = args.rate_hz * args.minutes * 60
        report["read_vs_expected"] = round(a["read"] / expected_reads, 4)
        checks["samples read within 2 % of rate x duration"] = abs(a["read"] / expected_reads - 1) < 0.02
        ticks_expected = args.output_hz * args.minutes * 60
        checks["ticks within 2 % of output rate x duration"] = abs(a["ticks"] / ticks_expected - 1) < 0.02
    stopped = re.search(r"stopped after .*", log_text)
    report["stopped_line"] = stopped.group(0) if stopped else None
    report["warnings"] = [line for line in log_text.splitlines() if " WARNING " in line or " ERROR " in line][:20]
    report["mavlink_received"] = counts
    rrds = sorted((out / "logs").glob("*.rrd"))
    report["rrd_bytes"] = sum(p.stat().st_size for p in rrds)
    report["checks"] = checks
    report["passed"] = all(checks.values())
    report["rss_trace"] = [[round(s["t_s"], 1), s["VmRSS"], s["Threads"], s["fds"]] for s in samples]
    (out / "soak.json").write_text(json.dumps(report, indent=1), encoding="utf-8")
    return report


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="run length (default: %(default)s)")
    parser.add_argument("--warmup-min", type=float, default=None, help="default: 3, or a tenth of a short run")
    parser.add_argument(
        "--window-min", type=float, default=None, help="RSS window, default: 10 (a rotate_min period) or a third"
    )
    parser.add_argument("--sample-s", type=float, default=5.0, help="RSS sampling period (default: %(default)s)")
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="sim sample rate (default: %(default)s)")
    parser.add_argument("--output-hz", type=float, default=50.0, help="[output] rate_hz (default: %(default)s)")
    parser.add_argument("--rerun-sink", choices=("file", "off"), default="file", help="(default: %(default)s)")
    parser.add_argument(
        "--rerun", action="append", default=[], metavar="KEY=VALUE", help="another [rerun] setting (TOML)"
    )
    parser.add_argument("--out", default="soak", help="folder for the config, log, .rrd and soak.json")
    args = parser.parse_args(argv)
    if args.warmup_min is None:
        args.warmup_min = min(3.0, args.minutes / 10)
    if args.window_min is None:
        args.window_min = min(10.0, args.minutes / 3)
    if args.warmup_min + 2 * args.window_min > args.minutes:
        parser.error("--minutes must cover the warm-up and two RSS windows")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    report = soak(args)
    shown = {k: v for k, v in report.items() if k != "rss_trace"}
    sys.stdout.write(json.dumps(shown, indent=1) + "\n")
    for name, ok in report["checks"].items():
        sys.stdout.write(f"{'PASS' if ok else 'FAIL'}  {name}\n")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
