"""Byte-accurate emulator of the TRACLabs Biclops pan-tilt unit (a two-axis PMD Navigator chip and its
mechanics), so the real driver can be run and tested with no hardware.

:class:`BiclopsEmulatorCore` is sans-IO and deterministic: host bytes in, reply bytes out, simulated time
advanced explicitly. It parses and builds packets with its own code (only the constant tables are shared
with the driver), so a codec mistake cannot hide behind its mirror image. Fault hooks make it misbehave in
the ways a serial device does. :class:`BiclopsWire` is the unit's line (a UART that sees framing errors
while the host's line settings differ from the chip's); :class:`PtyBiclopsEmulator` serves it on a
pseudo-terminal in real time, :class:`InProcessBiclopsEmulator` on an in-process ``emu://`` port on a
virtual clock.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Generic, NamedTuple, TypeVar

from pfd.drivers.pmd.tables import (
    BAUD_BY_CODE,
    BAUD_CODES,
    CHIP_AXIS_OPCODES,
    TWO_STOP_BIT_BAUDS,
    USER_IO_ADDRESS,
    USER_IO_ESTOP_CLEAR,
    WORDS,
    Event,
    Op,
    ProfileMode,
    Status,
)
from pfd.sim_drivers.inproc_link import InProcessLink
from pfd.sim_drivers.pmd_axis import FIXED_ONE, PINS, Mechanics, PmdAxis, PmdChip, count
from pfd.sim_drivers.pty_link import LineSettings, PtyLink
from pfd.sim_drivers.virtual_clock import VirtualClock

_OPCODES: dict[int, Op] = {int(op): op for op in WORDS}
_NONSTANDARD_BAUDS = frozenset({250000, 416667})
_MAX_MODE_WORD = 0xF9E7
"""PMD's host library rejects serial-mode words above this."""
_STOP_BITS_FLAG = 0x0040
_PROTOCOL_BITS = 0x0180
_TICK_S = 0.002
"""The pty server advances the core at least this often."""


@dataclass
class BiclopsEmulatorOptions:
    """Everything about the emulated unit that a test may want to differ from a factory-fresh Biclops."""

    power_on_baud: int = 9600
    sample_time: int = 205
    """GetSampleTime value, in microseconds; also the emulated chip cycle."""
    chip_version: int = 0x2120
    """Navigator, DC brush, 2 axes."""
    software_version: int = 0x0023
    counts_per_rev: tuple[int, int] = (12000, 12000)
    """(pan, tilt)."""
    start_angle_deg: tuple[float, float] = (0.0, 0.0)
    """Mechanical angle at power-on, where the encoder reads 0 (the offset homing has to find)."""
    home_width_counts: tuple[int, int] = (50, 860)
    home_active_low: tuple[bool, bool] = (True, False)
    """Raw home-pin polarity."""
    hard_stop_deg: tuple[float | None, float | None] = (180.0, 60.0)
    """Hard stops at +/- this mechanical angle; None = turns freely."""
    reply_latency_s: float = 0.002
    strict_address: bool = False
    """Answer only packets addressed to 0 (the default ignores the address byte)."""
    on_baud_mismatch: str = "drop"
    """What a host at the wrong line setting gets: "drop" (nothing) or "garbage" (random bytes)."""
    refuse_nonstandard_baud: bool = False
    """The USB adapter cannot do 250000 / 416667: nothing gets through at those rates."""
    follow_lag_s: float = 0.0
    """Actual position follows commanded through a first-order lag of this time constant (0 = exactly)."""
    seed: int = 0
    analog: tuple[int, ...] = (0,) * 8
    """ReadAnalog values of channels 0-7 (raw words; the 10-bit reading is the word >> 6)."""


class _Reject(Exception):
    """A command the chip refuses; answered with a 2-byte error reply carrying the status."""

    def __init__(self, status: Status) -> None:
        super().__init__(status.name)
        self.status = status


class _Register(NamedTuple):
    name: str
    get: Op
    words: int
    signed: bool
    maximum: int | None = None


_REGISTERS: dict[Op, _Register] = {
    Op.SET_MOTOR_LIMIT: _Register("motor_limit", Op.GET_MOTOR_LIMIT, 1, False),
    Op.SET_MOTOR_BIAS: _Register("motor_bias", Op.GET_MOTOR_BIAS, 1, True),
    Op.SET_POSITION: _Register("position", Op.GET_POSITION, 2, True),
    Op.SET_VELOCITY: _Register("velocity", Op.GET_VELOCITY, 2, True),
    Op.SET_ACCELERATION: _Register("acceleration", Op.GET_ACCELERATION, 2, False),
    Op.SET_DECELERATION: _Register("deceleration", Op.GET_DECELERATION, 2, False),
    Op.SET_JERK: _Register("jerk", Op.GET_JERK, 2, False),
    Op.SET_START_VELOCITY: _Register("start_velocity", Op.GET_START_VELOCITY, 2, False),
    Op.SET_GEAR_RATIO: _Register("gear_ratio", Op.GET_GEAR_RATIO, 2, True),
    Op.SET_KP: _Register("kp", Op.GET_KP, 1, False),
    Op.SET_KI: _Register("ki", Op.GET_KI, 1, False),
    Op.SET_KD: _Register("kd", Op.GET_KD, 1, False),
    Op.SET_KVFF: _Register("kvff", Op.GET_KVFF, 1, False),
    Op.SET_KAFF: _Register("kaff", Op.GET_KAFF, 1, False),
    Op.SET_KOUT: _Register("kout", Op.GET_KOUT, 1, False),
    Op.SET_INTEGRATION_LIMIT: _Register("integration_limit", Op.GET_INTEGRATION_LIMIT, 2, False),
    Op.SET_POSITION_ERROR_LIMIT: _Register("error_limit", Op.GET_POSITION_ERROR_LIMIT, 2, False),
    Op.SET_DERIVATIVE_TIME: _Register("derivative_time", Op.GET_DERIVATIVE_TIME, 1, False),
    Op.SET_PROFILE_MODE: _Register("profile_mode", Op.GET_PROFILE_MODE, 1, False, ProfileMode.S_CURVE),
    Op.SET_STOP_MODE: _Register("stop_mode", Op.GET_STOP_MODE, 1, False, 2),
    Op.SET_MOTOR_MODE: _Register("motor_mode", Op.GET_MOTOR_MODE, 1, False, 1),
    Op.SET_AXIS_MODE: _Register("axis_mode", Op.GET_AXIS_MODE, 1, False, 1),
    Op.SET_SIGNAL_SENSE: _Register("signal_sense", Op.GET_SIGNAL_SENSE, 1, False),
    Op.SET_AUTO_STOP_MODE: _Register("auto_stop", Op.GET_AUTO_STOP_MODE, 1, False, 1),
    Op.SET_CAPTURE_SOURCE: _Register("capture_source", Op.GET_CAPTURE_SOURCE, 1, False, 1),
    Op.SET_LIMIT_SWITCH_MODE: _Register("limit_switch_mode", Op.GET_LIMIT_SWITCH_MODE, 1, False, 1),
    Op.SET_OUTPUT_MODE: _Register("output_mode", Op.GET_OUTPUT_MODE, 1, False, 2),
    Op.SET_MOTION_COMPLETE_MODE: _Register("motion_complete_mode", Op.GET_MOTION_COMPLETE_MODE, 1, False, 1),
    Op.SET_AXIS_OUT_SOURCE: _Register("axis_out_source", Op.GET_AXIS_OUT_SOURCE, 1, False),
    Op.SET_INTERRUPT_MASK: _Register("interrupt_mask", Op.GET_INTERRUPT_MASK, 1, False),
    Op.SET_ENCODER_MODULUS: _Register("encoder_modulus", Op.GET_ENCODER_MODULUS, 1, False),
    Op.SET_MOTOR_COMMAND: _Register("motor_command", Op.GET_MOTOR_COMMAND, 1, True),
}
"""Plain Set/Get register pairs, keyed by the Set opcode; maximum bounds mode-like values."""


def _value(words: tuple[int, ...], signed: bool) -> int:
    """One or two data words (high word first) as an integer."""
    bits = 16 * len(words)
    v = words[0] if len(words) == 1 else words[0] << 16 | words[1]
    return v - (1 << bits) if signed and v >> (bits - 1) else v


def _words(value: int, n: int = 2) -> tuple[int, ...]:
    """An integer as n data words, two's complement, high word first."""
    v = value & ((1 << 16 * n) - 1)
    return (v,) if n == 1 else (v >> 16, v & 0xFFFF)


def _packet(status: int, words: tuple[int, ...] = ()) -> bytes:
    """A reply: status, checksum, data words MSB first; the checksum makes the byte sum 0 mod 256."""
    body = bytearray((status, 0))
    for w in words:
        body += w.to_bytes(2, "big")
    body[1] = -sum(body) & 0xFF
    return bytes(body)


P = TypeVar("P")


class _OneShots(Generic[P]):
    """Pending one-shot faults: each entry hits the next n matching packets, then is gone."""

    def __init__(self) -> None:
        self._entries: list[tuple[list[int], int | None, P]] = []

    def add(self, n: int, payload: P, opcode: int | None = None) -> None:
        if n > 0:
            self._entries.append(([n], opcode, payload))

    def take(self, opcode: int) -> P | None:
        """The payload of the first entry matching opcode (using it up), or None."""
        for entry in self._entries:
            left, only, payload = entry
            if only is None or only == opcode:
                left[0] -= 1
                if not left[0]:
                    self._entries.remove(entry)
                return payload
        return None

    def __len__(self) -> int:
        return sum(left[0] for left, _, _ in self._entries)


Handler = Callable[[int, tuple[int, ...]], "tuple[int, ...] | None"]
"""(axis, data words) -> reply data words, or None for no reply at all."""


class BiclopsEmulatorCore:
    """One Biclops controller, sans-IO: :meth:`feed` host bytes, :meth:`advance` simulated time."""

    LOG_LIMIT = 100_000
    """The transaction log keeps the newest entries (at least half this many) so long runs stay bounded."""

    def __init__(self, options: BiclopsEmulatorOptions | None = None) -> None:
        self.options = o = options if options is not None else BiclopsEmulatorOptions()
        if o.power_on_baud not in BAUD_CODES:
            raise ValueError(f"power_on_baud {o.power_on_baud} is not a Navigator rate ({sorted(BAUD_CODES)})")
        if o.on_baud_mismatch not in ("drop", "garbage"):
            raise ValueError(f"on_baud_mismatch must be 'drop' or 'garbage', not {o.on_baud_mismatch!r}")
        if len(o.analog) != 8:
            raise ValueError(f"analog needs 8 channel values, got {len(o.analog)}")
        mechanics = tuple(
            Mechanics(cpr, width, low, None if stop is None else stop / 360 * cpr, o.follow_lag_s)
            for cpr, width, low, stop in zip(o.counts_per_rev, o.home_width_counts, o.home_active_low, o.hard_stop_deg)
        )
        starts = tuple(deg / 360 * cpr for deg, cpr in zip(o.start_angle_deg, o.counts_per_rev))
        self._chip = PmdChip(mechanics, starts, o.sample_time)
        self.counters = self._chip.counters
        self.counters.update(dict.fromkeys(("checksum_errors", "header_errors", "dropped_bytes", "commands"), 0))
        self.log: list[tuple[float, bytes, bytes, str]] = []
        self.reply_loss = 0.0
        self._rng = random.Random(o.seed)
        self._rx = bytearray()
        self._outbox: list[tuple[float, bytes]] = []
        self._drops: _OneShots[bool] = _OneShots()
        self._truncations: _OneShots[bool] = _OneShots()
        self._delays: _OneShots[float] = _OneShots()
        self._corruptions: _OneShots[str] = _OneShots()
        self._answers: _OneShots[int] = _OneShots()
        self._flips = 0
        self._strays = b""
        self._silent_until = -math.inf
        self._serial_mode = BAUD_CODES[o.power_on_baud]
        self._line_switched = False
        self._power_on_io()
        self._handlers = self._build_handlers()

    def _power_on_io(self) -> None:
        self._io: dict[int, int] = {}
        self._buffers: dict[int, list[int]] = {}
        self._host_io_error: int = Status.CHIPSET_RESET

    # --- line and time ------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Simulated time, seconds."""
        return self._chip.t

    @property
    def serial_mode(self) -> int:
        return self._serial_mode

    @property
    def baud(self) -> int:
        return BAUD_BY_CODE[self._serial_mode & 0xF]

    @property
    def stop_bits(self) -> int:
        """Two when the mode word asks, and always at 57600/115200 (where a Navigator's host uses two)."""
        return 2 if self._serial_mode & _STOP_BITS_FLAG or self.baud in TWO_STOP_BIT_BAUDS else 1

    def advance(self, dt: float) -> None:
        """Let dt seconds of simulated time pass (closed form: cheap however large dt is)."""
        if dt < 0:
            raise ValueError(f"cannot advance by a negative time ({dt} s)")
        self._chip.advance(dt)

    # --- packets ------------------------------------------------------------------------------------

    def feed(self, data: bytes) -> bytes:
        """Take bytes from the host; return the reply bytes due now (delayed replies included once due)."""
        out = bytearray(self._due())
        if data:
            if self.t < self._silent_until:
                self.counters["dropped_bytes"] += len(data)
            else:
                self._rx += data
                self._parse(out)
        return bytes(out)

    def next_reply_at(self) -> float:
        """Simulated time at which the next delayed reply leaves the chip (inf if none is held)."""
        return min((at for at, _ in self._outbox), default=math.inf)

    def _due(self) -> bytes:
        due = [data for at, data in self._outbox if at <= self.t]
        self._outbox = [(at, data) for at, data in self._outbox if at > self.t]
        return b"".join(due)

    def _parse(self, out: bytearray) -> None:
        """Point-to-point framing, no inter-byte timeout: header errors answer at 4 bytes, the rest when whole."""
        buf = self._rx
        while len(buf) >= 4:
            opcode, axis = buf[3], buf[2]
            op = _OPCODES.get(opcode)
            foreign = self.options.strict_address and buf[0] != 0
            if op is None or axis >= 2 or (axis and op in CHIP_AXIS_OPCODES):
                header = bytes(buf[:4])
                del buf[:4]
                if foreign:
                    self.counters["dropped_bytes"] += 4
                    continue
                status = Status.INVALID_INSTRUCTION if op is None else Status.INVALID_AXIS
                self.counters["header_errors"] += 1
                self._host_io_error = status
                if axis < 2:
                    self._chip.axes[axis].event |= Event.INSTRUCTION_ERROR
                self._reply(out, header, opcode, _packet(status))
            else:
                size = 4 + 2 * WORDS[op].tx
                if len(buf) < size:
                    return
                packet = bytearray(buf[:size])
                del buf[:size]
                if foreign:
                    self.counters["dropped_bytes"] += size
                    continue
                if self._flips:
                    self._flips -= 1
                    self.counters["commands_flipped"] += 1
                    packet[self._rng.choice([1, *range(4, size)])] ^= 1 << self._rng.randrange(8)
                if sum(packet) & 0xFF:
                    self.counters["checksum_errors"] += 1
                    self._host_io_error = Status.BAD_CHECKSUM
                    reply: bytes | None = _packet(Status.BAD_CHECKSUM)
                else:
                    words = tuple(packet[i] << 8 | packet[i + 1] for i in range(4, size, 2))
                    reply = self._execute(op, axis, words)
                self._reply(out, bytes(packet), opcode, reply)
            self._chip.settle()

    def _execute(self, op: Op, axis: int, words: tuple[int, ...]) -> bytes | None:
        status = self._answers.take(op)
        if status is not None:
            self.counters["answered_with"] += 1
            return _packet(status)
        try:
            result = self._handlers[op](axis, words)
        except _Reject as rejected:
            self._chip.axes[axis].event |= Event.INSTRUCTION_ERROR
            return _packet(rejected.status)
        self.counters["commands"] += 1
        if self._line_switched:
            # The chip answers at its new line setting, which the host is not listening at yet.
            self._line_switched = False
            self.counters["replies_lost_to_baud_switch"] += 1
            return self._garbage(2) if self.options.on_baud_mismatch == "garbage" else None
        return None if result is None else _packet(Status.OK, result)

    def _reply(self, out: bytearray, rx: bytes, opcode: int, reply: bytes | None) -> None:
        tx = b""
        if reply is not None:
            tx, delay = self._faulted(opcode, reply)
            if delay:
                self._outbox.append((self.t + delay, tx))
                self._outbox.sort(key=lambda item: item[0])
            else:
                out += tx
        self.counters["replies"] += bool(tx)
        op = _OPCODES.get(opcode)
        self.log.append((self.t, rx, tx, op.name if op is not None else f"INVALID_0x{opcode:02X}"))
        if len(self.log) > self.LOG_LIMIT:
            del self.log[: self.LOG_LIMIT // 2]

    def _faulted(self, opcode: int, reply: bytes) -> tuple[bytes, float]:
        """Apply pending reply faults in wire order: loss, truncation, corruption, stray prefix, delay."""
        if self._drops.take(opcode) or (self.reply_loss > 0 and self._rng.random() < self.reply_loss):
            self.counters["replies_dropped"] += 1
            return b"", 0.0
        data = bytearray(reply)
        if self._truncations.take(opcode):
            del data[self._rng.randint(1, len(data) - 1) :]
            self.counters["replies_truncated"] += 1
        where = self._corruptions.take(opcode)
        if where is not None:
            index = 1 if where == "checksum" else self._rng.randrange(2, len(data)) if len(data) > 2 else 0
            data[min(index, len(data) - 1)] ^= 1 << self._rng.randrange(8)
            self.counters["replies_corrupted"] += 1
        if self._strays:
            data[:0] = self._strays
            self._strays = b""
        delay = self._delays.take(opcode)
        if delay is not None:
            self.counters["replies_delayed"] += 1
        return bytes(data), delay or 0.0

    def _garbage(self, n: int) -> bytes:
        """Bytes as a UART at the wrong rate makes of a frame: deterministic for the seed."""
        return bytes(self._rng.randrange(256) for _ in range(n))

    # --- commands -----------------------------------------------------------------------------------

    def _axis(self, axis: int) -> PmdAxis:
        return self._chip.axes[axis]

    def _build_handlers(self) -> dict[Op, Handler]:
        o, chip, ax = self.options, self._chip, self._axis
        handlers: dict[Op, Handler] = {
            Op.NO_OPERATION: lambda a, w: (),
            Op.GET_VERSION: lambda a, w: (o.chip_version, o.software_version),
            Op.GET_SAMPLE_TIME: lambda a, w: (chip.sample_time_us,),
            Op.SET_SAMPLE_TIME: self._set_sample_time,
            Op.GET_TIME: lambda a, w: _words(int(chip.cycles)),
            Op.RESET: self._reset_command,
            Op.GET_HOST_IO_ERROR: self._get_host_io_error,
            Op.SET_SERIAL_PORT_MODE: self._set_serial_port_mode,
            Op.GET_SERIAL_PORT_MODE: lambda a, w: (self._serial_mode,),
            Op.UPDATE: lambda a, w: self._update(1 << a),
            Op.MULTI_UPDATE: lambda a, w: self._update(w[0]),
            Op.GET_COMMANDED_POSITION: lambda a, w: _words(count(ax(a).commanded()[0])),
            Op.GET_COMMANDED_VELOCITY: lambda a, w: _words(round(ax(a).commanded()[1] * chip.sample_s * FIXED_ONE)),
            Op.GET_COMMANDED_ACCELERATION: lambda a, w: _words(
                round(ax(a).commanded()[2] * chip.sample_s**2 * FIXED_ONE)
            ),
            Op.GET_ACTUAL_POSITION: lambda a, w: _words(count(ax(a).x)),
            Op.GET_ACTUAL_VELOCITY: lambda a, w: _words(round(ax(a).rate() * chip.sample_s * FIXED_ONE)),
            Op.SET_ACTUAL_POSITION: lambda a, w: self._shift(a, _value(w, True) - ax(a).x),
            Op.ADJUST_ACTUAL_POSITION: lambda a, w: self._shift(a, _value(w, True)),
            Op.GET_POSITION_ERROR: lambda a, w: _words(count(ax(a).commanded()[0]) - count(ax(a).x)),
            Op.CLEAR_POSITION_ERROR: self._clear_position_error,
            Op.GET_INTEGRAL: lambda a, w: (0, 0),
            Op.GET_DERIVATIVE: lambda a, w: (0,),
            Op.GET_CURRENT_MOTOR_COMMAND: self._motor_output,
            Op.GET_EVENT_STATUS: lambda a, w: (ax(a).event,),
            Op.RESET_EVENT_STATUS: self._reset_event_status,
            Op.GET_ACTIVITY_STATUS: lambda a, w: (ax(a).activity_status(),),
            Op.GET_SIGNAL_STATUS: lambda a, w: (ax(a).signal_status(),),
            Op.GET_CAPTURE_VALUE: self._get_capture_value,
            Op.SET_BREAKPOINT: self._set_breakpoint,
            Op.GET_BREAKPOINT: lambda a, w: (ax(a).breakpoints[self._breakpoint(w[0])].word,),
            Op.SET_BREAKPOINT_VALUE: self._set_breakpoint_value,
            Op.GET_BREAKPOINT_VALUE: lambda a, w: _words(ax(a).breakpoints[self._breakpoint(w[0])].value),
            Op.CLEAR_INTERRUPT: lambda a, w: (),
            Op.WRITE_IO: self._write_io,
            Op.READ_IO: lambda a, w: (self._read_io(w[0]),),
            Op.READ_ANALOG: self._read_analog,
            Op.SET_BUFFER_START: partial(self._set_buffer, 0),
            Op.GET_BUFFER_START: lambda a, w: _words(self._buffers.get(w[0], [0, 0])[0]),
            Op.SET_BUFFER_LENGTH: partial(self._set_buffer, 1),
            Op.GET_BUFFER_LENGTH: lambda a, w: _words(self._buffers.get(w[0], [0, 0])[1]),
            Op.WRITE_BUFFER: lambda a, w: (),  # no buffer memory: writes vanish, so the host's probe fails
            Op.READ_BUFFER: lambda a, w: (0, 0),
        }
        for set_op, reg in _REGISTERS.items():
            handlers[set_op] = partial(self._set_register, reg)
            handlers[reg.get] = partial(self._get_register, reg)
        return handlers

    def _set_register(self, reg: _Register, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        value = _value(words, reg.signed)
        if reg.maximum is not None and not 0 <= value <= reg.maximum:
            raise _Reject(Status.INVALID_PARAMETER)
        ax = self._axis(axis)
        if ax.buffered["profile_mode"] != ProfileMode.VELOCITY:
            # A Navigator refuses a trapezoidal velocity below 1 and an acceleration below 2.
            if reg.name == "velocity" and value < 0:
                raise _Reject(Status.INVALID_NEGATIVE_VALUE)
            if (reg.name, value) in (("velocity", 0), ("acceleration", 0), ("acceleration", 1), ("deceleration", 1)):
                raise _Reject(Status.INVALID_PARAMETER)
        if reg.name == "motor_mode":
            ax.set_motor_mode(value)
        elif reg.name in ax.buffered:
            ax.buffered[reg.name] = value
        else:
            ax.regs[reg.name] = value
        return ()

    def _get_register(self, reg: _Register, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        ax = self._axis(axis)
        return _words(ax.buffered[reg.name] if reg.name in ax.buffered else ax.regs[reg.name], reg.words)

    def _set_sample_time(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        if not words[0]:
            raise _Reject(Status.INVALID_PARAMETER)
        self._chip.sample_time_us = words[0]
        return ()

    def _reset_command(self, axis: int, words: tuple[int, ...]) -> None:
        self._reset()  # and no reply

    def _reset(self) -> None:
        """Chip reset: power-on registers, zero lost; the serial setting survives (a glitch also resets it)."""
        self._chip.reset(self.options.sample_time)
        self._power_on_io()
        self.counters["resets"] += 1

    def _get_host_io_error(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        error, self._host_io_error = self._host_io_error, 0
        return (error,)

    def _set_serial_port_mode(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        mode = words[0]
        if mode > _MAX_MODE_WORD or mode & 0xF not in BAUD_BY_CODE or mode & _PROTOCOL_BITS:
            raise _Reject(Status.INVALID_PARAMETER)
        before = (self.baud, self.stop_bits)
        self._serial_mode = mode
        self._line_switched = (self.baud, self.stop_bits) != before
        return ()

    def _update(self, mask: int) -> tuple[int, ...]:
        for i, ax in enumerate(self._chip.axes):
            if mask >> i & 1:
                ax.update(self._chip.sample_s)
        return ()

    def _shift(self, axis: int, delta: float) -> tuple[int, ...]:
        self._axis(axis).shift(delta)
        return ()

    def _clear_position_error(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        self._axis(axis).clear_error()
        return ()

    def _motor_output(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        """Open loop: the motor-command register; closed loop: a proportional term within the motor limit."""
        ax = self._axis(axis)
        if not ax.motor_on:
            return _words(ax.regs["motor_command"], 1)
        limit = ax.active["motor_limit"]
        return _words(max(-limit, min(limit, round(ax.active["kp"] * ax.error()))), 1)

    def _reset_event_status(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        self._axis(axis).event &= words[0]  # 0 bits clear, 1 bits keep
        return ()

    def _get_capture_value(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        ax = self._axis(axis)
        ax.armed = True
        return _words(ax.capture)

    @staticmethod
    def _breakpoint(index: int) -> int:
        if index > 1:
            raise _Reject(Status.INVALID_PARAMETER)
        return index

    def _set_breakpoint(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        index, word = self._breakpoint(words[0]), words[1]
        source, action, trigger = word & 0xF, word >> 4 & 0xF, word >> 8
        if source >= len(self._chip.axes) or action > 4 or trigger > 10:
            raise _Reject(Status.INVALID_PARAMETER)
        self._chip.arm_breakpoint(axis, index, source, action, trigger)
        return ()

    def _set_breakpoint_value(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        self._axis(axis).breakpoints[self._breakpoint(words[0])].value = _value(words[1:], True)
        return ()

    def _write_io(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        self._io[words[0]] = words[1]
        return ()

    def _read_io(self, address: int) -> int:
        value = self._io.get(address, 0)
        if address == USER_IO_ADDRESS:  # the E-stop bit is wired, not written
            value = value & ~USER_IO_ESTOP_CLEAR | (0 if self._chip.estopped else USER_IO_ESTOP_CLEAR)
        return value

    def _read_analog(self, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        if words[0] >= len(self.options.analog):
            raise _Reject(Status.INVALID_PARAMETER)
        return (self.options.analog[words[0]] & 0xFFFF,)

    def _set_buffer(self, field: int, axis: int, words: tuple[int, ...]) -> tuple[int, ...]:
        self._buffers.setdefault(words[0], [0, 0])[field] = _value(words[1:], False)
        return ()

    # --- observation and set-up for tests -----------------------------------------------------------

    def axis_angle(self, axis: int) -> float:
        """Mechanical angle (rad) of axis 0 = pan, 1 = tilt; positive counts turn it positive."""
        ax = self._axis(axis)
        return ax.mechanical / ax.mech.counts_per_rev * math.tau

    def axis_rate(self, axis: int) -> float:
        """Actual angular rate, rad/s."""
        ax = self._axis(axis)
        return ax.rate() / ax.mech.counts_per_rev * math.tau

    def set_mechanical(self, axis: int, angle_rad: float) -> None:
        """Carry an axis to a mechanical angle; the encoder counts the move and commanded follows (no error)."""
        ax = self._axis(axis)
        ax.set_mechanical(angle_rad / math.tau * ax.mech.counts_per_rev)
        self._chip.settle()

    def set_pin(self, axis: int, name: str, level: bool) -> None:
        """Force a raw input pin (names in :data:`PINS`); a forced home pin holds until home_sensor_fault(axis, None)."""
        if name not in PINS:
            raise ValueError(f"unknown pin {name!r}; one of {sorted(PINS)}")
        self._axis(axis).pins[name] = level
        self._chip.settle()

    def dump_state(self) -> dict:
        return {
            "t": self.t,
            "cycles": self._chip.cycles,
            "serial_mode": self._serial_mode,
            "baud": self.baud,
            "stop_bits": self.stop_bits,
            "sample_time": self._chip.sample_time_us,
            "version": (self.options.chip_version, self.options.software_version),
            "user_io": self._read_io(USER_IO_ADDRESS),
            "io": dict(self._io),
            "buffers": {k: list(v) for k, v in self._buffers.items()},
            "host_io_error": self._host_io_error,
            "estop": self._chip.estopped,
            "silent_until": self._silent_until,
            "rx_pending": bytes(self._rx),
            "outbox": list(self._outbox),
            "pending_faults": {
                "drop": len(self._drops),
                "delay": len(self._delays),
                "truncate": len(self._truncations),
                "corrupt": len(self._corruptions),
                "answer_with": len(self._answers),
                "flip": self._flips,
                "stray_bytes": self._strays,
                "reply_loss": self.reply_loss,
            },
            "axes": [ax.dump() for ax in self._chip.axes],
        }

    # --- fault injection ----------------------------------------------------------------------------

    def drop_replies(self, n: int = 1, opcode: int | None = None) -> None:
        """The next n replies (to `opcode` only, if given) are never sent."""
        self._drops.add(n, True, opcode)

    def delay_replies(self, seconds: float, n: int = 1) -> None:
        """The next n replies are sent `seconds` of simulated time late."""
        self._delays.add(n, seconds)

    def truncate_replies(self, n: int = 1) -> None:
        """The next n replies lose their tail (at least one byte is kept)."""
        self._truncations.add(n, True)

    def corrupt_replies(self, n: int = 1, where: str = "checksum") -> None:
        """One bit flips in the checksum byte, or in a data byte ("data"; the status byte of a bare reply)."""
        if where not in ("checksum", "data"):
            raise ValueError(f"where must be 'checksum' or 'data', not {where!r}")
        self._corruptions.add(n, where)

    def flip_command_bits(self, n: int = 1) -> None:
        """A bit of each of the next n received commands flips on the line: the chip answers a checksum error."""
        self._flips += n

    def answer_with(self, status: int, n: int = 1, opcode: int | None = None) -> None:
        """The next n commands (of `opcode`, if given) are not executed but answered with this status."""
        self._answers.add(n, status, opcode)

    def power_glitch(self) -> None:
        """A brown-out: chip reset, the power-on line setting, the encoder zero lost, partial input gone."""
        self._reset()
        self._serial_mode = BAUD_CODES[self.options.power_on_baud]
        self._rx.clear()
        self._outbox.clear()
        self.counters["power_glitches"] += 1

    def stray_bytes(self, data: bytes) -> None:
        """Bytes sent to the host ahead of the next reply."""
        self._strays += data

    def stall(self, axis: int, on: bool = True) -> None:
        """The axis stops following its commanded position (it jams), so the position error grows."""
        self._axis(axis).stalled = on
        self._chip.settle()

    def home_sensor_fault(self, axis: int, mode: str | None) -> None:
        """Home sensor fault: "missing" never sees its flag, "stuck" always does, None is healthy (and unforced)."""
        if mode not in ("missing", "stuck", None):
            raise ValueError(f"home sensor fault must be 'missing', 'stuck' or None, not {mode!r}")
        ax = self._axis(axis)
        ax.home_fault = mode
        if mode is None:
            ax.pins.pop("home", None)
        self._chip.settle()

    def estop(self, on: bool = True) -> None:
        """E-stop: user-I/O bit 0x0010 reads 0 and the amplifiers lose power (the chip does not know)."""
        self._chip.set_estop(on)

    def silence(self, seconds: float) -> None:
        """The chip hears nothing (and so answers nothing) for this much simulated time."""
        self._silent_until = self.t + seconds


class BiclopsWire:
    """The unit's serial side, sans-IO, shared by the pty and the in-process servers: the host's bytes reach
    the chip only at the chip's line setting (like a UART that sees framing errors otherwise), and its
    replies go out ``reply_latency_s`` later, reaching the host only at the host's setting."""

    def __init__(self, core: BiclopsEmulatorCore) -> None:
        self.core = core
        self._last: float | None = None
        self._previous: LineSettings | None = None
        self._pending: list[tuple[float, bytes, bool]] = []
        """(due on the clock, bytes, framed: a chip reply that needs the right line setting)."""

    def line_ok(self, line: LineSettings) -> bool:
        """Whether the host's line setting reaches the chip (and the adapter can produce it)."""
        if self.core.options.refuse_nonstandard_baud and line.baud in _NONSTANDARD_BAUDS:
            return False
        return (line.baud, line.stop_bits) == (self.core.baud, self.core.stop_bits)

    def hear(self, now: float, data: bytes, line: LineSettings | None) -> None:
        """Advance the chip to clock time ``now`` and give it what the host wrote (b"" just lets time pass)."""
        core = self.core
        if self._last is None:
            self._last = now
        core.advance(max(0.0, now - self._last))
        self._last = max(self._last, now)
        noise = b""
        # Bytes read now may have been written just before the host changed its line setting.
        if data and not any(s is not None and self.line_ok(s) for s in (line, self._previous)):
            core.counters["dropped_bytes"] += len(data)
            if core.options.on_baud_mismatch == "garbage":
                noise = core._garbage(1 + len(data) // 4)
            data = b""
        out = core.feed(data)
        self._previous = line
        for chunk, framed in ((out, True), (noise, False)):
            if chunk:
                self._pending.append((now + core.options.reply_latency_s, chunk, framed))

    def next_due(self) -> float:
        """Clock time of the next reply to go out, or of the next delayed reply to leave the chip."""
        due = self._pending[0][0] if self._pending else math.inf
        held = self.core.next_reply_at()
        if held < math.inf and self._last is not None:
            due = min(due, self._last + held - self.core.t)
        return due

    def due(self, now: float, line: LineSettings | None) -> bytes:
        """The bytes that reach the host by ``now`` (None: unplugged, they go nowhere)."""
        if not self._pending or self._pending[0][0] > now:
            return b""
        due = [(data, framed) for at, data, framed in self._pending if at <= now]
        self._pending = [entry for entry in self._pending if entry[0] > now]
        if line is None:
            return b""
        reaches = self.line_ok(line)
        chunks = []
        for data, framed in due:
            if reaches or not framed:
                chunks.append(data)
                continue
            self.core.counters["replies_lost_on_line"] += 1
            if self.core.options.on_baud_mismatch == "garbage":
                chunks.append(self.core._garbage(len(data)))
        return b"".join(chunks)


class PtyBiclopsEmulator:
    """A core served on a pseudo-terminal in real time; open :attr:`port` with pyserial."""

    def __init__(
        self,
        core: BiclopsEmulatorCore | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        name: str = "biclops",
    ) -> None:
        self.core = core if core is not None else BiclopsEmulatorCore()
        self.lock = threading.Lock()
        self._clock = clock
        self._wire = BiclopsWire(self.core)
        self._link = PtyLink(name, baud=self.core.baud)
        self.port = self._link.port
        self._io_lock = threading.Lock()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._serve, name=f"pty-{self.port}", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop serving and remove the port (final)."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        with self._io_lock:
            self._link.close()

    def __enter__(self) -> PtyBiclopsEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def unplug(self) -> None:
        """The adapter is pulled out: the port vanishes; the unit itself stays powered and keeps its state."""
        with self._io_lock:
            self._link.unplug()

    def replug(self) -> None:
        with self._io_lock:
            self._link.replug()

    def _serve(self) -> None:
        while not self._stopping.is_set():
            with self.lock:
                wait = min(_TICK_S, max(0.0, self._wire.next_due() - self._clock()))
            with self._io_lock:
                connected = self._link.connected
                data = self._link.read(wait) if connected else b""
                line = self._link.line_settings() if connected else None
            if not connected:
                self._stopping.wait(wait)
            now = self._clock()
            with self.lock:
                self._wire.hear(now, data, line)
            self._write_due(now)

    def _write_due(self, now: float) -> None:
        """Write what is due; a reply reaches the host only at the chip's line setting, noise always does."""
        with self._io_lock:
            line = self._link.line_settings() if self._link.connected else None
        with self.lock:
            data = self._wire.due(now, line)
        if data:
            with self._io_lock:
                self._link.write(data)


class _Synced:
    """A lock that, once taken, has run the emulator up to the clock's time (so the core shows the present)."""

    def __init__(self, link: InProcessLink) -> None:
        self._link = link

    def __enter__(self) -> None:
        self._link.lock.acquire()
        self._link.sync()

    def __exit__(self, *exc: object) -> None:
        self._link.lock.release()


class InProcessBiclopsEmulator:
    """A core behind an in-process ``emu://`` port on a virtual clock; open :attr:`port` with pyserial.

    The same line behaviour as :class:`PtyBiclopsEmulator` (it shares :class:`BiclopsWire`); the chip runs
    whenever the host touches the line or a test takes :attr:`lock`.
    """

    def __init__(self, core: BiclopsEmulatorCore | None = None, *, clock: VirtualClock, name: str = "biclops") -> None:
        self.core = core if core is not None else BiclopsEmulatorCore()
        self.clock = clock
        self._wire = BiclopsWire(self.core)
        self._link = InProcessLink(clock, self, name, baud=self.core.baud)
        self.port = self._link.port
        self.lock = _Synced(self._link)
        self._wire.hear(clock(), b"", None)

    def start(self) -> None:
        """Nothing runs in the background (the unit is served when the host touches the line); for the
        same calls as :class:`PtyBiclopsEmulator`."""

    def __enter__(self) -> InProcessBiclopsEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        """Remove the port (final)."""
        self._link.close()

    def unplug(self) -> None:
        """The adapter is pulled out: the port vanishes; the unit itself stays powered and keeps its state."""
        self._link.unplug()

    def replug(self) -> None:
        self._link.replug()

    def _line(self) -> LineSettings | None:
        return self._link.line_settings() if self._link.connected else None

    def run_to(self, now: float) -> None:
        self._wire.hear(now, b"", self._line())
        self._link.write(self._wire.due(now, self._line()))

    def next_due(self) -> float:
        return self._wire.next_due()

    def receive(self, now: float, data: bytes) -> None:
        self._wire.hear(now, data, self._line())
        self._link.write(self._wire.due(now, self._line()))
