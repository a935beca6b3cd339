"""``--write``: a fit's keys set in the config file in place, with comments saying how and when, after a backup."""

from __future__ import annotations

import argparse
import datetime as _dt
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

import tiltlink.calibration as cal
from tiltlink.calibration import CalibrationError, FitResult
from tiltlink.config import config_from_dict, updated_toml, write_text_atomically
from tiltlink.errors import ConfigError


def refuse_or_write(
    refusals: Sequence[str], args: argparse.Namespace, stdout: IO[str], write: Callable[[Path], Path]
) -> None:
    """A refused fit raises CalibrationError (nothing written); else ``write(--config)`` with --write, or a note."""
    if refusals:
        more = f" (and {len(refusals) - 1} more, see the report)" if len(refusals) > 1 else ""
        raise CalibrationError(f"calibration refused: {refusals[0]}{more}; nothing written")
    if args.write:
        backup = write(Path(args.config))
        stdout.write(f"wrote {args.config} (backup: {backup})\n")
    else:
        stdout.write("not written (add --write --config FILE to update the config)\n")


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
    changes = {
        (section, key): value
        for section, keys in updates_for(result, keep_delta_u=keep_delta_u).items()
        for key, value in keys.items()
    }
    doc = _updated_doc(path, changes)
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")
    for section, key in changes:
        item = doc[section][key]
        item.comment(fitted_comment(key, result, str(source or "live samples"), date))
        item.trivia.comment_ws = "  "  # the file's style: two spaces before a comment
    for section in {section for section, _ in changes}:
        keys = {key for s, key in changes if s == section}
        _date_provenance_lines(doc[section], keys, f"before `tiltlink calibrate {result.method}` on {date}")
    return _check_and_write(path, doc)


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


def utc_stamp() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")


def write_gyro_config(path: Path, result: cal.GyroBiasResult, *, source: str | Path) -> Path:
    """Sets ``[gyro] initial_bias_rad_s`` in the config file in place (after a backup), with a comment saying
    how and when it was measured. Returns the backup."""
    bias = [float(f"{v:.6g}") for v in result.bias_rad_s]
    doc = _updated_doc(path, {("gyro", "initial_bias_rad_s"): bias})
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")
    span = f" over {result.duration_s:.1f} s" if np.isfinite(result.duration_s) else ""
    u = ", ".join(f"{v:.2g}" for v in result.uncertainty_rad_s)
    item = doc["gyro"]["initial_bias_rad_s"]
    item.comment(
        f"gyro bias at rest, chip axes, rad/s: measured by `tiltlink calibrate gyro` on {date} "
        f"from {source}, the mean of {result.samples} still samples{span}, u = {u}"
    )
    item.trivia.comment_ws = "  "
    return _check_and_write(path, doc)


def _updated_doc(path: Path, changes: dict[tuple[str, str], Any]) -> Any:
    """The config file at ``path`` with ``changes`` set, as a tomlkit document. Raises ConfigError naming it."""
    import tomlkit  # only --write needs it

    try:
        original = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        text = updated_toml(original, changes)
    except ValueError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    return tomlkit.parse(text)


def _check_and_write(path: Path, doc: Any) -> Path:
    """Writes ``doc`` over ``path`` after a backup if it is a valid config (else CalibrationError); the backup."""
    import tomlkit  # only --write needs it

    text = tomlkit.dumps(doc)
    try:
        config_from_dict(tomlkit.parse(text).unwrap())
    except ConfigError as exc:
        raise CalibrationError(
            f"calibration refused: the result is not a valid config ({exc}); nothing written"
        ) from None
    backup = path.with_name(f"{path.name}.{utc_stamp()}.bak")
    try:
        shutil.copy2(path, backup)
        write_text_atomically(path, text)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write: {exc.strerror}") from exc
    return backup


__all__ = [
    "fitted_comment",
    "refuse_or_write",
    "updates_for",
    "utc_stamp",
    "write_config",
    "write_gyro_config",
]
