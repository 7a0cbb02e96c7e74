"""Headless trials on the simulated clock, and the ground-truth record shared with `pfd sim`.

A trial is the daemon's own tick (``ControlLoop.tick``: read the twins, run the pipeline, send the
commands) driven by a simulated clock as fast as the machine allows, with the world stepped between
ticks. The same :class:`TrialRecorder` records ground truth for `pfd sim`, which runs the real asyncio
loop in scaled real time, so both report the same metrics.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pfd.allocator import keep_arrays_in_heap
from pfd.config import PfdConfig
from pfd.daemon.loop import ControlLoop, Devices
from pfd.evaluation.metrics import (
    Summary,
    completion_ratio,
    decimate_path,
    length_ratio,
    path_errors,
    pursuit_ratio,
)
from pfd.geometry import FloatArray, Pose2D
from pfd.log import get_logger
from pfd.pipeline import FollowPipeline, TickOutputs
from pfd.pipeline_setup import build_pipeline
from pfd.sim_drivers.course import Course
from pfd.sim_drivers.twins import SimBench
from pfd.sim_drivers.world import World

log = get_logger("trial")

METRICS = (
    "completion_ratio",
    "loss_of_track_events",
    "length_ratio",
    "path_error_mean_m",
    "path_error_max_m",
    "collisions",
    "stalls",
    "sim_time_s",
    "wall_time_s",
)

ADAPTIVE_METRICS = ("localization_error_mean_m", "replans")

STANDSTILL_V = 1e-3  # m/s: slower than this the robot counts as stopped


@dataclass
class TrialResult:
    """One trial's metrics (the JSON fields) and the paths they were computed from."""

    seed: int
    completion_ratio: float
    loss_of_track_events: int
    length_ratio: float
    path_error_mean_m: float
    path_error_max_m: float
    collisions: int
    sim_time_s: float
    wall_time_s: float
    robot_path: FloatArray = field(repr=False)
    person_path: FloatArray = field(repr=False)
    errors: FloatArray = field(repr=False)
    localization_error_mean_m: float = math.nan  # adaptive only: localized pose against the truth
    replans: int = 0  # adaptive only: paths planned
    plans: list[FloatArray] = field(default_factory=list, repr=False)  # adaptive only: each new follower path
    stalls: int = 0  # times the robot, meant to follow, crept for over 2 s (pfd.pipeline.STALL_S)

    @property
    def adaptive(self) -> bool:
        return not math.isnan(self.localization_error_mean_m)

    def path_error_text(self, digits: int = 2) -> str:
        """The path error as people read it: "mean M cm max X cm", or why there is none."""
        if math.isnan(self.path_error_mean_m):
            return "path error not measured (the robot never joined the person's path)"
        return f"path error mean {self.path_error_mean_m * 100:.{digits}f} cm max {self.path_error_max_m * 100:.{digits}f} cm"

    def as_json(self) -> dict[str, float | int]:
        d = asdict(self)
        return {k: d[k] for k in ("seed", *METRICS, *(ADAPTIVE_METRICS if self.adaptive else ()))}


def build_bench(course: Course, cfg: PfdConfig, seed: int, render_stride: int | None = None) -> tuple[SimBench, Devices]:
    """A seeded world with its four twins."""
    if course.person.start_after < cfg.tracking.engage_s:
        log.warning(
            "the person starts walking before they can engage by standing still: the robot will not follow",
            course=course.name, start_after_s=course.person.start_after, engage_s=cfg.tracking.engage_s,
            fix="give the course's [person] a start_after of at least tracking.engage_s",
        )  # fmt: skip
    bench = SimBench(World(course, cfg, seed), cfg, render_stride)
    return bench, Devices(pan=bench.pan, laser=bench.laser, camera=bench.camera, base=bench.base)


class TrialRecorder:
    """Ground truth of a run, its end condition and its metrics."""

    def __init__(
        self,
        course: Course,
        cfg: PfdConfig,
        world: World,
        seed: int,
        loss_events: Callable[[], int],
        replans: Callable[[], int] | None = None,
        stalls: Callable[[], int] = lambda: 0,
    ) -> None:
        """``loss_events``, ``stalls`` (and ``replans``, adaptive mode) read the pipeline's counters,
        wherever it runs."""
        self.course, self.cfg, self.world, self.seed = course, cfg, world, seed
        self._loss_events = loss_events
        self._stalls = stalls
        self._replans = replans
        self._localization_errors: list[float] = []
        self._plans: list[FloatArray] = []
        self._robot: list[tuple[float, float]] = []
        self._person: list[tuple[float, float]] = []
        self._still_since: float | None = None
        self._wall_start = time.perf_counter()

    @classmethod
    def for_pipeline(cls, course: Course, cfg: PfdConfig, world: World, seed: int, pipeline: FollowPipeline) -> TrialRecorder:
        """A recorder reading the loss-of-track, stall (and, adaptive, re-plan) counters of a pipeline in this process."""
        navigator = pipeline.navigator
        replans = (lambda: navigator.replanner.replans) if navigator is not None else None
        return cls(course, cfg, world, seed, lambda: pipeline.tracker.loss_events, replans, lambda: pipeline.stall_events)

    def record_tick(self, out: TickOutputs) -> bool:
        """:meth:`record` for a tick of a pipeline in this process: its speed, pose estimate and new plan."""
        localized = out.localization.pose if out.localization is not None else None
        return self.record(out.v, localized, out.new_path if out.replanned else None)

    def record(self, commanded_v: float, localized: Pose2D | None = None, plan: FloatArray | None = None) -> bool:
        """Record the truth after a tick (``commanded_v``: the speed just sent; ``localized``: the adaptive
        strategy's pose estimate; ``plan``: the path it just gave the follower); False once the run is over."""
        world = self.world
        pose = world.robot_pose
        if localized is not None:
            self._localization_errors.append(math.hypot(localized.x - pose.x, localized.y - pose.y))
        if plan is not None:
            self._plans.append(np.array(plan, dtype=float))
        self._robot.append((pose.x, pose.y))
        self._person.append(tuple(world.person_position))
        if world.elapsed >= self.cfg.sim.max_time_s:
            return False
        if world.person_finished and abs(world.robot_twist.v) < STANDSTILL_V and abs(commanded_v) < STANDSTILL_V:
            self._still_since = world.t if self._still_since is None else self._still_since
            return world.t - self._still_since < self.cfg.sim.settle_s
        self._still_since = None
        return True

    def result(self) -> TrialResult:
        world = self.world
        return trial_result(
            self.course,
            self.cfg,
            self.seed,
            np.array(self._robot),
            np.array(self._person),
            loss_of_track_events=int(self._loss_events()),
            collisions=int(world.collisions),
            stalls=int(self._stalls()),
            sim_time_s=float(world.elapsed),
            wall_time_s=time.perf_counter() - self._wall_start,
            localization_errors=self._localization_errors,
            replans=int(self._replans()) if self._replans is not None else 0,
            plans=self._plans,
        )


def trial_result(
    course: Course,
    cfg: PfdConfig,
    seed: int,
    robot_xy: FloatArray,
    person_xy: FloatArray,
    *,
    loss_of_track_events: int,
    collisions: int,
    sim_time_s: float,
    wall_time_s: float,
    localization_errors: list[float] | tuple[float, ...] = (),
    replans: int = 0,
    plans: list[FloatArray] | tuple[FloatArray, ...] = (),
    stalls: int = 0,
) -> TrialResult:
    """The paper's metrics of a run from the true robot and person positions, tick by tick (a trial, or a
    replayed recording of one)."""
    robot = decimate_path(np.asarray(robot_xy, dtype=float).reshape(-1, 2))
    person = decimate_path(np.asarray(person_xy, dtype=float).reshape(-1, 2))
    ground = course.person.path
    errors = path_errors(robot, ground)
    return TrialResult(
        seed=seed,
        completion_ratio=completion_ratio(ground, robot[-1], float(cfg.follower.follow_distance)),
        loss_of_track_events=loss_of_track_events,
        length_ratio=length_ratio(robot, person),
        path_error_mean_m=float(errors.mean()) if len(errors) else math.nan,  # never on the path: not measured
        path_error_max_m=float(errors.max()) if len(errors) else math.nan,
        collisions=collisions,
        sim_time_s=sim_time_s,
        wall_time_s=wall_time_s,
        robot_path=robot,
        person_path=person,
        errors=errors,
        localization_error_mean_m=float(np.mean(localization_errors)) if len(localization_errors) else math.nan,
        replans=replans,
        plans=list(plans),
        stalls=stalls,
    )


def run_trial(
    course: Course,
    cfg: PfdConfig,
    seed: int,
    render_stride: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> TrialResult:
    """Run one headless trial on the simulated clock and return its metrics."""
    bench, devices = build_bench(course, cfg, seed, render_stride)
    pipeline = build_pipeline(course, cfg, seed)
    recorder = TrialRecorder.for_pipeline(course, cfg, bench.world, seed, pipeline)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    devices.pan.home()
    period = 1.0 / cfg.loop.rate_hz
    k = 0
    while True:
        out = loop.tick(k * period)
        if not recorder.record_tick(out):
            break
        k += 1
        if progress is not None and k % int(cfg.loop.rate_hz) == 0:
            progress(bench.t)
    return recorder.result()


def _run_one(args: tuple[Course, PfdConfig, int, int | None]) -> TrialResult:
    return run_trial(*args)


def run_trials(
    course: Course,
    cfg: PfdConfig,
    trials: int,
    seed: int,
    render_stride: int | None = None,
    jobs: int = 1,
    on_result: Callable[[TrialResult], None] | None = None,
) -> list[TrialResult]:
    """Run ``trials`` trials with seeds seed, seed+1, ...; in ``jobs`` processes when jobs > 1."""
    args = [(course, cfg, seed + i, render_stride) for i in range(trials)]
    results: list[TrialResult] = []
    if jobs <= 1:
        for a in args:
            results.append(_run_one(a))
            if on_result:
                on_result(results[-1])
        return results
    with ProcessPoolExecutor(max_workers=jobs, initializer=keep_arrays_in_heap) as pool:
        for r in pool.map(_run_one, args):
            results.append(r)
            if on_result:
                on_result(r)
    return results


def summarize(results: list[TrialResult]) -> dict[str, dict[str, float]]:
    """The paper's columns (average, max, min, standard deviation) for every metric."""
    adaptive = ADAPTIVE_METRICS if results and results[0].adaptive else ()
    summary = {m: Summary.of([getattr(r, m) for r in results]).as_dict() for m in (*METRICS, *adaptive)}
    pooled = np.concatenate([r.errors for r in results]) if results else np.zeros(0)
    summary["path_error_m"] = Summary.of(pooled).as_dict() if len(pooled) else Summary.of([]).as_dict()
    return summary


def report(algorithm: str, course: Course, results: list[TrialResult]) -> dict[str, object]:
    """The JSON document of a set of trials; a metric not measured (NaN) is null, as JSON has no NaN."""
    return _nan_as_null(
        {
            "algorithm": algorithm,
            "course": course.name,
            "trials": [r.as_json() for r in results],
            "summary": summarize(results),
        }
    )


def _nan_as_null(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _nan_as_null(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nan_as_null(v) for v in value]
    return value


def format_table(algorithm: str, course: Course, results: list[TrialResult], follow_distance: float | None = None) -> str:
    """The paper's Table I layout: one row per metric, average / max / min / standard deviation.

    With ``follow_distance``, adaptive results end with the course's pursuit ratio at that distance (the
    length ratio to compare theirs with, see :func:`~pfd.evaluation.metrics.pursuit_ratio`).
    """
    s = summarize(results)
    rows = [
        ("Path-completion success ratio [%]", "completion_ratio", 100.0),
        ("Number of loss-of-track events per trial", "loss_of_track_events", 1.0),
        ("Robot path length to person path length ratio [%]", "length_ratio", 100.0),
        ("Path error, all 1 cm samples [cm]", "path_error_m", 100.0),
        ("Path error, mean per trial [cm]", "path_error_mean_m", 100.0),
        ("Path error, max per trial [cm]", "path_error_max_m", 100.0),
        ("Collisions per trial", "collisions", 1.0),
        ("Stalls (crept over 2 s while following) per trial", "stalls", 1.0),
    ]
    if results and results[0].adaptive:
        rows += [("Localization error, mean per trial [cm]", "localization_error_mean_m", 100.0), ("Re-plans per trial", "replans", 1.0)]
    width = max(len(r[0]) for r in rows)
    head = f"{algorithm} on {course.name}, {len(results)} trials"
    lines = [head, f"{'':<{width}}  {'Average':>9} {'Max':>9} {'Min':>9} {'Std dev':>9}"]
    for label, key, scale in rows:
        v = s[key]
        lines.append(f"{label:<{width}}  " + " ".join(f"{v[c] * scale:>9.2f}" for c in ("mean", "max", "min", "std")))
    if results and results[0].adaptive and follow_distance is not None:
        ratio = pursuit_ratio(course.person.path, course.robot_pose.position, follow_distance)
        lines.append(
            f"reference: a robot that heads straight for the person whenever they are more than {follow_distance:.2f} m away "
            f"travels {ratio * 100:.1f} % of the marked path (no obstacles in its way)"
        )
    unjoined = sum(1 for r in results if math.isnan(r.path_error_mean_m))
    if unjoined:
        lines.append(f"path error: {unjoined} of {len(results)} trials never joined the person's path (no sample), left out of its figures")
    sim = sum(r.sim_time_s for r in results)
    wall = sum(r.wall_time_s for r in results)
    lines.append(f"simulated {sim:.0f} s in {wall:.1f} s of trial time ({sim / wall if wall else 0:.1f}x real time)")
    return "\n".join(lines)
