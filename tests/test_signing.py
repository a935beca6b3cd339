"""MAVLink 2 signing (issue 5, Security): pymavlink as the signing ground station over real UDP on 127.0.0.1.

The GCS side is pymavlink only (its v2 packer/parser, its ``mavfile.setup_signing``), and the
signatures tiltlink sends are also checked here from the bytes with hashlib, so neither side
trusts tiltlink's code. One test runs a real ``tiltlink run`` process.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import re
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from gcs_peer import GcsPeer
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.config import Config, ConfigError, MavlinkSettings, config_from_dict
from tiltlink.core import tilt
from tiltlink.mavlink import commands as cmd
from tiltlink.mavlink.commands import Commands
from tiltlink.mavlink.output import MavlinkOutput
from tiltlink.mavlink.params import ParamTable
from tiltlink.mavlink.signing import load_signing_key, signing_timestamp, signing_timestamp_now
from tiltlink.samples import TickBatch

PASSPHRASE = "correct horse battery staple"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()  # what MAVProxy's `signing setup PASSPHRASE` uses
KEY_HEX = KEY.hex()
OTHER_KEY = hashlib.sha256(b"not our passphrase").digest()
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)
UNITS_PER_S = 100_000  # signing timestamp: 10 us units


def _setup_signing(mav: mavlink2.MAVLink, key: bytes, link_id: int = 0, initial_timestamp: int | None = None) -> None:
    """pymavlink's own mavfile.setup_signing (what MAVProxy calls), applied to a bare MAVLink object."""
    from pymavlink import mavutil

    shim = SimpleNamespace(mav=mav)
    mavutil.mavfile.setup_signing(shim, key, sign_outgoing=True, link_id=link_id, initial_timestamp=initial_timestamp)


def _signing_gcs(key: bytes = KEY, **ids: int) -> GcsPeer:
    gcs = GcsPeer(**ids)
    _setup_signing(gcs.mav, key)
    return gcs


def _send_raw(gcs: GcsPeer, packer: mavlink2.MAVLink, msg: Any) -> bytes:
    """Packs msg with ``packer`` (signed or not, by its state) and sends it from the GCS socket; returns the bytes."""
    buf = msg.pack(packer)
    packer.seq = (packer.seq + 1) % 256
    assert gcs.peer is not None
    gcs.sock.sendto(buf, gcs.peer)
    return buf


def _timestamp(msgbuf: bytes | bytearray) -> int:
    return int.from_bytes(bytes(msgbuf[-12:-6]), "little")


def _assert_signed_with(msg: Any, key: bytes) -> int:
    """Checks from the raw bytes that msg is MAVLink 2, flagged signed, and signed with key; returns its timestamp."""
    buf = bytes(msg.get_msgbuf())
    assert buf[0] == 0xFD and buf[2] & 0x01, msg.get_type()  # MAVLink 2, incompat flag MAVLINK_IFLAG_SIGNED
    assert len(buf) == 10 + buf[1] + 2 + SIGNATURE_LEN
    assert hashlib.sha256(key + buf[:-6]).digest()[:6] == buf[-6:]
    assert msg.get_signed()
    return _timestamp(buf)


def _ticks(k: int, t0_ns: int = 10**12) -> TickBatch:
    roll = np.radians(np.linspace(0, 10, k))
    m = tilt.gravity_from_roll_pitch(roll, np.zeros_like(roll))
    mav_roll, mav_pitch = tilt.mav_roll_pitch_rad(m)
    pitch_deg, roll_deg = tilt.seed_angles_deg(m)
    return TickBatch(
        t_mono_ns=t0_ns + np.arange(k, dtype=np.int64) * 20_000_000,
        m_tilt=m,
        pitch_deg=pitch_deg,
        roll_deg=roll_deg,
        mav_roll_rad=mav_roll,
        mav_pitch_rad=mav_pitch,
        quaternion=tilt.zero_yaw_quaternion(mav_roll, mav_pitch),
        rate_frd_rad_s=np.zeros((k, 3)),
        norm=np.ones(k),
        valid=np.ones(k, dtype=bool),
        reason=np.full(k, "", dtype=object),
    )


def _serve(gcs: GcsPeer, **mavlink: Any) -> MavlinkOutput:
    settings = dataclasses.replace(MavlinkSettings(connect=f"udpout:127.0.0.1:{gcs.port}"), **mavlink)
    out = MavlinkOutput(settings)
    out.open()
    out.attach(ParamTable(Config(), 400.0), Commands(out.intervals, out.request_message, None), tick_period_us=20_000)
    out.send_heartbeat(critical=False)
    assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", out.poll), "no (verifiable) HEARTBEAT"
    return out


def _param_read(gcs: GcsPeer, index: int = 2) -> Any:
    return gcs.mav.param_request_read_encode(1, 191, b"", index)


def _answered(gcs: GcsPeer, out: MavlinkOutput | None, kind: str, timeout_s: float) -> Any | None:
    step = out.poll if out is not None else None
    return gcs.wait_for(lambda m: m.get_type() == kind, step, timeout_s=timeout_s)


# ----------------------------------------------------------------------------- key settings


def test_key_settings_errors_are_one_line_and_never_quote_the_key(tmp_path: Path) -> None:
    near = KEY_HEX[:-1]  # one digit short
    bad_hex = KEY_HEX[:10] + "g" + KEY_HEX[11:]
    cases = [
        ({"signing_key": near}, "[mavlink].signing_key: must be 64 hexadecimal digits (a 32-byte key), not 63"),
        ({"signing_key": bad_hex}, "[mavlink].signing_key: must be 64 hexadecimal digits: character 11 is not one"),
        ({"signing_key": KEY_HEX, "signing_key_file": "k"}, "are both set"),
    ]
    for mavlink, message in cases:
        with pytest.raises(ConfigError) as exc:
            config_from_dict({"mavlink": mavlink})
        text = str(exc.value)
        assert message in text and "\n" not in text
        assert near not in text and bad_hex not in text and KEY_HEX[:16] not in text
    # A key written without quotes (a TOML integer) is not echoed either, in any base.
    number = int(KEY_HEX, 16)
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"mavlink": {"signing_key": number}})
    assert str(exc.value) == "[mavlink].signing_key: must be a string of 64 hexadecimal digits, in quotes"
    # Inline keys are never in the settings' repr (logged settings, tracebacks of a caller).
    settings = MavlinkSettings(signing_key=KEY_HEX)
    assert KEY_HEX not in repr(settings) and KEY_HEX not in repr(Config(mavlink=settings))
    assert load_signing_key(KEY_HEX.upper(), "") == KEY
    assert load_signing_key("", "") is None


@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_key_file_owner_only_is_read(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "signing.key"
    path.write_text(KEY_HEX + "\n", encoding="ascii")
    path.chmod(mode)
    assert load_signing_key("", str(path)) == KEY


@pytest.mark.parametrize(
    ("mode", "content", "message"),
    [
        (0o644, KEY_HEX, "mode 0644 lets its group or others at the key; it must be 0600 or 0400"),
        (0o640, KEY_HEX, "mode 0640 lets its group"),
        (0o604, KEY_HEX, "mode 0604"),
        (0o600, KEY_HEX[:40], "the file must be 64 hexadecimal digits (a 32-byte key), not 40 characters"),
        (0o600, KEY_HEX[:-1] + "x", "character 64 is not one"),
        (0o600, "", "not 0 characters"),
    ],
)
def test_bad_key_files_are_refused(tmp_path: Path, mode: int, content: str, message: str) -> None:
    path = tmp_path / "signing.key"
    path.write_text(content, encoding="ascii")
    path.chmod(mode)
    with pytest.raises(ConfigError) as exc:
        MavlinkOutput(MavlinkSettings(signing_key_file=str(path)))
    text = str(exc.value)
    assert text.startswith(f"[mavlink].signing_key_file = {str(path)!r}: ") and message in text, text
    assert "\n" not in text and (not content or content not in text)


def test_missing_key_file_and_a_directory_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"signing_key_file = .*: cannot open: No such file or directory"):
        MavlinkOutput(MavlinkSettings(signing_key_file=str(tmp_path / "nope.key")))
    folder = tmp_path / "keys"
    folder.mkdir(mode=0o700)
    with pytest.raises(ConfigError, match=r"not a regular file"):
        MavlinkOutput(MavlinkSettings(signing_key_file=str(folder)))


def test_signing_timestamp_is_10_us_units_since_2015() -> None:
    assert signing_timestamp(1_420_070_400 * 10**9) == 0
    assert signing_timestamp((1_420_070_400 + 1) * 10**9 + 10_000) == UNITS_PER_S + 1
    assert signing_timestamp(0) == 0  # a clock before 2015 does not go negative


# ----------------------------------------------------------------------------- signed link, in process


def test_everything_sent_is_signed_and_verifies_at_a_pymavlink_gcs(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    with _signing_gcs() as gcs:
        out = _serve(gcs, signing_key=KEY_HEX)
        try:
            out.send_ticks(_ticks(20), epoch_ns=10**12)
            out.send_statustext("warning", "signed status")
            gcs.wait_for(lambda m: m.get_type() == "STATUSTEXT", out.poll, timeout_s=5)
            kinds = [m.get_type() for m in gcs.received]
            for kind in ("HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "NAMED_VALUE_FLOAT", "STATUSTEXT"):
                assert kind in kinds
            stamps = [_assert_signed_with(m, KEY) for m in gcs.received]
            assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False)), "timestamps not increasing"
            assert abs(stamps[0] - signing_timestamp_now()) < 5 * UNITS_PER_S  # started from the wall clock
            assert gcs.mav.signing.goodsig_count == len(gcs.received) and gcs.mav.signing.badsig_count == 0
            # After a pause, the timestamp follows the wall clock (pymavlink alone would only add 1 per message).
            time.sleep(0.5)
            out.send_heartbeat(critical=False)
            later = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", out.poll, timeout_s=5)
            assert _assert_signed_with(later, KEY) >= stamps[-1] + int(0.45 * UNITS_PER_S)
            statustexts = [m.text for m in gcs.received if m.get_type() == "STATUSTEXT"]
        finally:
            out.close()
    for text in [caplog.text, *statustexts]:
        assert KEY_HEX not in text and KEY_HEX.upper() not in text and repr(KEY) not in text


def test_only_requests_signed_with_our_key_are_answered_and_replays_are_ignored(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG)
    with _signing_gcs() as gcs:
        out = _serve(gcs, signing_key=KEY_HEX)
        try:
            gcs.heartbeat()  # signed by the GCS
            # Signed PARAM_REQUEST_READ and COMMAND_LONG: answered, and the answers verify.
            signed_param = _send_raw(gcs, gcs.mav, _param_read(gcs))
            answer = _answered(gcs, out, "PARAM_VALUE", 5)
            assert answer is not None and answer.param_index == 2
            _assert_signed_with(answer, KEY)
            request_heartbeat = gcs.mav.command_long_encode(
                1, 191, cmd.MAV_CMD_REQUEST_MESSAGE, 0, cmd.MSG_HEARTBEAT, 0, 0, 0, 0, 0, 0
            )
            signed_command = _send_raw(gcs, gcs.mav, request_heartbeat)
            ack = _answered(gcs, out, "COMMAND_ACK", 5)
            assert ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED
            _assert_signed_with(ack, KEY)
            rejected_before = out.counters.signature_rejected
            # Unsigned, signed with another key (same system and component ids), replayed byte for byte: ignored.
            unsigned = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            other = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            _setup_signing(other, OTHER_KEY)
            for packer in (unsigned, other):
                _send_raw(gcs, packer, _param_read(gcs))
                _send_raw(gcs, packer, request_heartbeat)
            gcs.sock.sendto(signed_param, gcs.peer)
            gcs.sock.sendto(signed_command, gcs.peer)
            assert gcs.wait_for(lambda m: m.get_type() in ("PARAM_VALUE", "COMMAND_ACK"), out.poll, 1.0) is None
            assert out.counters.signature_rejected - rejected_before == 6
            assert (out._mav.bad_key, out._mav.replayed) == (2, 2)
            # A forged packet with a far-future timestamp does not lock the GCS's stream out (pymavlink alone
            # would store its timestamp before checking the signature).
            _setup_signing(other, OTHER_KEY, initial_timestamp=signing_timestamp_now() + 3600 * UNITS_PER_S)
            _send_raw(gcs, other, _param_read(gcs))
            # A correctly signed packet of a new stream (link id 7) recorded 2 minutes ago: too old, ignored.
            old = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            _setup_signing(old, KEY, link_id=7, initial_timestamp=signing_timestamp_now() - 120 * UNITS_PER_S)
            _send_raw(gcs, old, _param_read(gcs))
            assert gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE", out.poll, 1.0) is None
            assert (out._mav.bad_key, out._mav.replayed) == (3, 3)
            # The genuine GCS goes on being answered.
            _send_raw(gcs, gcs.mav, _param_read(gcs, 4))
            answer = _answered(gcs, out, "PARAM_VALUE", 5)
            assert answer is not None and answer.param_index == 4
        finally:
            out.close()
    warnings = [r.getMessage() for r in caplog.records if "not signed with our key" in r.getMessage()]
    assert len(warnings) == 1, warnings  # rate-limited: one line for the burst, not one per message
    assert KEY_HEX not in caplog.text and OTHER_KEY.hex() not in caplog.text


def test_a_restarted_tiltlink_is_accepted_by_the_same_gcs() -> None:
    """The GCS keeps each stream's last timestamp: a restart must continue above it, not from an old value."""
    with _signing_gcs() as gcs:
        stamps = []
        for _ in range(2):
            out = MavlinkOutput(MavlinkSettings(connect=f"udpout:127.0.0.1:{gcs.port}", signing_key=KEY_HEX))
            out.open()
            try:
                gcs.received.clear()
                for _ in range(200):
                    out.send_heartbeat(critical=False)
                gcs.wait_for(lambda m: False, out.poll, timeout_s=0.3)
                beats = [m for m in gcs.received if m.get_type() == "HEARTBEAT"]
                assert len(beats) >= 190  # accepted (verified, not a replay) by the GCS's pymavlink
                stamps.append([_assert_signed_with(m, KEY) for m in beats])
            finally:
                out.close()
        assert stamps[1][0] > stamps[0][-1]


def test_without_a_key_nothing_is_signed_and_signed_requests_are_still_answered() -> None:
    with GcsPeer() as gcs:
        out = _serve(gcs)
        try:
            assert all(not m.get_msgbuf()[2] & 0x01 and not m.get_signed() for m in gcs.received)
            signer = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            _setup_signing(signer, OTHER_KEY)
            _send_raw(gcs, signer, _param_read(gcs))
            _send_raw(gcs, gcs.mav, _param_read(gcs, 3))  # and unsigned ones, as before
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and len(_indices(gcs)) < 2:
                out.poll()
                gcs.pump()
            assert _indices(gcs) == {2, 3} and out.counters.signature_rejected == 0
        finally:
            out.close()


@pytest.mark.flaky(reruns=2)  # a real MAVSDK process on a shared machine
def test_mavsdk_without_signing_still_sees_a_signing_tiltlink() -> None:
    """MAVSDK 4.x has no signing: it reads signed messages without checking them (`tiltlink watch`).

    Its own messages are unsigned, so a signing tiltlink ignores them (counted): the PARAM_REQUEST_READ
    of TILT_RATE_HZ that `watch --once` waits for is never answered, so it prints at its timeout.
    """
    from gcs_peer import free_udp_port

    port = free_udp_port()
    out = MavlinkOutput(MavlinkSettings(connect=f"udpout:127.0.0.1:{port}", signing_key=KEY_HEX))
    out.open()
    watch = subprocess.Popen(
        [_tiltlink(), "watch", "--connect", f"udpin:127.0.0.1:{port}", "--once", "--timeout", "4"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        start, i = time.monotonic(), 0
        while watch.poll() is None and time.monotonic() - start < 20:
            out.send_heartbeat(critical=False)
            out.send_ticks(_ticks(5, t0_ns=10**12 + i * 100_000_000), epoch_ns=10**12)
            out.poll()
            i += 1
            time.sleep(0.1)
        text, _ = watch.communicate(timeout=10)
    finally:
        if watch.poll() is None:
            watch.kill()
            watch.communicate()
        out.close()
    assert watch.returncode == 0, text
    assert "system 1 component 191 (tiltlink)" in text and "roll  +10.00 deg" in text, text
    assert out.counters.signature_rejected >= 1  # MAVSDK's unsigned HEARTBEAT and parameter request


# ----------------------------------------------------------------------------- addressing (issue 5, Security)


def test_commands_for_another_system_are_ignored_and_any_system_needs_the_setting() -> None:
    request = (cmd.MAV_CMD_REQUEST_MESSAGE, 0, cmd.MSG_HEARTBEAT, 0, 0, 0, 0, 0, 0)
    with GcsPeer() as gcs:
        out = _serve(gcs)
        try:
            gcs.send(gcs.mav.command_long_encode(7, 191, *request))  # our component id, another system
            assert _answered(gcs, out, "COMMAND_ACK", 0.5) is None
            gcs.send(gcs.mav.command_long_encode(0, 191, *request))  # system broadcast, our component
            assert _answered(gcs, out, "COMMAND_ACK", 5).result == mavlink2.MAV_RESULT_ACCEPTED
        finally:
            out.close()
    for allow, result in ((False, mavlink2.MAV_RESULT_DENIED), (True, mavlink2.MAV_RESULT_ACCEPTED)):
        with GcsPeer(system_id=9, component_id=1) as other:  # not our system, not a GCS
            out = _serve(other, accept_commands_from_any_system=allow)
            try:
                other.send(other.mav.command_long_encode(1, 191, *request))
                assert _answered(other, out, "COMMAND_ACK", 5).result == result
            finally:
                out.close()


def test_messages_for_another_component_or_system_are_not_acted_on() -> None:
    """PARAM_SET, PARAM_REQUEST_* and COMMAND_LONG addressed to the autopilot (component 1) or to another
    system change nothing and get no answer; parameters also answer the component broadcast (0), commands not."""
    config = Config()
    with GcsPeer() as gcs:
        settings = MavlinkSettings(connect=f"udpout:127.0.0.1:{gcs.port}", system_id=1)
        out = MavlinkOutput(settings)
        out.open()
        table = ParamTable(config, 400.0)
        out.attach(table, Commands(out.intervals, out.request_message, None), tick_period_us=20_000)
        try:
            out.send_heartbeat(critical=False)
            assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", out.poll)
            gcs.heartbeat()
            set_cutoff = (b"TILT_LPF_HZ", 2.0, mavlink2.MAV_PARAM_TYPE_REAL32)
            request = (cmd.MAV_CMD_SET_MESSAGE_INTERVAL, 0, cmd.MSG_ATTITUDE, -1, 0, 0, 0, 0, 0)
            for target in ((1, 1), (2, 191), (2, 0), (1, 190)):
                gcs.send(gcs.mav.param_set_encode(*target, *set_cutoff))
                gcs.send(gcs.mav.param_request_list_encode(*target))
                gcs.send(gcs.mav.param_request_read_encode(*target, b"TILT_LPF_HZ", -1))
                gcs.send(gcs.mav.command_long_encode(*target, *request))
            gcs.send(gcs.mav.command_long_encode(1, 0, *request))  # a command to every component: not ours to ack
            answered = gcs.wait_for(lambda m: m.get_type() in ("PARAM_VALUE", "COMMAND_ACK"), out.poll, 1.0)
            assert answered is None, answered
            assert table.config.filter.cutoff_hz == config.filter.cutoff_hz and out.intervals.intervals_us == {}
            # The same messages to us are acted on: the filter of the table changes, the interval is set.
            gcs.send(gcs.mav.param_set_encode(1, 0, *set_cutoff))
            value = _answered(gcs, out, "PARAM_VALUE", 5)
            assert (value.param_id, value.param_value) == ("TILT_LPF_HZ", 2.0) and table.config.filter.cutoff_hz == 2.0
            gcs.send(gcs.mav.command_long_encode(1, 191, *request))
            assert _answered(gcs, out, "COMMAND_ACK", 5).result == mavlink2.MAV_RESULT_ACCEPTED
            assert out.intervals.intervals_us == {cmd.MSG_ATTITUDE: -1}
        finally:
            out.close()


# ----------------------------------------------------------------------------- a running `tiltlink run`


def _tiltlink() -> str:
    return str(Path(sys.executable).with_name("tiltlink"))


def _write_config(tmp_path: Path, key_file: Path, port: int) -> Path:
    config = tmp_path / "tiltlink.toml"
    config.write_text(
        '[sensor]\ndriver = "sim"\n[rerun]\nsink = "off"\n'
        f'[mavlink]\nconnect = "udpout:127.0.0.1:{port}"\nsigning_key_file = "{key_file}"\n',
        encoding="utf-8",
    )
    return config


def test_a_world_readable_key_file_stops_tiltlink_run_with_exit_2(tmp_path: Path) -> None:
    key_file = tmp_path / "signing.key"
    key_file.write_text(KEY_HEX + "\n", encoding="ascii")
    key_file.chmod(0o644)
    config = _write_config(tmp_path, key_file, 14999)
    proc = subprocess.run(
        [_tiltlink(), "run", "--config", str(config), "--duration", "5"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tiltlink: error: {config}: [mavlink].signing_key_file = ")
    assert "mode 0644" in lines[0] and "chmod 600" in lines[0] and KEY_HEX not in proc.stderr


# Real processes and sockets on a shared 2-core machine: a rare load-induced miss is retried.
@pytest.mark.flaky(reruns=2)
def test_a_running_tiltlink_signs_and_answers_only_signed_requests(tmp_path: Path) -> None:
    key_file = tmp_path / "signing.key"
    key_file.write_text(KEY_HEX + "\n", encoding="ascii")
    key_file.chmod(0o600)
    with _signing_gcs() as gcs:
        config = _write_config(tmp_path, key_file, gcs.port)
        proc = subprocess.Popen(
            [_tiltlink(), "-v", "run", "--config", str(config), "--duration", "60"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert gcs.wait_for(lambda m: m.get_type() == "ATTITUDE", timeout_s=15), "no verifiable ATTITUDE"
            assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", timeout_s=5)
            for m in gcs.received:
                _assert_signed_with(m, KEY)
            assert {"HEARTBEAT", "ATTITUDE"} <= {m.get_type() for m in gcs.received}
            gcs.heartbeat()
            # Signed PARAM_REQUEST_LIST: every parameter comes back, signed.
            signed_list = _send_raw(gcs, gcs.mav, gcs.mav.param_request_list_encode(1, 191))
            first = _answered(gcs, None, "PARAM_VALUE", 5)
            assert first is not None
            count = first.param_count
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and len(_indices(gcs)) < count:
                gcs.pump()
            assert _indices(gcs) == set(range(count))
            request = gcs.mav.command_long_encode(1, 191, cmd.MAV_CMD_REQUEST_MESSAGE, 0, cmd.MSG_HEARTBEAT, *[0] * 6)
            signed_command = _send_raw(gcs, gcs.mav, request)
            ack = _answered(gcs, None, "COMMAND_ACK", 5)
            assert ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED
            # Unsigned, another key, and byte-for-byte replays of the two signed requests: all ignored.
            unsigned = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            other = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            _setup_signing(other, OTHER_KEY)
            for packer in (unsigned, other):
                _send_raw(gcs, packer, gcs.mav.param_request_list_encode(1, 191))
                _send_raw(gcs, packer, request)
            gcs.sock.sendto(signed_list, gcs.peer)
            gcs.sock.sendto(signed_command, gcs.peer)
            gcs.received.clear()
            gcs.wait_for(lambda m: False, timeout_s=2.0)
            kinds = {m.get_type() for m in gcs.received}
            assert "ATTITUDE" in kinds  # still running and signing
            assert not kinds & {"PARAM_VALUE", "COMMAND_ACK"}, kinds
            for m in gcs.received:
                _assert_signed_with(m, KEY)
            # A fresh signed request is still answered.
            _send_raw(gcs, gcs.mav, request)
            assert _answered(gcs, None, "COMMAND_ACK", 5) is not None
        finally:
            proc.terminate()
            _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "not signed with our key" in err
    assert re.search(r"MAVLink signing: \d+ received message\(s\) ignored in all", err), err
    assert KEY_HEX not in err and KEY_HEX.upper() not in err


def _indices(gcs: GcsPeer) -> set[int]:
    return {m.param_index for m in gcs.received if m.get_type() == "PARAM_VALUE"}
