"""What the emulated robuLAB10 PURE server is made of, all sans-IO: wire constants, the service payloads, the
Directory and the Notification manager, the default drive dynamics, and the schedule of the UDP server's
network faults.

Every payload is built here with its own ``struct`` code, never with the driver's codec, so that a mistake in
one cannot hide behind its mirror image; the protocol's published byte vectors pin both. All values are
little-endian. Where no public source gives a robuLAB10's values (its battery pack, its IO channel counts, its
telemeter placement), the emulated base has values of its own, modelled on the RobuROC4's documented ones;
the driver reads whatever a real base reports.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Protocol

from pfd.drivers.pure.tables import Action, Result

__all__ = [
    "ROBULAB10_INSTANCE_MAP",
    "ROBUROC4_INSTANCE_MAP",
    "SERVICES",
    "TICK_S",
    "Action",
    "DriveProperties",
    "DriveStatus",
    "NetworkFaults",
    "NotificationManager",
    "Result",
    "RobotModel",
    "Telemeter",
    "UnicycleModel",
]

TICK_S = 0.01
"""One low-level cycle of the base's controller; timestamps and subscription periods count these."""

VARIANTS = ("robulab10", "roburoc4")


def wrap_angle(theta: float) -> float:
    """theta in (-pi, pi]."""
    wrapped = math.remainder(theta, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


class DriveStatus(IntEnum):
    """The status byte of a robuLAB10 Differential status."""

    DISABLED = 0
    ENABLED = 1
    ERROR = 2


NOTIFICATION_ID = 0xFF
"""First byte of a notification; a request never uses it (nor 0x00) as its id."""

REQUEST = struct.Struct("<BBH")  # id, action, target
RESPONSE = struct.Struct("<BBHB")  # id, action, target, result
NOTIFICATION = struct.Struct("<BH")  # 0xFF, target
STATUS_HEADER = struct.Struct("<BHQ")  # 0xFF, instance, timestamp (ticks)
STATUS_HEADER_SIZE = STATUS_HEADER.size

DRIVE_COMMAND = {
    12: struct.Struct("<BHBff"),  # robuLAB10: 0xFF, instance, enable, v, omega
    11: struct.Struct("<BHff"),  # RobuROC4: 0xFF, instance, v, omega (no enable byte)
}
DRIVE_COMMAND_SIZE = {"robulab10": 12, "roburoc4": 11}
_DRIVE_STATUS = {"robulab10": struct.Struct("<BHQBffff"), "roburoc4": struct.Struct("<BHQffff")}
_PROPERTIES = struct.Struct("<9f")
_ROBUROC4_TWIST = struct.Struct("<4f")  # target linear, current linear, target angular, current angular
_POSE = struct.Struct("<ddd")
_STATE = struct.Struct("<I")
POSE_REPLACE = struct.Struct("<Qddd")  # timestamp (unused), x, y, theta
SUBSCRIBE = struct.Struct("<HB")  # instance, period
INSTANCE = struct.Struct("<H")
_DIRECTORY_ENTRY = struct.Struct("<HH")  # type, instance
_SUBSCRIPTION_ENTRY = struct.Struct("<HB")  # instance, period
_BATTERY_STATUS = struct.Struct("<BHQBB")
_BATTERY_PROPERTIES = struct.Struct("<ffB")
_IO_PROPERTIES = struct.Struct("<iiii")
IO_QUERY = struct.Struct("<Bi")  # channel kind (0 AI, 1 AO, 2 DI, 3 DO), index
_TELEMETER_COUNT = struct.Struct("<i")

LOCALIZATION_STATE = 0x10
"""State word of the RobuROC4 pose: only b4 (ProprioceptiveInput), since the pose is integrated odometry."""

# --- Services ---------------------------------------------------------------------------------------

SERVICES: dict[str, tuple[str, int | str]] = {
    "Directory": ("directory", 0x0000),
    "Notification": ("notification", 0x0001),
    "IO": ("io", 0x4001),
    "Laser": ("opaque", 0x4004),
    "Differential": ("differential", 0x4005),
    "Infrared": ("telemeter", 0x4008),
    "Ultrasound": ("telemeter", 0x4008),
    "Telemeter": ("telemeter", 0x4008),
    "Localization": ("localization", 0x8002),
    "Battery": ("battery", "battery_type"),
    "Drive": ("opaque", "drive_type"),
    "Diagnostic": ("opaque", "diagnostic_type"),
    "Trajectory": ("opaque", "trajectory_type"),
}
"""The services the emulator knows, by name (the Directory QUERY string): their kind, and their type code or,
when no source gives it, the emulator option that sets it. "opaque" services have no known layout: they
are listed in the Directory but support no action and cannot be subscribed to."""

ROBULAB10_INSTANCE_MAP: dict[str, int] = {
    name: instance
    for instance, name in enumerate(
        ("Directory", "Notification", "IO", "Differential", "Laser", "Localization", "Infrared", "Ultrasound", "Drive", "Diagnostic", "Battery", "Trajectory")
    )
}
ROBUROC4_INSTANCE_MAP: dict[str, int] = {
    name: instance for instance, name in enumerate(("Directory", "Notification", "IO", "Telemeter", "Battery", "Localization", "Differential"))
}

STATUS_KINDS = frozenset({"differential", "localization", "battery", "io", "telemeter"})
"""The kinds of service that have a status notification, and so can be subscribed to."""

Address = tuple[str, int]
Outgoing = list[tuple[bytes, Address]]


class RequestRejected(Exception):
    """A request answered with a non-OK result and no payload; ``counter`` is the emulator counter it adds to."""

    def __init__(self, code: int, counter: str) -> None:
        super().__init__(f"result {code:#04x}")
        self.code, self.counter = code, counter


def expect_length(payload: bytes, size: int) -> None:
    if len(payload) != size:
        raise RequestRejected(Result.INVALID_LENGTH, "bad_length")


def invalid_data() -> RequestRejected:
    return RequestRejected(Result.INVALID_DATA, "invalid_data")


@dataclass(frozen=True)
class Service:
    """One Directory entry."""

    name: str
    kind: str
    type_code: int
    instance: int


def build_directory(mapping: dict[str, int], options: dict[str, Any]) -> list[Service]:
    """The Directory for an instance map (service name -> instance), in instance order. The Directory must be
    instance 0; the type codes no source gives come from ``options`` (the emulator options, by name)."""
    unknown = sorted(set(mapping) - set(SERVICES))
    if unknown:
        raise ValueError(f"unknown PURE services {unknown} in instance_map; known: {sorted(SERVICES)}")
    if mapping.get("Directory") != 0:
        raise ValueError("instance_map must put the Directory at instance 0")
    if len(set(mapping.values())) != len(mapping) or not all(0 <= i <= 0xFFFF for i in mapping.values()):
        raise ValueError(f"instance_map needs distinct 16-bit instances, got {mapping}")
    services = []
    for name, instance in sorted(mapping.items(), key=lambda item: item[1]):
        kind, type_code = SERVICES[name]
        services.append(Service(name, kind, options[type_code] if isinstance(type_code, str) else type_code, instance))
    return services


def directory_get(services: list[Service], payload: bytes) -> bytes:
    """Directory GET: (type, instance) pairs in list order."""
    expect_length(payload, 0)
    return b"".join(_DIRECTORY_ENTRY.pack(s.type_code, s.instance) for s in services)


def directory_query(services: list[Service], payload: bytes) -> bytes:
    """Directory QUERY: the ASCII name of the entry at a list index (no terminating NUL)."""
    expect_length(payload, INSTANCE.size)
    (index,) = INSTANCE.unpack(payload)
    if index >= len(services):
        raise invalid_data()
    return services[index].name.encode("ascii")


@dataclass
class Subscription:
    instance: int
    period: int
    countdown: int
    last: bytes | None = None  # what was last sent after the timestamp (for "on change")


class NotificationManager:
    """Subscriptions, one per (client address, service instance): INSERT adds or re-periods one, DELETE
    removes one (twice is fine, so a retried DELETE does not fail), GET lists the asking client's own."""

    def __init__(self) -> None:
        self.subscriptions: dict[tuple[Address, int], Subscription] = {}

    def get(self, reply: Address, payload: bytes) -> bytes:
        expect_length(payload, 0)
        mine = sorted((sub.instance, sub.period) for (addr, _), sub in self.subscriptions.items() if addr == reply)
        return b"".join(_SUBSCRIPTION_ENTRY.pack(instance, period) for instance, period in mine)

    def insert(self, reply: Address, payload: bytes, services: dict[int, Service]) -> Service:
        expect_length(payload, SUBSCRIBE.size)
        instance, period = SUBSCRIBE.unpack(payload)
        service = services.get(instance)
        if service is None or service.kind not in STATUS_KINDS:
            raise invalid_data()
        self.subscriptions[(reply, instance)] = Subscription(instance, period, countdown=max(period, 1))
        return service

    def delete(self, reply: Address, payload: bytes, services: dict[int, Service]) -> None:
        expect_length(payload, INSTANCE.size)
        (instance,) = INSTANCE.unpack(payload)
        if instance not in services:
            raise invalid_data()
        self.subscriptions.pop((reply, instance), None)

    def due(self, status_of: Callable[[int], bytes], on_change: bool) -> Outgoing:
        """The statuses due this tick: every ``period`` ticks per subscription; period 0 every tick, or,
        with ``on_change``, whenever the status after its timestamp differs from the last one sent."""
        built: dict[int, bytes] = {}  # each status is built once per tick, whoever it goes to

        def status(instance: int) -> bytes:
            if instance not in built:
                built[instance] = status_of(instance)
            return built[instance]

        out: Outgoing = []
        for (addr, instance), sub in self.subscriptions.items():
            if sub.period == 0 and on_change:
                data = status(instance)
                if data[STATUS_HEADER_SIZE:] == sub.last:
                    continue
                sub.last = data[STATUS_HEADER_SIZE:]
            else:
                sub.countdown -= 1
                if sub.countdown > 0:
                    continue
                sub.countdown = max(sub.period, 1)
                data = status(instance)
            out.append((data, addr))
        return out


# --- Differential drive -----------------------------------------------------------------------------


@dataclass
class DriveProperties:
    """The Differential GET: speed limits (Min* are the negative limits), accelerations, decelerations, and
    Width, the distance between the wheels. The defaults are working figures until a robot is queried."""

    max_v: float = 1.0
    min_v: float = -1.0
    max_omega: float = 2.0
    min_omega: float = -2.0
    accel: float = 0.5
    decel: float = 0.5
    alpha: float = 2.0
    alpha_decel: float = 2.0
    width: float = 0.35

    def __post_init__(self) -> None:
        if not (self.min_v <= 0.0 <= self.max_v and self.min_omega <= 0.0 <= self.max_omega):
            raise ValueError(f"drive limits must bracket zero: v in [{self.min_v}, {self.max_v}], omega in [{self.min_omega}, {self.max_omega}]")
        if min(self.accel, self.decel, self.alpha, self.alpha_decel, self.width) <= 0.0:
            raise ValueError("drive accelerations, decelerations and width must be positive")

    def clamp(self, v: float, omega: float) -> tuple[float, float]:
        return min(max(v, self.min_v), self.max_v), min(max(omega, self.min_omega), self.max_omega)


def properties_payload(props: DriveProperties, variant: str, target: tuple[float, float], current: tuple[float, float]) -> bytes:
    """Differential GET: 9 floats (36 bytes); the RobuROC4 adds the target and current speeds (52 bytes)."""
    out = _PROPERTIES.pack(
        props.max_v, props.min_v, props.max_omega, props.min_omega, props.accel, props.decel, props.alpha, props.alpha_decel, props.width
    )
    if variant == "roburoc4":
        out += _ROBUROC4_TWIST.pack(target[0], current[0], target[1], current[1])
    return out


def drive_status(instance: int, ticks: int, variant: str, status: int, target: tuple[float, float], current: tuple[float, float]) -> bytes:
    """Differential status: 28 bytes with the status byte (robuLAB10), 27 without (RobuROC4)."""
    layout = _DRIVE_STATUS[variant]
    if variant == "roburoc4":
        return layout.pack(NOTIFICATION_ID, instance, ticks, target[0], current[0], target[1], current[1])
    return layout.pack(NOTIFICATION_ID, instance, ticks, status, target[0], current[0], target[1], current[1])


# --- Localization -----------------------------------------------------------------------------------


def pose_payload(variant: str, pose: tuple[float, float, float]) -> bytes:
    """Localization GET: x, y, theta as doubles (24 bytes), plus the State word on the RobuROC4 (28)."""
    out = _POSE.pack(*pose)
    return out + _STATE.pack(LOCALIZATION_STATE) if variant == "roburoc4" else out


def pose_status(instance: int, ticks: int, variant: str, pose: tuple[float, float, float]) -> bytes:
    """Localization status: 35 bytes, 39 with the State word."""
    return STATUS_HEADER.pack(NOTIFICATION_ID, instance, ticks) + pose_payload(variant, pose)


# --- Battery ----------------------------------------------------------------------------------------

BATTERY_STATES = {0: "charging", 1: "charged, still plugged", 2: "ok", 3: "critical"}


def battery_properties(nominal_v: float, capacity_ah: float, min_percent: int) -> bytes:
    """Battery GET: nominal voltage, capacity, minimum operating percentage."""
    return _BATTERY_PROPERTIES.pack(nominal_v, capacity_ah, min_percent)


def battery_status(instance: int, ticks: int, state: int, percent: int) -> bytes:
    """Battery status, 13 bytes: State (0 charging, 1 charged and plugged, 2 ok, 3 critical), Remaining %."""
    return _BATTERY_STATUS.pack(NOTIFICATION_ID, instance, ticks, state, percent)


def battery_voltage(nominal_v: float, percent: int) -> float:
    """A plausible pack voltage for a charge level, for the IO battery input (90 % to 110 % of nominal)."""
    return nominal_v * (0.9 + 0.2 * percent / 100.0)


# --- IO ---------------------------------------------------------------------------------------------

IO_COUNTS = (4, 0, 16, 8)
"""Analog inputs, analog outputs, digital inputs, digital outputs of the emulated base, laid out as the
RobuROC4 documents its own (AI3 the battery voltage, DI0/DI1 the bumpers, DO0 the controller's watchdog)."""
BUMPER_INPUTS = (0, 1)
BATTERY_INPUT = 3
WATCHDOG_OUTPUT = 0
IO_NAMES: tuple[tuple[str, ...], ...] = (
    tuple("Battery voltage" if i == BATTERY_INPUT else f"AI{i}" for i in range(IO_COUNTS[0])),
    tuple(f"AO{i}" for i in range(IO_COUNTS[1])),
    ("Front bumper", "Rear bumper", *(f"DI{i}" for i in range(2, IO_COUNTS[2]))),
    ("Watchdog", *(f"DO{i}" for i in range(1, IO_COUNTS[3]))),
)


def bit_bytes(n_bits: int) -> int:
    """Bytes that carry n packed bits (at least one)."""
    return (n_bits - 1) // 8 + 1


IO_COMMAND_SIZE = NOTIFICATION.size + 4 * IO_COUNTS[1] + bit_bytes(IO_COUNTS[3])


def io_properties() -> bytes:
    return _IO_PROPERTIES.pack(*IO_COUNTS)


def io_status(instance: int, ticks: int, analog: list[float], digital: int) -> bytes:
    """IO status: the analog inputs as floats, then the digital inputs packed 8 per byte, DI0 in the LSB."""
    n_ai, _, n_di, _ = IO_COUNTS
    return (
        STATUS_HEADER.pack(NOTIFICATION_ID, instance, ticks)
        + struct.pack(f"<{n_ai}f", *analog)
        + digital.to_bytes(bit_bytes(n_di), "little")
    )


def parse_io_command(datagram: bytes) -> tuple[list[float], int]:
    """(analog outputs, digital output bits) of an IO command of exactly IO_COMMAND_SIZE bytes."""
    n_ao = IO_COUNTS[1]
    analog = list(struct.unpack_from(f"<{n_ao}f", datagram, NOTIFICATION.size))
    return analog, int.from_bytes(datagram[NOTIFICATION.size + 4 * n_ao :], "little")


# --- Telemeters -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Telemeter:
    """One range sensor in the robot frame (m, rad): its pose, field of view and range."""

    x: float
    y: float
    theta: float
    fov: float
    min_d: float
    max_d: float


def _ring(n: int, radius: float, fov: float, min_d: float, max_d: float) -> tuple[Telemeter, ...]:
    angles = [wrap_angle(2.0 * math.pi * k / n) for k in range(n)]
    return tuple(Telemeter(radius * math.cos(a), radius * math.sin(a), a, fov, min_d, max_d) for a in angles)


TELEMETERS: dict[str, tuple[Telemeter, ...]] = {
    "Infrared": _ring(8, 0.2, 0.1, 0.1, 0.8),
    "Ultrasound": _ring(8, 0.2, 0.5, 0.15, 3.0),
    "Telemeter": _ring(8, 0.2, 0.5, 0.15, 3.0),
}
"""Placeholder placements: eight sensors in a ring around the base, the first pointing forward."""


def room_distance(pose: tuple[float, float, float], sensor: Telemeter, half_size: float) -> float:
    """What a sensor reads in a square room of walls at +-half_size around the odometry origin, clipped to
    its range (its maximum when it looks at no wall, or stands outside the room)."""
    x, y, theta = pose
    c, s = math.cos(theta), math.sin(theta)
    px, py = x + c * sensor.x - s * sensor.y, y + s * sensor.x + c * sensor.y
    if max(abs(px), abs(py)) >= half_size:
        return sensor.max_d
    heading = theta + sensor.theta
    hits = [(math.copysign(half_size, d) - p) / d for p, d in ((px, math.cos(heading)), (py, math.sin(heading))) if abs(d) > 1e-12]
    return min(max(min(hits), sensor.min_d), sensor.max_d)


def telemeter_properties(variant: str, sensors: tuple[Telemeter, ...], distances: list[float]) -> bytes:
    """Telemeter GET: per sensor {x, y, theta, fov, minD, maxD}; the RobuROC4 prefixes the count and adds
    the current distance D to each sensor."""
    if variant == "roburoc4":
        body = b"".join(struct.pack("<7f", s.x, s.y, s.theta, s.fov, s.min_d, s.max_d, d) for s, d in zip(sensors, distances))
        return _TELEMETER_COUNT.pack(len(sensors)) + body
    return b"".join(struct.pack("<6f", s.x, s.y, s.theta, s.fov, s.min_d, s.max_d) for s in sensors)


def telemeter_status(instance: int, ticks: int, distances: list[float]) -> bytes:
    """Telemeter status: the distances in metres, 11 + 4n bytes."""
    return STATUS_HEADER.pack(NOTIFICATION_ID, instance, ticks) + struct.pack(f"<{len(distances)}f", *distances)


# --- Dynamics ---------------------------------------------------------------------------------------


class RobotModel(Protocol):
    """What the emulated base drives. The default is :class:`UnicycleModel`; a world simulation supplies its
    own robot, which its owner steps (it then ignores :meth:`step`)."""

    def command(self, v: float, omega: float) -> None:
        """The target twist (already clamped to the properties; zero when the drive is disabled)."""

    def step(self, dt: float) -> None:
        """Advance by dt seconds."""

    def twist(self) -> tuple[float, float]:
        """Measured v (m/s) and omega (rad/s)."""

    def pose(self) -> tuple[float, float, float]:
        """Integrated odometry: x, y (m), theta (rad)."""

    def set_pose(self, x: float, y: float, theta: float) -> None:
        """Overwrite the odometry pose."""


def _approach(current: float, target: float, up: float, down: float) -> float:
    """One step of a speed toward its target: by at most ``down`` while slowing (never past zero in that
    step), by at most ``up`` while speeding up."""
    if current > 0.0 and target < current:
        return max(current - down, target, 0.0)
    if current < 0.0 and target > current:
        return min(current + down, target, 0.0)
    return current + min(max(target - current, -up), up)


class UnicycleModel:
    """A differential-drive base: speeds reach the target within the acceleration and deceleration limits
    (or, with ``lag``, as first-order lags with the robuLAB10's identified time constants), and the pose
    integrates the unicycle exactly over each step (along an arc, with the step's mean speeds).

    ``noise`` is a relative standard deviation: each wheel's travel in a step is scaled by 1 + N(0, noise)
    (slip, so the odometry drifts in position and heading), and so is each wheel's measured speed.
    Deterministic for a seed.
    """

    def __init__(
        self,
        props: DriveProperties,
        *,
        lag: bool = False,
        tau_lin: float = 0.94,
        tau_ang: float = 0.16,
        noise: float = 0.0,
        seed: int = 0,
        wrap_theta: bool = True,
    ) -> None:
        if tau_lin <= 0.0 or tau_ang <= 0.0:
            raise ValueError(f"time constants must be positive, got tau_lin={tau_lin}, tau_ang={tau_ang}")
        if noise < 0.0:
            raise ValueError(f"noise must be non-negative, got {noise}")
        self.props = props
        self.lag = lag
        self.tau_lin, self.tau_ang = tau_lin, tau_ang
        self.noise = noise
        self.wrap_theta = wrap_theta
        self._rng = random.Random(seed)
        self._target = (0.0, 0.0)
        self._v = self._omega = 0.0
        self._measured = (0.0, 0.0)
        self._pose = (0.0, 0.0, 0.0)

    def command(self, v: float, omega: float) -> None:
        self._target = (v, omega)

    def step(self, dt: float) -> None:
        if dt <= 0.0:
            return
        v0, w0 = self._v, self._omega
        tv, tw = self._target
        if self.lag:
            self._v += (tv - v0) * -math.expm1(-dt / self.tau_lin)
            self._omega += (tw - w0) * -math.expm1(-dt / self.tau_ang)
        else:
            p = self.props
            self._v = _approach(v0, tv, p.accel * dt, p.decel * dt)
            self._omega = _approach(w0, tw, p.alpha * dt, p.alpha_decel * dt)
        travel, turn = 0.5 * (v0 + self._v) * dt, 0.5 * (w0 + self._omega) * dt
        measured_v, measured_w = self._v, self._omega
        if self.noise > 0.0:
            travel, turn = self._slip(travel, turn)
            measured_v, measured_w = self._slip(measured_v, measured_w)
        self._measured = (measured_v, measured_w)
        x, y, theta = self._pose
        if abs(turn) > 1e-9:
            radius = travel / turn
            x += radius * (math.sin(theta + turn) - math.sin(theta))
            y -= radius * (math.cos(theta + turn) - math.cos(theta))
        else:
            x += travel * math.cos(theta + 0.5 * turn)
            y += travel * math.sin(theta + 0.5 * turn)
        theta += turn
        self._pose = (x, y, wrap_angle(theta) if self.wrap_theta else theta)

    def _slip(self, linear: float, angular: float) -> tuple[float, float]:
        """A body motion with each wheel's share scaled by its own 1 + N(0, noise), so that a straight
        line drifts in heading too."""
        half = 0.5 * self.props.width
        gauss, sigma = self._rng.gauss, self.noise
        left = (linear - angular * half) * (1.0 + gauss(0.0, sigma))
        right = (linear + angular * half) * (1.0 + gauss(0.0, sigma))
        return 0.5 * (left + right), (right - left) / self.props.width

    def twist(self) -> tuple[float, float]:
        return self._measured

    def pose(self) -> tuple[float, float, float]:
        return self._pose

    def set_pose(self, x: float, y: float, theta: float) -> None:
        self._pose = (x, y, wrap_angle(theta) if self.wrap_theta else theta)


# --- Network faults ---------------------------------------------------------------------------------

REORDER_HOLD_S = 0.03
"""A datagram picked for reordering waits for the next one to overtake it, at most this long."""


class NetworkFaults:
    """When each outgoing datagram leaves, given a delay and the chances of duplication and reordering
    (a reordered datagram is held until the next one has gone, or REORDER_HOLD_S). Sans-IO: the caller
    sends what :meth:`send` and :meth:`due` return, and wakes up by :meth:`next_due`. Seeded."""

    def __init__(self, seed: int, count: Callable[[str], None]) -> None:
        self._rng = random.Random(f"{seed}:network")
        self._count = count
        self._pending: list[tuple[float, int, bytes, Address]] = []  # delayed datagrams, by due time
        self._sequence = itertools.count()
        self._held: tuple[bytes, Address, float] | None = None

    def send(self, out: Outgoing, now: float, delay_s: float, duplicate: float, reorder: float) -> Outgoing:
        """What to send now of ``out``; the rest is kept for later."""
        ready: Outgoing = []
        for data, addr in out:
            copies = 1
            if self._rng.random() < duplicate:
                copies = 2
                self._count("duplicated")
            for _ in range(copies):
                if delay_s > 0.0:
                    heapq.heappush(self._pending, (now + delay_s, next(self._sequence), data, addr))
                    self._count("delayed")
                else:
                    ready += self._release(data, addr, now, reorder)
        return ready

    def due(self, now: float, reorder: float) -> Outgoing:
        """The delayed datagrams due by now, and a held one that waited long enough."""
        ready: Outgoing = []
        while self._pending and self._pending[0][0] <= now:
            _, _, data, addr = heapq.heappop(self._pending)
            ready += self._release(data, addr, now, reorder)
        held = self._held
        if held is not None and held[2] <= now:
            self._held = None
            ready.append((held[0], held[1]))
        return ready

    def next_due(self) -> float:
        """When :meth:`due` next has something (infinity if never)."""
        times = [self._pending[0][0]] if self._pending else []
        if self._held is not None:
            times.append(self._held[2])
        return min(times, default=math.inf)

    def _release(self, data: bytes, addr: Address, now: float, reorder: float) -> Outgoing:
        held = self._held
        if held is not None:
            self._held = None
            return [(data, addr), (held[0], held[1])]
        if self._rng.random() < reorder:
            self._held = (data, addr, now + REORDER_HOLD_S)
            self._count("reordered")
            return []
        return [(data, addr)]
