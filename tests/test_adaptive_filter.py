"""The tracked filter (issue 8): notches on tracked lines, adaptive cutoff, lag compensation; streaming invariants."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from reference.filters import LowPass, VaryingSos
from reference.notch import TrackedFilter
from scipy import signal
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import Config, ConfigError, FilterSettings, config_from_dict
from tiltlink.core.design import butterworth_sos, group_delay_dc_sos_s, notch_sos
from tiltlink.core.pipeline import Pipeline
from tiltlink.core.tilt import predict_forward

FS = 1000.0
TRACKED = FilterSettings(notch=True, adaptive_cutoff=True, cutoff_ceiling_hz=20.0)


def _sweep_config(**filter_changes: object) -> Config:
    return config_from_dict(
        {
            "sensor": {
                "sim": {
                    "rate_hz": FS,
                    "ext_accel": False,
                    "vibration_sweep_s": 10.0,
                    "profile": "rotate",
                    "rotation_deg_s": [30.0, 30.0],
                }
            },
            "filter": {"notch": True, "adaptive_cutoff": True, **filter_changes},
            # the filters' lag in a steady 30 deg/s turn: the motion gate would reject every tick of it
            "validity": {"motion_gate": False},
        }
    )


def _sim(config: Config) -> SimSensor:
    sim = SimSensor(config.sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    return sim


def _signal(n: int, seed: int = 3) -> np.ndarray:
    """Gravity turning slowly plus two moving lines and noise, (n, 3) in g."""
    t = np.arange(n) / FS
    rng = np.random.default_rng(seed)
    angle = np.radians(30.0) * t
    x = np.column_stack([np.zeros(n), np.sin(angle), np.cos(angle)])
    f1 = 120.0 + 30.0 * np.sin(2 * np.pi * t / 4.0)
    phase = 2 * np.pi * np.cumsum(f1) / FS
    x += 0.6 * np.sin(phase)[:, None] * np.array([0.3, 0.2, 1.0])
    x += 0.3 * np.sin(2 * phase)[:, None] * np.array([0.1, 0.5, 0.8])
    return x + rng.normal(0.0, 0.002, x.shape)


# ----------------------------------------------------------------------------- notch design


def test_notch_response_depth_width_and_unit_dc_gain() -> None:
    sos = notch_sos([100.0, np.nan], bandwidth_ratio=0.25, attenuation_db=40.0, sample_rate_hz=FS)
    np.testing.assert_array_equal(sos[1], [1, 0, 0, 1, 0, 0])  # off: the identity
    f = np.array([0.0, 100.0, 100.0 * (1 - 0.125), 100.0 * (1 + 0.125), 30.0])
    _, h = signal.sosfreqz(sos[:1], worN=f, fs=FS)
    db = 20 * np.log10(np.abs(h))
    assert db[0] == pytest.approx(0.0, abs=1e-9)
    assert db[1] == pytest.approx(-40.0, abs=0.01)  # ArduPilot's depth at the centre
    assert -4.5 < db[2] < -2.0 and -4.5 < db[3] < -2.0  # about -3 dB at the band edges (width = 0.25 f)
    assert db[4] > -0.2
    # its delay at DC is small: BW / (2 pi f0^2) seconds for a narrow notch
    assert group_delay_dc_sos_s(sos[:1], FS) == pytest.approx(25.0 / (2 * np.pi * 100.0**2), rel=0.1)


# ----------------------------------------------------------------------------- VaryingSos


def test_varying_sos_without_changes_is_sosfilt() -> None:
    x = _signal(3000)
    sos = butterworth_sos(FilterSettings(cutoff_hz=8.0, order=4), FS)
    ref = LowPass(FilterSettings(cutoff_hz=8.0, order=4), FS).process(x)
    v = VaryingSos(sos)
    out = np.vstack([v.process(x[i : i + 77]) for i in range(0, len(x), 77)])
    np.testing.assert_array_equal(out, ref)


def test_coefficient_change_keeps_a_constant_exactly_and_a_ramp_without_a_jump() -> None:
    lp_fast = butterworth_sos(FilterSettings(cutoff_hz=20.0, order=2), FS)
    lp_slow = butterworth_sos(FilterSettings(cutoff_hz=5.0, order=2), FS)
    notch_a = notch_sos([90.0], 0.25, 40.0, FS)
    notch_b = notch_sos([140.0], 0.25, 40.0, FS)
    # a constant through unit-DC-gain sections: exactly the constant after any change
    v = VaryingSos(np.vstack([notch_a, lp_fast]))
    c = np.tile([0.1, -0.4, 0.9], (500, 1))
    v.process(c)
    v.set_sos(np.vstack([notch_b, lp_slow]))
    np.testing.assert_allclose(v.process(c), c, rtol=0, atol=1e-13)

    # a turning vector: the step across the change is like the steps around it (no jump)
    n = 4000
    t = np.arange(n) / FS
    ramp = np.column_stack([np.sin(2.0 * t), np.cos(2.0 * t), 0.3 * t])
    carried = VaryingSos(lp_fast)
    y1 = carried.process(ramp[:2000])
    carried.set_sos(lp_slow)
    y2 = carried.process(ramp[2000:])
    steps = np.linalg.norm(np.diff(np.vstack([y1[-50:], y2[:50]]), axis=0), axis=1)
    assert steps[49] < 1.5 * np.median(steps)
    # keeping the DF2T state as it is instead (a bare coefficient swap) leaves even a constant
    zi = signal.sosfilt_zi(lp_fast)[:, :, None] * c[0][None, None, :]
    swapped, _ = signal.sosfilt(lp_slow, c[:1], axis=0, zi=zi)
    assert np.abs(swapped[0] - c[0]).max() > 1e-3


def test_varying_sos_rejects_a_different_section_count() -> None:
    v = VaryingSos(notch_sos([100.0, 200.0], 0.25, 40.0, FS))
    with pytest.raises(ValueError, match="1 sections given for 2"):
        v.set_sos(notch_sos([100.0], 0.25, 40.0, FS))


# ----------------------------------------------------------------------------- TrackedFilter


def test_tracked_filter_block_equals_sample_by_sample() -> None:
    x = _signal(2500)
    whole = TrackedFilter(TRACKED, FS)
    ref = whole.process(x)
    ref_delay = whole.delay_s_rows().copy()
    one = TrackedFilter(TRACKED, FS)
    rows, delays = [], []
    for i in range(len(x)):
        rows.append(one.process(x[i : i + 1]))
        delays.append(one.delay_s_rows()[0])
    np.testing.assert_array_equal(np.vstack(rows), ref)
    np.testing.assert_array_equal(np.array(delays), ref_delay)
    assert np.isfinite(whole.lines_hz).any()  # it did track and change coefficients on the way
    assert len(np.unique(ref_delay)) > 3


def test_tracked_filter_random_splits_are_identical() -> None:
    x = _signal(8000, seed=5)
    ref = TrackedFilter(TRACKED, FS).process(x)
    f = TrackedFilter(TRACKED, FS)
    rng = np.random.default_rng(2)
    out, i = [], 0
    while i < len(x):
        n = int(rng.integers(1, 300))
        out.append(f.process(x[i : i + n]))
        i += n
    np.testing.assert_array_equal(np.vstack(out), ref)


def test_notches_follow_a_moving_line_and_remove_it() -> None:
    n = 8000
    x = _signal(n)
    f = TrackedFilter(dataclasses.replace(TRACKED, adaptive_cutoff=False, cutoff_hz=20.0), FS)
    seen = []
    for i in range(0, n, 64):
        f.process(x[i : i + 64])
        seen.append((i + 64, f.lines_hz))
    t_end = np.array([s[0] for s in seen]) / FS
    true_f = 120.0 + 30.0 * np.sin(2 * np.pi * (t_end - 0.064) / 4.0)  # the line's frequency mid-window
    tracked = np.array([s[1] for s in seen])
    late = t_end > 0.5
    err = np.nanmin(np.abs(tracked[late] - true_f[late, None]), axis=1)
    assert np.median(err) < 2.0  # Hz, with 7.8 Hz bins on a line moving up to 47 Hz/s
    # the line and its harmonic are gone from the output: a notched 20 Hz low-pass beats the plain one
    plain = LowPass(FilterSettings(cutoff_hz=20.0, order=2), FS).process(x)
    notched = TrackedFilter(dataclasses.replace(TRACKED, adaptive_cutoff=False, cutoff_hz=20.0), FS).process(x)
    sos = signal.butter(4, 60.0, btype="high", output="sos", fs=FS)
    vib_plain = np.sqrt(np.mean(signal.sosfiltfilt(sos, plain[2000:], axis=0) ** 2))
    vib_notched = np.sqrt(np.mean(signal.sosfiltfilt(sos, notched[2000:], axis=0) ** 2))
    assert vib_notched < vib_plain / 3


def test_adaptive_cutoff_is_the_ceiling_when_calm_and_lower_when_shaking() -> None:
    rng = np.random.default_rng(4)
    calm = np.tile([0.0, 0.0, 1.0], (4000, 1)) + rng.normal(0, 0.002, (4000, 3))
    f = TrackedFilter(FilterSettings(adaptive_cutoff=True, cutoff_ceiling_hz=20.0), FS)
    f.process(calm)
    assert f.cutoff_hz == pytest.approx(20.0)
    t = np.arange(4000) / FS
    shaking = calm + 2.0 * np.sin(2 * np.pi * 60.0 * t)[:, None] * np.array([0.0, 0.3, 1.0])
    f.process(shaking)
    assert 5.0 <= f.cutoff_hz < 8.0  # ~2 g at 60 Hz, nothing notched: close to the floor
    assert f.delay_s > 2 * group_delay_dc_sos_s(butterworth_sos(FilterSettings(cutoff_hz=20.0), FS), FS)


def test_start_settled_continues_from_a_value() -> None:
    f = TrackedFilter(TRACKED, FS)
    f.start_settled([0.1, 0.2, 0.97])
    np.testing.assert_allclose(f.process(np.tile([0.1, 0.2, 0.97], (300, 1))), [[0.1, 0.2, 0.97]] * 300, atol=1e-12)


# ----------------------------------------------------------------------------- lag compensation


def test_predict_forward_turns_by_rate_times_delay_with_a_limit() -> None:
    m = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    rate_frd = np.array([[np.radians(30.0), 0.0, 0.0], [np.radians(300.0), 0.0, 0.0]])  # roll rate
    out = predict_forward(m, rate_frd, np.array([0.045, 0.045]), limit_deg=5.0)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)
    # rolling right (positive FRD x rate) moves gravity towards +y in the tilt frame (FLU): y = sin(roll)
    angles = np.degrees(np.arctan2(out[:, 1], out[:, 2]))
    np.testing.assert_allclose(angles, [30.0 * 0.045, 5.0], atol=1e-9)
    np.testing.assert_array_equal(predict_forward(m, np.zeros((2, 3)), np.array([0.1, 0.1]), 5.0), m)


def test_lag_compensation_removes_the_lag_of_a_steady_turn() -> None:
    def lag_deg(config: Config) -> float:
        sim = _sim(config)
        pipeline = Pipeline(config, FS)
        ticks = [pipeline.process(sim.read(1.0)).ticks for _ in range(8)]
        t = np.concatenate([k.t_mono_ns for k in ticks]) / 1e9
        m = np.concatenate([k.m_tilt for k in ticks])
        late = t > 3.0
        truth = sim.truth_gravity_tilt(t[late])
        # signed roll error (the turn is about x): estimate minus truth
        est = np.degrees(np.arctan2(m[late, 1], m[late, 2]))
        true = np.degrees(np.arctan2(truth[:, 1], truth[:, 2]))
        return float(np.median(np.abs((est - true + 180) % 360 - 180)))

    plain = lag_deg(_sweep_config(adaptive_cutoff=False, notch=False, lag_compensation=False))
    assert plain == pytest.approx(1.35, abs=0.08)  # the fixed 5 Hz: 45 ms x 30 deg/s
    assert lag_deg(_sweep_config(adaptive_cutoff=False, notch=False, lag_compensation=True)) < 0.2
    assert lag_deg(_sweep_config(lag_compensation=True)) < 0.2


# ----------------------------------------------------------------------------- in the pipeline


def test_pipeline_with_the_tracked_filter_any_split_gives_the_same_ticks() -> None:
    config = _sweep_config(lag_compensation=True)
    whole = Pipeline(config, FS).process(_sim(config).read(6.0)).ticks
    sim = _sim(config)
    pipeline = Pipeline(config, FS)
    rng = np.random.default_rng(7)
    parts, taken = [], 0
    while taken < 6000:
        n = min(int(rng.integers(1, 120)), 6000 - taken)
        parts.append(pipeline.process(sim.read(n / FS)).ticks)
        taken += n
    for name in ("t_mono_ns", "m_tilt", "pitch_deg", "roll_deg", "quaternion", "rate_frd_rad_s", "valid", "reason"):
        np.testing.assert_array_equal(np.concatenate([getattr(p, name) for p in parts]), getattr(whole, name), name)


@pytest.mark.parametrize(
    ("start", "end"),
    [
        ({}, {"notch": True, "adaptive_cutoff": True}),
        ({"notch": True, "adaptive_cutoff": True}, {}),
        ({"notch": True}, {"notch": True, "cutoff_hz": 8.0}),
    ],
    ids=["fixed-to-tracked", "tracked-to-fixed", "tracked-retune"],
)
def test_reconfigure_between_filters_without_a_jump(start: dict, end: dict) -> None:
    base = _sweep_config()
    off = {"notch": False, "adaptive_cutoff": False}
    a = dataclasses.replace(base, filter=dataclasses.replace(base.filter, **{**off, **start}))
    b = dataclasses.replace(base, filter=dataclasses.replace(base.filter, **{**off, **end}))
    sim = _sim(a)
    pipeline = Pipeline(a, FS)
    before = pipeline.process(sim.read(3.0)).filtered_tilt_g
    pipeline.reconfigure(b)
    after = pipeline.process(sim.read(1.0)).filtered_tilt_g
    steps = np.linalg.norm(np.diff(np.vstack([before[-100:], after[:100]]), axis=0), axis=1)
    assert steps[99] < 3 * np.median(steps[:99])  # the step across the change is like the ones before it
    assert (pipeline._tracking is not None) == b.filter.adaptive


def test_filter_settings_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"\[filter\]\.fft_length = 100: must be a power of 2 in 32\.\.1024"):
        config_from_dict({"filter": {"fft_length": 100}})
    with pytest.raises(
        ConfigError, match=r"\[filter\]\.cutoff_floor_hz = 30\.0: must be >= 0\.1 Hz and <= cutoff_ceiling"
    ):
        config_from_dict({"filter": {"cutoff_floor_hz": 30.0}})
    with pytest.raises(ConfigError, match=r"\[filter\]\.notch_bandwidth_ratio = 1\.5"):
        config_from_dict({"filter": {"notch_bandwidth_ratio": 1.5}})
    config = config_from_dict({"filter": {"adaptive_cutoff": True, "cutoff_ceiling_hz": 250.0}})
    with pytest.raises(ConfigError, match=r"\[filter\]\.cutoff_ceiling_hz = 250\.0: must be below the Nyquist"):
        Pipeline(config, 400.0)


def test_no_prediction_until_the_ticks_have_been_valid_for_lag_settle_s() -> None:
    """After rejected ticks the Kalman rate is not a rotation yet: those ticks are the unpredicted ones."""
    config = _sweep_config(notch=False, adaptive_cutoff=False, lag_compensation=True)
    sim = _sim(config)
    blocks = [sim.read(0.5) for _ in range(12)]
    bad = blocks[6]
    u = bad.accel_raw.copy()
    u[100:300] = np.nan  # 0.2 s of non-finite samples at t = 3.1 s: rejected ticks
    blocks[6] = dataclasses.replace(bad, accel_raw=u)

    def ticks(cfg: Config):
        p = Pipeline(cfg, FS)
        out = [p.process(b).ticks for b in blocks]
        return np.concatenate([k.t_mono_ns for k in out]) / 1e9, np.concatenate([k.m_tilt for k in out])

    t, predicted = ticks(config)
    _, plain = ticks(dataclasses.replace(config, filter=dataclasses.replace(config.filter, lag_compensation=False)))
    same = np.all(
        (np.abs(predicted - plain) < 1e-12) | (np.isnan(predicted) & np.isnan(plain)), axis=1
    )  # NaN: start-up
    resumed = t[np.flatnonzero(~same & (t > 3.1))[0]]  # the first predicted tick after the rejects
    assert same[(t > 3.1) & (t < resumed)].all()
    assert 0.5 <= resumed - 3.3 < 0.5 + 0.1  # valid again from ~3.3 s (the filter's hold-off), then 0.5 s
    assert not same[t > 5.0].any() and same[t < 0.5].all()  # predicting in a steady turn, not at the start


def test_tracked_filter_transform_state_equals_filtering_the_rotated_input() -> None:
    """A new mount trim mid-stream: as if the rotated samples had been filtered all along (the tracker's
    summed power and the VIBE total are rotation-invariant, the linear stages rotate their state)."""
    from scipy.spatial.transform import Rotation

    x = _signal(4000, seed=9)
    r = Rotation.from_euler("xy", [4.0, -2.5], degrees=True).as_matrix()
    f = TrackedFilter(TRACKED, FS)
    f.process(x[:2500])
    f.transform_state(r)
    after = f.process(x[2500:] @ r.T)
    reference = TrackedFilter(TRACKED, FS).process(x @ r.T)[2500:]
    np.testing.assert_allclose(after, reference, rtol=0, atol=1e-9)


def test_trim_change_with_lag_compensation_is_exact() -> None:
    """A new mount trim rotates the low-pass, the Kalman filter and the rate smoother: the predicted
    output is the one a pipeline with the new trim from the start gives (a step would be predicted on)."""
    from tiltlink.config import replace
    from tiltlink.core import tilt
    from tiltlink.samples import SampleBlock

    rate = 400.0
    rng = np.random.default_rng(1)
    t_s = np.arange(int(10 * rate)) / rate
    m = tilt.gravity_from_roll_pitch(np.radians(-10 + 3.0 * t_s), np.radians(5 * np.sin(0.4 * t_s)))
    m = m + rng.normal(0, 0.002, m.shape)
    t_ns = 10**12 + np.round(t_s * 1e9).astype(np.int64)
    blocks = [SampleBlock(t_ns[i : i + 37], m[i : i + 37]) for i in range(0, len(t_s), 37)]
    old = replace(Config(), calibration={"offset": (0.0,) * 3, "gain": (1.0,) * 3}, filter={"lag_compensation": True})
    new = replace(old, mount={"trim_roll_deg": 4.0})
    changed = Pipeline(old, rate)
    out = []
    for i, block in enumerate(blocks):
        if i == len(blocks) // 2:
            changed.reconfigure(new)
        out.append(changed.process(block).ticks)
    fresh = Pipeline(new, rate)
    ref = [fresh.process(b).ticks for b in blocks]
    t = np.concatenate([k.t_mono_ns for k in out])
    after = t >= blocks[len(blocks) // 2].t_mono_ns[0]
    for name in ("mav_roll_rad", "rate_frd_rad_s"):
        got = np.concatenate([getattr(k, name) for k in out])[after]
        want = np.concatenate([getattr(k, name) for k in ref])[after]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=name)
