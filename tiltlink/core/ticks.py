"""The kernel's tick rows (kernel.h TL_TICK_*, the reason codes) as a TickBatch: views of its buffers, no copies."""

from __future__ import annotations

import numpy as np

from tiltlink.core._kernel import lib
from tiltlink.samples import REASON_VALID, REASONS, TickBatch

# The kernel's reason codes (kernel.h TL_VALID, TL_NONFINITE, ...) are indexes of this array.
REASON_OF_CODE = np.array([REASON_VALID, *REASONS], dtype=object)
assert len(REASON_OF_CODE) == lib.TL_REASONS


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


# One-tick batches (a read per output tick) share these
_ONE_VALID = {flag: _read_only(np.array([flag])) for flag in (False, True)}
_ONE_REASON = [_read_only(REASON_OF_CODE[code : code + 1].copy()) for code in range(len(REASON_OF_CODE))]


def tick_batch(
    tick_t: np.ndarray, tick_code: np.ndarray, tick_float: np.ndarray, tick_motion: np.ndarray, k: int
) -> TickBatch:
    """The first ``k`` ticks the kernel wrote: times (K,), reason codes (K,), rows (K, TL_TICK_FLOATS), motion (K,)."""
    if k == 1:
        code = int(tick_code[0])
        valid, reason = _ONE_VALID[code == lib.TL_VALID], _ONE_REASON[code]
    else:
        codes = tick_code[:k]
        valid, reason = codes == lib.TL_VALID, REASON_OF_CODE[codes]
    v = tick_float[:k]
    return TickBatch(
        t_mono_ns=tick_t[:k],
        m_tilt=v[:, lib.TL_TICK_M : lib.TL_TICK_M + 3],
        pitch_deg=v[:, lib.TL_TICK_PITCH_DEG],
        roll_deg=v[:, lib.TL_TICK_ROLL_DEG],
        mav_roll_rad=v[:, lib.TL_TICK_MAV_ROLL],
        mav_pitch_rad=v[:, lib.TL_TICK_MAV_PITCH],
        quaternion=v[:, lib.TL_TICK_QUAT : lib.TL_TICK_QUAT + 4],
        rate_frd_rad_s=v[:, lib.TL_TICK_RATE : lib.TL_TICK_RATE + 3],
        norm=v[:, lib.TL_TICK_NORM],
        valid=valid,
        reason=reason,
        motion_deg=tick_motion[:k],
    )


def empty_ticks() -> TickBatch:
    """No ticks."""
    z = np.zeros(0)
    return TickBatch(
        t_mono_ns=np.zeros(0, dtype=np.int64),
        m_tilt=np.zeros((0, 3)),
        pitch_deg=z,
        roll_deg=z,
        mav_roll_rad=z,
        mav_pitch_rad=z,
        quaternion=np.zeros((0, 4)),
        rate_frd_rad_s=np.zeros((0, 3)),
        norm=z,
        valid=np.zeros(0, dtype=bool),
        reason=np.zeros(0, dtype=object),
    )


__all__ = [
    "REASON_OF_CODE",
    "empty_ticks",
    "tick_batch",
]
