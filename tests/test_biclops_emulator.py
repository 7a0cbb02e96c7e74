"""The Biclops emulator against the spec: wire vectors, framing and resync, axis dynamics and mechanics,
homing physics, fault hooks, and the pseudo-terminal server.

Bytes are written here by hand (hex from the spec, or the 5-line `command` builder below, itself pinned to
the spec's vectors), never with a pfd codec, so the emulator and the driver's codec meet only on the wire.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Iterator

import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from pfd.sim_drivers.biclops_emulator import (
    BiclopsEmulatorCore,
    BiclopsEmulatorOptions,
    InProcessBiclopsEmulator,
    PtyBiclopsEmulator,
)
from pfd.sim_drivers.virtual_clock import VirtualClock

T = 205e-6
COUNTS = 12000
PAN, TILT = 0, 1

# opcodes used by the hand-written host below
SET_POSITION, SET_VELOCITY, SET_ACCELERATION, UPDATE = 0x10, 0x11, 0x90, 0x1A
GET_EVENT, RESET_EVENT, GET_CAPTURE, GET_ACTUAL = 0x31, 0x34, 0x36, 0x37
GET_COMMANDED_POS, GET_COMMANDED_VEL, GET_POSITION_ERROR = 0x1D, 0x1E, 0x99
SET_ACTUAL, ADJUST_ACTUAL, SET_ERROR_LIMIT, SET_PROFILE_MODE = 0x4D, 0xF5, 0x97, 0xA0
SET_SENSE, GET_SENSE, GET_SIGNAL, SET_AXIS_MODE = 0xA2, 0xA3, 0xA4, 0x87
SET_MOTOR_MODE, GET_MOTOR_MODE, SET_AUTO_STOP, SET_CAPTURE_SOURCE = 0xDC, 0xDD, 0xD2, 0xD8
SET_BREAKPOINT, GET_BREAKPOINT, SET_BREAKPOINT_VALUE = 0xD4, 0xD5, 0xD6
READ_IO, RESET, GET_HOST_IO_ERROR, GET_VERSION = 0x83, 0x39, 0xA5, 0x8F

def h(text: str) -> bytes:
    return bytes.fromhex(text)


def command(axis: int, opcode: int, *words: int) -> bytes:
    """A point-to-point command: address 0, checksum, axis, opcode, data words MSB first."""
    packet = bytearray((0, 0, axis, opcode))
    for w in words:
        packet += (w & 0xFFFF).to_bytes(2, "big")
    packet[1] = -sum(packet) & 0xFF
    return bytes(packet)


def dword(value: int) -> tuple[int, int]:
    return (value >> 16) & 0xFFFF, value & 0xFFFF


def s32(hi: int, lo: int) -> int:
    v = hi << 16 | lo
    return v - (1 << 32) if v & 0x80000000 else v


class Host:
    """The smallest host that talks to a core: one transaction at a time, statuses checked."""

    def __init__(self, core: BiclopsEmulatorCore) -> None:
        self.core = core

    def tx(self, axis: int, opcode: int, *words: int, rx: int = 0) -> list[int]:
        reply = self.core.feed(command(axis, opcode, *words))
        assert len(reply) == 2 + 2 * rx and reply[0] == 0 and sum(reply) % 256 == 0, (hex(opcode), reply.hex(" "))
        return [reply[i] << 8 | reply[i + 1] for i in range(2, len(reply), 2)]

    def word(self, axis: int, opcode: int) -> int:
        return self.tx(axis, opcode, rx=1)[0]

    def long(self, axis: int, opcode: int) -> int:
        return s32(*self.tx(axis, opcode, rx=2))

    def enable(self, axis: int, error_limit: int = 100_000) -> None:
        self.tx(axis, SET_SENSE, self.word(axis, GET_SENSE) | 0x0400)
        self.tx(axis, SET_AXIS_MODE, 1)
        self.tx(axis, SET_ERROR_LIMIT, *dword(error_limit))
        self.tx(axis, UPDATE)
        self.tx(axis, SET_MOTOR_MODE, 1)

    def load(self, axis: int, target: int, velocity: int, acceleration: int) -> None:
        self.tx(axis, SET_VELOCITY, *dword(velocity))
        self.tx(axis, SET_ACCELERATION, *dword(acceleration))
        self.tx(axis, SET_POSITION, *dword(target))

    def move(self, axis: int, target: int, velocity: int, acceleration: int) -> None:
        self.load(axis, target, velocity, acceleration)
        self.tx(axis, UPDATE)

    def wait(self, axis: int, mask: int, timeout: float = 60.0, poll: float = 0.1) -> int:
        end = self.core.t + timeout
        while self.core.t < end:
            event = self.word(axis, GET_EVENT)
            if event & mask:
                return event
            self.core.advance(poll)
        raise AssertionError(f"event {mask:#06x} never came on axis {axis}")


def vel_word(deg_s: float, counts: int = COUNTS, t: float = T) -> int:
    return max(1, int(deg_s / 360 * counts * t * 65536))


def acc_word(deg_s2: float, counts: int = COUNTS, t: float = T) -> int:
    return max(2, int(deg_s2 / 360 * counts * t * t * 65536))


def counts_of(core: BiclopsEmulatorCore, axis: int) -> float:
    """Mechanical position of an axis in counts."""
    return core.axis_angle(axis) / math.tau * COUNTS


# --- the protocol's byte vectors ------------------------------------------------------------------------

SET_VECTORS = [
    "00 DD 01 10 FF FF FC 18",  # SetPosition axis 1, -1000
    "00 69 00 10 00 00 17 70",  # SetPosition axis 0, 6000
    "00 C4 00 11 00 01 06 24",  # SetVelocity 67108
    "00 55 00 90 00 00 00 1B",  # SetAcceleration 27
    "00 60 00 A0 00 00",  # SetProfileMode trapezoidal
    "00 5F 00 A0 00 01",  # SetProfileMode velocity
    "00 E6 00 1A",  # Update
    "00 A2 00 5B 00 03",  # MultiUpdate 0x0003
    "00 3F 00 34 FF 8E",  # ResetEventStatus 0xFF8E
    "00 22 01 DC 00 01",  # SetMotorMode axis 1 on
    "00 B3 00 4D 00 00 00 00",  # SetActualPosition 0
    "00 1F 00 C0 00 1E 00 01 00 02",  # SetBufferStart(30, 0x00010002)
    "00 1A 00 D6 00 00 00 08 00 08",  # SetBreakpointValue(0, 0x00080008)
    "00 F4 00 D4 00 00 08 30",  # SetBreakpoint(0, axis 0, smooth stop, event status)
    "00 F2 01 D4 00 00 08 31",  # SetBreakpoint(0, axis 1, smooth stop, event status)
]


def test_spec_vectors_are_zero_sum_and_the_test_builder_reproduces_them() -> None:
    for vector in [*SET_VECTORS, "00 71 00 8F", "00 9F 00 61", "00 C9 00 37", "00 C8 01 37", "00 74 00 8C"]:
        assert sum(h(vector)) % 256 == 0
    assert command(1, SET_POSITION, *dword(-1000)) == h("00 DD 01 10 FF FF FC 18")
    assert command(0, 0xD4, 0, 0x0830) == h("00 F4 00 D4 00 00 08 30")


@pytest.mark.parametrize(
    ("options", "vector", "reply"),
    [
        ({}, "00 00 00 00", "00 00"),
        ({}, "00 71 00 8F", "00 9C 21 20 00 23"),
        ({"software_version": 0}, "00 71 00 8F", "00 BF 21 20 00 00"),
        ({}, "00 9F 00 61", "00 33 00 CD"),
        ({"sample_time": 204}, "00 9F 00 61", "00 34 00 CC"),
        ({}, "00 74 00 8C", "00 FE 00 02"),
        ({}, "00 FE 00 02", "02 FE"),  # opcode 0x02 is a Magellan opcode: invalid instruction
        ({}, "00 6F 02 8F", "03 FD"),  # GetVersion on axis 2
        ({}, "00 C7 01 39", "03 FD"),  # Reset must be sent on axis 0
        ({}, "00 70 00 8F", "09 F7"),  # GetVersion with a wrong checksum
    ],
)
def test_spec_vector_replies(options: dict, vector: str, reply: str) -> None:
    assert BiclopsEmulatorCore(BiclopsEmulatorOptions(**options)).feed(h(vector)) == h(reply)


@pytest.mark.parametrize("vector", SET_VECTORS)
def test_set_commands_answer_ok(vector: str) -> None:
    assert BiclopsEmulatorCore().feed(h(vector)) == h("00 00")


def test_get_returns_the_buffered_value_written() -> None:
    core = BiclopsEmulatorCore()
    core.feed(h("00 DD 01 10 FF FF FC 18"))
    assert core.feed(command(1, 0x4A)) == h("00 EE FF FF FC 18")  # GetPosition: the target, not the measurement
    core.feed(h("00 1A 00 D6 00 00 00 08 00 08"))
    core.feed(h("00 F4 00 D4 00 00 08 30"))
    assert core.feed(command(0, GET_BREAKPOINT, 0)) == h("00 C8 08 30")
    assert core.feed(command(0, 0xD7, 0)) == h("00 F0 00 08 00 08")  # GetBreakpointValue


@settings(max_examples=100, deadline=None)
@given(st.integers(-(2**31), 2**31 - 1), st.integers(0, 1))
def test_signed_32_bit_values_round_trip_high_word_first(value: int, axis: int) -> None:
    core = BiclopsEmulatorCore()
    assert core.feed(command(axis, SET_POSITION, *dword(value))) == h("00 00")
    reply = core.feed(command(axis, 0x4A))  # GetPosition
    assert sum(reply) % 256 == 0 and reply[0] == 0
    assert reply[2:] == (value & 0xFFFFFFFF).to_bytes(4, "big")


def test_actual_position_and_event_vectors() -> None:
    core = BiclopsEmulatorCore()
    core.set_mechanical(PAN, -1000 / COUNTS * math.tau)
    assert core.feed(h("00 C9 00 37")) == h("00 EE FF FF FC 18")
    host = Host(core)
    host.enable(TILT)
    host.move(TILT, 0, 1, 2)  # a zero-length move completes at once
    assert core.feed(h("00 CE 01 31")) == h("00 FF 00 01")


def test_chipset_reset_error_reply_and_host_io_error_after_reset() -> None:
    core = BiclopsEmulatorCore()
    core.answer_with(0x01)
    assert core.feed(h("00 71 00 8F")) == h("01 FF")
    assert core.feed(h("00 C7 00 39")) == b""  # Reset: no reply
    assert core.feed(h("00 5B 00 A5")) == h("00 FF 00 01")
    assert core.feed(h("00 5B 00 A5")) == h("00 00 00 00")


# --- framing and resync -------------------------------------------------------------------------------


def test_zero_bytes_complete_a_partial_packet_after_any_idle_gap() -> None:
    core = BiclopsEmulatorCore()
    assert core.feed(h("00 71")) == b""
    core.advance(30.0)  # no inter-byte timeout
    assert core.feed(h("00 8F")) == h("00 9C 21 20 00 23")
    assert core.feed(h("00 69 00 10 00")) == b""  # SetPosition missing 3 data bytes
    core.advance(5.0)
    replies = [core.feed(b"\x00") for _ in range(3)]
    assert replies[:2] == [b"", b""] and replies[2] == h("09 F7")
    assert [core.feed(b"\x00") for _ in range(4)] == [b"", b"", b"", h("00 00")]  # a lone 4 x 00 is a NoOp


def test_header_error_answers_at_once_and_parses_the_rest_as_new_packets() -> None:
    core = BiclopsEmulatorCore()
    assert core.feed(h("00 FF 00 01")) == h("02 FE")
    assert core.feed(h("00 00 00 00")) == h("00 00")
    assert core.counters["header_errors"] == 1 and core.counters["checksum_errors"] == 0
    assert core.log[0][1:] == (h("00 FF 00 01"), h("02 FE"), "INVALID_0x01")


_DATA_OPS = [0x06, 0x10, 0x11, 0x25, 0x34, 0x4D, 0x5B, 0x83, 0x90, 0x97, 0xA0, 0xA2, 0xC0, 0xD4, 0xD6, 0xDC, 0xF5]
_TX_WORDS = {0x10: 2, 0x11: 2, 0x4D: 2, 0x90: 2, 0x97: 2, 0xF5: 2, 0xC0: 3, 0xD4: 2, 0xD6: 3}


@settings(max_examples=150, deadline=None)
@given(
    st.sampled_from(_DATA_OPS),
    st.integers(0, 1),
    st.integers(0, 255),
    st.binary(max_size=5),
)
def test_zeros_resync_from_any_partial_packet(opcode: int, axis: int, checksum: int, data: bytes) -> None:
    """Resync: whatever partial packet the chip holds, zeros complete it, a reply comes, and a NoOp syncs."""
    core = BiclopsEmulatorCore()
    size = 2 * _TX_WORDS.get(opcode, 1)
    data = data[: size - 1]
    assert core.feed(bytes((0, checksum, axis, opcode)) + data) == b""
    zeros = 0
    reply = b""
    while not reply:
        reply = core.feed(b"\x00")
        zeros += 1
    assert zeros == size - len(data)
    assert sum(reply) % 256 == 0 and (reply[0] == 0 or len(reply) == 2)
    assert core.feed(h("00 00 00 00")) == h("00 00")


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=64))
def test_every_reply_is_zero_sum_and_errors_are_two_bytes(noise: bytes) -> None:
    core = BiclopsEmulatorCore()
    core.feed(noise)
    for _, rx, tx, _ in core.log:
        assert sum(rx) % 256 == 0 or tx in (b"", h("09 F7"), h("02 FE"), h("03 FD"))
        assert tx == b"" or sum(tx) % 256 == 0
        assert tx == b"" or tx[0] == 0 or len(tx) == 2


def test_single_bit_flips_always_fail_the_checksum() -> None:
    core = BiclopsEmulatorCore()
    for _ in range(50):
        core.flip_command_bits()
        assert core.feed(h("00 69 00 10 00 00 17 70")) == h("09 F7")
    assert core.counters["checksum_errors"] == 50
    assert Host(core).long(0, 0x4A) == 0  # none of them executed


def test_strict_address_ignores_other_addresses() -> None:
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(strict_address=True))
    other = bytearray(h("00 71 00 8F"))
    other[0], other[1] = 1, (other[1] - 1) & 0xFF
    assert core.feed(bytes(other)) == b""
    assert core.feed(h("00 71 00 8F")) == h("00 9C 21 20 00 23")
    assert BiclopsEmulatorCore().feed(bytes(other)) == h("00 9C 21 20 00 23")  # default: address ignored


# --- serial mode, reset, power-on ---------------------------------------------------------------------


def test_set_serial_port_mode_switches_at_once_and_its_reply_is_lost() -> None:
    core = BiclopsEmulatorCore()
    assert core.feed(h("00 6E 00 8B 00 07")) == b""
    assert (core.baud, core.stop_bits, core.serial_mode) == (416667, 1, 0x0007)
    assert core.log[-1][2] == b""
    assert core.feed(h("00 74 00 8C")) == h("00 F9 00 07")
    assert core.feed(command(0, 0x8B, 0x0004)) == b""
    assert (core.baud, core.stop_bits) == (57600, 2)  # a Navigator's host uses two stop bits at 57600
    assert core.feed(command(0, 0x8B, 0x0004)) == h("00 00")  # same setting: the reply gets through
    assert core.feed(command(0, 0x8B, 0xFFFF)) == h("04 FC")
    garbled = BiclopsEmulatorCore(BiclopsEmulatorOptions(on_baud_mismatch="garbage"))
    assert len(garbled.feed(h("00 6E 00 8B 00 07"))) == 2


def test_reset_restores_power_on_state_and_loses_the_zero() -> None:
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(start_angle_deg=(30.0, -10.0)))
    host = Host(core)
    host.tx(PAN, SET_CAPTURE_SOURCE, 1)
    host.tx(PAN, SET_ACTUAL, *dword(777))
    host.tx(PAN, 0x82, 0, 0x0003)  # WriteIO user IO
    core.feed(command(0, 0x8B, 0x0005))  # 115200
    core.feed(command(0, RESET))
    assert core.baud == 115200  # a Reset keeps the serial setting
    assert host.word(PAN, 0xD9) == 0  # capture source: the "homed" flag is gone
    assert host.long(PAN, GET_ACTUAL) == 0 and abs(counts_of(core, PAN) - 1000) < 1e-6
    assert host.tx(PAN, READ_IO, 0, rx=1) == [0x0010]
    assert [host.word(PAN, op) for op in (GET_MOTOR_MODE, GET_SENSE, 0xD3, 0xA1, 0x88, GET_EVENT)] == [0] * 6
    assert host.word(PAN, GET_HOST_IO_ERROR) == 1 and host.word(PAN, GET_HOST_IO_ERROR) == 0


# --- dynamics -----------------------------------------------------------------------------------------


def test_trapezoidal_move_reaches_its_target_in_the_profile_time_and_completes() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(PAN)
    host.move(PAN, 3000, 67108, 27)
    v = 67108 / 65536 / T  # counts/s from 16.16 counts/cycle
    a = 27 / 65536 / T**2
    duration = 3000 / v + v / a
    core.advance(duration / 2)
    assert host.long(PAN, GET_COMMANDED_VEL) == 67108  # cruising at the commanded 16.16 velocity
    assert host.word(PAN, GET_EVENT) == 0
    core.advance(duration / 2 - 0.001)
    assert host.word(PAN, GET_EVENT) == 0 and host.long(PAN, GET_COMMANDED_VEL) > 0
    core.advance(0.002)
    assert host.word(PAN, GET_EVENT) == 0x0001
    assert host.long(PAN, GET_ACTUAL) == 3000 and host.long(PAN, GET_COMMANDED_POS) == 3000
    assert counts_of(core, PAN) == pytest.approx(3000)


def test_velocity_words_convert_as_section_9() -> None:
    assert int(150 / 360 * 12000 * 204.8e-6 * 65536) == 67108  # the spec's worked example
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(PAN)
    host.move(PAN, 5000, 67108, 274)
    core.advance(0.5)
    counts_per_s = 67108 / (T * 65536)  # the reverse conversion, at T = 205 us (the GetSampleTime value)
    assert core.axis_rate(PAN) == pytest.approx(counts_per_s / COUNTS * math.tau, rel=1e-9)
    assert math.degrees(core.axis_rate(PAN)) == pytest.approx(150 * 204.8 / 205, rel=1e-4)


def test_nothing_moves_without_motor_amplifier_and_axis_mode() -> None:
    for skip in (SET_SENSE, SET_AXIS_MODE, SET_MOTOR_MODE):
        core = BiclopsEmulatorCore()
        host = Host(core)
        host.enable(PAN)
        host.tx(PAN, skip, 0)
        host.move(PAN, 1000, 67108, 27)
        core.advance(2.0)
        assert host.long(PAN, GET_ACTUAL) == 0 and host.word(PAN, GET_EVENT) == 0


def test_new_target_behind_the_stopping_distance_overshoots_then_reverses() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(TILT)
    host.move(TILT, 1500, 67108, 27)
    core.advance(0.4)
    here = host.long(TILT, GET_ACTUAL)
    host.move(TILT, here, 67108, 27)
    core.advance(0.05)
    assert host.long(TILT, GET_ACTUAL) > here  # still braking forward
    host.wait(TILT, 0x0001)
    assert host.long(TILT, GET_ACTUAL) == here


def test_halting_with_velocity_one_in_velocity_mode() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(PAN)
    host.tx(PAN, SET_PROFILE_MODE, 1)
    host.tx(PAN, SET_VELOCITY, *dword(-20000))  # signed in velocity mode
    host.tx(PAN, SET_ACCELERATION, *dword(50))
    host.tx(PAN, UPDATE)
    core.advance(1.0)
    assert core.axis_rate(PAN) == pytest.approx(-20000 / 65536 / T / COUNTS * math.tau)
    host.tx(PAN, SET_VELOCITY, 0, 0)
    host.tx(PAN, UPDATE)
    host.wait(PAN, 0x0001)
    assert core.axis_rate(PAN) == 0.0


def test_trapezoidal_profile_rejects_velocity_below_one_and_acceleration_below_two() -> None:
    core = BiclopsEmulatorCore()
    assert core.feed(command(0, SET_VELOCITY, 0, 0)) == h("04 FC")
    assert core.feed(command(0, SET_VELOCITY, 0xFFFF, 0xFFFF)) == h("0B F5")
    assert core.feed(command(0, SET_ACCELERATION, 0, 1)) == h("04 FC")
    assert core.feed(command(0, SET_ACCELERATION, 0, 2)) == h("00 00")


def test_hard_stop_raises_a_motion_error_and_auto_stop_turns_the_motor_off() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(TILT, error_limit=167)
    host.tx(TILT, SET_AUTO_STOP, 1)
    host.move(TILT, 3000, vel_word(100), acc_word(300))  # beyond the +60 deg stop (2000 counts)
    event = host.wait(TILT, 0x0071)
    assert event & 0x0010 and not event & 0x0001
    assert counts_of(core, TILT) == pytest.approx(2000)
    assert host.word(TILT, GET_MOTOR_MODE) == 0
    assert host.long(TILT, GET_COMMANDED_POS) == host.long(TILT, GET_ACTUAL) == 2000  # commanded tracks actual
    assert core.counters["motion_errors"] == 1


def test_without_auto_stop_the_error_keeps_growing_and_set_motor_mode_clears_it() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(TILT, error_limit=167)
    host.move(TILT, 3000, vel_word(100), acc_word(300))
    host.wait(TILT, 0x0010)
    core.advance(1.0)
    assert host.word(TILT, GET_MOTOR_MODE) == 1
    assert host.long(TILT, GET_POSITION_ERROR) > 500
    host.tx(TILT, RESET_EVENT, 0)
    core.advance(0.5)
    assert host.word(TILT, GET_EVENT) & 0x0010 == 0  # the event fires on crossing the limit, not while above
    host.tx(TILT, SET_MOTOR_MODE, 1)
    assert host.long(TILT, GET_POSITION_ERROR) == 0 and host.long(TILT, GET_ACTUAL) == 2000


def test_set_and_adjust_actual_position_move_actual_and_commanded_together() -> None:
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(start_angle_deg=(10.0, 0.0)))
    host = Host(core)
    host.enable(PAN)
    host.move(PAN, 300, 67108, 27)
    host.wait(PAN, 0x0001)
    host.tx(PAN, SET_ACTUAL, *dword(-50))
    readings = (host.long(PAN, GET_ACTUAL), host.long(PAN, GET_COMMANDED_POS), host.long(PAN, GET_POSITION_ERROR))
    assert readings == (-50, -50, 0)
    host.tx(PAN, ADJUST_ACTUAL, *dword(-25))
    assert (host.long(PAN, GET_ACTUAL), host.long(PAN, GET_POSITION_ERROR)) == (-75, 0)
    assert counts_of(core, PAN) == pytest.approx(300 + 10 / 360 * COUNTS)  # the mechanics did not move
    core.advance(1.0)
    assert host.word(PAN, GET_EVENT) & 0x0010 == 0


def test_large_advances_are_closed_form_and_agree_with_small_steps() -> None:
    def run(steps: int) -> tuple[int, float]:
        core = BiclopsEmulatorCore(BiclopsEmulatorOptions(hard_stop_deg=(None, 60.0)))
        host = Host(core)
        host.enable(PAN)
        host.move(PAN, 200_000, vel_word(170), acc_word(300))
        start = time.perf_counter()
        for _ in range(steps):
            core.advance(60.0 / steps)
        return host.long(PAN, GET_ACTUAL), time.perf_counter() - start

    coarse, coarse_wall = run(1)
    fine, _ = run(3000)
    assert coarse == fine
    assert coarse_wall < 0.05


def test_follow_lag_trails_by_velocity_times_tau_and_settles() -> None:
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(follow_lag_s=0.02))
    host = Host(core)
    host.enable(PAN)
    host.move(PAN, 5000, 67108, 274)
    core.advance(0.6)
    v = 67108 / 65536 / T
    assert host.long(PAN, GET_POSITION_ERROR) == pytest.approx(v * 0.02, abs=2)
    core.advance(2.0)
    assert host.long(PAN, GET_ACTUAL) == 5000 and host.long(PAN, GET_POSITION_ERROR) == 0


# --- capture, breakpoints, events ---------------------------------------------------------------------


def test_capture_latches_on_the_rising_sense_adjusted_edge_only_while_armed() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.tx(TILT, SET_ACTUAL, *dword(123))
    core.set_pin(TILT, "home", True)  # capture source 0 (index): no capture
    assert host.word(TILT, GET_EVENT) == 0
    core.set_pin(TILT, "home", False)
    host.tx(TILT, SET_CAPTURE_SOURCE, 1)
    core.set_pin(TILT, "home", True)
    assert host.word(TILT, GET_EVENT) == 0x0008
    assert host.long(TILT, GET_CAPTURE) == 123  # reading re-arms
    host.tx(TILT, RESET_EVENT, 0)
    core.set_pin(TILT, "home", False)  # a falling edge never captures
    assert host.word(TILT, GET_EVENT) == 0
    host.tx(TILT, SET_SENSE, 0x0008)  # inverted: the raw level now reads active, a rising edge of the status
    assert host.word(TILT, GET_EVENT) == 0x0008
    host.tx(TILT, RESET_EVENT, 0)
    host.tx(TILT, SET_SENSE, 0)
    core.set_pin(TILT, "home", True)  # not re-armed since the last capture
    assert host.word(TILT, GET_EVENT) == 0


def test_capture_of_a_moving_axis_latches_the_sensor_edge() -> None:
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(start_angle_deg=(90.0, 0.0)))
    host = Host(core)
    host.tx(PAN, SET_SENSE, 0x0008)  # pan's sensor is active low
    assert host.word(PAN, GET_SIGNAL) & 0x0008 == 0
    host.enable(PAN)
    host.tx(PAN, SET_CAPTURE_SOURCE, 1)
    host.tx(PAN, GET_CAPTURE, rx=2)
    host.move(PAN, -6000, vel_word(50), acc_word(10))
    host.wait(PAN, 0x0008)
    assert host.long(PAN, GET_CAPTURE) == -3000 + 25  # entering the 50-count window from above
    assert core.counters["captures"] == 1


def test_event_status_breakpoint_performs_a_smooth_stop_and_disables_itself() -> None:
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(start_angle_deg=(0.0, 40.0)))
    host = Host(core)
    host.enable(TILT)
    host.tx(TILT, SET_CAPTURE_SOURCE, 1)
    host.tx(TILT, GET_CAPTURE, rx=2)
    core.feed(command(TILT, SET_BREAKPOINT_VALUE, 0, *dword(0x00080008)))
    assert core.feed(h("00 F2 01 D4 00 00 08 31")) == h("00 00")
    v, a = vel_word(15), acc_word(20)
    host.move(TILT, -4000, v, a)
    event = host.wait(TILT, 0x0008, poll=0.5)
    assert event & 0x0004  # breakpoint 1 reached
    host.wait(TILT, 0x0001)
    capture = host.long(TILT, GET_CAPTURE)
    assert capture == round(-40 / 360 * COUNTS + 430)
    speed, decel = v / 65536 / T, a / 65536 / T**2
    assert host.long(TILT, GET_ACTUAL) == pytest.approx(capture - speed**2 / (2 * decel), abs=2)
    assert host.tx(TILT, GET_BREAKPOINT, 0, rx=1) == [0]


def test_position_breakpoint_stops_the_axis_where_it_passes_the_value() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(PAN)
    host.tx(PAN, SET_BREAKPOINT_VALUE, 1, *dword(1000))
    host.tx(PAN, SET_BREAKPOINT, 1, 0x0320)  # breakpoint 2: actual >= value, abrupt stop, on axis 0
    host.move(PAN, 3000, 67108, 274)
    assert host.wait(PAN, 0x0001, poll=0.05) == 0x4001  # breakpoint 2 reached, then motion complete
    assert host.long(PAN, GET_ACTUAL) == 1000
    assert host.tx(PAN, GET_BREAKPOINT, 1, rx=1) == [0]


def test_event_bits_latch_and_reset_event_status_clears_the_zero_bits() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(PAN)
    host.tx(PAN, SET_CAPTURE_SOURCE, 1)
    core.set_pin(PAN, "home", True)
    host.move(PAN, 100, 67108, 27)
    host.wait(PAN, 0x0001)
    host.move(PAN, 500, 67108, 27)
    core.advance(0.1)
    assert host.word(PAN, GET_EVENT) == 0x0009  # still latched while moving again
    host.tx(PAN, RESET_EVENT, 0xFFFE)
    assert host.word(PAN, GET_EVENT) == 0x0008
    host.wait(PAN, 0x0001)
    host.tx(PAN, RESET_EVENT, 0xFF8E)  # the reference's reset of 0x0071
    assert host.word(PAN, GET_EVENT) == 0x0008
    host.tx(PAN, RESET_EVENT, 0)
    assert host.word(PAN, GET_EVENT) == 0


# --- homing physics (the two-edge centre search as the reference host runs it) ----------------------------


def premove(host: Host, axis: int) -> None:
    event = host.word(axis, GET_EVENT)
    if event:
        host.tx(axis, RESET_EVENT, 0)
        if event & 0x0010:
            host.tx(axis, SET_MOTOR_MODE, 1)


def profiled_move(host: Host, axis: int, target: int, v: int, a: int, capture: bool = False) -> int:
    premove(host, axis)
    if capture:
        host.tx(axis, SET_BREAKPOINT_VALUE, 0, *dword(0x00080008))
        host.tx(axis, SET_BREAKPOINT, 0, 0x0830 | axis)
    host.move(axis, target, v, a)
    event = host.wait(axis, 0x0079 if capture else 0x0071, poll=0.25)
    if capture:
        host.tx(axis, SET_BREAKPOINT, 0, 0)
    return event


def find_home_center(host: Host, axis: int, width: int, window: int, v: int, a: int) -> None:
    host.tx(axis, SET_CAPTURE_SOURCE, 0)
    if host.long(axis, GET_ACTUAL):
        host.tx(axis, SET_ACTUAL, 0, 0)
    host.tx(axis, SET_SENSE, host.word(axis, GET_SENSE) | 0x0400)
    host.tx(axis, SET_PROFILE_MODE, 0)
    host.tx(axis, SET_MOTOR_MODE, 1)
    host.tx(axis, SET_CAPTURE_SOURCE, 1)

    def asserted() -> bool:
        return bool(host.word(axis, GET_SIGNAL) & 0x0008)

    start = host.long(axis, GET_ACTUAL)
    low, high = (start - width, start + width) if asserted() else (-window, window)
    direction, edges = -1, []
    for _ in range(2):
        if asserted():
            profiled_move(host, axis, high if direction < 0 else low, v, a)
        for _attempt in range(2):
            host.tx(axis, GET_CAPTURE, rx=2)
            if profiled_move(host, axis, low if direction < 0 else high, v, a, capture=True) & 0x0008:
                edges.append(host.long(axis, GET_CAPTURE))
                break
            direction = -direction
        else:
            raise AssertionError("no home edge")
        direction = -direction
    assert abs(edges[0] - edges[1]) > width / 2
    host.tx(axis, ADJUST_ACTUAL, *dword(-int(sum(edges) / 2)))
    host.tx(axis, SET_AUTO_STOP, 1)
    profiled_move(host, axis, 0, vel_word(150), acc_word(300))


def configure(host: Host) -> None:
    """The reference initialisation, minus the parts that do not touch the axis state."""
    for axis, home_sense in ((PAN, 0x0008), (TILT, 0)):
        host.tx(axis, RESET_EVENT, 0xFF8E)
        host.tx(axis, 0xED, axis)
        host.tx(axis, SET_MOTOR_MODE, 0)
        host.tx(axis, SET_SENSE, host.word(axis, GET_SENSE) & ~0x0400 & 0xFFFF)
        host.tx(axis, SET_SENSE, host.word(axis, GET_SENSE) & ~0x1038 & 0xFFFF | home_sense)
        host.tx(axis, RESET_EVENT, 0)
        host.tx(axis, SET_AXIS_MODE, 1)


@pytest.mark.parametrize("seed", range(6))
def test_homing_converges_to_mechanical_zero_from_random_starts(seed: int) -> None:
    rng = random.Random(seed)
    tilt_start = rng.uniform(-12.0, 12.0) if seed % 2 else rng.uniform(-58.0, 58.0)  # odd seeds: on the sensor
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(start_angle_deg=(rng.uniform(-178.0, 178.0), tilt_start)))
    host = Host(core)
    configure(host)
    host.tx(TILT, SET_ERROR_LIMIT, *dword(167))
    host.tx(TILT, UPDATE)
    find_home_center(host, TILT, 860, 4000, vel_word(15), acc_word(20))
    host.tx(PAN, SET_ERROR_LIMIT, *dword(333))
    host.tx(PAN, UPDATE)
    find_home_center(host, PAN, 50, 12000, vel_word(50), acc_word(10))
    for axis in (PAN, TILT):
        assert host.long(axis, GET_ACTUAL) == 0
        assert abs(counts_of(core, axis)) <= 1.0


def test_tilt_starting_on_its_sensor_reaches_the_window_end_and_hard_stop_errors_are_recovered() -> None:
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(start_angle_deg=(0.0, -50.0)))
    host = Host(core)
    configure(host)
    host.tx(TILT, SET_ERROR_LIMIT, *dword(167))
    host.tx(TILT, UPDATE)
    find_home_center(host, TILT, 860, 4000, vel_word(15), acc_word(20))
    assert core.counters["motion_errors"] >= 1  # the first search ran into the -60 deg stop
    assert abs(counts_of(core, TILT)) <= 1.0


# --- fault hooks --------------------------------------------------------------------------------------

VERSION, VERSION_REPLY = h("00 71 00 8F"), h("00 9C 21 20 00 23")


def test_drop_replies_by_count_and_opcode() -> None:
    core = BiclopsEmulatorCore()
    core.drop_replies(2, opcode=GET_VERSION)
    assert core.feed(h("00 00 00 00")) == h("00 00")
    assert [core.feed(VERSION) for _ in range(3)] == [b"", b"", VERSION_REPLY]
    assert core.counters["replies_dropped"] == 2


def test_delayed_reply_comes_later() -> None:
    core = BiclopsEmulatorCore()
    core.delay_replies(0.3)
    assert core.feed(VERSION) == b""
    core.advance(0.2)
    assert core.feed(b"") == b""
    core.advance(0.1)
    assert core.feed(b"") == VERSION_REPLY


def test_truncated_and_corrupted_replies() -> None:
    core = BiclopsEmulatorCore()
    core.truncate_replies()
    short = core.feed(VERSION)
    assert 1 <= len(short) < 6 and VERSION_REPLY.startswith(short)
    for where in ("checksum", "data"):
        core.corrupt_replies(where=where)
        bad = core.feed(VERSION)
        assert len(bad) == 6 and sum(bad) % 256 != 0
        assert (bad[1] != VERSION_REPLY[1]) == (where == "checksum")
    assert core.feed(VERSION) == VERSION_REPLY


def test_answer_with_a_status_does_not_execute() -> None:
    core = BiclopsEmulatorCore()
    core.answer_with(0x0E, opcode=SET_POSITION)
    assert core.feed(h("00 69 00 10 00 00 17 70")) == h("0E F2")
    assert core.feed(h("00 00 00 00")) == h("00 00")
    assert Host(core).long(0, 0x4A) == 0


def test_power_glitch_resets_the_chip_the_line_and_the_zero() -> None:
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(power_on_baud=57600))
    host = Host(core)
    host.enable(PAN)
    host.move(PAN, 1000, 67108, 27)
    host.wait(PAN, 0x0001)
    host.tx(PAN, SET_CAPTURE_SOURCE, 1)
    core.feed(h("00 6E 00 8B 00 07"))
    core.feed(h("00 71"))  # half a command on the line
    core.power_glitch()
    assert (core.baud, core.stop_bits) == (57600, 2)
    assert core.feed(VERSION) == VERSION_REPLY  # the partial packet went with the power
    assert host.long(PAN, GET_ACTUAL) == 0 and counts_of(core, PAN) == pytest.approx(1000)
    assert host.word(PAN, 0xD9) == 0 and host.word(PAN, GET_MOTOR_MODE) == 0
    assert host.word(PAN, GET_HOST_IO_ERROR) == 1


def test_stray_bytes_precede_the_next_reply() -> None:
    core = BiclopsEmulatorCore()
    core.stray_bytes(h("55 AA"))
    assert core.feed(VERSION) == h("55 AA") + VERSION_REPLY
    assert core.feed(VERSION) == VERSION_REPLY


def test_stall_makes_a_motion_error() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(PAN, error_limit=333)
    host.tx(PAN, SET_AUTO_STOP, 1)
    host.move(PAN, 3000, 67108, 274)
    core.advance(0.3)
    core.stall(PAN)
    stuck = counts_of(core, PAN)
    assert host.wait(PAN, 0x0071) & 0x0010
    assert counts_of(core, PAN) == pytest.approx(stuck)
    assert host.word(PAN, GET_MOTOR_MODE) == 0


@pytest.mark.parametrize("mode", ["missing", "stuck"])
def test_home_sensor_faults_give_no_capture(mode: str) -> None:
    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(start_angle_deg=(0.0, 30.0)))
    host = Host(core)
    core.home_sensor_fault(TILT, mode)
    host.enable(TILT)
    host.tx(TILT, SET_CAPTURE_SOURCE, 1)
    host.tx(TILT, GET_CAPTURE, rx=2)
    host.move(TILT, -1800, vel_word(15), acc_word(20))
    assert host.wait(TILT, 0x0079) == 0x0001
    assert bool(host.word(TILT, GET_SIGNAL) & 0x0008) == (mode == "stuck")
    core.home_sensor_fault(TILT, None)
    assert host.word(TILT, GET_SIGNAL) & 0x0008 == 0


def test_estop_clears_the_user_io_bit_and_cuts_the_amplifiers() -> None:
    core = BiclopsEmulatorCore()
    host = Host(core)
    host.enable(PAN, error_limit=333)
    core.estop()
    assert host.tx(PAN, READ_IO, 0, rx=1) == [0x0000]
    host.move(PAN, 3000, 67108, 274)
    assert host.wait(PAN, 0x0010) & 0x0010  # the chip does not know: its trajectory runs, the axis does not
    assert counts_of(core, PAN) == 0.0
    core.estop(False)
    assert host.tx(PAN, READ_IO, 0, rx=1) == [0x0010]


def test_silence_answers_nothing_for_a_while() -> None:
    core = BiclopsEmulatorCore()
    core.silence(1.0)
    assert core.feed(VERSION) == b""
    core.advance(1.0)
    assert core.feed(VERSION) == VERSION_REPLY
    assert core.counters["dropped_bytes"] == 4


def test_reply_loss_is_deterministic_for_a_seed() -> None:
    def run(seed: int) -> list[bytes]:
        core = BiclopsEmulatorCore(BiclopsEmulatorOptions(seed=seed))
        core.reply_loss = 0.5
        return [core.feed(VERSION) for _ in range(40)]

    first = run(7)
    assert first == run(7) and first != run(8)
    assert 5 < first.count(b"") < 35


def test_dump_state_shows_chip_and_axes() -> None:
    core = BiclopsEmulatorCore()
    core.feed(h("00 DD 01 10 FF FF FC 18"))
    state = core.dump_state()
    assert state["serial_mode"] == 2 and state["baud"] == 9600
    assert state["axes"][1]["buffered"]["position"] == -1000
    assert state["axes"][0]["signal_status"] & 0x0030 == 0x0030  # no limit sensors: the inputs read high


# --- the servers: an in-process port on a virtual clock, and a pseudo-terminal in real time ----------------


def transact(port: serial.SerialBase, data: bytes, n: int) -> bytes:
    port.reset_input_buffer()
    port.write(data)
    return port.read(n)


class Served:
    """A core served one way or the other, with the clock its host's waits run on."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.emu: InProcessBiclopsEmulator | PtyBiclopsEmulator | None = None
        self.clock: Callable[[], float] = time.monotonic
        self.sleep: Callable[[float], None] = time.sleep

    def __call__(self, core: BiclopsEmulatorCore | None = None) -> InProcessBiclopsEmulator | PtyBiclopsEmulator:
        if self.kind == "pty":
            self.emu = PtyBiclopsEmulator(core)
            self.emu.start()
        else:
            clock = VirtualClock()
            self.emu = InProcessBiclopsEmulator(core, clock=clock)
            self.clock, self.sleep = clock, clock.sleep
        return self.emu

    def open(self, baud: int, timeout: float = 0.15) -> serial.SerialBase:
        assert self.emu is not None
        return serial.serial_for_url(self.emu.port, baudrate=baud, timeout=timeout)


@pytest.fixture(params=["in-process", pytest.param("pty", marks=pytest.mark.realtime)])
def served(request: pytest.FixtureRequest) -> Iterator[Served]:
    line = Served(request.param)
    yield line
    if line.emu is not None:
        line.emu.stop()


def test_serves_version_and_switches_baud(served: Served) -> None:
    emu = served()
    with served.open(9600) as port:
        assert transact(port, VERSION, 6) == VERSION_REPLY
        assert transact(port, h("00 6E 00 8B 00 07"), 2) == b""
        assert transact(port, VERSION, 6) == b""  # the old rate gets nothing through
        port.baudrate = 416667
        assert transact(port, h("00 00 00 00"), 2) == h("00 00")
        assert transact(port, VERSION, 6) == VERSION_REPLY
    with emu.lock:
        assert emu.core.counters["dropped_bytes"] == 4


def test_needs_the_right_stop_bits_and_can_refuse_nonstandard_rates(served: Served) -> None:
    served(BiclopsEmulatorCore(BiclopsEmulatorOptions(power_on_baud=57600, refuse_nonstandard_baud=True)))
    with served.open(57600) as port:
        assert transact(port, VERSION, 6) == b""  # one stop bit: framing errors
        port.stopbits = serial.STOPBITS_TWO
        assert transact(port, VERSION, 6) == VERSION_REPLY
        port.write(command(0, 0x8B, 0x0007))
        served.sleep(0.02)
        port.stopbits, port.baudrate = serial.STOPBITS_ONE, 416667
        assert transact(port, VERSION, 6) == b""  # the adapter cannot make 416667


def test_answers_a_host_at_the_wrong_rate_with_garbage_when_asked(served: Served) -> None:
    served(BiclopsEmulatorCore(BiclopsEmulatorOptions(on_baud_mismatch="garbage")))
    with served.open(19200) as port:
        noise = transact(port, h("00 00 00 00"), 2)
        assert noise and noise != h("00 00")
        port.baudrate = 9600
        assert transact(port, h("00 00 00 00"), 2) == h("00 00")


def test_honours_reply_latency_and_advances_with_the_clock(served: Served) -> None:
    emu = served(BiclopsEmulatorCore(BiclopsEmulatorOptions(reply_latency_s=0.03)))
    with served.open(9600, timeout=0.2) as port:
        start = served.clock()
        assert transact(port, VERSION, 6) == VERSION_REPLY
        waited = served.clock() - start
        assert waited >= 0.03 and (served.kind == "pty" or waited == pytest.approx(0.03))
        served.sleep(0.1)
    with emu.lock:
        assert emu.core.t >= 0.1 and (served.kind == "pty" or emu.core.t == pytest.approx(0.13))


def test_unplug_and_replug_keep_the_unit_state(served: Served) -> None:
    emu = served()
    port = served.open(9600)
    port.write(h("00 DD 01 10 FF FF FC 18"))
    assert port.read(2) == h("00 00")
    emu.unplug()
    with pytest.raises(serial.SerialException):
        port.read(2)
        port.write(VERSION)
        port.read(2)
    port.close()
    emu.replug()
    with served.open(9600) as port:
        assert transact(port, command(1, 0x4A), 6) == h("00 EE FF FF FC 18")
