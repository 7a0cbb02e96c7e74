"""How often the detector finds simulated people of parts: one person anywhere in view, and groups.

Each case is a frame of the simulated Kinect v2 (pfd's renderer with its artefacts: flying pixels at depth
edges, dark hair and clothes without returns, noise growing with range, dropout) with people of random
stature (1.50-1.95 m), heading, gait phase and pose, drawn from a seed. A person counts as found when a
detection's centre is within MATCH_RADIUS of where they stand. Pure function of the seed: the same cases
every run, so the rates can be asserted in tests and printed by ``benchmarks/bench_detection.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pfd.config import PfdConfig
from pfd.core.readings import KINECT_V2_DEPTH, DepthFrame
from pfd.evaluation.detection_scores import score_frame
from pfd.geometry import Pose2D
from pfd.perception.detector import detect
from pfd.perception.floor import Floor
from pfd.sim_drivers.people import RANDOM_HEIGHTS, Crowd, group_positions
from pfd.sim_drivers.raycast import DARK_CLOTHING_DROPOUT, FLYING_PIXELS, HAIR_DROPOUT, Prisms, Scene, render_depth

MATCH_RADIUS = 0.3
"""A detection's centre this close (m) to where a person stands finds them."""

HALF_FOV = math.atan2(KINECT_V2_DEPTH.cx, KINECT_V2_DEPTH.fx)
"""Half the Kinect v2 depth camera's horizontal field of view (rad, about 35 deg)."""

VERTICAL_HALF_FOV = math.atan2(KINECT_V2_DEPTH.cy, KINECT_V2_DEPTH.fy)
"""Half its vertical field of view (rad, about 29 deg)."""

_EMPTY = Prisms.from_polygons([], 0.0, [])


@dataclass(frozen=True)
class Rate:
    """How many of ``cases`` people were found, and how many detections matched nobody."""

    cases: int
    found: int
    false: int

    @property
    def fraction(self) -> float:
        return self.found / self.cases if self.cases else float("nan")

    def describe(self) -> str:
        return f"{self.found}/{self.cases} found ({100 * self.fraction:.1f} %), {self.false} false detections"


def _frame(cfg: PfdConfig, parts, seed: int) -> DepthFrame:
    """The simulated camera's frame of ``parts`` from the origin, looking along +x, at the configured mount."""
    s = cfg.sim
    stride = cfg.detector.stride
    depth = render_depth(
        Pose2D(), cfg.robot.camera_height, KINECT_V2_DEPTH, Scene(_EMPTY, parts), stride, np.random.default_rng(seed),
        depth_noise_m=s.depth_noise_m, dropout=s.depth_dropout, tilt=cfg.robot.camera_tilt,
        flying_pixels=FLYING_PIXELS, hair_dropout=HAIR_DROPOUT, clothing_dropout=DARK_CLOTHING_DROPOUT,
    )  # fmt: skip
    return DepthFrame(0.0, depth, KINECT_V2_DEPTH.scaled(stride), decimation=stride)


def _head_in_view(cfg: PfdConfig, distance: float, height: float) -> bool:
    """Whether the top of a person standing ``distance`` away is inside the image with a row to spare (the
    head's near side is a head's radius, 0.054 of the stature, nearer than their axis)."""
    rise = height - cfg.robot.camera_height
    return math.atan2(rise, distance - 0.054 * height) + cfg.robot.camera_tilt < VERTICAL_HALF_FOV - math.radians(1.0)


def _score(cfg: PfdConfig, frame: DepthFrame, truth: np.ndarray) -> tuple[int, int]:
    people = detect(frame, Floor.from_mount(cfg.robot.camera_height, cfg.robot.camera_tilt), cfg.detector).people
    score = score_frame([p.centre for p in people], [tuple(t) for t in truth], MATCH_RADIUS)
    return score.found, score.false


def single_person(cfg: PfdConfig, cases: int, seed: int = 0, ranges: tuple[float, float] = (0.8, 4.5)) -> Rate:
    """One person per frame, anywhere in view: range uniform in ``ranges`` (their axis), bearing uniform
    over the field of view less half a shoulder width at that range, stature 1.50-1.95 m, any heading,
    walking (a random gait phase) or standing, one in five with arms out, one in three in dark clothes.
    Positions where the head is above the image (tall people close by) are drawn again: the full-body
    detector cannot measure them, and the pipeline carries them (see :mod:`pfd.pipeline`)."""
    rng = np.random.default_rng(seed)
    found = false = 0
    done = 0
    while done < cases:
        height = float(rng.uniform(*RANDOM_HEIGHTS))
        distance = float(rng.uniform(*ranges))
        if not _head_in_view(cfg, distance, height):
            continue
        margin = math.atan2(0.13 * height, distance)
        bearing = float(rng.uniform(-HALF_FOV + margin, HALF_FOV - margin))
        x, y = distance * math.cos(bearing), distance * math.sin(bearing)
        arms_out = bool(rng.random() < 0.2)
        crowd = Crowd.of([height], arms_out=arms_out, dark_clothes=bool(rng.random() < 1 / 3))
        walking = 0.0 if arms_out or rng.random() < 0.3 else 1.0
        parts = crowd.parts([x], [y], [rng.uniform(-math.pi, math.pi)], [rng.uniform(0, 2 * math.pi)], [walking])
        f, wrong = _score(cfg, _frame(cfg, parts, int(rng.integers(1 << 31))), np.array([[x, y]]))
        found += f
        false += wrong
        done += 1
    return Rate(cases, found, false)


def groups(cfg: PfdConfig, cases: int, seed: int = 0, count: int = 3, spacing: float = 0.55) -> Rate:
    """``count`` people standing shoulder to shoulder (``spacing`` centre to centre), 2-4 m away, facing the
    camera within 30 deg, statures 1.50-1.95 m: a frame is a success when every one of them is found.
    ``Rate.found`` counts such frames of ``cases``."""
    rng = np.random.default_rng(seed)
    frames_ok = false = 0
    for _ in range(cases):
        distance = float(rng.uniform(2.0, 4.0))
        bearing = float(rng.uniform(-0.15, 0.15))
        centre = np.array([distance * math.cos(bearing), distance * math.sin(bearing)])
        facing = math.pi + bearing + float(rng.uniform(-0.5, 0.5))
        where = group_positions(centre, facing, count, spacing)
        crowd = Crowd.of(rng.uniform(*RANDOM_HEIGHTS, count), dark_clothes=rng.random(count) < 1 / 3)
        parts = crowd.parts(where[:, 0], where[:, 1], np.full(count, facing))
        f, wrong = _score(cfg, _frame(cfg, parts, int(rng.integers(1 << 31))), where)
        frames_ok += f == count
        false += wrong
    return Rate(cases, frames_ok, false)
