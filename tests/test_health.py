"""Health: STATUSTEXT-worthy events on state changes only, and the CRITICAL heartbeat state."""

from __future__ import annotations

import re

import numpy as np

from tiltlink.app.health import Health
from tiltlink.config import MavlinkSettings
from tiltlink.core.ticks import empty_ticks
from tiltlink.samples import TickBatch

S = 1_000_000_000


def _ticks(valid: list[bool], reason: str = "norm_high") -> TickBatch:
    k = len(valid)
    base = empty_ticks()
    v = np.array(valid, dtype=bool)
    return TickBatch(
        **{
            **{
                name: np.resize(getattr(base, name), (k,) + getattr(base, name).shape[1:])
                for name in (
                    "t_mono_ns",
                    "m_tilt",
                    "pitch_deg",
                    "roll_deg",
                    "mav_roll_rad",
                    "mav_pitch_rad",
                    "quaternion",
                    "rate_frd_rad_s",
                    "norm",
                )
            },
            "valid": v,
            "reason": np.where(v, "", reason).astype(object),
        }
    )


def test_rejection_warning_once_then_back_with_hysteresis():
    health = Health(MavlinkSettings(reject_warn_percent=20.0, reject_window_s=5.0), start_ns=0)
    events = []
    t = 0
    for second in range(30):
        bad = 10 <= second < 15  # five seconds of 60 % rejected ticks
        for _ in range(10):
            t += S // 10
            valid = [True] * 5 if not bad else [True, True, False, False, False]
            events += [(second, e.severity, e.text) for e in health.update(_ticks(valid), t)]
    assert [(e[1], e[2].split()[0]) for e in events] == [("warning", "rejecting"), ("info", "rejections")]
    assert "(norm_high)" in events[0][2]
    assert 10 <= events[0][0] <= 11 and 15 <= events[1][0] <= 19


def test_the_filters_first_rejected_ticks_raise_no_warning():
    health = Health(MavlinkSettings(), start_ns=0)
    assert health.update(_ticks([False] * 4 + [True]), S // 10) == []
    events = []
    for i in range(2, 100):
        events += health.update(_ticks([True] * 5), i * S // 10)
    assert events == []


def test_the_start_up_window_of_starting_ticks_raises_no_warning():
    # A fresh pipeline with the motion gate: its first second is `starting` (the gate's window filling),
    # 40 % of a 5 s window at 2.5 s. That is the warm-up, not a rejection: no STATUSTEXT (it used to send
    # "rejecting 40% (starting)", which held the next STATUSTEXT, e.g. a cross-check warning, for 1 s).
    health = Health(MavlinkSettings(reject_warn_percent=20.0, reject_window_s=5.0), start_ns=0)
    events = []
    for i in range(1, 100):
        valid = i > 10
        events += health.update(_ticks([valid] * 5, reason="starting"), i * S // 10)
    assert events == []
    assert health.rejected_percent() == 0.0
    # Other reasons still count: 3 of 5 rejected as norm_high from 10 s on.
    for i in range(100, 160):
        events += health.update(_ticks([True, True, False, False, False]), i * S // 10)
    assert [e.text.split()[::2] for e in events] == [["rejecting", "(norm_high)"]], events
    assert not health.critical(16 * S)


def test_critical_after_no_valid_tick_and_back():
    health = Health(MavlinkSettings(critical_after_s=2.0), start_ns=0)
    assert not health.critical(S)
    health.update(_ticks([True]), S)
    # 1 of 2 ticks in the window rejected (a warning) and no valid tick for 2.5 s (critical).
    assert [e.severity for e in health.update(_ticks([False]), int(3.5 * S))] == ["warning", "critical"]
    assert health.critical(int(3.5 * S))
    assert health.update(_ticks([False]), 4 * S) == []  # no repeat while it stays critical
    assert [e.text for e in health.update(_ticks([True]), 5 * S)][-1] == "valid tilt again"
    assert not health.critical(5 * S)
    for event_text in ("rejecting 100% (norm_high)", "no valid tilt for 2 s"):
        assert len(event_text) <= 50


def test_rejected_share_is_the_share_of_the_ticks_inside_the_window():
    # Running totals: after any sequence of blocks (empty ones and gaps included) the share equals
    # the one counted from scratch over the ticks of the last reject_window_s.
    rng = np.random.default_rng(7)
    health = Health(MavlinkSettings(reject_window_s=2.0), start_ns=0)
    seen: list[tuple[int, int, int]] = []
    t = 0
    for _ in range(3000):
        t += int(rng.choice([S // 100, S // 20, 3 * S]))  # mostly 10 ms, sometimes a gap past the window
        valid = (rng.random(int(rng.integers(0, 4))) < 0.7).tolist()
        health.update(_ticks(valid, reason=str(rng.choice(["norm_high", "norm_low"]))), t)
        seen.append((t, len(valid), valid.count(False)))
        inside = [(k, r) for when, k, r in seen if t - when <= 2 * S]
        ticks = sum(k for k, _ in inside)
        expected = 100.0 * sum(r for _, r in inside) / ticks if ticks else 0.0
        assert health.rejected_percent() == expected


def test_the_dominant_reason_is_the_most_frequent_in_the_window_ties_to_the_first_seen():
    # Blocks of 0-4 ticks with mixed reasons, `starting` among them (left out), and gaps past the window:
    # after every block, the reason counted from scratch over the window's ticks, a tie going to the
    # reason seen first in the window (Counter.most_common's order).
    rng = np.random.default_rng(3)
    health = Health(MavlinkSettings(reject_window_s=1.0), start_ns=0)
    seen: list[tuple[int, list[str]]] = []
    t = 0
    for _ in range(2000):
        t += int(rng.choice([S // 50, S // 10, 2 * S], p=[0.8, 0.18, 0.02]))
        reasons = [
            str(r) for r in rng.choice(["", "moving", "norm_low", "norm_high", "starting"], int(rng.integers(0, 5)))
        ]
        ticks = _ticks([r == "" for r in reasons])
        ticks.reason[:] = np.array(reasons, dtype=object)
        health.update(ticks, t)
        seen.append((t, reasons))
        window = [r for when, block in seen if t - when <= S for r in block if r not in ("", "starting")]
        counts = {r: window.count(r) for r in dict.fromkeys(window)}  # first seen first
        expected = max(counts, key=lambda r: counts[r]) if counts else ""
        assert health.dominant_reason() == expected


def test_the_warning_and_the_status_line_name_the_dominant_reason(caplog):
    from tiltlink.app.status_line import StatusLine
    from tiltlink.config import Config
    from tiltlink.core.pipeline import Pipeline

    health = Health(MavlinkSettings(reject_warn_percent=20.0, reject_window_s=5.0), start_ns=0)
    assert health.dominant_reason() == ""
    events = []
    for i in range(1, 60):
        ticks = _ticks([True, False, False], "moving")
        if i % 3 == 0:
            ticks = _ticks([True, False], "norm_low")
        events += health.update(ticks, i * S // 10)
    assert health.dominant_reason() == "moving"
    assert [e.text for e in events] == ["rejecting 63% (moving)"]
    status = StatusLine(None, None)  # not a terminal: a log line a minute, from the second one on
    pipeline = Pipeline(Config(), 400.0)
    with caplog.at_level("INFO", logger="tiltlink.app.run"):
        status.update(0, pipeline, health)
        status.update(61 * S, pipeline, health)
    assert re.search(r"rejected +\d+\.\d% \(moving\)  log off", caplog.text), caplog.text
