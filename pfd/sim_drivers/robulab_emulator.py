"""A byte-accurate robuLAB10 PURE server, for testing the real base driver over UDP without the robot.

:class:`PureEmulatorCore` is sans-IO and deterministic: :meth:`~PureEmulatorCore.handle` answers one
datagram, :meth:`~PureEmulatorCore.tick` advances one 10 ms low-level cycle (watchdog, dynamics, due status
notifications). :class:`PureServer` answers each request as it arrives and ticks the core in clock time,
with network faults; it is served by :class:`UdpPureEmulator` on a real UDP socket from a thread, or by
:class:`AsyncPureEmulator` on an asyncio endpoint on the loop's clock (with an in-memory network and a
virtual-time loop, a driver test runs in-process, deterministically, faster than real time).

It serves the Directory, the Notification manager (per client address), Differential, Localization,
Battery, IO and the telemeters, in the robuLAB10 layouts or the RobuROC4 ones, and takes fault injection on
both faces. Bytes are built and parsed with the emulator's own code (see :mod:`pure_services`), never with
the driver's codec.
"""

from __future__ import annotations

import asyncio
import math
import random
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

from pfd.errors import DeviceConnectionError
from pfd.log import get_logger
from pfd.sim_drivers import pure_services as ps
from pfd.sim_drivers.pure_services import (
    ROBULAB10_INSTANCE_MAP,
    ROBUROC4_INSTANCE_MAP,
    TICK_S,
    Action,
    Address,
    DriveProperties,
    DriveStatus,
    Outgoing,
    RequestRejected,
    Result,
    RobotModel,
    Service,
    UnicycleModel,
    expect_length,
    invalid_data,
)

__all__ = [
    "ROBULAB10_INSTANCE_MAP",
    "ROBUROC4_INSTANCE_MAP",
    "TICK_S",
    "Action",
    "AsyncPureEmulator",
    "DriveProperties",
    "DriveStatus",
    "LogEntry",
    "PureEmulatorCore",
    "PureEmulatorOptions",
    "PureServer",
    "Result",
    "RobotModel",
    "UdpPureEmulator",
    "UnicycleModel",
]

if TYPE_CHECKING:
    from pfd.drivers.pure.client import DatagramEndpoint  # the driver's type for where a socket comes from

_log = get_logger("robulab_emulator")

_ZERO = (0.0, 0.0)
_STOPPED_V = 0.01
_STOPPED_OMEGA = 0.02
"""Below these measured speeds (m/s, rad/s) the base counts as stopped, and a drive no longer commanded
reports Disabled."""
LOG_LIMIT = 20000
"""The datagram log keeps at least this many newest entries (and at most twice as many)."""
COUNTER_KEYS = (
    *("requests", "responses", "notifications_in", "notifications_out", "commands", "watchdog_trips"),
    "ignored_commands",  # drive commands during an error, e-stop, bumper or gamepad override
    "invalid_commands",  # the right size, but a non-finite speed or an enable byte other than 0 or 1
    "reserved_id",  # requests with id 0x00, not answered
    *("unknown_target", "unknown_action", "unsupported_action", "bad_length", "invalid_data", "injected"),
    *("dropped_in", "dropped_out", "truncated"),
    *("duplicated", "delayed", "reordered", "silenced_in", "silenced_out", "socket_errors"),  # the UDP server's
)


@dataclass
class PureEmulatorOptions:
    """How the emulated server is built. ``watchdog_ticks`` may be changed while it runs."""

    variant: str = "robulab10"
    instance_map: dict[str, int] | None = None
    battery_type: int = 0x4010
    drive_type: int = 0x4011
    diagnostic_type: int = 0x4012
    trajectory_type: int = 0x4013
    watchdog_ticks: int = 100
    period_zero_means: str = "every_tick"
    accept_both_command_sizes: bool = False
    battery_state: int = 2
    battery_percent: int = 80
    battery_nominal_v: float = 24.0  # the emulated pack; a real base reports its own
    battery_capacity_ah: float = 20.0
    battery_min_percent: int = 10
    reply_to_fixed_port: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.variant not in ps.VARIANTS:
            raise ValueError(f"variant must be one of {ps.VARIANTS}, got {self.variant!r}")
        if self.period_zero_means not in ("every_tick", "on_change"):
            raise ValueError(f"period_zero_means must be 'every_tick' or 'on_change', got {self.period_zero_means!r}")
        if self.watchdog_ticks < 1:
            raise ValueError(f"watchdog_ticks must be at least 1, got {self.watchdog_ticks}")
        _check_battery(self.battery_state, self.battery_percent)
        if self.reply_to_fixed_port is not None and not 1 <= self.reply_to_fixed_port <= 0xFFFF:
            raise ValueError(f"reply_to_fixed_port must be a UDP port, got {self.reply_to_fixed_port}")


def _check_battery(state: int, percent: int) -> None:
    if state not in ps.BATTERY_STATES or not 0 <= percent <= 100:
        raise ValueError(f"battery state must be one of {sorted(ps.BATTERY_STATES)} and percent 0-100, got {state}, {percent}")


class LogEntry(NamedTuple):
    """One datagram through the emulator: the tick it came or went at, "in" or "out", the peer, the bytes."""

    tick: int
    direction: str
    address: Address
    data: bytes


class PureEmulatorCore:
    """The PURE server without I/O: datagrams in, datagrams out, one :meth:`tick` per 10 ms cycle.

    Requests are answered to the sender's address (or to its IP at ``reply_to_fixed_port``); each
    subscription sends its service's status to that address every ``period`` ticks. The drive target is the
    last command clamped to the properties, zero once enable is 0 or no command came for ``watchdog_ticks``.
    The status timestamp is :attr:`ticks`. Telemeters read a square room of walls at +-:attr:`room_half_size`
    metres around the odometry origin.
    """

    def __init__(self, options: PureEmulatorOptions | None = None, props: DriveProperties | None = None, model: RobotModel | None = None) -> None:
        self.options = options if options is not None else PureEmulatorOptions()
        self.props = props if props is not None else DriveProperties()
        self.model: RobotModel = model if model is not None else UnicycleModel(self.props, seed=self.options.seed)
        self.services = self._directory()
        self._by_instance = {s.instance: s for s in self.services}
        self.ticks = 0
        self.log: list[LogEntry] = []
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_KEYS, 0)
        self.drop_in = 0.0
        self.drop_out = 0.0
        self.room_half_size = 3.0
        self._rng = random.Random(self.options.seed)
        self.notifications = ps.NotificationManager()
        self._command: tuple[bool, float, float] | None = None  # enable, v, omega (clamped)
        self._last_command_tick = 0
        self._target = _ZERO
        self._status = DriveStatus.DISABLED
        self._frozen = self._error = self._estop = False
        self._bumpers: set[int] = set()
        self._override: tuple[float, float] | None = None
        self._battery = (self.options.battery_state, self.options.battery_percent)
        self._digital_outputs = 0
        self._analog_outputs = [0.0] * ps.IO_COUNTS[1]
        self._injected: dict[int, int] = {}
        self._truncate = 0
        self._handlers: dict[str, dict[int, Callable[[Service, bytes, Address], bytes]]] = {
            "directory": {Action.GET: self._directory_get, Action.QUERY: self._directory_query},
            "notification": {Action.GET: self._subscriptions_get, Action.INSERT: self._subscribe, Action.DELETE: self._unsubscribe},
            "differential": {Action.GET: self._properties_get},
            "localization": {Action.GET: self._pose_get, Action.REPLACE: self._pose_replace},
            "battery": {Action.GET: self._battery_get},
            "io": {Action.GET: self._io_get, Action.QUERY: self._io_query},
            "telemeter": {Action.GET: self._telemeter_get},
            "opaque": {},
        }

    def _directory(self) -> list[Service]:
        mapping = self.options.instance_map if self.options.instance_map is not None else ROBULAB10_INSTANCE_MAP
        return ps.build_directory(mapping, vars(self.options))

    # --- datagrams in ------------------------------------------------------------------------------

    def handle(self, datagram: bytes, addr: Address) -> Outgoing:
        """Take one datagram from ``addr``; returns the response to send, if any."""
        self._record("in", addr, datagram)
        if self._rng.random() < self.drop_in:
            self.counters["dropped_in"] += 1
            return []
        if datagram[:1] == bytes([ps.NOTIFICATION_ID]):
            self._notification(datagram)
            return []
        if len(datagram) < ps.REQUEST.size:
            self.counters["bad_length"] += 1
            return []
        rid, action, target = ps.REQUEST.unpack_from(datagram)
        if rid == 0x00:
            self.counters["reserved_id"] += 1
            return []
        self.counters["requests"] += 1
        reply = self._reply_address(addr)
        result: int  # a Result, or any code a test injects
        try:
            result, payload = Result.OK, self._request(action, target, datagram[ps.REQUEST.size :], reply)
        except RequestRejected as reject:
            self.counters[reject.counter] += 1
            result, payload = reject.code, b""
        self.counters["responses"] += 1
        return self._emit([(ps.RESPONSE.pack(rid, action, target, result) + payload, reply)])

    def _reply_address(self, addr: Address) -> Address:
        port = self.options.reply_to_fixed_port
        return (addr[0], port) if port is not None else (addr[0], addr[1])

    def _request(self, action: int, target: int, payload: bytes, reply: Address) -> bytes:
        injected = self._injected.pop(action, None)
        if injected:
            _log.info("pure emulator: injected result", action=action, result=injected)
            raise RequestRejected(injected, "injected")
        service = self._by_instance.get(target)
        if service is None:
            raise RequestRejected(Result.SERVICE_NOT_FOUND, "unknown_target")
        if action not in Action._value2member_map_:
            raise RequestRejected(Result.UNKNOWN_ACTION, "unknown_action")
        handler = self._handlers[service.kind].get(action)
        if handler is None:
            raise RequestRejected(Result.ACTION_NOT_SUPPORTED, "unsupported_action")
        return handler(service, payload, reply)

    def _notification(self, datagram: bytes) -> None:
        if len(datagram) < ps.NOTIFICATION.size:
            self.counters["bad_length"] += 1
            return
        self.counters["notifications_in"] += 1
        service = self._by_instance.get(ps.NOTIFICATION.unpack_from(datagram)[1])
        if service is not None and service.kind == "differential":
            self._drive_command(datagram)
        elif service is not None and service.kind == "io":
            self._io_command(datagram)
        else:
            self.counters["unknown_target"] += 1

    def _drive_command(self, datagram: bytes) -> None:
        size = len(datagram)
        accepted = ps.DRIVE_COMMAND if self.options.accept_both_command_sizes else (ps.DRIVE_COMMAND_SIZE[self.options.variant],)
        if size not in accepted:
            self.counters["bad_length"] += 1
            return
        if size == 12:
            _, _, enable, v, omega = ps.DRIVE_COMMAND[12].unpack(datagram)
        else:
            enable, (_, _, v, omega) = 1, ps.DRIVE_COMMAND[11].unpack(datagram)
        if enable not in (0, 1) or not (math.isfinite(v) and math.isfinite(omega)):
            self.counters["invalid_commands"] += 1
            return
        self.counters["commands"] += 1
        if self._error or self._estop or self._bumpers or self._override is not None:
            self.counters["ignored_commands"] += 1
            return
        self._command = (bool(enable), *self.props.clamp(v, omega))
        self._last_command_tick = self.ticks

    def _io_command(self, datagram: bytes) -> None:
        if len(datagram) != ps.IO_COMMAND_SIZE:
            self.counters["bad_length"] += 1
            return
        analog, digital = ps.parse_io_command(datagram)
        self._analog_outputs = analog
        self._digital_outputs = digital & ~(1 << ps.WATCHDOG_OUTPUT)  # the controller's own, not writable

    # --- request handlers (each returns the payload after the result byte) -------------------------

    def _directory_get(self, _s: Service, payload: bytes, _r: Address) -> bytes:
        return ps.directory_get(self.services, payload)

    def _directory_query(self, _s: Service, payload: bytes, _r: Address) -> bytes:
        return ps.directory_query(self.services, payload)

    def _subscriptions_get(self, _s: Service, payload: bytes, reply: Address) -> bytes:
        return self.notifications.get(reply, payload)

    def _subscribe(self, _s: Service, payload: bytes, reply: Address) -> bytes:
        service = self.notifications.insert(reply, payload, self._by_instance)
        _log.info("pure emulator: subscribed", address=reply, service=service.name, period=payload[-1])
        return b""

    def _unsubscribe(self, _s: Service, payload: bytes, reply: Address) -> bytes:
        self.notifications.delete(reply, payload, self._by_instance)
        return b""

    def _properties_get(self, _s: Service, payload: bytes, _r: Address) -> bytes:
        expect_length(payload, 0)
        return ps.properties_payload(self.props, self.options.variant, self._target, self.model.twist())

    def _pose_get(self, _s: Service, payload: bytes, _r: Address) -> bytes:
        expect_length(payload, 0)
        return ps.pose_payload(self.options.variant, self.model.pose())

    def _pose_replace(self, _s: Service, payload: bytes, _r: Address) -> bytes:
        expect_length(payload, ps.POSE_REPLACE.size)
        _, x, y, theta = ps.POSE_REPLACE.unpack(payload)
        if not all(math.isfinite(value) for value in (x, y, theta)):
            raise invalid_data()
        self.model.set_pose(x, y, theta)
        _log.info("pure emulator: pose replaced", x=x, y=y, theta=theta)
        return b""

    def _battery_get(self, _s: Service, payload: bytes, _r: Address) -> bytes:
        expect_length(payload, 0)
        o = self.options
        return ps.battery_properties(o.battery_nominal_v, o.battery_capacity_ah, o.battery_min_percent)

    def _io_get(self, _s: Service, payload: bytes, _r: Address) -> bytes:
        expect_length(payload, 0)
        return ps.io_properties()

    def _io_query(self, _s: Service, payload: bytes, _r: Address) -> bytes:
        expect_length(payload, ps.IO_QUERY.size)
        kind, index = ps.IO_QUERY.unpack(payload)
        if kind >= len(ps.IO_NAMES) or not 0 <= index < len(ps.IO_NAMES[kind]):
            raise invalid_data()
        return ps.IO_NAMES[kind][index].encode("ascii")

    def _telemeter_get(self, service: Service, payload: bytes, _r: Address) -> bytes:
        expect_length(payload, 0)
        return ps.telemeter_properties(self.options.variant, ps.TELEMETERS[service.name], self._distances(service.name))

    # --- the 10 ms cycle ---------------------------------------------------------------------------

    def tick(self) -> Outgoing:
        """Advance one cycle: the watchdog, the drive target, the model, then the status notifications due."""
        self.ticks += 1
        self._watchdog()
        self._drive()
        return self._emit(self._due_notifications())

    def _watchdog(self) -> None:
        command = self._command
        if command is None or self.ticks - self._last_command_tick < self.options.watchdog_ticks:
            return
        self._command = None
        if command[0]:
            self.counters["watchdog_trips"] += 1
            _log.info("pure emulator: watchdog stopped the drive", ticks=self.ticks, trips=self.counters["watchdog_trips"])

    def _drive(self) -> None:
        """Set the target and step the model; status is Enabled while enabled commands are in force and
        until the base has stopped after they end."""
        command = self._command
        if self._error:
            target, status = _ZERO, DriveStatus.ERROR
        elif self._estop or self._bumpers:
            target, status = _ZERO, DriveStatus.DISABLED
        elif self._override is not None:
            target, status = self._override, DriveStatus.ENABLED
        elif command is not None and command[0]:
            target, status = (command[1], command[2]), DriveStatus.ENABLED
        else:
            target, status = _ZERO, None
        self._target = target
        self.model.command(*target)
        self.model.step(TICK_S)
        if status is None:
            v, omega = self.model.twist()
            moving = abs(v) >= _STOPPED_V or abs(omega) >= _STOPPED_OMEGA
            status = DriveStatus.ENABLED if self._status == DriveStatus.ENABLED and moving else DriveStatus.DISABLED
        self._status = status

    def _due_notifications(self) -> Outgoing:
        if self._frozen or not self.notifications.subscriptions:
            return []
        out = self.notifications.due(self._status_of, on_change=self.options.period_zero_means == "on_change")
        self.counters["notifications_out"] += len(out)
        return out

    def _status_of(self, instance: int) -> bytes:
        service, ticks = self._by_instance[instance], self.ticks
        kind = service.kind
        if kind == "differential":
            return ps.drive_status(instance, ticks, self.options.variant, self._status, self._target, self.model.twist())
        if kind == "localization":
            return ps.pose_status(instance, ticks, self.options.variant, self.model.pose())
        if kind == "battery":
            return ps.battery_status(instance, ticks, *self._battery)
        if kind == "io":
            voltage = ps.battery_voltage(self.options.battery_nominal_v, self._battery[1])
            analog = [voltage if i == ps.BATTERY_INPUT else 0.0 for i in range(ps.IO_COUNTS[0])]
            return ps.io_status(instance, ticks, analog, sum(1 << i for i in self._bumpers))
        return ps.telemeter_status(instance, ticks, self._distances(service.name))

    def _distances(self, name: str) -> list[float]:
        pose = self.model.pose()
        return [ps.room_distance(pose, sensor, self.room_half_size) for sensor in ps.TELEMETERS[name]]

    # --- datagrams out -----------------------------------------------------------------------------

    def _emit(self, out: Outgoing) -> Outgoing:
        sent: Outgoing = []
        for data, addr in out:
            if self._rng.random() < self.drop_out:
                self.counters["dropped_out"] += 1
                continue
            if self._truncate:
                self._truncate -= 1
                self.counters["truncated"] += 1
                data = data[: max(1, len(data) // 2)]
            self._record("out", addr, data)
            sent.append((data, addr))
        return sent

    def _record(self, direction: str, addr: Address, data: bytes) -> None:
        log = self.log
        log.append(LogEntry(self.ticks, direction, addr, bytes(data)))
        if len(log) >= 2 * LOG_LIMIT:
            del log[:LOG_LIMIT]

    # --- observability -----------------------------------------------------------------------------

    def dump_state(self) -> dict[str, Any]:
        """Everything a test or a person debugging a driver may want to see, as plain values."""
        command = self._command
        return {
            "tick": self.ticks,
            "variant": self.options.variant,
            "pose": self.model.pose(),
            "target": self._target,
            "current": self.model.twist(),
            "status": self._status.name,
            "command": None if command is None else {"enable": command[0], "v": command[1], "omega": command[2]},
            "last_command_tick": self._last_command_tick,
            "watchdog_ticks": self.options.watchdog_ticks,
            "subscriptions": [
                {"address": addr, "instance": instance, "service": self._by_instance[instance].name, "period": sub.period}
                for (addr, instance), sub in self.notifications.subscriptions.items()
            ],
            "battery": {"state": self._battery[0], "percent": self._battery[1]},
            "bumpers": sorted(self._bumpers),
            "digital_outputs": self._digital_outputs,
            "analog_outputs": list(self._analog_outputs),
            "faults": {
                "frozen": self._frozen,
                "error": self._error,
                "estop": self._estop,
                "gamepad_override": self._override,
                "drop_in": self.drop_in,
                "drop_out": self.drop_out,
                "injected": dict(self._injected),
                "truncate_next": self._truncate,
            },
            "counters": dict(self.counters),
        }

    # --- fault injection ---------------------------------------------------------------------------

    def freeze_status(self, on: bool = True) -> None:
        """Status notifications stop (requests are still answered, the robot lives on)."""
        self._frozen = on
        _log.info("pure emulator: status stream frozen" if on else "pure emulator: status stream resumed")

    def error(self, on: bool = True) -> None:
        """The drive reports Error (2) and ignores commands; once cleared it waits for a new command."""
        self._set_fault("error", on)

    def estop(self, on: bool = True) -> None:
        """Motor power cut: Disabled, commands ignored until cleared, then a new command is needed."""
        self._set_fault("estop", on)

    def bumper(self, index: int = 0, on: bool = True) -> None:
        """A bumper input (DI0 front, DI1 rear) pressed: forced stop and Disabled while it is pressed."""
        if index not in ps.BUMPER_INPUTS:
            raise ValueError(f"bumpers are on digital inputs {ps.BUMPER_INPUTS}, got {index}")
        if on:
            self._command = None
            self._bumpers.add(index)
        else:
            self._bumpers.discard(index)
        _log.info("pure emulator: bumper", input=index, pressed=on)

    def _set_fault(self, name: str, on: bool) -> None:
        if on:
            self._command = None
        setattr(self, f"_{name}", on)
        _log.info(f"pure emulator: {name}", on=on)

    def gamepad_override(self, v: float | None, omega: float = 0.0) -> None:
        """The gamepad drives (clamped to the properties): UDP commands are ignored, the status keeps
        flowing with the gamepad's target. None hands control back (a new command is then needed)."""
        if v is None:
            self._override = None
            self._command = None
        else:
            self._override = self.props.clamp(float(v), float(omega))
        _log.info("pure emulator: gamepad override", target=self._override)

    def battery(self, state: int, percent: int) -> None:
        """Battery State (0 charging, 1 charged and plugged, 2 ok, 3 critical) and Remaining percentage."""
        _check_battery(state, percent)
        self._battery = (state, percent)

    def inject_result(self, action: int, code: int) -> None:
        """The next request with this action code is answered with this result and no payload (0 cancels)."""
        if not (0 <= action <= 0xFF and 0 <= code <= 0xFF):
            raise ValueError(f"action and result are bytes, got {action}, {code}")
        self._injected[action] = code

    def truncate_next(self, n: int = 1) -> None:
        """The next n datagrams sent (responses or notifications) are cut to half their length."""
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}")
        self._truncate += n

    def restart(self) -> None:
        """The controller restarts: subscriptions and the last command are lost, the timestamp is 0 again
        (the odometry pose is kept)."""
        lost = len(self.notifications.subscriptions)
        self.notifications.subscriptions.clear()
        self._command = None
        self.ticks = self._last_command_tick = 0
        self._status = DriveStatus.DISABLED
        _log.info("pure emulator: restarted", subscriptions_lost=lost)


_RECEIVE_BURST = 64
"""Datagrams taken in one go before the clock is looked at again."""


class PureServer:
    """What both servers do around the core, whatever moves their datagrams and whatever their clock:
    each request answered as it arrives, the core ticked every 10 ms of clock time (a late wake-up runs
    every tick that was due), and network faults on what is sent: ``delay_s``, and ``duplicate`` and
    ``reorder`` probabilities (seeded by the core's seed), and :meth:`silence`.

    Subclasses only carry datagrams and wake up by :meth:`_next_wake`. Hold :attr:`lock` to look at or
    change the core while it runs.
    """

    def __init__(self, core: PureEmulatorCore | None, clock: Callable[[], float]) -> None:
        self.core = core if core is not None else PureEmulatorCore()
        self.lock = threading.Lock()
        self.delay_s = 0.0
        self.duplicate = 0.0
        self.reorder = 0.0
        self._clock = clock
        self._network = ps.NetworkFaults(self.core.options.seed, self._count)
        self._silent_until = -math.inf
        self._t0 = 0.0
        self._ticks_done = 0

    def silence(self, seconds: float) -> None:
        """The server goes away for this long: nothing is received or sent (the robot lives on), then it
        comes back with its subscriptions."""
        if seconds <= 0:
            raise ValueError(f"seconds must be positive, got {seconds}")
        self._silent_until = self._clock() + seconds
        _log.info("pure emulator: silent", seconds=seconds)

    def _begin(self) -> None:
        """Tick from now on."""
        self._t0, self._ticks_done = self._clock(), 0

    def _next_wake(self) -> float:
        """When the next tick or delayed datagram is due."""
        return min(self._t0 + (self._ticks_done + 1) * TICK_S, self._network.next_due())

    def _received(self, data: bytes, addr: Address, now: float) -> Outgoing:
        """What to send now in answer to a datagram from ``addr``."""
        if now < self._silent_until:
            self._count("silenced_in")
            return []
        with self.lock:
            out = self.core.handle(data, (addr[0], addr[1]))
        return self._outgoing(out, now)

    def _advance(self, now: float) -> Outgoing:
        """Run the ticks due by now; what to send now of their notifications and of the delayed datagrams."""
        out: Outgoing = []
        due = math.floor((now - self._t0) / TICK_S + 1e-9) - self._ticks_done
        if due > 0:
            with self.lock:
                ticked = [item for _ in range(due) for item in self.core.tick()]
            self._ticks_done += due
            out = self._outgoing(ticked, now)
        return out + self._passing(self._network.due(now, self.reorder), now)

    def _outgoing(self, out: Outgoing, now: float) -> Outgoing:
        """What to send now of ``out``: nothing while silent; the network faults keep some for later."""
        if not out or self._silenced(out, now):
            return []
        return self._network.send(out, now, self.delay_s, self.duplicate, self.reorder)

    def _passing(self, out: Outgoing, now: float) -> Outgoing:
        """Delayed datagrams now due: lost if the server went silent meanwhile."""
        return [] if not out or self._silenced(out, now) else out

    def _silenced(self, out: Outgoing, now: float) -> bool:
        if now < self._silent_until:
            self._count("silenced_out", len(out))
            return True
        return False

    def _count(self, key: str, n: int = 1) -> None:
        with self.lock:
            self.core.counters[key] += n


class UdpPureEmulator(PureServer):
    """The server on a UDP socket, served from a thread in ``clock`` time: for a driver in another event
    loop or process (``pfd sim``, ``pfd run`` against emulated devices, the real-time tests)."""

    def __init__(
        self,
        core: PureEmulatorCore | None = None,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(core, clock)
        self._sock = self._bind((host, port))
        self.address: Address = self._sock.getsockname()[:2]
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._socket_error_logged = False

    @staticmethod
    def _bind(address: Address) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(address)
        except OSError as exc:
            sock.close()
            raise DeviceConnectionError(
                f"cannot listen for PURE on {address[0]}:{address[1]} ({exc.strerror}); is another server, or a "
                "client bound to that port, already there? Use port 0, or another loopback address such as 127.0.0.2"
            ) from exc
        sock.setblocking(False)
        return sock

    def start(self) -> None:
        """Start serving (idempotent); after :meth:`stop` it listens at the same address again."""
        if self._thread is not None:
            return
        if self._sock.fileno() < 0:
            self._sock = self._bind(self.address)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="pure-emulator", daemon=True)
        self._thread.start()
        _log.info("pure emulator listening", address=self.address, variant=self.core.options.variant)

    def stop(self) -> None:
        """Stop serving and close the socket (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._sock.close()

    def __enter__(self) -> UdpPureEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        clock = self._clock
        selector = selectors.DefaultSelector()
        selector.register(self._sock, selectors.EVENT_READ)
        self._begin()
        try:
            while not self._stop.is_set():
                if selector.select(min(max(self._next_wake() - clock(), 0.0), TICK_S)):
                    self._receive()
                self._transmit(self._advance(clock()))
        finally:
            selector.close()

    def _receive(self) -> None:
        for _ in range(_RECEIVE_BURST):
            try:
                data, addr = self._sock.recvfrom(65535)
            except BlockingIOError:
                return
            except OSError as exc:
                self._socket_error(exc)
                return
            self._transmit(self._received(data, addr, self._clock()))

    def _transmit(self, out: Outgoing) -> None:
        for data, addr in out:
            try:
                self._sock.sendto(data, addr)
            except OSError as exc:
                self._socket_error(exc)

    def _socket_error(self, exc: OSError) -> None:
        self._count("socket_errors")
        if not self._socket_error_logged:
            self._socket_error_logged = True
            _log.warning("pure emulator: socket error (logged once)", error=str(exc), address=self.address)


class AsyncPureEmulator(PureServer):
    """The server on an asyncio datagram endpoint, ticked by the event loop's clock: in-process with the
    driver, and on a virtual-time loop with an in-memory network (:mod:`pfd.sim_drivers.loopback`) as
    deterministic as the core itself. Every call is made on the loop it was started on."""

    def __init__(self, core: PureEmulatorCore | None = None) -> None:
        super().__init__(core, lambda: asyncio.get_running_loop().time())
        self.address: Address | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._timer: asyncio.TimerHandle | None = None

    async def start(self, endpoint: DatagramEndpoint, host: str = "127.0.0.1", port: int = 0) -> None:
        """Bind ``host:port`` through ``endpoint`` (as :meth:`asyncio.loop.create_datagram_endpoint`) and serve."""
        if self._transport is not None:
            return
        transport, _ = await endpoint(lambda: _ServerProtocol(self), local_addr=(host, port))
        self._transport = transport
        self.address = transport.get_extra_info("sockname")[:2]
        self._begin()
        self._wake_later()
        _log.info("pure emulator listening", address=self.address, variant=self.core.options.variant)

    def stop(self) -> None:
        """Stop serving and close the endpoint (idempotent)."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        transport, self._transport = self._transport, None
        if transport is not None:
            transport.close()

    def _wake_later(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer = asyncio.get_running_loop().call_at(self._next_wake(), self._wake)

    def _wake(self) -> None:
        self._transmit(self._advance(self._clock()))
        self._wake_later()

    def _datagram(self, data: bytes, addr: Address) -> None:
        if self._transport is None:  # delivered after stop()
            return
        self._transmit(self._received(data, addr, self._clock()))
        self._wake_later()  # a delayed answer may be due before the next tick

    def _transmit(self, out: Outgoing) -> None:
        transport = self._transport
        if transport is not None:
            for data, addr in out:
                transport.sendto(data, addr)


class _ServerProtocol(asyncio.DatagramProtocol):
    def __init__(self, server: AsyncPureEmulator) -> None:
        self._server = server

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._server._datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self._server._count("socket_errors")
