"""RerunLogger against real .rrd files, read back with rr.chunk.RrdReader and checked by `rerun rrd verify`."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from tiltlink.config import RerunSettings
from tiltlink.errors import OutputError
from tiltlink.rerun import faults as rerun_faults
from tiltlink.rerun import logger as rerun_log
from tiltlink.rerun.logger import RerunLogger
from tiltlink.samples import (
    REASON_CLIPPED,
    REASON_MOVING,
    REASON_NORM_HIGH,
    REASON_NORM_LOW,
    BlockResult,
    SampleBlock,
    TickBatch,
)

REPO = Path(__file__).resolve().parents[1]
RATE_HZ = 400.0
EPOCH_NS = 7_000_000_123  # an arbitrary host monotonic start, not a round number


def make_result(rng: np.random.Generator, t0_ns: int, n: int = 40, every: int = 8, temp: bool = True) -> BlockResult:
    """A block of n samples at RATE_HZ with a tick every `every` samples; some ticks rejected."""
    t = t0_ns + np.round(np.arange(n) * 1e9 / RATE_HZ).astype(np.int64) + rng.integers(0, 1000, n)
    t = np.maximum.accumulate(t)
    raw = rng.normal([1.5, 1.5, 1.8], 0.3, (n, 3))
    block = SampleBlock(t, raw, temp_c=rng.normal(25.0, 0.5, n) if temp else None)
    tick_t = t[::every]
    k = len(tick_t)
    reason = rng.choice(["", "", "", REASON_NORM_LOW, REASON_NORM_HIGH, REASON_CLIPPED, REASON_MOVING], k)
    q = rng.normal(size=(k, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    m = rng.normal([0, 0, 1], 0.1, (k, 3))
    ticks = TickBatch(
        t_mono_ns=tick_t,
        m_tilt=m,
        pitch_deg=rng.uniform(-180, 180, k),
        roll_deg=rng.uniform(-180, 180, k),
        mav_roll_rad=rng.uniform(-np.pi, np.pi, k),
        mav_pitch_rad=rng.uniform(-np.pi / 2, np.pi / 2, k),
        quaternion=q,
        rate_frd_rad_s=rng.normal(0, 0.1, (k, 3)),
        norm=np.linalg.norm(m, axis=1),
        valid=reason == "",
        reason=reason,
        motion_deg=np.where(np.arange(k) % 3 == 0, np.nan, rng.uniform(0.0, 8.0, k)),
    )
    return BlockResult(block, raw / 3.0, raw / 3.1, ticks)


def make_results(seed: int, blocks: int, n: int = 40, **kwargs: object) -> list[BlockResult]:
    rng = np.random.default_rng(seed)
    block_ns = int(n * 1e9 / RATE_HZ)
    return [make_result(rng, EPOCH_NS + 1_000_000 + i * block_ns, n=n, **kwargs) for i in range(blocks)]  # type: ignore[arg-type]


def read_entity(path: Path, entity: str, component: str = "Scalars:scalars") -> dict[str, np.ndarray]:
    """Temporal rows of one entity: t (int64 ns), t_mono_ns (int64) and values (rows x width), by t_mono_ns."""
    t, mono, values = [], [], []
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path != "/" + entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        t.append(batch.column("t").cast(pa.int64()).to_numpy())
        mono.append(batch.column("t_mono_ns").to_numpy())
        column = batch.column(component)
        flat = column.flatten()
        if pa.types.is_fixed_size_list(flat.type):
            flat = flat.flatten()
        values.append(flat.to_numpy(zero_copy_only=False).reshape(len(column), -1))
    if not t:
        return {"t": np.zeros(0, np.int64), "t_mono_ns": np.zeros(0, np.int64), "values": np.zeros((0, 0))}
    mono_all = np.concatenate(mono)
    order = np.argsort(mono_all, kind="stable")
    return {"t": np.concatenate(t)[order], "t_mono_ns": mono_all[order], "values": np.concatenate(values)[order]}


def entity_paths(path: Path) -> set[str]:
    return {chunk.entity_path for chunk in rr.chunk.RrdReader(path).stream()}


def rerun_cli() -> str:
    candidate = Path(sys.executable).parent / "rerun"
    found = str(candidate) if candidate.exists() else shutil.which("rerun")
    assert found, "the rerun CLI is not installed next to the test interpreter"
    return found


def write_recording(tmp_path: Path, results: list[BlockResult], **settings: object) -> tuple[RerunLogger, Path]:
    logger = RerunLogger(RerunSettings(sink="file", path=str(tmp_path / "run.rrd"), batch_s=0.2, **settings))  # type: ignore[arg-type]
    path = logger.open()
    assert path == tmp_path / "run.rrd"
    logger.event(EPOCH_NS + 5, "info", "started")
    for result in results:
        logger.log(result, EPOCH_NS)
    logger.event(EPOCH_NS + 10**9, "warning", "rejected share 30 %")
    logger.close()
    return logger, path


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[RerunLogger, Path, list[BlockResult]]:
    results = make_results(seed=11, blocks=60)
    # One sample that must survive bit for bit although it is not finite.
    results[3].block.accel_raw[5] = [np.nan, np.inf, -0.0]
    logger, path = write_recording(tmp_path_factory.mktemp("rec"), results)
    return logger, path, results


# ----------------------------------------------------------------------------- file sink content


def test_sensor_raw_round_trips_exactly(recording: tuple[RerunLogger, Path, list[BlockResult]]) -> None:
    logger, path, results = recording
    t_mono = np.concatenate([r.block.t_mono_ns for r in results])
    raw = np.concatenate([r.block.accel_raw for r in results])
    got = read_entity(path, "sensor/raw")
    np.testing.assert_array_equal(got["t_mono_ns"], t_mono)
    np.testing.assert_array_equal(got["t"], t_mono - EPOCH_NS)
    assert got["values"].dtype == np.float64
    assert got["values"].tobytes() == raw.tobytes()  # bit for bit, NaN, inf and -0.0 included
    assert logger.logged_samples == len(t_mono)
    assert logger.dropped_samples == 0


def test_sensor_rate_entities_and_temperature(recording: tuple[RerunLogger, Path, list[BlockResult]]) -> None:
    _, path, results = recording
    t_mono = np.concatenate([r.block.t_mono_ns for r in results])
    for entity, expected in (
        ("accel/tilt", np.concatenate([r.accel_tilt_g for r in results])),
        ("accel/filtered", np.concatenate([r.filtered_tilt_g for r in results])),
        ("sensor/temp_c", np.concatenate([r.block.temp_c for r in results])[:, None]),
    ):
        got = read_entity(path, entity)
        np.testing.assert_array_equal(got["t_mono_ns"], t_mono, err_msg=entity)
        np.testing.assert_array_equal(got["values"], expected, err_msg=entity)


def test_per_tick_entities_have_the_right_counts(recording: tuple[RerunLogger, Path, list[BlockResult]]) -> None:
    _, path, results = recording
    ticks_t = np.concatenate([r.ticks.t_mono_ns for r in results])
    valid = np.concatenate([r.ticks.valid for r in results])
    norm = np.concatenate([r.ticks.norm for r in results])
    got = read_entity(path, "health/norm")
    np.testing.assert_array_equal(got["t_mono_ns"], ticks_t)
    np.testing.assert_array_equal(got["values"][:, 0], norm)

    pitch = np.concatenate([r.ticks.pitch_deg for r in results])[valid]
    mav_roll = np.degrees(np.concatenate([r.ticks.mav_roll_rad for r in results])[valid])
    roll_rate = np.degrees(np.concatenate([r.ticks.rate_frd_rad_s for r in results])[valid, 0])
    np.testing.assert_array_equal(read_entity(path, "angles/paper/pitch_deg")["values"][:, 0], pitch)
    np.testing.assert_allclose(read_entity(path, "angles/mav/roll_deg")["values"][:, 0], mav_roll, rtol=1e-15)
    np.testing.assert_allclose(read_entity(path, "rates/roll_deg_s")["values"][:, 0], roll_rate, rtol=1e-15)
    for entity in ("angles/paper/roll_deg", "angles/mav/pitch_deg", "rates/pitch_deg_s"):
        got = read_entity(path, entity)
        np.testing.assert_array_equal(got["t_mono_ns"], ticks_t[valid], err_msg=entity)
        np.testing.assert_array_equal(got["t"], ticks_t[valid] - EPOCH_NS, err_msg=entity)


def test_rejected_ticks_are_under_their_reason(recording: tuple[RerunLogger, Path, list[BlockResult]]) -> None:
    _, path, results = recording
    ticks_t = np.concatenate([r.ticks.t_mono_ns for r in results])
    reason = np.concatenate([r.ticks.reason for r in results])
    norm = np.concatenate([r.ticks.norm for r in results])
    present = sorted(set(reason) - {""})
    assert present == sorted([REASON_CLIPPED, REASON_MOVING, REASON_NORM_HIGH, REASON_NORM_LOW])
    for name in present:
        got = read_entity(path, f"health/rejected/{name}")
        np.testing.assert_array_equal(got["t_mono_ns"], ticks_t[reason == name], err_msg=name)
        np.testing.assert_array_equal(got["values"][:, 0], norm[reason == name], err_msg=name)
    assert "/health/rejected/nonfinite" not in entity_paths(path)
    # The static style names the series after its reason, as points.
    styles = [
        c.to_record_batch()
        for c in rr.chunk.RrdReader(path).stream()
        if c.entity_path == f"/health/rejected/{present[0]}" and c.is_static
    ]
    assert styles and styles[0].column("SeriesPoints:names").to_pylist() == [[present[0]]]


def test_rejected_counts_by_reason_and_the_motion_statistic(
    recording: tuple[RerunLogger, Path, list[BlockResult]],
) -> None:
    _, path, results = recording
    ticks_t = np.concatenate([r.ticks.t_mono_ns for r in results])
    reason = np.concatenate([r.ticks.reason for r in results])
    motion = np.concatenate([r.ticks.motion_deg for r in results])
    for name in sorted(set(reason) - {""}):
        got = read_entity(path, f"health/rejected_count/{name}")
        np.testing.assert_array_equal(got["t_mono_ns"], ticks_t[reason == name], err_msg=name)
        np.testing.assert_array_equal(got["values"][:, 0], np.arange(1, int((reason == name).sum()) + 1), err_msg=name)
    got = read_entity(path, "health/motion_deg")
    known = np.isfinite(motion)
    assert 0 < known.sum() < len(motion)
    np.testing.assert_array_equal(got["t_mono_ns"], ticks_t[known])
    np.testing.assert_array_equal(got["values"][:, 0], motion[known])


def test_orientation_is_decimated_and_in_xyzw_order(recording: tuple[RerunLogger, Path, list[BlockResult]]) -> None:
    _, path, results = recording
    ticks_t = np.concatenate([r.ticks.t_mono_ns for r in results])
    valid = np.concatenate([r.ticks.valid for r in results])
    q_wxyz = np.concatenate([r.ticks.quaternion for r in results])
    m = np.concatenate([r.ticks.m_tilt for r in results])
    got = read_entity(path, "world/sensor", "Transform3D:quaternion")
    duration_s = (ticks_t[-1] - ticks_t[0]) / 1e9
    assert 0 < len(got["t_mono_ns"]) <= duration_s * 10.0 + 2  # orientation_hz = 10
    assert np.all(np.diff(got["t_mono_ns"]) > 0)
    index = np.searchsorted(ticks_t, got["t_mono_ns"])
    np.testing.assert_array_equal(ticks_t[index], got["t_mono_ns"])
    assert np.all(valid[index])
    np.testing.assert_allclose(got["values"], q_wxyz[index][:, [1, 2, 3, 0]], rtol=1e-6, atol=1e-7)  # float32
    gravity = read_entity(path, "world/sensor/gravity", "Arrows3D:vectors")
    np.testing.assert_array_equal(gravity["t_mono_ns"], got["t_mono_ns"])
    np.testing.assert_allclose(gravity["values"], m[index] * [-1, 1, 1], rtol=1e-6)  # FLU specific force -> FRD g


def test_events_static_geometry_and_blueprint(recording: tuple[RerunLogger, Path, list[BlockResult]]) -> None:
    _, path, _ = recording
    rows = [c.to_record_batch() for c in rr.chunk.RrdReader(path).stream() if c.entity_path == "/events"]
    texts = [t for b in rows for t in b.column("TextLog:text").to_pylist()]
    levels = [t for b in rows for t in b.column("TextLog:level").to_pylist()]
    assert sorted(zip(texts, levels, strict=True)) == [(["rejected share 30 %"], ["WARN"]), (["started"], ["INFO"])]
    times = sorted(t for b in rows for t in b.column("t").cast(pa.int64()).to_pylist())
    assert times == [5, 10**9]
    paths = entity_paths(path)
    assert {"/world", "/world/sensor/board", "/world/sensor/axes"} <= paths
    reader = rr.chunk.RrdReader(path)
    assert reader.blueprints(), "no default blueprint stored in the recording"
    views = []
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            views += [v[0] for v in batch.column("ViewBlueprint:class_identifier").to_pylist() if v]
    assert sorted(views) == ["3D", "TextLog"] + ["TimeSeries"] * 10  # with the cross-check view (issue 20)


def test_rrd_verify_passes_after_close(recording: tuple[RerunLogger, Path, list[BlockResult]]) -> None:
    _, path, _ = recording
    done = subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


# ----------------------------------------------------------------------------- lifecycle and queue


def test_default_file_name_in_dir_and_idempotent_close(tmp_path: Path) -> None:
    folder = tmp_path / "logs" / "deeper"
    with RerunLogger(RerunSettings(sink="file", dir=str(folder))) as logger:
        logger.log(make_results(seed=2, blocks=1, temp=False)[0], EPOCH_NS)
    logger.close()
    assert logger.path is not None and logger.path.parent == folder
    assert re.fullmatch(r"tiltlink-\d{8}T\d{6}Z\.rrd", logger.path.name)
    assert logger.logged_samples == 40
    assert "/sensor/temp_c" not in entity_paths(logger.path)  # only when the driver reports a temperature
    logger.log(make_results(seed=3, blocks=1)[0], EPOCH_NS)  # after close: counted, never raised
    assert logger.dropped_samples == 40


def test_crosscheck_rows_with_nothing_to_log_take_no_queue_place(tmp_path: Path) -> None:
    logger = RerunLogger(RerunSettings(sink="file", path=str(tmp_path / "cc.rrd"), batch_s=5.0, queue_blocks=1))
    logger.open()
    nan = np.full(2, np.nan)
    for i in range(20):  # no autopilot heard: every judged tick is stale, nothing to log
        t = EPOCH_NS + np.array([2 * i, 2 * i + 1]) * 20_000_000
        logger.log_crosscheck(t, EPOCH_NS, nan, nan, nan, (np.zeros(0, np.int64), np.zeros(0), np.zeros(0)))
    assert logger.dropped_events == 0  # they used to fill the queue (crowding out samples and events)
    compared = EPOCH_NS + 10**9
    logger.log_crosscheck(np.array([compared]), EPOCH_NS, np.array([np.nan]), np.array([np.nan]), np.array([1.25]))
    logger.close()
    assert logger.dropped_events == 0
    path = tmp_path / "cc.rrd"
    difference = read_entity(path, "crosscheck/difference_deg")
    assert difference["t_mono_ns"].tolist() == [compared] and difference["values"].tolist() == [[1.25]]
    assert len(read_entity(path, "angles/autopilot/roll_deg")["t"]) == 0  # only its static style


def test_odd_blocks_one_sample_no_ticks_empty(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    results = [make_result(rng, EPOCH_NS + i * 2_500_000, n=1, every=1) for i in range(300)]  # 1 sample, 1 tick
    quiet = make_result(rng, EPOCH_NS + 10**9, n=16, every=4)
    no_ticks = {f.name: np.asarray(getattr(quiet.ticks, f.name))[:0] for f in dataclasses.fields(TickBatch)}
    results.append(dataclasses.replace(quiet, ticks=TickBatch(**no_ticks)))
    empty = make_result(rng, EPOCH_NS + 2 * 10**9, n=8, every=4)
    results.append(
        BlockResult(
            SampleBlock(np.zeros(0, np.int64), np.zeros((0, 3))), np.zeros((0, 3)), np.zeros((0, 3)), empty.ticks
        )
    )
    logger, path = write_recording(tmp_path, results)
    t_mono = np.concatenate([r.block.t_mono_ns for r in results])
    got = read_entity(path, "sensor/raw")
    np.testing.assert_array_equal(got["t_mono_ns"], t_mono)
    np.testing.assert_array_equal(got["values"], np.concatenate([r.block.accel_raw for r in results]))
    assert len(read_entity(path, "health/norm")["t"]) == sum(len(r.ticks) for r in results)
    assert logger.logged_samples == len(t_mono) and logger.dropped_samples == 0


def test_queue_full_drops_are_counted_and_log_never_waits(tmp_path: Path) -> None:
    logger = RerunLogger(RerunSettings(sink="file", path=str(tmp_path / "q.rrd"), batch_s=0.05, queue_blocks=2))
    release = threading.Event()
    send_batch = logger._send_batch

    def held_send(*args: object) -> None:  # the worker stalls in its first send, as on a stuck disk
        release.wait(timeout=20)
        send_batch(*args)  # type: ignore[arg-type]

    logger._send_batch = held_send  # type: ignore[method-assign]
    logger.open()
    result = make_results(seed=4, blocks=1)[0]  # 40 samples, 97.5 ms: one block fills a batch
    for _ in range(1000):
        logger.log(result, EPOCH_NS)
    dropped_while_held = logger.dropped_samples
    release.set()
    logger.close()
    total = 1000 * len(result.block)
    assert dropped_while_held > 0
    assert logger.logged_samples <= 3 * len(result.block)  # one block in the worker, two in the queue
    assert logger.logged_samples + logger.dropped_samples == total
    subprocess.run([rerun_cli(), "rrd", "verify", str(logger.path)], check=True, capture_output=True, timeout=60)


def test_sink_off_is_a_no_op(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_rerun(*args: object, **kwargs: object) -> None:
        raise AssertionError("sink off must not touch rerun")

    monkeypatch.setattr(rerun_log.rr, "RecordingStream", no_rerun)
    threads = threading.active_count()
    logger = RerunLogger(RerunSettings(sink="off", dir=str(tmp_path / "never")))
    assert logger.open() is None
    assert threading.active_count() == threads
    logger.log(make_results(seed=5, blocks=1)[0], EPOCH_NS)
    logger.event(EPOCH_NS, "error", "nobody listens")
    logger.close()
    logger.close()
    assert (logger.path, logger.logged_samples, logger.dropped_samples) == (None, 0, 0)
    assert not (tmp_path / "never").exists()


def test_unwritable_dir_raises_one_line_output_error(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    for settings in (
        RerunSettings(sink="file", dir=str(blocker / "logs")),
        RerunSettings(sink="file", path=str(blocker / "run.rrd")),
    ):
        logger = RerunLogger(settings)
        with pytest.raises(OutputError) as caught:
            logger.open()
        message = str(caught.value)
        assert "\n" not in message
        assert str(blocker) in message
        assert logger._worker is None
        logger.close()  # still safe


def test_init_does_no_io_and_bad_event_level(tmp_path: Path) -> None:
    logger = RerunLogger(RerunSettings(sink="file", dir=str(tmp_path / "later")))
    assert not (tmp_path / "later").exists()
    with pytest.raises(ValueError, match="'debug'.*info, warning, error"):
        logger.event(0, "debug", "x")


# ----------------------------------------------------------------------------- live sink


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listening(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp*) in LISTEN state on this port."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        with open(table) as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                address, port_hex = fields[1].rsplit(":", 1)
                if fields[3] == "0A" and int(port_hex, 16) == port:
                    found.append(address)
    return found


@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="needs Linux /proc/net/tcp")
def test_live_sink_binds_localhost_only_by_default(tmp_path: Path) -> None:
    port = free_port()
    logger = RerunLogger(RerunSettings(sink="live", port=port))
    assert logger.open() is None
    try:
        deadline = time.monotonic() + 5
        while not listening(port) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert listening(port) == ["0100007F"]  # 127.0.0.1, and nothing on 0.0.0.0 or ::
        with socket.create_connection(("127.0.0.1", port), timeout=2):
            pass
        for result in make_results(seed=6, blocks=5):
            logger.log(result, EPOCH_NS)
        # A second server on the same port is refused at open, not later in rerun's thread.
        with pytest.raises(OutputError, match=rf"127\.0\.0\.1:{port}"):
            RerunLogger(RerunSettings(sink="live", port=port)).open()
    finally:
        logger.close()
    assert logger.logged_samples == 5 * 40
    deadline = time.monotonic() + 5
    while listening(port) and time.monotonic() < deadline:  # the server stops on its own thread
        time.sleep(0.02)
    assert listening(port) == []


# ----------------------------------------------------------------------------- sink failure


def test_disk_full_during_the_run_is_reported_once(tmp_path: Path) -> None:
    """rerun's file writer dies on a write error without raising; the worker's flush finds it.

    A full disk is simulated in a child process with RLIMIT_FSIZE (writes beyond it fail with EFBIG).
    Depending on timing, the writer dies between flushes or during one (which wedges rerun 0.41's
    sink); either way the child must finish: close() returns and the process exits.
    """
    blocks, block_samples = 300, 40
    script = textwrap.dedent(
        f"""
        import faulthandler, json, logging, resource, signal, sys
        faulthandler.dump_traceback_later(40, exit=True)
        sys.path.insert(0, {str(REPO)!r}); sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_rerun_log import EPOCH_NS, make_results
        from tiltlink.rerun import logger as rerun_log
        from tiltlink.config import RerunSettings

        records = []
        handler = logging.Handler(); handler.emit = records.append
        logging.getLogger("tiltlink.rerun.logger").addHandler(handler)
        rerun_log._FLUSH_TIMEOUT_S = 1.0
        rerun_log._BROKEN_CLOSE_TIMEOUT_S = 1.0
        results = make_results(seed=7, blocks={blocks}, n={block_samples})
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (150_000, 150_000))
        logger = rerun_log.RerunLogger(
            RerunSettings(sink="file", path={str(tmp_path / "full.rrd")!r}, batch_s=0.05, queue_blocks=1000))
        logger.open()
        for r in results:
            logger.log(r, EPOCH_NS)
        logger.close()
        errors = [r.getMessage() for r in records if r.levelno >= logging.ERROR]
        print(json.dumps(dict(errors=errors, logged=logger.logged_samples, dropped=logger.dropped_samples,
                              total=sum(len(r.block) for r in results))))
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert len(report["errors"]) == 1, report["errors"]
    assert "full.rrd" in report["errors"][0] and "failed" in report["errors"][0]
    assert report["dropped"] > 0
    assert report["logged"] + report["dropped"] == report["total"]


def test_close_returns_when_rerun_cannot_disconnect(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The wedged-sink path, made deterministic: flush fails, then disconnect never returns."""
    caplog.set_level("INFO", logger="tiltlink.rerun.logger")
    logger = RerunLogger(RerunSettings(sink="file", path=str(tmp_path / "wedged.rrd"), batch_s=0.05))
    logger.open()
    rec = logger._recording.rec
    assert rec is not None
    never = threading.Event()

    def flush_times_out(*, timeout_sec: float = 0.0) -> None:
        raise RuntimeError("Flush timed out - not all log messages were sent")

    unregistered: list[bool] = []
    monkeypatch.setattr(rec, "flush", flush_times_out)
    monkeypatch.setattr(rec, "disconnect", never.wait)
    monkeypatch.setattr(rerun_log.rr, "unregister_shutdown", lambda: unregistered.append(True))
    monkeypatch.setattr(rerun_log, "_BROKEN_CLOSE_TIMEOUT_S", 0.2)
    monkeypatch.setattr(rerun_log, "_FLUSH_TIMEOUT_S", 0.3)
    results = make_results(seed=10, blocks=10)
    for result in results:
        logger.log(result, EPOCH_NS)
    logger.close()
    never.set()
    monkeypatch.undo()
    rec.disconnect()
    messages = [(r.levelname, r.getMessage()) for r in caplog.records if r.name == "tiltlink.rerun.logger"]
    # One failure, one ERROR; that the wedged sink was then abandoned is a detail of it.
    assert [level for level, _ in messages] == ["ERROR", "INFO"], messages
    assert "Flush timed out" in messages[0][1] and "did not close" in messages[1][1]
    assert unregistered == [True]  # else rerun's atexit handler would wait for the dead writer
    assert logger.logged_samples == 0 and logger.dropped_samples == 10 * 40


def test_nearly_full_disk_stops_logging_with_a_complete_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    checks = []

    def free_bytes(folder: Path) -> int:
        checks.append(folder)
        return 10**12 if len(checks) <= 3 else 10 * 2**20  # 10 MiB left after the third batch

    monkeypatch.setattr(rerun_faults, "free_bytes", free_bytes)
    results = make_results(seed=9, blocks=20)
    logger = RerunLogger(RerunSettings(sink="file", path=str(tmp_path / "low.rrd"), batch_s=0.05))
    logger.open()
    for result in results:
        logger.log(result, EPOCH_NS)
        time.sleep(0.002)
    logger.close()
    errors = [r for r in caplog.records if r.levelno >= 40 and r.name == "tiltlink.rerun.logger"]
    assert len(errors) == 1 and "10 MiB free" in errors[0].getMessage() and "low.rrd" in errors[0].getMessage()
    assert checks[0] == tmp_path
    assert 0 < logger.logged_samples < 20 * 40
    assert logger.logged_samples + logger.dropped_samples == 20 * 40
    assert len(read_entity(logger.path, "sensor/raw")["t"]) == logger.logged_samples
    subprocess.run([rerun_cli(), "rrd", "verify", str(logger.path)], check=True, capture_output=True, timeout=60)


# ----------------------------------------------------------------------------- reading an unclosed recording


def _message_offsets(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, kind, end) of each message of an RRD stream (12-byte header, then u64 kind, u64 length)."""
    import struct

    offsets, offset = [], 12
    while offset + 16 <= len(data):
        kind, length = struct.unpack_from("<QQ", data, offset)
        offsets.append((offset, kind, offset + 16 + length))
        if kind == 0:
            break
        offset += 16 + length
    return offsets


def test_an_unclosed_recording_is_read_up_to_its_last_complete_message(
    recording: tuple[RerunLogger, Path, list[BlockResult]], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """What SIGKILL or a full disk leaves: no footer, and maybe half a message at the end."""
    from tiltlink.errors import InputError
    from tiltlink.rerun.reader import complete_prefix_bytes, read_rrd

    _, path, results = recording
    t_all = np.concatenate([r.block.t_mono_ns for r in results])
    raw_all = np.concatenate([r.block.accel_raw for r in results])
    data = path.read_bytes()
    messages = _message_offsets(data)
    end_of_stream = [offset for offset, kind, _ in messages if kind == 0]
    assert end_of_stream, "a closed recording ends its stream with a kind-0 message and the footer"
    data_messages = [(offset, end) for offset, kind, end in messages if kind == 2]
    last_offset, last_end = data_messages[-1]
    middle_offset, middle_end = data_messages[len(data_messages) // 2]
    cuts = {
        "no footer": end_of_stream[0],  # killed between two messages
        "last message cut": (last_offset + last_end) // 2,  # killed in the middle of a write
        "half the file": (middle_offset + middle_end) // 2,
    }
    counts = {}
    for name, size in cuts.items():
        cut = tmp_path / f"{name.replace(' ', '-')}.rrd"
        cut.write_bytes(data[:size])
        caplog.clear()
        got = read_rrd(cut)
        n = len(got.t_mono_ns)
        counts[name] = n
        np.testing.assert_array_equal(got.t_mono_ns, t_all[:n])  # a prefix of what was logged, exactly
        assert got.accel_raw.tobytes() == raw_all[:n].tobytes()
        warnings = [
            r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "sensor/info" not in r.getMessage()
        ]
        assert warnings and all(cut.name in w for w in warnings), warnings
        assert any("no footer" in w for w in warnings)
        if name != "no footer":
            assert complete_prefix_bytes(cut) < size
            assert any("cut short" in w for w in warnings), warnings
        else:
            assert complete_prefix_bytes(cut) == size
        assert cut.read_bytes() == data[:size]  # the file itself is never changed
    assert counts["no footer"] == len(t_all)
    # (the last message may hold another entity than sensor/raw)
    assert 0 < counts["half the file"] < counts["last message cut"] <= len(t_all)
    header_only = tmp_path / "header-only.rrd"
    header_only.write_bytes(data[:12])
    with pytest.raises(InputError, match="header-only.rrd"):
        read_rrd(header_only)


def test_rotation_with_an_explicit_path_deletes_only_this_runs_oldest_segments(tmp_path: Path) -> None:
    """[rerun] path: segments NAME.rrd, NAME-2.rrd, ...; the cap deletes only those, oldest first."""
    from tiltlink.rerun.reader import read_rrd

    bystander = tmp_path / "run-0.rrd"  # looks like a segment name, but this run did not write it
    bystander.write_bytes(b"x" * 300_000)
    settings = RerunSettings(
        sink="file", path=str(tmp_path / "run.rrd"), batch_s=0.05, rotate_mb=0.05, max_total_mb=0.5
    )
    threads_before = len(os.listdir("/proc/self/task"))  # OS threads: rerun's own are not in threading
    logger = RerunLogger(settings)
    logger.open()
    results = make_results(seed=12, blocks=120)
    for result in results:
        logger.log(result, EPOCH_NS)
        time.sleep(0.004)
    logger.close()
    kept = logger.segments
    names = [p.name for p in kept]
    assert len(names) >= 2 and all(p.exists() for p in kept), names
    # One rerun stream moves from file to file: rerun never ends a stream's threads (rerun-io/rerun#2116),
    # so a stream per segment left 4 threads behind at every rotation (the 30-minute soak saw 13 -> 21).
    started = max(1 if n == "run.rrd" else int(n[len("run-") : -len(".rrd")]) for n in names)
    assert started >= 5, names
    assert len(os.listdir("/proc/self/task")) <= threads_before + 6  # the run's two streams: 2 threads each
    written = sorted(tmp_path.glob("run*.rrd"))
    assert bystander.read_bytes() == b"x" * 300_000
    assert sorted([*kept, bystander]) == written, (names, [p.name for p in written])  # nothing else deleted
    numbers = [1 if n == "run.rrd" else int(n[len("run-") : -len(".rrd")]) for n in names]
    assert numbers == sorted(numbers) and numbers[0] > 1, names  # the oldest went first
    assert sum(p.stat().st_size for p in kept) <= 0.5e6
    # The kept segments are the end of the run, each complete, joined without a gap.
    t_all = np.concatenate([r.block.t_mono_ns for r in results])
    t_kept = np.concatenate([read_rrd(p).t_mono_ns for p in kept])
    np.testing.assert_array_equal(t_kept, t_all[len(t_all) - len(t_kept) :])
    subprocess.run([rerun_cli(), "rrd", "verify", *map(str, kept)], check=True, capture_output=True, timeout=60)
    # One recording id for all segments: a viewer opening several shows one recording.
    ids = {entry.recording_id for p in kept for entry in rr.chunk.RrdReader(p).recordings()}
    assert len(ids) == 1, ids
    assert all(rr.chunk.RrdReader(p).blueprints() for p in kept), "every segment opens with the default layout"


def test_not_required_a_sink_that_cannot_start_is_one_warning_and_a_counter(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        for settings, notice in (
            (RerunSettings(sink="live", port=port, required=False), "Rerun live off: cannot serve it"),
            (
                RerunSettings(sink="file", dir=str(tmp_path / "f" / "x"), required=False),
                "Rerun log off: cannot write it",
            ),
        ):
            if settings.sink == "file":
                (tmp_path / "f").write_text("a file, not a folder")
            caplog.clear()
            logger = RerunLogger(settings)
            assert logger.open() is None
            assert logger.take_notices() == [("warning", notice)]
            assert logger.take_notices() == []  # once
            results = make_results(seed=13, blocks=3)
            for result in results:
                logger.log(result, EPOCH_NS)
            logger.event(EPOCH_NS, "info", "nobody records this")
            logger.close()
            assert (logger.logged_samples, logger.dropped_samples) == (0, 3 * 40)
            warnings = [r.getMessage() for r in caplog.records if r.name == "tiltlink.rerun.logger"]
            assert len(warnings) == 1 and "required = false" in warnings[0], warnings
            where = f"127.0.0.1:{port}" if settings.sink == "live" else "[rerun] dir"
            assert where in warnings[0], warnings
    with pytest.raises(OutputError, match=r"\[rerun\] dir"):
        RerunLogger(RerunSettings(sink="file", dir=str(tmp_path / "f" / "x"))).open()


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("rotate_mb = -1.0", "[rerun].rotate_mb = -1.0: must be 0 (off) or in [0.1, 1e+06] MB"),
        ("rotate_min = inf", "[rerun].rotate_min = inf: must be finite"),
        ("max_total_mb = 150.0", "[rerun].max_total_mb = 150.0: must be 0 (keep all) or >= 2 x rotate_mb (200 MB)"),
        ("live_memory_mb = 0.0", "[rerun].live_memory_mb = 0.0: must be in [0.1, 1e6] MB"),
        ('required = "yes"', "[rerun].required"),
    ],
)
def test_rerun_rotation_and_memory_settings_are_checked(tmp_path: Path, toml: str, message: str) -> None:
    from tiltlink.config import load_config
    from tiltlink.errors import ConfigError

    path = tmp_path / "bad.toml"
    path.write_text(f"[rerun]\n{toml}\n")
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert message in str(caught.value) and "bad.toml" in str(caught.value)
    assert "\n" not in str(caught.value)
