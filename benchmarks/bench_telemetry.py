"""Recording overhead: what MCAP telemetry costs the control loop, and how much disk it takes.

Run ``python benchmarks/bench_telemetry.py`` (``--quick`` for a shorter real-time run). Two measurements:

1. Size: the short course recorded as ``pfd sim --course short --record DIR`` records it (every tick with
   the ground truth, the default telemetry settings: depth images at 2 Hz every 2nd pixel, zstd), on the
   simulated clock with the chunk ended every second of loop time as ``flush_interval_s = 1`` does in real
   time; the same at the bench's full-resolution (512 x 424) frames. Printed: MiB per minute of loop time and
   what each topic's messages weigh before compression.
2. Cost: the slalom course at the loop's real rate, 512 x 424 frames processed every tick, recording in
   every other second. Printed: the loop thread's time in ``write_tick`` (median, p99) against the
   pipeline's own tick; the pipeline's tick in the seconds recorded and in the others, under the same
   machine load (the writer thread competes with the loop for the interpreter); the MiB per minute.

Targets: at most half the size per minute of the JSON recordings pfd wrote before foxglove-sdk, and a p99
of ``write_tick`` of at most 100 us. The JSON figures (``BEFORE_MIB_PER_MIN``) were measured with this same
script's measurements on the parent commit of the change (54753fe, checked out in a temporary git worktree;
the writer's API is unchanged), on the same machine, just before the new figures.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from pfd.config import PfdConfig, load_config, with_overrides
from pfd.daemon.loop import ControlLoop, read_inputs, send_outputs
from pfd.daemon.telemetry import TelemetryWriter
from pfd.evaluation.trials import TrialRecorder, build_bench
from pfd.pipeline import FollowPipeline
from pfd.pipeline_setup import build_pipeline
from pfd.sim_drivers.course import load_course

WRITE_P99_TARGET_S = 100e-6

BEFORE_MIB_PER_MIN = {"short": 11.36, "short-512x424": 19.87, "slalom-realtime": 23.8}
"""The JSON recordings' MiB per minute (parent commit 54753fe): the short course at the simulator's default
and at full-resolution frames, and the real-time slalom run (23.1 in docs/results.md at the time)."""


def _percentiles(samples: list[float]) -> tuple[float, float]:
    a = np.asarray(samples)
    return float(np.median(a)), float(np.percentile(a, 99))


def record_course(directory: Path, course_name: str = "short", render_stride: int | None = None, seed: int = 0) -> tuple[list[Path], float]:
    """Record a simulated run of ``course_name`` to its end on the simulated clock, as ``pfd sim --record`` does;
    the files and the loop time recorded (s)."""
    cfg = with_overrides(load_config(None), telemetry={"directory": str(directory)})
    course = load_course(course_name, robot_width=float(cfg.robot.width))
    bench, devices = build_bench(course, cfg, seed, render_stride=render_stride)
    pipeline = build_pipeline(course, cfg, seed)
    recorder = TrialRecorder.for_pipeline(course, cfg, bench.world, seed, pipeline)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    devices.pan.home()
    rate = cfg.loop.rate_hz
    k = 0
    with TelemetryWriter(cfg, directory, meta={"mode": "sim", "course": course_name, "seed": str(seed)}) as writer:
        while True:
            out = loop.tick(k / rate)
            writer.write_tick(loop.last_inputs, out)
            writer.write_truth(out.t, bench.world.robot_pose, bench.world.person_position)
            k += 1
            if k % round(rate) == 0:
                writer.flush()  # a chunk a second of loop time (and the writer never falls behind)
            if not recorder.record_tick(out):
                break
    assert writer.stats.dropped == 0
    return writer.files, k / rate


def _topic_weights(files: list[Path], minutes: float) -> str:
    weights: Counter[str] = Counter()
    for path in files:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                weights[channel.topic] += len(message.data)
    return ", ".join(f"{topic} {n / minutes / 2**20:.2f}" for topic, n in weights.most_common())


def measure_size(label: str, render_stride: int | None) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        files, seconds = record_course(Path(tmp), "short", render_stride)
        size = sum(p.stat().st_size for p in files)
        minutes = seconds / 60.0
        mib = size / minutes / 2**20
        before = BEFORE_MIB_PER_MIN[label]
        print(f"size, {label}: {mib:.2f} MiB per minute ({seconds:.1f} s of loop time, {size} bytes); JSON before: {before:.2f} "
              f"(ratio {mib / before:.2f}; target <= 0.50)")
        print(f"  messages before compression, MiB per minute: {_topic_weights(files, minutes)}")
    return mib / before


def run(cfg: PfdConfig, course: str, seconds: float, writer: TelemetryWriter) -> tuple[list[float], list[float], list[float], list[float]]:
    """Tick the bench at the loop's rate in real time, recording every other second.

    Returns the pipeline's tick durations in recorded and in unrecorded seconds, and ``write_tick``'s: on the
    wall clock (what the loop waits, the interpreter's lock and the machine's other work included) and in the
    loop thread's own CPU time.
    """
    bench, devices = build_bench(load_course(course), cfg, seed=0, render_stride=1)
    pipeline = FollowPipeline(cfg)
    devices.pan.home()
    rate = cfg.loop.rate_hz
    recorded: list[float] = []
    unrecorded: list[float] = []
    writes: list[float] = []
    cpu: list[float] = []
    deadline = time.perf_counter()
    for k in range(int(seconds * rate)):
        t = k / rate
        bench.advance(t - bench.t)  # on the robot the drivers' threads do this part
        inp = read_inputs(devices, t)
        started = time.perf_counter()
        out = pipeline.step(inp)
        stepped = time.perf_counter()
        send_outputs(devices, out)
        warm = k >= rate  # the first second fills caches
        if int(t) % 2 == 0:
            before, before_cpu = time.perf_counter(), time.thread_time()
            writer.write_tick(inp, out)
            if warm:
                writes.append(time.perf_counter() - before)
                cpu.append(time.thread_time() - before_cpu)
                recorded.append(stepped - started)
        elif warm:
            unrecorded.append(stepped - started)
        deadline += 1.0 / rate
        time.sleep(max(0.0, deadline - time.perf_counter()))
    return recorded, unrecorded, writes, cpu


def measure_cost(course: str, seconds: float) -> tuple[float, int]:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = with_overrides(load_config(None), telemetry={"directory": tmp})
        tel = cfg.telemetry
        print(f"cost, {course} course, {seconds:.0f} s at {cfg.loop.rate_hz:.0f} Hz (recording every other second), "
              f"512x424 frames, depth images at {tel.depth_rate_hz:g} Hz every {tel.depth_stride} px, {tel.compression}")
        with TelemetryWriter(cfg, meta={"course": course}) as writer:
            recorded, unrecorded, writes, cpu = run(cfg, course, seconds, writer)
        stats = writer.stats
        size = sum(f.stat().st_size for f in writer.files)
    rec_med, rec_p99 = _percentiles(recorded)
    bare_med, bare_p99 = _percentiles(unrecorded)
    w_med, w_p99 = _percentiles(writes)
    c_med, c_p99 = _percentiles(cpu)
    print(f"write_tick on the loop thread: median {w_med * 1e6:.0f} us, p99 {w_p99 * 1e6:.0f} us "
          f"(p99 = {w_p99 / bare_med:.4f} of the pipeline's median tick; target <= {WRITE_P99_TARGET_S * 1e6:.0f} us); "
          f"its own CPU time: median {c_med * 1e6:.0f} us, p99 {c_p99 * 1e6:.0f} us")
    print(f"pipeline tick while recording: median {rec_med * 1e3:.2f} ms, p99 {rec_p99 * 1e3:.2f} ms; "
          f"in the other seconds: median {bare_med * 1e3:.2f} ms, p99 {bare_p99 * 1e3:.2f} ms "
          f"(ratio {rec_med / bare_med:.2f} at the median, {rec_p99 / bare_p99:.2f} at p99)")
    recorded_s = stats.ticks / cfg.loop.rate_hz
    mib = size / (recorded_s / 60.0) / 2**20
    before = BEFORE_MIB_PER_MIN["slalom-realtime"]
    print(f"recording: {mib:.1f} MiB per minute (JSON before: {before:.1f}, ratio {mib / before:.2f}; {stats.messages / recorded_s:.0f} "
          f"messages/s, {stats.flushes} flushes, {stats.files} file(s), {stats.dropped} dropped)")
    return w_p99, stats.dropped


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a 15 s real-time run instead of 60 s")
    p.add_argument("--course", default="slalom", help="the course of the real-time run")
    p.add_argument("--size-only", action="store_true", help="only the size measurements (no real-time run)")
    args = p.parse_args(argv)
    ratios = [measure_size("short", None), measure_size("short-512x424", 1)]
    ok = all(r <= 0.5 for r in ratios)
    if not args.size_only:
        w_p99, dropped = measure_cost(args.course, 15.0 if args.quick else 60.0)
        ok = ok and w_p99 <= WRITE_P99_TARGET_S and dropped == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
