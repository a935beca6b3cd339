"""`tiltlink run`: the synchronous main loop that wires driver -> pipeline -> MAVLink and Rerun.

One thread does everything time-critical (read, process, publish, heartbeat); the Rerun logger
has its own worker thread behind a bounded queue, so the disk never delays MAVLink. The sensor is
opened by a third thread (``_SensorLink``) with backoff, so a sensor that is missing at start or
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
import re
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from tiltlink.app.health import Event, Health
from tiltlink.app.sdnotify import SystemdNotifier
from tiltlink.app.stream_checks import SensorWatch
from tiltlink.config import Config, SensorSettings, check_connect_target, check_regular_file
from tiltlink.core.crosscheck import CrossCheck
from tiltlink.core.pipeline import Pipeline, PipelineCounters
from tiltlink.core.tilt import mav_roll_pitch_rad
from tiltlink.drivers import Driver, DriverError, create_driver
from tiltlink.errors import ConfigError, InputError
from tiltlink.mavlink import commands as cmd
from tiltlink.mavlink.commands import Commands
from tiltlink.mavlink.output import MavlinkOutput
from tiltlink.mavlink.params import ParamSpec, ParamTable, Persister, config_change
from tiltlink.rerun.logger import RerunLogger
from tiltlink.samples import GAP_CLOCK_JUMP, Gap, SampleBlock, TickBatch

log = logging.getLogger(__name__)

_STATUS_PERIOD_NS = 500_000_000  # terminal status line refresh
_LOG_SUMMARY_PERIOD_NS = 60_000_000_000  # periodic summary when not on a terminal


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
    sensor = _SensorLink(config, first_driver)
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
        services: _Services | None = None
        driver: Driver | None = None
        down_reason: str | None = None  # set while the sensor is known to be lost (announced once)
        watch: SensorWatch | None = None  # stuck and sample-rate checks of the current connection
        gap_log = _GapLog(config.sensor.gap_burst_s)
        described = False
        last_sample_ns: int | None = None  # time of the newest sample read (aligns reads to ticks)
        was_airborne = False
        line = _StatusLine(status, rerun.path)
        vibration = _VibrationOut(config)
        crosscheck = _CrossCheckOut(config)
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
                        _announce(mav, rerun, now, Event("critical", _lost_text(down_reason)), down_reason)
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
                    services = _Services(config, config_path, driver.sample_rate_hz, pipeline, mav, rerun, health)
                    at_exit.callback(services.close)  # persisted parameters written, however the loop ends
                    _announce(mav, rerun, now, Event("info", f"tiltlink started: {driver.describe()}"))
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
                    _announce(mav, rerun, now, Event("notice", "sensor back"))
                    log.info("sensor back: %s", driver.describe())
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
                _announce(mav, rerun, now, Event("critical", _lost_text(down_reason)))
                continue
            if probe is not None:
                probe.read_ns = time.monotonic_ns()
            if len(block):
                last_sample_ns = int(block.t_mono_ns[-1])
            step = watch.observe(block, time.monotonic_ns())
            for event in step.events:
                _announce(mav, rerun, time.monotonic_ns(), event)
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
                _announce(mav, rerun, now, event)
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
        summary.rerun_dropped = rerun.dropped_samples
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
    summary.counters = _merge_counters([*finished, *([pipeline.counters] if pipeline is not None else [])])
    summary.wall_s = (time.monotonic_ns() - start_ns) / 1e9
    if probe is not None:
        probe.save(latency_out)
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
        config.rerun.queue_blocks,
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


def _poll(mav: MavlinkOutput, services: _Services | None) -> None:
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


_STATUSTEXT_CHARS = 50


def _paced(config: Config) -> bool:
    """False for a source read as fast as it goes (its samples per host second say nothing of its rate)."""
    s = config.sensor
    return not ((s.driver == "sim" and not s.sim.realtime) or (s.driver == "csv" and not s.csv.realtime))


def _lost_text(reason: str) -> str:
    """ "sensor lost: <reason>" in one STATUSTEXT (<= 50 characters): paths shortened, hints dropped."""
    while re.search(r"\([^()]*\)", reason):  # hints in parentheses, nested too
        reason = re.sub(r"\s*\([^()]*\)", "", reason)
    reason = re.sub(r"(?<!\S)/\S*/(\S+)", r"\1", reason)  # /dev/serial/by-id/usb-X -> usb-X
    parts = reason.split(": ")
    room = _STATUSTEXT_CHARS - len("sensor lost: ")
    for first in range(len(parts)):  # the most specific tail that fits
        tail = ": ".join(parts[first:])
        if len(tail) <= room:
            return "sensor lost: " + tail
    last = parts[-1]  # too long even alone: keep its start and its end ("... does not exist")
    head = room // 2
    return "sensor lost: " + last[:head] + "~" + last[len(last) - (room - head - 1) :]


def _merge_counters(all_counters: list[PipelineCounters]) -> PipelineCounters:
    total = PipelineCounters()
    for c in all_counters:
        total.samples += c.samples
        total.ticks += c.ticks
        total.valid += c.valid
        total.rejected.update(c.rejected)
    return total


class _GapLog:
    """Counts the driver's Gap events; a burst (gaps closer than ``burst_s``) gives one warning."""

    def __init__(self, burst_s: float) -> None:
        self._burst_ns = round(burst_s * 1e9)
        self._last_ns: int | None = None
        self.gaps = 0
        self.lost = 0

    def observe(self, gaps: tuple[Gap, ...]) -> Event | None:
        self.gaps += len(gaps)
        self.lost += sum(g.lost for g in gaps)
        new_burst = self._last_ns is None or gaps[0].t_mono_ns - self._last_ns > self._burst_ns
        self._last_ns = max(g.t_mono_ns for g in gaps)
        if not new_burst:
            return None
        lost = sum(g.lost for g in gaps)
        if not lost and all(g.kind == GAP_CLOCK_JUMP for g in gaps):
            return Event("warning", "sensor clock jumped: sample times resynced")
        return Event("warning", f"sensor gap: {lost} samples lost ({gaps[0].kind})")


class _SensorLink:
    """Opens the sensor in its own thread, with backoff, so a missing or lost sensor never stops the loop.

    The first driver (created by the caller, so config errors surface at once) is opened at start;
    after a failed open the thread waits ``[sensor] reconnect_min_s``, doubling up to
    ``reconnect_max_s``, and tries a fresh driver. The main thread ``take()``s an opened driver,
    reads it, and gives it back with ``lost()`` when a read fails (it is closed, a new one opened).
    ``error`` is the last open failure since the last success. A ConfigError or InputError while
    opening is not retried: ``take()`` raises it in the main thread (exit 2).
    """

    def __init__(self, config: Config, first: Driver) -> None:
        self._config = config
        self._first: Driver | None = first
        self._lock = threading.Lock()
        self._ready: Driver | None = None
        self._opened = threading.Event()
        self._wanted = threading.Event()
        self._quit = threading.Event()
        self._fatal: BaseException | None = None
        self._attempted = threading.Event()  # the first open has succeeded or failed
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="tiltlink-sensor", daemon=True)

    def __enter__(self) -> _SensorLink:
        self._wanted.set()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._quit.set()
        self._wanted.set()
        self._thread.join(self._config.sensor.serial.timeout_s + 5.0)
        with self._lock:
            ready, self._ready = self._ready, None
        if ready is not None:
            ready.close()

    def take(self, timeout_s: float) -> Driver | None:
        self._opened.wait(timeout_s)
        with self._lock:
            if self._fatal is not None:
                raise self._fatal
            driver, self._ready = self._ready, None
            self._opened.clear()
        return driver

    def first_rate_hz(self, timeout_s: float, stop: threading.Event) -> float | None:
        """Waits (at most timeout_s, or until stop) for the first open: the opened sensor's rate, or None
        when it failed or takes longer. Raises the ConfigError or InputError of the open."""
        deadline_s = time.monotonic() + timeout_s
        while not self._attempted.wait(0.05) and not stop.is_set() and time.monotonic() < deadline_s:
            pass
        with self._lock:
            if self._fatal is not None:
                raise self._fatal
            return self._ready.sample_rate_hz if self._ready is not None else None

    def lost(self, driver: Driver) -> None:
        """The driver failed: it is closed and a fresh one opened."""
        self.release(driver)
        self.error = None
        self._wanted.set()

    @staticmethod
    def release(driver: Driver) -> None:
        """Closes a driver taken from ``take()`` (at the end of the run, or when it failed)."""
        try:
            driver.close()
        except DriverError as exc:
            log.debug("closing the sensor: %s", exc)

    def _run(self) -> None:
        settings = self._config.sensor
        delay_s = settings.reconnect_min_s
        while not self._quit.is_set():
            self._wanted.wait()
            if self._quit.is_set():
                return
            driver, self._first = self._first or create_driver(self._config), None
            try:
                driver.open()
            except DriverError as exc:
                with contextlib.suppress(DriverError):
                    driver.close()
                self.error = str(exc)
                self._attempted.set()
                log.debug("sensor open failed, next try in %.2f s: %s", delay_s, exc)
                self._quit.wait(delay_s)
                delay_s = min(2 * delay_s, settings.reconnect_max_s)
                continue
            except BaseException as exc:  # a config or input error: not retried, the main thread raises it
                with self._lock:
                    self._fatal = exc
                self._opened.set()
                self._attempted.set()
                return
            if self._quit.is_set():
                driver.close()
                return
            delay_s = settings.reconnect_min_s
            self._wanted.clear()
            with self._lock:
                self._ready = driver
            self._opened.set()
            self._attempted.set()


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


class _VibrationOut:
    """The vibration report (issue 8): Rerun ``vibration/`` entities every 0.1 s of sample time while
    logging, MAVLink VIBRATION at [mavlink] vibration_hz (0: off), both from Pipeline.vibration_report()."""

    RERUN_PERIOD_NS = 100_000_000

    def __init__(self, config: Config) -> None:
        self._rerun = config.rerun.sink != "off"
        hz = config.mavlink.vibration_hz
        self._mav_period_ns = round(1e9 / hz) if hz > 0 else 0
        self._next_rerun_ns: int | None = None
        self._next_mav_ns: int | None = None

    @property
    def wanted(self) -> bool:
        return self._rerun or self._mav_period_ns > 0

    def after_block(self, block: SampleBlock, pipeline: Pipeline, mav: MavlinkOutput, rerun: RerunLogger) -> None:
        if not self.wanted or not len(block) or pipeline.epoch_ns is None:
            return
        t = int(block.t_mono_ns[-1])
        rerun_due = self._rerun and (self._next_rerun_ns is None or t >= self._next_rerun_ns)
        mav_due = self._mav_period_ns > 0 and (self._next_mav_ns is None or t >= self._next_mav_ns)
        if not (rerun_due or mav_due):
            return
        report = pipeline.vibration_report()
        if rerun_due:
            rerun.log_vibration(t, pipeline.epoch_ns, report)
            self._next_rerun_ns = t + self.RERUN_PERIOD_NS
        if mav_due:
            mav.send_vibration(report, t, pipeline.epoch_ns)
            self._next_mav_ns = t + self._mav_period_ns


class _CrossCheckOut:
    """Issue 20: tiltlink's ticks against the autopilot's ATTITUDE (tiltlink/core/crosscheck.py).

    The autopilot's ATTITUDEs heard by the last poll (host arrival time) go in before a block's
    ticks; warnings and recoveries become STATUSTEXT, reports NAMED_VALUE_FLOAT TILT_DIFF, and the
    judged ticks the Rerun entities angles/autopilot/ and crosscheck/. Ticks held back (a stuck
    sensor) count as invalid. ``[crosscheck] enabled = false``: nothing.
    """

    def __init__(self, config: Config) -> None:
        self._check = CrossCheck(config.crosscheck) if config.crosscheck.enabled else None
        self._rerun = config.rerun.sink != "off"  # off: the Rerun rows are not made (log_crosscheck drops them)

    def after_block(self, ticks: TickBatch, hold: bool, epoch_ns: int, mav: MavlinkOutput, rerun: RerunLogger) -> None:
        check = self._check
        if check is None:
            return
        heard = mav.take_autopilot_attitudes()
        taken = None
        if heard:
            taken = tuple(np.array(column) for column in zip(*heard))  # host ns, roll rad, pitch rad
            check.attitude(*taken)
        valid = np.zeros(len(ticks), dtype=bool) if hold else ticks.valid
        out = check.process(ticks.t_mono_ns, ticks.m_tilt, valid)
        for event in out.events:
            _announce(mav, rerun, time.monotonic_ns(), Event(event.severity, event.text))
        for t_ns, difference_deg in out.reports:
            mav.send_tilt_diff(t_ns, epoch_ns, difference_deg)
        if self._rerun and (len(out) or taken is not None):  # the ATTITUDEs too: a replay of the .rrd redoes it
            with np.errstate(invalid="ignore"):
                roll, pitch = mav_roll_pitch_rad(out.autopilot_tilt)
            rerun.log_crosscheck(out.t_ns, epoch_ns, np.degrees(roll), np.degrees(pitch), out.difference_deg, taken)


def _announce(mav: MavlinkOutput, rerun: RerunLogger, now_ns: int, event: Event, lost: str | None = None) -> None:
    """Logs, sends (STATUSTEXT) and records an event; ``lost``: the full reason for the log ("sensor lost: ...")."""
    level = {"critical": logging.CRITICAL, "error": logging.ERROR, "warning": logging.WARNING}.get(
        event.severity, logging.INFO
    )
    log.log(level, "%s", event.text if lost is None else f"sensor lost: {lost}")  # the log has room for the path
    mav.send_statustext(event.severity, event.text)
    rerun.event(
        now_ns, "warning" if level == logging.WARNING else ("error" if level > logging.WARNING else "info"), event.text
    )


class _StatusLine:
    """One live line on a terminal; a periodic log line otherwise.

    The angles shown are those of a valid tick since the last refresh; while none was valid (at
    start, or every tick rejected) they are ``---`` with the reason, e.g. ``---  (norm_high)``.
    """

    def __init__(self, stream: TextIO | None, rrd_path: Path | None) -> None:
        self._stream = stream if stream is not None and stream.isatty() else None
        self._rrd = str(rrd_path) if rrd_path else "off"
        self._next_ns = 0
        self._period_ns = _STATUS_PERIOD_NS if self._stream else _LOG_SUMMARY_PERIOD_NS
        self._last_samples = 0
        self._last_ns: int | None = None
        self._last_valid = 0
        self._last_rejected: Counter[str] = Counter()
        self._shown = False

    def update(self, now_ns: int, pipeline: Pipeline, health: Health) -> None:
        if now_ns < self._next_ns:
            return
        self._next_ns = now_ns + self._period_ns
        c = pipeline.counters
        if c.samples < self._last_samples:  # a new pipeline (the sensor reconnected): count afresh
            self._last_samples, self._last_valid, self._last_rejected = 0, 0, Counter()
        have_rate = self._last_ns is not None and now_ns > self._last_ns
        rate = (c.samples - self._last_samples) * 1e9 / (now_ns - self._last_ns) if have_rate else 0.0
        self._last_samples, self._last_ns = c.samples, now_ns
        top = health.dominant_reason()
        text = (
            f"{rate:7.1f} Hz  {self._angles(pipeline)}  "
            f"rejected {health.rejected_percent():5.1f}%{f' ({top})' if top else ''}  log {self._rrd}"
        )
        if self._stream is not None:
            self._stream.write("\r\x1b[K" + text)
            self._stream.flush()
            self._shown = True
        elif have_rate:  # a service logs a summary line once a minute, from the second one on
            log.info("%s", text)

    def _angles(self, pipeline: Pipeline) -> str:
        """The last valid angles if a tick since the last refresh was valid, else ``---`` and why not."""
        c = pipeline.counters
        new_valid = c.valid - self._last_valid
        new_rejected = c.rejected - self._last_rejected
        self._last_valid, self._last_rejected = c.valid, Counter(c.rejected)
        last = pipeline.last_valid_tick
        if new_valid > 0 and last is not None:
            pitch, roll = last
            return f"pitch {pitch:+7.2f}°  roll {roll:+7.2f}°"
        if new_rejected:
            reason = new_rejected.most_common(1)[0][0]
        else:
            reason = "starting" if not c.ticks else "no new tick"
        return f"---  ({reason})".ljust(29)  # the width of the angles, so the rest of the line stays put

    def finish(self) -> None:
        if self._stream is not None and self._shown:
            self._stream.write("\n")
            self._stream.flush()


class _Services:
    """MAVLink parameters and commands of a running tiltlink: accepted sets are applied at once.

    A parameter set reconfigures the pipeline (no restart, no jump), the MAVLink output (message
    switches) and the health thresholds, and is written to the config file when
    ``[mavlink] persist_params`` is on. MAV_CMD_PREFLIGHT_CALIBRATION (level) sets the trim
    parameters from the last second of filtered samples.
    """

    _LEVEL_WINDOW_S = 1.0

    def __init__(
        self,
        config: Config,
        config_path: str | Path | None,
        sample_rate_hz: float,
        pipeline: Pipeline,
        mav: MavlinkOutput,
        rerun: RerunLogger,
        health: Health,
    ) -> None:
        self._config_path = Path(config_path) if config_path is not None else None
        self._pipeline, self._mav, self._rerun, self._health = pipeline, mav, rerun, health
        self._recent: deque[np.ndarray] = deque()
        self._recent_samples = 0
        self._window = max(1, round(self._LEVEL_WINDOW_S * sample_rate_hz))
        self._persister = Persister(self._config_path) if self._config_path is not None else None
        self.params = ParamTable(config, sample_rate_hz, on_change=self._apply)
        self.commands = Commands(mav.intervals, mav.request_message, self._level)
        mav.attach(self.params, self.commands, tick_period_us=pipeline.tick_period_ns // 1000)
        if config.mavlink.persist_params and self._config_path is None:
            log.warning("[mavlink] persist_params is on but no --config file was given: parameter sets are not saved")

    def reconnected(self, pipeline: Pipeline, health: Health) -> None:
        """The sensor came back: parameter sets now reconfigure the new pipeline and health."""
        self._pipeline, self._health = pipeline, health
        self._recent.clear()
        self._recent_samples = 0
        self._mav.set_tick_period_us(pipeline.tick_period_ns // 1000)

    def observe(self, filtered_tilt_g: np.ndarray) -> None:
        """Keeps the last second of filtered samples for the level calibration."""
        if len(filtered_tilt_g) == 0:
            return
        self._recent.append(filtered_tilt_g)
        self._recent_samples += len(filtered_tilt_g)
        while self._recent and self._recent_samples - len(self._recent[0]) >= self._window:
            self._recent_samples -= len(self._recent.popleft())

    def _apply(self, config: Config, specs: tuple[ParamSpec, ...]) -> None:
        self._pipeline.reconfigure(config)
        self._mav.update_settings(config.mavlink)
        self._mav.set_tick_period_us(self._pipeline.tick_period_ns // 1000)
        self._health.settings = config.mavlink
        if self._persister is not None and config.mavlink.persist_params:
            self._persister.note(config_change(specs, config))
            self._persister.write_due()

    def after_poll(self) -> None:
        """Writes persisted parameter sets held back by the rate limit, once it allows."""
        if self._persister is not None:
            self._persister.write_due()

    def close(self) -> None:
        """The end of the run (SIGTERM included): the last accepted parameter values reach the file."""
        if self._persister is not None:
            self._persister.flush()
            if self._persister.writes:
                log.info("parameter changes written to %s: %d writes", self._persister.path, self._persister.writes)

    def _level(self) -> int:
        """MAV_CMD_PREFLIGHT_CALIBRATION, board level: the trim that makes the vehicle read level now."""
        from tiltlink.calibration import level_trim_deg  # issue 3's level step (docs/design.md §1 trim)

        if self._recent_samples < self._window // 2:
            log.warning("level calibration: not enough samples yet")
            return cmd.MAV_RESULT_TEMPORARILY_REJECTED
        m = np.concatenate(list(self._recent))
        m = m[np.all(np.isfinite(m), axis=1)]
        delta_u = self.params.config.calibration.delta_u
        norm = np.linalg.norm(m, axis=1)
        if len(m) < self._window // 2 or not np.all(np.abs(norm - 1) < delta_u):
            log.warning("level calibration failed: the vehicle is not at rest (|m| outside 1 +/- delta_u)")
            return cmd.MAV_RESULT_FAILED
        mount = self.params.config.mount
        try:
            roll_deg, pitch_deg = level_trim_deg(m, mount.trim_roll_deg, mount.trim_pitch_deg)
        except InputError as exc:
            log.warning("%s", exc)
            return cmd.MAV_RESULT_FAILED
        roll = self.params.set("TILT_TRIM_ROLL", roll_deg)
        pitch = self.params.set("TILT_TRIM_PITCH", pitch_deg)
        if not (roll and roll.accepted and pitch and pitch.accepted):
            return cmd.MAV_RESULT_FAILED
        log.info("level calibration: trim roll %.3f deg, pitch %.3f deg", roll.value, pitch.value)
        for outcome in (roll, pitch):  # the protocol: a changed parameter is announced to every GCS
            self._mav.send_param(outcome.index)
        return cmd.MAV_RESULT_ACCEPTED
