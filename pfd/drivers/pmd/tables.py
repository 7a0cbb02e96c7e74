"""Constant tables of the PMD motion-processor protocol spoken by the Biclops pan-tilt unit.

Shared by the driver's codec and the emulator (which parse and build bytes with their own code, so that
a mistake in one cannot hide behind its mirror image in the other). Only the subset of the opcode set
that a Navigator-family chip with two DC-brush axes understands and that a Biclops needs is listed;
every other opcode is invalid and answered with status 0x02.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag
from typing import NamedTuple


class Op(IntEnum):
    """PMD opcodes (the low byte of command word 0)."""

    NO_OPERATION = 0x00
    SET_MOTOR_LIMIT = 0x06
    GET_MOTOR_LIMIT = 0x07
    SET_MOTOR_BIAS = 0x0F
    SET_POSITION = 0x10
    SET_VELOCITY = 0x11
    SET_JERK = 0x13
    SET_GEAR_RATIO = 0x14
    UPDATE = 0x1A
    GET_COMMANDED_POSITION = 0x1D
    GET_COMMANDED_VELOCITY = 0x1E
    SET_KP = 0x25
    SET_KI = 0x26
    SET_KD = 0x27
    SET_KVFF = 0x2B
    GET_MOTOR_BIAS = 0x2D
    SET_INTERRUPT_MASK = 0x2F
    GET_EVENT_STATUS = 0x31
    RESET_EVENT_STATUS = 0x34
    GET_CAPTURE_VALUE = 0x36
    GET_ACTUAL_POSITION = 0x37
    SET_SAMPLE_TIME = 0x38
    RESET = 0x39
    GET_CURRENT_MOTOR_COMMAND = 0x3A
    GET_TIME = 0x3E
    CLEAR_POSITION_ERROR = 0x47
    GET_POSITION = 0x4A
    GET_VELOCITY = 0x4B
    GET_ACCELERATION = 0x4C
    SET_ACTUAL_POSITION = 0x4D
    GET_KP = 0x50
    GET_KI = 0x51
    GET_KD = 0x52
    GET_KVFF = 0x54
    GET_INTERRUPT_MASK = 0x56
    GET_JERK = 0x58
    GET_GEAR_RATIO = 0x59
    MULTI_UPDATE = 0x5B
    GET_SAMPLE_TIME = 0x61
    GET_MOTOR_COMMAND = 0x69
    SET_START_VELOCITY = 0x6A
    GET_START_VELOCITY = 0x6B
    GET_OUTPUT_MODE = 0x6E
    GET_VERSION = 0x8F
    SET_MOTOR_COMMAND = 0x77
    SET_LIMIT_SWITCH_MODE = 0x80
    GET_LIMIT_SWITCH_MODE = 0x81
    WRITE_IO = 0x82
    READ_IO = 0x83
    SET_AXIS_MODE = 0x87
    GET_AXIS_MODE = 0x88
    SET_SERIAL_PORT_MODE = 0x8B
    GET_SERIAL_PORT_MODE = 0x8C
    SET_ENCODER_MODULUS = 0x8D
    GET_ENCODER_MODULUS = 0x8E
    SET_ACCELERATION = 0x90
    SET_DECELERATION = 0x91
    GET_DECELERATION = 0x92
    SET_KAFF = 0x93
    GET_KAFF = 0x94
    SET_INTEGRATION_LIMIT = 0x95
    GET_INTEGRATION_LIMIT = 0x96
    SET_POSITION_ERROR_LIMIT = 0x97
    GET_POSITION_ERROR_LIMIT = 0x98
    GET_POSITION_ERROR = 0x99
    GET_INTEGRAL = 0x9A
    GET_DERIVATIVE = 0x9B
    SET_DERIVATIVE_TIME = 0x9C
    GET_DERIVATIVE_TIME = 0x9D
    SET_KOUT = 0x9E
    GET_KOUT = 0x9F
    SET_PROFILE_MODE = 0xA0
    GET_PROFILE_MODE = 0xA1
    SET_SIGNAL_SENSE = 0xA2
    GET_SIGNAL_SENSE = 0xA3
    GET_SIGNAL_STATUS = 0xA4
    GET_HOST_IO_ERROR = 0xA5
    GET_ACTIVITY_STATUS = 0xA6
    GET_COMMANDED_ACCELERATION = 0xA7
    CLEAR_INTERRUPT = 0xAC
    GET_ACTUAL_VELOCITY = 0xAD
    SET_BUFFER_START = 0xC0
    GET_BUFFER_START = 0xC1
    SET_BUFFER_LENGTH = 0xC2
    GET_BUFFER_LENGTH = 0xC3
    WRITE_BUFFER = 0xC8
    READ_BUFFER = 0xC9
    SET_STOP_MODE = 0xD0
    GET_STOP_MODE = 0xD1
    SET_AUTO_STOP_MODE = 0xD2
    GET_AUTO_STOP_MODE = 0xD3
    SET_BREAKPOINT = 0xD4
    GET_BREAKPOINT = 0xD5
    SET_BREAKPOINT_VALUE = 0xD6
    GET_BREAKPOINT_VALUE = 0xD7
    SET_CAPTURE_SOURCE = 0xD8
    GET_CAPTURE_SOURCE = 0xD9
    SET_MOTOR_MODE = 0xDC
    GET_MOTOR_MODE = 0xDD
    SET_OUTPUT_MODE = 0xE0
    SET_MOTION_COMPLETE_MODE = 0xEB
    GET_MOTION_COMPLETE_MODE = 0xEC
    SET_AXIS_OUT_SOURCE = 0xED
    GET_AXIS_OUT_SOURCE = 0xEE
    READ_ANALOG = 0xEF
    ADJUST_ACTUAL_POSITION = 0xF5


class Words(NamedTuple):
    """Data words after the command word (tx) and in an OK reply (rx)."""

    tx: int
    rx: int


WORDS: dict[Op, Words] = {
    Op.NO_OPERATION: Words(0, 0),
    Op.SET_MOTOR_LIMIT: Words(1, 0),
    Op.GET_MOTOR_LIMIT: Words(0, 1),
    Op.SET_MOTOR_BIAS: Words(1, 0),
    Op.SET_POSITION: Words(2, 0),
    Op.SET_VELOCITY: Words(2, 0),
    Op.SET_JERK: Words(2, 0),
    Op.SET_GEAR_RATIO: Words(2, 0),
    Op.UPDATE: Words(0, 0),
    Op.GET_COMMANDED_POSITION: Words(0, 2),
    Op.GET_COMMANDED_VELOCITY: Words(0, 2),
    Op.SET_KP: Words(1, 0),
    Op.SET_KI: Words(1, 0),
    Op.SET_KD: Words(1, 0),
    Op.SET_KVFF: Words(1, 0),
    Op.GET_MOTOR_BIAS: Words(0, 1),
    Op.SET_INTERRUPT_MASK: Words(1, 0),
    Op.GET_EVENT_STATUS: Words(0, 1),
    Op.RESET_EVENT_STATUS: Words(1, 0),
    Op.GET_CAPTURE_VALUE: Words(0, 2),
    Op.GET_ACTUAL_POSITION: Words(0, 2),
    Op.SET_SAMPLE_TIME: Words(1, 0),
    Op.RESET: Words(0, 0),
    Op.GET_CURRENT_MOTOR_COMMAND: Words(0, 1),
    Op.GET_TIME: Words(0, 2),
    Op.CLEAR_POSITION_ERROR: Words(0, 0),
    Op.GET_POSITION: Words(0, 2),
    Op.GET_VELOCITY: Words(0, 2),
    Op.GET_ACCELERATION: Words(0, 2),
    Op.SET_ACTUAL_POSITION: Words(2, 0),
    Op.GET_KP: Words(0, 1),
    Op.GET_KI: Words(0, 1),
    Op.GET_KD: Words(0, 1),
    Op.GET_KVFF: Words(0, 1),
    Op.GET_INTERRUPT_MASK: Words(0, 1),
    Op.GET_JERK: Words(0, 2),
    Op.GET_GEAR_RATIO: Words(0, 2),
    Op.MULTI_UPDATE: Words(1, 0),
    Op.GET_SAMPLE_TIME: Words(0, 1),
    Op.GET_MOTOR_COMMAND: Words(0, 1),
    Op.SET_START_VELOCITY: Words(2, 0),
    Op.GET_START_VELOCITY: Words(0, 2),
    Op.GET_OUTPUT_MODE: Words(0, 1),
    Op.GET_VERSION: Words(0, 2),
    Op.SET_MOTOR_COMMAND: Words(1, 0),
    Op.SET_LIMIT_SWITCH_MODE: Words(1, 0),
    Op.GET_LIMIT_SWITCH_MODE: Words(0, 1),
    Op.WRITE_IO: Words(2, 0),
    Op.READ_IO: Words(1, 1),
    Op.SET_AXIS_MODE: Words(1, 0),
    Op.GET_AXIS_MODE: Words(0, 1),
    Op.SET_SERIAL_PORT_MODE: Words(1, 0),
    Op.GET_SERIAL_PORT_MODE: Words(0, 1),
    Op.SET_ENCODER_MODULUS: Words(1, 0),
    Op.GET_ENCODER_MODULUS: Words(0, 1),
    Op.SET_ACCELERATION: Words(2, 0),
    Op.SET_DECELERATION: Words(2, 0),
    Op.GET_DECELERATION: Words(0, 2),
    Op.SET_KAFF: Words(1, 0),
    Op.GET_KAFF: Words(0, 1),
    Op.SET_INTEGRATION_LIMIT: Words(2, 0),
    Op.GET_INTEGRATION_LIMIT: Words(0, 2),
    Op.SET_POSITION_ERROR_LIMIT: Words(2, 0),
    Op.GET_POSITION_ERROR_LIMIT: Words(0, 2),
    Op.GET_POSITION_ERROR: Words(0, 2),
    Op.GET_INTEGRAL: Words(0, 2),
    Op.GET_DERIVATIVE: Words(0, 1),
    Op.SET_DERIVATIVE_TIME: Words(1, 0),
    Op.GET_DERIVATIVE_TIME: Words(0, 1),
    Op.SET_KOUT: Words(1, 0),
    Op.GET_KOUT: Words(0, 1),
    Op.SET_PROFILE_MODE: Words(1, 0),
    Op.GET_PROFILE_MODE: Words(0, 1),
    Op.SET_SIGNAL_SENSE: Words(1, 0),
    Op.GET_SIGNAL_SENSE: Words(0, 1),
    Op.GET_SIGNAL_STATUS: Words(0, 1),
    Op.GET_HOST_IO_ERROR: Words(0, 1),
    Op.GET_ACTIVITY_STATUS: Words(0, 1),
    Op.GET_COMMANDED_ACCELERATION: Words(0, 2),
    Op.CLEAR_INTERRUPT: Words(0, 0),
    Op.GET_ACTUAL_VELOCITY: Words(0, 2),
    Op.SET_BUFFER_START: Words(3, 0),
    Op.GET_BUFFER_START: Words(1, 2),
    Op.SET_BUFFER_LENGTH: Words(3, 0),
    Op.GET_BUFFER_LENGTH: Words(1, 2),
    Op.WRITE_BUFFER: Words(3, 0),
    Op.READ_BUFFER: Words(1, 2),
    Op.SET_STOP_MODE: Words(1, 0),
    Op.GET_STOP_MODE: Words(0, 1),
    Op.SET_AUTO_STOP_MODE: Words(1, 0),
    Op.GET_AUTO_STOP_MODE: Words(0, 1),
    Op.SET_BREAKPOINT: Words(2, 0),
    Op.GET_BREAKPOINT: Words(1, 1),
    Op.SET_BREAKPOINT_VALUE: Words(3, 0),
    Op.GET_BREAKPOINT_VALUE: Words(1, 2),
    Op.SET_CAPTURE_SOURCE: Words(1, 0),
    Op.GET_CAPTURE_SOURCE: Words(0, 1),
    Op.SET_MOTOR_MODE: Words(1, 0),
    Op.GET_MOTOR_MODE: Words(0, 1),
    Op.SET_OUTPUT_MODE: Words(1, 0),
    Op.SET_MOTION_COMPLETE_MODE: Words(1, 0),
    Op.GET_MOTION_COMPLETE_MODE: Words(0, 1),
    Op.SET_AXIS_OUT_SOURCE: Words(1, 0),
    Op.GET_AXIS_OUT_SOURCE: Words(0, 1),
    Op.READ_ANALOG: Words(1, 1),
    Op.ADJUST_ACTUAL_POSITION: Words(2, 0),
}
"""Word counts of every opcode in :class:`Op`; an opcode missing here is invalid."""

CHIP_AXIS_OPCODES = frozenset({Op.RESET, Op.CLEAR_INTERRUPT})
"""Opcodes that act on the whole chip and must be sent with axis 0."""


class Status(IntEnum):
    """Reply status byte: 0 is OK, anything else a chip error (answered as a 2-byte reply)."""

    OK = 0x00
    CHIPSET_RESET = 0x01
    INVALID_INSTRUCTION = 0x02
    INVALID_AXIS = 0x03
    INVALID_PARAMETER = 0x04
    TRACE_RUNNING = 0x05
    BAD_FLASH_FILE = 0x06
    BLOCK_OUT_OF_BOUNDS = 0x07
    TRACE_BUFFER_ZERO = 0x08
    BAD_CHECKSUM = 0x09
    NOT_PRIMARY_PORT = 0x0A
    INVALID_NEGATIVE_VALUE = 0x0B
    INVALID_PARAMETER_CHANGE = 0x0C
    LIMIT_EVENT_PENDING = 0x0D
    INVALID_MOVE_INTO_LIMIT = 0x0E


RESYNC_STATUSES = frozenset({Status.CHIPSET_RESET, Status.INVALID_INSTRUCTION, Status.INVALID_AXIS, Status.BAD_CHECKSUM})
"""After these statuses the link may be out of step (the chip answered a header early): resync first."""


class Event(IntFlag):
    """Event status register (GetEventStatus 0x31); bits latch until ResetEventStatus clears them."""

    MOTION_COMPLETE = 0x0001
    WRAP_AROUND = 0x0002
    BREAKPOINT_1 = 0x0004
    CAPTURE = 0x0008
    MOTION_ERROR = 0x0010
    POSITIVE_LIMIT = 0x0020
    NEGATIVE_LIMIT = 0x0040
    INSTRUCTION_ERROR = 0x0080
    COMMUTATION_ERROR = 0x0800
    BREAKPOINT_2 = 0x4000


MOVE_DONE_EVENTS = Event.MOTION_COMPLETE | Event.MOTION_ERROR | Event.POSITIVE_LIMIT | Event.NEGATIVE_LIMIT
"""A move has ended when any of these is set (0x0071)."""


class Signal(IntFlag):
    """Signal status (0xA4) and signal sense (0xA2/0xA3) bits."""

    ENCODER_A = 0x0001
    ENCODER_B = 0x0002
    INDEX = 0x0004
    HOME = 0x0008
    POSITIVE_LIMIT = 0x0010
    NEGATIVE_LIMIT = 0x0020
    AXIS_IN = 0x0040
    AXIS_OUT = 0x0400
    MOTOR_DIRECTION = 0x1000


class Activity(IntFlag):
    """Activity status bits (0xA6) pfd reads."""

    AT_MAX_VELOCITY = 0x0002
    MOTOR_ON = 0x0100
    IN_MOTION = 0x0400


class ProfileMode(IntEnum):
    TRAPEZOIDAL = 0
    VELOCITY = 1
    S_CURVE = 2


class BreakpointTrigger(IntEnum):
    DISABLED = 0
    EVENT_STATUS = 8


class BreakpointAction(IntEnum):
    NONE = 0
    UPDATE = 1
    ABRUPT_STOP = 2
    SMOOTH_STOP = 3
    MOTOR_OFF = 4


USER_IO_ADDRESS = 0
"""ReadIO/WriteIO address of the TRACLabs user-I/O register."""
USER_IO_ESTOP_CLEAR = 0x0010
"""User-I/O bit that reads 1 while the E-stop is *not* engaged."""
USER_IO_BRUSHLESS = 0x0002

BAUD_CODES: dict[int, int] = {1200: 0, 2400: 1, 9600: 2, 19200: 3, 57600: 4, 115200: 5, 250000: 6, 416667: 7}
"""Navigator serial-port-mode baud codes (bits 0-3 of the mode word)."""
BAUD_BY_CODE: dict[int, int] = {code: baud for baud, code in BAUD_CODES.items()}
TWO_STOP_BIT_BAUDS = frozenset({57600, 115200})
"""Rates at which a Navigator's host uses two stop bits."""
POWER_ON_SERIAL_MODE = 0x0002
"""9600 baud, 8N1, point-to-point, address 0."""

NAVIGATOR_FAMILY = 2
"""Chip family in bits 12-15 of GetVersion's first word."""
