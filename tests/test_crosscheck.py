"""tiltlink.core.crosscheck: alignment, the difference, the warn / recover state machine (synthetic streams)."""

from __future__ import annotations

import dataclasses
from dataclasses import fields

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tiltlink.config import Config, ConfigError, CrosscheckSettings, config_from_dict
from tiltlink.core.crosscheck import (
    RECOVER_RATIO,
    CrossCheck,
    angle_between_deg,
    concatenate_outputs,
    crosscheck_recorded,
    slerp_directions,
)
from tiltlink.core.pipeline import Pipeline
from tiltlink.core.tilt import gravity_from_roll_pitch
from tiltlink.mavlink.wire import STATUSTEXT_MAX_BYTES, STATUSTEXT_PREFIX
from tiltlink.samples import SampleBlock

TICK_NS = 20_000_000  # tiltlink at 50 Hz
AP_PERIOD_NS = 33_333_333  # the autopilot's ATTITUDE at 30 Hz, not on tiltlink's grid
SETTINGS = CrosscheckSettings(warn_deg=5.0, hold_s=1.0, stale_s=0.5, report_hz=2.0, min_interval_s=3.0)


def _streams(duration_s, roll_deg_of, *, seed=3, noise_deg=0.3, ap_offset_ns=7_000_000, jitter_ns=2_000_000):
    """Ticks (times, m_tilt) and ATTITUDEs (arrival times, roll, pitch) of a vehicle at ``roll_deg_of(t_s)``.

    tiltlink sees the truth; the autopilot ``roll_deg_of(t, autopilot=True)``; both with noise.
    """
    rng = np.random.default_rng(seed)
    tick_t = np.arange(0, round(duration_s * 1e9), TICK_NS, dtype=np.int64)
    roll = np.radians(roll_deg_of(tick_t / 1e9, False) + rng.normal(0, noise_deg, tick_t.size))
    pitch = np.radians(2.0 + rng.normal(0, noise_deg, tick_t.size))
    m = gravity_from_roll_pitch(roll, pitch) * 0.99
    ap_t = np.arange(ap_offset_ns, round(duration_s * 1e9), AP_PERIOD_NS, dtype=np.int64)
    ap_t = ap_t + rng.integers(0, jitter_ns, ap_t.size)
    ap_roll = np.radians(roll_deg_of(ap_t / 1e9, True) + rng.normal(0, noise_deg, ap_t.size))
    ap_pitch = np.radians(2.0 + rng.normal(0, noise_deg, ap_t.size))
    return tick_t, m, (ap_t, ap_roll, ap_pitch)


def _run(tick_t, m, ap, valid=None, settings=SETTINGS):
    valid = np.ones(tick_t.size, bool) if valid is None else valid
    out, check = crosscheck_recorded(settings, *ap, tick_t, m, valid, chunk_ns=100_000_000)
    return out, check


def _departure(t0_s, t1_s, angle_deg=10.0):
    """The autopilot's roll departs by angle_deg over [t0_s, t1_s); tiltlink stays at 10 deg roll."""

    def roll(t, autopilot):
        return 10.0 + (angle_deg * ((t >= t0_s) & (t < t1_s)) if autopilot else 0.0)

    return roll


def test_agreement_within_noise_gives_no_event_and_reports_at_report_hz():
    tick_t, m, ap = _streams(20.0, lambda t, _: 15.0 * np.sin(2 * np.pi * 0.05 * t), noise_deg=0.5)
    out, check = _run(tick_t, m, ap)
    assert out.events == ()
    assert check.counters.compared > 0.95 * tick_t.size
    assert np.nanmax(out.difference_deg) < SETTINGS.warn_deg
    times = np.array([t for t, _ in out.reports])
    assert np.all(np.diff(times) >= 1e9 / SETTINGS.report_hz)
    assert len(times) == pytest.approx(20.0 * SETTINGS.report_hz, abs=2)


def test_a_10_deg_departure_warns_after_hold_s_and_recovers_after_it_returns():
    t_dep, t_ret = 5.0, 12.0
    tick_t, m, ap = _streams(20.0, _departure(t_dep, t_ret))
    out, check = _run(tick_t, m, ap)
    warning, recovery = out.events
    assert warning.severity == "warning" and recovery.severity == "notice"
    hold_ns, dep_ns, ret_ns = round(SETTINGS.hold_s * 1e9), round(t_dep * 1e9), round(t_ret * 1e9)
    # The step is interpolated between the two ATTITUDEs around it: the run above 5 deg starts up to one
    # autopilot period before the step; the warning is due at the first tick hold_s after that.
    assert dep_ns + hold_ns - AP_PERIOD_NS <= warning.t_ns <= dep_ns + hold_ns + TICK_NS
    assert ret_ns + hold_ns - AP_PERIOD_NS <= recovery.t_ns <= ret_ns + hold_ns + TICK_NS
    assert warning.difference_deg == pytest.approx(10.0, abs=2.0)
    assert not check.warning and check.counters.warnings == 1 and check.counters.recoveries == 1
    for event in out.events:
        assert len((STATUSTEXT_PREFIX + event.text).encode()) <= STATUSTEXT_MAX_BYTES
    # The difference the reports carry follows the departure.
    during = [d for t, d in out.reports if dep_ns + 0.2e9 < t < ret_ns]
    assert during and min(during) > 8.0


def test_warning_comes_out_one_autopilot_message_after_its_tick_when_fed_live():
    """Fed as the main loop does (ATTITUDEs then ticks, per 20 ms read): the warning is returned in time."""
    t_dep = 3.0
    tick_t, m, (ap_t, roll, pitch) = _streams(8.0, _departure(t_dep, 100.0))
    check = CrossCheck(SETTINGS)
    returned_at = None
    for read_end in range(TICK_NS, int(tick_t[-1]) + TICK_NS, TICK_NS):
        a = (ap_t >= read_end - TICK_NS) & (ap_t < read_end)
        check.attitude(ap_t[a], roll[a], pitch[a])
        b = (tick_t >= read_end - TICK_NS) & (tick_t < read_end)
        out = check.process(tick_t[b], m[b], np.ones(b.sum(), bool))
        if out.events and returned_at is None:
            returned_at = read_end
    assert returned_at is not None
    assert returned_at <= t_dep * 1e9 + SETTINGS.hold_s * 1e9 + TICK_NS + AP_PERIOD_NS + 2_000_000 + TICK_NS


def test_no_warning_while_ticks_are_invalid_and_the_hold_restarts_after():
    t_dep = 5.0
    tick_t, m, ap = _streams(20.0, _departure(t_dep, 100.0))
    valid = tick_t < 4e9  # invalid from 4 s to 10 s: the departure happens meanwhile
    valid |= tick_t >= 10e9
    valid[(tick_t >= 10e9) & (tick_t % 500_000_000 == 0)] = False  # one invalid tick every 0.5 s: never a hold
    out, check = _run(tick_t, m, ap, valid)
    assert out.events == ()
    assert check.counters.invalid == int((~valid).sum())
    assert np.all(np.isnan(out.difference_deg[~valid[: len(out)]]))
    valid[tick_t >= 10e9] = True  # the same stream with every tick valid from 10 s on: one warning, hold_s later
    out, _ = _run(tick_t, m, ap, valid)
    (warning,) = out.events
    assert 11e9 <= warning.t_ns <= 11e9 + TICK_NS


def test_no_warning_while_the_autopilot_is_stale():
    t_dep = 5.0
    tick_t, m, (ap_t, roll, pitch) = _streams(20.0, _departure(t_dep, 100.0))
    sparse = (ap_t < 4e9) | (ap_t % 600_000_000 < AP_PERIOD_NS)  # from 4 s, one ATTITUDE in 0.6 s: > stale_s apart
    out, check = _run(tick_t, m, (ap_t[sparse], roll[sparse], pitch[sparse]))
    assert out.events == ()
    assert check.counters.stale > 0.7 * tick_t.size
    silent = ap_t < 4e9  # the autopilot stops at 4 s: nothing after it is compared, nothing is warned
    out, check = _run(tick_t, m, (ap_t[silent], roll[silent], pitch[silent]))
    assert out.events == ()
    assert not np.any(out.compared[out.t_ns > 4e9])


def test_flapping_disagreement_is_rate_limited():
    def roll(t, autopilot):  # 10 deg off for 1.5 s, agreeing for 1.5 s, again and again
        return 10.0 * ((t % 3.0) < 1.5) if autopilot else 0.0 * t

    tick_t, m, ap = _streams(30.0, roll)
    fast = CrosscheckSettings(warn_deg=5.0, hold_s=0.5, stale_s=0.5, report_hz=2.0, min_interval_s=0.0)
    unlimited, _ = _run(tick_t, m, ap, settings=fast)
    limited, _ = _run(tick_t, m, ap, settings=CrosscheckSettings(**{**fast.__dict__, "min_interval_s": 4.0}))
    assert len(unlimited.events) >= 18
    times = np.array([e.t_ns for e in limited.events])
    assert 3 <= len(times) < len(unlimited.events) / 2
    assert np.all(np.diff(times) >= 4e9)
    kinds = [e.severity for e in limited.events]
    assert kinds == ["warning", "notice"] * (len(kinds) // 2) + ["warning"] * (len(kinds) % 2)


def test_hysteresis_a_difference_between_recover_and_warn_levels_does_not_recover():
    level = (1 + RECOVER_RATIO) / 2 * SETTINGS.warn_deg  # between 4 and 5 deg

    def roll(t, autopilot):
        return np.where(t < 6.0, 10.0, level) if autopilot else 0.0 * t

    tick_t, m, ap = _streams(15.0, roll, noise_deg=0.05)
    out, check = _run(tick_t, m, ap)
    assert [e.severity for e in out.events] == ["warning"]
    assert check.warning


def test_interpolation_matches_a_known_rotation():
    """The autopilot turns at a constant rate about a fixed axis; scipy's Rotation gives the truth at each tick."""
    rate_deg_s = 30.0
    for axis, tolerance_deg in (([1.0, 0.0, 0.0], 1e-9), ([0.6, 0.3, 0.74], 0.02)):
        axis = np.asarray(axis) / np.linalg.norm(axis)
        start = Rotation.from_euler("x", 20, degrees=True)

        def up(t_s, axis=axis, start=start):  # gravity direction (tilt frame) at t_s
            turned = Rotation.from_rotvec(np.outer(t_s, axis) * np.radians(rate_deg_s)) * start
            return turned.inv().apply([0.0, 0.0, 1.0])

        ap_t = np.arange(0, 2_000_000_000, 40_000_000, dtype=np.int64) + 3_000_000  # 25 Hz, off the tick grid
        g = up(ap_t / 1e9)
        roll, pitch = np.arctan2(g[:, 1], g[:, 2]), np.arctan2(g[:, 0], np.hypot(g[:, 1], g[:, 2]))
        tick_t = np.arange(100_000_000, 1_900_000_000, TICK_NS, dtype=np.int64)
        truth = up(tick_t / 1e9)
        out, _ = crosscheck_recorded(SETTINGS, ap_t, roll, pitch, tick_t, truth, np.ones(tick_t.size, bool))
        assert len(out) == tick_t.size and out.compared.all()
        assert np.max(angle_between_deg(out.autopilot_tilt, truth)) < tolerance_deg
        assert np.max(out.difference_deg) < tolerance_deg
        # The bound the docstring states: ω Δ / 2 (here 30 deg/s x 40 ms / 2 = 0.6 deg) holds by far.
        held = g[np.searchsorted(ap_t, tick_t) - 1]  # the last message, not interpolated
        assert np.max(angle_between_deg(held, truth)) > 0.5


def test_slerp_ends_midpoint_and_opposite_directions():
    g0, g1 = np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(slerp_directions(g0, g1, [0.0]), g0, atol=1e-15)
    np.testing.assert_allclose(slerp_directions(g0, g1, [1.0]), g1, atol=1e-15)
    np.testing.assert_allclose(slerp_directions(g0, g1, [0.5]), [[np.sqrt(0.5), 0.0, np.sqrt(0.5)]], atol=1e-15)
    np.testing.assert_allclose(slerp_directions(g0, g0, [0.3]), g0, atol=1e-15)
    np.testing.assert_allclose(slerp_directions(g0, -g0, [0.2, 0.8]), [[0, 0, 1.0], [0, 0, -1.0]])


def test_any_split_of_the_streams_gives_the_same_results():
    tick_t, m, ap = _streams(10.0, _departure(3.0, 7.0))
    valid = np.ones(tick_t.size, bool)
    valid[100:130] = False
    whole, _ = crosscheck_recorded(SETTINGS, *ap, tick_t, m, valid, chunk_ns=10_000_000_000)
    fine, _ = crosscheck_recorded(SETTINGS, *ap, tick_t, m, valid, chunk_ns=7_000_000)
    np.testing.assert_array_equal(whole.t_ns, fine.t_ns)
    np.testing.assert_array_equal(whole.difference_deg, fine.difference_deg)
    np.testing.assert_array_equal(whole.compared, fine.compared)
    assert whole.events == fine.events and whole.reports == fine.reports
    assert len(concatenate_outputs([])) == 0


def test_bad_attitudes_are_dropped_and_counted():
    check = CrossCheck(SETTINGS)
    check.attitude([0, 20_000_000, 10_000_000, 40_000_000], [0.0, np.nan, 0.1, 0.0], [0.0, 0.0, 0.0, np.inf])
    assert (check.counters.attitudes, check.counters.attitudes_dropped) == (2, 2)  # NaN, out of order, inf
    out = check.process([0, 5_000_000], [[0.0, 0.0, 1.0]] * 2, [True, True])
    assert out.compared.all() and out.difference_deg[0] == pytest.approx(0.0, abs=1e-12)
    assert out.difference_deg[1] == pytest.approx(np.degrees(0.05), rel=1e-3)  # halfway to 0.1 rad of roll
    with pytest.raises(ValueError, match="must be"):
        check.attitude([1, 2], [0.0], [0.0])
    check.reset()
    assert check.counters.attitudes == 0 and not check.warning


def test_ticks_before_any_attitude_are_stale_and_never_wait():
    check = CrossCheck(SETTINGS)
    t = np.arange(3) * TICK_NS
    out = check.process(t, np.tile([0.0, 0.0, 1.0], (3, 1)), np.array([True, False, True]))
    assert len(out) == 3 and not out.compared.any() and (check.counters.stale, check.counters.invalid) == (2, 1)
    assert np.isnan(out.difference_deg).all() and np.isnan(out.autopilot_tilt).all()
    t[0] = -1  # the caller's array, reused: the output is not a view of it
    assert out.t_ns.tolist() == [0, TICK_NS, 2 * TICK_NS]
    assert not check.heard  # what the run's Rerun side asks before making rows of the ticks
    # Then the ATTITUDEs: ticks are compared from the first one on, as though the first ticks had not been
    check.attitude([3 * TICK_NS, 5 * TICK_NS], [0.0, 0.0], [0.0, 0.0])
    assert check.heard
    later = check.process([4 * TICK_NS], [[0.0, 0.0, 1.0]], [True])
    assert later.compared.tolist() == [True] and later.difference_deg.tolist() == [0.0]


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("warn_deg", 0.0, "[crosscheck].warn_deg = 0.0: must be in (0, 90] deg"),
        ("hold_s", -1.0, "[crosscheck].hold_s = -1.0: must be in [0, 600] s"),
        ("stale_s", 0.0, "[crosscheck].stale_s = 0.0: must be in (0, 60] s"),
        ("report_hz", 10.0, "[crosscheck].report_hz = 10.0: must be in [1, 5] Hz"),
        ("min_interval_s", -2.0, "[crosscheck].min_interval_s = -2.0: must be in [0, 3600] s"),
        ("enabled", 1, "[crosscheck].enabled = 1: must be true or false"),
    ],
)
def test_config_errors_name_the_key(key, value, message):
    with pytest.raises(ConfigError) as info:
        config_from_dict({"crosscheck": {key: value}})
    assert str(info.value) == message


def test_a_message_ahead_of_the_ticks_keeps_the_one_before_it_for_the_next_tick():
    """ATTITUDEs at 0 and 30 ms, ticks at 10 and 20 ms fed one call each: both lie between the two messages."""
    check = CrossCheck(SETTINGS)
    check.attitude([0, 30_000_000], [0.0, 0.03], [0.0, 0.0])
    first = check.process([10_000_000], [[0.0, 0.0, 1.0]], [True])
    second = check.process([20_000_000], [[0.0, 0.0, 1.0]], [True])
    assert first.compared.all() and second.compared.all()
    assert second.difference_deg[0] == pytest.approx(np.degrees(0.02), rel=1e-6)


def test_process_ticks_takes_the_pipelines_tick_batch():
    config = config_from_dict(  # the motion gate off: its 1 s window would hold the whole second
        {"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}, "validity": {"motion_gate": False}}
    )
    t = np.arange(400, dtype=np.int64) * 2_500_000  # 1 s at 400 Hz, level
    ticks = (
        Pipeline(config, 400.0).process(SampleBlock(t_mono_ns=t, accel_raw=np.tile([0.0, 0.0, 1.0], (400, 1)))).ticks
    )
    check = CrossCheck(Config().crosscheck)
    check.attitude(np.arange(0, 1_100_000_000, 20_000_000), np.zeros(55), np.zeros(55))
    out = check.process_ticks(ticks)
    np.testing.assert_array_equal(out.t_ns, ticks.t_mono_ns)
    assert out.compared.sum() == ticks.valid.sum() > 40 and np.nanmax(out.difference_deg) < 1e-6


def test_the_replays_cross_check_gives_the_streaming_result_on_every_tick_in_order():
    """tiltlink replay's ReplayCrossCheck (blocks of any size, all ATTITUDEs known): the live result, tick by tick."""
    from tiltlink.app.replay_crosscheck import ReplayCrossCheck
    from tiltlink.core.ticks import empty_ticks

    tick_t, m, (ap_t, ap_roll, ap_pitch) = _streams(8.0, _departure(2.0, 5.0))
    keep = (ap_t < 3_000_000_000) | (ap_t > 4_000_000_000)  # a 1 s gap: stale (stale_s = 0.5 s)
    ap = (ap_t[keep], ap_roll[keep], ap_pitch[keep])
    valid = np.ones(tick_t.size, bool)
    valid[100:130] = False
    live, _ = _run(tick_t, m, ap, valid)
    base = empty_ticks()
    k = tick_t.size
    ticks = dataclasses.replace(
        base,
        **{f.name: np.resize(getattr(base, f.name), (k,) + getattr(base, f.name).shape[1:]) for f in fields(base)},
    )
    ticks = dataclasses.replace(ticks, t_mono_ns=tick_t, m_tilt=m, valid=valid, roll_deg=np.arange(k, dtype=float))
    replay = ReplayCrossCheck(SETTINGS, *ap)
    pairs = []
    for start in range(0, k, 37):  # blocks that end anywhere between two ATTITUDEs
        part = slice(start, start + 37)
        pairs += replay.ticks(
            dataclasses.replace(ticks, **{f.name: getattr(ticks, f.name)[part] for f in fields(ticks)})
        )
    pairs += replay.finish()
    order = np.concatenate([t.roll_deg for t, _ in pairs])
    difference = np.concatenate([d for _, d in pairs])
    assert np.array_equal(order, np.arange(k))  # every tick once, in order
    np.testing.assert_array_equal(difference[: len(live)], live.difference_deg)
    assert np.all(np.isnan(difference[len(live) :]))  # the last ones wait for an ATTITUDE that never comes
    assert np.isnan(difference[100:130]).all() and np.isnan(difference[(tick_t > 3.1e9) & (tick_t < 3.9e9)]).all()
    assert np.nanmax(difference) > 9.0
