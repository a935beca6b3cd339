"""`tiltlink watch`'s screen: the snapshot text, with a text attitude indicator, from the model's states."""

from __future__ import annotations

import math

from tiltlink.app.watch_model import (
    DIFF_STALE_S,
    LINK_LOST_AFTER_S,
    MAV_STATE_ACTIVE,
    MAV_STATE_NAMES,
    ComponentState,
    autopilot_of,
)


def attitude_indicator(roll_rad: float, pitch_rad: float, width: int = 33, height: int = 9) -> list[str]:
    """An artificial horizon in text: sky ' ', ground '.', horizon '=', the aircraft '-o-' in the middle.

    Aeronautical signs: right wing down (positive roll) tilts the horizon up on the right; nose up
    (positive pitch) moves it down. Each row is 10 deg of pitch; characters are about twice as
    tall as wide, which the slope allows for. Upside down (|roll| > 90 deg) swaps sky and ground.
    """
    deg_per_row = 10.0
    cx, cy = (width - 1) / 2, (height - 1) / 2
    slope = math.tan(roll_rad) / 2.0  # rows per column
    shift = math.degrees(pitch_rad) / deg_per_row
    inverted = math.cos(roll_rad) < 0
    rows = []
    for r in range(height):
        line = []
        for c in range(width):
            horizon_row = cy + shift - slope * (c - cx) * (-1 if inverted else 1)
            below = r > horizon_row + 0.5
            above = r < horizon_row - 0.5
            ground = below if not inverted else above
            line.append("=" if not (below or above) else ("." if ground else " "))
        rows.append("".join(line))
    mid = rows[int(cy)]
    c0 = int(cx) - 1
    rows[int(cy)] = mid[:c0] + "-o-" + mid[c0 + 3 :]
    return ["|" + row + "|" for row in rows]


def _deg(value: float | None) -> str:
    return "    ---" if value is None else f"{math.degrees(value):+7.2f}"


def _age(now_s: float, then_s: float | None) -> str:
    return "" if then_s is None else f"  ({now_s - then_s:.1f} s ago)"


def crosscheck_lines(s: ComponentState, autopilot: ComponentState | None, now_s: float) -> list[str]:
    """The autopilot's attitude (its ATTITUDE, as its own) and tiltlink's TILT_DIFF to it, with their ages."""
    if autopilot is None:
        lines = [f"  autopilot (ATTITUDE)     ---  (no autopilot HEARTBEAT heard on system {s.system_id})"]
    else:
        heard = autopilot.last_heartbeat_s is not None and now_s - autopilot.last_heartbeat_s <= LINK_LOST_AFTER_S
        where = f"system {autopilot.system_id} component {autopilot.component_id}"
        lines = [
            f"  autopilot (ATTITUDE)     roll {_deg(autopilot.roll_rad)} deg  pitch {_deg(autopilot.pitch_rad)} deg"
            f"  ({where}{'' if heard else ', link LOST'})" + _age(now_s, autopilot.attitude_s)
        ]
    if s.tilt_diff_deg is None:
        lines.append("  difference (TILT_DIFF)       ---  (not sent: no valid tick beside a fresh autopilot ATTITUDE)")
    else:
        age = now_s - (s.tilt_diff_s if s.tilt_diff_s is not None else now_s)
        state = "" if age <= DIFF_STALE_S else ", STALE: not comparing now"
        lines.append(f"  difference (TILT_DIFF)   {s.tilt_diff_deg:7.2f} deg  ({age:.1f} s ago{state})")
    return lines


def render(states: list[ComponentState], now_s: float, where: str) -> str:
    """The snapshot text: one block per tiltlink component, then the components that are not tiltlink."""
    tiltlinks = [s for s in states if s.is_tiltlink]
    others = [s for s in states if not s.is_tiltlink]
    lines = [f"tiltlink watch on {where}: {len(tiltlinks)} tiltlink component(s), {len(others)} other(s)"]
    for s in tiltlinks:
        age = None if s.last_heartbeat_s is None else now_s - s.last_heartbeat_s
        link = "LOST" if age is None or age > LINK_LOST_AFTER_S else "OK"
        sensor = "OK" if s.system_status == MAV_STATE_ACTIVE else "NO VALID TILT"
        status = MAV_STATE_NAMES.get(s.system_status, str(s.system_status))
        lines.append("")
        lines.append(
            f"system {s.system_id} component {s.component_id} (tiltlink)  link {link}"
            + (f" (heartbeat {age:.1f} s ago)" if age is not None else "")
            + f"  sensor {sensor} ({status})"
        )
        rate = s.attitude_rate_hz(now_s)
        missing = s.not_published_percent(now_s)
        of = f" of {s.output_rate_hz:g} Hz" if s.output_rate_hz else ""
        lines.append(
            f"  ATTITUDE {rate:5.1f} Hz{of}  not published (rejected or lost) "
            + ("  ---" if missing is None else f"{missing:5.1f} %")
        )
        lines.append(f"  aeronautical (ATTITUDE)  roll {_deg(s.roll_rad)} deg  pitch {_deg(s.pitch_rad)} deg")
        fr_roll, fr_pitch = s.full_range_deg.get("TILT_ROLL"), s.full_range_deg.get("TILT_PITCH")
        lines.append(
            "  full range (paper)       roll "
            + ("    ---" if fr_roll is None else f"{fr_roll:+7.2f}")
            + " deg  pitch "
            + ("    ---" if fr_pitch is None else f"{fr_pitch:+7.2f}")
            + " deg"
        )
        lines.extend(crosscheck_lines(s, autopilot_of(s, states), now_s))
        if s.vibration_m_s2 is None:
            lines.append("  VIBRATION                ---  (tiltlink sends it with [mavlink] vibration_hz > 0)")
        else:
            vx, vy, vz = s.vibration_m_s2
            lines.append(
                f"  VIBRATION (VIBE, m/s²)   x {vx:6.2f}  y {vy:6.2f}  z {vz:6.2f}  clipped samples {s.clipping}"
                + (f"  ({now_s - s.vibration_s:.1f} s ago)" if s.vibration_s is not None else "")
            )
        if s.roll_rad is not None and s.pitch_rad is not None:
            lines.extend("  " + row for row in attitude_indicator(s.roll_rad, s.pitch_rad))
        for text in s.statustexts:
            lines.append(f"  STATUSTEXT {text}")
    for s in others:
        lines.append(
            f"not tiltlink: system {s.system_id} component {s.component_id} (HEARTBEAT type {s.mav_type}, "
            f"autopilot {s.autopilot})" + (": the autopilot" if s.is_autopilot else "")
        )
    return "\n".join(lines) + "\n"


__all__ = ["attitude_indicator", "crosscheck_lines", "render"]
