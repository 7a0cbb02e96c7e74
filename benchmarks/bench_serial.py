"""pfd serial-device figures: S300 telegram parsing, PMD codec round trip, Biclops command cycles.

Run ``python benchmarks/bench_serial.py`` (``--quick`` for a shorter run). Each figure is printed with a
ratio against a reference measured in the same process: the S300 parser against the bare CRC pass over
the same bytes (the least any parser must do) and against the sensor's 25 Hz; the PMD codec against
packing the same bytes with struct; the Biclops cycle rate against the line time of its bytes.
"""

from __future__ import annotations

import argparse
import math
import shutil
import struct
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from pfd.config import PfdConfig, with_overrides
from pfd.drivers.biclops import Biclops
from pfd.drivers.biclops_axes import write_home_file
from pfd.drivers.biclops_pan_unit import FAULT_CHECK_PERIOD_S
from pfd.drivers.pmd.codec import decode_reply, encode_command
from pfd.drivers.pmd.tables import WORDS, Op
from pfd.drivers.s300.telegram import S300Parser, crc16_ccitt_false
from pfd.evaluation.emulated_world import biclops_emulator
from pfd.sim_drivers.s300_emulator import S300Faults, S300StreamGenerator, room_scene

SENSOR_HZ = 25.0
CHUNK = 4096
"""Bytes per feed: what a reader thread typically gets from one read of a USB-serial adapter."""


def _feed_all(parser: S300Parser, data: bytes) -> int:
    n = 0
    for i in range(0, len(data), CHUNK):
        n += len(parser.feed(data[i : i + CHUNK]))
    return n


def bench_s300_parser(seconds: float) -> None:
    gen = S300StreamGenerator(room_scene(6.0, 4.0, x=-1.0, y=0.5), seed=1)
    data = gen.stream(seconds)
    telegrams = gen.stats["telegrams"]
    size = len(data) // telegrams
    started = time.perf_counter()
    parsed = _feed_all(S300Parser(), data)
    parse_s = time.perf_counter() - started
    assert parsed == telegrams, (parsed, telegrams)
    started = time.perf_counter()
    for i in range(0, len(data), size):
        crc16_ccitt_false(data[i + 4 : i + size - 2])
    crc_s = time.perf_counter() - started
    rate = telegrams / parse_s
    print(
        f"S300 parser, clean stream in {CHUNK}-byte reads: {rate:,.0f} telegrams/s on one core "
        f"({rate / SENSOR_HZ:,.0f} x the sensor's 25 Hz; target >= 20,000 = 800 x); "
        f"{parse_s / crc_s:.1f} x the time of the bare CRC pass over the same bytes"
    )
    faults = S300Faults(bit_flip_probability=0.01, garbage_probability=0.01, truncate_probability=0.01, false_sync_probability=0.01)
    noisy = S300StreamGenerator(room_scene(6.0, 4.0), faults=faults, seed=2).stream(seconds)
    started = time.perf_counter()
    n = _feed_all(S300Parser(), noisy)
    print(f"S300 parser, stream with 1 % of telegrams corrupted and 1 % followed by garbage: {n / (time.perf_counter() - started):,.0f} telegrams/s")


def bench_s300_memory(minutes: float) -> None:
    """Traced memory while parsing a long stream: after the first minute and at the end."""
    gen = S300StreamGenerator(room_scene(6.0, 4.0), faults=S300Faults(bit_flip_probability=0.01, garbage_probability=0.01), seed=3)
    parser = S300Parser()
    tracemalloc.start()
    first = 0
    for minute in range(math.ceil(minutes)):
        for _ in range(6):
            _feed_all(parser, gen.stream(10.0))
        current, _ = tracemalloc.get_traced_memory()
        first = first or current
    current, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(
        f"S300 parser memory over a {minutes:.0f}-minute stream ({gen.stats['telegrams']:,} telegrams): "
        f"{first / 1024:.1f} KiB held after 1 minute, {current / 1024:.1f} KiB at the end "
        f"(ratio {current / first:.2f}; flat = 1.00), peak {peak / 1024:.0f} KiB"
    )


def bench_pmd_codec(rounds: int) -> None:
    """Encode SetPosition, decode a GetActualPosition reply: one command round trip of the codec."""
    reply = bytes.fromhex("00EEFFFFFC18")
    rx = WORDS[Op.GET_ACTUAL_POSITION].rx
    started = time.perf_counter()
    for _ in range(rounds):
        encode_command(0, Op.SET_POSITION, (0x0000, 0x1770))
        decode_reply(reply, rx)
    codec_us = (time.perf_counter() - started) / rounds * 1e6
    started = time.perf_counter()
    for _ in range(rounds):
        packet = bytearray(struct.pack(">BBBBHH", 0, 0, 0, Op.SET_POSITION, 0x0000, 0x1770))
        packet[1] = -sum(packet) & 0xFF
        struct.unpack(">Hi", reply[:6])
    packing_us = (time.perf_counter() - started) / rounds * 1e6
    print(
        f"PMD codec round trip (encode SetPosition + decode a position reply): {codec_us:.1f} us "
        f"(target <= 50 us; {codec_us / packing_us:.1f} x bare struct packing of the same bytes, {packing_us:.2f} us)"
    )


def bench_biclops_cycles(seconds: float) -> None:
    """Pan-rate command + position read cycles against the emulator over a pseudo-terminal at 416667 baud."""
    home_file = Path(tempfile.mkdtemp(prefix="pfd-bench-")) / "biclops.home"
    write_home_file(home_file, {"pan": (0, 12000), "tilt": (0, 12000)})  # the zero where the unit stands
    cfg = with_overrides(PfdConfig(), biclops={"pan_counts_per_rev": 12000, "homing": "stored", "home_file": str(home_file)})
    emulator = biclops_emulator(cfg)
    emulator.start()
    try:
        cfg = with_overrides(cfg, biclops={"port": emulator.port})
        with Biclops(cfg.biclops, cfg.pan) as unit:
            unit.prepare()
            stats = unit.link.stats
            rates = {}
            for checked in (False, True):
                n = 0
                started = next_check = time.perf_counter()
                while time.perf_counter() - started < seconds:
                    unit.set_velocity(0.2 * math.sin(n / 10.0), checked=checked)
                    unit.read_pan()
                    n += 1
                    if checked and time.perf_counter() >= next_check:  # as the daemon's pan worker does
                        unit.check_faults()
                        next_check += FAULT_CHECK_PERIOD_S
                rates[checked] = n / (time.perf_counter() - started)
            unit.halt()
            baud = unit.link.baud or 1
            retries = stats.retries
    finally:
        emulator.stop()
        shutil.rmtree(home_file.parent)
    bytes_per_cycle = _cycle_bytes()
    line_rate = baud / (10 * bytes_per_cycle)
    print(
        f"Biclops driver against the emulator at {baud} baud: {rates[True]:.0f} pan-rate command + position read "
        f"cycles/s as the daemon's pan worker runs them (faults checked every {FAULT_CHECK_PERIOD_S:.1f} s; target >= 100), "
        f"{rates[False]:.0f}/s checking for faults at every command; the line alone would allow {line_rate:.0f}/s "
        f"for {bytes_per_cycle} bytes a cycle ({rates[True] / line_rate:.2f} of it); {retries} retries"
    )


def _cycle_bytes() -> int:
    """Bytes on the wire for one cycle: SetVelocity, SetPosition, MultiUpdate, GetActualPosition."""
    cmd = {op: 4 + 2 * WORDS[op].tx for op in WORDS}
    reply = {op: 2 + 2 * WORDS[op].rx for op in WORDS}
    ops = [Op.SET_VELOCITY, Op.SET_POSITION, Op.MULTI_UPDATE, Op.GET_ACTUAL_POSITION]
    return sum(cmd[op] + reply[op] for op in ops)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="shorter streams and runs")
    args = p.parse_args(argv)
    print(f"pfd serial benchmarks, Python {sys.version.split()[0]}, numpy {np.__version__}")
    bench_s300_parser(20.0 if args.quick else 120.0)
    bench_s300_memory(2.0 if args.quick else 10.0)
    bench_pmd_codec(20000 if args.quick else 100000)
    bench_biclops_cycles(2.0 if args.quick else 5.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
