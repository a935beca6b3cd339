"""Soak (issue 5): `tiltlink run` with the sim at 1 kHz and Rerun file logging for 30 minutes.

Not in the default run (marker ``long``): ``pytest -m long tests/test_soak.py``. The length can be
shortened for a try-out with ``TILTLINK_SOAK_MINUTES=2``. The work is done by scripts/soak.py
(also usable on its own); this test runs it and asserts every one of its checks.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "soak.py"


def _soak_module():
    spec = importlib.util.spec_from_file_location("tiltlink_soak", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.long
def test_soak_30_minutes_at_1khz_memory_queues_and_accounting(tmp_path: Path) -> None:
    soak = _soak_module()
    minutes = float(os.environ.get("TILTLINK_SOAK_MINUTES", "30"))
    args = soak.parse_args(["--minutes", f"{minutes:g}", "--out", str(tmp_path)])
    report = soak.soak(args)
    failed = [name for name, ok in report["checks"].items() if not ok]
    assert not failed, (failed, {k: v for k, v in report.items() if k != "rss_trace"})
    assert report["rss_growth_percent"] < 100 * soak.GROWTH_LIMIT
    a = report["accounting"]
    assert a["read"] == a["logged"] + a["dropped"] and a["ticks"] == a["accepted"] + a["rejected"]


def _report(tmp_path: Path, rss_kib: list[float], accounting: str, returncode: int = 0) -> dict:
    """scripts/soak.py's verdict on a made-up 10-minute trace (one RSS sample every 5 s) and exit log."""
    soak = _soak_module()
    args = soak.parse_args(["--minutes", "10", "--out", str(tmp_path)])
    (tmp_path / "logs").mkdir(exist_ok=True)
    samples = [{"t_s": 5.0 * i, "VmRSS": v, "Threads": 13, "fds": 11} for i, v in enumerate(rss_kib)]
    log = f"2026-01-01 00:00:00,000 INFO tiltlink.app.run: {accounting}\n"
    return soak.evaluate(args, samples, log, returncode, 600.0, {"ATTITUDE": 30_000}, tmp_path)


GOOD = (
    "accounting: read 600000 samples = Rerun logged 599000 + dropped 1000 (queue peak 40 of 512); "
    "30000 ticks = accepted 29000 + rejected 1000; published 29000; MAVLink sent 117000, not sent 0; "
    "gap-lost 0 samples"
)


def test_soak_verdict_passes_a_flat_trace_and_catches_a_leak_and_a_lost_sample(tmp_path: Path) -> None:
    """The checks themselves (fast, default run): flat memory and a sawtooth pass; a leak or one lost sample fails."""
    flat = [200_000.0 + (i % 3) for i in range(121)]
    report = _report(tmp_path, flat, GOOD)
    assert report["passed"], report["checks"]
    assert report["rss_growth_percent"] < 0.01 and report["accounting"]["read"] == 600_000
    leak = [200_000.0 * (1 + 0.0012 * i) for i in range(121)]  # +14 % over 10 min: windows 3.3 min apart, +8 %
    report = _report(tmp_path, leak, GOOD)
    assert not report["checks"]["memory growth < 5 %"]
    assert report["rss_slope_mib_per_h"] > 100
    # Rerun's footer index: +12 % over each 2-minute segment, back at each rotation; no growth.
    sawtooth = [200_000.0 * (1 + 0.12 * (i % 24) / 24) for i in range(121)]
    report = _report(tmp_path, sawtooth, GOOD)
    assert report["checks"]["memory growth < 5 %"], report
    assert report["rss_median_growth_percent"] != report["rss_growth_percent"]
    assert min(report["rss_sawtooth_kib"]) > 0.1 * 200_000
    # The same sawtooth on a leak: its troughs and peaks both rise.
    report = _report(tmp_path, [v * (1 + 0.0012 * i) for i, v in enumerate(sawtooth)], GOOD)
    assert not report["checks"]["memory growth < 5 %"]
    lost = GOOD.replace("dropped 1000", "dropped 999")
    assert not _report(tmp_path, flat, lost)["checks"]["read = Rerun logged + dropped"]
    assert not _report(tmp_path, flat, GOOD.replace("rejected 1000", "rejected 999"))["checks"][
        "ticks = accepted + rejected"
    ]
    assert not _report(tmp_path, flat, "stopped after 600 s")["passed"]  # no accounting line
    assert not _report(tmp_path, flat, GOOD, returncode=1)["passed"]
