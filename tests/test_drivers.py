"""The sim and csv drivers: determinism, realism knobs, truth, and the CSV's error messages."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from tiltlink.drivers import create_driver
from tiltlink.drivers.csv_file import CsvSensor
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import Config, CsvSettings, SimSettings
from tiltlink.core.tilt import normalise
from tiltlink.errors import InputError


def _sim(**changes) -> SimSensor:
    sim = SimSensor(dataclasses.replace(SimSettings(), **changes), realtime=False, clock_ns=lambda: 0)
    sim.open()
    return sim


def test_sim_is_deterministic_and_split_invariant():
    a = _sim().read(5.0)
    b = _sim()
    parts = [b.read(n / 400) for n in (1, 7, 400, 333, 1259)]
    np.testing.assert_array_equal(np.vstack([p.accel_raw for p in parts]), a.accel_raw)
    np.testing.assert_array_equal(np.concatenate([p.t_mono_ns for p in parts]), a.t_mono_ns)
    assert not np.array_equal(_sim(seed=2).read(5.0).accel_raw, a.accel_raw)


def test_sim_at_rest_reads_its_calibration_constants():
    sim = _sim(vibration_rms_g=0.0, ext_accel=False)
    block = sim.read(1.0)  # level hold at the start
    m = normalise(block.accel_raw, SimSettings().offset, SimSettings().gain)
    np.testing.assert_allclose(m.mean(axis=0), [0, 0, 1], atol=1e-3)
    lsb = 3.0 / 4096
    assert np.allclose(block.accel_raw / lsb, np.round(block.accel_raw / lsb))  # 12-bit ADC codes
    # Noise: 300 ug/sqrt(Hz) over the RC's noise bandwidth (pi/2 * 50 Hz) is about 2.7 mg RMS.
    assert 0.0015 < np.std(m[:, 0]) < 0.004


def test_sim_default_vibration_is_about_1g_rms_at_the_mount():
    sim = _sim(noise_density_ug=0.0, adc_bits=0, ext_accel=False, bandwidth_hz=1e6)
    m = normalise(sim.read(4.0).accel_raw, SimSettings().offset, SimSettings().gain)
    vibration = m - sim.truth_gravity_tilt(np.arange(1600) / 400)
    assert np.sqrt(np.mean(np.sum(vibration**2, axis=1))) == pytest.approx(1.0, rel=0.1)


def test_sim_profile_covers_the_sphere_and_upside_down():
    sim = _sim()
    t = np.arange(0, 600, 0.1)
    g = sim.truth_gravity_tilt(t)
    assert g[:, 2].min() < -0.99  # upside-down
    assert g[:, 0].max() > 0.99 and g[:, 0].min() < -0.99  # nose straight up and down
    assert g[:, 1].max() > 0.99 and g[:, 1].min() < -0.99  # on both sides
    rates = np.degrees(np.linalg.norm(sim.truth_rate_frd(t), axis=1))
    assert rates.max() <= 6.0 + 1e-9 and (rates == 0).mean() > 0.05  # slow rotations and holds


def test_sim_truth_angles_of_the_first_holds():
    sim = _sim()
    roll, pitch = sim.truth_mav_deg(np.array([1.0]))
    assert roll[0] == pytest.approx(0.0, abs=1e-9) and pitch[0] == pytest.approx(0.0, abs=1e-9)
    # The second hold is the canonical 30 deg nose-up: find it as the first still period after a move.
    t = np.arange(0, 60, 0.05)
    still = sim.in_hold(t)
    second = t[np.flatnonzero(still & (t > 3) & np.r_[False, ~still[:-1]])[0] + 5]
    roll, pitch = sim.truth_mav_deg(np.array([second]))
    assert pitch[0] == pytest.approx(30.0, abs=1e-6) and roll[0] == pytest.approx(0.0, abs=1e-6)


def test_sim_reports_its_full_scale_and_clips_there():
    sim = _sim(vibration_rms_g=4.0, range_g=2.0)
    block = sim.read(2.0)
    assert block.clipped().mean() > 0.01
    assert np.all(block.accel_raw >= block.range_low) and np.all(block.accel_raw <= block.range_high)


def test_sim_follows_the_configured_mount():
    flu = _sim(vibration_rms_g=0.0, ext_accel=False, noise_density_ug=0.0, adc_bits=0).read(0.1).accel_raw
    frd = SimSensor(
        dataclasses.replace(SimSettings(), vibration_rms_g=0.0, ext_accel=False, noise_density_ug=0.0, adc_bits=0),
        mount_axes="FRD",
        realtime=False,
        clock_ns=lambda: 0,
    )
    frd.open()
    m = normalise(frd.read(0.1).accel_raw, SimSettings().offset, SimSettings().gain)
    np.testing.assert_allclose(m.mean(axis=0), [0, 0, -1], atol=1e-9)  # face-down chip reads -1 g on z
    assert not np.allclose(flu, frd.read(0.1).accel_raw)


def test_sim_paced_reads_follow_the_clock():
    now = [0]
    slept = []

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += round(s * 1e9)

    sim = SimSensor(SimSettings(), realtime=True, clock_ns=lambda: now[0], sleep=sleep)
    sim.open()
    block = sim.read(0.01)
    assert len(block) == 4 and slept and slept[0] == pytest.approx(0.0075)
    now[0] += 2_000_000_000  # a 2 s stall: the catch-up read is capped at 1 s of samples
    assert len(sim.read(0.01)) == 400


def test_create_driver_by_name(tmp_path):
    assert isinstance(create_driver(Config()), SimSensor)
    config = dataclasses.replace(
        Config(), sensor=dataclasses.replace(Config().sensor, driver="csv", csv=CsvSettings(path=str(tmp_path)))
    )
    assert isinstance(create_driver(config), CsvSensor)


# ----------------------------------------------------------------------------- csv


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def _csv(path: Path, realtime: bool = False, **changes) -> CsvSensor:
    return CsvSensor(CsvSettings(path=str(path), **changes), realtime=realtime)


def test_csv_reads_columns_by_name_with_optional_temperature(tmp_path):
    path = _write(
        tmp_path / "in.csv",
        "temp_c,z,y,x,time_s,pose\n25,1.0,0.1,0.2,0.0,level\n25.5,1.1,0.2,0.3,0.01,level\n26,1.2,0.3,0.4,0.02,level\n",
    )
    with _csv(path) as sensor:
        assert sensor.sample_rate_hz == pytest.approx(100.0)
        block = sensor.read(0.0)
        assert sensor.exhausted
    np.testing.assert_array_equal(block.accel_raw, [[0.2, 0.1, 1.0], [0.3, 0.2, 1.1], [0.4, 0.3, 1.2]])
    np.testing.assert_array_equal(block.t_mono_ns, [0, 10_000_000, 20_000_000])
    np.testing.assert_array_equal(block.temp_c, [25, 25.5, 26])


def test_csv_in_blocks(tmp_path):
    rows = "".join(f"{i / 400:.6f},0,0,1\n" for i in range(10_000))
    path = _write(tmp_path / "in.csv", "time_s,x,y,z\n" + rows)
    with _csv(path, block_samples=3000) as sensor:
        sizes = []
        while not sensor.exhausted:
            sizes.append(len(sensor.read(0.0)))
    assert sizes == [3000, 3000, 3000, 1000]


def test_csv_in_real_time_parses_a_little_text_per_read(tmp_path):
    """Issue 16: played in real time, a read parsed 2 MB at once (~30 000 rows, 100-140 ms of CPU) every ~75 s
    at 400 Hz, a stall of tiltlink's main loop. Now at most REALTIME_CHUNK_CHARS of text per parse, the same rows."""
    from tiltlink.drivers import csv_file

    n = 40_000
    rows = "".join(f"{i / 400:.6f},0.0523359562429438,-0.0348782368720627,0.9980267284282716\n" for i in range(n))
    path = tmp_path / "long.csv"
    path.write_text("time_s,x,y,z\n" + rows)
    now = [0]
    sensor = CsvSensor(CsvSettings(path=str(path)), realtime=True, clock_ns=lambda: now[0], sleep=lambda s: None)
    sensor.open()
    parsed: list[int] = []
    read_text = sensor._read_text
    sensor._read_text = lambda: parsed.append(len(text := read_text())) or text
    times = []
    while not sensor.exhausted:
        block = sensor.read(1.0)
        times.append(block.t_mono_ns)
        now[0] = int(block.t_mono_ns[-1]) if len(block) else now[0]
    sensor.close()
    line_chars = len(rows) // n
    assert parsed and max(parsed) <= csv_file.REALTIME_CHUNK_CHARS + line_chars <= 1 << 16, max(parsed)
    assert sum(map(len, times)) == n


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "in.csv: empty file (expected a header row time_s,x,y,z)"),
        ("time_s,x,y\n0,1,2\n", "in.csv:1: header lacks column(s) z"),
        ("time_s,x,y,z\n0,0,0,1\n0.01,0,abc,1\n", "in.csv:3: y is not a number: 'abc'"),
        ("time_s,x,y,z\n0,0,0,1\n0.01,0,0\n", "in.csv:3: expected 4 fields, found 3"),
        ("time_s,x,y,z\n0,0,0,1\n0.01,0,0,1\n0.01,0,0,1\n", "in.csv:4: time_s 0.01 does not increase"),
        ("time_s,x,y,z\n0,0,0,1\n", "in.csv: needs at least 2 samples"),
        ("time_s,x,y,z\nnan,0,0,1\n", "in.csv:2: time_s is not finite"),
    ],
)
def test_csv_errors_name_the_file_and_line(tmp_path, text, message):
    path = _write(tmp_path / "in.csv", text)
    sensor = _csv(path)
    with pytest.raises(InputError) as exc:
        sensor.open()
        while not sensor.exhausted:
            sensor.read(0.0)
    sensor.close()
    assert message in str(exc.value)


def test_csv_error_far_into_the_file_names_its_line(tmp_path):
    rows = [f"{i / 400:.6f},0,0,1\n" for i in range(9000)]
    rows[7000] = "17.5,0,0,oops\n"
    path = _write(tmp_path / "in.csv", "time_s,x,y,z\n" + "".join(rows))
    with pytest.raises(InputError, match=r"in.csv:7002: z is not a number: 'oops'"), _csv(path) as sensor:
        while not sensor.exhausted:
            sensor.read(0.0)


def test_csv_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"nope.csv: no such file"):
        _csv(tmp_path / "nope.csv").open()


# ------------------------------------------------------- csv: vectorised chunks and the row-by-row path


def _rows_text(n: int, start: int = 0) -> list[str]:
    return [f"{(start + i) / 400:.6f},{np.sin(i):.6f},{np.cos(i):.6f},1.{i % 997:03d}\n" for i in range(n)]


def _read_all(sensor: CsvSensor) -> np.ndarray:
    blocks = []
    while not sensor.exhausted:
        block = sensor.read(0.0)
        blocks.append(np.column_stack([block.t_mono_ns, block.accel_raw]))
    return np.concatenate(blocks)


def _expected(rows: list[str]) -> np.ndarray:
    values = np.array([[float(f) for f in r.split(",")] for r in rows if r.strip()])
    return np.column_stack([np.round(values[:, 0] * 1e9).astype(np.int64), values[:, 1:]])


def test_csv_chunks_give_the_rows_a_row_by_row_parse_gives(tmp_path):
    # > 2 chunks of text; CRLF endings, a blank line and spaces in fields force some chunks row by row.
    rows = _rows_text(130_000)
    rows[70_000] = "\n"  # a blank line (skipped) in the second chunk
    rows[90_000] = rows[90_000].replace(",", " , ", 1)  # spaces around a field: float() takes them in either path
    text = "time_s,x,y,z\r\n" + "".join(r.replace("\n", "\r\n") for r in rows[:40_000]) + "".join(rows[40_000:])
    path = _write(tmp_path / "in.csv", text.rstrip("\n"))  # and no newline after the last row
    with _csv(path, block_samples=5000) as sensor:
        got = _read_all(sensor)
    np.testing.assert_array_equal(got, _expected(rows))


def test_csv_error_past_several_chunks_names_its_line_and_keeps_the_rows_before_it(tmp_path):
    rows = _rows_text(150_000)
    rows[123_456] = "300.0,0,0,1\n"  # time goes back (row 123 457 of data: line 123 458)
    path = _write(tmp_path / "in.csv", "time_s,x,y,z\n" + "".join(rows))
    delivered = 0
    with (
        pytest.raises(InputError, match=r"in.csv:123458: time_s 300 does not increase"),
        _csv(path, block_samples=1000) as sensor,
    ):
        while not sensor.exhausted:
            delivered += len(sensor.read(0.0))
    assert delivered == 123_000  # every full block before the bad row, as row by row


def test_csv_quoted_fields_switch_to_the_csv_module_for_the_rest(tmp_path):
    rows = _rows_text(60_000)
    rows[55_000] = '"137.5","0.5",0,1\n'
    rows[59_000] = "147.5,0,0,bad\n"
    path = _write(tmp_path / "in.csv", "time_s,x,y,z\n" + "".join(rows))
    with pytest.raises(InputError, match=r"in.csv:59002: z is not a number: 'bad'"), _csv(path) as sensor:
        _read_all(sensor)
    good = rows[:59_000]
    good[55_000] = "137.5,0.5,0,1\n"
    text = "time_s,x,y,z\n" + "".join(rows[:55_000]) + '"137.5","0.5",0,1\n' + "".join(rows[55_001:59_000])
    with _csv(_write(tmp_path / "good.csv", text)) as sensor:
        np.testing.assert_array_equal(_read_all(sensor), _expected(good))
