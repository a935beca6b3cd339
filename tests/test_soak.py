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
