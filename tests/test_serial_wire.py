"""The kernel's serial parsers (binary_frames.c, decimal_text.c) against the numpy / plain-Python reference
(tests/reference/serial_wire.py):
random streams with noise, cut frames or lines, bad CRCs and damage, fed in random splits as the driver feeds
them; every field bit for bit and the same counts."""

from __future__ import annotations

from collections import Counter

import numpy as np
from reference import serial_wire as reference
from tiltlink.drivers.serial_wire import SYNC, Decoded, crc16_ccitt_false, decode_ascii, decode_binary, encode_frame

_FIELDS = ("raw", "t_us", "seq", "temp_c", "gyro")
_COUNTS = ("consumed", "bad_crc", "noise_bytes", "bad_lines", "comments")


def assert_same(got: Decoded, want: Decoded, context: bytes) -> None:
    for name in _FIELDS:
        a, b = getattr(got, name), getattr(want, name)
        assert (a is None) == (b is None), (name, context.hex())
        if a is not None:
            assert a.shape == b.shape and a.dtype == b.dtype, (name, a.shape, b.shape, a.dtype, b.dtype)
            # bit for bit: the same bytes (NaN payloads and the sign of zero included)
            assert np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes(), (name, context.hex())
    for name in _COUNTS:
        assert getattr(got, name) == getattr(want, name), (name, getattr(got, name), getattr(want, name), context)


def _frames(rng: np.random.Generator, n: int) -> list[bytes]:
    frames = []
    for i in range(n):
        kind = int(rng.integers(8))
        xyz = [int(v) for v in rng.integers(-30000, 30000, 3)]
        if rng.random() < 0.05:  # the sync pattern inside a payload
            xyz[0] = 0x5AA5
        gyro = tuple(int(v) for v in rng.integers(-30000, 30000, 3)) if kind & 1 else None
        temp = float(rng.integers(-4000, 9000)) / 100 if kind & 2 else None
        frames.append(encode_frame(i, int(rng.integers(0, 2**32)), tuple(xyz), temp, wide=bool(kind & 4), gyro=gyro))
    return frames


def _damage(rng: np.random.Generator, data: bytes, ops: int, alphabet: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(ops):
        if not out:
            break
        at, choice = int(rng.integers(len(out))), int(rng.integers(5))
        if choice == 0:  # a flipped bit: a bad CRC, or a broken length or sync
            out[at] ^= 1 << int(rng.integers(8))
        elif choice == 1:  # a dropped run of bytes: a cut frame or line
            del out[at : at + int(rng.integers(1, 20))]
        elif choice == 2:  # noise put in
            out[at:at] = rng.integers(0, 256, int(rng.integers(1, 30)), dtype=np.uint8).tobytes()
        elif choice == 3:  # bytes of the format's own (sync patterns and lengths; digits, commas, line ends)
            out[at:at] = bytes(alphabet[int(k)] for k in rng.integers(len(alphabet), size=int(rng.integers(1, 6))))
        else:
            out[at : at + 2] = SYNC if alphabet[0] == 0xA5 else b"\n#"
    return bytes(out)


def _feed(decode, want, data: bytes, cuts: list[int], totals: Counter, *args) -> None:
    """``decode`` (the kernel's) and ``want`` (the reference) in pieces, each after the rest the last one kept."""
    carry = b""
    for start, stop in zip([0, *cuts], [*cuts, len(data)]):
        buffer = carry + data[start:stop]
        got = decode(buffer, *args)
        assert_same(got, want(buffer, *args), buffer)
        carry = buffer[got.consumed :]
        totals.update(
            samples=len(got.raw),
            bad_crc=got.bad_crc,
            noise_bytes=got.noise_bytes,
            bad_lines=got.bad_lines,
            comments=len(got.comments),
            kept=len(carry) > 0,
            nonfinite=int(np.sum(~np.isfinite(got.raw))),
        )


def test_crc_is_the_documented_crc16_ccitt_false():
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    rng = np.random.default_rng(5)
    for n in (0, 1, 2, 13, 26, 100):
        data = rng.integers(0, 256, n, dtype=np.uint8)
        assert crc16_ccitt_false(data.tobytes()) == int(reference.crc16_ccitt_false(data[None, :])[0])


def test_binary_kernel_equals_the_reference_on_damaged_streams_in_random_splits():
    rng = np.random.default_rng(21)
    stream = b"".join(_frames(rng, 4000))
    totals: Counter = Counter()
    for _ in range(500):
        start = int(rng.integers(len(stream) - 600))
        start = stream.find(SYNC, start) if rng.random() < 0.7 else start
        piece = stream[start : start + int(rng.integers(0, 600))]
        damaged = _damage(rng, piece, int(rng.integers(0, 8)), b"\xa5\x5a\x0c\x0e\x12\x14\x13\x15\x19\x1b\x47")
        cuts = sorted(int(c) for c in rng.integers(0, len(damaged) + 1, int(rng.integers(0, 5))))
        _feed(decode_binary, reference.decode_binary, damaged, cuts, totals)
    assert min(totals[k] for k in ("samples", "bad_crc", "noise_bytes", "kept")) > 50, totals


def test_binary_kernel_equals_the_reference_on_overlapping_and_dense_candidates():
    """Valid frames inside others' payloads and tails, runs of sync patterns, lone bytes: the corner cases."""
    rng = np.random.default_rng(8)
    frames = _frames(rng, 8)
    inner = encode_frame(7, 700, (1, 2, 3))
    body = bytes([27]) + b"G" + inner + bytes(26 - len(inner))
    outer = SYNC + body + crc16_ccitt_false(body).to_bytes(2, "little")
    buffers = [
        b"",
        b"\xa5",
        b"\x00",
        b"\xa5\x5a",
        b"\xa5\x5a\x0c",
        b"\xa5\x5a\x13",
        b"\xa5\x5a\x13\x47",
        b"\xa5\x5a\x13\x00",
        b"\xa5\x5a\x0c" * 40,
        b"\xa5\x5a\x0c" * 40 + frames[0],
        frames[0] + outer + frames[1],
        frames[0] + outer[:25],
        frames[0] + outer[:25] + frames[2][:5],
        frames[0][:-1] + frames[1],
        SYNC * 30 + frames[3] + b"\xa5",
    ]
    totals: Counter = Counter()
    for buffer in buffers:
        for cut in range(len(buffer) + 1):
            _feed(decode_binary, reference.decode_binary, buffer, [cut], totals)
    assert min(totals[k] for k in ("samples", "bad_crc", "noise_bytes", "kept")) > 0, totals


def _ascii_lines(rng: np.random.Generator, columns: tuple[str, ...], n: int) -> bytes:
    lines, t_us = [], int(rng.integers(2**32))
    forms = [
        lambda: str(int(rng.integers(-2048, 2048))),
        lambda: repr(float(np.round(rng.normal(), 4))),
        lambda: f"{rng.normal():.3e}",
        lambda: f" {int(rng.integers(0, 1024))}\t",
        lambda: ["nan", "-inf", "Infinity", "+NaN", "1e999", "-0", ".5", "5.", "1E-400"][int(rng.integers(9))],
        lambda: "9" * int(rng.integers(15, 450)) + "." + "1" * int(rng.integers(0, 30)),
    ]
    for _ in range(n):
        if rng.random() < 0.05:
            lines.append(b"  # bridge v1, 1000 Hz\r\n")
            continue
        fields = []
        for c in columns:
            if c == "t_us":  # now and then not a sample time: negative, fractional, non-finite, 2^53
                odd = ["-5", "1.5", "nan", "9007199254740992", "-0", "4e3"][int(rng.integers(6))]
                fields.append(odd if rng.random() < 0.05 else str(t_us))
                t_us += 1000
            else:
                fields.append(forms[int(rng.integers(len(forms)))]() if rng.random() < 0.3 else forms[0]())
        lines.append(",".join(fields).encode() + (b"\r\n" if rng.random() < 0.1 else b"\n"))
    return b"".join(lines)


def test_ascii_kernel_equals_the_reference_on_damaged_streams_in_random_splits():
    rng = np.random.default_rng(22)
    column_sets = [
        ("x", "y", "z"),
        ("t_us", "x", "y", "z"),
        ("t_us", "x", "y", "z", "temp_c"),
        ("gx", "gy", "gz", "x", "y", "z"),
    ]
    totals: Counter = Counter()
    for trial in range(600):
        columns = column_sets[trial % len(column_sets)]
        data = _ascii_lines(rng, columns, int(rng.integers(0, 25)))
        damaged = _damage(rng, data, int(rng.integers(0, 6)), b"0123456789,.-+eE\n\r\t #naif")
        cuts = sorted(int(c) for c in rng.integers(0, len(damaged) + 1, int(rng.integers(0, 4))))
        _feed(decode_ascii, reference.decode_ascii, damaged, cuts, totals, columns)
    assert min(totals[k] for k in ("samples", "bad_lines", "comments", "kept", "nonfinite")) > 50, totals


def test_the_kernel_call_alone_takes_noise_bad_crcs_and_a_cut_frame():
    """One C call does the whole job on a damaged read (no second path to fall back to)."""
    from tiltlink.core._kernel import ffi, lib

    good = [encode_frame(i, 1000 * i, (i, -i, 4096)) for i in range(3)]
    bad = bytearray(encode_frame(9, 9000, (1, 2, 3)))
    bad[9] ^= 0x01  # a payload bit: the CRC fails
    buffer = b"\x00\xa5\x13" + good[0] + bytes(bad) + good[1] + b"junk" + good[2][:7]
    seq, t_us, floats = np.empty(8, np.int64), np.empty(8, np.int64), np.empty(56)
    counts = ffi.new("int64_t[5]")
    frames = lib.tl_parse_binary_frames(
        buffer,
        len(buffer),
        8,
        ffi.from_buffer("int64_t[]", seq),
        ffi.from_buffer("int64_t[]", t_us),
        ffi.from_buffer("double[]", floats[:24]),
        ffi.from_buffer("double[]", floats[48:]),
        ffi.from_buffer("double[]", floats[24:48]),
        counts,
    )
    assert frames == 2 and seq[:2].tolist() == [0, 1]
    consumed = len(buffer) - 7
    assert list(counts) == [consumed, consumed - 2 * len(good[0]), 1, 0, 0]

    lines = b"# v1\n1,2,3\n 4 ,\t5e1,nan\r\n1,2\n\n7,8,"
    values, spans, counts = np.empty(12), np.empty(2, np.int64), ffi.new("int64_t[3]")
    rows = lib.tl_parse_ascii_lines(
        lines, len(lines), 3, -1, ffi.from_buffer("double[]", values), 4, ffi.from_buffer("int64_t[]", spans), 1, counts
    )
    assert rows == 2 and values[:5].tolist() == [1, 2, 3, 4, 50] and np.isnan(values[5])
    assert list(counts) == [1, 1, len(lines) - 4] and lines[spans[0] : spans[1]] == b"# v1"
