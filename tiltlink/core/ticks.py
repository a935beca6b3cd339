"""The kernel's tick rows (kernel.h TL_TICK_*, the reason codes) as a TickBatch: views of its buffers, no copies."""

from __future__ import annotations

import functools

import numpy as np

from tiltlink.core._kernel import lib
from tiltlink.samples import REASON_VALID, REASONS, TickBatch

# The kernel's reason codes (kernel.h TL_VALID, TL_NONFINITE, ...) are indexes of this array.
REASON_OF_CODE = np.array([REASON_VALID, *REASONS], dtype=object)
assert len(REASON_OF_CODE) == lib.TL_REASONS


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


@functools.lru_cache(maxsize=512)
def _flags(codes: bytes) -> tuple[np.ndarray, np.ndarray]:
    """valid (K,) and reason (K,) of a few ticks' reason codes (int8 bytes): shared, read-only."""
    code = np.frombuffer(codes, dtype=np.int8)
    return _read_only(code == _VALID), _read_only(REASON_OF_CODE[code])


_SHARED_FLAGS_MAX = 4  # batches of up to this many ticks (a read holds one or two) share their flags


def tick_batch(
    tick_t: np.ndarray, tick_code: np.ndarray, tick_float: np.ndarray, tick_motion: np.ndarray, k: int
) -> TickBatch:
    """The first ``k`` ticks the kernel wrote: times (K,), reason codes (K,), rows (K, TL_TICK_FLOATS), motion (K,)."""
    if k < tick_t.shape[0]:  # fewer than the kernel's bound (which it usually is): its first k
        tick_t, tick_code, tick_float, tick_motion = tick_t[:k], tick_code[:k], tick_float[:k], tick_motion[:k]
    if k <= _SHARED_FLAGS_MAX:
        valid, reason = _flags(tick_code.tobytes())
    else:
        valid, reason = tick_code == _VALID, REASON_OF_CODE[tick_code]
    v = tick_float
    columns = v.T  # column j of the rows is row j of this view
    return TickBatch(
        t_mono_ns=tick_t,
        m_tilt=v[:, _M : _M + 3],
        pitch_deg=columns[_PITCH_DEG],
        roll_deg=columns[_ROLL_DEG],
        mav_roll_rad=columns[_MAV_ROLL],
        mav_pitch_rad=columns[_MAV_PITCH],
        quaternion=v[:, _QUAT : _QUAT + 4],
        rate_frd_rad_s=v[:, _RATE : _RATE + 3],
        norm=columns[_NORM],
        valid=valid,
        reason=reason,
        motion_deg=tick_motion,
    )


# kernel.h's row layout, looked up once (a cffi lib attribute is a dictionary lookup and a call)
_VALID, _M, _QUAT, _RATE, _NORM = lib.TL_VALID, lib.TL_TICK_M, lib.TL_TICK_QUAT, lib.TL_TICK_RATE, lib.TL_TICK_NORM
_PITCH_DEG, _ROLL_DEG = lib.TL_TICK_PITCH_DEG, lib.TL_TICK_ROLL_DEG
_MAV_ROLL, _MAV_PITCH = lib.TL_TICK_MAV_ROLL, lib.TL_TICK_MAV_PITCH


def empty_ticks() -> TickBatch:
    """No ticks (one shared, read-only batch)."""
    return _EMPTY


def _no_ticks() -> TickBatch:
    z = _read_only(np.zeros(0))
    return TickBatch(
        t_mono_ns=_read_only(np.zeros(0, dtype=np.int64)),
        m_tilt=_read_only(np.zeros((0, 3))),
        pitch_deg=z,
        roll_deg=z,
        mav_roll_rad=z,
        mav_pitch_rad=z,
        quaternion=_read_only(np.zeros((0, 4))),
        rate_frd_rad_s=_read_only(np.zeros((0, 3))),
        norm=z,
        valid=_read_only(np.zeros(0, dtype=bool)),
        reason=_read_only(np.zeros(0, dtype=object)),
        motion_deg=z,
    )


_EMPTY = _no_ticks()


__all__ = [
    "REASON_OF_CODE",
    "empty_ticks",
    "tick_batch",
]
