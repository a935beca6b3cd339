"""``calibrate gyro``: the gyro's bias at rest, from a CSV with gx,gy,gz or recorded live."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import IO, Any

import numpy as np

import tiltlink.calibration as cal
from tiltlink.app.calibrate.capture import LiveReader, progress_bar, write_recording
from tiltlink.app.calibrate.csv_input import read_input
from tiltlink.app.calibrate.report import format_gyro_report
from tiltlink.app.calibrate.writeback import refuse_or_write, utc_stamp, write_gyro_config
from tiltlink.calibration import CalibrationError, CalibrationModel
from tiltlink.config import Config
from tiltlink.errors import InputError
from tiltlink.samples import SampleBlock


def gyro_command(args: argparse.Namespace, config: Config, stdin: IO[str], stdout: IO[str], driver: Any) -> int:
    """``tiltlink calibrate gyro``: the bias at rest from a CSV with gx,gy,gz (or --live), report, write."""
    if args.live:
        path = Path(args.record or f"calibration-gyro-{utc_stamp()}.csv")
        _record_gyro(args, config, stdin, stdout, driver, path)
        stdout.write(f"recorded {path} (redo the fit with: tiltlink calibrate gyro {path})\n")
    else:
        path = Path(args.input)
    data = read_input(path, "gyro")
    assert data.gyro_rad_s is not None
    m = CalibrationModel.from_settings(config.calibration).normalise(data.u, data.temp_c)
    t = data.time_s if data.time_s is not None else np.full(len(data.u), np.nan)
    limits = cal.GyroBiasLimits(max_accel_std_g=args.still_g, max_gyro_std_deg_s=args.still_deg_s)
    result = cal.fit_gyro_bias(data.gyro_rad_s, m, t, limits)
    stdout.write(format_gyro_report(result))
    refuse_or_write(
        result.refusals, args, stdout, lambda config_path: write_gyro_config(config_path, result, source=path)
    )
    return 0


def _record_gyro(
    args: argparse.Namespace, config: Config, stdin: IO[str], stdout: IO[str], driver: Any, record: Path
) -> None:
    """Live: waits until the sensor is still for --settle-s, records --average-s of samples to ``record``."""
    from tiltlink.drivers import create_driver

    driver = create_driver(config) if driver is None else driver
    model = CalibrationModel.from_settings(config.calibration)
    window_s = 0.2
    driver.open()
    try:
        stdout.write(
            f"tiltlink calibrate gyro --live on {driver.describe()}: put it down and keep it still "
            f"(about {args.settle_s + args.average_s:g} s), press Enter > "
        )
        stdout.flush()
        if stdin.readline() == "":
            raise InputError("calibrate --live: stdin closed before the calibration was complete")
        if hasattr(driver, "move_to"):  # the sim: it turns itself level and holds, standing in for the person
            driver.move_to(0.0, 0.0)
        reader = LiveReader(driver, window_s, args.timeout_s)

        def still(block: SampleBlock) -> bool:
            gyro_rad_s = _gyro_of(block, driver)
            return bool(
                np.all(model.normalise(block.accel_raw, block.temp_c).std(axis=0) < args.still_g)
                and np.all(np.degrees(gyro_rad_s.std(axis=0)) < args.still_deg_s)
            )

        if not reader.settle(args.settle_s, still):
            raise CalibrationError(
                f"calibration refused: not still within {args.timeout_s:g} s (keep it still); nothing written"
            )
        got = 0.0
        parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = []
        while got < args.average_s:
            block = reader.read()
            if block is None:
                continue
            parts.append((block.t_mono_ns, block.accel_raw, _gyro_of(block, driver), block.temp_c))
            got += len(block) / driver.sample_rate_hz
            stdout.write(progress_bar(got / args.average_s))
            stdout.flush()
        stdout.write("\n")
    finally:
        driver.close()
    t = np.concatenate([p[0] for p in parts])
    has_temp = all(p[3] is not None for p in parts)
    header = ["time_s", "x", "y", "z"] + (["temp_c"] if has_temp else []) + ["gx", "gy", "gz"]
    u, w = np.vstack([p[1] for p in parts]), np.vstack([p[2] for p in parts])
    temp = np.concatenate([p[3] for p in parts]) if has_temp else None  # type: ignore[misc]

    def row(i: int) -> list[str]:
        temp_text = [] if temp is None else [f"{temp[i]:.4f}"]
        return [f"{(t[i] - t[0]) / 1e9:.6f}", *(f"{v:.9g}" for v in u[i]), *temp_text, *(f"{v:.9g}" for v in w[i])]

    write_recording(record, header, (row(i) for i in range(len(t))))


def _gyro_of(block: SampleBlock, driver: Any) -> np.ndarray:
    """The block's gyro rates; CalibrationError when the driver gives none."""
    if block.gyro_rad_s is None:
        raise CalibrationError(
            f"calibration refused: {driver.describe()} gives no gyro samples "
            "(an accelerometer alone, or its gyro is off in the config); nothing written"
        )
    return block.gyro_rad_s


__all__ = [
    "gyro_command",
]
