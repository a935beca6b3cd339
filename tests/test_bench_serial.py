"""The bench's serial streaming pieces: the feed's bytes, and the paced script's parsers against tiltlink's own."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from tiltlink.drivers.serial_bridge import decode_ascii, decode_binary

from tiltlink.bench import paced_script, pty_feed


def _expected_g(rate_hz: float, n: int) -> np.ndarray:
    return np.array([pty_feed.counts_at(i / rate_hz) for i in range(n)]) / pty_feed.COUNTS_PER_G


def test_the_paced_script_reads_what_the_feed_writes_and_tiltlink_reads_the_same():
    rate_hz = 3200.0
    for fmt, parse in (("ascii", paced_script.parse_ascii), ("binary", paced_script.parse_binary)):
        data = b"".join(pty_feed.stream_bytes(fmt, rate_hz, 0.05, 0.002))
        samples, rest = parse(data)
        assert rest in (b"", b"\n") or len(rest) < 20
        np.testing.assert_array_equal(np.array(samples), _expected_g(rate_hz, 160), err_msg=fmt)
        decoded = decode_binary(data) if fmt == "binary" else decode_ascii(data, ("t_us", "x", "y", "z"))
        np.testing.assert_array_equal(decoded.raw / pty_feed.COUNTS_PER_G, np.array(samples), err_msg=fmt)


def test_the_paced_script_keeps_a_cut_frame_and_drops_a_damaged_one():
    frames = pty_feed.burst_bytes("binary", 1000.0, 0, 3)
    size = len(frames) // 3
    samples, rest = paced_script.parse_binary(frames[: 2 * size + 5])
    assert len(samples) == 2 and rest == frames[2 * size : 2 * size + 5]  # the cut frame waits for its end
    damaged = bytearray(frames)
    damaged[size + 8] ^= 0x10  # a payload byte of the second frame: its CRC fails
    samples, _ = paced_script.parse_binary(bytes(damaged))
    np.testing.assert_array_equal(np.array(samples), _expected_g(1000.0, 3)[[0, 2]])
    lines, rest = paced_script.parse_ascii(b"0,1,2,4096\ngarbage\n1000,1,2,40")
    assert lines == [(1 / 4096, 2 / 4096, 1.0)] and rest == b"1000,1,2,40"


def test_the_feeds_gyro_is_read_by_tiltlinks_decoders_beside_the_same_accelerometer():
    rate_hz = 1000.0
    rates = np.array([pty_feed.gyro_counts_at(i / rate_hz) for i in range(100)])
    plain = np.array([pty_feed.counts_at(i / rate_hz) for i in range(100)])
    for fmt in ("ascii", "binary"):
        data = b"".join(pty_feed.stream_bytes(fmt, rate_hz, 0.1, 0.002, gyro=True))
        columns = ("t_us", "x", "y", "z", "gx", "gy", "gz")
        decoded = decode_binary(data) if fmt == "binary" else decode_ascii(data, columns)
        np.testing.assert_array_equal(decoded.gyro, rates, err_msg=fmt)
        np.testing.assert_array_equal(decoded.raw, plain, err_msg=fmt)
    assert np.abs(rates).max() > 100  # mrad/s: it does rock


def test_the_feeds_gyro_is_the_rate_of_its_rocking():
    """On the chip's axes the gravity direction m turns as dm/dt = m x w (w the body rate, FLU)."""
    h = 0.005
    for t in np.linspace(0.3, 9.7, 25):
        m = np.array(pty_feed.counts_at(t)) / pty_feed.COUNTS_PER_G
        dm_dt = (
            (np.array(pty_feed.counts_at(t + h)) - np.array(pty_feed.counts_at(t - h))) / pty_feed.COUNTS_PER_G / 2 / h
        )
        w = np.array(pty_feed.gyro_counts_at(t)) / 1e3  # mrad/s -> rad/s
        np.testing.assert_allclose(dm_dt, np.cross(m, w), atol=0.03)  # counts' rounding over 2 h


def test_the_fused_cost_variants_are_checked_before_anything_runs(tmp_path):
    from tiltlink.bench.plan import Plan
    from tiltlink.bench.serial_stream import FUSED_VARIANTS, FusedCase, measure_fused_stream

    for quick in (True, False):
        plan = Plan.make(quick)
        assert plan.fused_cases and set(plan.fused_variants) <= set(FUSED_VARIANTS)
    for variants in (("accel-only", "fast"), ("accel-only", "fused", "fused + Rerun")):  # unknown; Rerun unpaired
        with pytest.raises(ValueError, match="fused stream variants"):
            measure_fused_stream(FusedCase("ascii", 1000.0), tmp_path, variants=variants)
    assert not any(tmp_path.iterdir())


def test_the_full_plans_streaming_sections_run_side_by_side_in_no_more_time_than_the_old_in_turn_plan():
    from tiltlink.bench.plan import Plan
    from tiltlink.bench.serial_stream import ACCEL_ONLY, ESTIMATORS, FUSED, GYRO_IGNORED

    plan = Plan.make(False)
    assert plan.fused_variants == (ACCEL_ONLY, GYRO_IGNORED, FUSED)  # Rerun off: the variants the target needs
    assert plan.fused_rounds >= 5 and plan.fused_s >= 20.0
    assert plan.serial_rounds >= 5 and plan.serial_s >= 15.0  # a median of paired ratios, and their range
    # the old plan: 3 rounds of 15 s (and the warm-up) for each process in turn, 5 fused variants or 3 serial ones
    for cases, rounds, seconds, in_turn in (
        (plan.fused_cases, plan.fused_rounds, plan.fused_s, 5),
        (plan.serial_cases, plan.serial_rounds, plan.serial_s, len(ESTIMATORS)),
    ):
        side_by_side_s = len(cases) * rounds * (seconds + plan.serial_warmup_s)
        assert side_by_side_s <= len(cases) * 3 * in_turn * (15.0 + plan.serial_warmup_s), cases
    quick = Plan.make(True)
    assert quick.serial_cases and quick.serial_rounds >= 1 and quick.serial_s <= 1.0  # --quick: briefly


def test_the_fused_variants_of_a_round_run_side_by_side_over_the_same_window(tmp_path, monkeypatch):
    from tiltlink.bench import serial_stream
    from tiltlink.bench.serial_stream import ACCEL_ONLY, FUSED, FusedCase, measure_fused_stream

    reads: list[int] = []  # the pids whose CPU clock is read, in order (the real clock, read through)
    real = serial_stream.process_cpu_s
    monkeypatch.setattr(serial_stream, "process_cpu_s", lambda pid: reads.append(pid) or real(pid))
    case = FusedCase("ascii", 1000.0)
    cost = measure_fused_stream(case, tmp_path, seconds=0.5, warmup_s=0.2, rounds=1, variants=(ACCEL_ONLY, FUSED))
    assert len(set(reads)) == 2 and reads[:2] == reads[2:]  # both window starts, then both ends: one window
    assert all(len(v) == 1 and v[0] > 0 for v in cost.cpu_pct_rounds.values()), cost
    assert all(n > 0 for n in cost.attitude_bytes.values()), cost


def test_the_fused_ratio_is_the_median_of_the_rounds_paired_ratios_not_the_ratio_of_medians():
    from tiltlink.bench.serial_stream import ACCEL_ONLY, FUSED, FusedCase, FusedCost

    # the machine's load drifts between rounds: each round's pair sees the same load
    rounds = {ACCEL_ONLY: [4.0, 8.0, 6.0], FUSED: [4.4, 8.8, 9.0]}
    cost = FusedCost(FusedCase("ascii", 1000.0), rounds, dict.fromkeys(rounds, 1))
    assert cost.ratio_rounds() == pytest.approx([1.1, 1.1, 1.5])
    assert cost.ratio() == pytest.approx(1.1)  # the ratio of the medians would be 8.8 / 6.0 = 1.47
    assert cost.cpu_pct == {ACCEL_ONLY: 6.0, FUSED: 8.8}


def test_the_serial_processes_of_a_round_run_side_by_side_over_the_same_window(tmp_path, monkeypatch):
    from tiltlink.bench import serial_stream
    from tiltlink.bench.serial_stream import SerialStreamCase, measure_serial_stream

    reads: list[int] = []  # the pids whose CPU clock is read, in order (the real clock, read through)
    real = serial_stream.process_cpu_s
    monkeypatch.setattr(serial_stream, "process_cpu_s", lambda pid: reads.append(pid) or real(pid))
    cost = measure_serial_stream(SerialStreamCase("binary", 1000.0), tmp_path, seconds=0.5, warmup_s=0.2, rounds=1)
    assert len(set(reads)) == 3 and reads[:3] == reads[3:]  # the three window starts, then the three ends
    assert all(len(v) == 1 and v[0] > 0 for v in cost.cpu_pct_rounds.values()), cost
    assert all(n > 0 for n in cost.attitude_bytes.values()), cost


def test_the_serial_ratios_are_the_median_of_the_rounds_paired_ratios_not_the_ratio_of_medians():
    from tiltlink.bench.serial_stream import SCRIPT, TILTLINK, TILTLINK_RERUN, SerialStreamCase, SerialStreamCost

    # the machine's load drifts between rounds: the three of a round see the same load
    rounds = {TILTLINK: [4.0, 8.0, 6.0], TILTLINK_RERUN: [6.0, 12.0, 6.6], SCRIPT: [5.0, 10.0, 4.0]}
    cost = SerialStreamCost(SerialStreamCase("ascii", 1000.0), cpu_pct_rounds=rounds, attitude_bytes={})
    assert cost.ratio_rounds(TILTLINK) == pytest.approx([0.8, 0.8, 1.5])
    assert cost.ratio(TILTLINK) == pytest.approx(0.8)  # the ratio of the medians would be 6.0 / 5.0 = 1.2
    assert cost.ratio(TILTLINK_RERUN) == pytest.approx(1.2)  # 1.2, 1.2, 1.65; of the medians 6.6 / 5.0 = 1.32
    assert cost.cpu_pct == {TILTLINK: 6.0, TILTLINK_RERUN: 6.6, SCRIPT: 5.0}


def test_the_serial_cost_table_shows_both_ratios_with_their_per_round_range():
    from tiltlink.bench.markdown import md_serial
    from tiltlink.bench.plan import Plan
    from tiltlink.bench.serial_stream import SCRIPT, TILTLINK, TILTLINK_RERUN, SerialStreamCase, SerialStreamCost

    rounds = {TILTLINK: [4.0, 8.0, 6.0], TILTLINK_RERUN: [6.0, 12.0, 6.6], SCRIPT: [5.0, 10.0, 4.0]}
    cost = SerialStreamCost(SerialStreamCase("binary", 3200.0), rounds, dict.fromkeys(rounds, 40_000))
    text = md_serial([cost], Plan.make(False))
    assert "side by side" in text and "paired" in text and "in turn" not in text
    lines = [line for line in text.splitlines() if line.startswith("|")]
    header, row = ([c.strip() for c in line.strip("|").split("|")] for line in (lines[0], lines[2]))
    assert header == [
        "format",
        "rate Hz",
        "tiltlink %",
        "tiltlink + Rerun %",
        "paced script %",
        "ratio",
        "per-round min – max",
        "ratio, Rerun on",
        "per-round min – max, Rerun on",
    ]
    assert row == ["binary", "3200", "6.00", "6.60", "5.00", "0.80", "0.80 – 1.50", "1.20", "1.20 – 1.65"]


def test_the_fused_cost_table_shows_each_variant_both_ratios_and_the_spread():
    from tiltlink.bench.markdown import md_fused
    from tiltlink.bench.plan import Plan
    from tiltlink.bench.serial_stream import FUSED_VARIANTS, FusedCase, FusedCost

    first = dict(zip(FUSED_VARIANTS, (8.0, 8.4, 9.0, 10.0, 13.0), strict=True))
    second = dict(zip(FUSED_VARIANTS, (10.0, 10.2, 12.0, 10.0, 12.0), strict=True))
    sent = dict.fromkeys(FUSED_VARIANTS, 67_700)
    cost = FusedCost(FusedCase("sim", 1000.0), {v: [first[v], second[v]] for v in FUSED_VARIANTS}, sent)
    assert cost.ratio() == pytest.approx((9.0 / 8.0 + 12.0 / 10.0) / 2)  # each round over its own accel-only
    assert cost.ratio("fused + Rerun") == pytest.approx((13.0 / 10.0 + 12.0 / 10.0) / 2)  # ... with Rerun on
    lines = [line for line in md_fused([cost], Plan.make(False)).splitlines() if line.startswith("|")]
    header, row = ([c.strip() for c in line.strip("|").split("|")] for line in (lines[0], lines[2]))
    assert header[2:7] == [f"{v} %" for v in FUSED_VARIANTS]
    assert header[7:10] == ["fused / accel-only", "per-round min – max", "fused / accel-only, Rerun on"]
    medians = ["9.00", "9.30", "10.50", "10.00", "12.50"]
    assert row == ["sim", "1000", *medians, "1.16", "1.12 – 1.20", "1.25", "67.7 / 67.7"]


def test_a_childs_cpu_is_read_from_its_cpu_time_clock_finer_than_the_ticks_of_proc_stat():
    from tiltlink.bench.cost import process_cpu_s, process_cpu_ticks_s

    busy = (
        "import sys, time\n"
        "t = time.process_time()\n"
        "while time.process_time() - t < 0.2:\n"
        "    pass\n"
        "print(time.process_time_ns(), flush=True)\n"
        "sys.stdin.read()\n"
    )
    child = subprocess.Popen([sys.executable, "-c", busy], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        own_s = int(child.stdout.readline()) / 1e9  # the child's own clock, then it blocks on stdin
        read_s, ticks_s = process_cpu_s(child.pid), process_cpu_ticks_s(child.pid)
    finally:
        child.stdin.close()
        child.wait()
        child.stdout.close()
    assert own_s <= read_s < own_s + 0.005  # the same clock (the print and the read between: well under 5 ms)
    assert ticks_s == pytest.approx(round(ticks_s * 100) / 100) and abs(ticks_s - read_s) <= 0.03  # 10 ms ticks


def test_the_streaming_children_never_import_a_checkout_in_the_working_folder(tmp_path, monkeypatch):
    """`tiltlink bench` from a repository's root: `python -m` would take ./tiltlink (which has no
    tiltlink.drivers: drivers/ is mapped there only when installed) over the installed package."""
    from tiltlink.bench.serial_stream import SerialStreamCase, measure_serial_stream

    shadow = tmp_path / "checkout"
    (shadow / "tiltlink").mkdir(parents=True)
    (shadow / "tiltlink" / "__init__.py").write_text('raise ImportError("the checkout, not the installed package")\n')
    monkeypatch.chdir(shadow)
    cost = measure_serial_stream(
        SerialStreamCase("ascii", 1000.0), tmp_path / "work", seconds=0.5, warmup_s=0.2, rounds=1
    )
    assert all(len(v) == 1 for v in cost.cpu_pct_rounds.values()), cost
    assert all(n > 0 for n in cost.attitude_bytes.values()), cost
    assert not (shadow / "logs").exists()  # nothing written into the user's folder either
