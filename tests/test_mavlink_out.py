"""tiltlink.mavlink.output over real links: UDP and TCP sockets on 127.0.0.1, a pseudo-terminal, MAVSDK.

No mocks. Every wait is bounded by a deadline (so no test can hang) and no test asserts a duration.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import math
import os
import select
import socket
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.config import MavlinkSettings
from tiltlink.errors import OutputError
from tiltlink.mavlink.connection import MavlinkCounters
from tiltlink.mavlink.output import MavlinkOutput
from tiltlink.mavlink.wire import statustext_bytes, time_boot_ms
from tiltlink.samples import TickBatch

WAIT_S = 3.0  # upper bound for any single wait in these tests
EPOCH_NS = 1_000_000_000_000  # an arbitrary monotonic "boot" time


# ----------------------------------------------------------------------------- helpers


def settings(connect: str, **changes: object) -> MavlinkSettings:
    s = dataclasses.replace(MavlinkSettings(connect=connect), **changes)
    s.validate("[mavlink]")
    return s


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def udp_listener() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.05)
        yield sock
    finally:
        sock.close()


def wait_until(
    condition: Callable[[], bool], step: Callable[[], None] | None = None, timeout_s: float = WAIT_S
) -> bool:
    """Calls step() until condition() holds or the deadline passes; returns condition()."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        if step is not None:
            step()
        time.sleep(0.01)
    return True


def recv_datagrams(sock: socket.socket, count: int, timeout_s: float = WAIT_S) -> list[bytes]:
    """Up to count datagrams, stopping at the deadline."""
    out: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < count and time.monotonic() < deadline:
        try:
            out.append(sock.recv(65535))
        except TimeoutError:
            continue
    return out


def split_packets(datagram: bytes) -> list[bytes]:
    """The MAVLink 2 packets of a datagram, which must hold whole packets only (from their length fields)."""
    packets, i = [], 0
    while i < len(datagram):
        assert datagram[i] == 0xFD, f"not MAVLink 2 at byte {i}: 0x{datagram[i]:02X}"
        assert i + 10 <= len(datagram), "a header cut short"
        size = 10 + datagram[i + 1] + 2 + (13 if datagram[i + 2] & 0x01 else 0)  # header, payload, CRC, signature
        assert i + size <= len(datagram), "a packet cut short"
        packets.append(datagram[i : i + size])
        i += size
    return packets


def recv_packets(sock: socket.socket, count: int, timeout_s: float = WAIT_S) -> list[bytes]:
    """Datagrams until they hold at least count MAVLink packets (or the deadline), as a list of packets."""
    packets: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while len(packets) < count and time.monotonic() < deadline:
        packets += [p for d in recv_datagrams(sock, 1, deadline - time.monotonic()) for p in split_packets(d)]
    return packets


def decode_datagrams(datagrams: list[bytes]) -> list[mavlink2.MAVLink_message]:
    """Each datagram must hold whole MAVLink 2 packets, each one message for pymavlink's v2 parser."""
    parser = mavlink2.MAVLink(None)
    messages = []
    for packet in (p for data in datagrams for p in split_packets(data)):
        decoded = parser.parse_buffer(packet)
        assert decoded is not None and len(decoded) == 1
        messages.append(decoded[0])
    return messages


def decode_stream(data: bytes) -> list[mavlink2.MAVLink_message]:
    """Messages in a byte stream (TCP, serial); every packet must be MAVLink 2."""
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    messages = [m for m in (parser.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
    assert all(m.get_msgbuf()[0] == 0xFD for m in messages)
    return messages


def v2_peer(connect: str, system_id: int, component_id: int) -> mavutil.mavfile:
    """A pymavlink connection for the other end (fake autopilot), MAVLink 2 without os.environ."""
    conn = mavutil.mavlink_connection(connect, source_system=system_id, source_component=component_id)
    conn.mav = mavlink2.MAVLink(conn, srcSystem=system_id, srcComponent=component_id)
    conn.mav.robust_parsing = True
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    conn.first_byte = False
    return conn


def heartbeat_bytes(system_id: int, component_id: int, autopilot: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    return mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, autopilot, 0, 0, mavlink2.MAV_STATE_STANDBY).pack(mav)


def make_ticks(valid: list[bool], offsets_ns: list[int], seed: int = 7) -> TickBatch:
    """A synthetic TickBatch; attitude from random angles, quaternion per SPEC §5."""
    rng = np.random.default_rng(seed)
    k = len(valid)
    roll = rng.uniform(-math.pi, math.pi, k)
    pitch = rng.uniform(-math.pi / 2, math.pi / 2, k)
    half_r, half_p = roll / 2, pitch / 2
    quaternion = np.column_stack(
        [
            np.cos(half_r) * np.cos(half_p),
            np.sin(half_r) * np.cos(half_p),
            np.cos(half_r) * np.sin(half_p),
            -np.sin(half_r) * np.sin(half_p),
        ]
    )
    valid_arr = np.array(valid, dtype=bool)
    return TickBatch(
        t_mono_ns=EPOCH_NS + np.array(offsets_ns, dtype=np.int64),
        m_tilt=rng.normal(size=(k, 3)),
        pitch_deg=rng.uniform(-180, 180, k),
        roll_deg=rng.uniform(-180, 180, k),
        mav_roll_rad=roll,
        mav_pitch_rad=pitch,
        quaternion=quaternion,
        rate_frd_rad_s=rng.normal(scale=0.3, size=(k, 3)),
        norm=np.where(valid_arr, 1.0, 1.5),
        valid=valid_arr,
        reason=np.where(valid_arr, "", "norm_high"),
    )


def poll_and_beat(out: MavlinkOutput) -> None:
    out.poll()
    out.send_heartbeat(critical=False)


def valid_batch(count: int) -> TickBatch:
    return make_ticks([True] * count, [20_000_000 * i for i in range(count)])


# ----------------------------------------------------------------------------- API and pure parts


def test_public_api_is_pinned() -> None:
    names = {"open", "close", "poll", "send_heartbeat", "send_ticks", "send_statustext", "__enter__", "__exit__"}
    assert names <= set(dir(MavlinkOutput))
    assert isinstance(MavlinkOutput.system_id, property)
    assert list(inspect.signature(MavlinkOutput.send_ticks).parameters) == ["self", "ticks", "epoch_ns"]
    assert list(inspect.signature(MavlinkOutput.send_statustext).parameters) == ["self", "severity", "text"]
    assert list(inspect.signature(MavlinkOutput.send_heartbeat).parameters) == ["self", "critical"]
    out = MavlinkOutput(settings("udpout:127.0.0.1:9"))  # no I/O in the constructor
    assert isinstance(out.counters, MavlinkCounters) and out.counters.sent == {} and out.counters.write_errors == 0
    assert out.system_id == 1
    assert MavlinkOutput(settings("udpout:127.0.0.1:9", system_id=17)).system_id == 17


def test_time_boot_ms_is_clamped_to_uint32() -> None:
    t = EPOCH_NS + np.array([-5_000_000, 0, 1_999_999, 2_000_000, 5 * 10**15])
    assert time_boot_ms(t, EPOCH_NS).tolist() == [0, 0, 1, 2, 2**32 - 1]


def test_statustext_bytes_fit_50_without_splitting_a_character() -> None:
    assert statustext_bytes("sensor lost") == b"tiltlink: sensor lost"
    assert statustext_bytes("a\nb\x00  c") == b"tiltlink: a b c"
    long = statustext_bytes("x" * 80)
    assert long == b"x" * 50
    # 49 ASCII bytes then a 2-byte character: the character does not fit and is dropped whole.
    cut = statustext_bytes("y" * 49 + "é" + "z" * 10)
    assert cut == b"y" * 49
    assert len(statustext_bytes("ł" * 40)) == 50 and statustext_bytes("ł" * 40).decode("utf-8") == "ł" * 25


def test_calls_before_open_and_bad_severity_raise() -> None:
    out = MavlinkOutput(settings("udpout:127.0.0.1:9"))
    with pytest.raises(RuntimeError, match="not open"):
        out.send_heartbeat(critical=False)
    with pytest.raises(RuntimeError, match="not open"):
        out.poll()
    with pytest.raises(ValueError, match=r"severity 'loud': must be one of info, notice, warning, error, critical"):
        out.send_statustext("loud", "x")
    out.close()  # closing an output that was never opened is fine


# ----------------------------------------------------------------------------- 1. udpout: what goes on the wire


def test_udpout_heartbeat_and_ticks_on_the_wire() -> None:
    valid = [True, False, True, True, False, True]
    offsets = [-5_000_000, 20_000_000, 40_500_000, 1_234_567_891_000_000, 80_000_000, 5 * 10**15]
    ticks = make_ticks(valid, offsets)
    with udp_listener() as listener, MavlinkOutput(settings(f"udpout:127.0.0.1:{listener.getsockname()[1]}")) as out:
        out.send_heartbeat(critical=False)
        out.send_heartbeat(critical=True)
        published = out.send_ticks(ticks, EPOCH_NS)
        assert published == 4
        datagrams = recv_datagrams(listener, 2 + 4)
        assert len(recv_datagrams(listener, 1, timeout_s=0.2)) == 0  # nothing for the invalid ticks
        # a datagram per heartbeat, and one per valid tick holding its four messages
        assert [len(split_packets(d)) for d in datagrams] == [1, 1, 4, 4, 4, 4]
        assert out.counters.sent == {"HEARTBEAT": 2, "ATTITUDE": 4, "ATTITUDE_QUATERNION": 4, "NAMED_VALUE_FLOAT": 8}
        assert out.counters.write_errors == 0 and out.counters.unsent == 0

    messages = decode_datagrams(datagrams)
    assert len(messages) == 18
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in messages} == {(1, 191)}
    seqs = [m.get_seq() for m in messages]
    assert seqs == list(range(18))

    for hb, status in zip(messages[:2], (mavlink2.MAV_STATE_ACTIVE, mavlink2.MAV_STATE_CRITICAL), strict=True):
        assert hb.get_type() == "HEARTBEAT"
        assert hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
        assert hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
        assert hb.base_mode == 0 and hb.custom_mode == 0 and hb.mavlink_version == 3
        assert hb.system_status == status

    expected_ms = [0, 40, 1_234_567_891, 2**32 - 1]
    rest = messages[2:]
    for n, i in enumerate(np.flatnonzero(ticks.valid)):
        att, quat, nv_pitch, nv_roll = rest[4 * n : 4 * n + 4]
        rates = ticks.rate_frd_rad_s[i]
        assert att.get_type() == "ATTITUDE"
        assert att.time_boot_ms == expected_ms[n]
        assert att.roll == pytest.approx(ticks.mav_roll_rad[i], rel=1e-6)
        assert att.pitch == pytest.approx(ticks.mav_pitch_rad[i], rel=1e-6)
        assert att.yaw == 0 and att.yawspeed == 0
        assert att.rollspeed == pytest.approx(rates[0], rel=1e-6)
        assert att.pitchspeed == pytest.approx(rates[1], rel=1e-6)
        assert quat.get_type() == "ATTITUDE_QUATERNION"
        assert quat.time_boot_ms == expected_ms[n]
        assert [quat.q1, quat.q2, quat.q3, quat.q4] == pytest.approx(ticks.quaternion[i], rel=1e-6)
        assert (quat.rollspeed, quat.pitchspeed, quat.yawspeed) == pytest.approx((rates[0], rates[1], 0.0), rel=1e-6)
        assert list(quat.repr_offset_q) == [0, 0, 0, 0]
        assert (nv_pitch.get_type(), nv_pitch.name, nv_pitch.time_boot_ms) == (
            "NAMED_VALUE_FLOAT",
            "TILT_PITCH",
            att.time_boot_ms,
        )
        assert nv_pitch.value == pytest.approx(ticks.pitch_deg[i], rel=1e-6)
        assert (nv_roll.get_type(), nv_roll.name) == ("NAMED_VALUE_FLOAT", "TILT_ROLL")
        assert nv_roll.value == pytest.approx(ticks.roll_deg[i], rel=1e-6)


def test_tick_messages_are_byte_identical_to_pymavlink_pack() -> None:
    """send_ticks packs the tick messages itself: every datagram equals pymavlink's encode().pack() of the same values.

    Values that exercise MAVLink 2's trailing-zero trimming (zero rates, an all-zero tick), -0.0,
    NaN and inf, time_boot_ms clamped at both ends, and enough messages for the sequence to wrap.
    """
    count = 80  # 320 tick messages: seq wraps past 255
    ticks = make_ticks([True] * count, [20_000_000 * i for i in range(count)], seed=3)
    ticks.rate_frd_rad_s[::3] = 0.0
    ticks.rate_frd_rad_s[1::5, 1] = -0.0
    for field in (ticks.mav_roll_rad, ticks.mav_pitch_rad, ticks.pitch_deg, ticks.roll_deg):
        field[7] = 0.0
    ticks.quaternion[7] = 0.0
    ticks.rate_frd_rad_s[7] = 0.0
    ticks.t_mono_ns[7] = EPOCH_NS  # time_boot_ms 0: an all-zero payload keeps one byte
    ticks.t_mono_ns[8] = EPOCH_NS - 10**9  # before the epoch: clamped to 0
    ticks.t_mono_ns[9] = EPOCH_NS + 2**33 * 10**6  # clamped to 2**32 - 1
    ticks.pitch_deg[10], ticks.roll_deg[10], ticks.mav_roll_rad[11] = np.nan, np.inf, -np.inf
    with (
        udp_listener() as listener,
        MavlinkOutput(settings(f"udpout:127.0.0.1:{listener.getsockname()[1]}", component_id=42)) as out,
    ):
        datagrams = []
        for part in (slice(0, count // 2), slice(count // 2, count)):  # two halves: the receive buffer holds ~250
            batch = TickBatch(**{f.name: getattr(ticks, f.name)[part] for f in dataclasses.fields(ticks)})
            assert out.send_ticks(batch, EPOCH_NS) == count // 2
            datagrams += recv_datagrams(listener, count // 2)  # a datagram per tick
    reference = mavlink2.MAVLink(None, srcSystem=1, srcComponent=42)
    expected = []
    for i in range(count):
        ms = int(time_boot_ms(ticks.t_mono_ns[i : i + 1], EPOCH_NS)[0])
        rr, pr = float(ticks.rate_frd_rad_s[i, 0]), float(ticks.rate_frd_rad_s[i, 1])
        roll, pitch = float(ticks.mav_roll_rad[i]), float(ticks.mav_pitch_rad[i])
        q = [float(v) for v in ticks.quaternion[i]]
        for msg in (
            reference.attitude_encode(ms, roll, pitch, 0.0, rr, pr, 0.0),
            reference.attitude_quaternion_encode(ms, *q, rr, pr, 0.0, (0.0, 0.0, 0.0, 0.0)),
            reference.named_value_float_encode(ms, b"TILT_PITCH", float(ticks.pitch_deg[i])),
            reference.named_value_float_encode(ms, b"TILT_ROLL", float(ticks.roll_deg[i])),
        ):
            expected.append(msg.pack(reference))
            reference.seq = (reference.seq + 1) % 256
    assert [len(split_packets(d)) for d in datagrams] == [4] * count
    packets = [p for d in datagrams for p in split_packets(d)]
    assert len(packets) == len(expected)
    for n, (got, want) in enumerate(zip(packets, expected, strict=True)):
        assert got == want, f"message {n}: {got.hex()} != {want.hex()}"
    decoded = decode_datagrams(datagrams)  # and pymavlink's parser takes every one (CRC, lengths)
    assert [m.get_type() for m in decoded[:4]] == ["ATTITUDE", "ATTITUDE_QUATERNION"] + ["NAMED_VALUE_FLOAT"] * 2
    assert decoded[4 * 9].time_boot_ms == 2**32 - 1 and decoded[4 * 8].time_boot_ms == 0


@pytest.mark.parametrize(
    ("switches", "expected"),
    [
        ({"send_quaternion": False, "send_named_values": False}, {"ATTITUDE": 3}),
        ({"send_attitude": False, "send_named_values": False}, {"ATTITUDE_QUATERNION": 3}),
        ({"send_attitude": False, "send_quaternion": False}, {"NAMED_VALUE_FLOAT": 6}),
    ],
)
def test_each_message_kind_can_be_switched_off(switches: dict[str, bool], expected: dict[str, int]) -> None:
    with udp_listener() as listener:
        with MavlinkOutput(settings(f"udpout:127.0.0.1:{listener.getsockname()[1]}", **switches)) as out:
            assert out.send_ticks(valid_batch(3), EPOCH_NS) == 3
            assert out.counters.sent == expected
        types = [m.get_type() for m in decode_datagrams(recv_packets(listener, sum(expected.values())))]
        assert {t: types.count(t) for t in set(types)} == expected


def test_nothing_published_when_every_kind_is_off() -> None:
    off = {"send_attitude": False, "send_quaternion": False, "send_named_values": False}
    with MavlinkOutput(settings(f"udpout:127.0.0.1:{free_port(socket.SOCK_DGRAM)}", **off)) as out:
        assert out.send_ticks(valid_batch(3), EPOCH_NS) == 0
        assert out.counters.sent == {}


# ----------------------------------------------------------------------------- 2. system id


def test_system_id_adopted_from_autopilot_heartbeat_only() -> None:
    environ_before = dict(os.environ)
    port = free_port(socket.SOCK_DGRAM)
    autopilot = v2_peer(f"udpin:127.0.0.1:{port}", 42, 1)
    companion = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with MavlinkOutput(settings(f"udpout:127.0.0.1:{port}")) as out:
            assert out.system_id == 1
            out.send_heartbeat(critical=False)  # so the fake autopilot learns our address
            first = autopilot.recv_match(type="HEARTBEAT", blocking=True, timeout=WAIT_S)
            assert first is not None and (first.get_srcSystem(), first.get_srcComponent()) == (1, 191)
            our_address = next(iter(autopilot.clients))

            # Another companion (autopilot INVALID) does not give us its id.
            companion.sendto(heartbeat_bytes(77, 191, mavlink2.MAV_AUTOPILOT_INVALID), our_address)
            assert wait_until(lambda: out.counters.received >= 1, out.poll)
            assert out.system_id == 1

            autopilot.mav.heartbeat_send(
                mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mavlink2.MAV_STATE_STANDBY
            )
            assert wait_until(lambda: out.system_id == 42, out.poll)

            # Adopted once: a later companion or autopilot heartbeat does not change it.
            companion.sendto(heartbeat_bytes(77, 191, mavlink2.MAV_AUTOPILOT_INVALID), our_address)
            companion.sendto(heartbeat_bytes(55, 1, mavlink2.MAV_AUTOPILOT_PX4), our_address)
            assert wait_until(lambda: out.counters.received >= 4, out.poll)
            assert out.system_id == 42

            out.send_heartbeat(critical=False)
            out.send_ticks(valid_batch(1), EPOCH_NS)
            seen = []
            wait_until(lambda: len(seen) >= 5, lambda: seen.extend(iter(autopilot.recv_msg, None)))
            assert [m.get_type() for m in seen] == [
                "HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "NAMED_VALUE_FLOAT", "NAMED_VALUE_FLOAT"
            ]  # fmt: skip
            assert {(m.get_srcSystem(), m.get_srcComponent()) for m in seen} == {(42, 191)}
            assert all(m.get_msgbuf()[0] == 0xFD for m in seen)
    finally:
        companion.close()
        autopilot.close()
    assert dict(os.environ) == environ_before  # receiving MAVLink 2 did not make pymavlink set MAVLINK20


def test_a_poll_with_nothing_waiting_returns_at_once_and_what_arrives_next_is_read() -> None:
    port = free_port(socket.SOCK_DGRAM)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with MavlinkOutput(settings(f"udpin:127.0.0.1:{port}")) as out:
            for _ in range(3):
                out.poll()
            assert (out.counters.received, out.counters.poll_max_ns, out.counters.poll_max_cpu_ns) == (0, 0, 0)
            # two packets in one datagram: after the first, the second is in the parser, not in the socket
            two = heartbeat_bytes(77, 191, mavlink2.MAV_AUTOPILOT_INVALID) + heartbeat_bytes(
                78, 191, mavlink2.MAV_AUTOPILOT_INVALID
            )
            peer.sendto(two, ("127.0.0.1", port))
            assert wait_until(lambda: out.counters.received >= 2, out.poll)
            assert out.counters.poll_max_ns > 0
            out.send_statustext("info", "one")
            out.send_statustext("info", "two")  # rate-limited: it waits for a poll, which flushes it
            assert out.counters.sent.get("STATUSTEXT") == 1
            assert wait_until(lambda: out.counters.sent.get("STATUSTEXT") == 2, out.poll)
    finally:
        peer.close()


def test_explicit_system_id_is_never_changed() -> None:
    with (
        udp_listener() as listener,
        MavlinkOutput(settings(f"udpout:127.0.0.1:{listener.getsockname()[1]}", system_id=9)) as out,
    ):
        out.send_heartbeat(critical=False)
        _, our_address = listener.recvfrom(65535)
        listener.sendto(heartbeat_bytes(42, 1, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA), our_address)
        assert wait_until(lambda: out.counters.received >= 1, out.poll)
        assert out.system_id == 9
        out.send_heartbeat(critical=False)
        (message,) = decode_datagrams(recv_datagrams(listener, 1))
        assert message.get_srcSystem() == 9


def test_attitude_is_taken_from_the_autopilots_component_only() -> None:
    """Issue 20: ATTITUDE from a GCS, a companion, tiltlink's own source or an unknown autopilot is not kept."""

    def attitude_bytes(system_id: int, component_id: int, roll: float) -> bytes:
        mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        return mav.attitude_encode(0, roll, 0.02, 0.0, 0.0, 0.0, 0.0).pack(mav)

    with (
        udp_listener() as listener,
        MavlinkOutput(settings(f"udpout:127.0.0.1:{listener.getsockname()[1]}")) as out,
    ):
        out.send_heartbeat(critical=False)
        _, our_address = listener.recvfrom(65535)
        listener.sendto(attitude_bytes(1, 1, 0.1), our_address)  # before its HEARTBEAT: not known as the autopilot
        listener.sendto(heartbeat_bytes(1, 1, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA), our_address)
        for source in ((255, 190), (1, 197), (1, 191), (2, 1)):  # GCS, companion, tiltlink's own, another vehicle
            listener.sendto(attitude_bytes(*source, 0.2), our_address)
        listener.sendto(attitude_bytes(1, 1, 0.3), our_address)
        assert wait_until(lambda: out.counters.received >= 7, out.poll)
        taken = out.take_autopilot_attitudes()
        assert [(roll, pitch) for _, roll, pitch in taken] == [(pytest.approx(0.3), pytest.approx(0.02))]
        assert out.take_autopilot_attitudes() == []


# ----------------------------------------------------------------------------- 3. TCP


def read_stream(sock: socket.socket, until: Callable[[list[mavlink2.MAVLink_message]], bool]) -> list:
    data = b""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        ready, _, _ = select.select([sock], [], [], 0.05)
        if ready:
            chunk = sock.recv(65535)
            if not chunk:
                break
            data += chunk
            if until(decode_stream(data)):
                break
    return decode_stream(data)


def test_tcp_client_messages_arrive_and_a_closed_peer_is_quiet(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        with MavlinkOutput(settings(f"tcp:127.0.0.1:{server.getsockname()[1]}")) as out:
            peer, _ = server.accept()
            with peer:
                out.send_heartbeat(critical=False)
                assert out.send_ticks(valid_batch(2), EPOCH_NS) == 2
                messages = read_stream(peer, lambda m: len(m) >= 9)
                assert [m.get_type() for m in messages][:2] == ["HEARTBEAT", "ATTITUDE"]
                assert len(messages) == 9
                assert {(m.get_srcSystem(), m.get_srcComponent()) for m in messages} == {(1, 191)}
            # The peer is gone: polling and sending neither raise nor print (pymavlink would print each time);
            # the output connects again (issue 5), and the server still listens, so it is back.
            for _ in range(5):
                out.poll()
                out.send_heartbeat(critical=False)
                time.sleep(0.01)
            assert wait_until(lambda: out.counters.reconnects > 0, lambda: poll_and_beat(out))
            again, _ = server.accept()
            with again:
                assert wait_until(lambda: out.link_up, lambda: poll_and_beat(out))
                assert any(m.get_type() == "HEARTBEAT" for m in read_stream(again, lambda m: len(m) >= 1))
    assert capsys.readouterr().out == ""


def test_tcpin_sends_nothing_until_a_client_connects() -> None:
    port = free_port(socket.SOCK_STREAM)
    with MavlinkOutput(settings(f"tcpin:127.0.0.1:{port}")) as out:
        out.send_heartbeat(critical=False)
        assert out.counters.unsent == 1 and out.counters.sent == {}
        with socket.create_connection(("127.0.0.1", port), timeout=WAIT_S) as client:
            # pymavlink accepts the client while reading, i.e. in poll().
            assert wait_until(lambda: out.counters.sent.get("HEARTBEAT", 0) > 0, lambda: poll_and_beat(out))
            messages = read_stream(client, lambda m: len(m) >= 1)
            assert messages and messages[0].get_type() == "HEARTBEAT" and messages[0].get_srcComponent() == 191


# ----------------------------------------------------------------------------- 4. udpin


def test_udpin_sends_are_noops_until_a_peer_has_sent() -> None:
    port = free_port(socket.SOCK_DGRAM)
    with MavlinkOutput(settings(f"udpin:127.0.0.1:{port}", statustext_min_interval_s=0.0)) as out:
        out.send_heartbeat(critical=False)
        assert out.send_ticks(valid_batch(2), EPOCH_NS) == 0
        out.send_statustext("info", "nobody listens")
        out.poll()
        assert out.counters.sent == {} and out.counters.write_errors == 0
        assert out.counters.unsent == 1 + 2 * 4 + 1

        with udp_listener() as peer:
            peer.sendto(heartbeat_bytes(245, 190, mavlink2.MAV_AUTOPILOT_INVALID), ("127.0.0.1", port))
            assert wait_until(lambda: out.counters.received >= 1, out.poll)
            out.send_heartbeat(critical=False)
            (message,) = decode_datagrams(recv_datagrams(peer, 1))
            assert message.get_type() == "HEARTBEAT" and message.get_srcSystem() == 1


def test_udpout_with_nobody_listening_never_fails_and_a_late_peer_gets_what_follows(caplog) -> None:
    """Issue 5, UDP peer absent: datagrams to a closed port (ICMP port unreachable) are no error, no log line."""
    port = free_port(socket.SOCK_DGRAM)  # nobody bound to it
    with MavlinkOutput(settings(f"udpout:127.0.0.1:{port}", statustext_min_interval_s=0.0)) as out:
        for i in range(50):
            out.send_heartbeat(critical=False)
            out.send_ticks(make_ticks([True] * 4, [20_000_000 * (4 * i + k) for k in range(4)]), EPOCH_NS)
            out.send_statustext("info", "nobody listens")
            out.poll()
        assert out.link_up
        assert (out.counters.write_errors, out.counters.read_errors, out.counters.link_down) == (0, 0, 0)
        assert out.counters.sent["HEARTBEAT"] == 50 and out.counters.sent["ATTITUDE"] == 200

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
            peer.bind(("127.0.0.1", port))  # the GCS starts late, on the same port
            peer.settimeout(0.05)
            out.send_heartbeat(critical=False)
            out.send_ticks(make_ticks([True], [20_000_000 * 200]), EPOCH_NS)
            messages = decode_datagrams(recv_packets(peer, 5))
            assert [m.get_type() for m in messages][:2] == ["HEARTBEAT", "ATTITUDE"]
            assert messages[1].time_boot_ms == 4000
        assert out.counters.write_errors == 0
    assert not [r for r in caplog.records if r.levelname in ("WARNING", "ERROR")], caplog.text


# ----------------------------------------------------------------------------- 5. serial over a pseudo-terminal


def read_master(master: int, timeout_s: float = 0.05) -> bytes:
    data = b""
    while select.select([master], [], [], timeout_s)[0]:
        data += os.read(master, 65536)
        timeout_s = 0.0
    return data


def test_serial_pty_messages_arrive_and_a_full_link_never_blocks(caplog) -> None:
    master, slave = os.openpty()
    try:
        device = os.ttyname(slave)
        with MavlinkOutput(settings(f"{device},57600", serial_write_timeout_s=0.05)) as out:
            os.close(slave)
            slave = -1
            out.send_heartbeat(critical=False)
            assert out.send_ticks(valid_batch(2), EPOCH_NS) == 2
            data = b""
            deadline = time.monotonic() + WAIT_S
            while len(decode_stream(data)) < 9 and time.monotonic() < deadline:
                data += read_master(master)
            messages = decode_stream(data)
            assert [m.get_type() for m in messages][:2] == ["HEARTBEAT", "ATTITUDE"] and len(messages) == 9
            assert {(m.get_srcSystem(), m.get_srcComponent()) for m in messages} == {(1, 191)}

            # Nobody reads the master: the pty buffer fills, a write times out, and every call still returns.
            big = valid_batch(50)
            calls = 0
            for _ in range(100):
                out.send_ticks(big, EPOCH_NS)
                calls += 1
                if out.counters.write_errors:
                    break
            c = out.counters
            # a tick's four messages are one write: the one that timed out counts all four
            assert c.write_errors == 4
            assert "(4 failed or skipped since the last report)" in caplog.text
            skipped_before = c.skipped
            assert out.send_ticks(big, EPOCH_NS) == 0  # in the holdoff: skipped without waiting
            calls += 1
            assert c.skipped == skipped_before + 50 * 4
            # every message is accounted for: written, failed or skipped
            assert sum(c.sent.values()) + c.write_errors + c.skipped == 1 + 2 * 4 + calls * 50 * 4

            # Once the master is read again, messages get through again.
            read_master(master)
            got: list[mavlink2.MAVLink_message] = []

            def step() -> None:
                out.send_heartbeat(critical=True)
                got.extend(m for m in decode_stream(read_master(master)) if m.get_type() == "HEARTBEAT")

            assert wait_until(lambda: bool(got), step, timeout_s=WAIT_S)
            assert got[-1].system_status == mavlink2.MAV_STATE_CRITICAL
    finally:
        if slave >= 0:
            os.close(slave)
        os.close(master)


# ----------------------------------------------------------------------------- 6. STATUSTEXT


def statustexts(listener: socket.socket, count: int) -> list[mavlink2.MAVLink_statustext_message]:
    return [m for m in decode_datagrams(recv_packets(listener, count)) if m.get_type() == "STATUSTEXT"]


def raw_text(message: mavlink2.MAVLink_statustext_message) -> bytes:
    """The text field's bytes (pymavlink 2.4.50 decodes .text as ASCII with replacement characters)."""
    payload = bytes(message.get_msgbuf()[10:-2])  # MAVLink 2 header is 10 bytes, CRC 2, unsigned
    return payload[1:51].rstrip(b"\x00")


LONG_TEXT = "rejected 35% of samples in 5 s: vibration or acceleration?"


def test_statustext_truncated_and_severity_mapped() -> None:
    with udp_listener() as listener:
        connect = f"udpout:127.0.0.1:{listener.getsockname()[1]}"
        with MavlinkOutput(settings(connect, statustext_min_interval_s=0.0)) as out:
            out.send_statustext("warning", LONG_TEXT)
            out.send_statustext("critical", "ż" * 30)
            for severity in ("info", "notice", "error"):
                out.send_statustext(severity, severity)
            received = statustexts(listener, 5)
    assert len(received) == 5
    assert raw_text(received[0]) == LONG_TEXT.encode()[:50]  # too long for the prefix: text alone, cut at 50
    assert received[0].severity == mavlink2.MAV_SEVERITY_WARNING
    assert raw_text(received[1]).decode("utf-8") == "ż" * 25 and received[1].severity == mavlink2.MAV_SEVERITY_CRITICAL
    assert [(raw_text(m), m.severity) for m in received[2:]] == [
        (b"tiltlink: info", mavlink2.MAV_SEVERITY_INFO),
        (b"tiltlink: notice", mavlink2.MAV_SEVERITY_NOTICE),
        (b"tiltlink: error", mavlink2.MAV_SEVERITY_ERROR),
    ]
    assert all(len(raw_text(m)) <= 50 for m in received)


def test_statustext_rate_limited_then_flushed_by_poll_in_order() -> None:
    with udp_listener() as listener:
        connect = f"udpout:127.0.0.1:{listener.getsockname()[1]}"
        with MavlinkOutput(settings(connect, statustext_min_interval_s=0.2)) as out:
            for text in ("sensor lost", "sensor back", "calibrated"):
                out.send_statustext("warning", text)
            assert wait_until(lambda: out.counters.sent.get("STATUSTEXT", 0) == 3, out.poll)
            assert out.counters.statustext_dropped == 0
            received = statustexts(listener, 3)
    assert [raw_text(m) for m in received] == [
        b"tiltlink: sensor lost",
        b"tiltlink: sensor back",
        b"tiltlink: calibrated",
    ]


def test_statustext_queue_is_bounded() -> None:
    with udp_listener() as listener:
        connect = f"udpout:127.0.0.1:{listener.getsockname()[1]}"
        with MavlinkOutput(settings(connect, statustext_min_interval_s=60.0)) as out:
            for n in range(11):
                out.send_statustext("info", f"message {n}")
            out.poll()
            assert out.counters.sent == {"STATUSTEXT": 1}
            assert out.counters.statustext_dropped == 2  # 1 sent, 8 pending, the 2 oldest pending dropped
        (first,) = statustexts(listener, 1)
        assert raw_text(first) == b"tiltlink: message 0"


# ----------------------------------------------------------------------------- 7. errors at open


@pytest.mark.parametrize(
    ("connect", "match"),
    [
        ("/dev/ttyS0,fast", r"baud rate 'fast' of /dev/ttyS0 must be a positive integer"),
        ("udpout:127.0.0.1", r"'udpout:127.0.0.1': cannot open: UDP ports must be specified as host:port"),
        ("tcp:127.0.0.1", r"'tcp:127.0.0.1': cannot open: TCP ports must be specified as host:port"),
    ],
)
def test_unopenable_connection_raises_output_error(connect: str, match: str) -> None:
    connect = connect.format(port=free_port(socket.SOCK_STREAM))
    out = MavlinkOutput(MavlinkSettings(connect=connect))  # not validated: the config refuses these (exit 2) first
    with pytest.raises(OutputError, match=match) as info:
        out.open()
    assert "\n" not in str(info.value)
    assert str(info.value).startswith("[mavlink] connect = ")
    with pytest.raises(RuntimeError, match="not open"):
        out.send_heartbeat(critical=False)


@pytest.mark.parametrize("scheme", ["udpin", "udp"])
def test_a_udpin_port_is_never_shared(scheme: str) -> None:
    """Issue 16: pymavlink binds udpin with SO_REUSEADDR, so a second tiltlink shared the port silently."""
    port = free_port(socket.SOCK_DGRAM)
    first = MavlinkOutput(settings(f"{scheme}:127.0.0.1:{port}"))
    first.open()
    try:
        for host in ("127.0.0.1", "0.0.0.0"):  # the same address, or every address
            second = MavlinkOutput(settings(f"{scheme}:{host}:{port}"))
            with pytest.raises(OutputError) as info:
                second.open()
            assert str(info.value) == (
                f"[mavlink] connect = '{scheme}:{host}:{port}': cannot open: UDP port {port} is already in use "
                "by another process"
            )
        # Nor can anything bind it later the way pymavlink does (with SO_REUSEADDR).
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as later:
            later.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            with pytest.raises(OSError, match="in use"):
                later.bind(("127.0.0.1", port))
    finally:
        first.close()
    again = MavlinkOutput(settings(f"{scheme}:127.0.0.1:{port}"))  # free again once closed
    again.open()
    again.close()


# ----------------------------------------------------------------------------- 8. MAVSDK as an independent peer


def test_mavsdk_discovers_tiltlink_as_a_system() -> None:
    mavsdk = pytest.importorskip("mavsdk")
    port = free_port(socket.SOCK_DGRAM)
    configuration = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    with mavsdk.Mavsdk(configuration) as gcs:
        assert gcs.add_any_connection(f"udpin://127.0.0.1:{port}") == mavsdk.ConnectionResult.SUCCESS
        with MavlinkOutput(settings(f"udpout:127.0.0.1:{port}")) as out:
            found: list[tuple[int, list[int], bool]] = []

            def step() -> None:
                out.send_heartbeat(critical=False)
                out.poll()
                for system in gcs.get_systems():
                    found.append((system.get_system_id(), system.component_ids(), system.has_autopilot()))
                    system.destroy()

            assert wait_until(lambda: any(191 in ids for _, ids, _ in found), step)
            # MAVSDK answers as a GCS (autopilot INVALID): our system id stays 1.
            assert wait_until(lambda: out.counters.received > 0, step)
            assert out.system_id == 1
    system_id, component_ids, has_autopilot = next(f for f in found if 191 in f[1])
    assert system_id == 1 and component_ids == [191] and not has_autopilot
    configuration.destroy()


@pytest.mark.parametrize("connect", ["/dev/does-not-exist,57600", "/dev/does-not-exist", "tcp:127.0.0.1:{port}"])
def test_a_missing_serial_port_or_tcp_peer_starts_the_link_down_and_retries(connect: str, caplog) -> None:
    """Issue 5: a serial device or tcp: peer missing at start is not an error; it is retried with backoff."""
    connect = connect.format(port=free_port(socket.SOCK_STREAM))
    with MavlinkOutput(settings(connect, reconnect_min_s=0.01, reconnect_max_s=0.02)) as out:
        assert not out.link_up
        out.send_heartbeat(critical=True)
        out.send_statustext("critical", "kept until the link is back")
        for _ in range(10):
            out.poll()
            time.sleep(0.01)
        assert not out.link_up and out.counters.link_down == 1 and out.counters.sent == {}
        assert out.send_ticks(valid_batch(2), EPOCH_NS) == 0
        assert out.counters.link_down == 1 + 2 * 4  # each message of each tick counted
    assert "link down" in caplog.text and "reconnecting" in caplog.text
