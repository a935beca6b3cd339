"""A calibration CSV read into arrays: x,y,z (+temp_c), pose or angles, gx,gy,gz; errors name file and line."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tiltlink.errors import InputError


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


__all__ = [
    "CalibrationData",
    "read_input",
]
