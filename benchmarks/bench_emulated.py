"""pfd base and all-emulated bench figures: PURE codec, UDP round trips, the daemon's CPU on the emulated bench.

Run ``python benchmarks/bench_emulated.py`` (``--quick``: the short course instead of slalom; ``--course NAME``: another). Each figure
is printed with a ratio against a reference measured in the same process: the codec against bare struct
packing of the same bytes, the driver's round trip against a bare blocking socket asking the emulator
the same thing, the daemon's CPU against one core.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import statistics
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pfd.config import PfdConfig, with_overrides
from pfd.daemon.service import run_service
from pfd.drivers.pure import codec as pc
from pfd.drivers.pure.client import PureClient
from pfd.evaluation.emulated import EmulatedBench
from pfd.evaluation.emulated_world import drive_properties
from pfd.pipeline import FollowPipeline
from pfd.sim_drivers.course import load_course
from pfd.sim_drivers.robulab_emulator import PureEmulatorCore, UdpPureEmulator

DRIVE_INSTANCE, POSE_INSTANCE = 3, 5
STATUS = bytes.fromhex("FF03003930000000000000" + "01CDCC4C3E5C8F423E0000003F8FC2F53E")
"""A robuLAB10 Differential status notification (the protocol's own example)."""


def bench_codec(rounds: int) -> None:
    """Build a drive command and parse a drive status: what the driver does for each command it sends."""
    started = time.perf_counter()
    for _ in range(rounds):
        pc.build_drive_command(DRIVE_INSTANCE, 0.2, 0.5)
        pc.parse_drive_status(pc.parse_notification(STATUS).payload)
    codec_us = (time.perf_counter() - started) / rounds * 1e6
    command, status = struct.Struct("<BHBff"), struct.Struct("<BHQBffff")
    started = time.perf_counter()
    for _ in range(rounds):
        command.pack(0xFF, DRIVE_INSTANCE, 1, 0.2, 0.5)
        status.unpack(STATUS)
    bare_us = (time.perf_counter() - started) / rounds * 1e6
    print(
        f"PURE codec round trip (drive command built + drive status parsed): {codec_us:.1f} us "
        f"(target <= 20 us; {codec_us / bare_us:.1f} x bare struct packing of the same bytes, {bare_us:.2f} us)"
    )


def bench_round_trip(requests: int) -> None:
    """Pose GETs against the emulator on loopback: the driver's asyncio client, then a bare blocking socket."""
    cfg = PfdConfig()
    with UdpPureEmulator(PureEmulatorCore(props=drive_properties(cfg))) as emulator:
        host, port = emulator.address
        rcfg = with_overrides(cfg, robulab={"host": host, "port": port, "local_host": "127.0.0.1", "local_port": 0}).robulab

        async def driver() -> list[float]:
            client = PureClient(rcfg)
            await client.open()
            times = []
            try:
                for _ in range(requests):
                    started = time.perf_counter()
                    await client.request(pc.Action.GET, POSE_INSTANCE)
                    times.append(time.perf_counter() - started)
            finally:
                client.close()
            return times

        times = asyncio.run(driver())
        bare = []
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(1.0)
            sock.connect((host, port))
            for i in range(requests):
                started = time.perf_counter()
                sock.send(pc.build_request(1 + i % 253, pc.Action.GET, POSE_INSTANCE))
                sock.recv(256)
                bare.append(time.perf_counter() - started)
    med, p99 = statistics.median(times), float(np.percentile(times, 99))
    bare_med = statistics.median(bare)
    print(
        f"UDP request/response against the PURE emulator on loopback: median {med * 1e3:.3f} ms, p99 {p99 * 1e3:.3f} ms "
        f"over {requests} GETs (target median <= 2 ms; {med / bare_med:.1f} x a bare blocking socket, {bare_med * 1e3:.3f} ms)"
    )


class SlowTenthFrame:
    """The pipeline's detector, taking 80 ms more on every tenth frame (the GIL released, as numpy's heavy
    work releases it): what a hard frame, a busy CPU or a re-plan does to a step."""

    def __init__(self, detector) -> None:  # type: ignore[no-untyped-def]
        self.inner = detector
        self.frames = 0

    def __call__(self, frame, expected):  # type: ignore[no-untyped-def]
        self.frames += 1
        if self.frames % 10 == 0:
            time.sleep(0.08)
        return self.inner(frame, expected)


def bench_emulated(course_name: str, slow: bool = False) -> None:
    """A whole course on the all-emulated bench: the daemon's CPU, its loop timing, the base's keep-alive
    cadence as the driver sends it, and the run's figures; ``slow``: with an 80 ms detection every tenth frame."""
    course = load_course(course_name)
    home = Path(tempfile.mkdtemp(prefix="pfd-bench-")) / "biclops.home"
    cfg = with_overrides(PfdConfig(), biclops={"home_file": str(home)})
    sent: list[float] = []

    def trace(direction: str, datagram: bytes, t: float) -> None:
        if direction == "out" and datagram[:2] == bytes((0xFF, DRIVE_INSTANCE)):  # the drive command
            sent.append(time.monotonic())

    async def main():  # type: ignore[no-untyped-def]
        bench = EmulatedBench(course, cfg, 0)
        try:
            await bench.start()
            bench.devices.base.client.trace = trace
            pipeline = FollowPipeline(bench.cfg)
            if slow:
                pipeline.detector = SlowTenthFrame(pipeline.detector)
            control = await run_service(bench.devices, pipeline, bench.cfg, bench.clock, after_tick=bench.running, handle_signals=False)
        finally:
            await bench.stop()
        return bench.result(pipeline.tracker.loss_events, pipeline.stall_events), control.stats, bench.cpu_fraction, control.stats.held_ticks

    result, stats, cpu, held = asyncio.run(main())
    durations = np.asarray(stats.tick_durations)
    gaps = np.diff(sent[20:-5]) * 1e3  # skip the start-up and the stop frames
    label = "with an 80 ms detection every tenth frame" if slow else "as it runs"
    print(
        f"all-emulated bench, {course_name}, 30 Hz, {label}: daemon process {cpu * 100:.1f} % of one core (target <= 35 %); "
        f"{stats.ticks} ticks, {stats.overruns} overruns (max {stats.max_lateness * 1e3:.1f} ms late; target 0), {held} ticks held "
        f"(the step still running); tick median {np.median(durations) * 1e3:.2f} ms, p99 {np.percentile(durations, 99) * 1e3:.2f} ms "
        "of the 33.3 ms period"
    )
    print(
        f"  base keep-alive (20 Hz, as the driver sends it): {len(gaps)} intervals, median {np.median(gaps):.1f} ms, "
        f"min {gaps.min():.1f} ms, max {gaps.max():.1f} ms, {np.mean(np.abs(gaps - 50.0) <= 10.0) * 100:.1f} % within 50 +/- 10 ms"
    )
    if result is not None:
        print(
            f"  run: completion {result.completion_ratio * 100:.2f} %, loss of track {result.loss_of_track_events}, "
            f"path error mean {result.path_error_mean_m * 100:.2f} cm / max {result.path_error_max_m * 100:.2f} cm, "
            f"collisions {result.collisions}, {result.sim_time_s:.1f} s"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer rounds; the short course")
    p.add_argument("--course", default="slalom", help="the course of the all-emulated runs (default: slalom)")
    args = p.parse_args(argv)
    print(f"pfd base and emulated-bench benchmarks, Python {sys.version.split()[0]}, numpy {np.__version__}")
    bench_codec(20000 if args.quick else 200000)
    bench_round_trip(200 if args.quick else 2000)
    course = "short" if args.quick else args.course
    bench_emulated(course)
    bench_emulated(course, slow=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
