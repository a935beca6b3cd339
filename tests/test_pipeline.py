"""The pipeline against the sim's truth, and its streaming invariants."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import Config, ConfigError, FilterSettings, OutputSettings, replace
from tiltlink.core.pipeline import Pipeline
from tiltlink.samples import SampleBlock


def _sim(config: Config, **changes) -> SimSensor:
    sim = SimSensor(dataclasses.replace(config.sensor.sim, **changes), realtime=False, clock_ns=lambda: 0)
    sim.open()
    return sim


def _run(config: Config, sim: SimSensor, seconds: float, block_s: float = 1.0):
    pipeline = Pipeline(config, sim.sample_rate_hz)
    results = [pipeline.process(sim.read(block_s)) for _ in range(int(round(seconds / block_s)))]
    ticks = [r.ticks for r in results]
    cat = {f.name: np.concatenate([getattr(t, f.name) for t in ticks]) for f in dataclasses.fields(ticks[0])}
    cat["t_s"] = (cat["t_mono_ns"] - pipeline.epoch_ns) / 1e9
    return pipeline, cat


def _tilt_error_deg(m: np.ndarray, truth: np.ndarray) -> np.ndarray:
    cos = np.sum(m * truth, axis=1) / np.linalg.norm(m, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_default_sim_accuracy_on_valid_ticks():
    config = Config()
    sim = _sim(config)
    pipeline, t = _run(config, sim, 240)
    valid = t["valid"]
    err = _tilt_error_deg(t["m_tilt"][valid], sim.truth_gravity_tilt(t["t_s"][valid]))
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms <= 0.5, rms
    assert 0.6 < valid.mean() < 0.99  # the sim's external-acceleration episodes are caught
    assert pipeline.counters.ticks == len(valid) == 240 * 50
    assert pipeline.counters.valid + pipeline.counters.rejected_total == pipeline.counters.ticks


def test_holds_without_vibration_or_external_acceleration_within_0p1_deg():
    config = Config()
    sim = _sim(config, vibration_rms_g=0.0, ext_accel=False)
    _, t = _run(config, sim, 240)
    hold = sim.in_hold(t["t_s"]) & t["valid"]
    err = _tilt_error_deg(t["m_tilt"][hold], sim.truth_gravity_tilt(t["t_s"][hold]))
    # The first tick comes before the start-up median (5 samples), the next 50 before the motion gate's
    # 1 s window is full (sample 403): all "starting"; the sim's slow rotations pass the gate.
    assert set(t["reason"][:51]) == {"starting"} and t["valid"][51:].all()
    assert np.sqrt(np.mean(err**2)) <= 0.1


def test_external_acceleration_episodes_are_rejected():
    config = Config()
    sim = _sim(config, vibration_rms_g=0.0)
    _, t = _run(config, sim, 240)
    ext = np.linalg.norm(sim.external_accel_world(t["t_s"]), axis=1)
    ext_before = np.linalg.norm(sim.external_accel_world(t["t_s"] - 0.1), axis=1)  # the filter lags ~45 ms
    strong = (ext > 0.1) & (ext_before > 0.1)  # the episode's plateau and most of its ramps
    assert strong.sum() > 500
    assert t["valid"][strong].mean() < 0.02
    assert set(t["reason"][strong]) <= {"norm_low", "norm_high"}


def test_any_split_of_the_stream_gives_the_same_ticks():
    config = Config()
    whole_sim = _sim(config)
    whole = Pipeline(config, 400).process(whole_sim.read(20.0)).ticks
    sim = _sim(config)
    pipeline = Pipeline(config, 400)
    rng = np.random.default_rng(1)
    parts, taken = [], 0
    while taken < 8000:
        n = min(int(rng.integers(1, 50)), 8000 - taken)
        parts.append(pipeline.process(sim.read(n / 400)).ticks)
        taken += n
    for name in ("t_mono_ns", "m_tilt", "pitch_deg", "roll_deg", "quaternion", "rate_frd_rad_s", "valid", "reason"):
        np.testing.assert_array_equal(np.concatenate([getattr(p, name) for p in parts]), getattr(whole, name), name)


def test_ticks_at_the_output_rate():
    config = replace(Config(), output={"rate_hz": 20.0})
    sim = _sim(config)
    _, t = _run(config, sim, 10)
    assert len(t["t_s"]) == 200
    np.testing.assert_allclose(np.diff(t["t_s"]), 0.05, atol=1e-6)


def test_rates_follow_the_sims_rotation():
    config = Config()
    sim = _sim(config, vibration_rms_g=0.0, ext_accel=False, noise_density_ug=50.0)
    _, t = _run(config, sim, 120)
    truth = sim.truth_rate_frd(t["t_s"])
    moving = ~sim.in_hold(t["t_s"])
    # Compare away from the starts and stops of rotations (the filter needs ~0.5 s to follow a step).
    steady = moving & (np.convolve(moving, np.ones(51), "same") == 51)
    m = sim.truth_gravity_tilt(t["t_s"])
    # Only the part of the rate perpendicular to gravity is observable.
    m_frd = m * np.array([1, -1, -1])
    perp = truth - np.sum(truth * m_frd, axis=1, keepdims=True) * m_frd
    err = np.degrees(t["rate_frd_rad_s"][steady] - perp[steady])
    assert steady.sum() > 1000
    assert np.sqrt(np.mean(err[:, :2] ** 2)) < 0.5  # deg/s, for rotations of 2-6 deg/s


def test_nonfinite_samples_never_poison_the_filter():
    config = Config()
    sim = _sim(config, vibration_rms_g=0.0, ext_accel=False)
    pipeline = Pipeline(config, 400)
    block = sim.read(2.0)
    u = block.accel_raw.copy()
    u[100] = np.nan
    u[401, 1] = np.inf
    result = pipeline.process(SampleBlock(block.t_mono_ns, u))
    ticks = result.ticks
    assert np.all(np.isfinite(result.filtered_tilt_g[4:]))  # the filter starts at the 5th sample (start-up)
    bad = ticks.reason == "nonfinite"
    # Samples 100 and 401 fall in the windows of ticks 13 (samples 97..104) and 51 (401..408); ticks 0..50
    # are "starting" (before the filter started, then the motion gate's window filling: the held samples
    # keep it filling through sample 100).
    assert np.flatnonzero(bad).tolist() == [13, 51]
    starting = ticks.reason == "starting"
    assert np.flatnonzero(starting).tolist() == [i for i in range(51) if i != 13]
    assert ticks.valid[~bad & ~starting].all()


def test_nonfinite_before_the_first_good_sample():
    config = Config()
    pipeline = Pipeline(config, 400)
    t = np.arange(40, dtype=np.int64) * 2_500_000
    u = np.tile(np.array(config.calibration.offset) + [0, 0, config.calibration.gain[2]], (40, 1))
    u[:10] = np.nan
    ticks = pipeline.process(SampleBlock(t, u)).ticks
    # Ticks at samples 0, 8, 16 (window 9..16 holds the last NaN), 24, 32; then the motion gate's window fills.
    assert ticks.reason.tolist() == ["nonfinite", "nonfinite", "nonfinite", "starting", "starting"]
    ungated = Pipeline(replace(config, validity={"motion_gate": False}), 400)
    assert ungated.process(SampleBlock(t, u)).ticks.reason.tolist() == ["nonfinite", "nonfinite", "nonfinite", "", ""]


def test_clipped_samples_reject_ticks_until_the_filter_settles():
    config = Config()
    sim = _sim(config, vibration_rms_g=0.0, ext_accel=False)
    pipeline = Pipeline(config, 400)
    block = sim.read(2.0)
    u = block.accel_raw.copy()
    u[200, 0] = block.range_high[0]
    ticks = pipeline.process(
        SampleBlock(block.t_mono_ns, u, range_low=block.range_low, range_high=block.range_high)
    ).ticks
    clipped = np.flatnonzero(ticks.reason == "clipped")
    assert clipped[0] == 25  # the tick at sample 200 itself
    # Held for one tick period plus twice the filter's group delay (about 110 ms at 5 Hz).
    assert 4 <= len(clipped) <= 7 and np.all(np.diff(clipped) == 1)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"filter": {"cutoff_hz": 250.0}}, "[filter].cutoff_hz = 250.0: must be below the Nyquist frequency"),
        ({"output": {"rate_hz": 500.0}}, "[output].rate_hz = 500.0: must be <= the sensor rate (400 Hz)"),
    ],
)
def test_rates_checked_against_the_sensor(change, message):
    with pytest.raises(ConfigError) as exc:
        Pipeline(replace(Config(), **change), 400.0)
    assert message in str(exc.value)


def test_float32_blocks_are_accepted():
    config = Config()
    sim = _sim(config)
    block = sim.read(1.0)
    ticks = Pipeline(config, 400).process(SampleBlock(block.t_mono_ns, block.accel_raw.astype(np.float32))).ticks
    assert len(ticks) == 50 and ticks.pitch_deg.dtype == np.float64


def test_settings_types_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        FilterSettings().cutoff_hz = 3.0  # type: ignore[misc]
    assert OutputSettings().rate_hz == 50.0


def test_lag_prediction_is_the_references_predict_forward():
    from reference.pipeline import predict_forward as reference_predict_forward

    from tiltlink.core.tilt import predict_forward

    rng = np.random.default_rng(22)
    m = rng.normal(size=(2000, 3))
    rates = rng.normal(size=(2000, 3)) * rng.choice([0.0, 1e-3, 0.5], size=(2000, 1))
    tau = rng.uniform(0.0, 0.05, size=2000)
    for deadband in (0.0, 0.5):
        expected = reference_predict_forward(m, rates, tau, 3.0, deadband)
        np.testing.assert_allclose(predict_forward(m, rates, tau, 3.0, deadband), expected, rtol=0, atol=1e-15)
        np.testing.assert_allclose(
            predict_forward(m[7], rates[7], tau[7], 3.0, deadband), expected[7], rtol=0, atol=1e-15
        )


@pytest.mark.parametrize(
    "changes",
    [{}, {"lag_compensation": False}, {"lag_deadband_deg_s": 0.0, "lag_rate_smoothing_hz": 0.0}],
    ids=["defaults", "no-lag-compensation", "no-deadband-no-smoothing"],
)
def test_one_tick_blocks_give_the_bits_of_one_block(changes):
    """Streaming reads a block per output tick: the ticks equal one whole block's bit for bit.

    The default sim has pushes (rejected ticks, the rates' reject runs and recovery) and vibration.
    """
    config = replace(Config(), filter=changes)
    sim = _sim(config)
    whole = Pipeline(config, sim.sample_rate_hz).process(sim.read(60.0)).ticks
    sim = _sim(config)
    pipeline = Pipeline(config, sim.sample_rate_hz)
    per_tick = round(sim.sample_rate_hz / config.output.rate_hz)
    parts = [pipeline.process(sim.read(per_tick / sim.sample_rate_hz)).ticks for _ in range(len(whole))]
    assert all(len(p) == 1 for p in parts)
    assert (~whole.valid).sum() > 100  # rejects were exercised
    for f in dataclasses.fields(whole):
        got = np.ascontiguousarray(np.concatenate([getattr(p, f.name) for p in parts]))
        expected = np.ascontiguousarray(getattr(whole, f.name))
        if got.dtype == object:
            assert list(got) == list(expected), f.name
        else:
            got, expected = np.ascontiguousarray(got), np.ascontiguousarray(expected)  # the bits, in any layout
            np.testing.assert_array_equal(got.view(np.uint8), expected.view(np.uint8), f.name)


@pytest.mark.parametrize("vibe", [False, True], ids=["no-vibe", "vibe"])
@pytest.mark.parametrize("order", [2, 4])
@pytest.mark.parametrize("rate_hz", [400.0, 3200.0])
def test_streaming_size_blocks_give_the_bits_of_whole_blocks(rate_hz, order, vibe):
    """Any mix of block sizes gives the samples (accel_tilt_g, filtered_tilt_g) and ticks of whole blocks, bit
    for bit, with a mount and trim, non-finite and clipped samples and run-time changes of cutoff and
    trim between blocks. With the vibration report on (as `tiltlink run` has it while logging to
    Rerun), its VIBE level too, at the change and the end.
    """

    config = replace(Config(), mount={"axes": "RFU", "trim_roll_deg": 2.0}, filter={"order": order})
    sim = _sim(config, rate_hz=rate_hz)
    src = sim.read(16000 / rate_hz)
    u = src.accel_raw.copy()
    u[5000:5003] = np.nan
    u[9000, 1] = src.range_high[1]
    u[12000, 0] = np.inf
    n = len(u)
    change_at = 8000
    later = replace(config, mount={"axes": "RFU", "trim_roll_deg": -1.0}, filter={"order": order, "cutoff_hz": 7.0})

    def block(i: int, j: int) -> SampleBlock:
        return SampleBlock(src.t_mono_ns[i:j], u[i:j], range_low=src.range_low, range_high=src.range_high)

    levels: dict[str, list[np.ndarray]] = {"whole": [], "parts": []}
    every: dict[str, list[np.ndarray]] = {"parts": []}

    def run(bounds: list[int], name: str) -> list:
        pipeline = Pipeline(config, sim.sample_rate_hz)
        if vibe:
            pipeline.enable_vibration_report()
        results = []
        for i, j in zip(bounds[:-1], bounds[1:]):
            if i == change_at:
                levels[name].append(pipeline.vibration_report().level_m_s2)
                pipeline.reconfigure(later)
            results.append(pipeline.process(block(i, j)))
            if name in every:
                every[name].append(pipeline.vibration_report().level_m_s2)
        levels[name].append(pipeline.vibration_report().level_m_s2)
        return results

    whole = run([0, change_at, n], "whole")
    rng = np.random.default_rng(order)
    bounds, i = [0], 0
    while i < n:
        i = min(n, i + int(rng.choice([1, 2, 7, 8, 20, 48, 49, 64, 500])))
        if bounds[-1] < change_at < i:
            bounds.append(change_at)
        bounds.append(i)
    parts = run(bounds, "parts")
    for got, expected in zip(levels["parts"], levels["whole"]):
        np.testing.assert_array_equal(got.view(np.uint64), expected.view(np.uint64), "VIBE")
    assert np.isfinite(np.concatenate(every["parts"])).all() == vibe
    for results in (parts,):
        for name in ("accel_tilt_g", "filtered_tilt_g"):
            got = np.concatenate([getattr(r, name) for r in results])
            expected = np.concatenate([getattr(r, name) for r in whole])
            np.testing.assert_array_equal(got.view(np.uint64), expected.view(np.uint64), name)
        for f in dataclasses.fields(whole[0].ticks):
            got = np.ascontiguousarray(np.concatenate([getattr(r.ticks, f.name) for r in results]))
            expected = np.ascontiguousarray(np.concatenate([getattr(r.ticks, f.name) for r in whole]))
            if got.dtype == object:
                assert list(got) == list(expected), f.name
            else:
                np.testing.assert_array_equal(got.view(np.uint8), expected.view(np.uint8), f.name)
    reasons = set(np.concatenate([r.ticks.reason for r in whole]))
    assert {"nonfinite", "clipped"} <= reasons


def test_one_tick_reads_at_3200_hz_give_the_bits_of_a_whole_block():
    """`tiltlink run` at 3.2 kHz reads a tick's 64 samples at a time.

    Reads of 56-64 samples (one tick or none), across samples exactly at the highest low rail and the
    lowest high rail (clipped: the rails are inclusive) and non-finite ones, give the samples and
    ticks of one whole block bit for bit: the clip holdoff and the non-finite window reach the reads
    after them, and their ticks are rejected as the whole block's are.
    """
    config = Config()
    sim = _sim(config, rate_hz=3200.0)
    src = sim.read(4.0)
    u = src.accel_raw.copy()
    low_axis, high_axis = int(np.argmax(src.range_low)), int(np.argmin(src.range_high))
    u[3000, low_axis] = src.range_low[low_axis]
    u[4500, high_axis] = src.range_high[high_axis]
    u[6000:6002] = np.nan
    u[9000, 0] = np.inf
    n = len(u)

    def block(i: int, j: int) -> SampleBlock:
        return SampleBlock(src.t_mono_ns[i:j], u[i:j], range_low=src.range_low, range_high=src.range_high)

    whole = Pipeline(config, sim.sample_rate_hz).process(block(0, n))
    pipeline = Pipeline(config, sim.sample_rate_hz)
    rng = np.random.default_rng(3)
    bounds = [0]
    while bounds[-1] < n:
        bounds.append(min(n, bounds[-1] + int(rng.integers(56, 65))))
    parts = [pipeline.process(block(i, j)) for i, j in zip(bounds[:-1], bounds[1:])]
    assert max(len(r.ticks.valid) for r in parts) == 1
    for name in ("accel_tilt_g", "filtered_tilt_g"):
        got = np.concatenate([getattr(r, name) for r in parts])
        np.testing.assert_array_equal(got.view(np.uint64), getattr(whole, name).view(np.uint64), name)
    for f in dataclasses.fields(whole.ticks):
        got = np.ascontiguousarray(np.concatenate([getattr(r.ticks, f.name) for r in parts]))
        expected = np.ascontiguousarray(getattr(whole.ticks, f.name))
        if got.dtype == object:
            assert list(got) == list(expected), f.name
        else:
            np.testing.assert_array_equal(got.view(np.uint8), expected.view(np.uint8), f.name)
    reasons = list(whole.ticks.reason)
    assert {"clipped", "nonfinite"} <= set(reasons)
    assert reasons.count("clipped") >= 6  # the holdoff reaches the reads after each clipped one
    assert pipeline.clip_total == 2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ticks_fall_on_the_first_sample_of_each_new_period_whatever_the_timestamps(seed):
    """The tick grid against its definition, sample by sample, on timestamps that jitter, repeat, go back and jump.

    A sample is a tick when its period index (t - epoch) // period is past every earlier sample's; blocks
    in time order take the bisection path, the others (time going back, a gap of many periods) the
    per-sample one. Any split gives the definition's ticks.
    """
    rng = np.random.default_rng(seed)
    n = 6000
    step = rng.normal(2.5e6, 0.3e6, n).clip(0, None).round()
    step[rng.random(n) < 0.02] = 0  # repeated timestamps
    step[rng.random(n) < 0.003] = -rng.uniform(1e6, 80e6)  # time going back up to 80 ms
    step[rng.random(n) < 0.002] = rng.uniform(0.5e9, 3e9)  # gaps of 0.5-3 s (25-150 periods)
    step[:1000] = 2.5e6  # a stretch exactly on the sample grid: every 8th sample starts a period exactly
    t = (1_000_000_000 + np.cumsum(step)).astype(np.int64)
    period = round(1e9 / OutputSettings().rate_hz)
    expected, last = [], -1
    for tj in t.tolist():
        index = (tj - int(t[0])) // period
        if index > last:
            expected.append(tj)
            last = index
    u = np.tile([[0.0, 0.0, 1.0]], (n, 1)) * 0.3 + 1.5
    config = replace(Config(), calibration={"offset": [1.5, 1.5, 1.5], "gain": [0.3, 0.3, 0.3]})
    for sizes in ([n], [1, 2, 7, 20, 48, 64, 500, 3000]):
        pipeline = Pipeline(config, 400.0)
        got, i = [], 0
        while i < n:
            j = min(n, i + int(rng.choice(sizes)))
            got.append(pipeline.process(SampleBlock(t[i:j], u[i:j], range_low=-10.0, range_high=10.0)).ticks.t_mono_ns)
            i = j
        assert np.concatenate(got).tolist() == expected
    assert len(expected) > 300 and np.any(np.diff(t) < 0)


def test_a_fresh_pipeline_is_not_decided_by_its_first_sample():
    """Issue 16: a cut ascii line read at open (``52,0,999`` of ``-52,0,999``) is a plausible sample; the
    filter starts on the median of the first 5, so no tick is off by it, in any split of the stream."""
    config = replace(Config(), calibration={"offset": [0.0, 0.0, 0.0], "gain": [1.0, 1.0, 1.0]})
    rate_hz = 1000.0
    m_true = np.array([-0.052, 0.0, 0.999])
    m_true = m_true / np.linalg.norm(m_true)
    rng = np.random.default_rng(16)
    n = 2000
    u = m_true + rng.normal(0.0, 0.001, (n, 3))
    u[0] = [0.052, 0.0, 0.999]  # the tail of the cut line: pitch the other way, |m| inside eq. 13
    t = np.arange(n, dtype=np.int64) * 1_000_000
    expected_pitch_deg = np.degrees(np.arcsin(m_true[0]))
    for sizes in ([n], [1, 1, 1, 1, 1, n], [3, n], [20] * 100):
        pipeline = Pipeline(config, rate_hz)
        bounds = np.cumsum([0, *sizes])
        ticks = [pipeline.process(SampleBlock(t[i:j], u[i:j])).ticks for i, j in zip(bounds[:-1], bounds[1:]) if i < n]
        valid = np.concatenate([b.valid for b in ticks])
        pitch = np.concatenate([b.pitch_deg for b in ticks])
        assert np.max(np.abs(pitch[valid] - expected_pitch_deg)) < 0.1, sizes  # was 5.96 deg off, 5 ticks > 0.5 deg
        reason = np.concatenate([b.reason for b in ticks])
        # the first tick precedes the filter's start, the next 50 the motion gate's full window (sample 1003)
        assert set(reason[:51]) == {"starting"} and valid[51:].all()
