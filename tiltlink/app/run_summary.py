"""What a `tiltlink run` did: its counters, and the closing log lines that account for every sample."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from tiltlink.core.pipeline import PipelineCounters
from tiltlink.mavlink.connection import MavlinkCounters

log = logging.getLogger("tiltlink.app.run")  # the name `tiltlink run` logs under, whichever of its modules logs


@dataclass
class RunSummary:
    counters: PipelineCounters = field(default_factory=PipelineCounters)
    rrd_path: Path | None = None
    rerun_dropped: int = 0
    heartbeats: int = 0
    published_ticks: int = 0
    wall_s: float = 0.0
    sensor_lost: int = 0  # times the sensor was found missing or lost
    gaps: int = 0  # Gap events from the driver (lost-sample runs, FIFO overruns, device restarts)
    gap_lost_samples: int = 0
    sensor_stuck: int = 0  # stuck-sensor episodes ([sensor] stuck_s): no tilt sent while stuck
    stuck_samples: int = 0  # samples withheld from the pipeline while stuck (read, not processed)
    rate_episodes: int = 0  # sample rate beyond [sensor] rate_tolerance (or rate_stop_factor) episodes
    rerun_logged: int = 0  # samples whose batch reached the Rerun sink (after close: logged + dropped = read)
    rerun_queue_peak: int = 0  # most items waiting in the Rerun queue at once (bounded by queue_blocks)
    mavlink_sent: int = 0  # MAVLink messages written to the link
    mavlink_not_sent: int = 0  # not written: no peer, link down, write failed or skipped


def merge_counters(all_counters: list[PipelineCounters]) -> PipelineCounters:
    total = PipelineCounters()
    for c in all_counters:
        total.samples += c.samples
        total.ticks += c.ticks
        total.valid += c.valid
        total.rejected.update(c.rejected)
    return total


def log_summary(summary: RunSummary, mc: MavlinkCounters, queue_blocks: int) -> None:
    """The closing lines: what was read, processed, logged and sent, and what MAVLink input cost."""
    c = summary.counters
    log.info(
        "stopped after %.1f s: %d samples, %d ticks, %d valid, rejected %s, Rerun dropped %d samples%s%s",
        summary.wall_s,
        c.samples,
        c.ticks,
        c.valid,
        dict(c.rejected) or "none",
        summary.rerun_dropped,
        f", sensor lost {summary.sensor_lost} times, {summary.gaps} gaps"
        if summary.sensor_lost or summary.gaps
        else "",  # noqa: E501
        f", recording {summary.rrd_path}" if summary.rrd_path else "",
    )
    log.info(
        "accounting: read %d samples = Rerun logged %d + dropped %d (queue peak %d of %d); "
        "%d ticks = accepted %d + rejected %d%s; published %d; MAVLink sent %d, not sent %d; gap-lost %d samples",
        c.samples,
        summary.rerun_logged,
        summary.rerun_dropped,
        summary.rerun_queue_peak,
        queue_blocks,
        c.ticks,
        c.valid,
        c.rejected_total,
        f" ({', '.join(f'{reason} {n}' for reason, n in c.rejected.most_common())})" if c.rejected else "",
        summary.published_ticks,
        summary.mavlink_sent,
        summary.mavlink_not_sent,
        summary.gap_lost_samples,
    )
    log.info(
        "MAVLink input: received %d messages; handler errors %d; parameter sets refused %d; polls over budget %d; "
        "longest poll %.2f ms (CPU %.2f ms), parameter apply %.2f ms (CPU %.2f ms); "
        "longest ATTITUDE interval %.1f ms (CPU %.1f ms)",
        mc.received,
        mc.input_errors,
        mc.params_refused,
        mc.polls_over_budget,
        mc.poll_max_ns / 1e6,
        mc.poll_max_cpu_ns / 1e6,
        mc.apply_max_ns / 1e6,
        mc.apply_max_cpu_ns / 1e6,
        mc.attitude_interval_max_ns / 1e6,
        mc.attitude_interval_cpu_ns / 1e6,
    )
    if mc.signature_rejected:
        log.info(
            "MAVLink signing: %d received message(s) ignored in all (unsigned, another key or replayed)",
            mc.signature_rejected,
        )


__all__ = [
    "RunSummary",
    "log_summary",
    "merge_counters",
]
