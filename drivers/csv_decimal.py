"""The CSV driver's fast path: plain decimal fields to float64 in one kernel call, each exactly ``float()``."""

from __future__ import annotations

import numpy as np
from tiltlink.core._kernel import ffi, lib

_DECIMAL_BYTES = b"0123456789.,\n-"  # the only bytes of a chunk it takes; anything else goes to the general path


def decimal_rows(raw: bytes, width: int) -> np.ndarray | None:
    """The fields of ``raw`` (complete lines) as (rows, width) float64, each exactly ``float()`` of its text.

    None unless every line has ``width`` fields and every field is a plain decimal: an optional
    leading '-', digits with at most one '.', at least one digit (no spaces, exponents, '+', CR).
    decimal_text.c ``tl_parse_decimal_lines`` reads them.
    """
    if not raw or raw.translate(None, _DECIMAL_BYTES):
        return None
    rows = raw.count(b"\n")
    values = np.empty((rows, width))
    if lib.tl_parse_decimal_lines(raw, len(raw), width, ffi.from_buffer("double[]", values), rows) != rows:
        return None
    return values


__all__ = [
    "decimal_rows",
]
