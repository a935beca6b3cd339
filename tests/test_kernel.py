"""The kernel pipeline against the numpy/filterpy reference: streams, splits, reconfigures, NaN, clipping."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from reference.motion_gate import MotionGate, MotionGateSettings
from reference.pipeline import Pipeline as ReferencePipeline
from scipy.spatial.transform import Rotation
from tiltlink.core._kernel import ffi, lib
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import Config, replace
from tiltlink.core.pipeline import Pipeline
from tiltlink.samples import SampleBlock

_FILTERS = {
    "fixed": {},
    "tracked": {"notch": True, "adaptive_cutoff": True, "fft_length": 64},
    "notch-only": {"notch": True, "fft_length": 64, "notch_harmonics": 2},
    "adaptive-only": {"adaptive_cutoff": True, "fft_length": 32},
}


def _stream(config: Config, seconds: float, rate_hz: float, seed: int) -> SampleBlock:
    """The sim (pushes, vibration) with NaN, inf and clipped samples put in."""
    sim = SimSensor(dataclasses.replace(config.sensor.sim, rate_hz=rate_hz), realtime=False, clock_ns=lambda: 0)
    sim.open()
    src = sim.read(seconds)
    rng = np.random.default_rng(seed)
    u = src.accel_raw.copy()
    n = len(u)
    for at in rng.integers(100, n - 10, size=4):
        u[at : at + rng.integers(1, 4), rng.integers(0, 3)] = rng.choice([np.nan, np.inf])
    for at in rng.integers(100, n - 10, size=3):
        u[at, rng.integers(0, 3)] = src.range_high[0]
    return SampleBlock(src.t_mono_ns, u, range_low=src.range_low, range_high=src.range_high)


def _run(cls, config: Config, stream: SampleBlock, bounds: list[int], changes: dict[int, Config]) -> list:
    pipeline = cls(config, 1e9 / np.median(np.diff(stream.t_mono_ns)))
    pipeline.enable_vibration_report()
    out = []
    for i, j in zip(bounds[:-1], bounds[1:]):
        if i in changes:
            pipeline.reconfigure(changes[i])
        block = SampleBlock(
            stream.t_mono_ns[i:j], stream.accel_raw[i:j], range_low=stream.range_low, range_high=stream.range_high
        )
        out.append(pipeline.process(block))
    return pipeline, out


def _compare(got: list, expected: list) -> None:
    for name in ("accel_tilt_g", "filtered_tilt_g"):
        a = np.concatenate([getattr(r, name) for r in got])
        b = np.concatenate([getattr(r, name) for r in expected])
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), name)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=name)
    for f in dataclasses.fields(got[0].ticks):
        a = np.concatenate([getattr(r.ticks, f.name) for r in got])
        b = np.concatenate([getattr(r.ticks, f.name) for r in expected])
        if a.dtype == object or a.dtype == bool or a.dtype == np.int64:
            assert a.tolist() == b.tolist(), f.name
        elif f.name == "motion_deg":
            # what the window's sum gives, 1 - |mean u|^2 = sin^2(motion): the kernel's running sum and the
            # reference's full sums agree to rounding there; the arcsin(sqrt()) near 0 magnifies it
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b), f.name)
            spread_a, spread_b = np.sin(np.radians(a)) ** 2, np.sin(np.radians(b)) ** 2
            np.testing.assert_allclose(spread_a, spread_b, rtol=0, atol=1e-12, err_msg=f.name)
        else:
            # rates: filterpy's 6 x 6 matrix products round differently from the per-axis 2 x 2 form
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-12 if "deg" not in f.name else 1e-10, err_msg=f.name)


@pytest.mark.parametrize("filter_kind", list(_FILTERS))
@pytest.mark.parametrize("seed", [0, 1])
def test_kernel_equals_the_reference_on_random_splits_and_reconfigures(filter_kind: str, seed: int) -> None:
    config = replace(Config(), mount={"axes": "RFU", "trim_roll_deg": 1.5}, filter=_FILTERS[filter_kind])
    stream = _stream(config, 6.0, 1000.0, seed)
    n = len(stream)
    later = replace(
        config,
        mount={"axes": "RFU", "trim_roll_deg": -2.0, "trim_pitch_deg": 1.0},
        filter={**_FILTERS[filter_kind], "cutoff_hz": 7.0, "lag_rate_smoothing_hz": 2.0},
        calibration={"delta_u": 0.08},
        output={"rate_hz": 40.0},
        validity={"motion_window_s": 0.25, "motion_max_deg": 1.0},  # a shorter window keeps its samples
    )
    kinds = {"fixed": {}, "tracked": _FILTERS["notch-only"]}
    other = replace(
        later, filter=kinds["tracked" if filter_kind == "fixed" else "fixed"], validity={"motion_window_s": 0.6}
    )
    off = replace(other, validity={"motion_gate": False, "motion_window_s": 0.6})
    changes = {2000: later, 4000: other, 5200: off}
    rng = np.random.default_rng(seed)
    bounds = [0]
    while bounds[-1] < n:
        step = int(rng.choice([1, 3, 17, 20, 64, 333, 1000]))
        nxt = min(n, bounds[-1] + step)
        bounds += [c for c in changes if bounds[-1] < c < nxt] + [nxt]
    kernel, got = _run(Pipeline, config, stream, bounds, changes)
    reference, expected = _run(ReferencePipeline, config, stream, [0, *sorted(changes), n], changes)
    _compare(got, expected)
    assert vars(kernel.counters) == vars(reference.counters)
    reasons = set(np.concatenate([r.ticks.reason for r in got]))
    assert {"nonfinite", "clipped", "starting", "moving", ""} <= reasons
    k, r = kernel.vibration_report(), reference.vibration_report()
    for f in dataclasses.fields(k):
        np.testing.assert_allclose(getattr(k, f.name), getattr(r, f.name), rtol=1e-12, atol=1e-12, err_msg=f.name)
    assert kernel.last_valid_tick == pytest.approx(reference.last_valid_tick, abs=1e-10)
    assert kernel.next_tick_ns() == reference.next_tick_ns()


def test_kernel_equals_the_reference_with_the_full_calibration_model() -> None:
    """Misalignment and temperature terms (a block with temp_c) and a split of the stream."""
    config = replace(
        Config(),
        calibration={
            "misalignment": [[1.0, 0.01, -0.02], [0.0, 1.0, 0.015], [0.0, 0.0, 1.0]],
            "offset_temp_coeffs": [[1e-3, 2e-5, 0.0], [-5e-4, 0.0, 1e-7], [2e-4, 1e-5, 0.0]],
            "gain_temp_coeffs": [[1e-4, 0.0, 0.0], [0.0, -2e-6, 0.0], [3e-5, 0.0, 1e-8]],
        },
    )
    stream = _stream(config, 3.0, 400.0, 4)
    temp = 25.0 + 10.0 * np.sin(np.arange(len(stream)) / 300.0)
    stream = dataclasses.replace(stream, temp_c=temp)
    n = len(stream)

    def run(cls, bounds):
        pipeline = cls(config, 400.0)
        return [
            pipeline.process(
                SampleBlock(
                    stream.t_mono_ns[i:j], stream.accel_raw[i:j], temp_c=temp[i:j], range_high=stream.range_high
                )
            )
            for i, j in zip(bounds[:-1], bounds[1:])
        ]

    _compare(run(Pipeline, [0, 5, 250, 251, 700, n]), run(ReferencePipeline, [0, n]))


def test_the_gate_running_sum_agrees_with_full_sums_over_a_long_stream() -> None:
    """filters.c's running sum (recomputed every window) against the reference's sum of each window."""
    rng = np.random.default_rng(18)
    n_samples, window = 100_000, 500
    m = np.array([0.3, -0.2, 0.93]) + np.cumsum(rng.normal(0.0, 0.002, (n_samples, 3)), axis=0) * 0.01
    m += rng.normal(0.0, 0.01, (n_samples, 3))
    m[[5000, 5001, 60_000]] = np.nan
    expected = MotionGate(MotionGateSettings(window_s=window / 1000.0), 1000.0).process(m)
    gate = ffi.new("tl_motion *")
    ring = ffi.new("double[]", 3 * window)
    gate.ring, gate.capacity, gate.settings.window = ring, window, window
    lib.tl_motion_reset(gate)
    rows = np.ascontiguousarray(m)
    got = np.empty(n_samples)
    for j in range(n_samples):
        lib.tl_motion_step(gate, ffi.from_buffer("double[]", rows[j]))
        got[j] = lib.tl_motion_deg(gate)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    spread_got, spread_expected = np.sin(np.radians(got)) ** 2, np.sin(np.radians(expected)) ** 2
    np.testing.assert_allclose(spread_got, spread_expected, rtol=0, atol=1e-12)


def _turning(rate_deg_s: float, norm: float) -> tuple[Config, SampleBlock]:
    """At rest for 2 s, then gravity turning about x at rate_deg_s for 2 s, |m| = norm throughout (500 Hz)."""
    config = replace(Config(), calibration={"offset": [0.0, 0.0, 0.0], "gain": [1.0, 1.0, 1.0]})
    t_s = np.arange(2000) / 500.0
    angle = rate_deg_s * np.clip(t_s - 2.0, 0.0, None)
    m = Rotation.from_euler("x", angle[:, None], degrees=True).apply([0.0, 0.0, norm])
    return config, SampleBlock(np.round(t_s * 1e9).astype(np.int64), m)


def test_a_turn_that_keeps_the_norm_is_moving_and_eq13_keeps_precedence() -> None:
    config, block = _turning(30.0, 1.0)  # 30 deg/s over 1 s: about 8.7 deg RMS about the mean
    ticks = Pipeline(config, 500.0).process(block).ticks
    t_s = (ticks.t_mono_ns - ticks.t_mono_ns[0]) / 1e9
    assert set(ticks.reason[t_s < 1.0]) == {"starting"}
    assert set(ticks.reason[(t_s > 1.05) & (t_s < 2.0)]) == {""}
    turning = t_s > 2.6  # the turn fills most of the window
    assert set(ticks.reason[turning]) == {"moving"}
    np.testing.assert_allclose(ticks.motion_deg[t_s > 3.1], 30.0 / np.sqrt(12), rtol=2e-3)
    ungated = Pipeline(replace(config, validity={"motion_gate": False}), 500.0).process(block).ticks
    assert ungated.valid[t_s > 0.01].all()
    np.testing.assert_array_equal(ungated.motion_deg, ticks.motion_deg)  # the statistic is kept when off
    _, heavy = _turning(30.0, 1.1)
    assert set(Pipeline(config, 500.0).process(heavy).ticks.reason[turning]) == {"norm_high"}


def test_the_gate_settings_apply_at_run_time() -> None:
    config, block = _turning(30.0, 1.0)
    pipeline = Pipeline(config, 500.0)
    first = pipeline.process(SampleBlock(block.t_mono_ns[:1500], block.accel_raw[:1500])).ticks
    assert first.reason[-1] == "moving"
    pipeline.reconfigure(replace(config, validity={"motion_max_deg": 12.0}))
    rest = pipeline.process(SampleBlock(block.t_mono_ns[1500:], block.accel_raw[1500:])).ticks
    assert rest.valid.all()
    assert pipeline.counters.rejected["moving"] == int((first.reason == "moving").sum())


def test_kernel_equals_the_reference_when_the_vehicle_takes_off_and_lands() -> None:
    """set_airborne between blocks: those ticks are all 'airborne'; [validity] airborne = "ignore" turns it off."""
    config = Config()
    stream = _stream(config, 4.0, 400.0, 2)
    n = len(stream)
    ignore = replace(config, validity={"airborne": "ignore"})
    plan = {400: ("airborne", True), 800: ("config", ignore), 1000: ("config", config), 1200: ("airborne", False)}
    bounds = [0, 100, 400, 401, 650, 800, 1000, 1200, 1300, n]

    def run(cls):
        pipeline = cls(config, 400.0)
        out = []
        for i, j in zip(bounds[:-1], bounds[1:]):
            kind, value = plan.get(i, (None, None))
            if kind == "airborne":
                pipeline.set_airborne(value)
            elif kind == "config":
                pipeline.reconfigure(value)
            out.append(
                pipeline.process(
                    SampleBlock(stream.t_mono_ns[i:j], stream.accel_raw[i:j], range_high=stream.range_high)
                )
            )
        return pipeline, out

    kernel, got = run(Pipeline)
    reference, expected = run(ReferencePipeline)
    _compare(got, expected)
    assert vars(kernel.counters) == vars(reference.counters)
    reasons = [set(r.ticks.reason) for r in got]
    assert reasons[2] == reasons[3] == reasons[4] == reasons[6] == {"airborne"}  # 400..800 and 1000..1200
    assert "airborne" not in reasons[0] | reasons[1] | reasons[5] | reasons[7] | reasons[8]
    assert kernel.counters.rejected["airborne"] == sum(len(r.ticks) for r in got[2:5] + got[6:7])


def test_fused_gyro_ticks_are_exempt_from_the_airborne_guard() -> None:
    config = Config()
    settings = dataclasses.replace(config.sensor.sim, rate_hz=200.0, gyro=True, profile="flight")
    sim = SimSensor(settings, realtime=False, clock_ns=lambda: 0)
    sim.open()
    block = sim.read(2.0)
    accel_only = dataclasses.replace(block, gyro_rad_s=None)
    for source, airborne_expected in ((block, False), (accel_only, True)):
        pipeline = Pipeline(config, 200.0)
        pipeline.set_airborne(True)
        reasons = set(pipeline.process(source).ticks.reason)
        assert (reasons - {"starting"} == {"airborne"}) == airborne_expected, reasons  # the first tick: start-up
        assert ("airborne" in reasons) == airborne_expected, reasons


def test_blocks_with_and_without_temperature_and_other_limits_equal_the_reference() -> None:
    """What a block brings besides its samples (temp_c, the clipping limits) is the kernel's for that block only."""
    config = replace(
        Config(),
        calibration={"offset_temp_coeffs": [[1e-3, 2e-5, 0.0], [-5e-4, 0.0, 1e-7], [2e-4, 1e-5, 0.0]]},
    )
    stream = _stream(config, 3.0, 400.0, 5)
    temp = 25.0 + 10.0 * np.sin(np.arange(len(stream)) / 300.0)
    bounds = [0, 40, 41, 300, 305, 600, 700, 1000, len(stream)]
    low = stream.range_low

    def blocks():
        for n, (i, j) in enumerate(zip(bounds[:-1], bounds[1:])):
            high = stream.range_high if n % 3 else np.full(3, 0.999)  # every third block clips at 0.999 g
            with_temp = temp[i:j] if n % 2 else None
            yield SampleBlock(stream.t_mono_ns[i:j], stream.accel_raw[i:j], with_temp, range_low=low, range_high=high)

    def run(cls):
        pipeline = cls(config, 400.0)
        return [pipeline.process(block) for block in blocks()]

    got = run(Pipeline)
    assert any(r.ticks.reason.tolist().count("clipped") for r in got)
    _compare(got, run(ReferencePipeline))


def test_an_accel_only_block_after_a_gyro_block_is_accel_only() -> None:
    config = Config()
    settings = dataclasses.replace(config.sensor.sim, rate_hz=200.0, gyro=True, profile="flight")
    sim = SimSensor(settings, realtime=False, clock_ns=lambda: 0)
    sim.open()
    first, second = sim.read(1.0), sim.read(1.0)
    pipeline = Pipeline(config, 200.0)
    pipeline.set_airborne(True)
    assert "airborne" not in set(pipeline.process(first).ticks.reason)  # fused: exempt
    assert set(pipeline.process(dataclasses.replace(second, gyro_rad_s=None)).ticks.reason) == {"airborne"}
