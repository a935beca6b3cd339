"""MAVLink commands (COMMAND_LONG or COMMAND_INT -> COMMAND_ACK) and the message intervals they set.

Handled (MAVLink common.xml; numbers written here because only ``mavlink_out`` imports pymavlink,
and tests/test_commands.py checks each against pymavlink's):

* MAV_CMD_SET_MESSAGE_INTERVAL (511): param1 message id, param2 interval in µs (-1 off, 0 default).
  For the messages sent per output tick (ATTITUDE, ATTITUDE_QUATERNION, NAMED_VALUE_FLOAT). The
  default is every valid tick; an interval shorter than the tick period means every tick.
  Another message id -> DENIED (it exists in MAVLink but tiltlink cannot change its rate).
* MAV_CMD_REQUEST_MESSAGE (512): param1 message id -> one instance now (ATTITUDE,
  ATTITUDE_QUATERNION, NAMED_VALUE_FLOAT from the last valid tick, HEARTBEAT, MESSAGE_INTERVAL
  for param2's message). TEMPORARILY_REJECTED before the first valid tick; other ids DENIED.
* MAV_CMD_PREFLIGHT_CALIBRATION (241) with param5 = 2 (board level): the level trim of
  ``tiltlink.calibration.level_trim_deg`` over the last second of filtered samples, stored as the
  TILT_TRIM_* parameters (applied at once, persisted like any parameter set). FAILED when the
  vehicle is not level enough or no data has arrived; any other calibration -> UNSUPPORTED.
* Any other command: UNSUPPORTED (never ignored: a GCS would otherwise retry until it times out).

Every parameter is checked before use: a message id or interval must be a finite whole number in
the range of the field it ends up in (a message id is 24 bits, MESSAGE_INTERVAL's message_id 16,
an interval int32), else DENIED. Nothing a sender puts in a float can raise here.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

logger = logging.getLogger(__name__)

# MAV_CMD
MAV_CMD_PREFLIGHT_CALIBRATION = 241
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
# MAV_RESULT
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
# Message ids
MSG_HEARTBEAT = 0
MSG_ATTITUDE = 30
MSG_ATTITUDE_QUATERNION = 31
MSG_MESSAGE_INTERVAL = 244
MSG_NAMED_VALUE_FLOAT = 251

TICK_MESSAGES = (MSG_ATTITUDE, MSG_ATTITUDE_QUATERNION, MSG_NAMED_VALUE_FLOAT)
PREFLIGHT_CALIBRATION_LEVEL = 2  # param5 of MAV_CMD_PREFLIGHT_CALIBRATION: board level calibration
_TOLERANCE_NS = 1_000_000  # a tick this close to the interval counts as on time (grid jitter)
MESSAGE_ID_MAX = 2**24 - 1  # MAVLink 2 message ids are 24 bits
INTERVAL_US_MAX = 2**31 - 1  # MESSAGE_INTERVAL.interval_us is int32


def whole_number(value: float, minimum: int, maximum: int) -> int | None:
    """value as an int when it is a finite whole number in [minimum, maximum]; None otherwise (NaN, inf, 2.5)."""
    if not math.isfinite(value) or value != math.floor(value) or not minimum <= value <= maximum:
        return None
    return int(value)


@dataclass
class MessageIntervals:
    """Per-message send intervals for the per-tick messages; ``due`` decides tick by tick."""

    intervals_us: dict[int, int] = field(default_factory=dict)  # message id -> µs (-1: off); absent: default
    _last_sent_ns: dict[int, int] = field(default_factory=dict)

    def set(self, message_id: int, interval_us: int) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: returns the MAV_RESULT."""
        if message_id not in TICK_MESSAGES or not -1 <= interval_us <= INTERVAL_US_MAX:
            return MAV_RESULT_DENIED
        if interval_us == 0:
            self.intervals_us.pop(message_id, None)
        else:
            self.intervals_us[message_id] = interval_us
        self._last_sent_ns.pop(message_id, None)
        return MAV_RESULT_ACCEPTED

    def interval_us(self, message_id: int, tick_period_us: int) -> int:
        """What MESSAGE_INTERVAL reports: the set interval, the tick period by default, 0 if not sent by ticks."""
        if message_id not in TICK_MESSAGES:
            return 0
        return self.intervals_us.get(message_id, tick_period_us)

    def due(self, message_id: int, t_mono_ns: int) -> bool:
        """Whether the per-tick message should go out for a valid tick at t_mono_ns (records it if so)."""
        interval = self.intervals_us.get(message_id)
        if interval is None:
            return True
        if interval < 0:
            return False
        last = self._last_sent_ns.get(message_id)
        if last is not None and t_mono_ns - last < interval * 1000 - _TOLERANCE_NS:
            return False
        self._last_sent_ns[message_id] = t_mono_ns
        return True


class Commands:
    """COMMAND_LONG and COMMAND_INT handling: ``handle(command, params)`` returns the MAV_RESULT for the COMMAND_ACK.

    params: the seven command parameters as floats (COMMAND_INT's x and y as floats of their int32s).
    request_message(message_id, params) -> MAV_RESULT sends one message now (mavlink_out provides it);
    it gets params 2-7, already checked for MESSAGE_INTERVAL (param2: a 16-bit message id).
    level_calibration() -> MAV_RESULT runs the level trim (None: not available -> UNSUPPORTED).
    """

    def __init__(
        self,
        intervals: MessageIntervals,
        request_message: Callable[[int, Sequence[float]], int],
        level_calibration: Callable[[], int] | None = None,
    ) -> None:
        self.intervals = intervals
        self._request_message = request_message
        self._level_calibration = level_calibration

    def handle(self, command: int, params: Sequence[float]) -> int:
        p = [float(v) for v in params][:7]
        p += [0.0] * (7 - len(p))
        if command == MAV_CMD_SET_MESSAGE_INTERVAL:
            message_id = whole_number(p[0], 0, MESSAGE_ID_MAX)
            interval_us = whole_number(p[1], -1, INTERVAL_US_MAX)
            if message_id is None or interval_us is None:
                logger.debug("SET_MESSAGE_INTERVAL %r, %r: not a message id and an interval", p[0], p[1])
                return MAV_RESULT_DENIED
            return self.intervals.set(message_id, interval_us)
        if command == MAV_CMD_REQUEST_MESSAGE:
            message_id = whole_number(p[0], 0, MESSAGE_ID_MAX)
            if message_id is None:
                return MAV_RESULT_DENIED
            if message_id == MSG_MESSAGE_INTERVAL:
                of = whole_number(p[1], 0, 2**16 - 1)  # MESSAGE_INTERVAL.message_id is uint16
                if of is None:
                    return MAV_RESULT_DENIED
                return self._request_message(message_id, [float(of), *p[2:]])
            return self._request_message(message_id, p[1:])
        if command == MAV_CMD_PREFLIGHT_CALIBRATION:
            others = p[:4] + p[5:7]
            if p[4] == PREFLIGHT_CALIBRATION_LEVEL and not any(others) and self._level_calibration is not None:
                return self._level_calibration()
            return MAV_RESULT_UNSUPPORTED
        logger.debug("command %d: unsupported", command)
        return MAV_RESULT_UNSUPPORTED


__all__ = [
    "Commands",
    "MAV_CMD_PREFLIGHT_CALIBRATION",
    "MAV_CMD_REQUEST_MESSAGE",
    "MAV_CMD_SET_MESSAGE_INTERVAL",
    "MAV_RESULT_ACCEPTED",
    "MAV_RESULT_DENIED",
    "MAV_RESULT_FAILED",
    "MAV_RESULT_TEMPORARILY_REJECTED",
    "MAV_RESULT_UNSUPPORTED",
    "MessageIntervals",
    "TICK_MESSAGES",
    "whole_number",
]
