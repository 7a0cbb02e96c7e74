"""PURE codec: the protocol's byte vectors both ways, exact lengths, round trips, hostile bytes."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pfd.drivers.pure import codec as pc
from pfd.drivers.pure.codec import Action, DriveState, PureDecodeError
from pfd.errors import DeviceError, DeviceInitError

H = bytes.fromhex

# -- the byte vectors ---------------------------------------------------------------------------------

DRIVE_VECTORS = [
    # (instance, v, omega, enable, variant, wire)
    (3, 0.2, 0.5, True, "robulab10", "FF 03 00 01 CD CC 4C 3E 00 00 00 3F"),
    (3, 0.0, 0.0, False, "robulab10", "FF 03 00 00 00 00 00 00 00 00 00 00"),
    (3, -0.3, -1.0, True, "robulab10", "FF 03 00 01 9A 99 99 BE 00 00 80 BF"),
    (6, 0.2, 0.5, True, "roburoc4", "FF 06 00 CD CC 4C 3E 00 00 00 3F"),
]


@pytest.mark.parametrize(("instance", "v", "omega", "enable", "variant", "wire"), DRIVE_VECTORS)
def test_drive_command_vectors(instance: int, v: float, omega: float, enable: bool, variant: str, wire: str) -> None:
    data = pc.build_drive_command(instance, v, omega, enable=enable, variant=variant)  # type: ignore[arg-type]
    assert data == H(wire)
    cmd = pc.parse_drive_command(data)
    assert cmd.instance == instance
    assert cmd.enable == (enable if variant == "robulab10" else None)
    assert cmd.v == pytest.approx(v, abs=1e-7) and cmd.omega == pytest.approx(omega, abs=1e-7)


def test_roburoc4_disabled_command_is_zero_speeds() -> None:
    assert pc.build_drive_command(6, 0.4, 1.0, enable=False, variant="roburoc4") == H("FF 06 00" + " 00" * 8)


REQUEST_VECTORS = [
    # (id, action, target, payload, wire)
    (1, Action.GET, 0, b"", "01 00 00 00"),
    (2, Action.GET, 3, b"", "02 00 03 00"),
    (3, Action.INSERT, 1, pc.subscribe_payload(3, 5), "03 04 01 00 03 00 05"),
    (4, Action.INSERT, 1, pc.subscribe_payload(5, 5), "04 04 01 00 05 00 05"),
    (5, Action.INSERT, 1, pc.subscribe_payload(10, 200), "05 04 01 00 0A 00 C8"),
    (6, Action.DELETE, 1, pc.unsubscribe_payload(3), "06 05 01 00 03 00"),
    (7, Action.REPLACE, 5, pc.pose_replace_payload(0.0, 0.0, 0.0), "07 02 05 00" + " 00" * 32),
]


@pytest.mark.parametrize(("rid", "action", "target", "payload", "wire"), REQUEST_VECTORS)
def test_request_vectors(rid: int, action: Action, target: int, payload: bytes, wire: str) -> None:
    data = pc.build_request(rid, action, target, payload)
    assert data == H(wire)
    assert pc.parse_request(data) == pc.Request(rid, action, target, payload)


def test_request_payloads_decode() -> None:
    assert pc.parse_subscribe(H("0A 00 C8")) == pc.Subscription(10, 200)
    assert pc.parse_query_index(pc.query_payload(7)) == 7
    assert pc.parse_pose_replace(bytes(32)) == pc.LocalizationPose(0.0, 0.0, 0.0, None, 0)
    assert len(H(REQUEST_VECTORS[-1][-1])) == 36


STATUS_WIRE = "FF 03 00 39 30 00 00 00 00 00 00 01 CD CC 4C 3E 5C 8F 42 3E 00 00 00 3F 8F C2 F5 3E"


def test_drive_status_vector_both_ways() -> None:
    note = pc.parse_notification(H(STATUS_WIRE))
    assert note.target == 3 and len(H(STATUS_WIRE)) == 28
    status = pc.parse_drive_status(note.payload)
    assert status.timestamp == 12345 and status.state is DriveState.ENABLED
    assert (status.target_v, status.current_v, status.target_omega, status.current_omega) == pytest.approx(
        (0.2, 0.19, 0.5, 0.48), abs=1e-6
    )
    fresh = pc.DriveStatus(12345, DriveState.ENABLED, 0.2, 0.19, 0.5, 0.48)
    assert pc.build_notification(3, pc.encode_drive_status(fresh)) == H(STATUS_WIRE)


DIRECTORY_WIRE = (
    "01 00 00 00 00" + "00 00 00 00 01 00 01 00 01 40 02 00 05 40 03 00 04 40 04 00 02 80 05 00 08 40 06 00 08 40 07 00"
)
ROBULAB10_FIRST8 = [
    (0x0000, 0),
    (0x0001, 1),
    (0x4001, 2),
    (0x4005, 3),
    (0x4004, 4),
    (0x8002, 5),
    (0x4008, 6),
    (0x4008, 7),
]


def test_directory_response_vector_both_ways() -> None:
    data = H(DIRECTORY_WIRE)
    assert len(data) == 37
    response = pc.parse_response(data)
    assert response[:4] == (1, Action.GET, 0, pc.Result.OK)
    entries = pc.parse_directory(response.payload)
    assert [tuple(e) for e in entries] == ROBULAB10_FIRST8
    assert pc.build_response(1, Action.GET, 0, 0, pc.encode_directory(entries)) == data


PROPS_WIRE = "02 00 03 00 00" + (
    "00 00 80 3F 00 00 80 BF 00 00 00 40 00 00 00 C0 00 00 00 3F 00 00 00 3F 00 00 00 40 00 00 00 40 33 33 B3 3E"
)


def test_properties_response_vector_both_ways() -> None:
    data = H(PROPS_WIRE)
    assert len(data) == 41
    response = pc.parse_response(data)
    assert response[:4] == (2, Action.GET, 3, 0)
    props = pc.parse_properties(response.payload)
    assert props[:8] == (1.0, -1.0, 2.0, -2.0, 0.5, 0.5, 2.0, 2.0)
    assert props.width == pytest.approx(0.35, abs=1e-7) and props.speeds is None
    assert pc.build_response(2, Action.GET, 3, 0, pc.encode_properties(props._replace(width=0.35))) == data


def test_roburoc4_properties_carry_the_speeds() -> None:
    payload = struct.pack("<13f", 1, -1, 2, -2, 0.5, 0.5, 2, 2, 0.5, 0.25, 0.5, 0.75, 1.0)
    props = pc.parse_properties(payload)
    assert props.speeds == (0.25, 0.5, 0.75, 1.0)
    assert pc.encode_properties(props) == payload


def test_pose_and_battery_layouts() -> None:
    pose = struct.pack("<ddd", 1.5, -2.25, 0.5)
    assert pc.parse_pose(pose) == (1.5, -2.25, 0.5, None, None)
    assert (
        pc.parse_pose(pose + struct.pack("<I", 0x12)).state
        == pc.LocalizationState.METRIC | pc.LocalizationState.PROPRIOCEPTIVE
    )
    status = struct.pack("<Qddd", 77, 1.0, 2.0, 3.0)
    assert pc.parse_pose_status(status) == (1.0, 2.0, 3.0, None, 77)
    assert pc.parse_pose_status(status + struct.pack("<I", 1)).state == 1
    assert len(pc.build_notification(5, status)) == 35
    battery = pc.parse_battery_status(struct.pack("<QBB", 500, 3, 12))
    assert battery == (500, pc.BatteryState.CRITICAL, 12)
    assert len(pc.build_notification(10, pc.encode_battery_status(battery))) == 13


def test_roburoc4_status_has_no_state() -> None:
    payload = struct.pack("<Qffff", 9, 0.5, 0.25, 1.0, 0.75)
    assert len(pc.build_notification(6, payload)) == 27
    assert pc.parse_drive_status(payload) == (9, None, 0.5, 0.25, 1.0, 0.75)


def test_subscription_list_and_names() -> None:
    subs = pc.parse_subscriptions(H("03 00 05 05 00 05 0A 00 C8"))
    assert subs == ((3, 5), (5, 5), (10, 200))
    assert pc.encode_subscriptions(subs) == H("03 00 05 05 00 05 0A 00 C8")
    assert pc.parse_name(b"Differential\x00\x00") == "Differential"
    assert pc.parse_name(pc.encode_name("Battery")) == "Battery"


def test_result_names() -> None:
    assert pc.result_name(0x04) == "INVALID_LENGTH"
    assert pc.result_name(0x11) == "SERVICE_SPECIFIC_0x11"
    assert pc.result_name(0x07) == "UNDEFINED_0x07"


# -- exact lengths ------------------------------------------------------------------------------------

PAYLOAD_PARSERS = [
    # (parser, allowed payload lengths)
    (pc.parse_properties, (36, 52)),
    (pc.parse_drive_status, (24, 25)),
    (pc.parse_pose, (24, 28)),
    (pc.parse_pose_status, (32, 36)),
    (pc.parse_battery_status, (10,)),
    (pc.parse_pose_replace, (32,)),
    (pc.parse_subscribe, (3,)),
    (pc.parse_query_index, (2,)),
    (pc.parse_drive_command, (11, 12)),
]


@pytest.mark.parametrize(("parser", "sizes"), PAYLOAD_PARSERS, ids=[p.__name__ for p, _ in PAYLOAD_PARSERS])
def test_only_the_listed_lengths_are_accepted(parser: Callable[[bytes], object], sizes: tuple[int, ...]) -> None:
    for n in range(max(sizes) + 9):
        data = (b"\xff" + bytes(n - 1)) if n else b""  # zeros decode to valid values; 0xFF heads a drive command
        if n in sizes:
            parser(data)
            continue
        with pytest.raises(PureDecodeError) as info:
            parser(data)
        expected = "truncated" if n < min(sizes) else "oversized" if n > max(sizes) else "invalid"
        assert info.value.kind == expected, n


def test_lists_must_be_whole_entries() -> None:
    for n in (1, 2, 3, 5, 7):
        with pytest.raises(PureDecodeError):
            pc.parse_directory(bytes(n))
    for n in (1, 2, 4, 5):
        with pytest.raises(PureDecodeError):
            pc.parse_subscriptions(bytes(n))
    assert pc.parse_directory(b"") == ()


def test_headers_are_checked() -> None:
    for bad in (b"", b"\x01", b"\x01\x00\x00"):
        with pytest.raises(PureDecodeError, match="at least"):
            pc.parse_request(bad)
    with pytest.raises(PureDecodeError, match="at least"):
        pc.parse_response(H("01 00 00 00"))
    with pytest.raises(PureDecodeError, match="reserved"):
        pc.parse_response(H("FF 00 00 00 00"))
    with pytest.raises(PureDecodeError, match="reserved"):
        pc.parse_request(H("00 00 00 00"))
    with pytest.raises(PureDecodeError):
        pc.parse_notification(H("FF 03"))
    with pytest.raises(PureDecodeError, match="0xFF"):
        pc.parse_notification(H("01 03 00"))
    with pytest.raises(PureDecodeError, match="0xFF"):
        pc.parse_drive_command(H("FE 03 00 01 CD CC 4C 3E 00 00 00 3F"))


def test_impossible_values_are_invalid() -> None:
    cases = [
        (pc.parse_drive_status, struct.pack("<QBffff", 1, 3, 0, 0, 0, 0)),
        (pc.parse_drive_status, struct.pack("<QBffff", 1, 1, math.nan, 0, 0, 0)),
        (pc.parse_drive_status, struct.pack("<Qffff", 1, 0, math.inf, 0, 0)),
        (pc.parse_battery_status, struct.pack("<QBB", 1, 4, 50)),
        (pc.parse_drive_command, H("FF 03 00 02 00 00 00 00 00 00 00 00")),
        (pc.parse_pose_status, struct.pack("<Qddd", 1, math.nan, 0, 0)),
        (pc.parse_pose, struct.pack("<ddd", 0, 0, math.inf)),
        (pc.parse_properties, struct.pack("<9f", math.nan, -1, 2, -2, 0.5, 0.5, 2, 2, 0.35)),
    ]
    for parser, data in cases:
        with pytest.raises(PureDecodeError) as info:
            parser(data)
        assert info.value.kind == "invalid"
        assert isinstance(info.value, DeviceError)


def test_builders_refuse_what_cannot_be_sent() -> None:
    with pytest.raises(ValueError):
        pc.build_request(0, Action.GET, 0)
    with pytest.raises(ValueError):
        pc.build_request(254, Action.GET, 0)
    with pytest.raises(ValueError):
        pc.build_request(1, Action.GET, 70000)
    with pytest.raises(ValueError):
        pc.subscribe_payload(3, 256)
    with pytest.raises(ValueError):
        pc.build_drive_command(3, math.nan, 0.0)
    with pytest.raises(ValueError):
        pc.pose_replace_payload(0.0, math.inf, 0.0)


# -- round trips and hostile input ------------------------------------------------------------------

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
f64 = st.floats(allow_nan=False, allow_infinity=False)
u8, u16, u32, u64 = (st.integers(0, 2**b - 1) for b in (8, 16, 32, 64))
ids = st.integers(pc.MIN_REQUEST_ID, pc.MAX_REQUEST_ID)


@given(u16, f32, f32, st.booleans())
def test_drive_command_round_trip(instance: int, v: float, omega: float, enable: bool) -> None:
    assert pc.parse_drive_command(pc.build_drive_command(instance, v, omega, enable)) == (instance, enable, v, omega)
    assert pc.parse_drive_command(pc.build_drive_command(instance, v, omega, True, "roburoc4")) == (
        instance,
        None,
        v,
        omega,
    )


@given(u64, st.sampled_from([None, *DriveState]), f32, f32, f32, f32)
def test_drive_status_round_trip(ts: int, state: DriveState | None, a: float, b: float, c: float, d: float) -> None:
    status = pc.DriveStatus(ts, state, a, b, c, d)
    assert pc.parse_drive_status(pc.encode_drive_status(status)) == status


@given(u64, f64, f64, f64, st.none() | u32)
def test_pose_round_trips(ts: int, x: float, y: float, theta: float, state: int | None) -> None:
    assert pc.parse_pose_status(pc.encode_pose_status(pc.LocalizationPose(x, y, theta, state, ts))) == (
        x,
        y,
        theta,
        state,
        ts,
    )
    assert pc.parse_pose(pc.encode_pose(pc.LocalizationPose(x, y, theta, state))) == (x, y, theta, state, None)
    assert pc.parse_pose_replace(pc.pose_replace_payload(x, y, theta, ts)) == (x, y, theta, None, ts)


@given(st.lists(f32, min_size=9, max_size=9), st.none() | st.tuples(f32, f32, f32, f32))
def test_properties_round_trip(limits: list[float], speeds: tuple[float, float, float, float] | None) -> None:
    props = pc.DifferentialProperties(*limits, speeds=speeds)
    assert pc.parse_properties(pc.encode_properties(props)) == props


@given(u64, st.sampled_from(list(pc.BatteryState)), u8)
def test_battery_round_trip(ts: int, state: pc.BatteryState, percent: int) -> None:
    status = pc.BatteryStatus(ts, state, percent)
    assert pc.parse_battery_status(pc.encode_battery_status(status)) == status


@given(st.lists(st.tuples(u16, u16), max_size=40), st.lists(st.tuples(u16, u8), max_size=40))
def test_list_round_trips(entries: list[tuple[int, int]], subs: list[tuple[int, int]]) -> None:
    assert [tuple(e) for e in pc.parse_directory(pc.encode_directory(entries))] == entries
    assert [tuple(s) for s in pc.parse_subscriptions(pc.encode_subscriptions(subs))] == subs


@given(ids, u8, u16, u8, st.binary(max_size=64))
def test_message_round_trips(rid: int, action: int, target: int, result: int, payload: bytes) -> None:
    assert pc.parse_request(pc.build_request(rid, action, target, payload)) == (rid, action, target, payload)
    assert pc.parse_response(pc.build_response(rid, action, target, result, payload)) == (
        rid,
        action,
        target,
        result,
        payload,
    )
    assert pc.parse_notification(pc.build_notification(target, payload)) == (target, payload)


ALL_PARSERS = [p for p, _ in PAYLOAD_PARSERS] + [
    pc.parse_request,
    pc.parse_response,
    pc.parse_notification,
    pc.parse_directory,
    pc.parse_subscriptions,
    pc.parse_name,
]


@given(st.binary(max_size=80))
def test_random_bytes_raise_only_the_documented_error(data: bytes) -> None:
    for parser in ALL_PARSERS:
        try:
            parser(data)
        except PureDecodeError as exc:
            assert exc.kind in ("truncated", "oversized", "invalid")


# -- discovery ------------------------------------------------------------------------------------------

ROBULAB10_DIR = [pc.DirectoryEntry(*e) for e in ROBULAB10_FIRST8] + [
    pc.DirectoryEntry(0x4011, 8),
    pc.DirectoryEntry(0x4012, 9),
    pc.DirectoryEntry(0x4010, 10),
    pc.DirectoryEntry(0x4013, 11),
]
ROBULAB10_NAMES = dict(
    enumerate(
        [
            "Directory",
            "Notification",
            "IO",
            "Differential",
            "Laser",
            "Localization",
            "Infrared",
            "Ultrasound",
            "Drive",
            "Diagnostic",
            "Battery",
            "Trajectory",
        ]
    )
)


def test_discovery_by_type_then_by_name() -> None:
    services = pc.resolve_services(ROBULAB10_DIR, ROBULAB10_NAMES)
    assert dict(services.instances) == {"differential": 3, "localization": 5, "battery": 10}
    assert dict(services.found_by) == {"differential": "type", "localization": "type", "battery": "name"}


def test_discovery_on_a_permuted_map() -> None:
    entries = [
        pc.DirectoryEntry(0, 0),
        pc.DirectoryEntry(1, 1),
        pc.DirectoryEntry(0x4001, 2),
        pc.DirectoryEntry(0x4008, 3),
        pc.DirectoryEntry(0x4010, 4),
        pc.DirectoryEntry(0x8002, 5),
        pc.DirectoryEntry(0x4005, 6),
    ]
    names = {
        0: "Directory",
        1: "Notification",
        2: "IOCard",
        3: "Telemeter",
        4: "Battery",
        5: "Localization",
        6: "Differential",
    }
    assert dict(pc.resolve_services(entries, names).instances) == {"differential": 6, "localization": 5, "battery": 4}


def test_discovery_falls_back_to_the_known_map() -> None:
    unknown_types = [pc.DirectoryEntry(0x7000 + e.instance, e.instance) for e in ROBULAB10_DIR]
    services = pc.resolve_services(unknown_types, {})
    assert dict(services.instances) == {"differential": 3, "localization": 5, "battery": 10}
    assert set(services.found_by.values()) == {"fallback"}
    assert dict(pc.resolve_services([], {}).instances) == {"differential": 3, "localization": 5, "battery": 10}


def test_discovery_without_a_drive_names_what_is_missing() -> None:
    with pytest.raises(DeviceInitError, match="no differential service"):
        pc.resolve_services([pc.DirectoryEntry(0, 0), pc.DirectoryEntry(0x8002, 5)], {5: "Localization"})
    partial = pc.resolve_services([pc.DirectoryEntry(0x4005, 3), pc.DirectoryEntry(0x8002, 5)], {})
    assert partial.get("battery") is None


# -- speed ----------------------------------------------------------------------------------------------


def test_command_and_status_round_trip_is_fast() -> None:
    """The keep-alive and the status path must cost next to nothing: at most 20 us for both."""
    status = H(STATUS_WIRE)
    n = 2000
    best = math.inf
    for _ in range(5):
        started = time.perf_counter()
        for _ in range(n):
            pc.parse_drive_command(pc.build_drive_command(3, 0.2, 0.5))
            pc.parse_drive_status(pc.parse_notification(status).payload)
        best = min(best, (time.perf_counter() - started) / n)
    assert best < 20e-6, f"{best * 1e6:.1f} us"
