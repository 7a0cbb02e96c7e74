"""The serial link to a Biclops' PMD chip: one transaction at a time, resync and retry.

Flush input, write, read the 2-byte head, then the data of an OK reply. A lost or corrupt reply is
retried after a resynchronisation (zero bytes complete whatever partial command the chip holds), but a
command with side effects is never replayed once the unit may have executed it. The packets themselves
are built and checked by the sans-IO :mod:`pfd.drivers.pmd.codec`.
"""

from __future__ import annotations

import termios
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import serial

from pfd.drivers.pmd.codec import (
    Reply,
    decode_reply,
    encode_command,
    reply_length,
)
from pfd.drivers.pmd.tables import (
    RESYNC_STATUSES,
    TWO_STOP_BIT_BAUDS,
    WORDS,
    Op,
    Status,
)
from pfd.drivers.serial_port import open_serial
from pfd.drivers.sleeper import WALL, Sleeper
from pfd.errors import (
    ChecksumError,
    DeviceConnectionError,
    DeviceStatusError,
    DeviceTimeoutError,
)

RESYNC_TRIES = 4
"""Zero bytes sent by a resync: four make a NoOp out of an empty command buffer."""
RESYNC_ROUNDS = 3
"""Resyncs tried before a retry gives up on getting the link back in step."""
SIDE_EFFECT_OPS = frozenset({Op.SET_SERIAL_PORT_MODE, Op.RESET, Op.ADJUST_ACTUAL_POSITION})
"""Commands whose replay would do harm (a relative offset applied twice, a second reset)."""

_PORT_ERRORS = (serial.SerialException, OSError, termios.error)
"""What a vanished adapter raises from pyserial's calls."""
_NO_REPLY, _SHORT_REPLY, _BAD_CHECKSUM = "no reply", "short reply", "bad reply checksum"
_CORRUPT_COMMAND, _OUT_OF_STEP = "the unit reported a corrupt command", "out of step"
_CHECKSUM_FAILURES = frozenset({_BAD_CHECKSUM, _CORRUPT_COMMAND})

TraceFn = Callable[[float, str, bytes], None]
"""Receives (monotonic time, "tx" or "rx", bytes) for every write and read on the line."""

_STATUS_HINTS: dict[int, str] = {
    Status.CHIPSET_RESET: "the unit was reset (power glitch?) and lost its zero; home it again",
    Status.INVALID_PARAMETER: "a value is out of range; check the biclops section of the config",
    Status.INVALID_MOVE_INTO_LIMIT: "the move points into a limit; check the soft limits",
}


_HEADER_STATUSES = frozenset({Status.INVALID_INSTRUCTION, Status.INVALID_AXIS})
"""Statuses the chip sends on a bad header. For a command pfd knows is valid they mean the link was out
of step (a late reply was taken for a resync's answer): the command was not executed, so it is retried."""
_OPCODES = frozenset(int(op) for op in WORDS)


def _stop_bits(baud: int) -> int:
    return 2 if baud in TWO_STOP_BIT_BAUDS else 1


def _op_name(opcode: int) -> str:
    try:
        return Op(opcode).name
    except ValueError:
        return f"opcode 0x{opcode:02X}"


def _status_name(code: int) -> str:
    try:
        return Status(code).name
    except ValueError:
        return f"UNKNOWN_0x{code:02X}"


# --- transport ----------------------------------------------------------------------------------------


@dataclass
class LinkStats:
    """Counters of the serial link, for diagnostics and health reports."""

    transactions: int = 0
    retries: int = 0
    resyncs: int = 0
    timeouts: int = 0
    checksum_errors: int = 0
    device_errors: int = 0
    last_call_s: float = 0.0
    """Duration of the latest transaction, retries included."""


class BiclopsTransport:
    """The serial link to one Biclops: framing, flushing, resync and retries, under one lock."""

    def __init__(
        self,
        port: str,
        *,
        timeout: float,
        attempts: int,
        address: int = 0,
        trace: TraceFn | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleeper: Sleeper = WALL,
    ) -> None:
        self.port = port
        self.timeout = timeout
        self.attempts = attempts
        self.address = address
        self.trace = trace
        self.stats = LinkStats()
        self._clock = clock
        self._sleeper = sleeper
        self._ser: serial.Serial | None = None
        self._lock = threading.Lock()
        self._resync_due = False
        self._version_packet = encode_command(0, Op.GET_VERSION, address=address)

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    @property
    def baud(self) -> int | None:
        return None if self._ser is None else int(self._ser.baudrate)

    def open(self, baud: int) -> None:
        """Open the port at ``baud`` (8N1, or 8N2 at 57600/115200), no flow control, exclusively."""
        self.close()
        self._ser = open_serial(
            self.port,
            baud,
            timeout=self.timeout,
            stop_bits=_stop_bits(baud),
            device="the Biclops pan-tilt unit",
            key="biclops.port",
        )
        self._resync_due = False

    def set_baud(self, baud: int) -> None:
        """Change the host's line rate (and stop bits) without closing the port."""
        ser = self._port()
        try:
            ser.stopbits = _stop_bits(baud)
            ser.baudrate = baud
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceConnectionError(
                f"cannot set {baud} baud on {self.port}: {exc}; the USB adapter may not support this rate "
                "(set biclops.target_baud to 115200)"
            ) from None

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except _PORT_ERRORS:
                pass

    # Low-level I/O: any OS failure means the adapter went away.

    def _port(self) -> serial.Serial:
        if self._ser is None:
            raise DeviceConnectionError(f"the Biclops port {self.port} is not open")
        return self._ser

    def _lost(self, exc: Exception) -> DeviceConnectionError:
        return DeviceConnectionError(
            f"the Biclops port {self.port} failed ({exc}); was the USB adapter unplugged? check the cable and `dmesg`"
        )

    def _flush_input(self) -> None:
        try:
            self._port().reset_input_buffer()
        except _PORT_ERRORS as exc:
            raise self._lost(exc) from None

    def _write(self, data: bytes) -> None:
        try:
            self._port().write(data)
        except _PORT_ERRORS as exc:
            raise self._lost(exc) from None
        if self.trace is not None:
            self.trace(self._clock(), "tx", data)

    def _read(self, n: int) -> bytes:
        if n <= 0:
            return b""
        try:
            data = bytes(self._port().read(n))
        except _PORT_ERRORS as exc:
            raise self._lost(exc) from None
        if data and self.trace is not None:
            self.trace(self._clock(), "rx", data)
        return data

    # Protocol.

    def _no_reply(self, what: str) -> DeviceTimeoutError:
        return DeviceTimeoutError(
            f"no reply from Biclops on {self.port} at {self.baud} baud {what}; is it powered? "
            "try `pfd diag biclops --scan-baud`"
        )

    def _zero_probe(self) -> bool:
        """Send single zero bytes until the unit answers: they complete whatever partial packet it holds."""
        self.stats.resyncs += 1
        self._flush_input()
        for _ in range(RESYNC_TRIES):
            self._write(b"\x00")
            if self._read(1):
                self._read(1)  # a reply is at least two bytes
                self._sleeper.sleep(0.001)
                self._flush_input()
                return True
        return False

    def _resync(self) -> str:
        """A zero probe, then GetVersion to prove the link is in step.

        A reply that comes in late can answer the probe's first zero byte and leave the unit holding the
        others, so the next command would be parsed shifted (and may even pass as another valid command).
        Shifted by 1-3 zero bytes, GetVersion is refused or answered short, so the probe is repeated.
        Returns "" once in step, else why not.
        """
        failure = ""
        for _ in range(RESYNC_ROUNDS):
            if not self._zero_probe():
                return f"no reply to {RESYNC_TRIES} sync bytes"
            reply = self._attempt(self._version_packet, WORDS[Op.GET_VERSION].rx)
            if isinstance(reply, Reply) and reply.status == Status.OK:
                self._resync_due = False
                return ""
            failure = reply if isinstance(reply, str) else _OUT_OF_STEP
        return failure

    def _attempt(self, packet: bytes, n_rx: int) -> Reply | str:
        """One write-then-read; a decoded reply, or why it failed (the failure is counted)."""
        self._flush_input()
        self._write(packet)
        head = self._read(2)
        if len(head) < 2:
            self.stats.timeouts += 1
            return _SHORT_REPLY if head else _NO_REPLY
        try:
            return decode_reply(head + self._read(reply_length(head[0], n_rx) - 2), n_rx)
        except ChecksumError:
            self.stats.checksum_errors += 1
            return _BAD_CHECKSUM
        except ValueError:
            self.stats.timeouts += 1
            return _SHORT_REPLY

    def sync(self) -> None:
        """Resync, then require a NoOp to be answered ``00 00``."""
        with self._lock:
            if not self._zero_probe():
                raise self._no_reply(f"after {RESYNC_TRIES} sync bytes")
            reply = self._attempt(encode_command(0, Op.NO_OPERATION, address=self.address), 0)
            if reply != Reply(Status.OK, ()):
                raise self._no_reply(f"to a NoOp after a resync ({reply})")
            self._resync_due = False

    def send(self, axis: int, opcode: int, words: Sequence[int] = ()) -> None:
        """Write a command whose reply cannot be read (SetSerialPortMode answers at the new rate)."""
        packet = encode_command(axis, opcode, words, self.address)
        with self._lock:
            self.stats.transactions += 1
            self._flush_input()
            self._write(packet)
            self._resync_due = True

    def transact(
        self, axis: int, opcode: int, words: Sequence[int] = (), rx_words: int | None = None
    ) -> tuple[int, ...]:
        """Send one command and return the data words of its OK reply.

        Raises DeviceStatusError on a non-zero status (not retried: the unit has answered), and
        DeviceTimeoutError / ChecksumError when every attempt failed. Status 0x09 (the unit saw a corrupt
        command and did not execute it) is retried like a corrupt reply, and so are 0x02/0x03 for a
        command that is valid (the link was out of step).
        """
        if rx_words is None:
            try:
                rx_words = WORDS[Op(opcode)].rx
            except ValueError:
                rx_words = 0
        packet = encode_command(axis, opcode, words, self.address)
        with self._lock:
            start = self._clock()
            try:
                return self._exchange(packet, axis, opcode, rx_words)
            finally:
                self.stats.last_call_s = self._clock() - start

    def _exchange(self, packet: bytes, axis: int, opcode: int, n_rx: int) -> tuple[int, ...]:
        self.stats.transactions += 1
        name = _op_name(opcode)
        failure = ""
        for attempt in range(self.attempts):
            if attempt:
                self.stats.retries += 1
            if self._resync_due:
                failure = self._resync()
                if failure:
                    continue
            result = self._attempt(packet, n_rx)
            if isinstance(result, str):
                failure = result
                self._resync_due = True
                if opcode in SIDE_EFFECT_OPS:
                    raise self._no_reply(f"to {name} ({failure}); not retried, since the unit may have executed it")
                continue
            if result.status == Status.OK:
                return result.words
            if result.status == Status.BAD_CHECKSUM:
                self.stats.checksum_errors += 1
                failure = _CORRUPT_COMMAND
                self._resync_due = True
                continue
            self.stats.device_errors += 1
            if result.status in RESYNC_STATUSES:
                self._resync_due = True
            if result.status in _HEADER_STATUSES and opcode in _OPCODES and axis < 2 and attempt + 1 < self.attempts:
                failure = _OUT_OF_STEP
                continue
            hint = _STATUS_HINTS.get(result.status, "see the PMD status codes")
            raise DeviceStatusError(
                f"Biclops refused {name} on axis {axis}: status 0x{result.status:02X} "
                f"{_status_name(result.status)}; {hint}",
                result.status,
                _status_name(result.status),
            )
        detail = f"to {name} on axis {axis} after {self.attempts} attempts ({failure})"
        if failure in _CHECKSUM_FAILURES:
            raise ChecksumError(
                f"Biclops on {self.port} at {self.baud} baud: corrupt replies {detail}; check the cable, "
                "its shielding and the baud rate (try a lower biclops.target_baud)"
            )
        raise self._no_reply(detail)

