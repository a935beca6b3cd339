"""`tiltlink replay`: the live pipeline over a recording, as fast as it can, to the output CSV."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from tiltlink.config import Config
from tiltlink.core.pipeline import Pipeline, PipelineCounters
from tiltlink.drivers.csv_file import CsvSensor
from tiltlink.errors import InputError
from tiltlink.samples import SampleBlock, TickBatch

if TYPE_CHECKING:
    from tiltlink.rerun.reader import RrdRecording

OUTPUT_COLUMNS = (
    "time_s",
    "pitch_deg",
    "roll_deg",
    "mav_roll_deg",
    "mav_pitch_deg",
    "norm",
    "valid",
    "reason",
    "roll_rate_deg_s",
    "pitch_rate_deg_s",
)


def replay(
    config: Config, input_path: str | Path, out_path: str | Path, rrd_out: str | Path | None = None
) -> PipelineCounters:
    """Runs the pipeline over INPUT (a CSV of SPEC §7, or a tiltlink .rrd) and writes one row per output tick.

    A CSV with ``gx,gy,gz`` columns, or an .rrd with ``sensor/gyro``, is fused with its gyro
    (docs/design.md §8) unless ``[gyro] use = "off"``.
    From an .rrd the raw samples are taken at their recorded times (``t_mono_ns``) with the
    recorded sample rate and clipping limits, so the same config gives back the recorded estimate
    exactly; ``time_s`` is then the recording's ``t`` timeline. ``rrd_out``: also a Rerun recording
    with the raw samples, the recorded estimate (``recorded/``) and the new one (``replay/``).
    The output appears only when the whole input was read: it is written beside OUT and renamed
    into place, so a malformed input leaves no half-written OUT behind.
    """
    input_path, out_path = Path(input_path), Path(out_path)
    partial = out_path.with_name(out_path.name + ".partial")
    all_ticks: list[TickBatch] = []
    if input_path.suffix.lower() == ".rrd":
        from tiltlink.rerun.reader import read_rrd

        recording = read_rrd(input_path)
        pipeline = Pipeline(config, recording.sample_rate_hz)
        blocks = _rrd_blocks(recording)
        time_origin_ns = recording.epoch_ns
        _write_csv(pipeline, blocks, partial, out_path, time_origin_ns, all_ticks)
    else:
        settings = dataclasses.replace(config.sensor.csv, path=str(input_path))
        driver = CsvSensor(settings, realtime=False)
        samples: list[SampleBlock] = []
        with driver:
            pipeline = Pipeline(config, driver.sample_rate_hz)

            def read() -> Iterator[SampleBlock]:
                while not driver.exhausted:
                    block = driver.read(0.0)
                    if rrd_out is not None:
                        samples.append(block)
                    yield block

            _write_csv(pipeline, read(), partial, out_path, 0, all_ticks)
        if rrd_out is not None:
            recording = _recording_of(input_path, samples, driver.sample_rate_hz)
    if rrd_out is not None:
        from tiltlink.rerun.reader import write_comparison

        write_comparison(rrd_out, recording, _concat_ticks(all_ticks))
    return pipeline.counters


def _write_csv(
    pipeline: Pipeline,
    blocks: Iterable[SampleBlock],
    partial: Path,
    out_path: Path,
    time_origin_ns: int,
    keep: list[TickBatch],
) -> None:
    try:
        with open(partial, "w", encoding="utf-8", newline="") as out:
            out.write(",".join(OUTPUT_COLUMNS) + "\n")
            for block in blocks:
                ticks = pipeline.process(block).ticks
                keep.append(ticks)
                if time_origin_ns:
                    ticks = dataclasses.replace(ticks, t_mono_ns=ticks.t_mono_ns - time_origin_ns)
                out.write(format_ticks(ticks))
        os.replace(partial, out_path)
    except OSError as exc:
        raise InputError(f"{out_path}: cannot write: {exc.strerror}") from exc
    finally:
        if partial.exists():
            partial.unlink()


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


def format_ticks(ticks: TickBatch) -> str:
    """Output-CSV rows (SPEC §7) for a batch of ticks."""
    if len(ticks) == 0:
        return ""
    pitch = _numbers(ticks.pitch_deg)
    columns = [
        [f"{t / 1e9:.9f}" for t in ticks.t_mono_ns.tolist()],
        pitch,
        _numbers(ticks.roll_deg),
        _numbers(np.degrees(ticks.mav_roll_rad)),
        _numbers(np.degrees(ticks.mav_pitch_rad), ticks.pitch_deg, pitch),  # theta = alpha2 = alpha3 while mz >= 0
        _numbers(ticks.norm),
        ["1" if v else "0" for v in ticks.valid.tolist()],
        [str(r) for r in ticks.reason.tolist()],
        _numbers(np.degrees(ticks.rate_frd_rad_s[:, 0])),
        _numbers(np.degrees(ticks.rate_frd_rad_s[:, 1])),
    ]
    return "\n".join(map(",".join, zip(*columns))) + "\n"


def _numbers(values: np.ndarray, known: np.ndarray | None = None, known_text: list[str] | None = None) -> list[str]:
    """repr of each value: the shortest text that reads back to the same float (repr(nan) is "nan").

    repr is most of the formatting cost (a fixed "%.6f" would halve it but loses that round trip),
    so where a value has the same bits as ``known`` (whose text is ``known_text``) that text is taken.
    """
    if known is None or known_text is None:
        return list(map(repr, values.tolist()))
    values, known = np.asarray(values, np.float64), np.asarray(known, np.float64)
    text = list(known_text)
    other = np.flatnonzero(values.view(np.int64) != known.view(np.int64))  # bits: 0.0 and -0.0 differ
    for i, value in zip(other.tolist(), values[other].tolist()):
        text[i] = repr(value)
    return text
