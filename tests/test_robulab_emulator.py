"""The robuLAB10 PURE server emulator: the protocol's byte vectors, every service and result code, the drive
dynamics and watchdog, the fault hooks, the UDP server on 127.0.0.1, and the same server on an event loop in
virtual time.

Requests and notifications are written here by hand (hex from the protocol's vectors, or ``struct``), never
with the driver's codec.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import socket
import statistics
import struct
import time
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from virtual_loop import run_virtual

from pfd.errors import DeviceConnectionError
from pfd.sim_drivers.loopback import DatagramNetwork
from pfd.sim_drivers.robulab_emulator import (
    ROBUROC4_INSTANCE_MAP,
    AsyncPureEmulator,
    DriveProperties,
    PureEmulatorCore,
    PureEmulatorOptions,
    UdpPureEmulator,
    UnicycleModel,
)

CLIENT = ("127.0.0.1", 40000)
OTHER = ("127.0.0.1", 40001)
DRIVE, POSE, BATTERY, IO, INFRARED, LASER = 3, 5, 10, 2, 6, 4
NAMES = ["Directory", "Notification", "IO", "Differential", "Laser", "Localization", "Infrared", "Ultrasound", "Drive", "Diagnostic", "Battery", "Trajectory"]

# The protocol's published vectors.
DRIVE_FWD = bytes.fromhex("FF 03 00 01 CD CC 4C 3E 00 00 00 3F")
DRIVE_STOP = bytes.fromhex("FF 03 00 00 00 00 00 00 00 00 00 00")
DRIVE_BACK = bytes.fromhex("FF 03 00 01 9A 99 99 BE 00 00 80 BF")
DRIVE_ROBUROC4 = bytes.fromhex("FF 06 00 CD CC 4C 3E 00 00 00 3F")
DIRECTORY_GET = bytes.fromhex("01 00 00 00")
PROPERTIES_GET = bytes.fromhex("02 00 03 00")
SUBSCRIBE_DRIVE = bytes.fromhex("03 04 01 00 03 00 05")
SUBSCRIBE_POSE = bytes.fromhex("04 04 01 00 05 00 05")
SUBSCRIBE_BATTERY = bytes.fromhex("05 04 01 00 0A 00 C8")
UNSUBSCRIBE_DRIVE = bytes.fromhex("06 05 01 00 03 00")
REPLACE_ZERO = bytes.fromhex("07 02 05 00") + bytes(32)
DRIVE_STATUS_VECTOR = bytes.fromhex("FF 03 00 39 30 00 00 00 00 00 00 01 CD CC 4C 3E 5C 8F 42 3E 00 00 00 3F 8F C2 F5 3E")
DIRECTORY_RESPONSE_PREFIX = bytes.fromhex(
    "01 00 00 00 00 00 00 00 00 01 00 01 00 01 40 02 00 05 40 03 00 04 40 04 00 02 80 05 00 08 40 06 00 08 40 07 00"
)
PROPERTIES_RESPONSE = bytes.fromhex(
    "02 00 03 00 00 00 00 80 3F 00 00 80 BF 00 00 00 40 00 00 00 C0 00 00 00 3F 00 00 00 3F 00 00 00 40 00 00 00 40 33 33 B3 3E"
)


def request(rid: int, action: int, target: int, payload: bytes = b"") -> bytes:
    return struct.pack("<BBH", rid, action, target) + payload


def subscribe(instance: int, period: int, rid: int = 9) -> bytes:
    return request(rid, 0x04, 1, struct.pack("<HB", instance, period))


def drive(v: float, omega: float, enable: int = 1, instance: int = DRIVE) -> bytes:
    return struct.pack("<BHBff", 0xFF, instance, enable, v, omega)


def ask(core: PureEmulatorCore, datagram: bytes, addr: tuple[str, int] = CLIENT) -> tuple[int, bytes]:
    """(result, payload) of the one response a request must get, after checking the echoed header."""
    out = core.handle(datagram, addr)
    assert len(out) == 1, out
    data, to = out[0]
    assert to == addr
    assert data[:4] == datagram[:4]
    return data[4], data[5:]


def drive_status(data: bytes) -> tuple[int, int, int, float, float, float, float]:
    """(instance, ticks, status, target v, current v, target omega, current omega) of a 28-byte status."""
    assert len(data) == 28
    head, instance, ticks, status, tv, cv, tw, cw = struct.unpack("<BHQBffff", data)
    assert head == 0xFF
    return instance, ticks, status, tv, cv, tw, cw


def run(core: PureEmulatorCore, ticks: int, keepalive: bytes | None = None, every: int = 5) -> list[tuple[bytes, tuple[str, int]]]:
    """Tick the core, resending a command every ``every`` ticks as a driver's keep-alive does."""
    out = []
    for k in range(ticks):
        if keepalive is not None and k % every == 0:
            core.handle(keepalive, CLIENT)
        out += core.tick()
    return out


class FixedTwist:
    """A robot model that reports a fixed measured twist, to pin the status bytes."""

    def __init__(self, v: float, omega: float) -> None:
        self.measured = (v, omega)
        self.commanded: list[tuple[float, float]] = []
        self._pose = (0.0, 0.0, 0.0)

    def command(self, v: float, omega: float) -> None:
        self.commanded.append((v, omega))

    def step(self, dt: float) -> None:
        pass

    def twist(self) -> tuple[float, float]:
        return self.measured

    def pose(self) -> tuple[float, float, float]:
        return self._pose

    def set_pose(self, x: float, y: float, theta: float) -> None:
        self._pose = (x, y, theta)


@pytest.fixture
def core() -> PureEmulatorCore:
    return PureEmulatorCore()


def roburoc4_core(**options: object) -> PureEmulatorCore:
    return PureEmulatorCore(PureEmulatorOptions(variant="roburoc4", instance_map=dict(ROBUROC4_INSTANCE_MAP), **options))  # type: ignore[arg-type]


# --- the published byte vectors ---------------------------------------------------------------------


def test_directory_get_vector(core: PureEmulatorCore) -> None:
    (data, _), = core.handle(DIRECTORY_GET, CLIENT)
    assert data[: len(DIRECTORY_RESPONSE_PREFIX)] == DIRECTORY_RESPONSE_PREFIX
    assert (len(data) - 5) // 4 == 12 and (len(data) - 5) % 4 == 0
    entries = [struct.unpack_from("<HH", data, 5 + 4 * i) for i in range(12)]
    assert [instance for _, instance in entries] == list(range(12))
    assert entries[10] == (0x4010, 10)  # Battery: the placeholder type code


def test_properties_get_vector(core: PureEmulatorCore) -> None:
    assert core.handle(PROPERTIES_GET, CLIENT) == [(PROPERTIES_RESPONSE, CLIENT)]


def test_subscription_vectors_and_list(core: PureEmulatorCore) -> None:
    for vector in (SUBSCRIBE_DRIVE, SUBSCRIBE_POSE, SUBSCRIBE_BATTERY):
        assert core.handle(vector, CLIENT) == [(vector[:4] + b"\x00", CLIENT)]
    result, payload = ask(core, request(8, 0x00, 1))
    assert result == 0 and payload == bytes.fromhex("03 00 05 05 00 05 0A 00 C8")
    assert core.handle(UNSUBSCRIBE_DRIVE, CLIENT) == [(bytes.fromhex("06 05 01 00 00"), CLIENT)]
    assert ask(core, request(8, 0x00, 1))[1] == bytes.fromhex("05 00 05 0A 00 C8")


def test_drive_command_vectors_set_the_target(core: PureEmulatorCore) -> None:
    core.handle(DRIVE_FWD, CLIENT)
    core.tick()
    assert core.dump_state()["target"] == pytest.approx((0.2, 0.5))
    assert core.dump_state()["status"] == "ENABLED"
    core.handle(DRIVE_BACK, CLIENT)
    core.tick()
    assert core.dump_state()["target"] == pytest.approx((-0.3, -1.0))
    core.handle(DRIVE_STOP, CLIENT)
    core.tick()
    assert core.dump_state()["target"] == (0.0, 0.0)
    assert core.dump_state()["command"] == {"enable": False, "v": 0.0, "omega": 0.0}


def test_drive_status_vector() -> None:
    core = PureEmulatorCore(model=FixedTwist(0.19, 0.48))
    core.ticks = 12344
    core.handle(subscribe(DRIVE, 1), CLIENT)
    core.handle(DRIVE_FWD, CLIENT)
    assert core.tick() == [(DRIVE_STATUS_VECTOR, CLIENT)]


def test_roburoc4_drive_vector() -> None:
    core = roburoc4_core()
    core.handle(DRIVE_ROBUROC4, CLIENT)
    core.tick()
    assert core.dump_state()["target"] == pytest.approx((0.2, 0.5))


def test_localization_replace_vector(core: PureEmulatorCore) -> None:
    run(core, 100, drive(0.5, 0.3))
    assert core.dump_state()["pose"][0] > 0.1
    assert core.handle(REPLACE_ZERO, CLIENT) == [(bytes.fromhex("07 02 05 00 00"), CLIENT)]
    assert ask(core, request(8, 0x00, POSE)) == (0, bytes(24))


# --- Directory --------------------------------------------------------------------------------------


def test_directory_query_names(core: PureEmulatorCore) -> None:
    for index, name in enumerate(NAMES):
        assert ask(core, request(1, 0x01, 0, struct.pack("<H", index))) == (0, name.encode())
    assert ask(core, request(1, 0x01, 0, struct.pack("<H", 12))) == (0x05, b"")


def test_permuted_directory_lists_by_instance_and_queries_by_index() -> None:
    core = roburoc4_core()
    _, payload = ask(core, DIRECTORY_GET)
    entries = [struct.unpack_from("<HH", payload, 4 * i) for i in range(len(payload) // 4)]
    assert entries == [(0x0000, 0), (0x0001, 1), (0x4001, 2), (0x4008, 3), (0x4010, 4), (0x8002, 5), (0x4005, 6)]
    assert ask(core, request(2, 0x01, 0, struct.pack("<H", 6)))[1] == b"Differential"
    assert ask(core, request(3, 0x00, 3))[0] == 0  # instance 3 is a telemeter here
    assert ask(core, request(4, 0x00, 7))[0] == 0x01


def test_instance_map_is_validated() -> None:
    with pytest.raises(ValueError, match="unknown PURE services"):
        PureEmulatorCore(PureEmulatorOptions(instance_map={"Directory": 0, "Teleporter": 1}))
    with pytest.raises(ValueError, match="Directory at instance 0"):
        PureEmulatorCore(PureEmulatorOptions(instance_map={"Directory": 1}))
    with pytest.raises(ValueError, match="distinct"):
        PureEmulatorCore(PureEmulatorOptions(instance_map={"Directory": 0, "Notification": 3, "Differential": 3}))


def test_placeholder_type_codes_are_configurable() -> None:
    core = PureEmulatorCore(PureEmulatorOptions(battery_type=0x4444))
    payload = ask(core, DIRECTORY_GET)[1]
    assert struct.unpack_from("<HH", payload, 4 * 10) == (0x4444, 10)


# --- Notification manager ---------------------------------------------------------------------------


def test_notifications_every_period_ticks_per_subscriber(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 5), CLIENT)
    core.handle(subscribe(POSE, 2), OTHER)
    out = run(core, 20)
    to_client = [struct.unpack_from("<Q", d, 3)[0] for d, a in out if a == CLIENT]
    to_other = [struct.unpack_from("<Q", d, 3)[0] for d, a in out if a == OTHER]
    assert to_client == [5, 10, 15, 20]
    assert to_other == list(range(2, 21, 2))
    assert all(len(d) == 28 and d[1:3] == b"\x03\x00" for d, a in out if a == CLIENT)
    assert all(len(d) == 35 and d[1:3] == b"\x05\x00" for d, a in out if a == OTHER)


def test_subscriptions_are_per_client_address(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 5), CLIENT)
    assert ask(core, request(2, 0x00, 1), OTHER) == (0, b"")
    core.handle(subscribe(DRIVE, 7), CLIENT)  # subscribing again changes the period
    assert ask(core, request(2, 0x00, 1)) == (0, bytes.fromhex("03 00 07"))
    assert ask(core, request(3, 0x05, 1, struct.pack("<H", DRIVE)), OTHER) == (0, b"")  # not subscribed: still OK
    assert ask(core, request(2, 0x00, 1)) == (0, bytes.fromhex("03 00 07"))


def test_unsubscribe_stops_the_stream(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 1), CLIENT)
    assert len(run(core, 3)) == 3
    core.handle(UNSUBSCRIBE_DRIVE, CLIENT)
    assert run(core, 10) == []


def test_period_zero_every_tick_or_on_change() -> None:
    core = PureEmulatorCore()
    core.handle(subscribe(POSE, 0), CLIENT)
    assert len(run(core, 10)) == 10
    core = PureEmulatorCore(PureEmulatorOptions(period_zero_means="on_change"))
    core.handle(subscribe(POSE, 0), CLIENT)
    assert len(run(core, 10)) == 1  # the first status, then nothing while the pose stays put
    core.handle(drive(0.3, 0.0), CLIENT)
    assert len(run(core, 10)) == 10
    core.handle(DRIVE_STOP, CLIENT)
    moving = run(core, 200)
    assert 0 < len(moving) < 200  # it changes while braking, then stops changing


@pytest.mark.parametrize("instance", [0, 1, LASER, 99])
def test_subscriptions_refused_for_services_without_a_status(core: PureEmulatorCore, instance: int) -> None:
    assert ask(core, subscribe(instance, 5)) == (0x05, b"")
    assert ask(core, request(2, 0x00, 1)) == (0, b"")


# --- result codes -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("datagram", "code", "counter"),
    [
        (request(1, 0x00, 42), 0x01, "unknown_target"),
        (request(1, 0x02, DRIVE, bytes(32)), 0x02, "unsupported_action"),
        (request(1, 0x00, LASER), 0x02, "unsupported_action"),
        (request(1, 0x07, 0), 0x03, "unknown_action"),
        (request(1, 0x00, DRIVE, b"\x00"), 0x04, "bad_length"),
        (request(1, 0x04, 1, b"\x03\x00"), 0x04, "bad_length"),
        (request(1, 0x02, POSE, bytes(31)), 0x04, "bad_length"),
        (request(1, 0x02, POSE, struct.pack("<Qddd", 0, math.nan, 0.0, 0.0)), 0x05, "invalid_data"),
        (request(1, 0x05, 1, struct.pack("<H", 42)), 0x05, "invalid_data"),
    ],
)
def test_result_codes(core: PureEmulatorCore, datagram: bytes, code: int, counter: str) -> None:
    assert ask(core, datagram) == (code, b"")
    assert core.counters[counter] == 1


def test_reserved_ids_are_ignored(core: PureEmulatorCore) -> None:
    assert core.handle(request(0x00, 0x00, 0), CLIENT) == []
    assert core.handle(request(0x00, 0x02, POSE, struct.pack("<Qddd", 0, 5.0, 5.0, 0.0)), CLIENT) == []
    assert core.handle(request(0xFF, 0x00, 0), CLIENT) == []  # a 0xFF first byte is a notification
    assert core.handle(bytes.fromhex("05 00 00"), CLIENT) == []  # too short to answer
    assert core.dump_state()["pose"] == (0.0, 0.0, 0.0)
    assert core.counters["reserved_id"] == 2 and core.counters["responses"] == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=48))
def test_any_datagram_is_answered_by_the_rules_or_ignored(datagram: bytes) -> None:
    core = PureEmulatorCore()
    out = core.handle(datagram, CLIENT) + core.tick()
    responses = [d for d, _ in out if d[:1] != b"\xff"]
    if len(datagram) < 4 or datagram[0] in (0x00, 0xFF):
        assert responses == []
    else:
        (response,) = responses
        assert response[:4] == datagram[:4] and response[4] in (0, 1, 2, 3, 4, 5)


# --- dynamics ---------------------------------------------------------------------------------------


def test_acceleration_and_deceleration_limits() -> None:
    core = PureEmulatorCore(props=DriveProperties(accel=0.5, decel=1.0, alpha=2.0, alpha_decel=4.0))
    run(core, 1, drive(1.0, 1.0))
    assert core.dump_state()["current"] == pytest.approx((0.005, 0.02))
    run(core, 99, drive(1.0, 1.0))
    assert core.dump_state()["current"] == pytest.approx((0.5, 1.0))
    run(core, 150, drive(1.0, 1.0))
    assert core.dump_state()["current"] == pytest.approx((1.0, 1.0))
    run(core, 10, drive(0.0, 0.0))
    assert core.dump_state()["current"] == pytest.approx((0.9, 0.6))


def test_commands_are_clamped_and_the_target_shows_it(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 1), CLIENT)
    core.handle(drive(5.0, -9.0), CLIENT)
    ((data, _),) = core.tick()
    _, _, status, tv, _, tw, _ = drive_status(data)
    assert (status, tv, tw) == (1, 1.0, -2.0)


def test_constant_speed_for_five_seconds_moves_about_a_metre(core: PureEmulatorCore) -> None:
    run(core, 500, drive(0.2, 0.0))
    x, y, theta = core.dump_state()["pose"]
    ramp_loss = 0.2 * 0.2 / (2 * 0.5)  # reaching 0.2 m/s at 0.5 m/s2 costs v^2 / 2a
    assert x == pytest.approx(1.0 - ramp_loss, abs=0.005)
    assert y == 0.0 and theta == 0.0


def test_unicycle_integration_is_exact_on_a_circle() -> None:
    props = DriveProperties(accel=1e6, decel=1e6, alpha=1e6, alpha_decel=1e6)
    model = UnicycleModel(props)
    model.command(0.5, 0.5)  # radius 1 m
    model.step(1e-6)
    for _ in range(round(math.pi / 0.5 / 0.01)):  # half a turn
        model.step(0.01)
    x, y, theta = model.pose()
    assert (x, y) == pytest.approx((0.0, 2.0), abs=2e-3)
    assert abs(theta) == pytest.approx(math.pi, abs=2e-3)


def test_theta_wraps_unless_told_not_to() -> None:
    props = DriveProperties()
    for wrap in (True, False):
        model = UnicycleModel(props, wrap_theta=wrap)
        model.command(0.0, 2.0)
        thetas = []
        for _ in range(1000):
            model.step(0.01)
            thetas.append(model.pose()[2])
        if wrap:
            assert all(-math.pi < t <= math.pi for t in thetas) and min(thetas) < -3.0
        else:
            assert thetas[-1] > 10.0


def test_first_order_lag_time_constants() -> None:
    model = UnicycleModel(DriveProperties(), lag=True)
    model.command(1.0, 1.0)
    for _ in range(16):
        model.step(0.01)
    assert model.twist()[1] == pytest.approx(1 - math.exp(-1), rel=1e-6)  # one tau_ang
    for _ in range(94 - 16):
        model.step(0.01)
    assert model.twist()[0] == pytest.approx(1 - math.exp(-1), rel=1e-6)  # one tau_lin


def test_noise_makes_the_odometry_drift_reproducibly() -> None:
    def path(seed: int) -> tuple[float, float, float]:
        model = UnicycleModel(DriveProperties(), noise=0.05, seed=seed)
        model.command(0.5, 0.0)
        for _ in range(300):
            model.step(0.01)
        return model.pose()

    assert path(1) == path(1)
    assert path(1) != path(2)
    assert path(1)[1] != 0.0


def test_watchdog_stops_the_drive_within_its_delay_plus_one_tick(core: PureEmulatorCore) -> None:
    core.handle(drive(0.3, 0.0), CLIENT)
    run(core, 99)
    assert core.dump_state()["target"][0] == pytest.approx(0.3)
    run(core, 2)
    assert core.dump_state()["target"] == (0.0, 0.0)
    assert core.counters["watchdog_trips"] == 1
    run(core, 100)
    assert core.dump_state()["status"] == "DISABLED"
    assert core.dump_state()["current"] == (0.0, 0.0)


def test_watchdog_value_override_and_keepalive(core: PureEmulatorCore) -> None:
    core.options.watchdog_ticks = 20
    run(core, 300, drive(0.3, 0.0), every=19)
    assert core.dump_state()["target"][0] == pytest.approx(0.3) and core.counters["watchdog_trips"] == 0
    run(core, 21)
    assert core.dump_state()["target"] == (0.0, 0.0) and core.counters["watchdog_trips"] == 1


def test_enable_zero_stops_and_disables_once_stopped(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 1), CLIENT)
    run(core, 100, drive(0.4, 0.0))
    core.handle(drive(0.4, 0.5, enable=0), CLIENT)
    statuses = [drive_status(d) for d, _ in run(core, 100, drive(0.4, 0.5, enable=0))]
    assert all(s[3] == 0.0 and s[5] == 0.0 for s in statuses)  # target zero at once
    assert statuses[0][2] == 1  # Enabled while braking
    assert statuses[-1][2] == 0 and statuses[-1][4] == 0.0


# --- Localization, Battery, IO, telemeters ----------------------------------------------------------


def test_replace_sets_the_pose_and_odometry_goes_on_from_there(core: PureEmulatorCore) -> None:
    assert ask(core, request(1, 0x02, POSE, struct.pack("<Qddd", 0, 1.0, 2.0, math.pi / 2))) == (0, b"")
    assert struct.unpack("<ddd", ask(core, request(2, 0x00, POSE))[1]) == (1.0, 2.0, math.pi / 2)
    run(core, 300, drive(0.5, 0.0))
    x, y, _ = core.dump_state()["pose"]
    assert x == pytest.approx(1.0, abs=1e-9) and y > 2.5


def test_battery_properties_and_status(core: PureEmulatorCore) -> None:
    result, payload = ask(core, request(1, 0x00, BATTERY))
    assert result == 0 and len(payload) == 9
    core.handle(subscribe(BATTERY, 1), CLIENT)
    ((data, _),) = core.tick()
    assert struct.unpack("<BHQBB", data) == (0xFF, BATTERY, 1, 2, 80)


def test_the_emulated_pack_is_configurable() -> None:
    core = PureEmulatorCore(PureEmulatorOptions(battery_nominal_v=48.0, battery_capacity_ah=35.0, battery_min_percent=15))
    result, payload = ask(core, request(1, 0x00, BATTERY))
    assert result == 0 and struct.unpack("<ffB", payload) == (48.0, 35.0, 15)


def test_io_properties_names_and_status(core: PureEmulatorCore) -> None:
    assert struct.unpack("<iiii", ask(core, request(1, 0x00, IO))[1]) == (4, 0, 16, 8)
    assert ask(core, request(2, 0x01, IO, struct.pack("<Bi", 2, 0)))[1] == b"Front bumper"
    assert ask(core, request(3, 0x01, IO, struct.pack("<Bi", 2, 1)))[1] == b"Rear bumper"
    assert ask(core, request(4, 0x01, IO, struct.pack("<Bi", 0, 3)))[1] == b"Battery voltage"
    assert ask(core, request(5, 0x01, IO, struct.pack("<Bi", 2, 16)))[0] == 0x05
    core.handle(subscribe(IO, 1), CLIENT)
    ((data, _),) = core.tick()
    assert len(data) == 11 + 4 * 4 + 2
    assert struct.unpack_from("<4f", data, 11)[3] > 20.0
    assert data[27:] == b"\x00\x00"


def test_io_command_sets_outputs_but_not_the_watchdog_output(core: PureEmulatorCore) -> None:
    core.handle(struct.pack("<BHB", 0xFF, IO, 0b1010_0011), CLIENT)
    assert core.dump_state()["digital_outputs"] == 0b1010_0010
    core.handle(struct.pack("<BHBB", 0xFF, IO, 1, 2), CLIENT)
    assert core.counters["bad_length"] == 1


def test_telemeters_read_a_square_room(core: PureEmulatorCore) -> None:
    payload = ask(core, request(1, 0x00, INFRARED))[1]
    assert len(payload) == 8 * 24
    core.handle(subscribe(7, 1), CLIENT)  # ultrasound, range 3 m
    ((data, _),) = core.tick()
    assert len(data) == 11 + 4 * 8
    distances = struct.unpack_from("<8f", data, 11)
    assert distances[0] == pytest.approx(3.0 - 0.2)  # forward sensor, 0.2 m out, wall at 3 m
    core.room_half_size = 1.0
    ((data, _),) = core.tick()
    assert struct.unpack_from("<8f", data, 11)[0] == pytest.approx(0.8)
    diagonal = (1.0 - 0.2 * math.cos(math.pi / 4)) / math.cos(math.pi / 4)
    assert struct.unpack_from("<8f", data, 11)[1] == pytest.approx(diagonal, rel=1e-6)


# --- RobuROC4 layouts -------------------------------------------------------------------------------


def test_roburoc4_layouts() -> None:
    core = roburoc4_core()
    props = ask(core, request(1, 0x00, 6))[1]
    assert len(props) == 52
    assert struct.unpack_from("<9f", props)[8] == pytest.approx(0.35)
    pose = ask(core, request(2, 0x00, 5))[1]
    assert len(pose) == 28 and struct.unpack("<dddI", pose)[3] == 0x10
    assert len(ask(core, request(3, 0x00, 3))[1]) == 4 + 8 * 28  # count prefix, 7 floats per sensor
    core.handle(subscribe(6, 1), CLIENT)
    core.handle(subscribe(5, 1), CLIENT)
    core.handle(DRIVE_ROBUROC4, CLIENT)
    out = {d[1]: d for d, _ in core.tick()}
    assert len(out[6]) == 27 and len(out[5]) == 39
    _, _, ticks, tv, cv, tw, _ = struct.unpack("<BHQffff", out[6])
    assert ticks == 1 and (tv, tw) == pytest.approx((0.2, 0.5)) and cv == pytest.approx(0.005)


def test_command_sizes_per_variant() -> None:
    roburoc4 = roburoc4_core()
    roburoc4.handle(drive(0.2, 0.0, instance=6), CLIENT)
    assert roburoc4.counters["bad_length"] == 1 and roburoc4.dump_state()["command"] is None
    robulab = PureEmulatorCore()
    robulab.handle(struct.pack("<BHff", 0xFF, DRIVE, 0.2, 0.0), CLIENT)
    assert robulab.counters["bad_length"] == 1 and robulab.dump_state()["command"] is None
    both = PureEmulatorCore(PureEmulatorOptions(accept_both_command_sizes=True))
    both.handle(struct.pack("<BHff", 0xFF, DRIVE, 0.2, 0.0), CLIENT)
    assert both.dump_state()["command"]["enable"] is True
    both.handle(drive(0.1, 0.0, enable=0), CLIENT)
    assert both.dump_state()["command"]["enable"] is False


def test_invalid_commands_are_counted_and_ignored(core: PureEmulatorCore) -> None:
    core.handle(drive(math.nan, 0.0), CLIENT)
    core.handle(drive(0.2, 0.0, enable=7), CLIENT)
    core.handle(drive(0.2, 0.0, instance=POSE), CLIENT)
    assert core.dump_state()["command"] is None
    assert core.counters["invalid_commands"] == 2 and core.counters["unknown_target"] == 1


# --- fault hooks ------------------------------------------------------------------------------------


def test_drops_in_and_out(core: PureEmulatorCore) -> None:
    core.drop_in = 1.0
    assert core.handle(DIRECTORY_GET, CLIENT) == [] and core.counters["dropped_in"] == 1
    core.drop_in, core.drop_out = 0.0, 1.0
    assert core.handle(DIRECTORY_GET, CLIENT) == [] and core.counters["dropped_out"] == 1
    core.drop_out = 0.5
    answered = sum(len(core.handle(DIRECTORY_GET, CLIENT)) for _ in range(400))
    assert 150 < answered < 250


def test_drops_are_reproducible_for_a_seed() -> None:
    def pattern(seed: int) -> list[int]:
        core = PureEmulatorCore(PureEmulatorOptions(seed=seed))
        core.drop_out = 0.5
        return [len(core.handle(DIRECTORY_GET, CLIENT)) for _ in range(50)]

    assert pattern(3) == pattern(3) != pattern(4)


def test_frozen_status_stream_while_the_robot_lives_on(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 1), CLIENT)
    core.freeze_status()
    assert run(core, 50, drive(0.3, 0.0)) == []
    assert core.dump_state()["current"][0] > 0.2
    assert ask(core, DIRECTORY_GET)[0] == 0
    core.freeze_status(False)
    assert len(run(core, 5)) == 5


def test_error_status_ignores_commands(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 1), CLIENT)
    run(core, 50, drive(0.3, 0.0))
    core.error()
    statuses = [drive_status(d) for d, _ in run(core, 50, drive(0.3, 0.0))]
    assert {s[2] for s in statuses} == {2} and all(s[3] == 0.0 for s in statuses)
    assert core.counters["ignored_commands"] >= 10
    core.error(False)
    assert drive_status(core.tick()[0][0])[3] == 0.0  # the old command does not come back
    run(core, 5, drive(0.3, 0.0))
    assert core.dump_state()["status"] == "ENABLED"


def test_estop_disables_until_cleared_then_needs_a_new_command(core: PureEmulatorCore) -> None:
    run(core, 50, drive(0.3, 0.0))
    core.estop()
    run(core, 100, drive(0.3, 0.0))
    assert core.dump_state()["status"] == "DISABLED" and core.dump_state()["current"] == (0.0, 0.0)
    core.estop(False)
    run(core, 5)
    assert core.dump_state()["target"] == (0.0, 0.0)
    run(core, 5, drive(0.3, 0.0))
    assert core.dump_state()["target"][0] == pytest.approx(0.3)


def test_bumper_forces_a_stop_and_shows_on_its_input(core: PureEmulatorCore) -> None:
    core.handle(subscribe(IO, 1), CLIENT)
    run(core, 50, drive(0.3, 0.0))
    core.bumper(1)
    out = run(core, 1, drive(0.3, 0.0))
    assert out[0][0][27] == 0b10
    assert core.dump_state()["status"] == "DISABLED" and core.dump_state()["target"] == (0.0, 0.0)
    core.bumper(1, on=False)
    assert run(core, 1)[0][0][27] == 0
    with pytest.raises(ValueError):
        core.bumper(5)


def test_gamepad_override_ignores_commands_and_shows_its_target(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 1), CLIENT)
    core.gamepad_override(0.5, -0.2)
    statuses = [drive_status(d) for d, _ in run(core, 20, drive(0.1, 0.3))]
    assert len(statuses) == 20
    assert all(s[2] == 1 and (s[3], s[5]) == pytest.approx((0.5, -0.2)) for s in statuses)
    assert core.counters["ignored_commands"] == 4
    core.gamepad_override(None)
    run(core, 200)
    assert core.dump_state()["current"] == (0.0, 0.0)


def test_battery_going_critical(core: PureEmulatorCore) -> None:
    core.handle(subscribe(BATTERY, 1), CLIENT)
    core.battery(3, 4)
    assert core.tick()[0][0][-2:] == bytes([3, 4])
    with pytest.raises(ValueError):
        core.battery(7, 50)


def test_injected_result_for_the_next_request_of_an_action(core: PureEmulatorCore) -> None:
    core.inject_result(0x00, 0x10)
    assert ask(core, request(1, 0x01, 0, b"\x00\x00"))[0] == 0  # another action: untouched
    assert ask(core, PROPERTIES_GET) == (0x10, b"")
    assert ask(core, PROPERTIES_GET) == (0, PROPERTIES_RESPONSE[5:])
    assert core.counters["injected"] == 1


def test_truncated_responses_and_notifications(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 1), CLIENT)
    core.truncate_next(2)
    assert core.handle(PROPERTIES_GET, CLIENT) == [(PROPERTIES_RESPONSE[:20], CLIENT)]
    assert len(core.tick()[0][0]) == 14
    assert len(core.tick()[0][0]) == 28
    assert core.counters["truncated"] == 2


def test_restart_loses_subscriptions_and_resets_the_timestamp(core: PureEmulatorCore) -> None:
    core.handle(subscribe(DRIVE, 1), CLIENT)
    run(core, 30, drive(0.3, 0.0))
    core.restart()
    assert core.ticks == 0 and run(core, 10) == []
    assert core.dump_state()["subscriptions"] == [] and core.dump_state()["target"] == (0.0, 0.0)
    core.handle(subscribe(DRIVE, 1), CLIENT)
    assert drive_status(core.tick()[0][0])[1] == 11


def test_log_and_dump_state(core: PureEmulatorCore) -> None:
    core.handle(SUBSCRIBE_DRIVE, CLIENT)
    run(core, 5, drive(0.2, 0.0))
    assert [(e.direction, e.address) for e in core.log[:3]] == [("in", CLIENT), ("out", CLIENT), ("in", CLIENT)]
    assert core.log[-1].direction == "out" and len(core.log[-1].data) == 28 and core.log[-1].tick == 5
    state = core.dump_state()
    assert state["subscriptions"] == [{"address": CLIENT, "instance": 3, "service": "Differential", "period": 5}]
    assert state["last_command_tick"] == 0 and state["tick"] == 5


def test_fixed_reply_port() -> None:
    core = PureEmulatorCore(PureEmulatorOptions(reply_to_fixed_port=60000))
    ((_, to),) = core.handle(subscribe(DRIVE, 1), CLIENT)
    assert to == ("127.0.0.1", 60000)
    assert core.tick()[0][1] == ("127.0.0.1", 60000)


def test_a_world_robot_is_driven_through_the_model_protocol() -> None:
    model = FixedTwist(0.0, 0.0)
    core = PureEmulatorCore(model=model)
    run(core, 3, drive(5.0, 0.5))
    assert model.commanded == [(1.0, pytest.approx(0.5))] * 3


# --- the UDP server (its logic is the one served on the event loop, below) ------------------------------


@pytest.fixture
def server() -> Iterator[UdpPureEmulator]:
    with UdpPureEmulator() as emulator:
        yield emulator


@pytest.fixture
def client() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.5)
    yield sock
    sock.close()


def receive_for(sock: socket.socket, seconds: float) -> list[bytes]:
    end, out = time.monotonic() + seconds, []
    while (left := end - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            out.append(sock.recvfrom(2048)[0])
        except TimeoutError:
            break
    return out


def drain(sock: socket.socket) -> None:
    """Throw away whatever has already arrived."""
    sock.setblocking(False)
    try:
        while True:
            sock.recvfrom(2048)
    except BlockingIOError:
        pass
    finally:
        sock.settimeout(0.5)


def test_udp_response_comes_from_the_server_to_the_sender(server: UdpPureEmulator, client: socket.socket) -> None:
    assert server.address[0] == "127.0.0.1" and server.address[1] > 0
    client.sendto(PROPERTIES_GET, server.address)
    data, source = client.recvfrom(2048)
    assert data == PROPERTIES_RESPONSE and source == server.address


@pytest.mark.realtime
def test_udp_round_trips_are_fast(server: UdpPureEmulator, client: socket.socket) -> None:
    times = []
    for k in range(100):
        start = time.perf_counter()
        client.sendto(request(1 + k % 253, 0x00, POSE), server.address)
        client.recvfrom(2048)
        times.append(time.perf_counter() - start)
    assert statistics.median(times) < 0.005


@pytest.mark.realtime
def test_udp_ticks_in_clock_time_and_notifies_at_the_subscription_rate(server: UdpPureEmulator, client: socket.socket) -> None:
    client.sendto(SUBSCRIBE_DRIVE, server.address)
    assert client.recvfrom(2048)[0] == bytes.fromhex("03 04 01 00 00")
    statuses = [d for d in receive_for(client, 0.6) if d[0] == 0xFF]
    assert 9 <= len(statuses) <= 13  # every 50 ms
    stamps = [struct.unpack_from("<Q", d, 3)[0] for d in statuses]
    assert all(b - a == 5 for a, b in itertools.pairwise(stamps))
    with server.lock:
        assert server.core.ticks == pytest.approx(stamps[-1], abs=15)


def test_udp_fixed_reply_port(client: socket.socket) -> None:
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(0.5)
    core = PureEmulatorCore(PureEmulatorOptions(reply_to_fixed_port=listener.getsockname()[1]))
    with UdpPureEmulator(core) as server, listener:
        client.sendto(DIRECTORY_GET, server.address)
        assert listener.recvfrom(2048)[0][:5] == DIRECTORY_GET + b"\x00"
        assert receive_for(client, 0.05) == []


def test_udp_port_clash_says_what_to_do(server: UdpPureEmulator) -> None:
    with pytest.raises(DeviceConnectionError, match="127.0.0.2"):
        UdpPureEmulator(port=server.address[1])


def test_udp_start_stop_are_idempotent_and_restartable(client: socket.socket) -> None:
    server = UdpPureEmulator()
    server.start()
    server.start()
    server.stop()
    server.stop()
    server.start()
    try:
        client.sendto(DIRECTORY_GET, server.address)
        assert client.recvfrom(2048)[0][:5] == DIRECTORY_GET + b"\x00"
    finally:
        server.stop()


# --- the server on the event loop, in virtual time ---------------------------------------------------


class Inbox(asyncio.DatagramProtocol):
    """A client endpoint that keeps what it receives, with the loop time it came at."""

    def __init__(self) -> None:
        self.received: list[tuple[float, bytes]] = []

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.received.append((asyncio.get_running_loop().time(), data))

    def between(self, start: float, end: float = math.inf) -> list[bytes]:
        return [data for t, data in self.received if start < t <= end]


@contextlib.asynccontextmanager
async def on_the_loop(
    core: PureEmulatorCore | None = None,
) -> AsyncIterator[tuple[AsyncPureEmulator, Callable[[bytes], None], Inbox]]:
    """The server on an in-memory network, and a client's send function and inbox."""
    network = DatagramNetwork()
    emu = AsyncPureEmulator(core)
    await emu.start(network.create_datagram_endpoint)
    transport, inbox = await network.create_datagram_endpoint(Inbox, remote_addr=emu.address)
    try:
        yield emu, transport.sendto, inbox
    finally:
        transport.close()
        emu.stop()


def test_on_the_loop_it_ticks_in_loop_time_and_notifies_at_the_subscription_rate() -> None:
    async def scenario() -> tuple[Inbox, int]:
        async with on_the_loop() as (emu, send, inbox):
            send(SUBSCRIBE_DRIVE)
            await asyncio.sleep(0.605)
            return inbox, emu.core.ticks

    inbox, ticks = run_virtual(scenario())
    assert inbox.received[0] == (0.0, bytes.fromhex("03 04 01 00 00"))
    statuses = [(t, d) for t, d in inbox.received if d[0] == 0xFF]
    stamps = [struct.unpack_from("<Q", d, 3)[0] for _, d in statuses]
    assert stamps == list(range(5, 61, 5)) and ticks == 60  # every 50 ms, from the subscription on
    assert [t for t, _ in statuses] == pytest.approx([0.01 * k for k in stamps], abs=1e-9)


def test_on_the_loop_a_drive_command_moves_the_base() -> None:
    async def scenario() -> dict[str, Any]:
        async with on_the_loop() as (emu, send, _):
            for _ in range(10):
                send(drive(0.3, 0.0))
                await asyncio.sleep(0.02)
            return emu.core.dump_state()

    state = run_virtual(scenario())
    assert state["target"][0] == pytest.approx(0.3) and state["current"][0] > 0.03


def test_on_the_loop_silence_goes_away_and_comes_back() -> None:
    async def scenario() -> tuple[Inbox, dict[str, int]]:
        async with on_the_loop() as (emu, send, inbox):
            send(subscribe(DRIVE, 2))
            await asyncio.sleep(0.001)
            emu.silence(0.3)
            send(DIRECTORY_GET)
            await asyncio.sleep(0.45)
            send(DIRECTORY_GET)
            await asyncio.sleep(0.1)
            return inbox, emu.core.counters

    inbox, counters = run_virtual(scenario())
    assert inbox.between(0.001, 0.201) == []
    later = inbox.between(0.351, 0.45)
    assert len(later) >= 3 and all(d[0] == 0xFF for d in later)  # the subscription survived
    assert any(d[:5] == DIRECTORY_GET + b"\x00" for d in inbox.between(0.45))
    assert counters["silenced_in"] == 1 and counters["silenced_out"] > 0


def test_on_the_loop_restart_loses_subscriptions() -> None:
    async def scenario() -> tuple[Inbox, float]:
        async with on_the_loop() as (emu, send, inbox):
            send(subscribe(DRIVE, 2))
            await asyncio.sleep(0.1)
            emu.core.restart()
            restarted = asyncio.get_running_loop().time()
            await asyncio.sleep(0.15)
            return inbox, restarted

    inbox, restarted = run_virtual(scenario())
    assert len(inbox.between(0.0, restarted)) >= 3
    assert inbox.between(restarted) == []


def test_on_the_loop_network_faults() -> None:
    async def scenario() -> None:
        async with on_the_loop() as (emu, send, inbox):
            loop = asyncio.get_running_loop()
            emu.duplicate = 1.0
            send(DIRECTORY_GET)
            await asyncio.sleep(0.1)
            assert len(inbox.received) == 2
            emu.duplicate, emu.reorder = 0.0, 1.0
            send(request(1, 0x00, 0))
            send(request(2, 0x00, 0))
            await asyncio.sleep(0.1)
            assert [d[0] for _, d in inbox.received[2:]] == [2, 1]
            emu.reorder, emu.delay_s = 0.0, 0.08
            start = loop.time()
            send(DIRECTORY_GET)
            await asyncio.sleep(0.1)
            assert [t - start for t, _ in inbox.received if t > start] == [pytest.approx(0.08)]

    run_virtual(scenario())
