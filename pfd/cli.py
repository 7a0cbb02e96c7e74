"""The `pfd` command: thin parsing and wiring; the work is done by the modules it calls.

Exit status: 0 on success, 1 when a job ran but failed (a device error, a failed trial), 2 when the
input is unusable (bad configuration, course or data file), 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pfd import __version__
from pfd.allocator import keep_arrays_in_heap
from pfd.cli_numbers import in_range
from pfd.output_paths import file_in, file_to_write, folder_to_fill, writing
from pfd.terminal_text import printable
from pfd.config import PfdConfig, load_config, render_toml, with_overrides
from pfd.errors import ConfigError, DataFormatError, MissingExtraError, PfdError
from pfd.extras import require
from pfd.log import configure_logging

if TYPE_CHECKING:
    from pfd.daemon.loop import LoopStats
    from pfd.pipeline import TickOutputs

ALGORITHMS = ("path-following", "adaptive")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", metavar="FILE", help="configuration file (TOML); defaults to the built-in values")


def _add_world(p: argparse.ArgumentParser) -> None:
    from pfd.sim_drivers.course import builtin_courses

    p.add_argument("--course", default="slalom", metavar="NAME|PATH", help=f"built-in course ({', '.join(builtin_courses())}) or a course file")
    p.add_argument("--algorithm", choices=ALGORITHMS, default=None, help="person-following strategy (default: from the config)")
    p.add_argument("--seed", type=int, default=None, metavar="N", help="seed of the (first) run (default: from the config)")
    p.add_argument("--render-stride", type=int, default=None, metavar="S", help="render every S-th depth pixel (default: from the config)")


SPEED_UP = (0.1, 10.0)
"""`pfd sim --speed-up`: from slow motion to as fast as a loop of a few milliseconds a tick may keep 30 Hz."""

CAMERA_HEIGHT = (0.1, 5.0)
"""`pfd detect --camera-height` (m): from a camera on the floor to one on a tall mast."""

MAP_RESOLUTION = (0.01, 1.0)
"""`pfd map render --resolution` (m): from 1 cm to 1 m cells."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pfd", description="Person-following daemon: tracks a person with a depth camera on a pan unit and drives a differential-drive base after them.")
    parser.add_argument("--version", action="version", version=f"pfd {__version__}")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    parser.add_argument("--log-json", action="store_true", default=None, help="log JSON lines even on a terminal")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    cfg = sub.add_parser("config", help="show or check a configuration")
    cfg_sub = cfg.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    show = cfg_sub.add_parser("show", help="print the effective configuration as TOML")
    _add_common(show)
    show.add_argument("--bare", action="store_true", help="without the explanatory comments")
    check = cfg_sub.add_parser("check", help="validate a configuration file")
    check.add_argument("file", metavar="FILE")

    run = sub.add_parser("run", help="run the daemon on the robot (the systemd service runs this)")
    _add_common(run)
    run.add_argument("--algorithm", choices=ALGORITHMS, default=None, help="person-following strategy (default: from the config)")
    run.add_argument("--record", action="store_true", help="record every tick to telemetry.directory (MCAP)")
    run.add_argument("--live", action="store_true", help='serve the live view to Foxglove on telemetry.live_host:live_port')
    run.add_argument("--dry-run", action="store_true", help="everything but motion: the base and the pan are sent zeros (the pan still homes at start)")
    run.add_argument("--status-socket", metavar="PATH", help="where `pfd status` finds the daemon (default: service.status_socket)")

    replay = sub.add_parser("replay", help="re-run the pipeline on a recording and compare its commands (and metrics)")
    replay.add_argument("file", metavar="FILE|DIR", help="a recording (.mcap), or a directory holding the files of one run")
    replay.add_argument("--config", "-c", metavar="FILE", help="replay with this configuration instead of the recorded one")
    replay.add_argument("--course", metavar="NAME|PATH", help="the course of a simulated run (default: recorded)")
    replay.add_argument("--json", action="store_true", help="print one JSON object")

    status = sub.add_parser("status", help="the running daemon's state, from its status socket")
    _add_common(status)
    status.add_argument("--status-socket", metavar="PATH", help="the daemon's status socket (default: service.status_socket)")
    status.add_argument("--json", action="store_true", help="print the status as one JSON object")

    for name, what in (("follow", "follow the nearest person in front of the robot (a new target)"), ("release", "stop following")):
        request = sub.add_parser(name, help=f"tell the running daemon to {what}, through its status socket")
        _add_common(request)
        request.add_argument("--status-socket", metavar="PATH", help="the daemon's status socket (default: service.status_socket)")
        request.add_argument("--json", action="store_true", help="print the daemon's answer as one JSON object")

    sim = sub.add_parser("sim", help="run the daemon on the simulated bench: a person walks a course, the robot follows")
    _add_common(sim)
    _add_world(sim)
    sim.add_argument(
        "--speed-up", type=float, default=1.0, metavar="X",
        help=f"run X times faster than real time ({SPEED_UP[0]:g} to {SPEED_UP[1]:g}; `pfd trial` runs on the simulated clock, as fast as it can)",
    )  # fmt: skip
    sim.add_argument("--plot", metavar="FILE", help="save a plot of the run (PNG)")
    sim.add_argument("--record", metavar="DIR", help="record the run (MCAP, with the ground truth) in DIR, for Foxglove and `pfd replay`")
    sim.add_argument("--live", action="store_true", help='serve the live view to Foxglove on telemetry.live_host:live_port')
    sim.add_argument(
        "--devices",
        choices=("twins", "emulated"),
        default="twins",
        help="twins: in-process simulated devices; emulated: the real Biclops and S300 drivers against their emulators",
    )

    trial = sub.add_parser("trial", help="run headless trials on the simulated clock and print the paper's table")
    _add_common(trial)
    _add_world(trial)
    trial.add_argument("--trials", type=int, default=10, metavar="N")
    trial.add_argument("--json", metavar="FILE", help="write the results as JSON")
    trial.add_argument("--plot-dir", metavar="DIR", help="save one plot per trial")
    trial.add_argument("--jobs", type=int, default=0, metavar="N", help="run trials in N processes (default: one per CPU core)")
    trial.add_argument("--no-progress", action="store_true", help="no progress bar")

    detect = sub.add_parser(
        "detect",
        help="run the person detector on real depth captures (PCD, 16-bit PNG, .npy folder, frames.json manifest) and score it against a manifest's people",
    )
    _add_common(detect)
    detect.add_argument("paths", nargs="+", metavar="PATH", help="a .pcd, a 16-bit depth .png in mm, a folder of .npy (or .pcd) frames, or a frames.json manifest")
    detect.add_argument("--camera-height", type=float, default=None, metavar="M", help="camera height above the floor (default: the manifest's, else the config's)")
    detect.add_argument("--tilt-deg", type=float, default=None, metavar="D", help="camera tilt, positive looking down (default: the manifest's, else the config's)")
    detect.add_argument("--intrinsics", metavar="FILE.json", help="camera intrinsics (width, height, fx, fy, cx, cy, pixel_offset, depth_unit_m) for every frame")
    detect.add_argument("--json", action="store_true", help="print one JSON object per frame (and a last one with the scores)")
    maps = sub.add_parser("map", help="pre-built maps (ROS map_server YAML) for the adaptive algorithm")
    map_sub = maps.add_subparsers(dest="map_command", required=True, metavar="ACTION")
    render = map_sub.add_parser("render", help="rasterise a course at the laser's height: the pre-built map of a simulated world")
    _add_common(render)
    render.add_argument("--course", default="slalom", metavar="NAME|PATH", help="built-in course or a course file")
    render.add_argument("--out", required=True, metavar="DIR", help="folder for the map's YAML and image")
    render.add_argument("--resolution", type=float, default=0.05, metavar="M", help=f"cell size (m, {MAP_RESOLUTION[0]:g} to {MAP_RESOLUTION[1]:g})")
    render.add_argument("--format", choices=("pgm", "png"), default="pgm", help="image format")
    show = map_sub.add_parser("show", help="size, resolution and free / occupied fractions of a map")
    show.add_argument("file", metavar="FILE.yaml")
    show.add_argument("--png", metavar="FILE", help="save a picture of the map")
    show.add_argument("--json", action="store_true", help="print one JSON object")

    diag = sub.add_parser("diag", help="diagnose a device: connect, report what it says, run a short test")
    diag_sub = diag.add_subparsers(dest="device", required=True, metavar="DEVICE")
    biclops = diag_sub.add_parser("biclops", help="TRACLabs Biclops pan-tilt unit")
    s300 = diag_sub.add_parser("s300", help="SICK S300 laser scanner")
    kinect = diag_sub.add_parser("kinect", help="Kinect depth camera (or the replay backend)")
    robulab = diag_sub.add_parser("robulab", help="Robosoft robuLAB10 base (PURE over UDP); it does not move")
    robulab.add_argument("--host", metavar="H", help="the base's address (default: from the config)")
    robulab.add_argument("--port", type=int, metavar="P", help="its PURE UDP port (default: from the config)")
    robulab.add_argument("--local-port", type=int, metavar="P", help="UDP port to bind here (0 = any; default: from the config)")
    bringup = diag_sub.add_parser("bringup", help="the first run on the robot: each sign checked, one step at a time (some steps move)")
    bringup.add_argument("step", nargs="?", choices=("laser", "pan", "kinect", "base", "estop"), help="the step to run (default: print the checklist)")
    _add_common(bringup)
    bringup.add_argument("--emulate", action="store_true", help="run the step against the device's emulator")
    bringup.add_argument("--json", action="store_true", help="print one JSON object")
    for p in (biclops, s300, kinect, robulab):
        _add_common(p)
        p.add_argument("--emulate", action="store_true", help="start the device's emulator and diagnose it instead")
        p.add_argument("--json", action="store_true", help="print one JSON object")
    for p in (biclops, s300):
        p.add_argument("--port", metavar="PORT", help="serial port or pyserial URL (default: from the config)")
        p.add_argument("--baud", type=int, metavar="B", help="baud rate the device is at now (default: from the config)")
    kinect.add_argument("--backend", choices=("kinect2", "replay"), help="camera backend (default: from the config)")
    kinect.add_argument("--replay", metavar="PATH", help="replay these frames (a PCD file or a folder): implies --backend replay")
    kinect.add_argument("--frames", type=int, default=30, metavar="N", help="frames to read")
    biclops.add_argument("--counts-per-rev", type=int, metavar="N", help="encoder counts per revolution (12000 or 20000 on known units)")
    biclops.add_argument("--scan-baud", action="store_true", help="if the unit does not answer at --baud, try every rate in biclops.baud_search")
    biclops.add_argument("--home", action="store_true", help="home both axes on their sensors (the axes move)")
    biclops.add_argument("--sweep", action="store_true", help="sweep the pan axis +/- 30 deg and back (the axis moves)")
    s300.add_argument("--count", type=int, default=50, metavar="N", help="scans to read")
    s300.add_argument("--plot", metavar="FILE", help="save the last scan as an image")
    return parser


def _config(args: argparse.Namespace) -> PfdConfig:
    cfg = load_config(getattr(args, "config", None))
    overrides: dict[str, dict] = {}
    sim: dict[str, object] = {}
    if getattr(args, "seed", None) is not None:
        sim["seed"] = args.seed
    if getattr(args, "render_stride", None) is not None:
        sim["render_stride"] = args.render_stride
    if sim:
        overrides["sim"] = sim
    if getattr(args, "algorithm", None):
        overrides["algorithm"] = args.algorithm
    return with_overrides(cfg, **overrides) if overrides else cfg


def cmd_config(args: argparse.Namespace) -> int:
    if args.config_command == "show":
        sys.stdout.write(render_toml(_config(args), annotate=not args.bare))
        return 0
    load_config(args.file)
    print(f"{args.file}: ok")
    return 0


def _print_result(result: object) -> None:
    from pfd.evaluation.trials import TrialResult

    assert isinstance(result, TrialResult)
    print(
        f"completion {result.completion_ratio * 100:.2f} %  loss-of-track {result.loss_of_track_events}  "
        f"length ratio {result.length_ratio * 100:.1f} %  {result.path_error_text()}  collisions {result.collisions}  "
        f"simulated {result.sim_time_s:.1f} s in {result.wall_time_s:.1f} s"
    )


async def _sim_emulated(course, cfg: PfdConfig):
    """The daemon with every real driver against the emulators of a world in its own process; the run's metrics."""
    from pfd.daemon.service import run_service
    from pfd.evaluation.emulated import EmulatedBench
    from pfd.pipeline_setup import build_pipeline

    bench = EmulatedBench(course, cfg, cfg.sim.seed)
    try:
        await bench.start()
        pipeline = build_pipeline(course, bench.cfg, cfg.sim.seed)
        control = await run_service(bench.devices, pipeline, bench.cfg, bench.clock, after_tick=bench.running)
    finally:
        await bench.stop()
    result = bench.result(pipeline.tracker.loss_events, pipeline.stall_events)
    if result is None:
        raise PfdError("the run ended before the course was completed")
    if bench.cpu_fraction is not None:
        print(f"daemon process: {bench.cpu_fraction * 100:.1f} % of one core (drivers, pipeline and loop; the world runs apart)")
    return result, control.stats


def _plot_file(path: str | None, option: str) -> Path | None:
    """Where ``option`` saves a plot, checked before the run, with matplotlib there to draw it."""
    if not path:
        return None
    out = file_to_write(path, option)
    require("matplotlib", option)
    return out


def _say_if_late(stats: LoopStats, speed_up: float) -> None:
    """A run whose loop could not keep its rate measured this machine's load as much as the algorithm: say so."""
    if not (stats.overruns or stats.held_ticks):
        return
    print(
        f"the loop could not keep its rate at --speed-up {speed_up:g}: {stats.overruns} of {stats.ticks} ticks late "
        f"(up to {stats.max_lateness * 1000:.0f} ms), {stats.held_ticks} held while a step was still running. These figures "
        "describe this machine's load as much as the algorithm: `pfd trial` runs the same on the simulated clock"
    )


def cmd_sim(args: argparse.Namespace) -> int:
    from pfd.daemon.loop import ScaledClock
    from pfd.daemon.service import run_service
    from pfd.evaluation.trials import TrialRecorder, build_bench
    from pfd.pipeline_setup import build_pipeline
    from pfd.sim_drivers.course import load_course

    in_range(args.speed_up, "--speed-up", *SPEED_UP)
    plot_out = _plot_file(args.plot, "--plot")
    if args.devices == "emulated" and args.speed_up != 1.0:
        raise ConfigError("--speed-up", "", "emulated devices run in real time, as the drivers' timeouts do; drop --speed-up")
    cfg = _config(args)
    course = load_course(args.course, robot_width=float(cfg.robot.width))
    if args.devices == "emulated":
        result, stats = asyncio.run(_sim_emulated(course, cfg))
        _print_result(result)
        _say_if_late(stats, 1.0)
    else:
        pipeline = build_pipeline(course, cfg, cfg.sim.seed)
        bench, devices = build_bench(course, cfg, cfg.sim.seed)
        recorder = TrialRecorder.for_pipeline(course, cfg, bench.world, cfg.sim.seed, pipeline)
        clock = ScaledClock(args.speed_up)
        from pfd.daemon.telemetry import open_telemetry

        tel = with_overrides(cfg, telemetry={"record": bool(args.record), "live": args.live or cfg.telemetry.live})
        telemetry = open_telemetry(tel, args.record, meta={"mode": "sim", "course": args.course, "seed": str(cfg.sim.seed)})
        world = bench.world

        def after_tick(out: TickOutputs) -> bool:
            if telemetry is not None:
                telemetry.write_truth(out.t, world.robot_pose, world.person_position)
            return recorder.record_tick(out)

        control = asyncio.run(run_service(devices, pipeline, cfg, clock, lambda t: bench.advance(t - bench.t), after_tick, telemetry=telemetry))
        result = recorder.result()
        if telemetry is not None and telemetry.files:
            print(f"recording: {', '.join(str(p) for p in telemetry.files)}")
        _print_result(result)
        _say_if_late(control.stats, args.speed_up)
        if control.interrupted_by:
            sig = control.interrupted_by[0]
            print(f"stopped by {sig.name} before the course was done: the figures cover the part that ran")
            return 128 + int(sig)
    if plot_out is not None:
        from pfd.evaluation.plots import plot_trial

        with writing(plot_out, "--plot"):
            print(f"plot: {plot_trial(course, result, plot_out, f'pfd sim: {cfg.algorithm} on {course.name}, seed {cfg.sim.seed}')}")
    return 0


def cmd_trial(args: argparse.Namespace) -> int:
    tqdm = require("tqdm", "pfd trial").tqdm
    from pfd.evaluation.trials import format_table, report, run_trials
    from pfd.pipeline_setup import build_pipeline
    from pfd.sim_drivers.course import load_course

    if args.trials < 1:
        raise ConfigError("--trials", "", "must be at least 1")
    if args.jobs < 0:
        raise ConfigError("--jobs", "", f"must be 0 (one per core) or more, got {args.jobs}")
    cfg = _config(args)
    course = load_course(args.course, robot_width=float(cfg.robot.width))
    build_pipeline(course, cfg, cfg.sim.seed)  # a map or start pose that does not fit fails here, before any trial
    # Where the results go is checked before the trials run, not after.
    json_out = file_to_write(args.json, "--json") if args.json else None
    if args.plot_dir:
        require("matplotlib", "--plot-dir")
    plots = folder_to_fill(args.plot_dir, "--plot-dir") if args.plot_dir else None
    plot_files = [file_in(plots, f"{course.name}-seed{cfg.sim.seed + i}.png", "--plot-dir") for i in range(args.trials)] if plots else []
    bar = tqdm(total=args.trials, unit="trial", desc=f"{cfg.algorithm} on {course.name}", disable=args.no_progress or None, file=sys.stderr)

    def done(result: object) -> None:
        bar.update(1)

    jobs = args.jobs if args.jobs > 0 else min(args.trials, os.cpu_count() or 1)
    results = run_trials(course, cfg, args.trials, cfg.sim.seed, jobs=jobs, on_result=done)
    bar.close()
    print(format_table(cfg.algorithm, course, results, cfg.follower.follow_distance))
    if json_out is not None:
        with writing(json_out, "--json"):
            json_out.write_text(json.dumps(report(cfg.algorithm, course, results), indent=2) + "\n")
        print(f"json: {args.json}")
    if plots is not None:
        from pfd.evaluation.plots import plot_trial

        for r, out in zip(results, plot_files):
            with writing(out, "--plot-dir"):
                plot_trial(course, r, out, f"{cfg.algorithm} on {course.name}, seed {r.seed}")
        print(f"plots: {args.plot_dir}")
    return 0


def cmd_detect(args: argparse.Namespace) -> int:
    import numpy as np

    from pfd.evaluation.detection_scores import score_frame, total
    from pfd.formats.captures import list_captures, read_calibration, tilt_from_deg
    from pfd.perception.close_range import nearest_blob
    from pfd.perception.detector import detect
    from pfd.perception.floor import Floor

    cfg = _config(args)
    if args.camera_height is not None:
        in_range(args.camera_height, "--camera-height", *CAMERA_HEIGHT, "m")
    tilt = None if args.tilt_deg is None else tilt_from_deg(args.tilt_deg, "--tilt-deg")
    calibration = None if args.intrinsics is None else read_calibration(args.intrinsics)
    captures = [c for path in args.paths for c in list_captures(path, calibration)]  # every input checked before any is used
    scores = []
    untrusted = 0
    for capture in captures:
        frame = capture.frame()
        height = _first(args.camera_height, capture.camera_height, cfg.robot.camera_height)
        prior_tilt = _first(tilt, capture.tilt, cfg.robot.camera_tilt)
        found = detect(frame, Floor.from_mount(height, prior_tilt), cfg.detector)
        with np.errstate(invalid="ignore"):
            valid = int(np.count_nonzero(np.isfinite(frame.depth_m) & (frame.depth_m > 0)))
        problem = _untrusted_frame(valid, found.floor.fitted or not cfg.detector.floor_fit, height, prior_tilt)
        if problem:
            untrusted += 1
            print(f"pfd: error: {capture.name}: {problem}", file=sys.stderr)
        blob = nearest_blob(frame, cfg.detector, tilt=found.floor.tilt)
        score = None
        if capture.people is not None:
            score = score_frame([(p.x, p.y) for p in found.people], [(t.x, t.y) for t in capture.people])
            scores.append(score)
        size = [frame.intrinsics.width, frame.intrinsics.height]
        if args.json:
            doc = {
                "file": capture.name,
                "size": size,
                "valid_pixels": valid,
                "prior": {"height_m": round(height, 3), "tilt_deg": round(math.degrees(prior_tilt), 2)},
                "floor": found.floor.as_json(),
                "people": [p.as_json() for p in found.people],
                "nearest_blob": None if blob is None else blob.as_json(),
            }
            if score is not None:
                doc["score"] = score.as_json()
            print(json.dumps(doc))
            continue
        print(f"{capture.name}: {size[0]}x{size[1]}, {valid} valid depth pixels")
        print(f"  floor: {found.floor.describe()}; prior {height:.2f} m, tilt {math.degrees(prior_tilt):+.1f} deg")
        print(f"  {len(found.people)} {'person' if len(found.people) == 1 else 'people'}")
        for p in found.people:
            print(f"    x={p.x:.2f} m, y={p.y:+.2f} m on the floor, {p.height:.2f} m tall" + (", partly out of view" if p.partial else ""))
        print("  nearest blob: " + ("none" if blob is None else blob.describe()))
        if score is not None:
            errors = ", ".join(f"{100 * m.error:.0f}" for m in score.matches)
            print(f"  score: {score.found} of {score.people} found" + (f" (position error {errors} cm)" if errors else "") + f", {score.false} false")
    if scores:
        totals = total(scores)
        print(json.dumps({"summary": totals.as_json()}) if args.json else f"scores over {totals.describe()}")
    return 2 if untrusted else 0


def _untrusted_frame(valid_pixels: int, floor_known: bool, height: float, tilt: float) -> str:
    """Why a frame's detections cannot be trusted (empty when they can): no depth at all, or no floor in
    view to measure heights on (the mount's prior was used instead, though the floor fit is on)."""
    if valid_pixels == 0:
        return "no valid depth in the frame (every pixel NaN, zero or negative): nothing to detect on"
    if not floor_known:
        return f"no floor in view: heights were measured from the prior (camera {height:.2f} m up, tilt {math.degrees(tilt):+.1f} deg), not from the frame"
    return ""


def _first(*values: float | None) -> float:
    """The first value given: the command line's, the capture's, the configuration's."""
    return float(next(v for v in values if v is not None))


def _diag_config(args: argparse.Namespace) -> PfdConfig:
    cfg = load_config(args.config)
    section: dict[str, object] = {}
    if args.device == "robulab":
        if args.emulate:  # the emulator listens on loopback; bind any free port next to it
            section.update(host="127.0.0.1", local_host="127.0.0.1", local_port=0)
        for key, value in (("host", args.host), ("port", args.port), ("local_port", args.local_port)):
            if value is not None:
                section[key] = value
        return with_overrides(cfg, robulab=section) if section else cfg
    if args.device == "kinect":
        if args.replay:
            section.update(backend="replay", replay_path=args.replay)
        elif args.backend:
            section["backend"] = args.backend
        if args.emulate:
            section["backend"] = "kinect2"
        return with_overrides(cfg, kinect=section) if section else cfg
    if args.port:
        section["port"] = args.port
    if args.device == "biclops":
        if args.baud is not None:
            section["power_on_baud"] = args.baud
        if args.counts_per_rev is not None:
            section["pan_counts_per_rev"] = args.counts_per_rev
        elif args.emulate and not cfg.biclops.pan_counts_per_rev:
            from pfd.evaluation.emulated_world import EMULATED_COUNTS_PER_REV

            section["pan_counts_per_rev"] = EMULATED_COUNTS_PER_REV
        if not args.scan_baud:
            section["baud_search"] = [section.get("power_on_baud", cfg.biclops.power_on_baud)]
    elif args.baud is not None:
        section["baud"] = args.baud
        if args.baud not in cfg.s300.allowed_bauds:
            raise ConfigError("--baud", "", f"{args.baud} is not one of s300.allowed_bauds {cfg.s300.allowed_bauds}")
    return with_overrides(cfg, **{args.device: section}) if section else cfg


def _emulator(args: argparse.Namespace, cfg: PfdConfig):
    """The device's emulator, not yet started, with the port it serves: the serial devices behind an
    in-process port on a virtual clock (a diagnostic then runs at once and the same every time)."""
    if args.device == "biclops":
        from pfd.evaluation.emulated_world import biclops_core
        from pfd.sim_drivers.biclops_emulator import InProcessBiclopsEmulator
        from pfd.sim_drivers.virtual_clock import VirtualClock

        return InProcessBiclopsEmulator(biclops_core(cfg), clock=VirtualClock())
    if args.device == "kinect":
        from pfd.sim_drivers.camera_emulator import world_camera_emulator

        return world_camera_emulator(cfg)
    if args.device == "robulab":
        from pfd.evaluation.emulated_world import drive_properties
        from pfd.sim_drivers.robulab_emulator import PureEmulatorCore, UdpPureEmulator

        return UdpPureEmulator(PureEmulatorCore(props=drive_properties(cfg)))
    from pfd.sim_drivers.s300_emulator import InProcessS300Emulator, room_scene
    from pfd.sim_drivers.virtual_clock import VirtualClock

    return InProcessS300Emulator(room_scene(6.0, 4.0, x=-1.0, y=0.5), clock=VirtualClock(), baud=cfg.s300.baud)


def _print_report(report: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(report))
        return
    for key, value in report.items():
        if isinstance(value, dict):
            value = "  ".join(f"{k} {v}" for k, v in value.items())
        print(f"{key.replace('_', ' ')}: {value}")


def _start_emulator(args: argparse.Namespace, cfg: PfdConfig, emulator=None):
    """Start the device's emulator (``emulator``, or the device's usual one); the configuration pointed at it."""
    emulator = emulator if emulator is not None else _emulator(args, cfg)
    emulator.start()
    if args.device == "robulab":
        cfg = with_overrides(cfg, robulab={"port": emulator.address[1]})
    elif args.device != "kinect":
        cfg = with_overrides(cfg, **{args.device: {"port": emulator.port}})
    return emulator, cfg


def _port_timing(port: str) -> dict[str, Any]:
    """The clock and sleeper keywords for a driver on ``port``: an in-process emulator's virtual clock, or none."""
    from pfd.sim_drivers.inproc_link import clock_for

    clock = clock_for(port)
    return {} if clock is None else {"clock": clock, "sleeper": clock}


def _paced(diagnose: Callable[..., dict[str, Any]], port: str) -> dict[str, Any]:
    """Run a diagnostic whose driver reads in a thread of its own: on an emulator's virtual clock, in a
    thread of its own too while this one lets the clock run (so the reader moves it only this far)."""
    timing = _port_timing(port)
    if not timing:
        return diagnose()
    return asyncio.run(timing["clock"].pace(asyncio.to_thread(diagnose, **timing), last=True))


def _bringup_emulator(step: str, cfg: PfdConfig):
    """For the laser and the camera, an emulated scene set up as the step asks: someone on the robot's left."""
    if step == "laser":
        from pfd.sim_drivers.s300_emulator import PtyS300Emulator
        from pfd.sim_drivers.s300_scenes import person_scene

        return PtyS300Emulator(person_scene(lambda t: (0.3, 1.0), room=(8.0, 10.0)), baud=cfg.s300.baud)
    if step == "kinect":
        from pfd.sim_drivers.camera_emulator import WorldCameraEmulator
        from pfd.sim_drivers.course import course_from_dict

        course = course_from_dict(
            {
                "name": "bring-up",
                "wall": [{"points": [[-4.0, -3.0], [5.0, -3.0], [5.0, 3.0], [-4.0, 3.0], [-4.0, -3.0]]}],
                "person": {"path": [[-3.0, 0.0], [-3.5, 0.0]], "speed": 0.5},  # behind the camera: the one on the left is alone in view
                "standing": [{"position": [1.3, 0.5], "heading": 3.1416}],
                "robot": {"pose": [0.0, 0.0, 0.0]},
            },
            "bring-up",
        )
        return WorldCameraEmulator(cfg, course)
    return None


BRINGUP_DEVICES = {"laser": "s300", "pan": "biclops", "kinect": "kinect", "base": "robulab", "estop": "robulab"}


def cmd_bringup(args: argparse.Namespace) -> int:
    """`pfd diag bringup [STEP]`: the checklist, or one step of it against its device (or its emulator)."""
    from pfd.diag.bringup import checklist, run_step

    if args.step is None:
        steps = checklist()
        if args.json:
            print(json.dumps({"steps": steps}))
        else:
            print("First run on the robot, wheels off the ground: one command a step, in this order.")
            for k, s in enumerate(steps, 1):
                print(f"{k}. {s['title']}: {s['command']}\n   setup: {s['setup']}\n   look for: {s['look_for']}")
        return 0
    device = BRINGUP_DEVICES[args.step]
    dargs = argparse.Namespace(
        device=device, config=args.config, emulate=args.emulate, host=None, port=None, local_port=None, replay=None, backend=None,
        baud=None, counts_per_rev=None, scan_baud=False,
    )  # fmt: skip
    cfg = _diag_config(dargs)
    emulator = None
    try:
        if args.emulate:
            emulator, cfg = _start_emulator(dargs, cfg, _bringup_emulator(args.step, cfg))
        report = run_step(args.step, cfg, **_port_timing(cfg.biclops.port if device == "biclops" else ""))
    finally:
        if emulator is not None:
            emulator.stop()
    if args.json:
        print(json.dumps(report))
    else:
        print(f"{report['title']}: {report['verdict']} -> {'as it should be' if report['ok'] else 'NOT as it should be'}")
        print(f"  setup: {report['setup']}\n  look for: {report['look_for']}")
        for key, value in report.items():
            if key not in ("step", "title", "setup", "look_for", "verdict", "ok"):
                print(f"  {key.replace('_', ' ')}: {value}")
    return 0 if report["ok"] else 1


def cmd_diag(args: argparse.Namespace) -> int:
    if args.device == "bringup":
        return cmd_bringup(args)
    cfg = _diag_config(args)
    emulator = None
    if args.emulate:
        emulator, cfg = _start_emulator(args, cfg)
    section = getattr(cfg, args.device)
    try:
        if args.device == "kinect":
            from pfd.diag.kinect import diagnose_kinect

            report = diagnose_kinect(cfg, frames=max(1, args.frames))
        elif args.device == "robulab":
            from pfd.diag.robulab import diagnose_robulab

            report = diagnose_robulab(cfg)
        elif args.device == "biclops":
            from pfd.diag.biclops import diagnose_biclops

            report = diagnose_biclops(cfg, home=args.home, sweep=args.sweep, **_port_timing(section.port))
        else:
            from pfd.diag.s300 import diagnose_s300

            count, plot = int(in_range(args.count, "--count", 1, 100_000)), _plot_file(args.plot, "--plot")
            report = _paced(functools.partial(diagnose_s300, cfg, count=count, plot=plot), section.port)
    except PfdError as exc:
        if not args.json:
            raise
        if args.device == "kinect":
            failed = {"ok": False, "backend": section.backend, "error": str(exc)}
        elif args.device == "robulab":
            failed = {"ok": False, "host": section.host, "port": section.port, "error": str(exc)}
        else:
            baud = section.power_on_baud if args.device == "biclops" else section.baud
            failed = {"ok": False, "port": section.port, "baud": baud, "error": str(exc)}
        _print_report(failed, True)
        return 2 if isinstance(exc, (ConfigError, DataFormatError)) else 1
    finally:
        if emulator is not None:
            emulator.stop()
    if emulator is not None:
        key = {"kinect": "backend", "robulab": "host"}.get(args.device, "port")
        report[key] = f"{report[key]} (emulated)"
    _print_report(report, args.json)
    return 0 if report["ok"] else 1


def cmd_map(args: argparse.Namespace) -> int:
    from pfd.formats.map_tools import map_png, map_summary
    from pfd.formats.map_server import load_map, save_map
    from pfd.navigation.site_map import MAX_MAP_CELLS, course_map_shape, render_course

    if args.map_command == "render":
        from pfd.sim_drivers.course import load_course

        in_range(args.resolution, "--resolution", *MAP_RESOLUTION, "m")
        cfg = _config(args)
        course = load_course(args.course, robot_width=float(cfg.robot.width))
        rows, cols = course_map_shape(course, args.resolution)
        if rows * cols > MAX_MAP_CELLS:
            raise ConfigError("--resolution", "", f"{args.resolution:g} m cells make a {cols} x {rows} map of {course.name}: more than {MAX_MAP_CELLS} cells; use larger ones")
        folder = folder_to_fill(args.out, "--out")
        yaml_out = file_in(folder, f"{course.name}.yaml", "--out")
        file_in(folder, f"{course.name}.{args.format}", "--out")  # the image beside it
        occupancy = render_course(course, resolution=args.resolution, height=float(cfg.robot.laser_height))
        with writing(yaml_out, "--out"):
            path = save_map(occupancy, yaml_out, image=args.format)
        print(f"{path}: {occupancy.shape[1]} x {occupancy.shape[0]} cells at {args.resolution} m")
        return 0
    png_out = _plot_file(args.png, "--png")
    occupancy = load_map(args.file)
    summary = map_summary(occupancy)
    if png_out is not None:
        with writing(png_out, "--png"):
            summary["png"] = str(map_png(occupancy, png_out))
    _print_report(summary, args.json)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from pfd.daemon.robot import main as run_main

    return run_main(_config(args), record=args.record, live=args.live, dry_run=args.dry_run, status_socket=args.status_socket)


def cmd_replay(args: argparse.Namespace) -> int:
    from pfd.evaluation.replay import replay
    from pfd.sim_drivers.course import load_course

    report = replay(args.file, load_config(args.config) if args.config else None, load_course(args.course) if args.course else None)
    if report.truncated:
        print(f"pfd: warning: {args.file} ends early (its writer was stopped abruptly); replaying the {report.ticks} ticks it holds", file=sys.stderr)
    if report.skipped_chunks:
        print(f"pfd: warning: {args.file}: {report.skipped_chunks} damaged chunk(s) passed over; replaying the {report.ticks} ticks before and after them", file=sys.stderr)
    summary = {
        "ticks": report.ticks,
        "duration_s": round(report.duration_s, 3),
        "same_commands": report.same_commands,
        "max_command_difference": report.max_difference,
        "loss_of_track_events": report.loss_of_track_events,
        "truncated": report.truncated,
        "skipped_chunks": report.skipped_chunks,
    }
    if report.result is not None:
        r = report.result
        summary |= {"completion_ratio": r.completion_ratio, "length_ratio": r.length_ratio, "path_error_mean_m": r.path_error_mean_m, "path_error_max_m": r.path_error_max_m}
    if args.json:
        print(json.dumps(summary))
        return 0
    print(
        f"{report.source}: {report.ticks} ticks ({report.duration_s:.1f} s) replayed in {report.wall_time_s:.1f} s; "
        f"commands as recorded in {report.same_commands} of {report.ticks} ticks (largest difference {report.max_difference:.3g}); "
        f"loss-of-track {report.loss_of_track_events}"
    )
    if report.result is not None:
        r = report.result
        print(
            f"completion {r.completion_ratio * 100:.2f} %  length ratio {r.length_ratio * 100:.1f} %  "
            f"{r.path_error_text()} (from the recorded ground truth)"
        )
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from pfd.daemon.status import (
        StatusUnavailableError,
        read_status,
        state_from_journal,
    )

    try:
        snapshot = read_status(args.status_socket or _config(args).service.status_socket)
    except StatusUnavailableError as exc:
        last = state_from_journal()
        if last is None:
            raise
        print(printable(f"pfd: {exc}; the journal's last state ({last.get('timestamp', '?')}): {last.get('state')}" + (f": {last['reason']}" if last.get("reason") else "")))
        return 3
    if args.json:
        print(json.dumps(snapshot))
        return 0
    print(_status_lines(snapshot))
    return 0


def _status_lines(snapshot: dict[str, object]) -> str:
    """`pfd status` for people: the daemon's answer, every string of it made printable (no escape sequence
    from the socket reaches the terminal), numbers shown only where they are numbers."""
    reason = snapshot.get("reason")
    lines = [f"pfd {printable(snapshot.get('state', '?'))}" + (f": {printable(reason)}" if reason else "")]
    engagement = snapshot.get("engagement")
    if isinstance(engagement, dict) and engagement:
        signature = engagement.get("signature")
        body = ""
        if isinstance(signature, dict) and signature.get("frames"):
            height, width = signature.get("height_m"), signature.get("shoulder_width_m")
            if isinstance(height, (int, float)) and isinstance(width, (int, float)):
                body = f", {height:.2f} m tall, {width:.2f} m across the shoulders"
        how = engagement.get("how")
        lines.append(f"  target: {printable(engagement.get('state'))}" + (f" (engaged by {printable(how)}{body})" if how else ""))
    for key in ("algorithm", "dry_run", "mode", "stop_reason", "person", "track_id", "loss_events", "ticks", "held_ticks", "overruns", "failures", "max_lateness_s", "recording"):
        if snapshot.get(key) not in (None, ""):
            lines.append(f"  {key}: {printable(snapshot[key])}")
    return "\n".join(lines)


def cmd_request(args: argparse.Namespace) -> int:
    """`pfd follow` and `pfd release`: one request to the running daemon."""
    from pfd.daemon.status import read_status

    answer = read_status(args.status_socket or _config(args).service.status_socket, request=args.command)
    if args.json:
        print(json.dumps(answer))
    elif answer.get("ok"):
        what = "follow the nearest person in front" if args.command == "follow" else "release the target"
        print(f"pfd: asked to {what}; {answer.get('note', '')}")
    else:
        print(f"pfd: error: {answer.get('error', 'the daemon refused the request')}", file=sys.stderr)
    return 0 if answer.get("ok") else 1


COMMANDS = {
    "config": cmd_config, "run": cmd_run, "replay": cmd_replay, "status": cmd_status, "follow": cmd_request, "release": cmd_request,
    "sim": cmd_sim, "trial": cmd_trial, "detect": cmd_detect, "diag": cmd_diag, "map": cmd_map,
}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level, json=args.log_json)
    keep_arrays_in_heap()
    try:
        return COMMANDS[args.command](args)
    except (ConfigError, DataFormatError, MissingExtraError) as exc:
        print(f"pfd: error: {printable(exc)}", file=sys.stderr)
        return 2
    except PfdError as exc:
        print(f"pfd: error: {printable(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
