"""MAVLink output: HEARTBEAT, ATTITUDE, ATTITUDE_QUATERNION, NAMED_VALUE_FLOAT and VIBRATION (docs/design.md §5, §7).

``MavlinkOutput`` is the MAVLink side as the applications use it, in layers: the link
(tiltlink/mavlink/link.py) kept open and written by the connection (connection.py, with
STATUSTEXT and the counters), read and answered by the input side (input.py), and here the
messages tiltlink sends each tick and on request. A tick's messages go out in one write, packed
by tiltlink/mavlink/wire.py.
"""

from __future__ import annotations

import time
from types import TracebackType
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.config import MavlinkSettings
from tiltlink.core.vibration import VibrationReport
from tiltlink.mavlink.commands import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MSG_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_HEARTBEAT,
    MSG_MESSAGE_INTERVAL,
    MSG_NAMED_VALUE_FLOAT,
    TICK_MESSAGES,
    MessageIntervals,
)
from tiltlink.mavlink.input import MavlinkInput
from tiltlink.mavlink.wire import TickMessage, boot_ms
from tiltlink.samples import TickBatch

_ATTITUDE = mavlink2.MAVLink_attitude_message
_ATTITUDE_QUATERNION = mavlink2.MAVLink_attitude_quaternion_message
_NAMED_VALUE_FLOAT = mavlink2.MAVLink_named_value_float_message
_ALL_TICK_MESSAGES = frozenset(TICK_MESSAGES)


class MavlinkOutput(MavlinkInput):
    """Sends tiltlink's MAVLink over one pymavlink connection; ``counters`` says what happened.

    Synchronous. After open(), no call raises on a link failure or waits longer than one serial
    write timeout. Calling poll()/send_*() before open() is a programming error (RuntimeError).
    """

    def __init__(self, settings: MavlinkSettings) -> None:
        super().__init__(settings)
        self.intervals = MessageIntervals()  # per-tick message rates (MAV_CMD_SET_MESSAGE_INTERVAL)
        self._last_tick: tuple[TickBatch, int, int] | None = None  # the last valid tick: (batch, index, epoch)
        self._last_attitude: tuple[int, int] | None = None  # a tick's ATTITUDE last written: (monotonic, CPU) ns
        self._last_critical = False

    def __enter__(self) -> MavlinkOutput:
        self.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ sending

    def request_message(self, message_id: int, params: Any = ()) -> int:
        """MAV_CMD_REQUEST_MESSAGE: sends one instance of message_id now; returns the MAV_RESULT."""
        _, mav = self._require_open()
        if message_id == MSG_HEARTBEAT:
            self.send_heartbeat(self._last_critical)
            return MAV_RESULT_ACCEPTED
        if message_id == MSG_MESSAGE_INTERVAL:
            of = int(params[0]) if len(params) else 0
            self._send(mav.message_interval_encode(of, self.intervals.interval_us(of, self._tick_period_us)))
            return MAV_RESULT_ACCEPTED
        if message_id not in TICK_MESSAGES:
            return MAV_RESULT_DENIED
        if self._last_tick is None:
            return MAV_RESULT_TEMPORARILY_REJECTED
        ticks, i, epoch_ns = self._last_tick
        for msg in self._tick_messages(ticks, i, boot_ms(int(ticks.t_mono_ns[i]), epoch_ns), {message_id}):
            self._send(msg)
        return MAV_RESULT_ACCEPTED

    def send_heartbeat(self, critical: bool) -> None:
        """HEARTBEAT as an onboard controller: MAV_STATE_CRITICAL if critical, else MAV_STATE_ACTIVE."""
        _, mav = self._require_open()
        status = mavlink2.MAV_STATE_CRITICAL if critical else mavlink2.MAV_STATE_ACTIVE
        self._last_critical = critical
        self._send(
            mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, status)
        )

    def send_ticks(self, ticks: TickBatch, epoch_ns: int) -> int:
        """ATTITUDE, ATTITUDE_QUATERNION and NAMED_VALUE_FLOAT TILT_PITCH/TILT_ROLL (deg) per valid tick.

        time_boot_ms = (t_mono_ns - epoch_ns) // 1 ms, clamped to uint32. Invalid ticks send nothing.
        A tick's messages go out together, in this order, in one datagram or write (_send_together).
        Returns the number of ticks whose messages were written.
        """
        self._require_open()
        valid = [i for i, v in enumerate(ticks.valid.tolist()) if v]  # a tick or two: a list, not numpy
        if not valid:
            return 0
        self._last_tick = (ticks, valid[-1], epoch_ns)  # a batch's arrays are never changed later
        published = 0
        t_mono_ns = ticks.t_mono_ns.tolist()
        intervals = self.intervals
        for i in valid:
            t_ns = t_mono_ns[i]
            due = _ALL_TICK_MESSAGES  # no interval set (the usual case): all due, and due() records nothing
            if intervals.intervals_us:
                due = {m for m in TICK_MESSAGES if intervals.due(m, t_ns)}
            messages = self._tick_messages(ticks, i, boot_ms(t_ns, epoch_ns), due)
            if messages and self._send_together(messages):  # the tick's messages in one datagram or write
                published += 1
                if messages[0].get_type() == "ATTITUDE":  # first when it is sent at all
                    self._attitude_written()
        return published

    def _attitude_written(self) -> None:
        now = (time.monotonic_ns(), time.thread_time_ns())
        last, self._last_attitude = self._last_attitude, now
        c = self.counters
        if last is not None and now[0] - last[0] > c.attitude_interval_max_ns:
            c.attitude_interval_max_ns, c.attitude_interval_cpu_ns = now[0] - last[0], now[1] - last[1]

    def _tick_messages(self, ticks: TickBatch, i: int, ms: int, due: set[int] | frozenset[int]) -> list[Any]:
        """The per-tick messages of tick i that are switched on and in ``due`` (message ids); the caller has checked
        that the output is open."""
        settings = self._settings
        roll_rate, pitch_rate, _ = ticks.rate_frd_rad_s[i].tolist()
        messages = []
        if settings.send_attitude and MSG_ATTITUDE in due:
            roll, pitch = ticks.mav_roll_rad.item(i), ticks.mav_pitch_rad.item(i)  # Python floats
            messages.append(TickMessage(_ATTITUDE, (ms, roll, pitch, 0.0, roll_rate, pitch_rate, 0.0)))
        if settings.send_quaternion and MSG_ATTITUDE_QUATERNION in due:
            w, x, y, z = ticks.quaternion[i].tolist()
            args = (ms, w, x, y, z, roll_rate, pitch_rate, 0.0, (0.0, 0.0, 0.0, 0.0))
            messages.append(TickMessage(_ATTITUDE_QUATERNION, args, (*args[:8], 0.0, 0.0, 0.0, 0.0)))
        if settings.send_named_values and MSG_NAMED_VALUE_FLOAT in due:
            for name, value in ((b"TILT_PITCH", ticks.pitch_deg.item(i)), (b"TILT_ROLL", ticks.roll_deg.item(i))):
                messages.append(TickMessage(_NAMED_VALUE_FLOAT, (ms, name, value), (ms, value, name)))
        return messages

    def send_vibration(self, report: VibrationReport, t_mono_ns: int, epoch_ns: int) -> bool:
        """VIBRATION (id 241) from tiltlink's component (issue 8): VIBE per tilt-frame axis, m/s^2, and clipping.

        time_usec: since the run's epoch (like time_boot_ms). clipping_0: samples of tiltlink's one
        accelerometer with any axis at its rails since start; clipping_1/2 (other accelerometers): 0.
        A level not measured (NaN) is sent as 0. Returns whether it was written.
        """
        _, mav = self._require_open()
        usec = max(0, (int(t_mono_ns) - int(epoch_ns)) // 1000)
        x, y, z = (float(v) if np.isfinite(v) else 0.0 for v in report.level_m_s2)
        clip = min(int(report.clip_total), 2**32 - 1)
        return self._send(mav.vibration_encode(usec, x, y, z, clip, 0, 0))

    def send_tilt_diff(self, t_mono_ns: int, epoch_ns: int, difference_deg: float) -> bool:
        """NAMED_VALUE_FLOAT TILT_DIFF: tiltlink's tilt against the autopilot's, deg (issue 20); whether written."""
        _, mav = self._require_open()
        ms = boot_ms(int(t_mono_ns), int(epoch_ns))
        return self._send(mav.named_value_float_encode(ms, b"TILT_DIFF", float(difference_deg)))


__all__ = ["MavlinkOutput"]
