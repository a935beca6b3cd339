"""The IIO driver against directories laid out as sysfs and /dev are, with a FIFO standing in for
the buffered character device (the kernel's scan layout, both byte orders, a 64-bit timestamp)."""

from __future__ import annotations

import contextlib
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from installed import tiltlink_argv as _tiltlink
from tiltlink.drivers import create_driver
from tiltlink.drivers.iio import IioSensor
from tiltlink.drivers.iio_abi import ScanElement, layout, list_devices

from tiltlink.config import IioSettings, config_from_dict
from tiltlink.errors import ConfigError, DriverError

SCALE = 0.009576806  # m/s^2 per LSB, as the kernel's adxl345 driver reports at full resolution


def make_device(
    root: Path,
    index: int,
    name: str,
    types: dict[str, tuple[int, str]] | None = None,
    *,
    scale: float = SCALE,
    per_axis_scale: dict[str, float] | None = None,
    offset: float | None = None,
    rate_hz: float = 100.0,
    temp: bool = False,
    trigger: bool = False,
    timestamp_clock: bool = True,
) -> Path:
    """A device directory as the IIO core lays it out; ``types`` = {channel: (index, type)}."""
    d = root / "sys" / "bus" / "iio" / "devices" / f"iio:device{index}"
    d.mkdir(parents=True)
    (d / "name").write_text(name + "\n")
    (d / "sampling_frequency").write_text(f"{rate_hz:g}\n")
    (d / "sampling_frequency_available").write_text("12.5 25 50 100 200 400 800 1600 3200\n")
    (d / "in_accel_scale").write_text(f"{scale}\n")
    for axis, value in (per_axis_scale or {}).items():
        (d / f"in_accel_{axis}_scale").write_text(f"{value}\n")
    if offset is not None:
        (d / "in_accel_offset").write_text(f"{offset}\n")
    for axis in "xyz":
        (d / f"in_accel_{axis}_raw").write_text("0\n")
    if temp:
        (d / "in_temp_raw").write_text("0\n")
        (d / "in_temp_scale").write_text("125.0\n")  # milli-degC per LSB
        (d / "in_temp_offset").write_text("-100\n")
    if timestamp_clock:
        (d / "current_timestamp_clock").write_text("realtime\n")
    if types:
        scan = d / "scan_elements"
        scan.mkdir()
        for channel, (i, type_text) in types.items():
            (scan / f"{channel}_en").write_text("0\n")
            (scan / f"{channel}_index").write_text(f"{i}\n")
            (scan / f"{channel}_type").write_text(type_text + "\n")
        (d / "buffer").mkdir()
        (d / "buffer" / "enable").write_text("0\n")
        (d / "buffer" / "length").write_text("128\n")
        (d / "buffer" / "watermark").write_text("1\n")
        (root / "dev").mkdir(exist_ok=True)
        os.mkfifo(root / "dev" / f"iio:device{index}")
    if trigger:
        (d / "trigger").mkdir()
        (d / "trigger" / "current_trigger").write_text("\n")
    return d


def encode_scans(elements: list[ScanElement], scan_bytes: int, values: dict[str, np.ndarray], rng) -> bytes:
    """What the kernel writes: each value shifted into its storage, random bits below the shift."""
    n = len(next(iter(values.values())))
    out = np.zeros((n, scan_bytes), np.uint8)
    for e in elements:
        v = values[e.name].astype(np.int64)
        mask = (1 << e.bits) - 1 if e.bits < 64 else -1
        stored = (v & mask) if e.bits < 64 else v
        word = (stored.astype(np.uint64) << np.uint64(e.shift)) if e.bits < 64 else stored.view(np.uint64)
        if e.shift:
            word = word | rng.integers(0, 1 << e.shift, n).astype(np.uint64)
        dtype = np.dtype(f"{'>' if e.big_endian else '<'}u{e.storage_bytes}")
        out[:, e.offset_bytes : e.offset_bytes + e.storage_bytes] = word.astype(dtype).view(np.uint8).reshape(n, -1)
    return out.tobytes()


def _read_until(driver: IioSensor, count: int, timeout_s: float = 10.0):
    blocks, got = [], 0
    deadline = time.monotonic() + timeout_s
    while got < count and time.monotonic() < deadline:
        blocks.append(driver.read(0.02))
        got += len(blocks[-1])
    return blocks


CASES = {
    # x is left-justified 12 bits (as lis3dh), z big-endian (as some ST parts), then a 64-bit timestamp.
    "mixed16": {
        "in_accel_x": (0, "le:s12/16>>4"),
        "in_accel_y": (1, "le:s16/16>>0"),
        "in_accel_z": (2, "be:s16/16>>0"),
        "in_timestamp": (3, "le:s64/64>>0"),
    },
    # 20-bit samples in 32-bit words (as adxl355), temperature between, the timestamp aligned to 8.
    "wide32": {
        "in_accel_x": (0, "be:s20/32>>4"),
        "in_accel_y": (1, "be:s20/32>>4"),
        "in_accel_z": (2, "be:s20/32>>4"),
        "in_temp": (3, "be:u12/16>>0"),
        "in_timestamp": (4, "le:s64/64>>0"),
        "in_anglvel_x": (5, "le:s16/16>>0"),  # a gyro channel the driver must leave disabled
    },
}


def test_layout_follows_the_kernel_alignment_rules():
    elements = [ScanElement.parse(name, i, t) for name, (i, t) in CASES["wide32"].items() if "anglvel" not in name]
    placed, size = layout(elements)
    assert [e.offset_bytes for e in placed] == [0, 4, 8, 12, 16] and size == 24
    placed, size = layout([ScanElement.parse(n, i, t) for n, (i, t) in CASES["mixed16"].items()])
    assert [e.offset_bytes for e in placed] == [0, 2, 4, 8] and size == 16
    placed, size = layout([ScanElement.parse("a", 0, "le:s16/16>>0"), ScanElement.parse("b", 1, "le:u8/8>>0")])
    assert size == 4  # padded to the largest element
    with pytest.raises(DriverError, match="cannot decode type 'xx:s16'"):
        ScanElement.parse("in_accel_x", 0, "xx:s16")


@pytest.mark.parametrize("case", sorted(CASES))
def test_buffered_mode_decodes_exactly_what_the_kernel_wrote(tmp_path, case):
    types = CASES[case]
    d = make_device(
        tmp_path,
        0,
        "adxl355" if case == "wide32" else "lis3dh",
        types,
        offset=-3.0,
        per_axis_scale={"z": 0.0048},
        temp="in_temp" in types,
        trigger=True,
    )
    writer = os.open(tmp_path / "dev" / "iio:device0", os.O_RDWR)  # as the kernel: data whenever it has some
    settings = IioSettings(
        root=str(tmp_path), mode="buffered", rate_hz=400.0, trigger="lis3dh-trigger", buffer_samples=256
    )
    driver = IioSensor(settings)
    rng = np.random.default_rng(11)
    n = 3000
    elements, scan_bytes = layout([ScanElement.parse(c, i, t) for c, (i, t) in types.items() if "anglvel" not in c])
    bits = {e.name: e.bits for e in elements}
    values = {
        f"in_accel_{a}": rng.integers(-(1 << (bits[f"in_accel_{a}"] - 1)), 1 << (bits[f"in_accel_{a}"] - 1), n)
        for a in "xyz"
    }
    values["in_accel_x"][:2] = [-(1 << (bits["in_accel_x"] - 1)), (1 << (bits["in_accel_x"] - 1)) - 1]  # the limits
    values["in_timestamp"] = time.monotonic_ns() + 2_500_000 * np.arange(n) + rng.integers(0, 1000, n)
    if "in_temp" in types:
        values["in_temp"] = rng.integers(0, 4096, n)
    stream = encode_scans(elements, scan_bytes, values, rng)
    try:
        with driver:
            assert (d / "buffer" / "enable").read_text() == "1"
            for channel in types:
                want = "0" if "anglvel" in channel else "1"
                assert (d / "scan_elements" / f"{channel}_en").read_text() == want, channel
            assert (d / "buffer" / "length").read_text() == "256"
            assert (d / "buffer" / "watermark").read_text() == "2"  # 5 ms at 400 Hz
            assert (d / "sampling_frequency").read_text() == "400"
            assert (d / "trigger" / "current_trigger").read_text() == "lis3dh-trigger"
            assert (d / "current_timestamp_clock").read_text() == "monotonic"
            assert driver.sample_rate_hz == 400.0

            def play():
                for start in range(0, len(stream), 997):  # chunks that split scans
                    os.write(writer, stream[start : start + 997])
                    time.sleep(0.001)

            player = threading.Thread(target=play)
            player.start()
            blocks = _read_until(driver, n)
            player.join()
        assert (d / "buffer" / "enable").read_text() == "0"
    finally:
        os.close(writer)
    accel = np.concatenate([b.accel_raw for b in blocks])
    scale = np.array([SCALE, SCALE, 0.0048])
    expected = (np.column_stack([values[f"in_accel_{a}"] for a in "xyz"]) + -3.0) * scale
    np.testing.assert_array_equal(accel, expected)
    np.testing.assert_array_equal(np.concatenate([b.t_mono_ns for b in blocks]), values["in_timestamp"])
    if "in_temp" in types:
        temps = np.concatenate([b.temp_c for b in blocks])
        np.testing.assert_array_equal(temps, (values["in_temp"] - 100.0) * 125.0 / 1000.0)
    limit = 1 << (bits["in_accel_x"] - 1)
    assert blocks[0].range_low[0] == (-limit - 3.0) * SCALE and blocks[0].range_high[0] == (limit - 1 - 3.0) * SCALE
    assert blocks[0].clipped()[:2].all()


def test_buffered_without_a_timestamp_channel_maps_the_index_to_the_host_clock(tmp_path):
    types = {"in_accel_x": (0, "le:s16/16>>0"), "in_accel_y": (1, "le:s16/16>>0"), "in_accel_z": (2, "le:s16/16>>0")}
    make_device(tmp_path, 0, "adxl345", types, rate_hz=200.0)
    writer = os.open(tmp_path / "dev" / "iio:device0", os.O_RDWR)
    try:
        with IioSensor(IioSettings(root=str(tmp_path))) as driver:
            elements, size = layout([ScanElement.parse(c, i, t) for c, (i, t) in types.items()])
            raw = {c: np.arange(100) for c in types}
            os.write(writer, encode_scans(elements, size, raw, np.random.default_rng(0)))
            blocks = _read_until(driver, 100)
    finally:
        os.close(writer)
    t = np.concatenate([b.t_mono_ns for b in blocks])
    np.testing.assert_array_equal(np.concatenate([b.accel_raw for b in blocks])[:, 0], np.arange(100) * SCALE)
    assert np.all(np.diff(t) > 0)
    assert abs(t[-1] - time.monotonic_ns()) < 1e9


def test_sysfs_mode_polls_the_raw_attributes(tmp_path):
    d = make_device(tmp_path, 3, "adxl345", temp=True, rate_hz=50.0)
    clock = {"now": 10_000_000_000}

    def device_value(t_ns: int) -> tuple[int, int, int]:
        k = t_ns // 1_000_000
        return (k % 97 - 40, -(k % 31), 100 + k % 7)

    def sleep(seconds: float) -> None:  # time passes and the device's values change with it
        clock["now"] += round(seconds * 1e9)
        for axis, v in zip("xyz", device_value(clock["now"])):
            (d / f"in_accel_{axis}_raw").write_text(f"{v}\n")
        (d / "in_temp_raw").write_text(f"{clock['now'] // 10_000_000 % 50 + 300}\n")

    driver = IioSensor(
        IioSettings(root=str(tmp_path), device="iio:device3", mode="sysfs"), clock_ns=lambda: clock["now"], sleep=sleep
    )
    with driver:
        assert driver.sample_rate_hz == 50.0 and driver.describe() == "iio iio:device3 (adxl345) sysfs 50 Hz"
        sleep(0)
        blocks = [driver.read(0.1) for _ in range(10)]
    t = np.concatenate([b.t_mono_ns for b in blocks])
    accel = np.concatenate([b.accel_raw for b in blocks])
    assert len(t) == 50
    assert np.all(np.diff(t) > 0)
    # Each sample is what the attributes held at its poll (polls are on the 20 ms grid).
    polls = 10_000_000_000 + 20_000_000 * np.arange(50)
    np.testing.assert_array_equal(accel, np.array([device_value(p) for p in polls]) * SCALE)
    temps = np.concatenate([b.temp_c for b in blocks])
    np.testing.assert_array_equal(temps, (polls // 10_000_000 % 50 + 300 - 100) * 125.0 / 1000.0)


def test_device_selection_by_name_index_and_errors(tmp_path):
    make_device(tmp_path, 0, "bmi160")
    make_device(tmp_path, 2, "adxl345")
    other = tmp_path / "sys" / "bus" / "iio" / "devices" / "iio:device1"
    other.mkdir()
    (other / "name").write_text("ads1015\n")  # an ADC: not an accelerometer
    assert [name for _, name in list_devices(tmp_path)] == ["bmi160", "adxl345"]
    for want, found in [("", "bmi160"), ("adxl345", "adxl345"), ("2", "adxl345"), ("iio:device0", "bmi160")]:
        driver = IioSensor(IioSettings(root=str(tmp_path), device=want, mode="sysfs"))
        with driver:
            assert driver.device_name == found
    with pytest.raises(DriverError) as exc:
        IioSensor(IioSettings(root=str(tmp_path), device="adxl372", mode="sysfs")).open()
    assert str(exc.value) == (
        "[sensor.iio] device 'adxl372': no such IIO accelerometer; found: bmi160 (iio:device0), adxl345 (iio:device2)"
    )
    with pytest.raises(DriverError, match=r"^no IIO accelerometer under .*/sys/bus/iio/devices \(is the kernel"):
        IioSensor(IioSettings(root=str(tmp_path / "empty"))).open()
    with pytest.raises(DriverError, match=r"has no scan_elements: use \[sensor.iio\] mode = \"sysfs\""):
        IioSensor(IioSettings(root=str(tmp_path), device="bmi160", mode="buffered")).open()


@pytest.mark.parametrize("fault", ["trigger", "length", "node", "rate"])
def test_a_buffered_setup_fault_is_one_line_naming_the_device_and_what_is_wrong(tmp_path, fault):
    types = {"in_accel_x": (0, "le:s16/16>>0"), "in_accel_y": (1, "le:s16/16>>0"), "in_accel_z": (2, "le:s16/16>>0")}
    d = make_device(tmp_path, 0, "adxl345", types)
    settings = IioSettings(root=str(tmp_path), trigger="trigger0" if fault == "trigger" else "")
    expected = {
        "trigger": "IIO iio:device0 (adxl345) takes no trigger; leave [sensor.iio] trigger empty",
        "length": "IIO iio:device0 (adxl345): cannot write '1024' to buffer/length: Is a directory",
        "node": f'{tmp_path}/dev/iio:device0 does not exist (no buffered interface; try [sensor.iio] mode = "sysfs")',
        "rate": "IIO adxl345: no sampling_frequency attribute; set [sensor.iio] rate_hz",
    }[fault]
    if fault == "length":  # an attribute the driver cannot write
        (d / "buffer" / "length").unlink()
        (d / "buffer" / "length").mkdir()
    elif fault == "node":
        (tmp_path / "dev" / "iio:device0").unlink()
    elif fault == "rate":
        (d / "sampling_frequency").unlink()
    with pytest.raises(DriverError) as exc:
        IioSensor(settings).open()
    assert str(exc.value) == expected
    assert (d / "buffer" / "enable").read_text().strip() == "0"  # never left enabled


def test_unplugged_device_raises_driver_error(tmp_path):
    types = {"in_accel_x": (0, "le:s16/16>>0"), "in_accel_y": (1, "le:s16/16>>0"), "in_accel_z": (2, "le:s16/16>>0")}
    d = make_device(tmp_path, 0, "adxl345", types)
    writer = os.open(tmp_path / "dev" / "iio:device0", os.O_RDWR)
    with IioSensor(IioSettings(root=str(tmp_path))) as driver:
        os.write(writer, bytes(6 * 10))
        assert len(_read_until(driver, 10)[-1]) > 0
        os.close(writer)  # the character device hangs up
        with pytest.raises(DriverError) as exc:
            driver.read(0.05)
    assert str(exc.value) == "IIO iio:device0 (adxl345): device gone (end of stream)"
    with IioSensor(IioSettings(root=str(tmp_path), mode="sysfs", rate_hz=100.0)) as driver:
        driver.read(0.02)
        shutil.rmtree(d)  # the module is unloaded / the sensor unplugged: its attributes vanish
        with pytest.raises(DriverError) as exc:
            driver.read(0.02)
    assert str(exc.value).startswith("IIO iio:device0 (adxl345): device gone (")


@pytest.mark.flaky(reruns=2)
def test_buffered_a_read_of_a_tick_wakes_once_and_hands_out_every_scan_within_a_tick(tmp_path):
    """Issue 17: scans at 1 kHz, 2 per 2 ms write, read up to each 50 Hz tick as `tiltlink run` reads."""
    types = {
        "in_accel_x": (0, "le:s16/16>>0"),
        "in_accel_y": (1, "le:s16/16>>0"),
        "in_accel_z": (2, "le:s16/16>>0"),
        "in_timestamp": (3, "le:s64/64>>0"),
    }
    make_device(tmp_path, 0, "mpu6050", types, rate_hz=1000.0)
    elements, size = layout([ScanElement.parse(c, i, t) for c, (i, t) in types.items()])
    writer = os.open(tmp_path / "dev" / "iio:device0", os.O_RDWR)
    os.set_blocking(writer, False)
    rng = np.random.default_rng(5)
    written = [0]
    started = threading.Event()

    def kernel(seconds: float = 3.0) -> None:  # stamped with CLOCK_MONOTONIC when due, as the kernel does
        started.wait(10)
        t0 = time.monotonic_ns()
        k = 0
        while k < seconds * 1000:
            values = {f"in_accel_{a}": np.full(2, k) for a in "xyz"}
            values["in_timestamp"] = t0 + (k + np.arange(2)) * 1_000_000
            os.write(writer, encode_scans(elements, size, values, rng))
            k += 2
            written[0] = k
            time.sleep(max(0.0, (t0 + k * 1_000_000 - time.monotonic_ns()) / 1e9))

    thread = threading.Thread(target=kernel, daemon=True)
    try:
        with IioSensor(IioSettings(root=str(tmp_path), mode="buffered")) as driver:
            thread.start()
            started.set()
            delivered = len(driver.read(0.02))  # the first read: polls (no sample time yet)
            while delivered == 0:
                delivered = len(driver.read(0.02))
            heard, before = delivered, (driver.waits, driver.node_reads)
            behind = 0
            while thread.is_alive():
                wanted = 20 - delivered % 20  # up to the next tick's sample (_read_s, align_reads)
                delivered += len(driver.read(wanted / 1000.0))
                # Every scan written a tick before the read returned is out (by the writer's count).
                behind = max(behind, written[0] - 20 - 2 - delivered)
            waits, reads = driver.waits - before[0], driver.node_reads - before[1]
    finally:
        os.close(writer)
    ticks = (delivered - heard) / 20
    assert ticks > 100
    assert behind <= 20  # a generous bound: one more tick (a loaded machine)
    # One sleep and one read per tick, a rare short read aside; polling on the watermark (2 scans at
    # 1 kHz... 5 ms) woke 4 to 10 times per tick.
    assert waits <= 1.3 * ticks and reads <= 1.3 * ticks, (waits, reads, ticks, driver.short_reads)


def test_a_stalled_buffer_raises_driver_error_after_the_timeout(tmp_path):
    types = {"in_accel_x": (0, "le:s16/16>>0"), "in_accel_y": (1, "le:s16/16>>0"), "in_accel_z": (2, "le:s16/16>>0")}
    make_device(tmp_path, 0, "adxl345", types)
    writer = os.open(tmp_path / "dev" / "iio:device0", os.O_RDWR)  # open, but the trigger never fires
    try:
        with IioSensor(IioSettings(root=str(tmp_path), timeout_s=0.2)) as driver, pytest.raises(DriverError) as exc:
            for _ in range(50):
                driver.read(0.02)
    finally:
        os.close(writer)
    assert str(exc.value) == "IIO iio:device0 (adxl345): no data for 0.2 s (trigger stopped or device gone)"


def test_iio_settings_and_dispatch(tmp_path):
    with pytest.raises(ConfigError, match=r"\[sensor\].iio.mode = 'dma': must be one of buffered, sysfs"):
        config_from_dict({"sensor": {"iio": {"mode": "dma"}}})
    assert isinstance(create_driver(config_from_dict({"sensor": {"driver": "iio"}})), IioSensor)


@pytest.mark.slow
def test_tiltlink_run_reads_a_buffered_iio_device(tmp_path):
    """`tiltlink run` on a sysfs-shaped root whose /dev/iio:device0 a thread fills at 1 kHz."""
    import subprocess
    from collections import defaultdict

    from test_run_e2e import Listener

    from tiltlink.core.tilt import gravity_from_roll_pitch, mav_roll_pitch_rad, seed_angles_deg

    types = {
        "in_accel_x": (0, "le:s16/16>>0"),
        "in_accel_y": (1, "le:s16/16>>0"),
        "in_accel_z": (2, "be:s16/16>>0"),
        "in_timestamp": (3, "le:s64/64>>0"),
    }
    scale = 9.80665 / 2048  # m/s^2 per LSB, +-16 g
    make_device(tmp_path, 0, "mpu6050", types, scale=scale, rate_hz=1000.0)
    m_tilt = gravity_from_roll_pitch(np.radians(-120.0), np.radians(-15.0))
    elements, size = layout([ScanElement.parse(c, i, t) for c, (i, t) in types.items()])
    writer = os.open(tmp_path / "dev" / "iio:device0", os.O_RDWR)
    stop = threading.Event()
    rng = np.random.default_rng(4)

    def kernel():  # 10 scans every 10 ms, stamped with CLOCK_MONOTONIC as the kernel does
        t0 = time.monotonic_ns()
        k = 0
        while not stop.is_set():
            counts = np.round((m_tilt + rng.normal(0, 0.002, (10, 3))) * 2048).astype(np.int64)
            values = {f"in_accel_{a}": counts[:, i] for i, a in enumerate("xyz")}
            values["in_timestamp"] = t0 + (k + np.arange(10)) * 1_000_000
            k += 10
            with contextlib.suppress(BlockingIOError):  # nobody reads yet: a full buffer drops scans
                os.write(writer, encode_scans(elements, size, values, rng))
            time.sleep(max(0.0, (t0 + k * 1_000_000 - time.monotonic_ns()) / 1e9))

    os.set_blocking(writer, False)
    thread = threading.Thread(target=kernel, daemon=True)
    thread.start()
    cfg = tmp_path / "iio.toml"
    cfg.write_text(
        f'[sensor]\ndriver = "iio"\n[sensor.iio]\nroot = "{tmp_path}"\ndevice = "mpu6050"\n'
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [9.80665, 9.80665, 9.80665]\n"
        '[rerun]\nsink = "off"\n'
    )
    listener = Listener()
    try:
        proc = subprocess.Popen(
            _tiltlink("run", "--config", str(cfg), "--duration", "4", "--connect", f"udpout:127.0.0.1:{listener.port}"),
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
        )
        deadline = time.monotonic() + 40
        while proc.poll() is None and time.monotonic() < deadline:
            listener.pump()
        if proc.poll() is None:
            proc.kill()
        err = proc.communicate(timeout=10)[1]
        for _ in range(5):
            listener.pump()
    finally:
        stop.set()
        thread.join(5)
        os.close(writer)
        listener.close()
    assert proc.returncode == 0, err[-2000:]
    assert "tiltlink started: iio iio:device0 (mpu6050) buffered 1000 Hz" in err
    att = listener.messages["ATTITUDE"]
    assert len(att) >= 100
    roll, pitch = mav_roll_pitch_rad(m_tilt)
    assert np.degrees(np.max(np.abs([a.roll - roll for a in att]))) < 0.3
    assert np.degrees(np.max(np.abs([a.pitch - pitch for a in att]))) < 0.3
    named = defaultdict(list)
    for msg in listener.messages["NAMED_VALUE_FLOAT"]:
        named[msg.name].append(msg.value)
    alpha3, beta3 = seed_angles_deg(m_tilt)
    assert np.max(np.abs(np.array(named["TILT_ROLL"]) - beta3)) < 0.3
    assert np.max(np.abs(np.array(named["TILT_PITCH"]) - alpha3)) < 0.3
    assert (tmp_path / "sys/bus/iio/devices/iio:device0/buffer/enable").read_text() == "0"  # disabled on exit


@pytest.mark.flaky(reruns=2)  # a real process, a kernel thread and sockets on a loaded host
@pytest.mark.slow
def test_tiltlink_run_survives_the_iio_device_removed_and_back(tmp_path):
    """Issue 5, IIO device removed: the device's sysfs folder and /dev node vanish (a module unloaded,
    a sensor unplugged) and come back, 3 times, each time with a different tilt. `tiltlink run` goes on:
    while the device is gone no ATTITUDE, HEARTBEAT critical, one STATUSTEXT each way; after it is back
    only the new tilt is published."""
    import subprocess

    from pymavlink.dialects.v20 import common as mavlink2
    from test_reliability import ThreadedListener

    from tiltlink.core.tilt import gravity_from_roll_pitch, mav_roll_pitch_rad

    types = {
        "in_accel_x": (0, "le:s16/16>>0"),
        "in_accel_y": (1, "le:s16/16>>0"),
        "in_accel_z": (2, "le:s16/16>>0"),
        "in_timestamp": (3, "le:s64/64>>0"),
    }
    lsb_per_g = 2048
    elements, size = layout([ScanElement.parse(c, i, t) for c, (i, t) in types.items()])
    tilts_deg = [(10.0, -20.0), (-35.0, 5.0)]
    gravity = [gravity_from_roll_pitch(*np.radians(t)) for t in tilts_deg]
    expected = [np.degrees(mav_roll_pitch_rad(g)) for g in gravity]
    devices = tmp_path / "sys" / "bus" / "iio" / "devices"
    node = tmp_path / "dev" / "iio:device0"
    devices.mkdir(parents=True)
    node.parent.mkdir()
    lock = threading.Lock()
    state = {"fd": None, "m": gravity[0]}
    rng = np.random.default_rng(5)

    def plug(k: int) -> None:
        """A whole device built aside and moved in (the /dev node first, already with its writer)."""
        stage = tmp_path / f"stage{k}"
        made = make_device(stage, 0, "mpu6050", types, scale=9.80665 / lsb_per_g, rate_hz=1000.0)
        fd = os.open(stage / "dev" / "iio:device0", os.O_RDWR | os.O_NONBLOCK)
        os.rename(stage / "dev" / "iio:device0", node)
        with lock:
            state["fd"], state["m"] = fd, gravity[k % 2]
        os.rename(made, devices / "iio:device0")

    def unplug() -> None:
        shutil.rmtree(devices / "iio:device0")
        node.unlink()
        with lock:
            fd, state["fd"] = state["fd"], None
        os.close(fd)  # the reader sees the end of the stream

    stop = threading.Event()

    def kernel() -> None:  # 10 scans every 10 ms, stamped with CLOCK_MONOTONIC, while a device is there
        while not stop.is_set():
            with lock:
                fd, m = state["fd"], state["m"]
                if fd is not None:
                    counts = np.round((m + rng.normal(0, 0.002, (10, 3))) * lsb_per_g).astype(np.int64)
                    values = {f"in_accel_{a}": counts[:, i] for i, a in enumerate("xyz")}
                    values["in_timestamp"] = time.monotonic_ns() - 1_000_000 * np.arange(9, -1, -1)
                    with contextlib.suppress(BlockingIOError):
                        os.write(fd, encode_scans(elements, size, values, rng))
            time.sleep(0.01)

    plug(0)
    thread = threading.Thread(target=kernel, daemon=True)
    thread.start()
    cfg = tmp_path / "iio.toml"
    cfg.write_text(
        f'[sensor]\ndriver = "iio"\n[sensor.iio]\nroot = "{tmp_path}"\ntimeout_s = 0.5\n'
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [9.80665, 9.80665, 9.80665]\n"
        '[mavlink]\nheartbeat_hz = 10.0\nstatustext_min_interval_s = 0.05\n[rerun]\nsink = "off"\n'
    )
    listener = ThreadedListener()
    listener.start()
    proc = subprocess.Popen(
        _tiltlink("run", "--config", str(cfg), "--connect", f"udpout:127.0.0.1:{listener.port}"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    cycles = 3
    unplugged_at, plugged_at, first_at = [], [], []
    try:
        deadline = time.monotonic() + 30
        while not listener.of_type("ATTITUDE") and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            time.sleep(0.02)
        assert listener.of_type("ATTITUDE"), "no ATTITUDE at start"
        for k in range(cycles):
            time.sleep(1.0)
            unplugged_at.append(time.monotonic())
            unplug()
            time.sleep(1.0)
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            plugged_at.append(time.monotonic())
            plug(k + 1)
            deadline = plugged_at[-1] + 10
            while not listener.of_type("ATTITUDE", since=plugged_at[-1]) and time.monotonic() < deadline:
                time.sleep(0.01)
            back = listener.of_type("ATTITUDE", since=plugged_at[-1])
            assert back, f"no ATTITUDE within 10 s of replug {k}"
            first_at.append(back[0][0])
        time.sleep(0.5)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
        stop.set()
        thread.join(5)
        with lock:
            if state["fd"] is not None:
                os.close(state["fd"])
        listener.close()
    assert proc.returncode == 0, err[-2000:]
    assert "Traceback" not in err
    recovery_s = np.array(first_at) - np.array(plugged_at)
    print(f"\nIIO device back: first ATTITUDE after {', '.join(f'{r * 1e3:.0f}' for r in recovery_s)} ms")
    assert np.max(recovery_s) < 3.0  # backoff <= 0.5 s + an open; the serial replug test measures the 1 s
    texts = [(t, m.text.removeprefix("tiltlink: ")) for t, m in listener.of_type("STATUSTEXT")]
    lost = [t for t, x in texts if x.startswith("sensor lost: ")]
    lost_texts = [x for _, x in texts if x.startswith("sensor lost: ")]
    back_texts = [t for t, x in texts if x == "sensor back"]
    assert len(lost) == cycles and len(back_texts) == cycles, texts
    assert all(x.startswith("sensor lost: IIO iio:device") and "device gone" in x for x in lost_texts), texts
    attitude = listener.of_type("ATTITUDE")
    beats = listener.of_type("HEARTBEAT")
    for k in range(cycles):
        assert unplugged_at[k] < lost[k] < plugged_at[k] and plugged_at[k] < back_texts[k] < first_at[k] + 0.5
        assert not [t for t, _ in attitude if lost[k] + 0.05 < t < plugged_at[k]], f"ATTITUDE while gone ({k})"
        down = [m.system_status for t, m in beats if lost[k] + 0.15 < t < plugged_at[k]]
        assert down and set(down) == {mavlink2.MAV_STATE_CRITICAL}, (k, down)
    # Every ATTITUDE is the tilt of the device that was there when it arrived.
    bounds = [0.0, *plugged_at, float("inf")]
    for k in range(cycles + 1):
        inside = np.array([np.degrees([m.roll, m.pitch]) for t, m in attitude if bounds[k] <= t < bounds[k + 1]])
        assert len(inside), f"no ATTITUDE from device {k}"
        assert np.max(np.abs(inside - expected[k % 2])) < 0.5, k


GYRO_SCALE = 0.001064724  # rad/s per LSB, as inv_mpu6050 reports at +-2000 deg/s


def test_buffered_mode_reads_the_gyro_of_a_combined_imu(tmp_path):
    """All three in_anglvel channels: enabled, decoded with their scale (rad/s), on the chip's axes."""
    types = {
        "in_accel_x": (0, "be:s16/16>>0"),
        "in_accel_y": (1, "be:s16/16>>0"),
        "in_accel_z": (2, "be:s16/16>>0"),
        "in_anglvel_x": (4, "be:s16/16>>0"),
        "in_anglvel_y": (5, "be:s16/16>>0"),
        "in_anglvel_z": (6, "be:s16/16>>0"),
        "in_timestamp": (7, "le:s64/64>>0"),
        "in_magn_x": (8, "le:s16/16>>0"),  # not ours: stays disabled
    }
    d = make_device(tmp_path, 0, "mpu6050", types)
    (d / "in_anglvel_scale").write_text(f"{GYRO_SCALE}\n")
    (d / "in_anglvel_z_offset").write_text("2\n")
    writer = os.open(tmp_path / "dev" / "iio:device0", os.O_RDWR)
    rng = np.random.default_rng(3)
    n = 500
    elements, scan_bytes = layout([ScanElement.parse(c, i, t) for c, (i, t) in types.items() if "magn" not in c])
    values = {c: rng.integers(-32768, 32768, n) for c in types if "magn" not in c and c != "in_timestamp"}
    values["in_timestamp"] = time.monotonic_ns() + 1_000_000 * np.arange(n)
    try:
        with IioSensor(IioSettings(root=str(tmp_path), rate_hz=100.0)) as driver:
            assert driver.describe().endswith("with gyro")
            for channel in types:
                want = "0" if "magn" in channel else "1"
                assert (d / "scan_elements" / f"{channel}_en").read_text() == want, channel
            os.write(writer, encode_scans(elements, scan_bytes, values, rng))
            blocks = _read_until(driver, n)
    finally:
        os.close(writer)
    gyro = np.concatenate([b.gyro_rad_s for b in blocks if len(b)])
    expected = (np.column_stack([values[f"in_anglvel_{a}"] for a in "xyz"]) + [0.0, 0.0, 2.0]) * GYRO_SCALE
    np.testing.assert_array_equal(gyro, expected)
    accel = np.concatenate([b.accel_raw for b in blocks if len(b)])
    np.testing.assert_array_equal(accel, np.column_stack([values[f"in_accel_{a}"] for a in "xyz"]) * SCALE)


def test_sysfs_mode_polls_the_gyro_attributes(tmp_path):
    d = make_device(tmp_path, 0, "bmi160", rate_hz=50.0)
    for axis, value in zip("xyz", (10, -20, 30)):
        (d / f"in_anglvel_{axis}_raw").write_text(f"{value}\n")
    (d / "in_anglvel_scale").write_text(f"{GYRO_SCALE}\n")
    clock = {"now": 0}

    def sleep(seconds: float) -> None:
        clock["now"] += round(seconds * 1e9)

    driver = IioSensor(IioSettings(root=str(tmp_path), mode="sysfs"), clock_ns=lambda: clock["now"], sleep=sleep)
    with driver:
        block = driver.read(0.1)
    assert len(block) == 5
    np.testing.assert_array_equal(
        block.gyro_rad_s, np.tile([10 * GYRO_SCALE, -20 * GYRO_SCALE, 30 * GYRO_SCALE], (5, 1))
    )
    (d / "in_anglvel_z_raw").unlink()  # a lone pair of axes is not a gyro
    with IioSensor(IioSettings(root=str(tmp_path), mode="sysfs"), clock_ns=lambda: clock["now"], sleep=sleep) as other:
        assert other.read(0.1).gyro_rad_s is None
