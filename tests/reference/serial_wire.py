"""The serial bridge's two wire formats (drivers/PROTOCOL.md) decoded in numpy and plain Python: the test
reference for the kernel's parsers (binary_frames.c ``tl_parse_binary_frames``, decimal_text.c
``tl_parse_ascii_lines``).

``decode_binary`` searches every sync candidate at once (length check, CRC, field extraction
vectorised over the frames); ``decode_ascii`` goes line by line against the grammar's regular
expression and ``float()``. Both return the runtime's ``Decoded``, so a test compares field by field.
"""

from __future__ import annotations

import re

import numpy as np
from tiltlink.drivers.serial_wire import FRAME_LENGTHS, GYRO_FRAME_TYPE, Decoded, ascii_columns


def _crc_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint16)
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table[byte] = crc & 0xFFFF
    return table


_CRC_TABLE = _crc_table()
_KNOWN_LENGTH = np.isin(np.arange(256), list(FRAME_LENGTHS))  # len byte -> a frame length
_GYRO_LENGTH = np.isin(np.arange(256), [n for n, (_, _, gyro) in FRAME_LENGTHS.items() if gyro])


def crc16_ccitt_false(rows: np.ndarray) -> np.ndarray:
    """CRC-16/CCITT-FALSE of each row of a (K, L) uint8 array, table-driven a byte at a time."""
    crc = np.full(rows.shape[0], 0xFFFF, dtype=np.uint16)
    for column in range(rows.shape[1]):
        crc = (crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ rows[:, column]) & 0xFF]
    return crc


def decode_binary(buffer: bytes) -> Decoded:
    """Every valid frame in ``buffer``, the rest kept for the next read, noise and bad CRCs counted."""
    arr = np.frombuffer(buffer, dtype=np.uint8)
    n = arr.size
    empty = Decoded(raw=np.zeros((0, 3)), t_us=np.zeros(0, np.int64), seq=np.zeros(0, np.int64))
    if n < 2:
        empty.consumed = 0 if n and arr[-1] == 0xA5 else n
        empty.noise_bytes = empty.consumed  # a lone byte that cannot start a frame is noise too
        return empty
    cand = np.flatnonzero((arr[:-1] == 0xA5) & (arr[1:] == 0x5A))
    has_len = cand + 2 < n
    lengths = np.where(has_len, arr[np.minimum(cand + 2, n - 1)], 0).astype(np.int64)
    # A gyro frame's length is known only with its type byte (an odd len with another type: a false sync).
    has_type = cand + 3 < n
    type_ok = ~has_type | (arr[np.minimum(cand + 3, n - 1)] == GYRO_FRAME_TYPE)
    known = _KNOWN_LENGTH[lengths] & (~_GYRO_LENGTH[lengths] | type_ok)
    size = 5 + lengths
    complete = has_len & known & (cand + size <= n)
    starts, ends, parts = [], [], []
    bad_crc_positions = []
    for length, (width, has_temp, has_gyro) in FRAME_LENGTHS.items():
        pos = cand[complete & (lengths == length)]
        if pos.size == 0:
            continue
        body = arr[pos[:, None] + np.arange(2, 3 + length)]  # len byte + payload, (K, length + 1)
        received = arr[pos + 3 + length].astype(np.uint16) | (arr[pos + 4 + length].astype(np.uint16) << 8)
        ok = crc16_ccitt_false(body) == received
        bad_crc_positions.append(np.stack([pos[~ok], pos[~ok] + 5 + length]))
        pos, body = pos[ok], body[ok]
        if pos.size == 0:
            continue
        payload = np.ascontiguousarray(body[:, 2:] if has_gyro else body[:, 1:])  # after the type byte
        seq = payload[:, 0:2].copy().view("<u2")[:, 0].astype(np.int64)
        t_us = payload[:, 2:6].copy().view("<u4")[:, 0].astype(np.int64)
        end_axes = 6 + 3 * width
        axes = payload[:, 6:end_axes].copy().view("<i2" if width == 2 else "<i4").astype(np.float64)
        if has_gyro:
            rates = payload[:, end_axes : end_axes + 6].copy().view("<i2").astype(np.float64)
            end_axes += 6
        else:
            rates = np.full((pos.size, 3), np.nan)
        temp = (
            payload[:, end_axes : end_axes + 2].copy().view("<i2")[:, 0] / 100.0
            if has_temp
            else np.full(pos.size, np.nan)
        )
        starts.append(pos)
        ends.append(pos + 5 + length)
        parts.append((seq, t_us, axes, temp, np.full(pos.size, has_temp), rates, np.full(pos.size, has_gyro)))
    if starts:
        start = np.concatenate(starts)
        order = np.argsort(start, kind="stable")
        start = start[order]
        end = np.concatenate(ends)[order]
        seq, t_us, axes, temp, has_temp, rates, has_gyro = (
            np.concatenate([p[i] for p in parts])[order] for i in range(7)
        )
        # Frames never overlap; a frame starting inside an earlier valid one is a false sync.
        previous_end = np.maximum.accumulate(np.concatenate([[-1], end[:-1]]))
        keep = start >= previous_end
        start, end, seq, t_us, axes, temp, has_temp, rates, has_gyro = (
            a[keep] for a in (start, end, seq, t_us, axes, temp, has_temp, rates, has_gyro)
        )
    else:
        start = end = seq = t_us = np.zeros(0, np.int64)
        axes, temp, has_temp, rates, has_gyro = (
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros(0, bool),
            np.zeros((0, 3)),
            np.zeros(0, bool),
        )
    last_end = int(end[-1]) if end.size else 0
    # Keep an incomplete frame at the end for the next read.
    pending = cand[(cand >= last_end) & ~complete & (~has_len | known)]
    if pending.size:
        consumed = int(pending[0])
    else:
        consumed = n - 1 if arr[-1] == 0xA5 and n - 1 >= last_end else n
    bad, bad_end = np.concatenate(bad_crc_positions, axis=1) if bad_crc_positions else np.zeros((2, 0), np.int64)
    if bad.size and start.size:  # a candidate overlapping a valid frame is a false sync (noise), not a bad frame
        j = np.searchsorted(start, bad_end, side="left") - 1
        overlaps = (j >= 0) & (end[np.maximum(j, 0)] > bad)
        bad, bad_end = bad[~overlaps], bad_end[~overlaps]
    # A damaged candidate reaching into the kept tail may yet overlap a frame completed by the next
    # read: it is kept too and judged then. Candidates in the kept tail are counted with that read.
    while bad.size:
        waiting = (bad < consumed) & (bad_end > consumed)
        if not waiting.any():
            break
        consumed = int(bad[waiting].min())
    bad = bad[bad < consumed]
    return Decoded(
        raw=axes,
        t_us=t_us,
        seq=seq,
        temp_c=temp if has_temp.any() else None,
        gyro=rates if has_gyro.any() else None,
        consumed=consumed,
        bad_crc=int(bad.size),
        noise_bytes=consumed - int(np.sum(end - start)),
    )


# One ascii field (PROTOCOL.md): a decimal integer or fraction, or nan/inf as printf writes a failed
# reading (the pipeline rejects it as non-finite), with spaces or tabs around it.
NUMBER = re.compile(rb"[ \t]*[+-]?(\d+\.?\d*([eE][+-]?\d+)?|\.\d+([eE][+-]?\d+)?|nan|inf|infinity)[ \t]*", re.I)


def decode_ascii(buffer: bytes, columns: tuple[str, ...]) -> Decoded:
    """The complete lines of ``buffer`` with the given column names, line by line."""
    cut = buffer.rfind(b"\n") + 1
    width = len(columns)
    out = Decoded(raw=np.zeros((0, 3)), consumed=cut)
    rows = []
    for line in buffer[:cut].split(b"\n")[:-1]:
        text = line.strip(b" \t\r")
        if text.startswith(b"#"):
            out.comments.append(text.decode("utf-8", "replace"))
            continue
        if not text:
            continue
        fields = text.split(b",")
        if len(fields) == width and all(NUMBER.fullmatch(f) for f in fields):
            rows.append([float(f) for f in fields])
        else:
            out.bad_lines += 1
    if not cut:
        return out
    table = np.array(rows, dtype=np.float64).reshape(-1, width)
    if "t_us" in columns:  # a line whose t_us is not a sample time is bad
        t = table[:, columns.index("t_us")]
        sample_time = (t >= 0) & (t < 2.0**53) & (t == np.floor(t))  # an exact integer (not NaN or inf)
        out.bad_lines += int(np.sum(~sample_time))
        table = table[sample_time]
    return ascii_columns(out, table, columns)
