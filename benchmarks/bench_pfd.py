"""pfd performance figures: pipeline tick, detector, trial speed, peak memory of a set of trials.

Run ``python benchmarks/bench_pfd.py`` (``--quick`` for a shorter run). Every figure is printed with a
ratio against a reference measured in the same process: the 33 ms sensor period for the tick, a bare
back-projection of the same frames for the detector, real time for the trials.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from pfd.allocator import keep_arrays_in_heap
from pfd.config import PfdConfig, load_config, with_overrides
from pfd.daemon.loop import read_inputs
from pfd.core.readings import KINECT_V2_DEPTH, DepthFrame
from pfd.evaluation.trials import build_bench, run_trial, run_trials
from pfd.perception.detector import detect
from pfd.perception.floor import Floor
from pfd.pipeline import FLOOR_SEARCH_EVERY_S, FollowPipeline, TickInputs
from pfd.sim_drivers.course import load_course


def _percentiles(samples: list[float]) -> tuple[float, float]:
    a = np.asarray(samples)
    return float(np.median(a)), float(np.percentile(a, 99))


def record_inputs(cfg: PfdConfig, course: str, seconds: float) -> list[TickInputs]:
    """Tick inputs of a full-resolution (512 x 424) run, recorded once so the pipeline can be timed alone."""
    bench, devices = build_bench(load_course(course), cfg, seed=0, render_stride=1)
    pipeline = FollowPipeline(cfg)
    inputs = []
    period = 1.0 / cfg.loop.rate_hz
    for k in range(int(seconds * cfg.loop.rate_hz)):
        bench.advance(k * period - bench.t)
        inp = read_inputs(devices, k * period)
        out = pipeline.step(inp)
        devices.base.command(out.v, out.omega)
        devices.pan.command_rate(out.pan_rate)
        inputs.append(inp)
    return inputs


def bench_tick(cfg: PfdConfig, inputs: list[TickInputs]) -> None:
    pipeline = FollowPipeline(cfg)
    times = []
    for inp in inputs:
        t0 = time.perf_counter()
        pipeline.step(inp)
        times.append(time.perf_counter() - t0)
    med, p99 = _percentiles(times[30:])  # skip the first second (imports warm, caches filled)
    period = 1.0 / cfg.loop.rate_hz
    print(f"pipeline tick, 512x424 frames, detector stride {cfg.detector.stride}: median {med * 1e3:.2f} ms, p99 {p99 * 1e3:.2f} ms "
          f"(p99 = {p99 / period:.2f} of the {period * 1e3:.1f} ms sensor period; target p99 <= 10 ms)")


def _backproject(frame: DepthFrame, stride: int) -> np.ndarray:
    """The least any depth detector must do: back-project the valid pixels at the detector's stride."""
    k = frame.intrinsics.scaled(stride)
    z = frame.depth_m[::stride, ::stride]
    v, u = np.indices(z.shape, dtype=np.float32)
    ok = np.isfinite(z) & (z > 0)
    zz = z[ok]
    return np.column_stack([(u[ok] + k.pixel_offset - k.cx) * zz / k.fx, (v[ok] + k.pixel_offset - k.cy) * zz / k.fy, zz])


def _rate(fn, frames: list[DepthFrame]) -> float:
    """Frames per second of ``fn`` over ``frames``, the best of three passes."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for f in frames:
            fn(f)
        best = min(best, time.perf_counter() - t0)
    return len(frames) / best


def bench_detector(cfg: PfdConfig, frames: list[DepthFrame], label: str, priors: list[Floor] | None = None) -> None:
    """The whole detector (floor fit, clusters, heads, shape tests) against a bare back-projection; for
    frames of one camera in sequence (no ``priors``), also as the pipeline runs it."""
    mount = Floor.from_mount(float(cfg.robot.camera_height), cfg.robot.camera_tilt)
    pairs = list(zip(frames, priors or [mount] * len(frames)))
    it = iter(pairs * 3)
    det = _rate(lambda _: detect(*next(it), cfg.detector), frames)
    fixed = with_overrides(cfg, detector={"floor_fit": False})
    it = iter(pairs * 3)
    no_fit = _rate(lambda _: detect(*next(it), fixed.detector), frames)
    # As the pipeline runs it: each frame's floor refined from the previous frame's, a full search once a second.
    state: dict[str, Floor | None] = {"hint": None}
    it = iter(list(enumerate(pairs)) * 3)

    def hinted(_: DepthFrame) -> None:
        k, (frame, prior) = next(it)
        hint = None if k % round(FLOOR_SEARCH_EVERY_S * cfg.loop.rate_hz) == 0 else state["hint"]
        floor = detect(frame, prior, cfg.detector, floor_hint=hint).floor
        state["hint"] = floor if floor.fitted else None

    pipeline_rate = _rate(hinted, frames) if priors is None else None
    base = _rate(lambda f: _backproject(f, cfg.detector.stride), frames)
    print(f"detector, {label} at stride {cfg.detector.stride}: {det:.0f} frames/s, {1e3 / det:.2f} ms a frame "
          f"({base / det:.2f}x the time of a bare back-projection at {base:.0f} frames/s); "
          + ("" if pipeline_rate is None else f"{pipeline_rate:.0f} frames/s as the pipeline runs it (the floor refined from the last frame's); ")
          + f"{no_fit:.0f} frames/s without the floor fit; "
          "target >= 300 frames/s; PCL's ground-based people detector: 36 ms a frame on a five-person 640x480 capture")


def real_frames() -> tuple[list[DepthFrame], list[Floor]]:
    """The development set of real captures (tests/data/real) with each frame's mount prior."""
    from pfd.formats.captures import read_captures

    frames, priors = [], []
    for capture, frame in read_captures(Path(__file__).resolve().parent.parent / "tests" / "data" / "real"):
        frames.append(frame)
        priors.append(Floor.from_mount(capture.camera_height or 1.0, capture.tilt or 0.0))
    return frames, priors


def bench_trial(cfg: PfdConfig, course: str) -> None:
    c = load_course(course)
    for stride in (cfg.sim.render_stride, 2 * cfg.sim.render_stride):
        t0 = time.perf_counter()
        r = run_trial(c, cfg, seed=0, render_stride=stride)
        wall = time.perf_counter() - t0
        w, h = KINECT_V2_DEPTH.scaled(stride).width, KINECT_V2_DEPTH.scaled(stride).height
        print(f"trial speed, {course}, rendering {w}x{h} (stride {stride}): {r.sim_time_s / wall:.1f} simulated s per wall s "
              f"({r.sim_time_s:.1f} s in {wall:.2f} s, one process; target >= 20)")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(2) as pool:
        rs = list(pool.map(run_trial, [c, c], [cfg, cfg], [1, 2]))
    wall = time.perf_counter() - t0
    sim = sum(x.sim_time_s for x in rs)
    print(f"trial speed, two trials in two processes: {sim / wall:.1f} simulated s per wall s ({sim:.1f} s in {wall:.2f} s)")


def _trials_peak_rss(cfg: PfdConfig, course: str, trials: int) -> tuple[float, float, float]:
    """In a fresh process: resident peak before and after ``trials`` trials (KiB), and their wall time."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    run_trials(load_course(course), cfg, trials, seed=0)
    return before, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, time.perf_counter() - t0


def bench_memory(cfg: PfdConfig, course: str, trials: int) -> None:
    with ProcessPoolExecutor(1) as pool:
        before, after, wall = pool.submit(_trials_peak_rss, cfg, course, trials).result()
    print(f"peak memory of a {trials}-trial run on {course}: {after / 1024:.0f} MiB resident in its own process "
          f"({(after - before) / 1024:+.0f} MiB over the {before / 1024:.0f} MiB after start-up; {wall:.1f} s)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer ticks and trials")
    p.add_argument("--course", default="slalom")
    args = p.parse_args(argv)
    keep_arrays_in_heap()  # as every pfd command does
    cfg = load_config(None)
    print(f"pfd benchmarks, Python {sys.version.split()[0]}, numpy {np.__version__}")
    bench_memory(cfg, args.course, 2 if args.quick else 10)
    inputs = record_inputs(cfg, args.course, 10.0 if args.quick else 20.0)
    bench_tick(cfg, inputs)
    frames = [i.frame for i in inputs[30:] if i.frame is not None][: 60 if args.quick else 300]
    bench_detector(cfg, frames, "512x424 simulated frames")
    real, priors = real_frames()
    bench_detector(cfg, real, f"640x480 real captures ({len(real)})", priors)
    bench_trial(cfg, args.course)
    return 0


if __name__ == "__main__":
    sys.exit(main())
