"""Where the Rerun recordings go: the folder, the file names, the segments of a rotation, the size cap."""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path

from tiltlink.config import RerunSettings
from tiltlink.errors import OutputError

_log = logging.getLogger(__name__)

MB = 1_000_000  # [rerun] rotate_mb, max_total_mb, live_memory_mb: decimal megabytes, as SD cards are sold
# The names tiltlink gives its recordings in [rerun] dir: the only files the total-size cap may delete.
SEGMENT_NAME = re.compile(r"tiltlink-\d{8}T\d{6}Z(-\d+)?\.rrd")


def utc_stamp() -> str:
    """Wall-clock UTC time for a file name, e.g. 20261213T121500Z (a name, not an interval)."""
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def unique_name(folder: Path) -> Path:
    """tiltlink-<UTC>.rrd in ``folder``, numbered when a recording of the same second exists."""
    path = folder / f"tiltlink-{utc_stamp()}.rrd"
    n = 1
    while path.exists():  # two recordings within a second: do not overwrite the first
        n += 1
        path = folder / f"tiltlink-{utc_stamp()}-{n}.rrd"
    return path


def first_path(settings: RerunSettings) -> Path:
    """The first file's path; a missing folder is created. OutputError names the folder and the setting."""
    key = "[rerun] path" if settings.path else "[rerun] dir"
    folder = Path(settings.path).parent if settings.path else Path(settings.dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot create the Rerun log folder ({key}): {exc.strerror or exc}") from exc
    if not folder.is_dir():
        raise OutputError(f"{folder}: the Rerun log folder ({key}) is not a directory")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{folder}: the Rerun log folder ({key}) is not writable")
    return Path(settings.path) if settings.path else unique_name(folder)


def segment_path(settings: RerunSettings, started: int) -> Path:
    """The next segment after ``started`` files: a fresh name in [rerun] dir, or <stem>-<n>.rrd beside [rerun] path."""
    if settings.path:
        first = Path(settings.path)
        return first.with_name(f"{first.stem}-{started + 1}{first.suffix or '.rrd'}")
    return unique_name(Path(settings.dir))


def prune(settings: RerunSettings, current: Path, segments: Sequence[Path], largest_segment: int) -> list[str]:
    """Deletes the oldest recordings while the folder's total exceeds [rerun] max_total_mb; their names.

    Only files tiltlink names (tiltlink-<UTC>.rrd in [rerun] dir; with [rerun] path, the ``segments``
    of this run), never ``current``. Room is kept for the current segment to grow as big as the others
    (rotate_mb, plus the layout, static data and footer every segment carries, ~0.1 MB).
    """
    cap = settings.max_total_mb * MB
    if cap <= 0:
        return []
    folder = current.parent
    if settings.path:
        candidates = [p for p in segments if p != current]
    else:
        try:
            candidates = [p for p in folder.iterdir() if SEGMENT_NAME.fullmatch(p.name) and p != current]
        except OSError as exc:
            _log.warning("Rerun log: cannot list %s to keep it under [rerun] max_total_mb: %s", folder, exc)
            return []
    sized = []
    for p in candidates:
        try:
            st = p.stat()
        except OSError:
            continue
        sized.append((st.st_mtime_ns, p.name, p, st.st_size))
    sized.sort()
    try:
        size_now = current.stat().st_size
    except OSError:
        return []
    budget = cap - max(size_now, settings.rotate_mb * MB, largest_segment)
    total = sum(size for *_, size in sized)
    deleted = []
    for _mtime, _name, p, size in sized:
        if total <= budget:
            break
        try:
            p.unlink()
        except OSError as exc:
            _log.warning("Rerun log: cannot delete %s (over [rerun] max_total_mb): %s", p, exc)
            continue
        total -= size
        deleted.append(p.name)
    if deleted:
        _log.info(
            "Rerun log: deleted %d oldest recording(s) to stay under [rerun] max_total_mb = %g: %s",
            len(deleted),
            settings.max_total_mb,
            ", ".join(deleted),
        )
    return deleted


__all__ = ["MB", "SEGMENT_NAME", "first_path", "prune", "segment_path", "unique_name", "utc_stamp"]
