"""``tiltlink calibrate``: its arguments, and the command that runs a method from a file or live."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

import numpy as np

from tiltlink.app.calibrate.align import live_align
from tiltlink.app.calibrate.csv_input import read_input
from tiltlink.app.calibrate.fitting import fit
from tiltlink.app.calibrate.guided import GuidedSession
from tiltlink.app.calibrate.gyro import gyro_command
from tiltlink.app.calibrate.report import format_report
from tiltlink.app.calibrate.writeback import refuse_or_write, utc_stamp, write_config
from tiltlink.calibration import FitLimits
from tiltlink.config import load_config
from tiltlink.errors import ConfigError

METHODS = ("sweep", "three", "poses", "level", "temperature", "gyro", "align")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``calibrate`` subcommand's arguments (registered by tiltlink.app.cli)."""
    parser.add_argument("method", choices=METHODS, help="which calibration")
    parser.add_argument("input", nargs="?", metavar="INPUT.csv", help="recorded data (not with --live)")
    parser.add_argument("--live", action="store_true", help="read the configured sensor, guided, pose by pose")
    parser.add_argument("--config", metavar="FILE", help="TOML config (default: the embedded defaults)")
    parser.add_argument("--write", action="store_true", help="update the --config file in place (after a backup)")
    parser.add_argument("--record", metavar="FILE", help="live: CSV of the accepted samples (default: timestamped)")
    parser.add_argument("--average-s", type=float, default=2.0, metavar="S", help="live: averaging time per pose")
    parser.add_argument("--still-g", type=float, default=0.01, metavar="G", help="live: stillness threshold, g")
    parser.add_argument("--settle-s", type=float, default=0.5, metavar="S", help="live: still this long first")
    parser.add_argument(
        "--still-deg-s", type=float, default=1.0, metavar="D", help="gyro: stillness threshold (rate spread), deg/s"
    )
    parser.add_argument("--timeout-s", type=float, default=30.0, metavar="S", help="live: give up on a pose after")
    parser.add_argument("--count", type=int, default=12, metavar="N", help="live poses: 6 (no cross-axis) or 12")
    parser.add_argument("--step-deg", type=float, default=15.0, metavar="D", help="live sweep: angle step")
    parser.add_argument(
        "--duration-s", type=float, default=1800.0, metavar="S", help="live temperature: record this long"
    )
    parser.add_argument(
        "--misalignment",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="poses: fit the cross-axis terms (default: when >= 9 distinct poses)",
    )
    parser.add_argument(
        "--connect", metavar="CONN", help="align: the MAVLink link to the autopilot ([mavlink] connect)"
    )
    parser.add_argument("--align-s", type=float, default=10.0, metavar="S", help="align: compare at rest this long")
    parser.add_argument("--paper", action="store_true", help="sweep: the paper's model, no cross-axis terms")
    parser.add_argument("--temp-order", type=int, default=2, metavar="K", help="temperature: polynomial order 1..3")
    parser.add_argument("--temp-gain", action="store_true", help="temperature: fit the gain drift too (>= 2 poses)")
    parser.add_argument("--keep-delta-u", action="store_true", help="do not write the estimated delta_u")
    parser.add_argument("--max-residual-g", type=float, default=FitLimits.max_residual_g, metavar="G")
    parser.add_argument("--position-tolerance-deg", type=float, default=FitLimits.position_tolerance_deg, metavar="D")


def command(
    args: argparse.Namespace, stdin: IO[str] | None = None, stdout: IO[str] | None = None, driver: Any = None
) -> int:
    """Runs ``tiltlink calibrate``. Raises ConfigError/InputError (CalibrationError) for the CLI to map.

    ``driver``: live mode reads this (not opened yet) instead of the configured one (embedding, tests).
    """
    stdin = sys.stdin if stdin is None else stdin
    stdout = sys.stdout if stdout is None else stdout
    if args.method == "align" and not args.live:
        raise ConfigError("calibrate align: needs --live (the autopilot's ATTITUDE is heard over MAVLink)")
    if args.live == (args.input is not None):
        raise ConfigError("calibrate: give either INPUT.csv or --live (one of them)")
    if args.write and not args.config:
        raise ConfigError("calibrate --write: needs --config FILE (the file to update)")
    for name in (
        "average_s",
        "still_g",
        "settle_s",
        "timeout_s",
        "duration_s",
        "step_deg",
        "max_residual_g",
        "align_s",
        "still_deg_s",
    ):
        value = getattr(args, name)
        if not value > 0 or not np.isfinite(value):
            raise ConfigError(f"--{name.replace('_', '-')} = {value!r}: must be > 0")
    config = load_config(args.config)
    if args.method == "gyro":
        return gyro_command(args, config, stdin, stdout, driver)
    limits = replace(
        FitLimits(), max_residual_g=args.max_residual_g, position_tolerance_deg=args.position_tolerance_deg
    )
    if args.method == "align":
        result = live_align(config, args.connect, args.align_s, limits, driver)
        source: str | Path = "the autopilot's ATTITUDE"
    elif args.live:
        path = Path(args.record or f"calibration-{args.method}-{utc_stamp()}.csv")
        GuidedSession(args, config, stdin, stdout).run(path, driver)
        stdout.write(f"recorded {path} (redo the fit with: tiltlink calibrate {args.method} {path})\n")
        data = read_input(path, args.method)
        result, source = fit(args.method, data, config, args, limits), path
    else:
        data = read_input(Path(args.input), args.method)
        result, source = fit(args.method, data, config, args, limits), Path(args.input)
    stdout.write(format_report(result, config))
    refuse_or_write(
        result.refusals,
        args,
        stdout,
        lambda config_path: write_config(config_path, result, keep_delta_u=args.keep_delta_u, source=source),
    )
    return 0


__all__ = [
    "METHODS",
    "add_arguments",
    "command",
]
