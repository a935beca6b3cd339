"""The file-mode fit of each method: a calibration CSV's rows to ``tiltlink.calibration``'s fits."""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace

import numpy as np

import tiltlink.calibration as cal
from tiltlink.app.calibrate.csv_input import CalibrationData
from tiltlink.calibration import CalibrationModel, FitLimits, FitResult, Pose
from tiltlink.config import Config, mount_matrix
from tiltlink.core.tilt import mount_rotation
from tiltlink.errors import ConfigError, InputError

log = logging.getLogger(__name__)


def _groups(data: CalibrationData) -> list[tuple[str, np.ndarray]]:
    """(label, row mask) per pose, in the order of first appearance."""
    assert data.pose is not None
    order = dict.fromkeys(data.pose.tolist())
    return [(label, data.pose == label) for label in order]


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


__all__ = [
    "fit",
]
