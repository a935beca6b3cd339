"""The serial bridge's two wire formats (drivers/PROTOCOL.md): a whole read decoded in one kernel call."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tiltlink.core._kernel import ffi, lib

__all__ = [
    "AUTO_COLUMNS",
    "FRAME_LENGTHS",
    "GYRO_FRAME_TYPE",
    "SHORTEST_FRAME",
    "SYNC",
    "Decoded",
    "ascii_columns",
    "auto_columns",
    "crc16_ccitt_false",
    "decode_ascii",
    "decode_binary",
    "encode_frame",
]

SYNC = b"\xa5\x5a"
GYRO_FRAME_TYPE = 0x47  # 'G': the first payload byte of a gyro frame (whose len is odd; the old ones' even)
# payload length (the len byte) -> (axis width in bytes, temperature present, gyro present)
FRAME_LENGTHS = {
    12: (2, False, False),
    14: (2, True, False),
    18: (4, False, False),
    20: (4, True, False),
    19: (2, False, True),
    21: (2, True, True),
    25: (4, False, True),
    27: (4, True, True),
}
SEQ_MODULUS = 1 << 16
T_US_MODULUS = 1 << 32
SHORTEST_FRAME = 5 + min(FRAME_LENGTHS)  # sync (2), len, the payload, CRC (2)

# The column sets told apart by the field count (PROTOCOL.md, ascii); each count names one set.
AUTO_COLUMNS = {
    3: ("x", "y", "z"),
    4: ("t_us", "x", "y", "z"),
    5: ("t_us", "x", "y", "z", "temp_c"),
    6: ("x", "y", "z", "gx", "gy", "gz"),
    7: ("t_us", "x", "y", "z", "gx", "gy", "gz"),
    8: ("t_us", "x", "y", "z", "temp_c", "gx", "gy", "gz"),
}


@dataclass
class Decoded:
    """What one buffer held: per sample arrays, and what was thrown away."""

    raw: np.ndarray  # (N, 3) float64, before scale
    t_us: np.ndarray | None = None  # (N,) int64 device microseconds (wrapping), if sent
    seq: np.ndarray | None = None  # (N,) int64 sequence counter (wrapping), binary only
    temp_c: np.ndarray | None = None  # (N,) float64
    gyro: np.ndarray | None = None  # (N, 3) float64 raw gyro counts, before gyro_scale (NaN: a frame without)
    consumed: int = 0  # bytes of the buffer used up (the rest is an incomplete frame or line)
    bad_crc: int = 0  # binary: frames with a valid header whose CRC failed
    noise_bytes: int = 0  # binary: bytes outside any valid frame
    bad_lines: int = 0  # ascii: lines that are not a sample (wrong field count, not numbers)
    comments: list[str] = field(default_factory=list)  # ascii: '#' lines, for the log


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, xorout 0); "123456789" -> 0x29B1."""
    return int(lib.tl_crc16_ccitt_false(data, len(data)))


def encode_frame(
    seq: int,
    t_us: int,
    xyz: tuple[int, int, int],
    temp_c: float | None = None,
    wide: bool = False,
    gyro: tuple[int, int, int] | None = None,
) -> bytes:
    """One binary frame (PROTOCOL.md), as the firmware sends it; with ``gyro`` (int16 counts) a gyro frame."""
    axis = "<i" if wide else "<h"
    payload = bytearray()
    if gyro is not None:
        payload.append(GYRO_FRAME_TYPE)
    payload += int(seq % SEQ_MODULUS).to_bytes(2, "little")
    payload += int(t_us % T_US_MODULUS).to_bytes(4, "little")
    for v in xyz:
        payload += np.array(v, dtype=axis).tobytes()
    for v in gyro or ():
        payload += np.array(v, dtype="<i2").tobytes()
    if temp_c is not None:
        payload += np.array(round(temp_c * 100), dtype="<i2").tobytes()
    body = bytes([len(payload)]) + bytes(payload)
    return SYNC + body + crc16_ccitt_false(body).to_bytes(2, "little")


def decode_binary(buffer: bytes) -> Decoded:
    """Every valid frame in ``buffer``, the rest kept for the next read (binary_frames.c ``tl_parse_binary_frames``)."""
    most = len(buffer) // SHORTEST_FRAME + 1
    ints, floats = np.empty(2 * most, np.int64), np.empty(7 * most)  # seq, t_us | raw, gyro, temp_c
    counts = ffi.new("int64_t[5]")
    frames = lib.tl_parse_binary_frames(
        buffer,
        len(buffer),
        most,
        ffi.from_buffer("int64_t[]", ints),
        ffi.from_buffer("int64_t[]", ints[most:]),
        ffi.from_buffer("double[]", floats),
        ffi.from_buffer("double[]", floats[6 * most :]),
        ffi.from_buffer("double[]", floats[3 * most :]),
        counts,
    )
    if frames < 0:  # cannot happen: no more than len / 17 frames fit in the buffer
        raise RuntimeError("tl_parse_binary_frames: more frames than the buffer holds")
    return Decoded(
        raw=floats[: 3 * frames].reshape(frames, 3),
        t_us=ints[most : most + frames],
        seq=ints[:frames],
        temp_c=floats[6 * most : 6 * most + frames] if counts[3] else None,
        gyro=floats[3 * most : 3 * most + 3 * frames].reshape(frames, 3) if counts[4] else None,
        consumed=int(counts[0]),
        noise_bytes=int(counts[1]),
        bad_crc=int(counts[2]),
    )


def decode_ascii(buffer: bytes, columns: tuple[str, ...]) -> Decoded:
    """The complete lines of ``buffer`` with the given column names (decimal_text.c ``tl_parse_ascii_lines``)."""
    width = len(columns)
    max_rows = buffer.count(b"\n")
    out = Decoded(raw=np.zeros((0, 3)))
    if not max_rows:
        return out
    values = np.empty(max_rows * width)
    max_comments = buffer.count(b"#")
    spans = np.empty(2 * max_comments, np.int64) if max_comments else None
    counts = ffi.new("int64_t[3]")
    rows = lib.tl_parse_ascii_lines(
        buffer,
        len(buffer),
        width,
        columns.index("t_us") if "t_us" in columns else -1,
        ffi.from_buffer("double[]", values),
        max_rows,
        ffi.NULL if spans is None else ffi.from_buffer("int64_t[]", spans),
        max_comments,
        counts,
    )
    if rows < 0:  # cannot happen: a row or a comment is a line, a comment holds a '#'
        raise RuntimeError("tl_parse_ascii_lines: more rows or comments than the buffer holds")
    bad_lines, comments, out.consumed = counts
    out.bad_lines = bad_lines
    if comments:
        ends = spans[: 2 * comments].tolist()
        out.comments = [buffer[a:b].decode("utf-8", "replace") for a, b in zip(ends[::2], ends[1::2])]
    return ascii_columns(out, values[: rows * width].reshape(rows, width), columns)


def ascii_columns(out: Decoded, table: np.ndarray, columns: tuple[str, ...]) -> Decoded:
    """The (N, width) table of sample lines (each t_us a sample time) into ``out``'s fields, by column name."""
    if "t_us" in columns:
        out.t_us = table[:, columns.index("t_us")].astype(np.int64) % T_US_MODULUS
    x = columns.index("x")
    xyz = slice(x, x + 3) if columns[x : x + 3] == ("x", "y", "z") else [x, columns.index("y"), columns.index("z")]
    out.raw = table[:, xyz]
    if "temp_c" in columns:
        out.temp_c = table[:, columns.index("temp_c")]
    if "gx" in columns:
        out.gyro = table[:, [columns.index("gx"), columns.index("gy"), columns.index("gz")]]
    return out


def auto_columns(data: bytes) -> tuple[str, ...]:
    """The columns named by the field count of ``data``'s first sample line (PROTOCOL.md, ascii), or () if none yet."""
    for line in data.split(b"\n")[:-1]:
        width = line.count(b",") + 1
        if width in AUTO_COLUMNS:
            decoded = decode_ascii(line + b"\n", AUTO_COLUMNS[width])
            if len(decoded.raw):
                return AUTO_COLUMNS[width]
    return ()
