"""The CSV driver's decimal fast path: plain decimal fields to float64, each exactly ``float()`` of its text."""

from __future__ import annotations

import numpy as np

# Fields that are '-'? digits with at most one '.', read 8 bytes at a time.
_DECIMAL_BYTES = b"0123456789.,\n-"  # the only bytes of a chunk it takes; anything else goes to the general path
_DECIMAL_EXACT_DIGITS = 15  # up to this many digits M < 2**53, so M / 10**k is exactly float(text)
_ALL_BYTES = (1 << 64) - 1
_KEEP_LAST = np.array([0] + [_ALL_BYTES ^ ((1 << (8 * (8 - n))) - 1) for n in range(1, 9)], np.uint64)  # last n bytes
# Indexed by the '.''s slot: 0 without one, 1 + k for k digits after it (k <= 15).
_DOT_READ = np.array([0] + [14 * 10**k for k in range(16)], np.uint64)  # a '.' read as the digit 14
_DOT_SCALE = np.array([10**16] + [10**k for k in range(16)], np.uint64)  # 10**16: no field reaches it
_POW10 = np.array([1.0] + [float(10**k) for k in range(16)])  # exact: 10**k < 2**53
_WORD_PAD = 16  # bytes before the text, so every field's two words start inside the buffer


def decimal_rows(raw: bytes, width: int) -> np.ndarray | None:
    """The fields of ``raw`` (complete lines) as (rows, width) float64, each exactly ``float()`` of its text.

    None unless every line has ``width`` fields and every field is a plain decimal: an optional
    leading '-', digits with at most one '.', at least one digit (no spaces, exponents, signs
    elsewhere). Fields are read from the eight bytes before their end as one 64-bit word (two for a
    field longer than eight bytes) and their digits combined a word at a time. A field of at most
    15 digits is an integer M < 2**53 over 10**k (k <= 15), both exact doubles, so the one correctly
    rounded division M / 10**k is the double nearest the decimal, as float() gives (Clinger's fast
    path); a longer field goes through float() itself.
    """
    if not raw or raw.translate(None, _DECIMAL_BYTES):
        return None
    buf = b"0" * _WORD_PAD + raw
    text = np.frombuffer(buf, np.uint8)
    end = np.flatnonzero(text < 45)  # ',' and '\n' (every other byte left is '-', '.' or a digit)
    newline = text[end] == 10
    rows = np.count_nonzero(newline)
    if len(end) != rows * width or not newline[width - 1 :: width].all():
        return None
    start = np.empty_like(end)
    start[0] = _WORD_PAD
    start[1:] = end[:-1] + 1
    negative = text[start] == 45
    if np.count_nonzero(negative) != np.count_nonzero(text == 45):  # a '-' anywhere but first in its field
        return None
    length = end - start - negative  # digits and '.'
    words = np.ndarray((len(buf) - 7,), np.dtype("<u8"), buf, 0, (1,))  # words[i]: bytes i..i+7, first lowest
    value = words[end - 8] & _KEEP_LAST[np.minimum(length, 8)]
    dot = _dot_slot(value)
    _digits8(value)
    over8 = np.flatnonzero(length > 8)
    if len(over8):
        high = words[end[over8] - 16] & _KEEP_LAST[np.minimum(length[over8] - 8, 8)]
        high_dot = _dot_slot(high)
        dot[over8] = np.where(high_dot > 0, high_dot + 8, dot[over8])
        value[over8] += _digits8(high) * 100000000
    has_dot = dot > 0
    digits = length - has_dot
    long = np.flatnonzero((length > 16) | (digits > _DECIMAL_EXACT_DIGITS))
    dots = np.count_nonzero(text == 46)
    if len(long):
        spans = list(zip(start[long].tolist(), end[long].tolist()))
        dots -= sum(buf.count(b".", s, e) for s, e in spans)
        try:
            long_values = [float(buf[s:e]) for s, e in spans]
        except ValueError:
            return None
        has_dot[long] = False
        dot[long] = 0
        digits[long] = 1
    if np.count_nonzero(has_dot) != dots or not digits.all():  # a second '.' in a field, or no digit
        return None
    # The '.' was read as a digit 14 k places from the end: take it out, then close the gap it leaves.
    value -= _DOT_READ[dot]
    above, below = np.divmod(value, _DOT_SCALE[dot])  # above: the digits before the '.' and a 0 in its place
    above //= 10
    above *= _DOT_SCALE[dot]
    above += below
    out = above.astype(np.float64)
    out /= _POW10[dot]
    np.negative(out, out=out, where=negative)
    if len(long):
        out[long] = long_values
    return out.reshape(rows, width)


def _dot_slot(word: np.ndarray) -> np.ndarray:
    """Per word: 1 + the number of bytes after its '.' (1-8), 0 with none. Needs its bytes to be digits, '.' or 0.

    A digit (0x30-0x39) has bits 0x20 and 0x10, a '.' (0x2E) only 0x20, a 0 neither. The '.''s bit
    as a double has the exponent 1023 + 8j + 5 for byte j (0 is the first), so exponent >> 3 is 128 + j.
    """
    bit = word & ~(word << 1) & 0x2020202020202020
    slot = (bit.astype(np.float64).view(np.int64) >> 55).astype(np.intp)  # 128 + j, 0 for none
    return np.where(slot > 0, 136 - slot, 0)


def _digits8(word: np.ndarray) -> np.ndarray:
    """In place: eight bytes (first lowest; digits as ASCII or 0) -> the decimal number they spell."""
    word &= 0x0F0F0F0F0F0F0F0F
    word *= 2561  # 10 * 256 + 1: byte pairs -> 2 digits
    word >>= 8
    word &= 0x00FF00FF00FF00FF
    word *= 6553601  # 100 * 65536 + 1: pairs of pairs -> 4 digits
    word >>= 16
    word &= 0x0000FFFF0000FFFF
    word *= 42949672960001  # 10000 * 2**32 + 1 -> 8 digits
    word >>= 32
    return word
