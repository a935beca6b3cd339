"""The replay output rows (SPEC §7): repr of every float, whichever way format_ticks gets there."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
from tiltlink.drivers.sim import SimSensor

from tiltlink.app.replay_csv import format_ticks
from tiltlink.config import Config
from tiltlink.samples import TickBatch


def _reference_rows(ticks: TickBatch) -> str:
    """One row per tick, every float through repr, written out the plain way."""
    rows = []
    for i in range(len(ticks)):
        values = [
            ticks.pitch_deg[i],
            ticks.roll_deg[i],
            np.degrees(ticks.mav_roll_rad[i]),
            np.degrees(ticks.mav_pitch_rad[i]),
            ticks.norm[i],
        ]
        rates = np.degrees(ticks.rate_frd_rad_s[i, :2])
        fields = [f"{int(ticks.t_mono_ns[i]) / 1e9:.9f}", *(repr(float(v)) for v in values)]
        fields += ["1" if ticks.valid[i] else "0", str(ticks.reason[i]), *(repr(float(v)) for v in rates)]
        rows.append(",".join(fields) + "\n")
    return "".join(rows)


def _ticks(rng: np.random.Generator, n: int) -> TickBatch:
    mav_pitch_rad = rng.uniform(-np.pi / 2, np.pi / 2, n)
    pitch_deg = np.degrees(mav_pitch_rad)  # the same bits as the mav_pitch_deg column (mz >= 0) ...
    flipped = rng.random(n) < 0.4
    pitch_deg[flipped] = 180.0 - pitch_deg[flipped]  # ... or not (mz < 0)
    mav_pitch_rad[:4] = [0.0, -0.0, np.nan, np.inf]
    pitch_deg[:4] = [-0.0, 0.0, np.nan, np.inf]  # 0.0 and -0.0 are equal but not the same text
    valid = rng.random(n) < 0.8
    return TickBatch(
        t_mono_ns=np.cumsum(rng.integers(1, 10**8, n)),
        m_tilt=rng.normal(size=(n, 3)),
        pitch_deg=pitch_deg,
        roll_deg=rng.uniform(-180, 180, n),
        mav_roll_rad=rng.uniform(-np.pi, np.pi, n),
        mav_pitch_rad=mav_pitch_rad,
        quaternion=rng.normal(size=(n, 4)),
        rate_frd_rad_s=np.concatenate([np.zeros((3, 3)), rng.normal(0, 1e-3, (n - 3, 3))]),
        norm=rng.normal(1.0, 0.05, n),
        valid=valid,
        reason=np.array(["" if v else "norm_high" for v in valid], dtype=object),
    )


def test_rows_are_repr_of_every_float():
    ticks = _ticks(np.random.default_rng(4), 3000)
    text = format_ticks(ticks)
    assert text == _reference_rows(ticks)
    assert text.splitlines()[0].split(",")[1:5:3] == ["-0.0", "0.0"]
    assert text.splitlines()[1].split(",")[1:5:3] == ["0.0", "-0.0"]


def test_no_ticks_no_rows():
    ticks = _ticks(np.random.default_rng(5), 10)
    empty = TickBatch(**{name: value[:0] for name, value in vars(ticks).items()})
    assert format_ticks(empty) == ""


def test_a_csv_replay_imports_neither_calibrate_nor_the_crosscheck_nor_numpy_ma(tmp_path):
    sim = SimSensor(Config().sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    block = sim.samples(0, 2000)
    path = tmp_path / "in.csv"
    rows = np.column_stack([block.t_mono_ns / 1e9, block.accel_raw])
    text = "".join(",".join(f"{v:.6f}" for v in r) + "\n" for r in rows.tolist())
    path.write_text("time_s,x,y,z\n" + text, encoding="utf-8")
    code = (
        "import sys\n"
        "from tiltlink.app.cli import main\n"
        "MODULES = ('tiltlink.app.calibrate', 'tiltlink.core.crosscheck', 'numpy.ma', 'scipy')\n"
        f"status = main(['-q', 'replay', {str(path)!r}, '--out', {str(tmp_path / 'out.csv')!r}])\n"
        "print(status, sorted(m for m in MODULES if m in sys.modules))\n"
    )
    # cwd: `python -c` looks in the working folder first, where a checkout would shadow the installed package
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert done.stdout.split("\n")[-2] == "0 []", done.stdout + done.stderr


def _any_doubles(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random bit patterns (every exponent, subnormals, nan, inf), powers of two and their neighbours, decimals."""
    bits = rng.integers(0, 2**64, n, dtype=np.uint64, endpoint=False).view(np.float64)
    scaled = rng.normal(0, 1, n) * 10.0 ** rng.integers(-20, 20, n)
    powers = np.ldexp(1.0, rng.integers(-1074, 1024, n))
    near = np.nextafter(powers, np.where(rng.random(n) < 0.5, 0.0, np.inf))
    decimal = np.array([float(f"{x:.{d}g}") for x, d in zip(scaled.tolist(), rng.integers(1, 17, n).tolist())])
    values = np.concatenate([bits, scaled, powers, near, decimal])
    sign = rng.integers(0, 2, n, dtype=np.uint64) << np.uint64(63)
    return (rng.permutation(values)[:n].view(np.uint64) ^ sign).view(np.float64)  # bits: no float op on a NaN


def test_rows_are_repr_of_any_double_and_time_s_of_any_time():
    rng = np.random.default_rng(8)
    n = 20_000
    floats = {name: _any_doubles(rng, n) for name in ("pitch_deg", "roll_deg", "mav_roll_rad", "mav_pitch_rad", "norm")}
    ticks = dataclasses.replace(
        _ticks(rng, n),
        **floats,
        rate_frd_rad_s=np.column_stack([_any_doubles(rng, n) for _ in range(3)]),
        t_mono_ns=rng.integers(-(2**62), 2**62, n) // 10 ** rng.integers(0, 19, n),  # past 2**23 s too
    )
    with np.errstate(over="ignore", invalid="ignore"):  # np.degrees of the largest doubles
        assert format_ticks(ticks) == _reference_rows(ticks)
