"""The output sections: [mavlink], [rerun], [crosscheck]."""

from __future__ import annotations

from dataclasses import dataclass, field

from tiltlink.config.checks import check, check_backoff, check_connect, check_host, check_in


@dataclass(frozen=True)
class MavlinkSettings:
    connect: str = "udpout:127.0.0.1:14550"  # pymavlink connection string (udpout:, udpin:, tcp:, tcpin:, DEV,BAUD)
    system_id: int = 0  # 0: adopt the autopilot's system id from its HEARTBEAT (1 until heard)
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    heartbeat_hz: float = 1.0  # HEARTBEAT rate
    critical_after_s: float = 2.0  # system_status CRITICAL after this long without a valid sample
    reject_warn_percent: float = 20.0  # STATUSTEXT when the rejected share over the window exceeds this
    reject_window_s: float = 5.0  # window for the rejected share
    statustext_min_interval_s: float = 1.0  # at most one STATUSTEXT per this interval (rate limit)
    send_attitude: bool = True  # ATTITUDE
    send_quaternion: bool = True  # ATTITUDE_QUATERNION
    send_named_values: bool = True  # NAMED_VALUE_FLOAT TILT_PITCH / TILT_ROLL (paper's angles, deg)
    vibration_hz: float = 0.0  # VIBRATION (id 241) from tiltlink's component at this rate, Hz (0: off)
    serial_write_timeout_s: float = 0.05  # a serial link never blocks longer than this per write
    reconnect_min_s: float = 0.1  # a lost or missing serial port / tcp: peer is reopened after this, doubling
    reconnect_max_s: float = 2.0  # ... up to this wait between attempts
    persist_params: bool = False  # write accepted MAVLink parameter sets (TILT_*) back to the --config file
    accept_commands_from_any_system: bool = False  # false: PARAM_SET/COMMAND_LONG only from our system or a GCS
    # MAVLink 2 signing (tiltlink/mavlink/signing.py): 64 hex digits; never shown in repr, logs or errors.
    signing_key: str = field(default="", repr=False)  # "": no signing (unless signing_key_file)
    signing_key_file: str = ""  # file holding the 64 hex digits, mode 0600/0400 ("": none)

    def validate(self, key: str) -> None:
        from tiltlink.mavlink.signing import check_key_settings

        check_key_settings(key, self.signing_key, self.signing_key_file)
        check_connect(f"{key}.connect", self.connect)
        check(0 <= self.system_id <= 255, f"{key}.system_id", self.system_id, "must be in 0..255 (0: adopt)")
        check(1 <= self.component_id <= 255, f"{key}.component_id", self.component_id, "must be in 1..255")
        check_in(f"{key}.heartbeat_hz", self.heartbeat_hz, 0.1, 10, "Hz")
        check_in(f"{key}.vibration_hz", self.vibration_hz, 0.1, 50, "Hz", off=True)
        check_in(f"{key}.critical_after_s", self.critical_after_s, 0.01, 3600, "s")
        check(
            0 < self.reject_warn_percent <= 100,
            f"{key}.reject_warn_percent",
            self.reject_warn_percent,
            "must be in (0, 100]",
        )
        check_in(f"{key}.reject_window_s", self.reject_window_s, 0.1, 3600, "s")
        check_in(f"{key}.statustext_min_interval_s", self.statustext_min_interval_s, 0, 3600, "s")
        check_in(f"{key}.serial_write_timeout_s", self.serial_write_timeout_s, 0.001, 10, "s")
        check_backoff(key, self.reconnect_min_s, self.reconnect_max_s)


@dataclass(frozen=True)
class RerunSettings:
    sink: str = "file"  # "file" | "live" | "off"
    dir: str = "logs"  # folder for file recordings (tiltlink-<UTC timestamp>.rrd)
    path: str = ""  # an explicit .rrd path instead of the timestamped name
    bind: str = "127.0.0.1"  # live: the address the gRPC server binds to
    port: int = 9876  # live: gRPC port
    batch_s: float = 1.0  # samples are sent in columns covering about this long
    queue_blocks: int = 512  # bounded queue between the main loop and the logger thread
    orientation_hz: float = 10.0  # rate of the 3D orientation view
    required: bool = True  # true: no start without the log (exit 1); false: run on without it (one warning)
    rotate_mb: float = 100.0  # file: start a new tiltlink-*.rrd once the current one is this big, MB (0: never)
    rotate_min: float = 10.0  # file: ... or this old, minutes (0: never); bounds rerun's footer index in memory
    max_total_mb: float = 2000.0  # file: oldest tiltlink-*.rrd of the folder deleted beyond this total, MB (0: off)
    live_memory_mb: float = 64.0  # live: the server keeps at most this much for late viewers (oldest dropped), MB

    def validate(self, key: str) -> None:
        sinks = ("file", "live", "off")
        check_host(f"{key}.bind", self.bind)
        check_in(f"{key}.rotate_mb", self.rotate_mb, 0.1, 1e6, "MB", off=True)
        check_in(f"{key}.rotate_min", self.rotate_min, 0.01, 1e5, "min", off=True)
        check_in(f"{key}.max_total_mb", self.max_total_mb, 0.2, 1e9, "MB", off=True)
        check(
            self.max_total_mb == 0 or self.rotate_mb == 0 or self.max_total_mb >= 2 * self.rotate_mb,
            f"{key}.max_total_mb",
            self.max_total_mb,
            f"must be 0 (keep all) or >= 2 x rotate_mb ({2 * self.rotate_mb:g} MB)",
        )
        check(
            0.1 <= self.live_memory_mb <= 1e6, f"{key}.live_memory_mb", self.live_memory_mb, "must be in [0.1, 1e6] MB"
        )
        check(self.sink in sinks, f"{key}.sink", self.sink, f"must be one of {', '.join(sinks)}")
        check(1 <= self.port <= 65535, f"{key}.port", self.port, "must be in 1..65535")
        check(0.05 <= self.batch_s <= 5, f"{key}.batch_s", self.batch_s, "must be in [0.05, 5] s")
        check_in(f"{key}.queue_blocks", self.queue_blocks, 1, 1_000_000)
        check(0 < self.orientation_hz <= 100, f"{key}.orientation_hz", self.orientation_hz, "must be in (0, 100] Hz")


@dataclass(frozen=True)
class CrosscheckSettings:
    """Issue 20: tiltlink's tilt against the autopilot's ATTITUDE (tiltlink/core/crosscheck.py)."""

    enabled: bool = True  # compare with the autopilot's ATTITUDE, send TILT_DIFF and warn on a disagreement
    warn_deg: float = 5.0  # STATUSTEXT WARNING once the difference has stayed above this for hold_s, deg
    hold_s: float = 2.0  # ... this long (and a recovery message once below 0.8 x warn_deg this long), s
    stale_s: float = 0.5  # ATTITUDE messages further apart than this: no comparison in between, s
    report_hz: float = 2.0  # NAMED_VALUE_FLOAT TILT_DIFF (deg) at this rate, Hz
    min_interval_s: float = 10.0  # at most one cross-check STATUSTEXT per this interval (a later one waits), s

    def validate(self, key: str) -> None:
        check(0 < self.warn_deg <= 90, f"{key}.warn_deg", self.warn_deg, "must be in (0, 90] deg")
        check(0 <= self.hold_s <= 600, f"{key}.hold_s", self.hold_s, "must be in [0, 600] s")
        check(0 < self.stale_s <= 60, f"{key}.stale_s", self.stale_s, "must be in (0, 60] s")
        check(1 <= self.report_hz <= 5, f"{key}.report_hz", self.report_hz, "must be in [1, 5] Hz")
        check(0 <= self.min_interval_s <= 3600, f"{key}.min_interval_s", self.min_interval_s, "must be in [0, 3600] s")


__all__ = [
    "CrosscheckSettings",
    "MavlinkSettings",
    "RerunSettings",
]
