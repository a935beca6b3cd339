"""The serial bridge's gyro (drivers/PROTOCOL.md): gyro frames beside the old ones, ascii gx,gy,gz
columns named or told by the field count, gyro_scale, and both forms through a real pty."""

from __future__ import annotations

import re
import threading
from pathlib import Path

import numpy as np
import pytest
import serial
from serial_bridge_play import COUNTS_PER_G, GYRO_COUNTS_PER_RAD_S, BridgePlayer, Pty
from test_driver_serial import _collect
from tiltlink.drivers.serial_bridge import (
    GYRO_FRAME_TYPE,
    SerialSensor,
    crc16_ccitt_false,
    decode_ascii,
    decode_binary,
    encode_frame,
)

from tiltlink.config import SerialSettings, config_from_dict
from tiltlink.errors import ConfigError

PROTOCOL = Path(__file__).resolve().parents[1] / "drivers" / "PROTOCOL.md"


def test_the_documented_gyro_frame():
    frame = encode_frame(1, 1000, (100, -200, 4096), 25.5, gyro=(12, -340, 5))
    documented = re.search(r"```\n(a5 5a 15[0-9a-f ]+)\n", PROTOCOL.read_text()).group(1)
    assert frame.hex(" ") == documented.strip()
    assert frame[2] == 21 and frame[3] == GYRO_FRAME_TYPE and len(frame) == 26
    assert int.from_bytes(frame[-2:], "little") == crc16_ccitt_false(frame[2:-2])


def test_gyro_frames_of_every_length_decode_exactly_beside_the_old_ones():
    frames = [
        encode_frame(7, 123, (1, -2, 3)),  # old, 17 bytes
        encode_frame(8, 456, (-32768, 32767, 0), gyro=(-32768, 32767, 1)),  # len 19
        encode_frame(9, 789, (4, 5, 6), -5.25, gyro=(10, 20, -30)),  # len 21
        encode_frame(10, 1000, (2**31 - 1, -(2**31), 70000), wide=True, gyro=(1, 2, 3)),  # len 25
        encode_frame(11, 2**32 - 1, (-70000, 5, 6), 99.99, wide=True, gyro=(-1, -2, -3)),  # len 27
        encode_frame(12, 2000, (7, 8, 9), 20.0),  # old, with temperature
    ]
    assert [len(f) for f in frames] == [17, 24, 26, 30, 32, 19]
    d = decode_binary(b"".join(frames))
    assert d.seq.tolist() == [7, 8, 9, 10, 11, 12]
    assert d.raw.tolist() == [
        [1, -2, 3],
        [-32768, 32767, 0],
        [4, 5, 6],
        [2**31 - 1, -(2**31), 70000],
        [-70000, 5, 6],
        [7, 8, 9],
    ]
    nan = [np.nan] * 3
    np.testing.assert_array_equal(d.gyro, [nan, [-32768, 32767, 1], [10, 20, -30], [1, 2, 3], [-1, -2, -3], nan])
    np.testing.assert_array_equal(d.temp_c, [np.nan, np.nan, -5.25, np.nan, 99.99, 20.0])
    assert d.consumed == sum(map(len, frames)) and d.noise_bytes == 0 and d.bad_crc == 0


def test_old_frames_alone_decode_as_before_with_no_gyro():
    d = decode_binary(encode_frame(1, 10, (1, 2, 3)) + encode_frame(2, 20, (4, 5, 6), 21.0, wide=True))
    assert d.gyro is None and d.raw.tolist() == [[1, 2, 3], [4, 5, 6]]


def test_an_incomplete_gyro_frame_is_kept_for_the_next_read():
    frame = encode_frame(1, 10, (1, 2, 3), gyro=(4, 5, 6))
    for cut in range(len(frame)):
        d = decode_binary(frame + frame[:cut])
        assert len(d.raw) == 1 and d.consumed == len(frame), cut
        rest = decode_binary((frame + frame[:cut])[d.consumed :] + frame[cut:])
        assert rest.gyro.tolist() == [[4, 5, 6]]


def test_an_odd_length_with_another_type_byte_is_noise_not_a_frame():
    frame = bytearray(encode_frame(1, 10, (1, 2, 3), gyro=(4, 5, 6)))
    frame[3] = 0x48
    body = bytes(frame[2:-2])
    frame[-2:] = int(crc16_ccitt_false(body)).to_bytes(2, "little")  # a valid CRC: only the type is wrong
    good = encode_frame(2, 20, (7, 8, 9), gyro=(1, 1, 1))
    d = decode_binary(bytes(frame) + good)
    assert d.seq.tolist() == [2] and d.noise_bytes == len(frame) and d.bad_crc == 0


def test_noise_and_damaged_gyro_frames_never_give_a_wrong_sample():
    rng = np.random.default_rng(19)
    stream, truth = bytearray(), {}
    for seq in range(3000):
        xyz = tuple(int(v) for v in rng.integers(-32768, 32768, 3))
        gyro = tuple(int(v) for v in rng.integers(-32768, 32768, 3))
        frame = bytearray(encode_frame(seq, seq * 1000, xyz, gyro=gyro))
        r = rng.random()
        if r < 0.05:
            frame[rng.integers(2, len(frame))] ^= 1 << int(rng.integers(0, 8))  # bad CRC, length or type
        else:
            truth[seq] = xyz + gyro
        if r > 0.9:  # noise with a false sync and a plausible gyro-frame header
            stream += rng.integers(0, 256, rng.integers(1, 30), dtype=np.uint8).tobytes() + b"\xa5\x5a\x13\x47"
        stream += frame
    d = decode_binary(bytes(stream))
    got = {int(s): tuple(int(v) for v in (*a, *g)) for s, a, g in zip(d.seq, d.raw, d.gyro)}
    assert got == truth
    assert d.bad_crc >= 100


def test_ascii_gyro_columns_named_and_by_field_count():
    d = decode_ascii(b"100,1,2,3,21.5,0.5,-1,2e-1\n", ("t_us", "x", "y", "z", "temp_c", "gx", "gy", "gz"))
    assert d.raw.tolist() == [[1, 2, 3]] and d.gyro.tolist() == [[0.5, -1, 0.2]] and d.temp_c.tolist() == [21.5]
    d = decode_ascii(b"7,8,9,1,2,3\n4,5,6,-1,-2,-3\n", ("gx", "gy", "gz", "x", "y", "z"))
    assert d.raw.tolist() == [[1, 2, 3], [-1, -2, -3]] and d.gyro.tolist() == [[7, 8, 9], [4, 5, 6]]
    assert decode_ascii(b"1,2,3\n", ("x", "y", "z")).gyro is None
    from tiltlink.drivers.serial_bridge import AUTO_COLUMNS

    assert len(set(AUTO_COLUMNS.values())) == len(AUTO_COLUMNS)  # each field count names one set
    assert all(len(columns) == count for count, columns in AUTO_COLUMNS.items())
    assert AUTO_COLUMNS[6] == ("x", "y", "z", "gx", "gy", "gz")
    assert AUTO_COLUMNS[7] == ("t_us", "x", "y", "z", "gx", "gy", "gz")
    assert AUTO_COLUMNS[8] == ("t_us", "x", "y", "z", "temp_c", "gx", "gy", "gz")


def test_serial_gyro_settings_are_validated():
    with pytest.raises(ConfigError, match=r"\[sensor\].serial.columns = 'x,y,z,gx': must be empty or a comma list"):
        config_from_dict({"sensor": {"serial": {"columns": "x,y,z,gx"}}})
    with pytest.raises(ConfigError, match=r"\[sensor\].serial.gyro_scale = 0.0: must be non-zero"):
        config_from_dict({"sensor": {"serial": {"gyro_scale": 0.0}}})
    config = config_from_dict({"sensor": {"serial": {"columns": "t_us,x,y,z,gx,gy,gz", "gyro_scale": 0.5}}})
    assert config.sensor.serial.gyro_scale == 0.5
    assert SerialSettings().gyro_scale == 1 / GYRO_COUNTS_PER_RAD_S


# ----------------------------------------------------------------------------- on a pty


class _SignallingSerial(serial.Serial):
    opened = threading.Event()

    def reset_input_buffer(self) -> None:
        super().reset_input_buffer()
        type(self).opened.set()


@pytest.fixture
def pty_pair():
    pty = Pty()
    yield pty
    pty.close()


W_TRUE = np.array([0.25, -1.5, 3.0])  # rad/s


def _check_gyro(blocks, player, gyro_scale):
    samples = np.concatenate([b.accel_raw for b in blocks])
    gyro = np.concatenate([b.gyro_rad_s for b in blocks if len(b)])
    seqs = sorted(player.sent)[len(player.sent) - len(samples) :]  # ascii: the first line may be dropped
    counts = np.array([player.sent[s][1] for s in seqs], dtype=np.float64)
    gyro_counts = np.array([player.sent_gyro[s] for s in seqs], dtype=np.float64)
    np.testing.assert_array_equal(samples, counts / COUNTS_PER_G)
    np.testing.assert_array_equal(gyro, gyro_counts * gyro_scale)
    assert np.abs(gyro.mean(axis=0) / gyro_scale / GYRO_COUNTS_PER_RAD_S - W_TRUE).max() < 0.01
    assert all(b.gyro_rad_s is not None for b in blocks if len(b))


def test_binary_gyro_frames_over_a_pty_with_damage(pty_pair):
    _SignallingSerial.opened = threading.Event()
    player = BridgePlayer(
        pty_pair.master,
        np.array([0.3, -0.5, 0.81]),
        fmt="binary",
        seconds=1.5,
        damage=True,
        gyro_rad_s=W_TRUE,
        start=_SignallingSerial.opened,
    )
    settings = SerialSettings(port=pty_pair.path, format="binary", scale=1 / COUNTS_PER_G, probe_s=0.2)
    driver = SerialSensor(settings, serial_factory=lambda port, baud: _SignallingSerial(port, baud, timeout=0))
    player.start()
    with driver:
        assert driver.describe().endswith("with gyro")
        blocks = _collect(driver, player)
    assert player.dropped_bytes == 0
    _check_gyro(blocks, player, 1 / GYRO_COUNTS_PER_RAD_S)
    assert driver.lost_frames == len(player.skipped) + len(player.corrupted)


@pytest.mark.flaky(reruns=2)
@pytest.mark.parametrize(
    ("columns", "setting"),
    [
        ("x,y,z,gx,gy,gz", ""),
        ("t_us,x,y,z,gx,gy,gz", ""),
        ("t_us,x,y,z,temp_c,gx,gy,gz", ""),
        ("gx,gy,gz,t_us,x,y,z", "gx,gy,gz,t_us,x,y,z"),
    ],
)
def test_ascii_gyro_columns_over_a_pty(pty_pair, columns, setting):
    _SignallingSerial.opened = threading.Event()
    player = BridgePlayer(
        pty_pair.master,
        np.array([-0.2, 0.1, -0.97]),
        fmt="ascii",
        columns=columns,
        seconds=1.0,
        gyro_rad_s=W_TRUE,
        start=_SignallingSerial.opened,
    )
    settings = SerialSettings(
        port=pty_pair.path, format="ascii", columns=setting, scale=1 / COUNTS_PER_G, gyro_scale=2e-3, probe_s=0.2
    )
    driver = SerialSensor(settings, serial_factory=lambda port, baud: _SignallingSerial(port, baud, timeout=0))
    player.start()
    with driver:
        assert driver.describe().endswith("with gyro")
        blocks = _collect(driver, player)
    _check_gyro(blocks, player, 2e-3)
