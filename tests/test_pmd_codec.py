"""PMD codec: the byte vectors of the Biclops spec, round trips, and properties of the framing."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pfd.drivers.pmd import codec as codec
from pfd.drivers.pmd.tables import WORDS, Op
from pfd.errors import ChecksumError

H = bytes.fromhex


def _reply_bytes(status: int, words: tuple[int, ...] = ()) -> bytes:
    """A reply built straight from the framing rules, independently of the codec."""
    body = b"".join(w.to_bytes(2, "big") for w in words)
    return bytes((status, (-(status + sum(body))) & 0xFF)) + body


# (axis, opcode, words, bytes on the wire), all from the spec's test-vector table.
COMMAND_VECTORS = [
    (0, Op.NO_OPERATION, (), "00 00 00 00"),
    (0, Op.GET_VERSION, (), "00 71 00 8F"),
    (0, Op.GET_SAMPLE_TIME, (), "00 9F 00 61"),
    (0, Op.GET_ACTUAL_POSITION, (), "00 C9 00 37"),
    (1, Op.GET_ACTUAL_POSITION, (), "00 C8 01 37"),
    (1, Op.GET_EVENT_STATUS, (), "00 CE 01 31"),
    (1, Op.SET_POSITION, codec.split32(-1000), "00 DD 01 10 FF FF FC 18"),
    (0, Op.SET_POSITION, codec.split32(6000), "00 69 00 10 00 00 17 70"),
    (0, Op.SET_VELOCITY, codec.split32(67108), "00 C4 00 11 00 01 06 24"),
    (0, Op.SET_ACCELERATION, codec.split32(27), "00 55 00 90 00 00 00 1B"),
    (0, Op.SET_PROFILE_MODE, (0,), "00 60 00 A0 00 00"),
    (0, Op.SET_PROFILE_MODE, (1,), "00 5F 00 A0 00 01"),
    (0, Op.UPDATE, (), "00 E6 00 1A"),
    (0, Op.MULTI_UPDATE, (0x0003,), "00 A2 00 5B 00 03"),
    (0, Op.RESET_EVENT_STATUS, (0xFF8E,), "00 3F 00 34 FF 8E"),
    (1, Op.SET_MOTOR_MODE, (1,), "00 22 01 DC 00 01"),
    (0, Op.SET_ACTUAL_POSITION, codec.split32(0), "00 B3 00 4D 00 00 00 00"),
    (0, Op.SET_BUFFER_START, (30, *codec.split32(0x00010002)), "00 1F 00 C0 00 1E 00 01 00 02"),
    (0, Op.SET_BREAKPOINT_VALUE, (0, *codec.split32(0x00080008)), "00 1A 00 D6 00 00 00 08 00 08"),
    (0, Op.SET_BREAKPOINT, (0, 0x0830), "00 F4 00 D4 00 00 08 30"),
    (1, Op.SET_BREAKPOINT, (0, 0x0831), "00 F2 01 D4 00 00 08 31"),
    (0, Op.GET_SERIAL_PORT_MODE, (), "00 74 00 8C"),
    (0, Op.SET_SERIAL_PORT_MODE, (0x0007,), "00 6E 00 8B 00 07"),
    (0, Op.GET_HOST_IO_ERROR, (), "00 5B 00 A5"),
]

# (data words in the OK reply, bytes, decoded words)
OK_REPLY_VECTORS = [
    (0, "00 00", ()),
    (2, "00 BF 21 20 00 00", (0x2120, 0x0000)),
    (2, "00 9C 21 20 00 23", (0x2120, 0x0023)),
    (1, "00 33 00 CD", (205,)),
    (1, "00 34 00 CC", (204,)),
    (2, "00 EE FF FF FC 18", codec.split32(-1000)),
    (1, "00 FF 00 01", (0x0001,)),
    (1, "00 FE 00 02", (0x0002,)),
]

ERROR_REPLY_VECTORS = [("01 FF", 0x01), ("02 FE", 0x02), ("03 FD", 0x03), ("09 F7", 0x09)]


@pytest.mark.parametrize(("axis", "opcode", "words", "wire"), COMMAND_VECTORS)
def test_command_vectors(axis: int, opcode: Op, words: tuple[int, ...], wire: str) -> None:
    packet = codec.encode_command(axis, opcode, words)
    assert packet == H(wire)
    assert codec.decode_command(packet) == codec.Command(0, axis, opcode, tuple(words))


@pytest.mark.parametrize(("n_words", "wire", "words"), OK_REPLY_VECTORS)
def test_ok_reply_vectors(n_words: int, wire: str, words: tuple[int, ...]) -> None:
    assert codec.decode_reply(H(wire), n_words) == codec.Reply(0, words)
    assert _reply_bytes(0, words) == H(wire)


@pytest.mark.parametrize(("wire", "status"), ERROR_REPLY_VECTORS)
@pytest.mark.parametrize("n_words", [0, 1, 2])
def test_error_replies_are_two_bytes_whatever_the_command(wire: str, status: int, n_words: int) -> None:
    assert codec.reply_length(status, n_words) == 2
    assert codec.decode_reply(H(wire), n_words) == codec.Reply(status, ())


def test_reply_length_of_ok_replies() -> None:
    assert [codec.reply_length(0, n) for n in (0, 1, 2)] == [2, 4, 6]


def test_signed_values_in_replies() -> None:
    status, words = codec.decode_reply(H("00 EE FF FF FC 18"), 2)
    assert status == 0
    assert codec.join_s32(*words) == -1000
    assert codec.join_u32(*words) == 0xFFFF_FC18


def test_checksum_of_the_quoted_example() -> None:
    assert codec.checksum(H("00 00 8F")) == 0x71
    assert codec.sums_to_zero(H("00 71 00 8F"))
    assert not codec.sums_to_zero(H("00 70 00 8F"))


def test_bad_checksum_reply_raises_checksum_error() -> None:
    with pytest.raises(ChecksumError):
        codec.decode_reply(H("00 33 00 CE"), 1)
    with pytest.raises(ChecksumError):
        codec.decode_reply(H("09 F6"), 0)


def test_wrong_lengths_raise_value_error() -> None:
    with pytest.raises(ValueError):
        codec.decode_reply(H("00"), 0)
    with pytest.raises(ValueError):
        codec.decode_reply(H("00 33 00 CD"), 2)  # an OK reply shorter than its command's word count
    with pytest.raises(ValueError):
        codec.decode_reply(H("09 F7 00 00"), 1)  # an error reply never carries data


def test_encode_refuses_wrong_word_counts_and_ranges() -> None:
    with pytest.raises(ValueError, match="SET_POSITION takes 2"):
        codec.encode_command(0, Op.SET_POSITION, (1,))
    with pytest.raises(ValueError):
        codec.encode_command(0, Op.SET_PROFILE_MODE, (0x10000,))
    with pytest.raises(ValueError):
        codec.encode_command(0, Op.SET_PROFILE_MODE, (-1,))
    with pytest.raises(ValueError):
        codec.encode_command(0, Op.NO_OPERATION, address=0x20)
    # An unknown opcode goes out as given (diagnostics send such to see the chip refuse them).
    assert codec.encode_command(0, 0x01) == H("00 FF 00 01")


def test_split_and_join_32() -> None:
    assert codec.split32(-1) == (0xFFFF, 0xFFFF)
    assert codec.split32(0x87654321) == (0x8765, 0x4321)
    with pytest.raises(ValueError):
        codec.split32(1 << 32)
    with pytest.raises(ValueError):
        codec.split32(-(1 << 31) - 1)
    assert codec.s16_of_word(0xFFFF) == -1
    assert codec.word_of_s16(-2) == 0xFFFE
    with pytest.raises(ValueError):
        codec.word_of_s16(0x8000)


def test_serial_mode_words() -> None:
    assert codec.decode_serial_mode(0x0002) == codec.SerialMode(9600)
    assert codec.encode_serial_mode(codec.SerialMode(416667)) == 0x0007
    assert codec.encode_serial_mode(codec.SerialMode(115200, stop_bits=2)) == 0x0045
    full = codec.SerialMode(416667, parity=codec.PARITY_EVEN, stop_bits=2, protocol=3, address=31)
    assert codec.encode_serial_mode(full) == 0xF9E7  # the largest word PMD accepts
    assert codec.decode_serial_mode(0x0600 | 0x0004) == codec.SerialMode(57600)  # bits 9-10 ignored
    with pytest.raises(ValueError):
        codec.decode_serial_mode(0x0008)  # baud code 8 is not a Navigator rate
    with pytest.raises(ValueError):
        codec.decode_serial_mode(0x0032)  # parity 3
    with pytest.raises(ValueError):
        codec.encode_serial_mode(codec.SerialMode(230400))


def test_version_word() -> None:
    v = codec.decode_version(0x2120, 0x0023)
    assert (v.family, v.motor_type, v.axes, v.special) == (2, 1, 2, 0)
    assert (v.customization, v.major, v.minor) == (0, 2, 3)
    magellan = codec.decode_version(0x5140, 0x1234)
    assert (magellan.family, magellan.axes, magellan.customization, magellan.major, magellan.minor) == (
        5,
        4,
        0x12,
        3,
        4,
    )
    assert "family 5" in str(magellan)


# --- properties -------------------------------------------------------------------------------------

words_st = st.integers(0, 0xFFFF)


@st.composite
def commands(draw: st.DrawFn) -> codec.Command:
    opcode = draw(st.integers(0, 0xFF))
    try:
        n = WORDS[Op(opcode)].tx
    except ValueError:
        n = draw(st.integers(0, 5))
    words = tuple(draw(st.lists(words_st, min_size=n, max_size=n)))
    return codec.Command(draw(st.integers(0, codec.MAX_ADDRESS)), draw(st.integers(0, 0xFF)), opcode, words)


@given(commands())
def test_any_command_sums_to_zero_and_round_trips(cmd: codec.Command) -> None:
    packet = codec.encode_command(cmd.axis, cmd.opcode, cmd.words, address=cmd.address)
    assert sum(packet) % 256 == 0
    assert len(packet) == 4 + 2 * len(cmd.words)
    assert codec.decode_command(packet) == cmd


@given(st.lists(words_st, max_size=3))
def test_ok_replies_round_trip(words: list[int]) -> None:
    assert codec.decode_reply(_reply_bytes(0, tuple(words)), len(words)) == codec.Reply(0, tuple(words))


@given(st.integers(-(1 << 31), (1 << 31) - 1))
def test_s32_round_trip(value: int) -> None:
    assert codec.join_s32(*codec.split32(value)) == value


@given(st.integers(0, (1 << 32) - 1))
def test_u32_round_trip(value: int) -> None:
    assert codec.join_u32(*codec.split32(value)) == value


@st.composite
def corrupted_replies(draw: st.DrawFn) -> tuple[bytes, bytes, int]:
    status = draw(st.sampled_from([0, 0, 0, 1, 2, 3, 4, 9, 0x0E]))
    n = draw(st.integers(0, 3))
    reply = _reply_bytes(status, tuple(draw(st.lists(words_st, min_size=n, max_size=n))) if status == 0 else ())
    i = draw(st.integers(0, len(reply) - 1))
    new = draw(st.integers(0, 0xFF).filter(lambda b: b != reply[i]))
    return reply, reply[:i] + bytes((new,)) + reply[i + 1 :], n


@given(corrupted_replies())
def test_any_single_byte_corruption_of_a_reply_is_detected(case: tuple[bytes, bytes, int]) -> None:
    _, corrupted, n = case
    with pytest.raises((ChecksumError, ValueError)):
        codec.decode_reply(corrupted, n)


@given(st.binary(max_size=12), st.integers(0, 3))
def test_random_bytes_raise_only_the_documented_errors(data: bytes, n: int) -> None:
    try:
        status, words = codec.decode_reply(data, n)
    except (ChecksumError, ValueError):
        return
    assert sum(data) % 256 == 0
    assert len(words) == (0 if status else n)


@given(st.binary(max_size=12))
def test_random_command_bytes_raise_only_the_documented_errors(data: bytes) -> None:
    try:
        cmd = codec.decode_command(data)
    except (ChecksumError, ValueError):
        return
    assert codec.encode_command(cmd.axis, cmd.opcode, cmd.words, address=cmd.address) == data


@given(words_st)
def test_serial_mode_round_trip(word: int) -> None:
    try:
        mode = codec.decode_serial_mode(word)
    except ValueError:
        assert word & 0x0F not in range(8) or word >> 4 & 0x3 == 3
        return
    assert codec.encode_serial_mode(mode) == word & ~0x0600
