"""`pfd replay`: the pipeline re-run on a recording, tick by tick, with the detections it recorded.

The recorded inputs are fed to a fresh pipeline built from the recorded configuration (or another one,
to try a change on real data); the depth detector is replaced by the detections recorded for each frame,
so a recording needs no depth images to be replayed. With the same configuration the replayed commands
must equal the recorded ones: the pipeline is deterministic, and a difference points at a change in the
code since the recording. A recording of a simulated run carries the ground truth: the replay then
reports the paper's metrics as a trial does (collisions excepted: they are the world's, not recorded).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pfd.config import PfdConfig
from pfd.formats.mcap_recording import RecordedTick, read_recording
from pfd.core.readings import DepthFrame
from pfd.evaluation.trials import TrialResult, trial_result
from pfd.errors import DataFormatError, PfdError
from pfd.geometry import FloatArray
from pfd.pipeline_setup import build_pipeline
from pfd.sim_drivers.course import Course, load_course

COMMAND_TOLERANCE = 1e-9
"""Replayed and recorded commands closer than this count as the same (they are floats written as JSON)."""


@dataclass(frozen=True)
class ReplayReport:
    """What a replay found."""

    source: str
    ticks: int
    duration_s: float
    same_commands: int  # ticks whose v, omega and pan rate equal the recording's
    max_difference: float  # the largest |replayed - recorded| over v, omega and the pan rate
    truncated: bool
    loss_of_track_events: int
    result: TrialResult | None  # the metrics, when the recording holds the ground truth of a simulated run
    wall_time_s: float
    skipped_chunks: int = 0  # damaged chunks passed over, the ticks before and after them replayed


class _RecordedDetections:
    """The pipeline's detector during a replay: the detections recorded in the tick being replayed."""

    def __init__(self) -> None:
        self.current: FloatArray | None = None

    def __call__(self, frame: DepthFrame, expected: tuple[float, float] | None = None) -> FloatArray:
        return self.current if self.current is not None else np.zeros((0, 2))


def _difference(tick: RecordedTick, v: float, omega: float, pan_rate: float) -> float:
    out = tick.outputs
    return max(abs(v - out["v"]), abs(omega - out["omega"]), abs(pan_rate - out["pan_rate"]))


def _course_name(recorded: str) -> str | None:
    """The name of the course a recording names (a built-in's name or a course file), None if it cannot be read."""
    try:
        return load_course(recorded).name
    except PfdError:
        return None


def replay(source: str | Path, cfg: PfdConfig | None = None, course: Course | None = None) -> ReplayReport:
    """Re-run the pipeline on the recording at ``source`` (a file or a directory of rotated files)."""
    started = time.perf_counter()
    recording = read_recording(source)
    cfg = cfg if cfg is not None else recording.config()
    meta = recording.metadata
    recorded = meta.get("course")
    if course is None and recorded:
        course = load_course(recorded)
    elif course is not None and recorded and (name := _course_name(recorded)) not in (None, course.name):
        raise DataFormatError(f"{source}: recorded on the course {name!r}, not {course.name!r}: its metrics would be against the wrong path")
    seed = meta.get("seed", "0")
    if not seed.isdigit():
        raise DataFormatError(f"{source}: the recording's seed {seed!r} is not a number")
    detections = _RecordedDetections()
    pipeline = build_pipeline(course, cfg, int(seed))
    pipeline.detector = detections
    ticks = same = 0
    worst = 0.0
    first_t = last_t = None
    for tick in recording.ticks():
        detections.current = tick.detections_fk
        out = pipeline.step(tick.inputs)
        diff = _difference(tick, out.v, out.omega, out.pan_rate)
        same += diff <= COMMAND_TOLERANCE
        worst = max(worst, diff)
        ticks += 1
        first_t = tick.inputs.t if first_t is None else first_t
        last_t = tick.inputs.t
    duration = 0.0 if first_t is None or last_t is None else last_t - first_t
    result = None
    truth = recording.truth()
    if course is not None and truth:
        robot = np.array([[s.robot.x, s.robot.y] for s in truth])
        person = np.array([s.person if s.person is not None else [np.nan, np.nan] for s in truth])
        result = trial_result(
            course, cfg, int(seed), robot, person[np.all(np.isfinite(person), axis=1)],
            loss_of_track_events=pipeline.tracker.loss_events, collisions=0, sim_time_s=duration,
            wall_time_s=time.perf_counter() - started,
        )  # fmt: skip
    return ReplayReport(
        str(source), ticks, duration, same, worst, recording.truncated, pipeline.tracker.loss_events, result, time.perf_counter() - started,
        recording.skipped_chunks,
    )  # fmt: skip
