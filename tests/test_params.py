"""MAVLink parameters: the table, persistence (tomlkit), pymavlink as a GCS, MAVSDK's Param plugin on `tiltlink run`."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tomlkit
from gcs_peer import GcsPeer, free_udp_port
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.app.replay import replay
from tiltlink.config import Config, MavlinkSettings, load_config, replace
from tiltlink.core import tilt
from tiltlink.errors import OutputError
from tiltlink.mavlink.output import MavlinkOutput
from tiltlink.mavlink.params import PARAMS, ParamTable, Persister, persist_settings

TILTLINK = Path(sys.executable).with_name("tiltlink")

# ----------------------------------------------------------------------------- the table


def test_names_fit_param_id_and_every_value_matches_the_config() -> None:
    names = [p.name for p in PARAMS]
    assert len(set(names)) == len(names)
    assert all(n.startswith("TILT_") and len(n.encode()) <= 16 for n in names)
    config = replace(Config(), filter={"cutoff_hz": 3.0}, mount={"trim_roll_deg": -2.5})
    table = ParamTable(config, 400.0)
    values = dict(table.get(i) for i in range(table.count))
    assert values["TILT_LPF_HZ"] == 3.0 and values["TILT_TRIM_ROLL"] == -2.5
    assert values["TILT_DELTA_U"] == 0.03  # REAL32 carried as its shortest decimal, not 0.0299999993
    assert values["TILT_SEND_ATT"] == 1.0 and values["TILT_LPF_ORDER"] == 2.0


def test_accepted_set_replaces_the_config_and_calls_back_once() -> None:
    calls = []
    table = ParamTable(Config(), 400.0, on_change=lambda config, specs: calls.append((config, [s.name for s in specs])))
    outcome = table.set("TILT_LPF_HZ", float(np.float32(2.2)))
    assert outcome is not None and outcome.accepted and outcome.value == 2.2
    assert table.config.filter.cutoff_hz == 2.2  # float32 noise removed
    assert [names for _, names in calls] == [["TILT_LPF_HZ"]] and calls[0][0] is table.config
    table.set("TILT_LPF_HZ", 2.2)  # unchanged: no callback
    assert len(calls) == 1
    outcome = table.set("TILT_SEND_QUAT", 0.0)
    assert outcome.accepted and table.config.mavlink.send_quaternion is False
    outcome = table.set("TILT_LPF_ORDER", 4.0)
    assert outcome.accepted and table.config.filter.order == 4 and isinstance(table.config.filter.order, int)


@pytest.mark.parametrize(
    ("name", "value", "reason"),
    [
        ("TILT_LPF_HZ", 150.0, r"must be in \[0.1, 100\]"),
        ("TILT_LPF_HZ", 60.0, "Nyquist"),  # at a 100 Hz sensor
        ("TILT_RATE_HZ", 200.0, "sensor rate"),
        ("TILT_LPF_ORDER", 2.5, "whole number"),
        ("TILT_SEND_ATT", 2.0, r"must be in \[0, 1\]"),
        ("TILT_DELTA_U", float("nan"), "finite"),
        ("TILT_TRIM_PITCH", -46.0, r"\[-45, 45\]"),
    ],
)
def test_refused_set_changes_nothing(name: str, value: float, reason: str) -> None:
    calls = []
    table = ParamTable(Config(), 100.0, on_change=lambda *a: calls.append(a))
    before = table.config
    index = table.index_of(name)
    outcome = table.set(name, value)
    assert outcome is not None and not outcome.accepted
    assert outcome.value == table.get(index)[1]
    assert table.config is before and not calls
    assert re.search(reason, outcome.reason), outcome.reason


def test_unknown_name_is_none() -> None:
    assert ParamTable(Config(), 400.0).set("TILT_NOPE", 1.0) is None


def test_sets_in_a_batch_are_answered_one_by_one_and_applied_once() -> None:
    """Issue 16: a flood of sets rebuilds the filters once per poll (the last value wins), not once per set."""
    calls = []
    table = ParamTable(Config(), 400.0, on_change=lambda config, specs: calls.append((config, specs)))
    table.begin_batch()
    for i in range(200):
        outcome = table.set("TILT_LPF_HZ", 6.0 if i % 2 else 7.0)
        assert outcome.accepted and outcome.value == (6.0 if i % 2 else 7.0)  # each set sees its own value
    assert table.set("TILT_TRIM_ROLL", 99.0).accepted is False  # refused sets change nothing
    assert table.set("TILT_SEND_QUAT", 0.0).accepted
    assert calls == []
    table.end_batch()
    assert len(calls) == 1 and calls[0][0] is table.config
    assert [s.name for s in calls[0][1]] == ["TILT_LPF_HZ", "TILT_SEND_QUAT"]
    assert table.config.filter.cutoff_hz == 6.0 and table.config.mavlink.send_quaternion is False
    # Toggled and back within a batch: nothing to apply, and the config is the very one the process runs.
    before = table.config
    table.begin_batch()
    for value in (1.0, 2.0, 6.0):
        table.set("TILT_LPF_HZ", value)
    table.end_batch()
    assert len(calls) == 1 and table.config is before


def test_the_check_cache_still_refuses_what_the_config_refuses() -> None:
    """Toggling between checked values skips the whole-config check; a new value is checked in full."""
    table = ParamTable(Config(), 100.0)  # a 100 Hz sensor: cutoffs at or above 50 Hz are refused (Nyquist)
    for i in range(50):
        assert table.set("TILT_LPF_HZ", 5.0 + i % 3).accepted
    assert not table.set("TILT_LPF_HZ", 60.0).accepted and table.config.filter.cutoff_hz == 6.0
    assert not table.set("TILT_RATE_HZ", 200.0).accepted  # above the sensor rate
    for i in range(100):  # beyond the cache's size: it starts again, still right
        assert table.set("TILT_TRIM_ROLL", float(i % 40)).accepted
        assert table.config.mount.trim_roll_deg == float(i % 40)
    assert table.config.filter.cutoff_hz == 6.0 and table.config == replace(
        Config(), filter={"cutoff_hz": 6.0}, mount={"trim_roll_deg": 19.0}
    )


def test_a_failing_apply_puts_the_table_back_and_re_raises() -> None:
    def broken(config, specs):
        raise RuntimeError("the pipeline refused it")

    table = ParamTable(Config(), 400.0, on_change=broken)
    before = table.config
    table.begin_batch()
    assert table.set("TILT_LPF_HZ", 2.0).accepted
    with pytest.raises(RuntimeError, match="refused"):
        table.end_batch()
    assert table.config is before


# ----------------------------------------------------------------------------- persistence


def test_persist_keeps_comments_and_adds_missing_keys(tmp_path: Path) -> None:
    path = tmp_path / "my.toml"
    path.write_text("# my vehicle\n[filter]  # vibration\ncutoff_hz = 5.0  # the cutoff\norder = 2\n", encoding="utf-8")
    persist_settings(path, {("filter", "cutoff_hz"): 2.5, ("mount", "trim_roll_deg"): -1.25})
    text = path.read_text(encoding="utf-8")
    assert "# my vehicle" in text and "[filter]  # vibration" in text
    assert "cutoff_hz = 2.5  # the cutoff" in text
    assert load_config(path).mount.trim_roll_deg == -1.25 and load_config(path).filter.order == 2
    assert list(tmp_path.iterdir()) == [path]  # no partial file left


def test_persist_error_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[filter\n", encoding="utf-8")
    with pytest.raises(OutputError, match=r"bad.toml: cannot update the config file"):
        persist_settings(path, {("filter", "cutoff_hz"): 2.5})


def test_persister_writes_at_most_once_per_interval_and_flushes_the_rest(tmp_path: Path) -> None:
    path = tmp_path / "my.toml"
    path.write_text("[filter]\ncutoff_hz = 5.0  # the cutoff\n", encoding="utf-8")
    persister = Persister(path, min_interval_s=3600.0)
    persister.note({("filter", "cutoff_hz"): 2.5})
    persister.write_due()  # the first change: at once
    assert persister.writes == 1 and load_config(path).filter.cutoff_hz == 2.5
    for value in (3.0, 3.5, 4.0):
        persister.note({("filter", "cutoff_hz"): value})
        persister.write_due()  # held back: an hour has not passed
    persister.note({("mount", "trim_roll_deg"): 1.5})
    persister.write_due()
    assert persister.writes == 1 and persister.pending and load_config(path).filter.cutoff_hz == 2.5
    persister.flush()  # the end of the run: the newest value of each key
    assert persister.writes == 2 and not persister.pending
    assert load_config(path).filter.cutoff_hz == 4.0 and load_config(path).mount.trim_roll_deg == 1.5
    assert "# the cutoff" in path.read_text(encoding="utf-8")
    persister.flush()  # nothing pending: no write
    assert persister.writes == 2


def test_persister_keeps_what_it_could_not_write(tmp_path: Path, caplog) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[filter\n", encoding="utf-8")
    persister = Persister(path, min_interval_s=0.0)
    with caplog.at_level("WARNING", logger="tiltlink.mavlink.params"):
        for _ in range(5):
            persister.note({("filter", "cutoff_hz"): 2.5})
            persister.write_due()
    assert persister.writes == 0 and persister.pending
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "bad.toml: cannot update the config file" in warnings[0]  # rate-limited
    path.write_text("[filter]\ncutoff_hz = 5.0\n", encoding="utf-8")
    persister.flush()
    assert persister.writes == 1 and load_config(path).filter.cutoff_hz == 2.5


# ----------------------------------------------------------------------------- pymavlink as a GCS


def _serve(table: ParamTable, gcs: GcsPeer, **mavlink: object) -> MavlinkOutput:
    settings = dataclasses.replace(MavlinkSettings(connect=f"udpout:127.0.0.1:{gcs.port}"), **mavlink)
    out = MavlinkOutput(settings)
    out.open()
    out.attach(table, None)
    out.send_heartbeat(critical=False)
    assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", out.poll)
    return out


def test_pymavlink_gcs_lists_every_parameter_with_exact_count_and_indices() -> None:
    table = ParamTable(Config(), 400.0)
    with GcsPeer() as gcs:
        out = _serve(table, gcs)
        try:
            gcs.heartbeat()
            gcs.send(gcs.mav.param_request_list_encode(1, 191))
            seen: dict[int, object] = {}
            deadline = time.monotonic() + 3
            while len(seen) < table.count and time.monotonic() < deadline:
                out.poll()
                for m in gcs.pump():
                    if m.get_type() == "PARAM_VALUE":
                        seen[m.param_index] = m
            assert sorted(seen) == list(range(len(PARAMS)))
            assert {m.param_count for m in seen.values()} == {len(PARAMS)}
            assert {m.param_type for m in seen.values()} == {mavlink2.MAV_PARAM_TYPE_REAL32}
            assert [seen[i].param_id for i in range(len(PARAMS))] == [p.name for p in PARAMS]
            # Read by index and by name; a broadcast component (0) is answered too.
            gcs.send(gcs.mav.param_request_read_encode(1, 191, b"", 3))
            m = gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE", out.poll)
            assert (m.param_index, m.param_id) == (3, PARAMS[3].name)
            gcs.send(gcs.mav.param_request_read_encode(1, 0, b"TILT_LPF_HZ", -1))
            m = gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE", out.poll)
            assert (m.param_id, m.param_value, m.param_index) == ("TILT_LPF_HZ", 5.0, table.index_of("TILT_LPF_HZ"))
            # Another system's target, an unknown name: no answer.
            gcs.send(gcs.mav.param_request_read_encode(7, 191, b"TILT_LPF_HZ", -1))
            gcs.send(gcs.mav.param_request_read_encode(1, 191, b"TILT_NOPE", -1))
            assert gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE", out.poll, timeout_s=0.5) is None
        finally:
            out.close()


def test_pymavlink_gcs_sets_and_out_of_range_answers_the_unchanged_value() -> None:
    table = ParamTable(Config(), 400.0)
    with GcsPeer() as gcs:
        out = _serve(table, gcs)
        try:
            gcs.send(gcs.mav.param_set_encode(1, 191, b"TILT_LPF_HZ", 2.0, mavlink2.MAV_PARAM_TYPE_REAL32))
            m = gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE", out.poll)
            assert (m.param_id, m.param_value) == ("TILT_LPF_HZ", 2.0) and table.config.filter.cutoff_hz == 2.0
            gcs.send(gcs.mav.param_set_encode(1, 191, b"TILT_LPF_HZ", 999.0, mavlink2.MAV_PARAM_TYPE_REAL32))
            m = gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE", out.poll)
            assert (m.param_id, m.param_value) == ("TILT_LPF_HZ", 2.0) and table.config.filter.cutoff_hz == 2.0
        finally:
            out.close()


def test_set_from_another_system_that_is_not_a_gcs_is_refused_unless_allowed() -> None:
    for allow in (False, True):
        table = ParamTable(Config(), 400.0)
        with GcsPeer(system_id=7, component_id=1) as other:
            out = _serve(table, other, accept_commands_from_any_system=allow)
            try:
                other.send(other.mav.param_set_encode(1, 191, b"TILT_LPF_HZ", 2.0, mavlink2.MAV_PARAM_TYPE_REAL32))
                m = other.wait_for(lambda m: m.get_type() == "PARAM_VALUE", out.poll)
                assert m.param_value == (2.0 if allow else 5.0)
                assert table.config.filter.cutoff_hz == (2.0 if allow else 5.0)
            finally:
                out.close()


# ----------------------------------------------------------------------------- MAVSDK on a running tiltlink

RATE_HZ = 400.0
STEP_AT_S = 8.0
STEP_ROLL_DEG = 10.0
NEW_CUTOFF_HZ = 1.0


def _step_csv(path: Path, seconds: float = 11.0) -> None:
    """Level, then a 10 deg roll step at STEP_AT_S: raw values in g (identity calibration)."""
    t = np.arange(int(seconds * RATE_HZ)) / RATE_HZ
    roll = np.where(t >= STEP_AT_S, np.radians(STEP_ROLL_DEG), 0.0)
    m = tilt.gravity_from_roll_pitch(roll, np.zeros_like(roll))
    rows = "".join(f"{a:.6f},{x!r},{y!r},{z!r}\n" for a, (x, y, z) in zip(t.tolist(), m.tolist(), strict=True))
    path.write_text("time_s,x,y,z\n" + rows, encoding="utf-8")


def _config_text(csv: Path, cutoff_hz: float) -> str:
    return (
        "# step-response test config\n"
        '[sensor]\ndriver = "csv"\n[sensor.csv]\n'
        f'path = "{csv}"\nrealtime = true\n'
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        f"[filter]  # the low-pass\ncutoff_hz = {cutoff_hz}  # tuned from the ground\n"
        "lag_compensation = false  # the plain low-pass's step response (issue 8's prediction off)\n"
        '[rerun]\nsink = "off"\n'
        "[mavlink]\npersist_params = true\n"
    )


def _rise_time_s(t_s: np.ndarray, roll_deg: np.ndarray) -> float:
    """10-90 % rise time of the step in the ATTITUDE roll."""
    after = t_s >= STEP_AT_S
    t, r = t_s[after], roll_deg[after] / STEP_ROLL_DEG
    return float(t[np.argmax(r >= 0.9)] - t[np.argmax(r >= 0.1)])


def test_mavsdk_param_client_reads_and_sets_the_cutoff_of_a_running_tiltlink(tmp_path: Path) -> None:
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.mavlink_direct import MavlinkDirect
    from mavsdk.plugins.param import Param, ParamError, ProtocolVersion

    csv, config_path = tmp_path / "step.csv", tmp_path / "tiltlink.toml"
    _step_csv(csv)
    config_path.write_text(_config_text(csv, 5.0), encoding="utf-8")
    port = free_udp_port()
    attitude: list[tuple[int, float]] = []
    configuration = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    with mavsdk.Mavsdk(configuration) as gcs:
        assert gcs.add_any_connection(f"udpin://127.0.0.1:{port}") == mavsdk.ConnectionResult.SUCCESS
        proc = subprocess.Popen(
            [str(TILTLINK), "run", "--config", str(config_path), "--connect", f"udpout:127.0.0.1:{port}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            system = None
            deadline = time.monotonic() + 5
            while system is None and time.monotonic() < deadline:
                for s in gcs.get_systems():
                    if system is None and 191 in s.component_ids():
                        system = s
                    else:
                        s.destroy()
                time.sleep(0.05)
            assert system is not None, "MAVSDK did not discover tiltlink's component 191"
            direct = MavlinkDirect(system)

            def on_attitude(message: object, _user: object) -> None:
                if message.component_id == 191:
                    fields = json.loads(message.fields_json)
                    attitude.append((int(fields["time_boot_ms"]), float(fields["roll"])))

            direct.subscribe_message("ATTITUDE", on_attitude)
            param = Param(system)
            # mavsdk 4.1's Python binding reports UNKNOWN from select_component; whether component 191
            # answers is what the reads below check.
            with contextlib.suppress(ParamError):
                param.select_component(191, ProtocolVersion.V1)
            everything = param.get_all_params()
            assert sorted(p.name for p in everything.float_params) == sorted(p.name for p in PARAMS)
            assert param.get_param_float("TILT_LPF_HZ") == 5.0
            param.set_param_float("TILT_LPF_HZ", NEW_CUTOFF_HZ)
            set_ms = attitude[-1][0] if attitude else 0
            assert param.get_param_float("TILT_LPF_HZ") == NEW_CUTOFF_HZ
            with pytest.raises(ParamError):  # out of range: answered with the unchanged value
                param.set_param_float("TILT_LPF_HZ", 500.0)
            assert param.get_param_float("TILT_LPF_HZ") == NEW_CUTOFF_HZ
            assert set_ms < (STEP_AT_S - 1.0) * 1000, "the set came too late (slow discovery?)"
            assert proc.wait(timeout=20) == 0, proc.stderr.read()
            direct.destroy()
            param.destroy()
            system.destroy()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            proc.stderr.close()
    configuration.destroy()

    # The config file holds the new cutoff, its comments kept.
    text = config_path.read_text(encoding="utf-8")
    assert f"cutoff_hz = {NEW_CUTOFF_HZ}  # tuned from the ground" in text and "# step-response test config" in text
    assert tomlkit.parse(text)["filter"]["cutoff_hz"] == NEW_CUTOFF_HZ

    # The step response is the 1 Hz filter's: tick for tick, the ATTITUDE roll equals an in-process
    # pipeline that had the new cutoff from the start (both are settled on level before the step).
    ms = np.array([a[0] for a in attitude])
    roll_rad = np.array([a[1] for a in attitude])
    reference = tmp_path / "reference.csv"
    replay(load_config(config_path), csv, reference)
    ref = np.genfromtxt(reference, delimiter=",", names=True, dtype=None, encoding="utf-8")
    ref_ms = np.round(ref["time_s"] * 1000).astype(int)
    ref_roll = dict(zip(ref_ms.tolist(), np.radians(ref["mav_roll_deg"]).tolist(), strict=True))
    after = ms >= (STEP_AT_S - 0.5) * 1000
    assert after.sum() > 100
    live = roll_rad[after]
    expected = np.array([ref_roll[int(m)] for m in ms[after]])
    np.testing.assert_allclose(live, expected, atol=1e-6)  # ATTITUDE carries float32 radians
    rise_live = _rise_time_s(ms / 1000, np.degrees(roll_rad))
    # A 2nd-order Butterworth rises 10-90 % in about 0.34/fc: ~0.34 s at 1 Hz (~0.07 s at 5 Hz).
    assert 0.25 < rise_live < 0.45, rise_live


# ----------------------------------------------------------------------------- floods through poll() (issue 16)


def _queue_sets(gcs: GcsPeer, n: int, values: tuple[float, ...] = (6.0, 7.0)) -> None:
    for i in range(n):
        gcs.send(
            gcs.mav.param_set_encode(1, 191, b"TILT_LPF_HZ", values[i % len(values)], mavlink2.MAV_PARAM_TYPE_REAL32)
        )


def test_a_poll_applies_its_sets_once_and_answers_each() -> None:
    calls = []
    table = ParamTable(Config(), 400.0, on_change=lambda config, specs: calls.append(config.filter.cutoff_hz))
    with GcsPeer() as gcs:
        gcs.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        out = _serve(table, gcs)
        out.set_tick_period_us(20_000)
        try:
            _queue_sets(gcs, 40)  # all waiting in tiltlink's socket (sendto on 127.0.0.1 delivers at once)
            reading_polls = 0  # polls that handled messages (the others: the tick's input budget was spent)
            deadline = time.monotonic() + 30
            while out.counters.received < 40 and time.monotonic() < deadline:
                before = out.counters.received
                out.poll()
                reading_polls += out.counters.received > before
            assert out.counters.received == 40
            assert len(calls) <= reading_polls < 40 and calls[-1] == 7.0  # at most one rebuild per poll, the last
            gcs.wait_for(lambda m: False, timeout_s=0.3)
            values = [m.param_value for m in gcs.received if m.get_type() == "PARAM_VALUE"]
            assert values == [6.0, 7.0] * 20  # each set answered with the value it left
        finally:
            out.close()


def test_a_poll_stops_at_its_time_budget_and_the_rest_waits() -> None:
    """The 1000-message cap did not bound time; the budget (1 ms before the services know the tick) does."""
    table = ParamTable(Config(), 400.0)
    with GcsPeer() as gcs:
        out = _serve(table, gcs)
        try:
            _queue_sets(gcs, 1500, values=(6.0, 7.0, 8.0))
            out.poll()
            first = out.counters.received
            assert 0 < first < 1000 and out.counters.polls_over_budget == 1  # 1000 took tens of ms
            deadline = time.monotonic() + 30
            while out.counters.received == first and time.monotonic() < deadline:
                out.poll()
            assert out.counters.received > first  # the rest was waiting (what the socket buffer held)
        finally:
            out.close()


def test_the_input_budget_is_shared_by_every_poll_of_one_tick_period() -> None:
    """A loop waking more often than it ticks (short block_s, sensor down) gets 20 % of a tick in all, not per poll."""
    table = ParamTable(Config(), 400.0)
    with GcsPeer() as gcs:
        out = _serve(table, gcs)
        out.set_tick_period_us(1_000_000)  # 1 Hz output: a budget of 4 ms (the most) per second
        try:
            _queue_sets(gcs, 1500, values=(6.0, 7.0, 8.0))
            out.poll()
            first = out.counters.received
            assert 0 < first < 1000 and out.counters.polls_over_budget == 1
            for _ in range(20):  # within the same second: the budget is spent, nothing more is read
                out.poll()
            assert out.counters.received == first, out.counters
            time.sleep(1.0)  # the next tick period: a new budget
            out.poll()
            assert out.counters.received > first
        finally:
            out.close()


def test_a_flood_of_sets_records_the_longest_poll_and_apply() -> None:
    """The counters that place a stall (issue 16): longest poll and apply, by the wall clock and in CPU time."""
    calls = []
    table = ParamTable(Config(), 400.0, on_change=lambda config, specs: calls.append(config.filter.cutoff_hz))
    with GcsPeer() as gcs:
        out = _serve(table, gcs)
        out.set_tick_period_us(20_000)
        try:
            _queue_sets(gcs, 200)
            deadline = time.monotonic() + 30
            while not calls and time.monotonic() < deadline:
                out.poll()
            c = out.counters
            assert calls and c.received > 0
            assert c.poll_max_ns > 0 and c.poll_max_cpu_ns > 0
            assert c.apply_max_ns > 0 and c.apply_max_cpu_ns > 0
            assert c.poll_max_ns >= c.apply_max_ns  # an apply is part of its poll
        finally:
            out.close()


def test_a_flood_from_many_systems_leaves_no_message_behind() -> None:
    """pymavlink kept the last message of each type per source system: a fuzz left tens of thousands for
    every full garbage collection to walk (a 104 ms ATTITUDE gap in issue 16's long fuzz). Nothing is kept."""
    table = ParamTable(Config(), 400.0)
    with GcsPeer() as gcs:
        gcs.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        out = _serve(table, gcs)
        conn = out._link.conn
        at_open = (sum(len(state.messages) for state in conn.sysid_state.values()), len(conn.sysid_state))
        try:
            for system in range(1, 101):  # 200 datagrams: what tiltlink's socket buffer holds
                gcs.mav.srcSystem = system
                gcs.send(gcs.mav.param_request_read_encode(1, 191, b"TILT_LPF_HZ", -1))
                gcs.send(gcs.mav.system_time_encode(system, system))
            deadline = time.monotonic() + 30
            while out.counters.received < 200 and time.monotonic() < deadline:
                out.poll()
            assert out.counters.received == 200
            kept = (sum(len(state.messages) for state in conn.sysid_state.values()), len(conn.sysid_state))
            assert kept == at_open  # (messages kept, systems known): what pymavlink made at open
        finally:
            out.close()


def test_a_failing_apply_in_a_poll_is_counted_and_every_gcs_is_told_the_unchanged_values(caplog) -> None:
    def broken(config, specs):
        raise RuntimeError("the pipeline refused it")

    table = ParamTable(Config(), 400.0, on_change=broken)
    with GcsPeer() as gcs:
        out = _serve(table, gcs)
        try:
            with caplog.at_level("ERROR", logger="tiltlink.mavlink.input"):
                _queue_sets(gcs, 1)
                for _ in range(1000):
                    out.poll()
                    if out.counters.received:
                        break
            assert out.counters.input_errors == 1 and table.config.filter.cutoff_hz == 5.0
            assert len([r for r in caplog.records if r.levelname == "ERROR"]) == 1
            gcs.wait_for(lambda m: False, timeout_s=0.3)
            values = [(m.param_id, m.param_value) for m in gcs.received if m.get_type() == "PARAM_VALUE"]
            assert values[0] == ("TILT_LPF_HZ", 6.0)  # the answer to the set...
            truth = {name: float(np.float32(v)) for name, v in (table.get(i) for i in range(table.count))}
            assert dict(values[1:]) == truth and len(values) == 1 + table.count  # ... then what runs
        finally:
            out.close()


def test_param_set_of_another_type_than_real32_is_refused() -> None:
    table = ParamTable(Config(), 400.0)
    with GcsPeer() as gcs:
        out = _serve(table, gcs)
        try:
            gcs.send(gcs.mav.param_set_encode(1, 191, b"TILT_LPF_ORDER", 4.0, mavlink2.MAV_PARAM_TYPE_INT32))
            m = gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE", out.poll)
            assert (m.param_id, m.param_value) == ("TILT_LPF_ORDER", 2.0) and table.config.filter.order == 2
            assert out.counters.params_refused == 1
        finally:
            out.close()
