"""The CSV driver's decimal fast path: exactly float() of every field it takes, and None for anything else."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from tiltlink.drivers import csv_file
from tiltlink.drivers.csv_decimal import decimal_rows
from tiltlink.drivers.csv_file import CsvSensor

from tiltlink.config import CsvSettings


def _reference(raw: bytes, width: int) -> np.ndarray | None:
    """float() of every field, or None when a field is not a number or a line has another width."""
    values = []
    for line in raw.split(b"\n")[:-1]:
        fields = line.split(b",")
        if len(fields) != width:
            return None
        try:
            values.append([float(f) for f in fields])
        except ValueError:
            return None
    return np.array(values, dtype=np.float64).reshape(-1, width)


def _assert_same(got: np.ndarray | None, want: np.ndarray | None, raw: bytes) -> None:
    if want is None:
        assert got is None, raw
    else:
        assert got is not None, raw
        assert got.shape == want.shape, raw
        assert np.array_equal(got.view(np.int64), want.view(np.int64)), (raw, got, want)  # bits: -0.0 too


def _field(rng: np.random.Generator) -> str:
    kind = rng.integers(4)
    if kind == 0:  # a double as repr, %.17g or fixed text (17-digit fields take the float() branch)
        x = struct.unpack("<d", rng.bytes(8))[0]
        if not np.isfinite(x) or not 1e-12 < abs(x) < 1e15:
            x = float(rng.normal(0, 1e3))
        text = str(rng.choice(["%r", "%.17g", "%.15g", "%.6f", "%.0f", "%.9f"])) % x
        return text if "e" not in text else f"{x:.3f}"
    if kind == 1:
        return f"{rng.uniform(-3000, 3000):.{rng.integers(0, 10)}f}"
    digits = "".join(str(d) for d in rng.integers(0, 10, rng.integers(0, 19)))  # leading zeros, none, many
    if digits and rng.random() < 0.8:
        i = rng.integers(len(digits) + 1)
        digits = digits[:i] + "." + digits[i:]  # also "5." and ".5"
    return ("-" if rng.random() < 0.4 else "") + digits


def _text(rng: np.random.Generator, width: int, rows: int) -> bytes:
    return "".join(",".join(_field(rng) for _ in range(width)) + "\n" for _ in range(rows)).encode()


def test_every_field_taken_is_exactly_float_of_its_text():
    rng = np.random.default_rng(20261218)
    taken = 0
    for _ in range(2000):
        width = int(rng.integers(1, 7))
        raw = _text(rng, width, int(rng.integers(1, 12)))
        got, want = decimal_rows(raw, width), _reference(raw, width)
        _assert_same(got, want, raw)
        taken += got is not None
    assert taken > 1000  # most inputs are plain decimals


def test_one_large_chunk_of_all_field_lengths():
    rng = np.random.default_rng(3)
    fields = []
    for digits in range(1, 18):
        for m in rng.integers(0, 10**digits, 600, dtype=np.int64).tolist():
            text = str(m).rjust(digits, "0")
            k = int(rng.integers(digits + 1))
            fields.append(("-" if rng.random() < 0.5 else "") + text[: digits - k] + "." + text[digits - k :])
    fields = fields[: len(fields) // 4 * 4]
    raw = "".join(",".join(fields[i : i + 4]) + "\n" for i in range(0, len(fields), 4)).encode()
    _assert_same(decimal_rows(raw, 4), _reference(raw, 4), raw)


@pytest.mark.parametrize(
    "text",
    [
        "1.2.3,0",
        "--1,0",
        "1-2,0",
        "-,0",
        ".,0",
        "-.,0",
        ",0",
        "0,",
        "1e5,0",
        "+1,0",
        " 1,0",
        "1 ,0",
        "1_0,0",
        "nan,0",
        "inf,0",
        "1,0,0",
        "1",
        "1,0\n\n2,0",
        "1,0\r\n2,0",
        '"1",0',
        "12.34.56,0",  # two '.' in the eight bytes before a field's end
        "1234.5678.123456,0",  # one in each of a field's two words
        "1234567890123456789.5.1,0",  # in a field too long for the two words (float() refuses it)
        "\u0661,0",  # float() reads Arabic-Indic digits; this path leaves them to the general one
    ],
)
def test_anything_but_plain_decimals_is_left_to_the_general_path(text):
    raw = (text + "\n").encode()
    assert decimal_rows(raw, 2) is None


def test_damaged_inputs_are_taken_exactly_when_float_takes_every_field():
    rng = np.random.default_rng(11)
    alphabet = b"0123456789.-,\n"
    for _ in range(3000):
        width = int(rng.integers(1, 6))
        raw = bytearray(_text(rng, width, int(rng.integers(1, 8))))
        for _ in range(int(rng.integers(0, 3))):
            if not raw:
                break
            at = int(rng.integers(len(raw)))
            byte = alphabet[int(rng.integers(len(alphabet)))]
            op = rng.integers(3)
            if op == 0:
                raw[at] = byte
            elif op == 1:
                raw.insert(at, byte)
            else:
                del raw[at]
        raw = bytes(raw) if bytes(raw).endswith(b"\n") else bytes(raw) + b"\n"
        _assert_same(decimal_rows(raw, width), _reference(raw, width), raw)


def test_csv_driver_reads_long_and_negative_fields_as_float_does(tmp_path, monkeypatch):
    taken = []

    def counted(raw: bytes, width: int) -> np.ndarray | None:
        taken.append(decimal_rows(raw, width))
        return taken[-1]

    monkeypatch.setattr(csv_file, "decimal_rows", counted)
    rng = np.random.default_rng(7)
    n = 120_000  # several chunks
    t = np.arange(n) / 400.0
    values = rng.normal(0, 2.0, (n, 3))
    values[np.abs(values) < 1e-3] = 0.5  # repr would write 1e-05 (an exponent: the general path)
    rows = [f"{ti!r},{x!r},{-abs(y):.6f},{z:.3f}\n" for ti, (x, y, z) in zip(t.tolist(), values.tolist())]
    path = tmp_path / "in.csv"
    path.write_text("time_s,x,y,z\n" + "".join(rows), encoding="utf-8")
    sensor = CsvSensor(CsvSettings(path=str(path)), realtime=False)
    blocks = []
    with sensor:
        while not sensor.exhausted:
            blocks.append(sensor.read(0.0))
    want = np.array([[float(f) for f in r.split(",")] for r in rows])
    got = np.concatenate([b.accel_raw for b in blocks])
    assert np.array_equal(got.view(np.int64), want[:, 1:].view(np.int64))
    np.testing.assert_array_equal(np.concatenate([b.t_mono_ns for b in blocks]), np.round(want[:, 0] * 1e9))
    assert len(taken) > 2 and all(x is not None for x in taken)  # every chunk by the fast path


def test_long_fields_and_halfway_cases_are_exactly_float_of_their_text():
    rng = np.random.default_rng(29)
    fields = [
        "9007199254740993",  # 2**53 + 1: halfway between two doubles (to even)
        "9007199254740995",
        "18446744073709551616",  # 2**64: past the 19 digits a 64-bit word holds
        "99999999999999999999.5",
        "0.1000000000000000055511151231257827021181583404541015625",  # 0.1's exact value
        "0." + "0" * 323 + "24703282292062328",  # just over half the smallest subnormal: rounds up to it
    ]
    for digits in (20, 25, 40, 120, 399):
        for _ in range(40):
            text = "".join(str(d) for d in rng.integers(0, 10, digits))
            k = int(rng.integers(digits + 1))
            fields.append(("-" if rng.random() < 0.5 else "") + text[:k] + "." + text[k:])
    raw = "".join(f"{f},{f[::-1].strip('.-') or '0'}\n" for f in fields).encode()
    _assert_same(decimal_rows(raw, 2), _reference(raw, 2), raw)
    assert decimal_rows(b"1" * 401 + b",0\n", 2) is None  # longer than the kernel takes: the general path
