"""The kernel's gyro fusion (tl_fusion) against tests/reference/gyro_fusion.py, alone and inside the Pipeline.

Random streams (jittered times, rest, motion, saturation, NaN/inf, untrusted and clipped samples,
repeated times) in random block splits; the fused ticks' angles, rates and reasons; accel-only
unchanged without gyro samples or with [gyro] use = "off"; known attitudes (upside-down, ±90°
pitch, full turns); a trim change; the [gyro] settings' errors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from reference import tilt as reference_tilt
from reference.gyro_fusion import GyroFusion as ReferenceFusion
from reference.gyro_fusion import Settings as ReferenceSettings
from scipy.spatial.transform import Rotation

from tiltlink.config import Config, GyroSettings, config_from_dict, mount_matrix, replace
from tiltlink.core import tilt
from tiltlink.core.fusion import GyroFusion
from tiltlink.core.pipeline import Pipeline
from tiltlink.errors import ConfigError
from tiltlink.samples import SampleBlock

RATE_HZ = 200.0
# The reference's reason names; the kernel's non-finite reason is the pipeline's own "nonfinite".
_KERNEL_NAME = {"": "", "non_finite": "nonfinite", "gyro_saturated": "gyro_saturated"}
_KERNEL_NAME |= {"not_converged": "not_converged", "accel_untrusted": "accel_untrusted"}


def _reference_settings(gyro: GyroSettings) -> ReferenceSettings:
    """The reference's Settings equal to a [gyro] table (deg/s there, rad/s here)."""
    values = {f.name: getattr(gyro, f.name) for f in dataclasses.fields(gyro) if f.name not in ("use",)}
    values["rest_gyro_rad_s"] = math.radians(values.pop("rest_gyro_deg_s"))
    values["gyro_range_rad_s"] = math.radians(values.pop("gyro_range_deg_s"))
    return ReferenceSettings(**values)


def _body_stream(seed: int, seconds: float, up0=(0.1, 0.2, 0.97), bias=(0.01, -0.02, 0.005)):
    """A body at rest, turning, at rest again, turning fast: (t_s, accel_g, gyro_rad_s, truth up), body frame."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE_HZ)
    t = np.cumsum(rng.uniform(0.7, 1.3, n)) / RATE_HZ
    phase = t / seconds
    rate = np.zeros((n, 3))
    rate[(phase > 0.15) & (phase < 0.45)] = rng.normal(0.0, 0.6, 3)
    rate[(phase > 0.65) & (phase < 0.8)] = rng.normal(0.0, 2.0, 3)
    up = np.empty((n, 3))
    turn = Rotation.identity()
    u0 = np.asarray(up0, float) / np.linalg.norm(up0)
    for i in range(n):
        if i:
            turn = turn * Rotation.from_rotvec(rate[i] * (t[i] - t[i - 1]))
        up[i] = turn.inv().apply(u0)
    accel = up + rng.normal(0.0, 0.01, (n, 3))
    gyro = rate + np.asarray(bias) + rng.normal(0.0, 0.003, (n, 3))
    return t, accel, gyro, up


def _splits(rng: np.random.Generator, n: int) -> list[int]:
    bounds = [0]
    while bounds[-1] < n:
        bounds.append(min(n, bounds[-1] + int(rng.choice([1, 2, 7, 20, 64, 333, 4096]))))
    return bounds


def _damage(seed: int, t, accel, gyro):
    """NaN and inf samples, a sample at the gyro's full scale, repeated times, untrusted samples."""
    rng = np.random.default_rng(seed + 100)
    n = len(t)
    t, accel, gyro = t.copy(), accel.copy(), gyro.copy()
    for at in rng.integers(10, n - 10, size=4):
        accel[at, rng.integers(0, 3)] = np.nan
    gyro[rng.integers(10, n - 10), 1] = np.inf
    gyro[int(0.5 * n)] = (40.0, 0.0, 0.0)  # beyond 2000 deg/s
    t[int(0.3 * n)] = t[int(0.3 * n) - 1]  # a repeated time
    trusted = rng.random(n) > 0.02
    trusted[int(0.85 * n) : int(0.85 * n) + int(0.2 * RATE_HZ)] = False
    return t, accel, gyro, trusted


@pytest.mark.parametrize(
    "settings",
    [GyroSettings(), GyroSettings(stages=2, settle_s=3.0, gyro_hold_s=0.1, bias_tau_motion_s=0.0, rest_min_s=0.5)],
    ids=["defaults", "short-settle-hold"],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_stage_equals_the_reference_on_random_streams_and_splits(settings: GyroSettings, seed: int) -> None:
    t, accel, gyro, _ = _body_stream(seed, 40.0)
    t, accel, gyro, trusted = _damage(seed, t, accel, gyro)
    reference = ReferenceFusion(_reference_settings(settings))
    expected = reference.process(t, accel, gyro, trusted)
    kernel = GyroFusion(settings)
    bounds = _splits(np.random.default_rng(seed), len(t))
    parts = [kernel.process(t[i:j], accel[i:j], gyro[i:j], trusted[i:j]) for i, j in zip(bounds[:-1], bounds[1:])]
    up, rates, valid, reason = (np.concatenate([p[k] for p in parts]) for k in range(4))
    for got, want in ((up, expected[0]), (rates, expected[1])):
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert valid.tolist() == expected[2].tolist()
    assert reason.tolist() == [_KERNEL_NAME[r] for r in expected[3]]
    assert {"", "nonfinite", "gyro_saturated", "not_converged"} <= set(reason)
    if settings.gyro_hold_s < 1.0:
        assert "accel_untrusted" in set(reason)
    np.testing.assert_allclose(kernel.bias_rad_s, reference.bias_rad_s, rtol=0, atol=1e-12)
    assert kernel.at_rest == reference.at_rest


def _pipeline_stream(seed: int, seconds: float) -> tuple[SampleBlock, np.ndarray]:
    """Samples in g on the chip's axes (mount RFU) with a gyro; some clipped, NaN, at full scale. Truth up (tilt)."""
    t_s, up_body, gyro_body, up = _body_stream(seed, seconds)
    rotation = tilt.mount_rotation(mount_matrix("RFU"), 0.0, 0.0)  # tilt = R chip: chip = R' tilt
    accel_chip, gyro_chip = up_body @ rotation, gyro_body @ rotation
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    rng = np.random.default_rng(seed)
    for at in rng.integers(10, len(t_ns) - 10, size=3):
        accel_chip[at, 0] = 2.0  # at the rail: clipped, not trusted
        accel_chip[at + 3, 2] = np.nan
    gyro_chip[len(t_ns) // 2, 0] = 40.0
    block = SampleBlock(t_ns, accel_chip, range_low=np.full(3, -2.0), range_high=np.full(3, 2.0), gyro_rad_s=gyro_chip)
    return block, up


def _cut(block: SampleBlock, i: int, j: int) -> SampleBlock:
    gyro = None if block.gyro_rad_s is None else block.gyro_rad_s[i:j]
    return dataclasses.replace(block, t_mono_ns=block.t_mono_ns[i:j], accel_raw=block.accel_raw[i:j], gyro_rad_s=gyro)


def _run(config: Config, block: SampleBlock, bounds: list[int]) -> tuple[Pipeline, list]:
    pipeline = Pipeline(config, RATE_HZ)
    return pipeline, [pipeline.process(_cut(block, i, j)) for i, j in zip(bounds[:-1], bounds[1:])]


def _ticks(results: list) -> dict[str, np.ndarray]:
    fields = dataclasses.fields(results[0].ticks)
    return {f.name: np.concatenate([getattr(r.ticks, f.name) for r in results]) for f in fields}


_G_CONFIG = {"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}, "mount": {"axes": "RFU", "trim_roll_deg": 1.5}}


@pytest.mark.parametrize("seed", [0, 1])
def test_pipeline_fused_ticks_equal_the_reference(seed: int) -> None:
    """Each fused tick is the reference's estimate at that sample: up, eq. 9-12 and §5 of it, the FRD gyro rate."""
    config = config_from_dict(_G_CONFIG)
    block, _ = _pipeline_stream(seed, 30.0)
    _, results = _run(config, block, _splits(np.random.default_rng(seed), len(block)))
    m_tilt = np.concatenate([r.accel_tilt_g for r in results])
    r = tilt.mount_rotation(mount_matrix("RFU"), 1.5, 0.0)
    w = block.gyro_rad_s
    gyro_tilt = np.column_stack([w[:, 0] * r[i, 0] + w[:, 1] * r[i, 1] + w[:, 2] * r[i, 2] for i in range(3)])
    t_s = (block.t_mono_ns - block.t_mono_ns[0]) / 1e9
    up, rates, valid, reason = ReferenceFusion().process(t_s, m_tilt, gyro_tilt, ~block.clipped())
    ticks = _ticks(results)
    at = np.searchsorted(block.t_mono_ns, ticks["t_mono_ns"])
    np.testing.assert_allclose(ticks["m_tilt"], up[at], rtol=0, atol=1e-12)
    pitch, roll, mav_roll, mav_pitch, quaternion = reference_tilt.tick_angles(np.ascontiguousarray(up[at].T))
    for name, want in (("pitch_deg", pitch), ("roll_deg", roll), ("mav_roll_rad", mav_roll)):
        np.testing.assert_allclose(ticks[name], want, rtol=0, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(ticks["mav_pitch_rad"], mav_pitch, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ticks["quaternion"], quaternion, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ticks["rate_frd_rad_s"], rates[at] * [1.0, -1.0, -1.0], rtol=0, atol=1e-12)
    assert ticks["valid"].tolist() == valid[at].tolist()
    assert ticks["reason"].tolist() == [_KERNEL_NAME[x] for x in reason[at]]
    assert {"", "not_converged", "gyro_saturated"} <= set(ticks["reason"])
    # norm stays |m| of the accelerometer's filtered specific force
    filtered = np.concatenate([r.filtered_tilt_g for r in results])
    np.testing.assert_allclose(ticks["norm"], np.linalg.norm(filtered[at], axis=1), rtol=1e-14)


def test_without_gyro_samples_or_with_use_off_the_ticks_are_accel_only_bit_for_bit() -> None:
    block, _ = _pipeline_stream(3, 20.0)
    bounds = _splits(np.random.default_rng(3), len(block))
    accel_only = dataclasses.replace(block, gyro_rad_s=None)
    _, plain = _run(config_from_dict(_G_CONFIG), accel_only, bounds)
    _, off = _run(config_from_dict({**_G_CONFIG, "gyro": {"use": "off"}}), block, bounds)
    _, fused = _run(config_from_dict(_G_CONFIG), block, bounds)
    a, b, c = _ticks(plain), _ticks(off), _ticks(fused)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert not np.array_equal(a["m_tilt"], c["m_tilt"])
    assert set(a["reason"]) <= {"", "nonfinite", "clipped", "norm_low", "norm_high", "starting", "moving"}
    for x, y in zip(plain, fused):  # the per-sample outputs do not depend on the gyro
        np.testing.assert_array_equal(x.filtered_tilt_g, y.filtered_tilt_g)


def _turn(up0, omega, seconds: float, rest_s: float = 3.0) -> tuple[SampleBlock, np.ndarray]:
    """A chip (mount FLU, driver unit g) at rest, then turning at a constant body rate; truth up per sample."""
    rng = np.random.default_rng(5)
    n = int((rest_s + seconds) * RATE_HZ)
    t = np.arange(n) / RATE_HZ
    moving_s = np.clip(t - rest_s, 0.0, None)
    up = Rotation.from_rotvec(-np.outer(moving_s, omega)).apply(np.asarray(up0, float))
    rate = np.where((t >= rest_s)[:, None], np.asarray(omega, float), 0.0)
    gyro = rate + (0.01, -0.02, 0.005) + rng.normal(0.0, 0.002, (n, 3))
    accel = up + rng.normal(0.0, 0.002, (n, 3))
    return SampleBlock(np.round(t * 1e9).astype(np.int64), accel, gyro_rad_s=gyro), up


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@pytest.mark.parametrize(
    ("up_true", "pitch_deg", "roll_deg", "mav_roll_deg", "mav_pitch_deg"),
    [
        ((0.0, 0.0, -1.0), 180.0, 180.0, 180.0, 0.0),
        ((1.0, 0.0, 0.0), 90.0, None, None, 90.0),
        ((-1.0, 0.0, 0.0), -90.0, None, None, -90.0),
    ],
    ids=["upside-down", "pitch+90", "pitch-90"],
)
def test_known_attitudes_with_a_gyro(up_true, pitch_deg, roll_deg, mav_roll_deg, mav_pitch_deg) -> None:
    """At rest upside-down and at ±90° pitch (where roll is undefined): the paper's and §5's angles."""
    config = config_from_dict({"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}})
    block, _ = _turn(up_true, (0.0, 0.0, 0.0), 5.0)
    ticks = Pipeline(config, RATE_HZ).process(block).ticks
    assert ticks.valid[ticks.t_mono_ns >= 1.6e9].all()  # converged at rest after rest_min_s
    late = ticks.t_mono_ns >= 6e9  # the gyro's bias (1.4 deg/s) integrated until then, taken out at tau_rest_s
    assert ticks.valid[late].all() and not ticks.valid[0] and ticks.reason[0] == "not_converged"
    assert np.all(_angle_deg(ticks.m_tilt[late], np.array([up_true])) < 0.3)
    np.testing.assert_allclose(np.degrees(ticks.mav_pitch_rad[late]), mav_pitch_deg, atol=0.3)
    wrapped = (ticks.pitch_deg[late] - pitch_deg + 180.0) % 360.0 - 180.0
    assert np.all(np.abs(wrapped) < 0.3)
    if roll_deg is not None:
        assert np.all(np.abs((ticks.roll_deg[late] - roll_deg + 180.0) % 360.0 - 180.0) < 0.3)
        assert np.all(np.abs((np.degrees(ticks.mav_roll_rad[late]) - mav_roll_deg + 180.0) % 360.0 - 180.0) < 0.3)
    assert np.all(np.abs(ticks.rate_frd_rad_s[late]) < 0.01)  # the bias learnt at rest


@pytest.mark.parametrize("axis", [(0.0, 1.0, 0.0), (1.0, 0.0, 0.0)], ids=["pitch-turn", "roll-turn"])
def test_full_turns_through_90_and_upside_down_with_a_gyro(axis) -> None:
    """Two full turns at 1 rad/s (accelerometer corrections all the way): valid, within 1°, no singularity."""
    omega = np.asarray(axis)
    block, up = _turn((0.0, 0.0, 1.0), omega, seconds=4 * math.pi)
    config = config_from_dict({"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}})
    ticks = Pipeline(config, RATE_HZ).process(block).ticks
    at = np.searchsorted(block.t_mono_ns, ticks.t_mono_ns)
    moving = ticks.t_mono_ns >= 3e9
    assert ticks.valid[moving].all()
    assert np.max(_angle_deg(ticks.m_tilt[moving], up[at][moving])) < 1.0
    assert np.min(up[at][moving][:, 2]) < -0.99 and np.max(np.abs(up[at][moving][:, 0 if axis[1] else 1])) > 0.99
    # ATTITUDE's rates: the bias-corrected gyro in FRD
    np.testing.assert_allclose(ticks.rate_frd_rad_s[moving][-1], omega * [1.0, -1.0, -1.0], atol=0.01)
    # the angles are eq. 9-12 and §5 of the fused gravity direction
    pitch, roll, *_ = reference_tilt.tick_angles(np.ascontiguousarray(ticks.m_tilt.T))
    np.testing.assert_allclose(ticks.pitch_deg, pitch, atol=1e-9)
    np.testing.assert_allclose(ticks.roll_deg, roll, atol=1e-9)


def test_a_trim_change_rotates_the_fused_state() -> None:
    """A new trim moves the fused output at once by exactly the trim change (the state follows the samples)."""
    base = {"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}}
    config = config_from_dict(base)
    block, _ = _turn((0.2, 0.1, 0.97), (0.0, 0.0, 0.0), 3.0)
    n, half = len(block), len(block) // 2
    pipeline = Pipeline(config, RATE_HZ)
    before = pipeline.process(_cut(block, 0, half)).ticks
    pipeline.reconfigure(replace(config, mount={"trim_roll_deg": 5.0}))
    after = pipeline.process(_cut(block, half, n)).ticks
    change = tilt.mount_rotation(mount_matrix("FLU"), 5.0, 0.0)
    moved = _angle_deg(after.m_tilt[:1], (change @ before.m_tilt[-1])[None, :])
    assert moved[0] < 0.01
    fresh = Pipeline(replace(config, mount={"trim_roll_deg": 5.0}), RATE_HZ).process(block).ticks
    np.testing.assert_allclose(after.m_tilt[-1], fresh.m_tilt[-1], atol=2e-4)
    assert after.valid.all()


def test_initial_bias_is_on_the_chip_axes() -> None:
    """[gyro] initial_bias_rad_s (what `calibrate gyro` measures) is mounted with the gyro: the rate reads 0."""
    bias_chip = (0.05, -0.03, 0.02)
    config = config_from_dict(
        {
            "calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3},
            "mount": {"axes": "RFU"},
            "gyro": {"initial_bias_rad_s": list(bias_chip), "rest_min_s": 100.0},  # no bias learnt at rest
        }
    )
    n = 400
    block = SampleBlock(
        np.arange(n) * 5_000_000, np.tile([0.0, 0.0, 1.0], (n, 1)), gyro_rad_s=np.tile(bias_chip, (n, 1))
    )
    ticks = Pipeline(config, RATE_HZ).process(block).ticks
    np.testing.assert_allclose(ticks.rate_frd_rad_s, 0.0, atol=1e-15)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"use": "on"}, "[gyro].use = 'on': must be one of auto, off"),
        ({"stages": 0}, "[gyro].stages = 0: must be in 1..8"),
        ({"stages": 9}, "[gyro].stages = 9: must be in 1..8"),
        ({"tau_s": 0}, "[gyro].tau_s = 0.0: must be in [0.01, 1000] s"),
        ({"gyro_hold_s": -1}, "[gyro].gyro_hold_s = -1.0: must be in [0.01, 3600] s"),
        ({"gyro_range_deg_s": 0}, "[gyro].gyro_range_deg_s = 0.0: must be in [1, 10000] deg/s"),
        ({"rest_accel_g": 0}, "[gyro].rest_accel_g = 0.0: must be in [0.001, 1] g"),
        ({"bias_tau_motion_s": -1}, "[gyro].bias_tau_motion_s = -1.0: must be 0 (off) or in [0.1, 100000] s"),
        ({"bias_motion_max_rate_rad_s": -0.5}, "[gyro].bias_motion_max_rate_rad_s = -0.5: must be in [0, 100] rad/s"),
        ({"initial_bias_rad_s": [0.0, 0.0]}, "[gyro].initial_bias_rad_s = [0.0, 0.0]: must be a list of 3 numbers"),
        (
            {"initial_bias_rad_s": [0.0, 40.0, 0.0]},
            "[gyro].initial_bias_rad_s = [0.0, 40.0, 0.0]: must be below the gyro's full scale",
        ),
        ({"tau": 4.0}, "unknown key '[gyro].tau'; did you mean 'tau_s'?"),
    ],
)
def test_gyro_settings_errors_name_the_key(table: dict, message: str) -> None:
    with pytest.raises(ConfigError) as caught:
        config_from_dict({"gyro": table})
    assert str(caught.value).startswith(message)


def test_gyro_defaults_are_the_references_tuned_values() -> None:
    assert _reference_settings(GyroSettings()) == ReferenceSettings()
    assert Config().gyro.use == "auto"


def test_reconfigure_gyro_use_and_settings() -> None:
    """[gyro] use switched at run time: off gives the accel-only ticks, auto again starts the fusion afresh."""
    base = config_from_dict({"calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3}})
    off = replace(base, gyro={"use": "off"})
    block, _ = _turn((0.2, 0.1, 0.97), (0.0, 0.0, 0.0), 5.0)
    third = len(block) // 3
    pipeline = Pipeline(base, RATE_HZ)
    first = pipeline.process(_cut(block, 0, third)).ticks
    assert first.valid[-1]
    pipeline.reconfigure(off)
    second = pipeline.process(_cut(block, third, 2 * third)).ticks
    accel_only = Pipeline(base, RATE_HZ)
    accel_only.process(dataclasses.replace(_cut(block, 0, third), gyro_rad_s=None))
    expected = accel_only.process(dataclasses.replace(_cut(block, third, 2 * third), gyro_rad_s=None)).ticks
    np.testing.assert_array_equal(second.m_tilt, expected.m_tilt)
    pipeline.reconfigure(replace(off, gyro={"use": "auto", "tau_rest_s": 0.5}))
    third_ticks = pipeline.process(_cut(block, 2 * third, len(block))).ticks
    assert third_ticks.reason[0] == "not_converged" and third_ticks.valid[-1]


def test_sim_flight_fused_tilt_stays_within_a_degree_while_accel_only_is_airborne() -> None:
    """A multirotor (1 g rms motor vibration, the sim's MPU-6050-like gyro with its bias, walk and
    scale error) on the ground for 3 s, then flying: its accelerometer reads the thrust, so in the
    air the fused estimate holds the tilt on the gyro (bias learnt at rest despite the vibration)."""
    from tiltlink.drivers.sim import SimSensor

    config = Config()
    settings = dataclasses.replace(config.sensor.sim, rate_hz=200.0, gyro=True, profile="flight", hold_s=(3.0, 3.0))
    sim = SimSensor(settings, realtime=False, clock_ns=lambda: 0)
    sim.open()
    ground = sim.read(3.0)
    air = sim.read(15.0)
    fused, accel_only = Pipeline(config, 200.0), Pipeline(config, 200.0)
    fused.process(ground)
    accel_only.process(dataclasses.replace(ground, gyro_rad_s=None))
    fused.set_airborne(True)
    accel_only.set_airborne(True)
    ticks = fused.process(air).ticks
    assert set(accel_only.process(dataclasses.replace(air, gyro_rad_s=None)).ticks.reason) == {"airborne"}
    assert ticks.valid.all(), set(ticks.reason)
    truth = sim.truth_gravity_tilt(ticks.t_mono_ns / 1e9)
    assert np.degrees(np.arccos(truth[:, 2])).max() > 10.0  # it does tilt
    m = ticks.m_tilt / np.linalg.norm(ticks.m_tilt, axis=1)[:, None]
    error_deg = np.degrees(np.arccos(np.clip(np.sum(m * truth, axis=1), -1.0, 1.0)))
    assert error_deg.max() < 1.0, error_deg.max()
    print(f"fused error in the air: max {error_deg.max():.3f} deg")
