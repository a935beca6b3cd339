"""The guided live mode: the poses asked for, then for each one prompt, wait until still, average, check, record."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

import tiltlink.calibration as cal
from tiltlink.app.calibrate.capture import LiveReader, progress_bar, write_recording
from tiltlink.calibration import CalibrationError, CalibrationModel, FitLimits
from tiltlink.config import Config, mount_matrix
from tiltlink.core.tilt import mav_roll_pitch_rad, mount_rotation
from tiltlink.errors import InputError
from tiltlink.samples import SampleBlock


@dataclass(frozen=True)
class Step:
    label: str
    text: str  # what the person is asked to do
    gravity_tilt: np.ndarray  # the intended unit specific force, tilt frame (for the sim)
    alpha_deg: float | None = None
    beta_deg: float | None = None


def _tilt_from_sensor(g_sensor: Sequence[float], axes: str) -> np.ndarray:
    return mount_rotation(mount_matrix(axes)) @ np.asarray(g_sensor, dtype=np.float64)


def plan(method: str, config: Config, count: int = 12, step_deg: float = 15.0) -> list[Step]:
    """The poses the live mode asks for, in order."""
    gr = cal.sweep_reference_g
    axes = config.mount.axes
    if method == "three":
        return [
            Step("level", "the chip's z axis straight up (level)", _tilt_from_sensor((0, 0, 1), axes)),
            Step(
                "pitch90",
                "the chip's x axis straight up (vertical in the pitch plane)",
                _tilt_from_sensor((1, 0, 0), axes),
            ),
            Step(
                "roll90",
                "the chip's y axis straight up (vertical in the roll plane)",
                _tilt_from_sensor((0, 1, 0), axes),
            ),
        ]
    if method == "level":
        return [Step("level", "the vehicle standing level", gr(0.0, 0.0))]
    if method == "temperature":
        return [Step("still", "the vehicle still (any attitude) while the temperature changes", gr(0.0, 0.0))]
    if method == "sweep":
        angles = np.arange(-90.0, 90.0 + 1e-9, step_deg)
        steps = [Step(f"pitch{a:+.0f}", f"pitch {a:+.1f} deg, roll 0", gr(a, 0.0), a, 0.0) for a in angles]
        return steps + [Step(f"roll{b:+.0f}", f"roll {b:+.1f} deg, pitch 0", gr(0.0, b), 0.0, b) for b in angles]
    six = [
        Step("level", "level", gr(0, 0)),
        Step("left", "on its left side (left side down)", gr(0, -90)),
        Step("right", "on its right side (right side down)", gr(0, 90)),
        Step("nose_down", "nose down (vertical)", gr(-90, 0)),
        Step("nose_up", "nose up (vertical)", gr(90, 0)),
        Step("upside_down", "upside down", gr(0, 180)),
    ]
    tilted = []
    for i, (roll, pitch) in enumerate([(45, 35), (-45, 35), (135, -35), (-135, -35), (45, -35), (-45, -35)], 1):
        text = f"tilted: roll {roll:+d} deg, then pitch {pitch:+d} deg (about half-way between the axes)"
        tilted.append(Step(f"tilt{i}", text, _roll_pitch_g(roll, pitch)))
    return (six + tilted)[: max(6, min(count, 12))]


def _roll_pitch_g(roll_deg: float, pitch_deg: float) -> np.ndarray:
    from tiltlink.core.tilt import gravity_from_roll_pitch

    return gravity_from_roll_pitch(np.radians(roll_deg), np.radians(pitch_deg))


class GuidedSession:
    """The guided live flow: prompt, (sim: move), wait still, average, check, record."""

    def __init__(self, args: argparse.Namespace, config: Config, stdin: IO[str], stdout: IO[str]) -> None:
        self.args = args
        self.config = config
        self.stdin = stdin
        self.out = stdout
        self.model = CalibrationModel.from_settings(config.calibration)
        self.window_s = 0.2

    def run(self, record: Path, driver: Any = None) -> None:
        from tiltlink.drivers import create_driver

        steps = plan(self.args.method, self.config, self.args.count, self.args.step_deg)
        driver = create_driver(self.config) if driver is None else driver
        driver.open()
        try:
            self._run(driver, steps, record)
        finally:
            driver.close()

    def _say(self, text: str) -> None:
        self.out.write(text)
        self.out.flush()

    def _ask(self, prompt: str) -> str:
        self._say(prompt)
        line = self.stdin.readline()
        if line == "":
            raise InputError("calibrate --live: stdin closed before the calibration was complete")
        return line.strip()

    def _run(self, driver: Any, steps: list[Step], record: Path) -> None:
        is_sim = hasattr(driver, "move_to")
        method = self.args.method
        accepted: list[tuple[str, np.ndarray]] = []  # (label, mean m) for the repeat check
        rows: list[list[Any]] = []
        has_temp = None
        t_first = None
        self._say(
            f"tiltlink calibrate {method} --live: {len(steps)} pose(s) on {driver.describe()}. For each: set it up, "
            "keep it still, press Enter (s = skip, q = quit).\n"
        )
        k = 0
        try:
            while k < len(steps):
                step = steps[k]
                prompt = f"[{k + 1}/{len(steps)}] {step.label}: put {step.text}"
                if method == "sweep":
                    prompt += "; enter the angle you read (Enter: the nominal)"
                answer = self._ask(prompt + " > ")
                if answer.lower() == "q":
                    raise CalibrationError("calibration stopped by the user; nothing written")
                if answer.lower() == "s":
                    self._say("  skipped\n")
                    k += 1
                    continue
                reference = None
                if method == "sweep" and answer:
                    try:
                        reference = float(answer)
                    except ValueError:
                        self._say(f"  {answer!r} is not an angle in degrees; again\n")
                        continue
                if is_sim:
                    roll, pitch = (float(np.degrees(v)) for v in mav_roll_pitch_rad(step.gravity_tilt))
                    driver.move_to(roll, pitch)
                samples = self._capture(driver, step)
                if samples is None:
                    continue
                block_u, block_t, block_temp = samples
                m_mean = self.model.normalise(block_u.mean(axis=0))
                if method not in ("temperature",):
                    clash = next(
                        (
                            (label, cal.separation_deg(m, m_mean))
                            for label, m in accepted
                            if cal.separation_deg(m, m_mean) < FitLimits.min_separation_deg
                        ),
                        None,
                    )
                    if clash is not None and method != "sweep":
                        self._say(
                            f"  rejected: it repeats pose {clash[0]!r} ({clash[1]:.1f} deg apart); set up {step.text}\n"
                        )
                        continue
                if has_temp is None:
                    has_temp = block_temp is not None
                if t_first is None:
                    t_first = int(block_t[0])
                alpha, beta = step.alpha_deg, step.beta_deg
                if reference is not None:
                    alpha, beta = (reference, 0.0) if step.label.startswith("pitch") else (0.0, reference)
                pose_rows: list[list[Any]] = []
                for i in range(len(block_u)):
                    row: list[Any] = [f"{(block_t[i] - t_first) / 1e9:.6f}", *(f"{v:.9g}" for v in block_u[i])]
                    if has_temp:
                        row.append(f"{block_temp[i]:.4f}" if block_temp is not None else "nan")
                    row.append(step.label)
                    if method == "sweep":
                        row += [f"{alpha:.6g}", f"{beta:.6g}"]
                    pose_rows.append(row)
                rows.extend(pose_rows)  # a pose whole or not at all (Ctrl-C keeps what is in rows)
                accepted.append((step.label, m_mean))
                self._say("  accepted\n")
                k += 1
        except KeyboardInterrupt:  # Ctrl-C: the accepted poses are kept, so they need not be done again
            if rows:
                self._record(record, rows, has_temp)
                self._say(f"\ninterrupted: the {len(accepted)} accepted pose(s) are in {record}\n")
            raise
        self._record(record, rows, has_temp)

    def _record(self, record: Path, rows: list[list[Any]], has_temp: bool | None) -> None:
        """The accepted samples to ``record``, a CSV the file mode reads."""
        header = ["time_s", "x", "y", "z"] + (["temp_c"] if has_temp else []) + ["pose"]
        if self.args.method == "sweep":
            header += ["alpha_deg", "beta_deg"]
        write_recording(record, header, rows)

    def _still(self, u: np.ndarray, previous_mean: np.ndarray | None) -> tuple[bool, np.ndarray]:
        """Stillness on the raw signal: per-axis std and the change of the window mean, both in g."""
        m = self.model.normalise(u)
        mean = m.mean(axis=0)
        still = bool(np.all(m.std(axis=0) < self.args.still_g))
        if previous_mean is not None:
            still = still and bool(np.all(np.abs(mean - previous_mean) < self.args.still_g))
        return still, mean

    def _capture(self, driver: Any, step: Step) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """Wait until still, then average; None (with a message) when the pose must be set up again."""
        a = self.args
        previous = None

        def still_now(block: SampleBlock) -> bool:
            nonlocal previous
            is_still, previous = self._still(block.accel_raw, previous)
            return is_still

        if not LiveReader(driver, self.window_s, a.timeout_s).settle(a.settle_s, still_now):
            self._say(f"  rejected: not still within {a.timeout_s:g} s (motors running? keep it still)\n")
            return None
        want = a.average_s if self.args.method != "temperature" else a.duration_s
        got, us, ts, temps = 0.0, [], [], []
        first_mean = previous
        while got < want:
            block = driver.read(min(self.window_s, want - got + 1e-9))
            if len(block) == 0:
                continue
            got += len(block) / driver.sample_rate_hz
            still, previous = self._still(block.accel_raw, previous)
            assert first_mean is not None
            drifted = self.args.method != "temperature" and not np.all(np.abs(previous - first_mean) < a.still_g)
            if not still or drifted:
                self._say("\n  rejected: it moved during averaging; set it up again\n")
                return None
            us.append(block.accel_raw)
            ts.append(block.t_mono_ns)
            if block.temp_c is not None:
                temps.append(block.temp_c)
            if self.args.method == "temperature":
                if not temps:
                    raise InputError("calibrate temperature --live: the sensor does not report temperature")
                span = float(np.ptp(np.concatenate(temps)))
                self._progress(got / want, f"{np.concatenate(temps)[-1]:.1f} degC, span {span:.1f}")
            else:
                self._progress(got / want)
        self._say("\n")
        temp = np.concatenate(temps) if temps and len(temps) == len(us) else None
        return np.vstack(us), np.concatenate(ts), temp

    def _progress(self, fraction: float, extra: str = "") -> None:
        self._say(f"{progress_bar(fraction)} {extra}")


__all__ = [
    "GuidedSession",
    "Step",
    "plan",
]
