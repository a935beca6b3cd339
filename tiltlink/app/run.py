"""`tiltlink run`: the synchronous main loop that wires driver -> pipeline -> MAVLink and Rerun.

One thread does everything time-critical (read, process, publish, heartbeat); the Rerun logger
has its own worker thread behind a bounded queue, so the disk never delays MAVLink. The sensor is
opened by a third thread (``SensorLink``) with backoff, so a sensor that is missing at start or
lost later (a DriverError) never stops the loop: while it is down, HEARTBEAT says CRITICAL, no
attitude is sent, MAVLink and Rerun go on; when it is back, a fresh pipeline continues the run's
time_boot epoch.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

import numpy as np

from tiltlink.app.health import Event, Health
from tiltlink.app.outputs import CrossCheckOut, VibrationOut, announce
from tiltlink.app.run_summary import RunSummary, log_summary, merge_counters
from tiltlink.app.sdnotify import SystemdNotifier
from tiltlink.app.sensor_link import GapLog, SensorLink, lost_text
from tiltlink.app.services import Services
from tiltlink.app.status_line import StatusLine
from tiltlink.app.stream_checks import SensorWatch
from tiltlink.config import Config, SensorSettings, check_connect_target, check_regular_file
from tiltlink.core.pipeline import Pipeline, PipelineCounters
from tiltlink.drivers import Driver, DriverError, create_driver
from tiltlink.errors import ConfigError
from tiltlink.mavlink.output import MavlinkOutput
from tiltlink.rerun.logger import RerunLogger

log = logging.getLogger(__name__)

__all__ = ["LatencyProbe", "RunSummary", "frozen_heap", "run"]


def run(
    config: Config,
    *,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    status: TextIO | None = None,
    config_path: str | Path | None = None,
    latency_out: str | Path | None = None,
) -> RunSummary:
    """Runs until ``duration_s`` has passed, ``stop`` is set, or a finite source is exhausted.

    ``latency_out`` (benchmarks): record per-block read-to-MAVLink times and save them there (.npy).
    """
    probe = LatencyProbe() if latency_out is not None else None
    stop = stop or threading.Event()
    summary = RunSummary()
    start_ns = time.monotonic_ns()
    end_ns = start_ns + round(duration_s * 1e9) if duration_s is not None else None
    first_driver = create_driver(config)  # a config error (exit 2) before anything is opened
    _check_before_open(config, config_path)
    try:
        mav = MavlinkOutput(config.mavlink)  # reads the signing key file
    except ConfigError as exc:
        raise _in_file(config_path, exc) from None
    rerun = RerunLogger(config.rerun)
    sensor = SensorLink(config, first_driver)
    pipeline: Pipeline | None = None
    finished: list[PipelineCounters] = []  # the pipelines of earlier sensor connections
    notifier = SystemdNotifier.from_environment()  # under systemd: READY=1, WATCHDOG=1 from this loop
    with mav, rerun, sensor, frozen_heap(), contextlib.ExitStack() as at_exit:
        try:  # a rate known only once the sensor is open: checked before anything is sent
            _check_rate(config, config_path, sensor.first_rate_hz(_first_open_wait_s(config), stop))
        except ConfigError:
            rerun.discard()  # nothing was recorded: no empty recording left behind
            raise
        summary.rrd_path = rerun.path
        health = Health(config.mavlink, start_ns)
        services: Services | None = None
        driver: Driver | None = None
        down_reason: str | None = None  # set while the sensor is known to be lost (announced once)
        watch: SensorWatch | None = None  # stuck and sample-rate checks of the current connection
        gap_log = GapLog(config.sensor.gap_burst_s)
        described = False
        last_sample_ns: int | None = None  # time of the newest sample read (aligns reads to ticks)
        was_airborne = False
        line = StatusLine(status, rerun.path)
        vibration = VibrationOut(config)
        crosscheck = CrossCheckOut(config)
        heartbeat_period_ns = round(1e9 / config.mavlink.heartbeat_hz)
        next_heartbeat_ns = start_ns
        if notifier is not None:
            notifier.ready(time.monotonic_ns(), "running")
        while not stop.is_set():
            now = time.monotonic_ns()
            if end_ns is not None and now >= end_ns:
                break
            if notifier is not None:
                notifier.tick(now)
            if now >= next_heartbeat_ns:
                held = watch is not None and watch.down  # stuck, or a rate the filter is not built for
                mav.send_heartbeat(critical=down_reason is not None or held or health.critical(now))
                summary.heartbeats += 1
                next_heartbeat_ns += heartbeat_period_ns
                if next_heartbeat_ns < now:  # after a stall, do not burst
                    next_heartbeat_ns = now + heartbeat_period_ns
            for severity, text in rerun.take_notices():  # a Rerun log problem (logged already): one STATUSTEXT
                mav.send_statustext(severity, text)
            if driver is None:  # no sensor: MAVLink and Rerun go on, no attitude is sent
                driver = sensor.take(min(_DOWN_POLL_S, max(0.0, (next_heartbeat_ns - now) / 1e9)))
                now = time.monotonic_ns()
                if driver is None:
                    if down_reason is None and sensor.error is not None:
                        down_reason = sensor.error
                        summary.sensor_lost += 1
                        announce(
                            mav, rerun, now, Event("critical", lost_text(down_reason)), f"sensor lost: {down_reason}"
                        )
                    _poll(mav, services)
                    continue
                # Connected (again): a fresh pipeline, settled on its first sample, on the same time_boot epoch.
                current = services.params.config if services is not None else config
                epoch_ns = pipeline.epoch_ns if pipeline is not None else None
                try:
                    fresh = Pipeline(current, driver.sample_rate_hz, epoch_ns=epoch_ns)
                except ConfigError as exc:
                    if services is None:  # at start: the configuration does not fit this sensor (exit 2)
                        rerun.discard()  # nothing was recorded: no empty recording left behind
                        raise _in_file(config_path, exc) from None
                    # Reconnected at a rate the settings cannot take (a bad probe?): down again, retried.
                    sensor.lost(driver)
                    driver = None
                    log.error("sensor back, not usable: %s", exc)
                    continue
                if pipeline is not None:
                    finished.append(pipeline.counters)
                pipeline = fresh
                if vibration.wanted:
                    pipeline.enable_vibration_report()
                health = Health(current.mavlink, now)
                if watch is not None:
                    summary.sensor_stuck += watch.stuck_episodes
                    summary.rate_episodes += watch.rate_episodes
                live = current.sensor.driver not in ("sim", "csv")  # hardware can get stuck; a recording cannot
                watch = SensorWatch(current.sensor, driver.sample_rate_hz, paced=_paced(current), live=live)
                if services is None:
                    services = Services(config, config_path, driver.sample_rate_hz, pipeline, mav, health)
                    at_exit.callback(services.close)  # persisted parameters written, however the loop ends
                    announce(mav, rerun, now, Event("info", f"tiltlink started: {driver.describe()}"))
                    log.info(
                        "reading %s; MAVLink %s as component %d; Rerun %s",
                        driver.describe(),
                        config.mavlink.connect,
                        config.mavlink.component_id,
                        rerun.path or config.rerun.sink,
                    )
                else:
                    services.reconnected(pipeline, health)
                if down_reason is not None:
                    down_reason = None
                    announce(mav, rerun, now, Event("notice", "sensor back"), f"sensor back: {driver.describe()}")
            if driver.exhausted:
                break
            try:
                block = driver.read(_read_s(config.sensor, pipeline, last_sample_ns, driver.sample_rate_hz))
            except DriverError as exc:
                sensor.lost(driver)
                driver = None
                down_reason = str(exc)
                summary.sensor_lost += 1
                now = time.monotonic_ns()
                log.error("%s", exc)
                announce(mav, rerun, now, Event("critical", lost_text(down_reason)))
                continue
            if probe is not None:
                probe.read_ns = time.monotonic_ns()
            if len(block):
                last_sample_ns = int(block.t_mono_ns[-1])
            step = watch.observe(block, time.monotonic_ns())
            for event in step.events:
                announce(mav, rerun, time.monotonic_ns(), event)
            summary.stuck_samples += step.held_samples
            if step.resumed:  # back from stuck: a fresh pipeline (its filter holds the stuck value), as on reconnect
                finished.append(pipeline.counters)
                pipeline = Pipeline(pipeline.config, driver.sample_rate_hz, epoch_ns=pipeline.epoch_ns)
                health = Health(pipeline.config.mavlink, time.monotonic_ns())
                services.reconnected(pipeline, health)
            block = step.block
            airborne = mav.autopilot.airborne(time.monotonic_ns())  # the airborne guard (docs/design.md §3)
            if airborne != was_airborne:
                was_airborne = airborne
                log.info("the autopilot says %s", "airborne: accel-only ticks rejected" if airborne else "not airborne")
            pipeline.set_airborne(airborne)
            result = pipeline.process(block)
            services.observe(result.filtered_tilt_g)
            if not described and len(block):  # for an exact replay of the .rrd
                rerun.describe_sensor(driver.sample_rate_hz, block.range_low, block.range_high)
                described = True
            if pipeline.epoch_ns is not None:
                if not step.hold:  # stuck, or a rate beyond [sensor] rate_stop_factor: no attitude
                    summary.published_ticks += mav.send_ticks(result.ticks, pipeline.epoch_ns)
                if probe is not None:
                    probe.sent(result.ticks.t_mono_ns)
                rerun.log(result, pipeline.epoch_ns)
                vibration.after_block(block, pipeline, mav, rerun)
                crosscheck.after_block(result.ticks, step.hold, pipeline.epoch_ns, mav, rerun)
            now = time.monotonic_ns()
            for event in health.update(result.ticks, now) if not step.stuck else ():  # stuck: announced already
                announce(mav, rerun, now, event)
            if block.gaps:
                gap_event = gap_log.observe(block.gaps)
                if gap_event is not None:
                    log.warning("%s", gap_event.text)
                    rerun.event(now, "warning", gap_event.text)
            _poll(mav, services)
            line.update(now, pipeline, health)
        line.finish()
        if notifier is not None:
            notifier.stopping()
            notifier.close()
        if driver is not None:
            sensor.release(driver)
    # Closed now: the Rerun counters include what was still queued, the MAVLink ones are final.
    summary.rerun_dropped, summary.rerun_logged, summary.rerun_queue_peak = (
        rerun.dropped_samples,
        rerun.logged_samples,
        rerun.queue_peak,
    )
    mc = mav.counters
    summary.mavlink_sent = sum(mc.sent.values())
    summary.mavlink_not_sent = mc.unsent + mc.write_errors + mc.skipped + mc.link_down
    summary.gaps, summary.gap_lost_samples = gap_log.gaps, gap_log.lost
    if watch is not None:
        summary.sensor_stuck += watch.stuck_episodes
        summary.rate_episodes += watch.rate_episodes
    summary.counters = merge_counters([*finished, *([pipeline.counters] if pipeline is not None else [])])
    summary.wall_s = (time.monotonic_ns() - start_ns) / 1e9
    if probe is not None:
        probe.save(latency_out)
    log_summary(summary, mc, config.rerun.queue_blocks)
    return summary


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Keeps what exists once the run has started (modules, MAVLink and Rerun set up) out of the collector's way.

    A full (generation 2) collection visits every tracked object: with pymavlink's dialect, rerun
    and pyarrow loaded, one took 48 ms about 55 s into a run and held the loop for that long (the
    one 50-60 ms latency of a 60 s streaming run). ``gc.freeze()`` moves what exists now to a
    generation the collector never visits; what the run itself allocates is collected as before.
    Undone at the end, for callers that run more than once in a process. ``tiltlink bench`` times
    its in-memory throughput inside it too: collections would otherwise walk the accuracy runs'
    results, a cost of the bench process and not of the code timed (tiltlink and ahrs alike).
    """
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def _in_file(config_path: str | Path | None, exc: ConfigError) -> ConfigError:
    """The error prefixed with the config file it is about (as load_config's errors are)."""
    return ConfigError(f"{config_path}: {exc}") if config_path is not None else exc


def _check_before_open(config: Config, config_path: str | Path | None) -> None:
    """What the config alone decides, before MAVLink, Rerun or the sensor is opened (exit 2)."""
    try:
        check_connect_target("[mavlink].connect", config.mavlink.connect)
        if config.sensor.driver == "csv" and os.path.lexists(config.sensor.csv.path):
            check_regular_file(f"[sensor].csv.path = {config.sensor.csv.path!r}", config.sensor.csv.path)
        _check_rate(config, None, config.nominal_sample_rate_hz())
    except ConfigError as exc:
        raise _in_file(config_path, exc) from None


def _check_rate(config: Config, config_path: str | Path | None, sample_rate_hz: float | None) -> None:
    """Config.check_sample_rate for a known rate (cutoff below Nyquist, output rate, tracker band)."""
    if sample_rate_hz is None:
        return
    try:
        config.check_sample_rate(sample_rate_hz)
    except ConfigError as exc:
        raise _in_file(config_path, exc) from None


def _first_open_wait_s(config: Config) -> float:
    """How long the start waits for the first sensor open (a serial bridge listens probe_s to measure its rate)."""
    return _FIRST_OPEN_WAIT_S + (config.sensor.serial.probe_s if config.sensor.driver == "serial" else 0.0)


_FIRST_OPEN_WAIT_S = 3.0  # beyond this the run starts without the sensor (reported down, retried)
_DOWN_POLL_S = 0.02  # while the sensor is down, the loop wakes this often (MAVLink poll, heartbeats)


def _poll(mav: MavlinkOutput, services: Services | None) -> None:
    """MAVLink input (bounded in time, never raises for a packet), then any held-back parameter write."""
    mav.poll()
    if services is not None:
        services.after_poll()


def _read_s(settings: SensorSettings, pipeline: Pipeline, last_sample_ns: int | None, rate_hz: float) -> float:
    """How much to read next: ``block_s``, or with ``align_reads`` up to the sample that makes the next tick.

    Ticks are the only output between blocks, so a read that ends on a tick's sample sends it as
    soon as it arrives (tick age = processing time) and the loop wakes once per tick at most;
    ``block_s`` stays the longest read. The duration is a whole number of sample periods, the
    fewest that reach the tick's sample (a paced driver reads round(duration x rate) samples).
    """
    next_tick_ns = pipeline.next_tick_ns() if settings.align_reads else None
    if next_tick_ns is None or last_sample_ns is None or rate_hz <= 0:
        return settings.block_s
    samples = math.ceil((next_tick_ns - last_sample_ns) * rate_hz / 1e9 - 1e-3)  # 1e-3: ns rounding of times
    return min(settings.block_s, max(samples, 1) / rate_hz)


def _paced(config: Config) -> bool:
    """False for a source read as fast as it goes (its samples per host second say nothing of its rate)."""
    s = config.sensor
    return not ((s.driver == "sim" and not s.sim.realtime) or (s.driver == "csv" and not s.csv.realtime))


class LatencyProbe:
    """Benchmark instrument: for each block with ticks, (read done, MAVLink sent, oldest tick, newest tick) in ns.

    Read done to sent is the processing latency (pipeline + MAVLink encode and send); sent minus a
    tick's sample time adds the wait for the rest of its block. Only exists when asked for.
    """

    def __init__(self) -> None:
        self.read_ns = 0
        self._rows: list[tuple[int, int, int, int]] = []

    def sent(self, tick_t_mono_ns: np.ndarray) -> None:
        if len(tick_t_mono_ns):
            self._rows.append((self.read_ns, time.monotonic_ns(), int(tick_t_mono_ns[0]), int(tick_t_mono_ns[-1])))

    def save(self, path: str | Path) -> None:
        np.save(path, np.array(self._rows, dtype=np.int64).reshape(-1, 4))
