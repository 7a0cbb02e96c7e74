"""Sans-IO codec of Robosoft's PURE protocol (UDP) as spoken by the robuLAB10 base (and the RobuROC4).

Pure functions only: values in, datagram bytes out, and back; no socket, no clock. The client in
:mod:`pfd.drivers.robulab` does the I/O. PURE has no framing beyond the datagram itself, no length field
and no checksum, so every parser checks the exact length of what it is given and accepts only the layouts
known to exist (the robuLAB10 one and the RobuROC4 one where they differ).

Three message kinds share the wire, told apart by the first byte (little-endian throughout):

- request (client to server): ``id u8 (1..253) | action u8 | target u16 | payload``;
- response (server to client): ``id | action | target`` echoed, ``result u8 | payload``;
- notification (either way): ``0xFF | target u16 | payload``; from the server a service status, from the
  client a service command (the drive velocity).

Malformed input raises :class:`PureDecodeError` (a :class:`~pfd.errors.DeviceError`) and nothing else;
its ``kind`` says whether the bytes were too short, too long, or held a value no layout allows, so a
receiver can count them. Builders raise :class:`ValueError` for arguments that cannot be encoded, and
service discovery raises :class:`~pfd.errors.DeviceInitError` when a required service is not listed.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Literal, NamedTuple

from pfd.drivers.pure.tables import Action as Action  # re-exported: the codec speaks in these
from pfd.drivers.pure.tables import Result as Result
from pfd.errors import DeviceError, DeviceInitError

NOTIFICATION_ID = 0xFF
"""First byte of every notification; requests never use it as an id."""
ERROR_TELEGRAM_ID = 0x00
"""First byte of what some servers send as an "error telegram" (content undocumented); never a request id."""
MIN_REQUEST_ID = 1
MAX_REQUEST_ID = 253
DIRECTORY_INSTANCE = 0
NOTIFICATION_INSTANCE = 1
"""The Notification manager is instance 1 on every PURE server."""
TICK_S = 0.01
"""Status timestamps and subscription periods count the low-level controller's 10 ms cycles."""

Variant = Literal["robulab10", "roburoc4"]
DecodeKind = Literal["truncated", "oversized", "invalid"]


class PureDecodeError(DeviceError):
    """Bytes that are not a valid PURE message or payload; ``kind`` is truncated, oversized or invalid."""

    def __init__(self, message: str, kind: DecodeKind = "invalid") -> None:
        self.kind: DecodeKind = kind
        super().__init__(message)

    def __reduce__(self) -> tuple[type, tuple[str, DecodeKind]]:
        return type(self), (str(self), self.kind)


def result_name(code: int) -> str:
    """A readable name for any result byte (codes from 0x10 up belong to the service)."""
    try:
        return Result(code).name
    except ValueError:
        return f"SERVICE_SPECIFIC_0x{code:02X}" if code >= 0x10 else f"UNDEFINED_0x{code:02X}"


class ServiceType(IntEnum):
    """The service type codes a Directory lists (the Battery, Drive, Diagnostic and Trajectory codes are unknown)."""

    DIRECTORY = 0x0000
    NOTIFICATION_MANAGER = 0x0001
    IO = 0x4001
    LASER = 0x4004
    DIFFERENTIAL = 0x4005
    TELEMETERS = 0x4008
    LOCALIZATION = 0x8002


class DriveState(IntEnum):
    """The robuLAB10 Differential status byte."""

    DISABLED = 0
    ENABLED = 1
    ERROR = 2


class BatteryState(IntEnum):
    CHARGING = 0
    CHARGED_PLUGGED = 1
    OK = 2
    CRITICAL = 3


class LocalizationState(IntFlag):
    """Quality bits of the RobuROC4's pose State word."""

    INVALID = 0x01
    METRIC = 0x02
    DECIMETRIC = 0x04
    CENTIMETRIC = 0x08
    PROPRIOCEPTIVE = 0x10
    EXTEROCEPTIVE = 0x20
    ERROR = 0x40


ROBULAB10_INSTANCES: Mapping[str, int] = {
    "directory": 0,
    "notification": 1,
    "io": 2,
    "differential": 3,
    "laser": 4,
    "localization": 5,
    "infrared": 6,
    "ultrasound": 7,
    "drive": 8,
    "diagnostic": 9,
    "battery": 10,
    "trajectory": 11,
}
"""The robuLAB10's service instances as known from a working client: the last resort of discovery."""


# -- messages ---------------------------------------------------------------------------------------


class Request(NamedTuple):
    id: int
    action: int
    target: int
    payload: bytes


class Response(NamedTuple):
    id: int
    action: int
    target: int
    result: int
    payload: bytes


class Notification(NamedTuple):
    target: int
    payload: bytes


_REQUEST = struct.Struct("<BBH")
_RESPONSE = struct.Struct("<BBHB")
_NOTIFICATION = struct.Struct("<BH")
REQUEST_HEADER = _REQUEST.size
RESPONSE_HEADER = _RESPONSE.size
NOTIFICATION_HEADER = _NOTIFICATION.size


def _length_error(what: str, got: int, sizes: Sequence[int]) -> PureDecodeError:
    kind: DecodeKind = "truncated" if got < min(sizes) else "oversized" if got > max(sizes) else "invalid"
    allowed = " or ".join(str(s) for s in sizes)
    return PureDecodeError(f"{what} is {allowed} bytes, got {got}", kind)


def _multiple_error(what: str, got: int, unit: int) -> PureDecodeError:
    return PureDecodeError(f"{what} is a multiple of {unit} bytes, got {got}", "truncated")


def _check_id(request_id: int) -> None:
    if not MIN_REQUEST_ID <= request_id <= MAX_REQUEST_ID:
        raise ValueError(f"a request id is {MIN_REQUEST_ID}..{MAX_REQUEST_ID}, got {request_id!r}")


def build_request(request_id: int, action: int, target: int, payload: bytes = b"") -> bytes:
    _check_id(request_id)
    try:
        return _REQUEST.pack(request_id, action, target) + payload
    except struct.error as exc:
        raise ValueError(f"request fields out of range (action {action!r}, target {target!r}): {exc}") from None


def parse_request(data: bytes) -> Request:
    if len(data) < REQUEST_HEADER:
        raise PureDecodeError(f"a request is at least {REQUEST_HEADER} bytes, got {len(data)}", "truncated")
    request_id, action, target = _REQUEST.unpack_from(data)
    if not MIN_REQUEST_ID <= request_id <= MAX_REQUEST_ID:
        raise PureDecodeError(f"request id 0x{request_id:02X} is reserved")
    return Request(request_id, action, target, bytes(data[REQUEST_HEADER:]))


def build_response(request_id: int, action: int, target: int, result: int, payload: bytes = b"") -> bytes:
    _check_id(request_id)
    try:
        return _RESPONSE.pack(request_id, action, target, result) + payload
    except struct.error as exc:
        raise ValueError(f"response fields out of range: {exc}") from None


def parse_response(data: bytes) -> Response:
    if len(data) < RESPONSE_HEADER:
        raise PureDecodeError(f"a response is at least {RESPONSE_HEADER} bytes, got {len(data)}", "truncated")
    request_id, action, target, result = _RESPONSE.unpack_from(data)
    if not MIN_REQUEST_ID <= request_id <= MAX_REQUEST_ID:
        raise PureDecodeError(f"response id 0x{request_id:02X} is reserved")
    return Response(request_id, action, target, result, bytes(data[RESPONSE_HEADER:]))


def build_notification(target: int, payload: bytes) -> bytes:
    try:
        return _NOTIFICATION.pack(NOTIFICATION_ID, target) + payload
    except struct.error as exc:
        raise ValueError(f"notification target out of range: {exc}") from None


def parse_notification(data: bytes) -> Notification:
    if len(data) < NOTIFICATION_HEADER:
        raise PureDecodeError(f"a notification is at least {NOTIFICATION_HEADER} bytes, got {len(data)}", "truncated")
    head, target = _NOTIFICATION.unpack_from(data)
    if head != NOTIFICATION_ID:
        raise PureDecodeError(f"a notification starts with 0xFF, got 0x{head:02X}")
    return Notification(target, bytes(data[NOTIFICATION_HEADER:]))


# -- Directory (instance 0) -------------------------------------------------------------------------


class DirectoryEntry(NamedTuple):
    type: int
    instance: int


_PAIR = struct.Struct("<HH")
_U16 = struct.Struct("<H")


def query_payload(index: int) -> bytes:
    """Directory QUERY payload: the 0-based index of the entry (in the order GET listed them) to name."""
    return encode_u16(index)


def encode_u16(value: int) -> bytes:
    try:
        return _U16.pack(value)
    except struct.error:
        raise ValueError(f"a u16 field is 0..65535, got {value!r}") from None


def encode_directory(entries: Iterable[DirectoryEntry | tuple[int, int]]) -> bytes:
    return b"".join(_PAIR.pack(t, i) for t, i in entries)


def parse_directory(payload: bytes) -> tuple[DirectoryEntry, ...]:
    """The (type, instance) pairs of a Directory GET response payload (after the result byte)."""
    if len(payload) % _PAIR.size:
        raise _multiple_error("a Directory listing", len(payload), _PAIR.size)
    return tuple(DirectoryEntry(t, i) for t, i in _PAIR.iter_unpack(payload))


def parse_query_index(payload: bytes) -> int:
    if len(payload) != _U16.size:
        raise _length_error("a Directory QUERY payload", len(payload), (_U16.size,))
    return int(_U16.unpack(payload)[0])


def encode_name(name: str) -> bytes:
    return name.encode("ascii")


def parse_name(payload: bytes) -> str:
    """A service name from a QUERY response: ASCII, NUL padding (if any) removed."""
    return payload.split(b"\x00", 1)[0].decode("ascii", errors="replace").strip()


# -- Notification manager (instance 1) --------------------------------------------------------------


class Subscription(NamedTuple):
    instance: int
    period: int
    """In 10 ms cycles."""


_SUBSCRIBE = struct.Struct("<HB")


def subscribe_payload(instance: int, period: int) -> bytes:
    """INSERT payload for the Notification manager: ``instance``'s status every ``period`` 10 ms cycles."""
    try:
        return _SUBSCRIBE.pack(instance, period)
    except struct.error:
        raise ValueError(f"subscription instance 0..65535 and period 0..255, got {instance!r}, {period!r}") from None


def unsubscribe_payload(instance: int) -> bytes:
    """DELETE payload for the Notification manager."""
    return encode_u16(instance)


def parse_subscribe(payload: bytes) -> Subscription:
    if len(payload) != _SUBSCRIBE.size:
        raise _length_error("a subscription", len(payload), (_SUBSCRIBE.size,))
    return Subscription(*_SUBSCRIBE.unpack(payload))


def encode_subscriptions(subs: Iterable[Subscription | tuple[int, int]]) -> bytes:
    return b"".join(_SUBSCRIBE.pack(i, p) for i, p in subs)


def parse_subscriptions(payload: bytes) -> tuple[Subscription, ...]:
    """The subscription list of a Notification manager GET response payload."""
    if len(payload) % _SUBSCRIBE.size:
        raise _multiple_error("a subscription list", len(payload), _SUBSCRIBE.size)
    return tuple(Subscription(i, p) for i, p in _SUBSCRIBE.iter_unpack(payload))


# -- Differential drive -----------------------------------------------------------------------------


class DifferentialProperties(NamedTuple):
    """What a Differential GET returns: speed and acceleration limits and the wheel track (SI units).

    The RobuROC4's longer form appends the target and current speeds (``speeds``: v target, v current,
    omega target, omega current); the robuLAB10 sends only the nine limits.
    """

    max_v: float
    min_v: float
    max_omega: float
    min_omega: float
    max_accel: float
    max_decel: float
    max_alpha: float
    max_alpha_decel: float
    width: float
    speeds: tuple[float, float, float, float] | None = None


class DriveCommand(NamedTuple):
    instance: int
    enable: bool | None
    """None in the RobuROC4 layout, which has no enable byte."""
    v: float
    omega: float


class DriveStatus(NamedTuple):
    timestamp: int
    """10 ms cycles since the controller powered on."""
    state: DriveState | None
    """None in the RobuROC4 layout, which has no status byte."""
    target_v: float
    current_v: float
    target_omega: float
    current_omega: float


_PROPS9 = struct.Struct("<9f")
_PROPS13 = struct.Struct("<13f")
_DRIVE10 = struct.Struct("<BHBff")
_DRIVE4 = struct.Struct("<BHff")
_STATUS10 = struct.Struct("<QBffff")
_STATUS4 = struct.Struct("<Qffff")
PROPERTIES_SIZES = (_PROPS9.size, _PROPS13.size)
DRIVE_COMMAND_SIZES = (_DRIVE4.size, _DRIVE10.size)
DRIVE_STATUS_SIZES = (NOTIFICATION_HEADER + _STATUS4.size, NOTIFICATION_HEADER + _STATUS10.size)
"""27 (RobuROC4) or 28 (robuLAB10) bytes with the notification header."""


def _finite(what: str, values: Iterable[float]) -> None:
    for value in values:
        if not math.isfinite(value):
            raise PureDecodeError(f"{what} holds a non-finite value")


def encode_properties(props: DifferentialProperties) -> bytes:
    limits = props[:9]
    return _PROPS9.pack(*limits) if props.speeds is None else _PROPS13.pack(*limits, *props.speeds)


def parse_properties(payload: bytes) -> DifferentialProperties:
    """Differential GET response payload: 36 bytes (robuLAB10) or 52 (RobuROC4)."""
    n = len(payload)
    if n == _PROPS9.size:
        values = _PROPS9.unpack(payload)
        _finite("the Differential properties", values)
        return DifferentialProperties(*values)
    if n == _PROPS13.size:
        values = _PROPS13.unpack(payload)
        _finite("the Differential properties", values)
        return DifferentialProperties._make((*values[:9], values[9:]))
    raise _length_error("the Differential properties", n, PROPERTIES_SIZES)


def build_drive_command(
    instance: int, v: float, omega: float, enable: bool = True, variant: Variant = "robulab10"
) -> bytes:
    """The velocity command notification: 12 bytes with the enable byte (robuLAB10), 11 without (RobuROC4).

    The RobuROC4 layout has no enable byte: a disabled command is sent as zero speeds.
    """
    if not (math.isfinite(v) and math.isfinite(omega)):
        raise ValueError(f"drive speeds must be finite, got v={v!r}, omega={omega!r}")
    if variant == "robulab10":
        return _DRIVE10.pack(NOTIFICATION_ID, instance, 1 if enable else 0, v, omega)
    if enable:
        return _DRIVE4.pack(NOTIFICATION_ID, instance, v, omega)
    return _DRIVE4.pack(NOTIFICATION_ID, instance, 0.0, 0.0)


def parse_drive_command(data: bytes) -> DriveCommand:
    """A whole drive command datagram (header included)."""
    n = len(data)
    if n == _DRIVE10.size:
        head, instance, enable, v, omega = _DRIVE10.unpack(data)
        if enable > 1:
            raise PureDecodeError(f"drive enable byte is 0 or 1, got {enable}")
        result = DriveCommand(instance, bool(enable), v, omega)
    elif n == _DRIVE4.size:
        head, instance, v, omega = _DRIVE4.unpack(data)
        result = DriveCommand(instance, None, v, omega)
    else:
        raise _length_error("a drive command", n, DRIVE_COMMAND_SIZES)
    if head != NOTIFICATION_ID:
        raise PureDecodeError(f"a drive command starts with 0xFF, got 0x{head:02X}")
    _finite("a drive command", (v, omega))
    return result


def encode_drive_status(status: DriveStatus) -> bytes:
    """Status payload (after the notification header): with the status byte unless ``state`` is None."""
    ts, state, tv, cv, tw, cw = status
    return _STATUS4.pack(ts, tv, cv, tw, cw) if state is None else _STATUS10.pack(ts, state, tv, cv, tw, cw)


def parse_drive_status(payload: bytes) -> DriveStatus:
    """Differential status payload (after the header): 25 bytes (robuLAB10) or 24 (RobuROC4)."""
    n = len(payload)
    if n == _STATUS10.size:
        ts, code, tv, cv, tw, cw = _STATUS10.unpack(payload)
        if code > DriveState.ERROR:
            raise PureDecodeError(f"Differential status byte is 0, 1 or 2, got {code}")
        state: DriveState | None = DriveState(code)
    elif n == _STATUS4.size:
        ts, tv, cv, tw, cw = _STATUS4.unpack(payload)
        state = None
    else:
        raise _length_error("a Differential status", n + NOTIFICATION_HEADER, DRIVE_STATUS_SIZES)
    if not (math.isfinite(tv) and math.isfinite(cv) and math.isfinite(tw) and math.isfinite(cw)):
        raise PureDecodeError("a Differential status holds a non-finite speed")
    return DriveStatus(ts, state, tv, cv, tw, cw)


# -- Localization -----------------------------------------------------------------------------------


class LocalizationPose(NamedTuple):
    """The integrated odometry pose (m, m, rad); ``timestamp`` only in a status, ``state`` only on the RobuROC4."""

    x: float
    y: float
    theta: float
    state: int | None = None
    timestamp: int | None = None


_POSE = struct.Struct("<ddd")
_POSE_STATE = struct.Struct("<dddI")
_POSE_STATUS = struct.Struct("<Qddd")
_POSE_STATUS_STATE = struct.Struct("<QdddI")
POSE_SIZES = (_POSE.size, _POSE_STATE.size)
POSE_STATUS_SIZES = (NOTIFICATION_HEADER + _POSE_STATUS.size, NOTIFICATION_HEADER + _POSE_STATUS_STATE.size)
"""35 bytes, or 39 with the State word, with the notification header."""


def encode_pose(pose: LocalizationPose) -> bytes:
    """Localization GET response payload."""
    if pose.state is None:
        return _POSE.pack(pose.x, pose.y, pose.theta)
    return _POSE_STATE.pack(pose.x, pose.y, pose.theta, pose.state)


def parse_pose(payload: bytes) -> LocalizationPose:
    """Localization GET response payload: 24 bytes, or 28 with the State word."""
    n = len(payload)
    if n == _POSE.size:
        pose = LocalizationPose(*_POSE.unpack(payload))
    elif n == _POSE_STATE.size:
        pose = LocalizationPose(*_POSE_STATE.unpack(payload))
    else:
        raise _length_error("a Localization pose", n, POSE_SIZES)
    _finite("a Localization pose", pose[:3])
    return pose


def encode_pose_status(pose: LocalizationPose) -> bytes:
    """Localization status payload (after the notification header)."""
    ts = pose.timestamp or 0
    if pose.state is None:
        return _POSE_STATUS.pack(ts, pose.x, pose.y, pose.theta)
    return _POSE_STATUS_STATE.pack(ts, pose.x, pose.y, pose.theta, pose.state)


def parse_pose_status(payload: bytes) -> LocalizationPose:
    """Localization status payload (after the header): 32 bytes, or 36 with the State word."""
    n = len(payload)
    if n == _POSE_STATUS.size:
        ts, x, y, theta = _POSE_STATUS.unpack(payload)
        state = None
    elif n == _POSE_STATUS_STATE.size:
        ts, x, y, theta, state = _POSE_STATUS_STATE.unpack(payload)
    else:
        raise _length_error("a Localization status", n + NOTIFICATION_HEADER, POSE_STATUS_SIZES)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
        raise PureDecodeError("a Localization status holds a non-finite pose")
    return LocalizationPose(x, y, theta, state, ts)


def pose_replace_payload(x: float, y: float, theta: float, timestamp: int = 0) -> bytes:
    """REPLACE payload setting the Localization pose (odometry reset); the timestamp is unused but required."""
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
        raise ValueError(f"a pose must be finite, got ({x!r}, {y!r}, {theta!r})")
    return _POSE_STATUS.pack(timestamp, x, y, theta)


def parse_pose_replace(payload: bytes) -> LocalizationPose:
    if len(payload) != _POSE_STATUS.size:
        raise _length_error("a Localization REPLACE payload", len(payload), (_POSE_STATUS.size,))
    ts, x, y, theta = _POSE_STATUS.unpack(payload)
    _finite("a Localization REPLACE payload", (x, y, theta))
    return LocalizationPose(x, y, theta, None, ts)


# -- Battery ----------------------------------------------------------------------------------------


class BatteryStatus(NamedTuple):
    timestamp: int
    state: BatteryState
    percent: int


_BATTERY = struct.Struct("<QBB")
BATTERY_STATUS_SIZE = NOTIFICATION_HEADER + _BATTERY.size


def encode_battery_status(status: BatteryStatus) -> bytes:
    return _BATTERY.pack(status.timestamp, status.state, status.percent)


def parse_battery_status(payload: bytes) -> BatteryStatus:
    """Battery status payload (after the header): timestamp, state, remaining percentage; 13 bytes in all."""
    if len(payload) != _BATTERY.size:
        raise _length_error("a Battery status", len(payload) + NOTIFICATION_HEADER, (BATTERY_STATUS_SIZE,))
    ts, state, percent = _BATTERY.unpack(payload)
    if state > BatteryState.CRITICAL:
        raise PureDecodeError(f"Battery state is 0..3, got {state}")
    return BatteryStatus(ts, BatteryState(state), percent)


# -- discovery --------------------------------------------------------------------------------------

REQUIRED_SERVICES = ("differential", "localization")
_KNOWN_TYPES: Mapping[str, int] = {
    "differential": ServiceType.DIFFERENTIAL,
    "localization": ServiceType.LOCALIZATION,
}


@dataclass(frozen=True)
class ServiceMap:
    """Which instance serves what, and how each was found ("type", "name" or "fallback")."""

    instances: Mapping[str, int]
    found_by: Mapping[str, str]
    entries: tuple[DirectoryEntry, ...] = ()
    names: Mapping[int, str] = field(default_factory=dict)

    def get(self, service: str) -> int | None:
        return self.instances.get(service)


def resolve_services(
    entries: Sequence[DirectoryEntry],
    names: Mapping[int, str],
    wanted: Sequence[str] = ("differential", "localization", "battery"),
    fallback: Mapping[str, int] = ROBULAB10_INSTANCES,
) -> ServiceMap:
    """Match services to instances: by type code, then by Directory name, then by the known robuLAB10 map.

    Instance numbers differ between Robosoft robots, so nothing is assumed while the Directory can say.
    ``names`` maps instance to name. The fallback is used only for an instance the Directory lists (or for
    any when the listing is empty, i.e. could not be read). A required service still missing raises
    :class:`~pfd.errors.DeviceInitError`.
    """
    listed = {e.instance for e in entries}
    instances: dict[str, int] = {}
    found_by: dict[str, str] = {}
    for service in wanted:
        code = _KNOWN_TYPES.get(service)
        by_type = [e.instance for e in entries if code is not None and e.type == code]
        by_name = [i for i, n in names.items() if service in n.lower()]
        if by_type:
            instances[service], found_by[service] = by_type[0], "type"
        elif by_name:
            instances[service], found_by[service] = by_name[0], "name"
        elif service in fallback and (not entries or fallback[service] in listed):
            instances[service], found_by[service] = fallback[service], "fallback"
    missing = [s for s in REQUIRED_SERVICES if s in wanted and s not in instances]
    if missing:
        listing = ", ".join(f"{e.instance}: 0x{e.type:04X} {names.get(e.instance, '')!r}" for e in entries)
        raise DeviceInitError(
            f"the base's Directory lists no {' and no '.join(missing)} service ({listing or 'empty listing'}); "
            "is robulab.host the base's low-level controller and is its PURE server running?"
        )
    return ServiceMap(instances, found_by, tuple(entries), dict(names))
