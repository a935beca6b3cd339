"""`tiltlink replay`: the live pipeline over a recording, as fast as it can, to the output CSV."""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from tiltlink.app.held_interrupts import HeldInterrupts
from tiltlink.app.replay_crosscheck import ReplayCrossCheck
from tiltlink.app.replay_csv import write_csv
from tiltlink.config import Config
from tiltlink.core.pipeline import Pipeline, PipelineCounters
from tiltlink.drivers.csv_file import CsvSensor
from tiltlink.errors import InputError, OutputError
from tiltlink.samples import REASON_CLIPPED, REASON_MOVING, REASON_NONFINITE, REASON_STARTING, SampleBlock, TickBatch

if TYPE_CHECKING:
    from tiltlink.rerun.reader import RrdRecording

STDOUT = "-"  # --out -: the rows go to stdout (logs and warnings stay on stderr)
_DIAGNOSIS_SAMPLES = 4096  # raw samples kept to name the likely cause when every tick is rejected

log = logging.getLogger(__name__)


class ReplayInterrupted(KeyboardInterrupt):
    """Ctrl-C during a replay: OUT holds the complete rows written so far (and NEW.rrd its footer)."""

    def __init__(self, counters: PipelineCounters, rows: int) -> None:
        super().__init__(f"replay interrupted after {rows} rows")
        self.counters = counters
        self.rows = rows


def replay(
    config: Config, input_path: str | Path, out_path: str | Path, rrd_out: str | Path | None = None
) -> PipelineCounters:
    """Runs the pipeline over INPUT (a CSV of docs/design.md §7, or a tiltlink .rrd) and writes one row per output tick.

    A CSV with ``gx,gy,gz`` columns, or an .rrd with ``sensor/gyro``, is fused with its gyro
    (docs/design.md §8) unless ``[gyro] use = "off"``.
    From an .rrd the raw samples are taken at their recorded times (``t_mono_ns``) with the
    recorded sample rate and clipping limits, so the same config gives back the recorded estimate
    exactly; ``time_s`` is then the recording's ``t`` timeline. An .rrd that recorded the
    autopilot's ATTITUDEs (``autopilot/attitude_rad``) is cross-checked again with them
    (tiltlink/core/crosscheck.py, ``[crosscheck]`` of the config), into the column ``tilt_diff_deg``.
    ``rrd_out``: also a Rerun recording with the raw samples, the recorded estimate (``recorded/``)
    and the new one (``replay/``).
    The output appears only when the whole input was read: it is written beside OUT and renamed
    into place, so a malformed input leaves no half-written OUT behind. OUT ``-`` is stdout.
    Ctrl-C (SIGINT) stops at a block boundary: OUT then holds the complete rows so far, NEW.rrd
    the samples and ticks so far with its footer, and ReplayInterrupted is raised. Outputs that
    cannot be written, or that are the input, are refused (InputError) before any work.
    When every tick is rejected, a warning names the counts by reason and the likely cause.
    """
    input_path = Path(input_path)
    if rrd_out is not None and str(rrd_out) == STDOUT:
        raise InputError("--rrd -: the Rerun recording goes to a file, not to stdout; give a file name (NEW.rrd)")
    out = None if str(out_path) == STDOUT else Path(out_path)
    rrd = None if rrd_out is None else Path(rrd_out)
    _check_outputs(input_path, out, rrd)
    all_ticks: list[TickBatch] = []
    differences: list[np.ndarray] = []  # per tick of all_ticks, when cross-checked
    check: ReplayCrossCheck | None = None
    raw_head: list[np.ndarray] = []  # the first raw samples, for the diagnosis of an all-rejected replay
    with HeldInterrupts() as interrupts:
        if input_path.suffix.lower() == ".rrd":
            from tiltlink.rerun.reader import read_rrd

            recording = read_rrd(input_path)
            pipeline = Pipeline(config, recording.sample_rate_hz)
            raw_head.append(recording.accel_raw[:_DIAGNOSIS_SAMPLES])
            blocks = _rrd_blocks(recording)
            if recording.autopilot_attitude is not None and config.crosscheck.enabled:
                check = ReplayCrossCheck(config.crosscheck, *recording.autopilot_attitude)
            rows = write_csv(pipeline, blocks, out, recording.epoch_ns, all_ticks, interrupts, check, differences)
        else:
            settings = dataclasses.replace(config.sensor.csv, path=str(input_path))
            driver = CsvSensor(settings, realtime=False)
            samples: list[SampleBlock] = []
            with driver:
                pipeline = Pipeline(config, driver.sample_rate_hz)

                def read() -> Iterator[SampleBlock]:
                    while not driver.exhausted:
                        block = driver.read(0.0)
                        if rrd is not None:
                            samples.append(block)
                        if not raw_head and len(block):
                            raw_head.append(block.accel_raw[:_DIAGNOSIS_SAMPLES])
                        yield block

                rows = write_csv(pipeline, read(), out, 0, all_ticks, interrupts)
            if rrd is not None:
                recording = _recording_of(input_path, samples, driver.sample_rate_hz)
        if rrd is not None:
            from tiltlink.rerun.reader import write_comparison

            with interrupts.held():  # a second Ctrl-C must not cut the recording before its footer
                try:
                    difference = np.concatenate(differences) if check is not None and differences else None
                    write_comparison(rrd, recording, _concat_ticks(all_ticks), difference)
                except OutputError as exc:  # a path the user gave (exit 2, like --out)
                    raise InputError(str(exc)) from None
        if interrupts.stopped:
            raise ReplayInterrupted(pipeline.counters, rows)
    warning = all_rejected_warning(pipeline.counters, all_ticks, raw_head, config)
    if warning is not None:
        log.warning("%s", warning)
    return pipeline.counters


def _check_outputs(input_path: Path, out: Path | None, rrd: Path | None) -> None:
    """Refuses, before any work, an output that is the input (or the other output) or cannot be written."""
    named = [("INPUT", input_path), ("--out", out), ("--rrd", rrd)]
    for i, (name, path) in enumerate(named):
        for other_name, other in named[:i]:
            if path is not None and other is not None and _same_file(path, other):
                raise InputError(
                    f"{path}: {name} is the same file as {other_name} {other}; it would be overwritten "
                    "(give another file name)"
                )
    for name, path in named[1:]:
        if path is None:
            continue
        what = "the output CSV" if name == "--out" else "the Rerun recording"
        if path.is_dir():
            raise InputError(f"{path}: {name} is a folder; give a file name for {what}")
        folder = path.parent
        if not folder.is_dir():
            raise InputError(f"{path}: cannot write {what}: no folder {folder}")
        existed = path.exists()
        try:
            with open(path, "ab"):
                pass
        except OSError as exc:
            raise InputError(f"{path}: cannot write {what}: {exc.strerror}") from None
        if not existed:
            path.unlink()


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # through symlinks and hard links
    except OSError:  # one of them does not exist (yet): not the same file
        return False


def all_rejected_warning(
    counters: PipelineCounters, ticks: list[TickBatch], raw_head: list[np.ndarray], config: Config
) -> str | None:
    """One line when a replay gave ticks and none was valid: the counts by reason and the likely cause."""
    if counters.ticks == 0 or counters.valid:
        return None
    counts = ", ".join(f"{reason} {n}" for reason, n in counters.rejected.most_common())
    top = counters.rejected.most_common(1)[0][0] if counters.rejected else ""
    cause = _cause(top, ticks, raw_head, config)
    return f"every tick was rejected ({counters.ticks} ticks: {counts}); likely cause: {cause}"


_STANDARD_GRAVITY = 9.80665


def _cause(top_reason: str, ticks: list[TickBatch], raw_head: list[np.ndarray], config: Config) -> str:
    window_s = config.validity.motion_window_s
    if top_reason == REASON_STARTING:
        return f"the recording is shorter than the motion gate's window ([validity] motion_window_s = {window_s:g} s)"
    if top_reason == REASON_MOVING:
        return f"the direction was never steady for [validity] motion_window_s = {window_s:g} s (the motion gate)"
    if top_reason == REASON_NONFINITE:
        return "the samples are not finite numbers (nan or inf in the input)"
    if top_reason == REASON_CLIPPED:
        return "the samples sit on the sensor's range limits ([sensor] range, or a saturated sensor)"
    norms = np.concatenate([t.norm for t in ticks]) if ticks else np.zeros(0)
    norms = norms[np.isfinite(norms)]
    raw = np.concatenate(raw_head) if raw_head else np.zeros((0, 3))
    raw = raw[np.all(np.isfinite(raw), axis=1)]
    m = float(np.median(norms)) if len(norms) else float("nan")
    u = float(np.median(np.linalg.norm(raw, axis=1))) if len(raw) else float("nan")
    gains = config.calibration.gain

    def near(x: float, target: float) -> bool:
        return abs(x - target) < 0.06 * target

    if near(m, _STANDARD_GRAVITY):
        return (
            f"units: |m| ~ {m:.2f}, the input is in m/s^2 read with gain 1 "
            f"(set [calibration] gain = [{_STANDARD_GRAVITY}, {_STANDARD_GRAVITY}, {_STANDARD_GRAVITY}], or give g)"
        )
    units = {"m/s^2": _STANDARD_GRAVITY, "g": 1.0, "mg": 1000.0}
    for unit, one_g in units.items():
        if near(u, one_g) and not all(abs(b - one_g) < 0.2 * one_g for b in gains):  # a gain for another unit
            return (
                f"units: the samples look like {unit} (|x,y,z| ~ {u:.3g}) but [calibration] offset/gain are for "
                f"another unit (set offset = [0, 0, 0], gain = [{one_g:g}, {one_g:g}, {one_g:g}])"
            )
    return (
        f"calibration: |m| ~ {m:.3g} instead of 1 g, so [calibration] offset/gain do not fit this sensor "
        "(tiltlink calibrate fits them), or the x,y,z columns are not in the sensor's axis order "
        "(the [mount] rotation keeps |m|, it is not the cause)"
    )


_RRD_BLOCK_SAMPLES = 4096  # the pipeline gives the same ticks for any split; this only bounds memory per call


def _rrd_blocks(recording: RrdRecording) -> Iterator[SampleBlock]:
    for i in range(0, len(recording.t_mono_ns), _RRD_BLOCK_SAMPLES):
        part = slice(i, i + _RRD_BLOCK_SAMPLES)
        yield SampleBlock(
            t_mono_ns=recording.t_mono_ns[part],
            accel_raw=recording.accel_raw[part],
            temp_c=None if recording.temp_c is None else recording.temp_c[part],
            range_low=recording.range_low,
            range_high=recording.range_high,
            gyro_rad_s=None if recording.gyro_rad_s is None else recording.gyro_rad_s[part],
        )


def _recording_of(path: Path, blocks: list[SampleBlock], sample_rate_hz: float) -> RrdRecording:
    from tiltlink.rerun.reader import RrdRecording

    blocks = [b for b in blocks if len(b)]
    if not blocks:
        raise InputError(f"{path}: no samples")
    t = np.concatenate([b.t_mono_ns for b in blocks])
    temps = [b.temp_c for b in blocks]
    gyros = [b.gyro_rad_s for b in blocks]
    return RrdRecording(
        path=path,
        t_mono_ns=t,
        accel_raw=np.concatenate([b.accel_raw for b in blocks]),
        temp_c=None if any(x is None for x in temps) else np.concatenate(temps),
        epoch_ns=int(t[0]),
        sample_rate_hz=sample_rate_hz,
        range_low=blocks[0].range_low,
        range_high=blocks[0].range_high,
        gyro_rad_s=None if any(g is None for g in gyros) else np.concatenate(gyros),
    )


def _concat_ticks(batches: list[TickBatch]) -> TickBatch:
    return TickBatch(
        **{f.name: np.concatenate([getattr(b, f.name) for b in batches]) for f in dataclasses.fields(TickBatch)}
    )


__all__ = ["STDOUT", "ReplayInterrupted", "all_rejected_warning", "replay"]
