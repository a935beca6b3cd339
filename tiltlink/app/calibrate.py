"""``tiltlink calibrate METHOD`` (issue 3): fit the calibration from a file or live, guided; report; write.

Methods (``tiltlink.calibration`` holds the pure fits):

* ``sweep``  the paper's regression: rows with known ``alpha_deg,beta_deg`` (tilt table, inclinometer)
* ``three``  the paper's quick method: rows labelled ``pose`` = level, pitch90, roll90
* ``poses``  six or more still poses in any orientation (ArduPilot style), any ``pose`` labels
* ``level``  the vehicle standing level: sets the ``[mount]`` trim
* ``temperature``  still data with ``temp_c`` spanning >= 10 degC: offset (and gain) drift
* ``gyro``   the gyro's bias at rest (rows with ``gx,gy,gz``, rad/s): ``[gyro] initial_bias_rad_s``
* ``align``  live only, the vehicle at rest beside its autopilot: the ``[mount]`` trim that makes
  tiltlink agree with the autopilot's ATTITUDE (issue 20; ``--connect``, ``--align-s``)

From a file: ``tiltlink calibrate METHOD INPUT.csv [--config FILE] [--write]``.
Live: ``tiltlink calibrate METHOD --live [--config FILE] [--write]`` reads the configured sensor,
prompts for each pose on stdout and waits for Enter on stdin, waits until the sensor is still
(stillness detector on the raw samples), averages with a progress bar, rejects a pose that moved
or repeats an earlier one, and records the accepted samples to a CSV (``--record``), then fits that
file exactly as the file mode would. On the ``sim`` driver the sim turns itself into each pose
(``SimSensor.move_to``), standing in for the person.

``--write`` updates ``[calibration]`` (or ``[mount]`` trim) of the ``--config`` file in place with
tomlkit, keeping comments and other settings, after copying the file to ``FILE.<UTC>.bak``. A refused
fit writes nothing (exit code 2).
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import logging
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any

import numpy as np

import tiltlink.calibration as cal
from tiltlink.calibration import CalibrationError, CalibrationModel, FitLimits, FitResult, Pose
from tiltlink.config import (
    Config,
    check_connect,
    config_from_dict,
    load_config,
    mount_matrix,
    updated_toml,
    write_text_atomically,
)
from tiltlink.core.tilt import mav_roll_pitch_rad, mount_rotation
from tiltlink.errors import ConfigError, InputError

log = logging.getLogger(__name__)

METHODS = ("sweep", "three", "poses", "level", "temperature", "gyro", "align")
_ALIGN_READ_S = 0.05  # live align: sensor read per loop (MAVLink polled between reads)
_IDENTITY = ((1, 0, 0), (0, 1, 0), (0, 0, 1))


# ----------------------------------------------------------------------------- arguments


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
        return _gyro_command(args, config, stdin, stdout, driver)
    limits = replace(
        FitLimits(), max_residual_g=args.max_residual_g, position_tolerance_deg=args.position_tolerance_deg
    )
    if args.method == "align":
        result = live_align(config, args.connect, args.align_s, limits, driver)
        source: str | Path = "the autopilot's ATTITUDE"
    elif args.live:
        path = Path(args.record or f"calibration-{args.method}-{_utc_stamp()}.csv")
        _Live(args, config, stdin, stdout).run(path, driver)
        stdout.write(f"recorded {path} (redo the fit with: tiltlink calibrate {args.method} {path})\n")
        data = read_input(path, args.method)
        result, source = fit(args.method, data, config, args, limits), path
    else:
        data = read_input(Path(args.input), args.method)
        result, source = fit(args.method, data, config, args, limits), Path(args.input)
    stdout.write(format_report(result, config))
    if result.refusals:
        more = f" (and {len(result.refusals) - 1} more, see the report)" if len(result.refusals) > 1 else ""
        raise CalibrationError(f"calibration refused: {result.refusals[0]}{more}; nothing written")
    if args.write:
        backup = write_config(Path(args.config), result, keep_delta_u=args.keep_delta_u, source=source)
        stdout.write(f"wrote {args.config} (backup: {backup})\n")
    else:
        stdout.write("not written (add --write --config FILE to update the config)\n")
    return 0


# ----------------------------------------------------------------------------- input


@dataclass(frozen=True)
class CalibrationData:
    """The rows of a calibration CSV."""

    path: Path
    u: np.ndarray  # (N, 3) driver unit, sensor frame
    temp_c: np.ndarray | None  # (N,)
    pose: np.ndarray | None  # (N,) str labels
    alpha_deg: np.ndarray | None
    beta_deg: np.ndarray | None
    gyro_rad_s: np.ndarray | None = None  # (N, 3) chip axes
    time_s: np.ndarray | None = None


def read_input(path: Path, method: str) -> CalibrationData:
    """Reads a calibration CSV: x,y,z (+temp_c), pose or alpha_deg,beta_deg. Errors name file and line."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from exc
    if not rows:
        raise InputError(f"{path}: empty file (expected a header row x,y,z,...)")
    header = [h.strip() for h in rows[0]]
    need = ["x", "y", "z"] + {"sweep": ["alpha_deg", "beta_deg"], "three": ["pose"], "poses": ["pose"]}.get(method, [])
    if method == "temperature":
        need.append("temp_c")
    if method == "gyro":
        need += ["gx", "gy", "gz"]
    missing = [c for c in need if c not in header]
    if missing:
        raise InputError(f"{path}:1: missing column(s) {', '.join(missing)} (header: {','.join(header)})")
    index = {name: i for i, name in enumerate(header)}
    extra = ("time_s", "gx", "gy", "gz") if method == "gyro" else ()
    numeric = [c for c in ("x", "y", "z", "temp_c", "alpha_deg", "beta_deg", *extra) if c in index]
    values: dict[str, list[float]] = {c: [] for c in numeric}
    labels: list[str] = []
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise InputError(f"{path}:{line}: {len(row)} fields, the header has {len(header)}")
        for c in numeric:
            text = row[index[c]].strip()
            try:
                v = float(text)
            except ValueError:
                raise InputError(f"{path}:{line}: column {c}: {text!r} is not a number") from None
            if not np.isfinite(v):
                raise InputError(f"{path}:{line}: column {c}: {text!r} is not finite")
            values[c].append(v)
        if "pose" in index:
            label = row[index["pose"]].strip()
            if not label:
                raise InputError(f"{path}:{line}: column pose is empty")
            labels.append(label)
    if not values["x"]:
        raise InputError(f"{path}: no data rows")

    def col(name: str) -> np.ndarray | None:
        return np.asarray(values[name]) if name in values else None

    return CalibrationData(
        path,
        np.column_stack([values["x"], values["y"], values["z"]]),
        col("temp_c"),
        np.asarray(labels) if "pose" in index else None,
        col("alpha_deg"),
        col("beta_deg"),
        np.column_stack([values["gx"], values["gy"], values["gz"]])
        if all(c in values for c in ("gx", "gy", "gz"))
        else None,
        col("time_s"),
    )


def _groups(data: CalibrationData) -> list[tuple[str, np.ndarray]]:
    """(label, row mask) per pose, in the order of first appearance."""
    assert data.pose is not None
    order = dict.fromkeys(data.pose.tolist())
    return [(label, data.pose == label) for label in order]


# ----------------------------------------------------------------------------- fitting


def fit(method: str, data: CalibrationData, config: Config, args: argparse.Namespace, limits: FitLimits) -> FitResult:
    """The file-mode fit of ``method`` on ``data`` (the live mode fits its recording the same way)."""
    current = CalibrationModel.from_settings(config.calibration)
    untrimmed = mount_rotation(mount_matrix(config.mount.axes))
    if method in ("sweep", "three", "poses") and data.temp_c is not None and current.has_temperature:
        # The configured temperature model takes the readings to temp_ref_c, where the constants hold.
        data = replace(data, u=current.to_reference(data.u, data.temp_c), temp_c=None)
        log.info("readings corrected to %.1f degC with the configured temperature model", current.temp_ref_c)
    if method == "sweep":
        assert data.alpha_deg is not None and data.beta_deg is not None
        f_sensor = cal.sweep_reference_g(data.alpha_deg, data.beta_deg) @ untrimmed  # R^T f_tilt, row-wise
        result = cal.fit_sweep(data.u, f_sensor, cross_axis=not args.paper, limits=limits)
    elif method == "three":
        poses = {}
        for label, rows in _groups(data):
            if label not in cal.THREE_POSES:
                raise InputError(f"{data.path}: pose {label!r} is not one of {', '.join(cal.THREE_POSES)}")
            poses[label] = Pose.from_samples(label, data.u[rows])
        result = cal.fit_three(poses, limits=limits)
        result = replace(result, delta_u=cal.delta_u_from_samples(result.model, data.u, None, limits.coverage))
    elif method == "poses":
        poses_list = [
            Pose.from_samples(label, data.u[rows], None if data.temp_c is None else data.temp_c[rows])
            for label, rows in _groups(data)
        ]
        result = cal.fit_poses(poses_list, misalignment=args.misalignment, initial=current, limits=limits)
        result = replace(result, delta_u=cal.delta_u_from_samples(result.model, data.u, None, limits.coverage))
    elif method == "level":
        rotation = mount_rotation(
            mount_matrix(config.mount.axes), config.mount.trim_roll_deg, config.mount.trim_pitch_deg
        )
        m_tilt = current.normalise(data.u, data.temp_c) @ rotation.T
        result = cal.fit_level(m_tilt, config.mount.trim_roll_deg, config.mount.trim_pitch_deg, limits=limits)
    elif method == "temperature":
        assert data.temp_c is not None
        groups = data.pose if data.pose is not None else np.full(len(data.u), "still")
        result = cal.fit_temperature(
            data.u, data.temp_c, groups, current, order=args.temp_order, gain=args.temp_gain, limits=limits
        )
    else:  # pragma: no cover - argparse restricts the choices
        raise ConfigError(f"unknown method {method!r}")
    return result


def live_align(config: Config, connect: str | None, seconds: float, limits: FitLimits, driver: Any = None) -> FitResult:
    """``calibrate align``: the sensor and the autopilot's ATTITUDE for ``seconds`` at rest, then ``fit_align``.

    The same pipeline and cross-check as ``tiltlink run`` (tiltlink/core/crosscheck.py): each
    compared tick pairs tiltlink's gravity direction with the autopilot's, interpolated at the tick.
    tiltlink sends its HEARTBEAT (so a router or an autopilot learns where it is) but no attitude.
    """
    from tiltlink.core.crosscheck import CrossCheck
    from tiltlink.core.pipeline import Pipeline
    from tiltlink.drivers import create_driver
    from tiltlink.mavlink.output import MavlinkOutput

    if connect:
        check_connect("--connect", connect)
    mavlink = replace(config.mavlink, connect=connect) if connect else config.mavlink
    sensor = driver if driver is not None else create_driver(config)
    check = CrossCheck(config.crosscheck)
    tick_t, tick_m, pairs_m, pairs_a = [], [], [], []
    with sensor, MavlinkOutput(mavlink) as mav:
        pipeline = Pipeline(config, sensor.sample_rate_hz)
        end_ns = time.monotonic_ns() + round(seconds * 1e9)
        next_heartbeat_ns = 0
        while time.monotonic_ns() < end_ns and not sensor.exhausted:
            if time.monotonic_ns() >= next_heartbeat_ns:
                mav.send_heartbeat(critical=False)
                next_heartbeat_ns = time.monotonic_ns() + 1_000_000_000
            mav.poll()
            heard = mav.take_autopilot_attitudes()
            if heard:
                check.attitude(*(np.array(column) for column in zip(*heard)))
            ticks = pipeline.process(sensor.read(_ALIGN_READ_S)).ticks
            tick_t.append(ticks.t_mono_ns)
            tick_m.append(ticks.m_tilt)
            out = check.process_ticks(ticks)
            if out.compared.any():
                t_all, m_all = np.concatenate(tick_t), np.concatenate(tick_m)
                rows = np.searchsorted(t_all, out.t_ns[out.compared])
                pairs_m.append(m_all[rows])
                pairs_a.append(out.autopilot_tilt[out.compared])
                tick_t, tick_m = [t_all[rows[-1] :]], [m_all[rows[-1] :]]
    compared = sum(len(p) for p in pairs_m)
    log.info("align: %d ticks compared with the autopilot (%s)", compared, check.counters)
    if compared < 2:
        raise CalibrationError(
            f"calibrate align: {compared} tick(s) compared with the autopilot in {seconds:g} s "
            f"(no fresh ATTITUDE from an autopilot on {mavlink.connect}, or no valid tick); nothing written"
        )
    mount = config.mount
    return cal.fit_align(
        np.concatenate(pairs_m), np.concatenate(pairs_a), mount.trim_roll_deg, mount.trim_pitch_deg, limits=limits
    )


# ----------------------------------------------------------------------------- report


def format_report(result: FitResult, config: Config) -> str:
    """A short human report: constants with uncertainties, residual per pose, delta_u, worst error, verdict."""
    lines = [f"calibration: {result.method}"]
    for key, value in result.values.items():
        u = result.uncertainties.get(key, float("nan"))
        lines.append(f"  {key:<15} = {value:+.6g}  (u = {u:.2g})")
    if result.residuals_g:
        lines.append("  residual per pose (1 - |m|, g):")
        for label, r in result.residuals_g.items():
            lines.append(f"    {label:<24} {r:+.5f}")
    if np.isfinite(result.delta_u):
        lines.append(
            f"  delta_u (eq. 13, 3 x std of |m|) = {result.delta_u:.4f} (configured {config.calibration.delta_u:g})"
        )
    if np.isfinite(result.worst_angle_error_deg):
        lines.append(f"  worst-case angle error over the sphere (3 u) = {result.worst_angle_error_deg:.3f} deg")
    for note in result.notes:
        lines.append(f"  note: {note}")
    if result.refusals:
        lines.append("  verdict: REFUSED")
        lines += [f"    - {r}" for r in result.refusals]
    else:
        lines.append("  verdict: accepted")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- writing the config


def _round(v: float) -> float:
    return float(f"{v:.8g}")


def updates_for(result: FitResult, *, keep_delta_u: bool = False) -> dict[str, dict[str, Any]]:
    """The config keys a result sets, by section."""
    if result.method in ("level", "align"):
        assert result.trim_deg is not None
        return {"mount": {"trim_roll_deg": _round(result.trim_deg[0]), "trim_pitch_deg": _round(result.trim_deg[1])}}
    values = result.model.settings_values()
    if result.method == "temperature":
        keys = ("temp_ref_c", "offset_temp_coeffs", "gain_temp_coeffs")
    else:
        keys = ("offset", "gain", "misalignment") + (("temp_ref_c",) if "temp_ref_c" in result.values else ())
    section: dict[str, Any] = {}
    for k in keys:
        v = values[k]
        section[k] = (
            [[_round(x) for x in r] for r in v]
            if k.endswith(("coeffs", "misalignment"))
            else ([_round(x) for x in v] if isinstance(v, list) else _round(v))
        )
    if not keep_delta_u and np.isfinite(result.delta_u) and 0 < result.delta_u < 1:
        section["delta_u"] = _round(result.delta_u)
    return {"calibration": section}


# What each written key is, for its new comment (the comment the file had may say "nominal values
# from the datasheet" or anything else the fit has made wrong), and the FitResult names of its terms.
_MEANING: dict[str, tuple[str, tuple[str, ...]]] = {
    "offset": ("a, zero-g output", ("a_",)),
    "gain": ("b, output per g", ("b_",)),
    "misalignment": ("T, cross-axis", ("e_", "t_")),
    "temp_ref_c": ("deg C", ("temp_ref_c",)),
    "offset_temp_coeffs": ("c1..c3 per axis", ("c1_", "c2_", "c3_")),
    "gain_temp_coeffs": ("d1..d3 per axis", ("d1_", "d2_", "d3_")),
    "delta_u": ("eq. 13, 3 std of |m|", ()),
    "trim_roll_deg": ("deg", ("trim_roll_deg",)),
    "trim_pitch_deg": ("deg", ("trim_pitch_deg",)),
}


def fitted_comment(key: str, result: FitResult, source: str, date: str) -> str:
    """The comment for a key ``--write`` sets: what it is, fitted by which method on which date from
    which file, and the standard uncertainty (u) of its terms when the fit gives one."""
    meaning, prefixes = _MEANING.get(key, ("", ()))
    by = f"`tiltlink calibrate {result.method}` on {date} from {source}"
    if key == "misalignment" and not any(name.startswith(prefixes) for name in result.values):
        return f"{meaning}: identity, not fitted by {by}"
    text = f"{meaning}: fitted by {by}" if meaning else f"fitted by {by}"
    u = [v for name, v in result.uncertainties.items() if prefixes and name.startswith(prefixes) and np.isfinite(v)]
    if len(u) in (1, 2, 3):
        text += f", u = {', '.join(f'{x:.2g}' for x in u)}"
    elif u:
        text += f", u <= {max(u):.2g}"
    return text


def write_config(
    path: Path, result: FitResult, *, keep_delta_u: bool = False, source: str | Path | None = None
) -> Path:
    """Updates the config file in place (tomlkit keeps layout and other comments) after a backup. Returns the backup.

    Each key written gets a new comment: what it is, fitted by which method on which date from
    ``source`` (the input file), with the standard uncertainty of its terms when the fit gives one.
    """
    import tomlkit  # only --write needs it

    try:
        original = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    changes = {
        (section, key): value
        for section, keys in updates_for(result, keep_delta_u=keep_delta_u).items()
        for key, value in keys.items()
    }
    try:
        text = updated_toml(original, changes)
    except ValueError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    doc = tomlkit.parse(text)
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")
    for section, key in changes:
        item = doc[section][key]
        item.comment(fitted_comment(key, result, str(source or "live samples"), date))
        item.trivia.comment_ws = "  "  # the file's style: two spaces before a comment
    for section in {section for section, _ in changes}:
        keys = {key for s, key in changes if s == section}
        _date_provenance_lines(doc[section], keys, f"before `tiltlink calibrate {result.method}` on {date}")
    text = tomlkit.dumps(doc)
    try:
        config_from_dict(tomlkit.parse(text).unwrap())
    except ConfigError as exc:
        raise CalibrationError(
            f"calibration refused: the result is not a valid config ({exc}); nothing written"
        ) from None
    backup = path.with_name(f"{path.name}.{_utc_stamp()}.bak")
    try:
        shutil.copy2(path, backup)
        write_text_atomically(path, text)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write: {exc.strerror}") from exc
    return backup


# A comment line that says where values came from, and is wrong once they are fitted.
_PROVENANCE_WORDS = ("nominal", "datasheet", "data sheet", "uncalibrated", "until calibrated", "placeholder", "typical")


def _date_provenance_lines(table: Any, keys: set[str], note: str) -> None:
    """Comment lines just above a written key that say where the old values came from ("nominal values
    from the datasheet") get ``note`` in front, so they read as history; other comment lines (what a
    key means, the model) are left as they are."""
    from tomlkit.items import Comment

    body = table.value.body
    for i, (key, _item) in enumerate(body):
        if key is None or key.key not in keys:
            continue
        j = i - 1
        while j >= 0 and body[j][0] is None and isinstance(body[j][1], Comment):
            trivia = body[j][1].trivia
            old = trivia.comment.lstrip("#").strip()
            if any(w in old.lower() for w in _PROVENANCE_WORDS) and not old.startswith("before `tiltlink calibrate"):
                trivia.comment = f"# {note}: {old}"
            j -= 1


def _utc_stamp() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")


# ----------------------------------------------------------------------------- live, guided


@dataclass(frozen=True)
class _Step:
    label: str
    text: str  # what the person is asked to do
    gravity_tilt: np.ndarray  # the intended unit specific force, tilt frame (for the sim)
    alpha_deg: float | None = None
    beta_deg: float | None = None


def _tilt_from_sensor(g_sensor: Sequence[float], axes: str) -> np.ndarray:
    return mount_rotation(mount_matrix(axes)) @ np.asarray(g_sensor, dtype=np.float64)


def plan(method: str, config: Config, count: int = 12, step_deg: float = 15.0) -> list[_Step]:
    """The poses the live mode asks for, in order."""
    gr = cal.sweep_reference_g
    axes = config.mount.axes
    if method == "three":
        return [
            _Step("level", "the chip's z axis straight up (level)", _tilt_from_sensor((0, 0, 1), axes)),
            _Step(
                "pitch90",
                "the chip's x axis straight up (vertical in the pitch plane)",
                _tilt_from_sensor((1, 0, 0), axes),
            ),
            _Step(
                "roll90",
                "the chip's y axis straight up (vertical in the roll plane)",
                _tilt_from_sensor((0, 1, 0), axes),
            ),
        ]
    if method == "level":
        return [_Step("level", "the vehicle standing level", gr(0.0, 0.0))]
    if method == "temperature":
        return [_Step("still", "the vehicle still (any attitude) while the temperature changes", gr(0.0, 0.0))]
    if method == "sweep":
        angles = np.arange(-90.0, 90.0 + 1e-9, step_deg)
        steps = [_Step(f"pitch{a:+.0f}", f"pitch {a:+.1f} deg, roll 0", gr(a, 0.0), a, 0.0) for a in angles]
        return steps + [_Step(f"roll{b:+.0f}", f"roll {b:+.1f} deg, pitch 0", gr(0.0, b), 0.0, b) for b in angles]
    six = [
        _Step("level", "level", gr(0, 0)),
        _Step("left", "on its left side (left side down)", gr(0, -90)),
        _Step("right", "on its right side (right side down)", gr(0, 90)),
        _Step("nose_down", "nose down (vertical)", gr(-90, 0)),
        _Step("nose_up", "nose up (vertical)", gr(90, 0)),
        _Step("upside_down", "upside down", gr(0, 180)),
    ]
    tilted = []
    for i, (roll, pitch) in enumerate([(45, 35), (-45, 35), (135, -35), (-135, -35), (45, -35), (-45, -35)], 1):
        text = f"tilted: roll {roll:+d} deg, then pitch {pitch:+d} deg (about half-way between the axes)"
        tilted.append(_Step(f"tilt{i}", text, _roll_pitch_g(roll, pitch)))
    return (six + tilted)[: max(6, min(count, 12))]


def _roll_pitch_g(roll_deg: float, pitch_deg: float) -> np.ndarray:
    from tiltlink.core.tilt import gravity_from_roll_pitch

    return gravity_from_roll_pitch(np.radians(roll_deg), np.radians(pitch_deg))


class _Live:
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

    def _run(self, driver: Any, steps: list[_Step], record: Path) -> None:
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
        try:
            with open(record, "w", newline="", encoding="utf-8") as f:
                writer = csv.writer(f)
                writer.writerow(header)
                writer.writerows(rows)
        except OSError as exc:
            raise InputError(f"{record}: cannot write the recording: {exc.strerror}") from exc

    def _still(self, u: np.ndarray, previous_mean: np.ndarray | None) -> tuple[bool, np.ndarray]:
        """Stillness on the raw signal: per-axis std and the change of the window mean, both in g."""
        m = self.model.normalise(u)
        mean = m.mean(axis=0)
        still = bool(np.all(m.std(axis=0) < self.args.still_g))
        if previous_mean is not None:
            still = still and bool(np.all(np.abs(mean - previous_mean) < self.args.still_g))
        return still, mean

    def _capture(self, driver: Any, step: _Step) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """Wait until still, then average; None (with a message) when the pose must be set up again."""
        a = self.args
        waited, still_for, previous = 0.0, 0.0, None
        while still_for < a.settle_s:
            block = driver.read(self.window_s)
            if len(block) == 0:  # a driver with nothing yet: count the wait, never spin forever
                waited += self.window_s
                if waited > a.timeout_s:
                    raise InputError(f"calibrate --live: no samples from {driver.describe()} in {a.timeout_s:g} s")
                continue
            dt = len(block) / driver.sample_rate_hz
            waited += dt
            still, previous = self._still(block.accel_raw, previous)
            still_for = still_for + dt if still else 0.0
            if waited > a.timeout_s:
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
        n = int(round(30 * min(1.0, fraction)))
        self._say(f"\r  averaging [{'#' * n}{'.' * (30 - n)}] {100 * min(1.0, fraction):3.0f}% {extra}")


# ----------------------------------------------------------------------------- gyro bias


def _gyro_command(args: argparse.Namespace, config: Config, stdin: IO[str], stdout: IO[str], driver: Any) -> int:
    """``tiltlink calibrate gyro``: the bias at rest from a CSV with gx,gy,gz (or --live), report, write."""
    if args.live:
        path = Path(args.record or f"calibration-gyro-{_utc_stamp()}.csv")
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
    if result.refusals:
        more = f" (and {len(result.refusals) - 1} more, see the report)" if len(result.refusals) > 1 else ""
        raise CalibrationError(f"calibration refused: {result.refusals[0]}{more}; nothing written")
    if args.write:
        backup = write_gyro_config(Path(args.config), result, source=path)
        stdout.write(f"wrote {args.config} (backup: {backup})\n")
    else:
        stdout.write("not written (add --write --config FILE to update the config)\n")
    return 0


def format_gyro_report(result: cal.GyroBiasResult) -> str:
    """The bias per axis (rad/s and deg/s) with its uncertainty, the spreads seen, and the verdict."""
    span = f" over {result.duration_s:.1f} s" if np.isfinite(result.duration_s) else ""
    lines = ["calibration: gyro (bias at rest, chip axes)", f"  {result.samples} samples{span}"]
    for i, axis in enumerate("xyz"):
        b, u = result.bias_rad_s[i], result.uncertainty_rad_s[i]
        lines.append(
            f"  bias_{axis} = {b:+.6f} rad/s ({np.degrees(b):+.4f} deg/s)"
            f"  (u = {u:.2g} rad/s, {np.degrees(u):.2g} deg/s)"
        )
    lines.append(
        "  rate spread (deg/s): "
        + ", ".join(f"{np.degrees(v):.3f}" for v in result.gyro_std_rad_s)
        + "; specific-force spread (g): "
        + ", ".join(f"{v:.4f}" for v in result.accel_std_g)
    )
    if result.refusals:
        lines.append("  verdict: REFUSED")
        lines += [f"    - {r}" for r in result.refusals]
    else:
        lines.append("  verdict: accepted")
    return "\n".join(lines) + "\n"


def write_gyro_config(path: Path, result: cal.GyroBiasResult, *, source: str | Path) -> Path:
    """Sets ``[gyro] initial_bias_rad_s`` in the config file in place (after a backup), with a comment saying
    how and when it was measured. Returns the backup."""
    import tomlkit  # only --write needs it

    try:
        original = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    bias = [float(f"{v:.6g}") for v in result.bias_rad_s]
    try:
        text = updated_toml(original, {("gyro", "initial_bias_rad_s"): bias})
    except ValueError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    doc = tomlkit.parse(text)
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")
    span = f" over {result.duration_s:.1f} s" if np.isfinite(result.duration_s) else ""
    u = ", ".join(f"{v:.2g}" for v in result.uncertainty_rad_s)
    item = doc["gyro"]["initial_bias_rad_s"]
    item.comment(
        f"gyro bias at rest, chip axes, rad/s: measured by `tiltlink calibrate gyro` on {date} "
        f"from {source}, the mean of {result.samples} still samples{span}, u = {u}"
    )
    item.trivia.comment_ws = "  "
    text = tomlkit.dumps(doc)
    try:
        config_from_dict(tomlkit.parse(text).unwrap())
    except ConfigError as exc:
        raise CalibrationError(
            f"calibration refused: the result is not a valid config ({exc}); nothing written"
        ) from None
    backup = path.with_name(f"{path.name}.{_utc_stamp()}.bak")
    try:
        shutil.copy2(path, backup)
        write_text_atomically(path, text)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write: {exc.strerror}") from exc
    return backup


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
        waited, still_for, got = 0.0, 0.0, 0.0
        parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = []
        while got < args.average_s:
            block = driver.read(window_s)
            if len(block) == 0:
                waited += window_s
                if waited > args.timeout_s:
                    raise InputError(f"calibrate --live: no samples from {driver.describe()} in {args.timeout_s:g} s")
                continue
            if block.gyro_rad_s is None:
                raise CalibrationError(
                    f"calibration refused: {driver.describe()} gives no gyro samples "
                    "(an accelerometer alone, or its gyro is off in the config); nothing written"
                )
            dt = len(block) / driver.sample_rate_hz
            waited += dt
            still = bool(
                np.all(model.normalise(block.accel_raw, block.temp_c).std(axis=0) < args.still_g)
                and np.all(np.degrees(block.gyro_rad_s.std(axis=0)) < args.still_deg_s)
            )
            if still_for < args.settle_s:
                still_for = still_for + dt if still else 0.0
                if waited > args.timeout_s:
                    raise CalibrationError(
                        f"calibration refused: not still within {args.timeout_s:g} s (keep it still); nothing written"
                    )
                continue
            parts.append((block.t_mono_ns, block.accel_raw, block.gyro_rad_s, block.temp_c))
            got += dt
            n = int(round(30 * min(1.0, got / args.average_s)))
            stdout.write(f"\r  averaging [{'#' * n}{'.' * (30 - n)}] {100 * min(1.0, got / args.average_s):3.0f}%")
            stdout.flush()
        stdout.write("\n")
    finally:
        driver.close()
    t = np.concatenate([p[0] for p in parts])
    has_temp = all(p[3] is not None for p in parts)
    header = ["time_s", "x", "y", "z"] + (["temp_c"] if has_temp else []) + ["gx", "gy", "gz"]
    u, w = np.vstack([p[1] for p in parts]), np.vstack([p[2] for p in parts])
    temp = np.concatenate([p[3] for p in parts]) if has_temp else None  # type: ignore[misc]
    try:
        with open(record, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            for i in range(len(t)):
                row = [f"{(t[i] - t[0]) / 1e9:.6f}", *(f"{v:.9g}" for v in u[i])]
                if temp is not None:
                    row.append(f"{temp[i]:.4f}")
                writer.writerow(row + [f"{v:.9g}" for v in w[i]])
    except OSError as exc:
        raise InputError(f"{record}: cannot write the recording: {exc.strerror}") from exc
