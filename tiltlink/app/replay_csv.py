"""`tiltlink replay`'s output CSV (docs/design.md §7): its columns, its rows, written whole and renamed into place."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np

from tiltlink.app.held_interrupts import HeldInterrupts
from tiltlink.core._kernel import ffi, lib
from tiltlink.errors import InputError, OutputError
from tiltlink.samples import SampleBlock, TickBatch

if TYPE_CHECKING:
    from tiltlink.app.replay_crosscheck import ReplayCrossCheck
    from tiltlink.core.pipeline import Pipeline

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
_LABEL_AT = 5  # valid,reason come after the first five floats (pitch_deg .. norm)
CROSSCHECK_COLUMN = "tilt_diff_deg"  # after OUTPUT_COLUMNS, when the .rrd holds the autopilot's ATTITUDEs


def write_csv(
    pipeline: Pipeline,
    blocks: Iterable[SampleBlock],
    out_path: Path | None,
    time_origin_ns: int,
    keep: list[TickBatch],
    interrupts: HeldInterrupts,
    check: ReplayCrossCheck | None = None,
    keep_difference: list[np.ndarray] | None = None,
) -> int:
    """Writes the header and a row per tick to OUT (None: stdout); returns the number of rows written.

    With ``check``, each row also has the tick's cross-check difference (``tilt_diff_deg``); a
    row then waits until its tick is judged (the autopilot's next ATTITUDE).
    """
    # A device or FIFO (/dev/null, a pipe to another program) is written as it is: renaming a file over it
    # would replace it.
    special = out_path is not None and out_path.exists() and not out_path.is_file()
    partial = None if out_path is None or special else out_path.with_name(out_path.name + ".partial")
    rows = 0
    try:
        out: TextIO
        target = partial if partial is not None else out_path
        with open(target, "w", encoding="utf-8", newline="") if target is not None else _stdout() as out:
            try:
                columns = OUTPUT_COLUMNS + ((CROSSCHECK_COLUMN,) if check is not None else ())
                with interrupts.held():
                    out.write(",".join(columns) + "\n")

                def write(ready: list[tuple[TickBatch, np.ndarray | None]]) -> None:
                    nonlocal rows
                    for ticks, difference in ready:
                        shifted = ticks
                        if time_origin_ns:
                            shifted = dataclasses.replace(ticks, t_mono_ns=ticks.t_mono_ns - time_origin_ns)
                        text = format_ticks(shifted, difference)
                        with interrupts.held():  # the rows of a block are written whole, or not at all
                            keep.append(ticks)
                            if difference is not None and keep_difference is not None:
                                keep_difference.append(difference)
                            out.write(text)
                            rows += len(ticks)

                for block in blocks:
                    ticks = pipeline.process(block).ticks
                    write(check.ticks(ticks) if check is not None else [(ticks, None)])
                if check is not None:
                    write(check.finish())
            except KeyboardInterrupt:
                interrupts.stopped = True
            except BrokenPipeError:  # --out - into `head`: the reader has what it wanted
                _silence_stdout()
                return rows
            with interrupts.held():
                out.flush()
        if partial is not None and out_path is not None:
            os.replace(partial, out_path)
    except BrokenPipeError:
        _silence_stdout()
    except OSError as exc:
        raise InputError(f"{out_path}: cannot write: {exc.strerror}") from exc
    finally:
        if partial is not None and partial.exists():
            partial.unlink()
    return rows


@contextlib.contextmanager
def _stdout() -> Iterator[TextIO]:
    yield sys.stdout  # not closed: it is the process's


def _silence_stdout() -> None:
    """After a broken pipe: stdout to /dev/null, so the interpreter's last flush raises nothing."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def format_ticks(ticks: TickBatch, difference_deg: np.ndarray | None = None) -> str:
    """Output-CSV rows (docs/design.md §7) for a batch of ticks; ``difference_deg``: the tilt_diff_deg column.

    time_s as f"{t:.9f}", every other float as Python's repr (the shortest text that reads back to the
    same float; "nan"), valid and reason as text: written by float_text.c ``tl_format_rows``.
    """
    rows = len(ticks)
    if rows == 0:
        return ""
    floats = [
        ticks.pitch_deg,
        ticks.roll_deg,
        np.degrees(ticks.mav_roll_rad),
        np.degrees(ticks.mav_pitch_rad),
        ticks.norm,
        np.degrees(ticks.rate_frd_rad_s[:, 0]),
        np.degrees(ticks.rate_frd_rad_s[:, 1]),
    ]
    if difference_deg is not None:
        floats.append(np.asarray(difference_deg, np.float64))
    values = np.ascontiguousarray(np.column_stack(floats), dtype=np.float64)
    # "valid,reason" as one label per row: 2 * the reason's number (in the order first seen) + valid
    reasons = list(dict.fromkeys(ticks.reason.tolist()))
    reason_number = np.zeros(rows, np.int64)
    for number, reason in enumerate(reasons[1:], 1):
        reason_number[ticks.reason == reason] = number
    label = 2 * reason_number + np.asarray(ticks.valid, bool)
    texts = [f"{valid},{reason}".encode() for reason in reasons for valid in (0, 1)]
    width = max(map(len, texts)) + 1
    labels = b"".join(t.ljust(width, b"\0") for t in texts)
    t_ns = np.ascontiguousarray(ticks.t_mono_ns, dtype=np.int64)
    columns = values.shape[1]
    capacity = rows * (48 + 26 * columns + width)
    out = bytearray(capacity)
    length = lib.tl_format_rows(
        ffi.from_buffer("int64_t[]", t_ns),
        ffi.from_buffer("double[]", values),
        rows,
        columns,
        _LABEL_AT,
        ffi.from_buffer("int64_t[]", label),
        labels,
        width,
        ffi.from_buffer("char[]", out),
        capacity,
    )
    if length < 0:  # not reached: the buffer is sized for the longest row
        raise OutputError("tl_format_rows: output buffer too small")
    return out[:length].decode("ascii")


__all__ = ["CROSSCHECK_COLUMN", "OUTPUT_COLUMNS", "format_ticks", "write_csv"]
