"""Sans-IO codec of the PMD serial protocol (point-to-point mode) spoken by the Biclops pan-tilt unit.

Pure functions only: bytes in, values out, and back. The transport in :mod:`pfd.drivers.biclops` does the
I/O. A command is ``[address][checksum][axis][opcode][data words...]`` and a reply
``[status][checksum][data words...]``; every word goes most significant byte first, a 32-bit value as
high word then low word, and the checksum makes the 8-bit sum of the whole packet zero. An error reply
(status != 0) is only the two bytes ``[code][-code]``: the chip sends no data after an error.

Malformed input raises :class:`~pfd.errors.ChecksumError` (the bytes do not sum to zero) or
:class:`ValueError` (a length or field that cannot be right); nothing else.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from pfd.drivers.pmd.tables import BAUD_BY_CODE, BAUD_CODES, WORDS, Op
from pfd.errors import ChecksumError

HEADER_BYTES = 4
"""Address, checksum, axis and opcode."""
REPLY_HEADER_BYTES = 2
"""Status and checksum; all of an error reply."""
MAX_ADDRESS = 0x1F


class Command(NamedTuple):
    """A decoded host-to-chip packet."""

    address: int
    axis: int
    opcode: int
    words: tuple[int, ...]


class Reply(NamedTuple):
    """A decoded chip-to-host packet; ``words`` is empty unless ``status`` is 0."""

    status: int
    words: tuple[int, ...]


def checksum(data: bytes) -> int:
    """The byte that makes the 8-bit sum of ``data`` plus itself zero."""
    return -sum(data) & 0xFF


def sums_to_zero(packet: bytes) -> bool:
    """True if a whole packet (checksum included) passes the zero-sum check."""
    return sum(packet) & 0xFF == 0


def _check_word(value: int) -> int:
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"PMD data word out of range 0..0xFFFF: {value!r}")
    return value


def word_of_s16(value: int) -> int:
    """A signed 16-bit value as its two's-complement word."""
    if not -0x8000 <= value <= 0x7FFF:
        raise ValueError(f"value does not fit in s16: {value}")
    return value & 0xFFFF


def s16_of_word(word: int) -> int:
    """A word read as a signed 16-bit value."""
    return _check_word(word) - 0x10000 if word & 0x8000 else word


def split32(value: int) -> tuple[int, int]:
    """A 32-bit value (signed or unsigned) as (high word, low word), the order they go on the wire."""
    if not -0x8000_0000 <= value <= 0xFFFF_FFFF:
        raise ValueError(f"value does not fit in 32 bits: {value}")
    value &= 0xFFFF_FFFF
    return value >> 16, value & 0xFFFF


def join_u32(high: int, low: int) -> int:
    """Two words (high first) as an unsigned 32-bit value."""
    return _check_word(high) << 16 | _check_word(low)


def join_s32(high: int, low: int) -> int:
    """Two words (high first) as a signed 32-bit value."""
    value = join_u32(high, low)
    return value - 0x1_0000_0000 if high & 0x8000 else value


def _pack_words(words: Sequence[int]) -> bytes:
    return b"".join(_check_word(w).to_bytes(2, "big") for w in words)


def _unpack_words(data: bytes) -> tuple[int, ...]:
    return tuple(int.from_bytes(data[i : i + 2], "big") for i in range(0, len(data), 2))


def _expected_tx_words(opcode: int) -> int | None:
    """The data-word count of a known opcode, or None for one pfd does not know (sent as given)."""
    try:
        return WORDS[Op(opcode)].tx
    except ValueError:
        return None


def encode_command(axis: int, opcode: int, words: Sequence[int] = (), address: int = 0) -> bytes:
    """The packet for one command. A known opcode must carry exactly its data-word count.

    Unknown opcodes and axes above 1 are allowed on purpose: diagnostics send them to see the chip refuse.
    """
    if not 0 <= axis <= 0xFF or not 0 <= opcode <= 0xFF:
        raise ValueError(f"axis and opcode are bytes, got axis={axis!r} opcode={opcode!r}")
    if not 0 <= address <= MAX_ADDRESS:
        raise ValueError(f"PMD address is 0..{MAX_ADDRESS}, got {address!r}")
    expected = _expected_tx_words(opcode)
    if expected is not None and len(words) != expected:
        raise ValueError(f"{Op(opcode).name} takes {expected} data words, got {len(words)}")
    body = bytes((axis, opcode)) + _pack_words(words)
    return bytes((address, checksum(bytes((address,)) + body))) + body


def decode_command(packet: bytes) -> Command:
    """Parse one whole command packet (for traces and diagnostics)."""
    if len(packet) < HEADER_BYTES or len(packet) % 2:
        raise ValueError(f"a command is 4 + 2n bytes, got {len(packet)}")
    if not sums_to_zero(packet):
        raise ChecksumError(f"command checksum fails: {packet.hex(' ')}")
    address, _, axis, opcode = packet[:HEADER_BYTES]
    if address > MAX_ADDRESS:
        raise ValueError(f"address byte 0x{address:02X} is above 0x{MAX_ADDRESS:02X}")
    words = _unpack_words(packet[HEADER_BYTES:])
    expected = _expected_tx_words(opcode)
    if expected is not None and len(words) != expected:
        raise ValueError(f"{Op(opcode).name} takes {expected} data words, packet has {len(words)}")
    return Command(address, axis, opcode, words)


def reply_length(status: int, n_words: int) -> int:
    """Bytes of a whole reply once its status byte is known: 2 after an error, 2 + 2n when OK."""
    return REPLY_HEADER_BYTES if status else REPLY_HEADER_BYTES + 2 * n_words


def decode_reply(buf: bytes, n_words: int) -> Reply:
    """Parse one whole reply to a command that returns ``n_words`` data words when OK."""
    if len(buf) < REPLY_HEADER_BYTES:
        raise ValueError(f"a reply is at least 2 bytes, got {len(buf)}")
    status = buf[0]
    expected = reply_length(status, n_words)
    if len(buf) != expected:
        kind = f"an error reply (status 0x{status:02X})" if status else f"an OK reply with {n_words} words"
        raise ValueError(f"{kind} is {expected} bytes, got {len(buf)}")
    if not sums_to_zero(buf):
        raise ChecksumError(f"reply checksum fails: {buf.hex(' ')}")
    return Reply(status, _unpack_words(buf[REPLY_HEADER_BYTES:]))


# --- serial-port mode word (Set/GetSerialPortMode) ---------------------------------------------------

PARITY_NONE, PARITY_ODD, PARITY_EVEN = 0, 1, 2
PROTOCOL_POINT_TO_POINT = 0


@dataclass(frozen=True)
class SerialMode:
    """The chip's line settings: bits 0-3 baud code, 4-5 parity, 6 two stop bits, 7-8 protocol, 11-15 address."""

    baud: int
    parity: int = PARITY_NONE
    stop_bits: int = 1
    protocol: int = PROTOCOL_POINT_TO_POINT
    address: int = 0


def decode_serial_mode(word: int) -> SerialMode:
    """Fields of a serial-port-mode word (bits 9-10 are undefined and ignored)."""
    _check_word(word)
    code, parity = word & 0x0F, word >> 4 & 0x3
    if code not in BAUD_BY_CODE:
        raise ValueError(f"serial mode 0x{word:04X}: baud code {code} is not a Navigator rate")
    if parity > PARITY_EVEN:
        raise ValueError(f"serial mode 0x{word:04X}: parity field 3 is undefined")
    return SerialMode(BAUD_BY_CODE[code], parity, 2 if word & 0x40 else 1, word >> 7 & 0x3, word >> 11)


def encode_serial_mode(mode: SerialMode) -> int:
    """The serial-port-mode word of ``mode``."""
    if mode.baud not in BAUD_CODES:
        raise ValueError(f"{mode.baud} baud is not a Navigator rate ({sorted(BAUD_CODES)})")
    if mode.parity not in (PARITY_NONE, PARITY_ODD, PARITY_EVEN) or mode.stop_bits not in (1, 2):
        raise ValueError(f"bad parity or stop bits in {mode}")
    if not 0 <= mode.protocol <= 3 or not 0 <= mode.address <= MAX_ADDRESS:
        raise ValueError(f"bad protocol or address in {mode}")
    stop = 0x40 if mode.stop_bits == 2 else 0
    return BAUD_CODES[mode.baud] | mode.parity << 4 | stop | mode.protocol << 7 | mode.address << 11


# --- GetVersion ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Version:
    """GetVersion's two words, decoded: chip family, motor type, axis count; firmware customisation and version."""

    family: int
    motor_type: int
    axes: int
    special: int
    customization: int
    major: int
    minor: int

    def __str__(self) -> str:
        return (
            f"family {self.family}, motor type {self.motor_type}, {self.axes} axes, "
            f"firmware {self.major}.{self.minor} (customisation {self.customization})"
        )


def decode_version(chip: int, software: int) -> Version:
    """Decode GetVersion's chip word and software word."""
    _check_word(chip)
    _check_word(software)
    return Version(
        family=chip >> 12,
        motor_type=chip >> 8 & 0xF,
        axes=chip >> 4 & 0xF,
        special=chip & 0xF,
        customization=software >> 8,
        major=software >> 4 & 0xF,
        minor=software & 0xF,
    )
