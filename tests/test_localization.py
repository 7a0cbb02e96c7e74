"""Monte Carlo localization: tracking and convergence on simulated courses, resampling, recovery, bad scans."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfd.config import PfdConfig, load_config, with_overrides
from pfd.core.readings import LaserScan, Odometry
from pfd.errors import ConfigError
from pfd.geometry import Pose2D
from pfd.navigation.localization import (
    LikelihoodField,
    LocalizationEstimate,
    MonteCarloLocalizer,
    beam_likelihood,
    effective_sample_size,
    low_variance_resample,
    sample_motion_model_odometry,
    surface_distance,
)
from pfd.navigation.occupancy_map import OccupancyMap
from pfd.navigation.site_map import render_course
from pfd.sim_drivers.course import Course, course_from_dict, load_course
from pfd.sim_drivers.world import World

DT = 1.0 / 30.0

ROOM = {
    "name": "room",
    "wall": [{"points": [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0], [0.0, 0.0]]}],
    "obstacle": [
        {"polygon": [[2.6, 2.0], [3.0, 2.0], [3.0, 2.4], [2.6, 2.4]], "height": 1.0},
        {"polygon": [[3.0, 0.6], [3.6, 0.6], [3.6, 0.9], [3.0, 0.9]], "height": 1.0},
    ],
    "person": {"path": [[3.5, 2.6], [3.6, 2.6]], "speed": 0.1, "start_after": 1000.0},  # stands in a corner
    "robot": {"pose": [1.0, 0.8, 0.0]},
}
"""A 4 m x 3 m room with two boxes placed so that no turn or mirror of it looks the same."""


def room_map(rows: int = 40, cols: int = 60, resolution: float = 0.05) -> OccupancyMap:
    """A walled rectangle with one box, built cell by cell."""
    grid = np.zeros((rows, cols), dtype=np.int8)
    grid[[0, -1], :] = grid[:, [0, -1]] = 100
    grid[10:16, 30:36] = 100
    return OccupancyMap(grid, resolution, (-1.0, -0.5, 0.0))


def slalom_drive(t: float) -> float:
    """Turn rate of a gentle S: up to 1.2 m left of the start line, then straight past the obstacles."""
    return 0.35 if 0.5 <= t < 3.5 else -0.35 if 3.5 <= t < 6.5 else 0.0


def drive(world: World, localizer: MonteCarloLocalizer, seconds: float, omega: Callable[[float], float], v: float = 0.4) -> tuple[np.ndarray, list[LocalizationEstimate]]:
    """Step the world, feeding odometry and a scan to the filter every tick: position errors and estimates."""
    errors, estimates = [], []
    for k in range(round(seconds / DT)):
        world.command_base(v, omega(k * DT))
        world.step(DT)
        est = localizer.update(world.odometry(), world.scan())
        truth = world.robot_pose
        errors.append(math.hypot(est.pose.x - truth.x, est.pose.y - truth.y))
        estimates.append(est)
    return np.array(errors), estimates


@pytest.fixture(scope="module")
def slalom() -> Course:
    return load_course("slalom")


@pytest.fixture(scope="module")
def slalom_map(slalom: Course) -> OccupancyMap:
    return render_course(slalom)


# --- On the simulated courses -------------------------------------------------------------


def test_tracks_the_robot_on_the_slalom_within_5_cm(cfg: PfdConfig, slalom: Course, slalom_map: OccupancyMap) -> None:
    world = World(slalom, cfg, seed=1)
    localizer = MonteCarloLocalizer(slalom_map, cfg, slalom.robot_pose, seed=1)
    errors, estimates = drive(world, localizer, 20.0, slalom_drive)
    assert world.collisions == 0
    assert errors.mean() < 0.05
    assert errors.max() < 0.12
    assert all(e.healthy for e in estimates), {e.reason for e in estimates}
    last = estimates[-1]
    assert abs(math.remainder(last.pose.theta - world.robot_pose.theta, math.tau)) < math.radians(2.0)
    assert last.updates > 200  # about one every update_distance of travel
    assert last.recoveries == 0
    # Odometry alone drifts: the filter must be doing the work.
    drift = world.odometry().pose
    assert math.hypot(drift.x - world.robot_pose.x, drift.y - world.robot_pose.y) > 2 * errors[-30:].mean()


def test_covariance_is_a_symmetric_positive_semidefinite_3x3(cfg: PfdConfig, slalom: Course, slalom_map: OccupancyMap) -> None:
    world = World(slalom, cfg, seed=2)
    localizer = MonteCarloLocalizer(slalom_map, cfg, slalom.robot_pose, seed=2)
    _, estimates = drive(world, localizer, 3.0, slalom_drive)
    cov = estimates[-1].covariance
    assert cov.shape == (3, 3)
    np.testing.assert_allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > -1e-12
    assert 0 < math.sqrt(cov[0, 0]) < 0.1 and 0 < math.sqrt(cov[2, 2]) < math.radians(5)


def test_converges_from_a_perturbed_start(cfg: PfdConfig, slalom: Course, slalom_map: OccupancyMap) -> None:
    world = World(slalom, cfg, seed=3)
    start = slalom.robot_pose
    guess = Pose2D(start.x + 0.3, start.y - 0.1, start.theta + math.radians(10.0))
    localizer = MonteCarloLocalizer(slalom_map, cfg, guess, seed=3, spread=(0.3, 0.2))
    before = localizer.estimate().pose
    assert math.hypot(before.x - start.x, before.y - start.y) > 0.25
    errors, estimates = drive(world, localizer, 12.0, slalom_drive)
    assert errors[-150:].max() < 0.06  # the last 5 s
    assert errors[-150:].mean() < 0.03
    assert estimates[-1].healthy
    assert abs(math.remainder(estimates[-1].pose.theta - world.robot_pose.theta, math.tau)) < math.radians(2.0)


def test_a_lost_filter_reports_unhealthy_and_injects_particles(cfg: PfdConfig, slalom: Course, slalom_map: OccupancyMap) -> None:
    world = World(slalom, cfg, seed=4)
    localizer = MonteCarloLocalizer(slalom_map, cfg, Pose2D(9.0, -1.2, 0.6), seed=4)  # nine metres off: kidnapped
    est = localizer.update(world.odometry(), world.scan())
    assert not est.healthy
    assert "collapsed" in est.reason
    assert est.recoveries == 1
    far = np.hypot(*(localizer.particles[:, :2] - [9.0, -1.2]).T) > 1.0
    assert 0.5 * cfg.navigation.recovery_fraction < far.mean() < 2 * cfg.navigation.recovery_fraction


def test_recovery_relocalizes_after_a_kidnap(cfg: PfdConfig) -> None:
    room = course_from_dict(ROOM)
    world = World(room, cfg, seed=5)
    localizer = MonteCarloLocalizer(render_course(room, margin=0.2), cfg, Pose2D(3.0, 1.5, 2.0), seed=5)  # 2 m and 115 deg off
    errors, estimates = drive(world, localizer, 12.0, lambda _: 0.3, v=0.2)
    assert not estimates[0].healthy
    assert estimates[-1].recoveries > 0
    assert errors[-30:].mean() < 0.1
    assert estimates[-1].healthy


def test_a_robot_standing_still_with_a_lost_filter_still_relocalizes(cfg: PfdConfig) -> None:
    """The pipeline holds the robot while the filter is lost, so recovery must not wait for motion."""
    room = course_from_dict(ROOM)
    world = World(room, cfg, seed=7)
    localizer = MonteCarloLocalizer(render_course(room, margin=0.2), cfg, Pose2D(2.0, 1.8, 0.0), seed=7)  # 1.4 m off
    estimates = [localizer.update(world.odometry(), world.scan()) for _ in range(300)]  # 10 s, never moving
    assert not estimates[0].healthy
    assert estimates[-1].updates > 1 and estimates[-1].recoveries > 0
    truth = world.robot_pose
    assert estimates[-1].healthy
    assert math.hypot(estimates[-1].pose.x - truth.x, estimates[-1].pose.y - truth.y) < 0.1


def test_a_start_spread_wider_than_sigma_hit_is_not_taken_for_a_collapse(cfg: PfdConfig, slalom: Course, slalom_map: OccupancyMap) -> None:
    """Most particles of a 10 cm start spread fit the scan poorly; the belief they weigh up fits it well."""
    world = World(slalom, cfg, seed=8)
    localizer = MonteCarloLocalizer(slalom_map, cfg, slalom.robot_pose, seed=8, spread=(0.15, 0.08))
    est = localizer.update(world.odometry(), world.scan())
    assert (est.healthy, est.reason, est.recoveries) == (True, "ok", 0)


# --- Scans it cannot use ----------------------------------------------------------------


def _room_scan(world: World, ranges: np.ndarray | None = None, fault: str = "") -> LaserScan:
    scan = world.scan()
    return dataclasses.replace(scan, ranges=scan.ranges if ranges is None else ranges, fault=fault)


@pytest.mark.parametrize(
    ("ranges", "fault", "reason"),
    [
        (np.full(541, np.inf), "", "no valid beam in the scan"),
        (np.full(541, 29.96), "", "no valid beam in the scan"),  # every beam at range_max: no return
        (np.full(541, np.nan), "", "no valid beam in the scan"),
        (np.zeros(541), "", "no valid beam in the scan"),
        (None, "lockout", "scanner fault: lockout"),
    ],
)
def test_a_scan_with_no_valid_beam_is_skipped_and_reported(cfg: PfdConfig, ranges: np.ndarray | None, fault: str, reason: str) -> None:
    room = course_from_dict(ROOM)
    world = World(room, cfg, seed=6)
    localizer = MonteCarloLocalizer(render_course(room, margin=0.2), cfg, room.robot_pose, seed=6)
    before = localizer.particles
    est = localizer.update(world.odometry(), _room_scan(world, ranges, fault))
    assert (est.healthy, est.reason, est.updates) == (False, reason, 0)
    np.testing.assert_array_equal(localizer.particles, before)
    est = localizer.update(world.odometry(), _room_scan(world))  # the next good scan is taken in
    assert (est.healthy, est.reason, est.updates) == (True, "ok", 1)


def test_a_bad_scan_while_standing_still_is_reported(cfg: PfdConfig) -> None:
    room = course_from_dict(ROOM)
    world = World(room, cfg, seed=6)
    localizer = MonteCarloLocalizer(render_course(room, margin=0.2), cfg, room.robot_pose, seed=6)
    assert localizer.update(world.odometry(), _room_scan(world)).healthy
    est = localizer.update(world.odometry(), _room_scan(world, fault="standby"))  # no motion: no update was due
    assert (est.healthy, est.reason, est.updates) == (False, "scanner fault: standby", 1)
    est = localizer.update(world.odometry(), None)  # no news is no cure
    assert not est.healthy
    assert localizer.update(world.odometry(), _room_scan(world)).healthy


def test_a_few_valid_beams_are_enough_for_an_update(cfg: PfdConfig) -> None:
    room = course_from_dict(ROOM)
    world = World(room, cfg, seed=7)
    localizer = MonteCarloLocalizer(render_course(room, margin=0.2), cfg, room.robot_pose, seed=7)
    ranges = np.full(541, np.inf)
    ranges[[100, 270, 440]] = world.scan().ranges[[100, 270, 440]]
    est = localizer.update(world.odometry(), _room_scan(world, ranges))
    assert est.updates == 1 and est.healthy


# --- When the filter updates ------------------------------------------------------------


def test_updates_only_after_enough_travel_and_follows_odometry_between(cfg: PfdConfig) -> None:
    m = room_map()
    localizer = MonteCarloLocalizer(m, cfg, Pose2D(0.5, 0.5, 0.0), seed=8)
    scan = LaserScan(0.0, np.array([0.0, math.pi / 2]), np.array([1.25, 0.95]), 30.0)  # the walls ahead and left of (0.5, 0.5)
    odom = Odometry(0.0, Pose2D(10.0, 20.0, 1.0), 0.0, 0.0)  # odometry has its own frame
    first = localizer.update(odom, scan)
    assert first.updates == 1  # the first scan is always taken in
    assert localizer.update(odom, scan).updates == 1  # the same view again is not
    particles = localizer.particles
    step = 0.5 * cfg.navigation.update_distance
    nudged = dataclasses.replace(odom, t=0.1, pose=odom.pose.compose(Pose2D(step, 0.0, 0.0)))
    est = localizer.update(nudged, scan)
    assert est.updates == 1 and est.t == 0.1
    np.testing.assert_array_equal(localizer.particles, particles)
    carried = first.pose.compose(Pose2D(step, 0.0, 0.0))  # carried forward by odometry
    assert est.pose.as_tuple() == pytest.approx(carried.as_tuple())
    moved = dataclasses.replace(odom, t=0.2, pose=odom.pose.compose(Pose2D(4 * step, 0.0, 0.0)))
    assert localizer.update(moved, None).updates == 1  # moved, but no scan yet
    assert not np.array_equal(localizer.particles, particles)
    assert localizer.update(moved, scan).updates == 2  # the scan that was due


def test_turning_on_the_spot_updates_the_filter(cfg: PfdConfig) -> None:
    localizer = MonteCarloLocalizer(room_map(), cfg, Pose2D(0.5, 0.5, 0.0), seed=9)
    scan = LaserScan(0.0, np.array([0.0, math.pi / 2]), np.array([1.25, 0.95]), 30.0)
    localizer.update(Odometry(0.0, Pose2D(), 0.0, 0.0), scan)
    turn = math.radians(1.5 * cfg.navigation.update_angle_deg)
    assert localizer.update(Odometry(0.1, Pose2D(0.0, 0.0, turn), 0.0, 0.0), scan).updates == 2


def test_deterministic_for_a_seed(cfg: PfdConfig) -> None:
    room = course_from_dict(ROOM)
    occupancy = render_course(room, margin=0.2)

    def run(seed: int) -> tuple[np.ndarray, LocalizationEstimate]:
        world = World(room, cfg, seed=10)
        localizer = MonteCarloLocalizer(occupancy, cfg, Pose2D(1.1, 0.7, 0.1), seed=seed)
        _, estimates = drive(world, localizer, 2.0, lambda _: 0.3, v=0.2)
        return localizer.particles, estimates[-1]

    (p1, e1), (p2, e2), (p3, _) = run(0), run(0), run(1)
    np.testing.assert_array_equal(p1, p2)
    assert (e1.pose, e1.updates, e1.effective_sample_size) == (e2.pose, e2.updates, e2.effective_sample_size)
    np.testing.assert_array_equal(e1.covariance, e2.covariance)
    assert not np.array_equal(p1, p3)


# --- Resampling ---------------------------------------------------------------------------


@pytest.mark.parametrize(("resample_ess", "resampled"), [(1.0, True), (0.001, False)])
def test_resamples_when_the_effective_sample_size_drops(cfg: PfdConfig, resample_ess: float, resampled: bool) -> None:
    room = course_from_dict(ROOM)
    cfg = with_overrides(cfg, navigation={"resample_ess": resample_ess})
    world = World(room, cfg, seed=11)
    localizer = MonteCarloLocalizer(render_course(room, margin=0.2), cfg, room.robot_pose, seed=11, spread=(0.05, 0.02))
    before = localizer.particles
    est = localizer.update(world.odometry(), world.scan())
    n = cfg.navigation.particles
    assert 1.0 < est.effective_sample_size < resample_ess * n if resampled else est.effective_sample_size > resample_ess * n
    after = localizer.particles
    if resampled:
        np.testing.assert_array_equal(localizer.weights, np.full(n, 1.0 / n))
        assert {tuple(p) for p in after} <= {tuple(p) for p in before}  # copies of the old particles ...
        assert len(np.unique(after, axis=0)) < n  # ... the likely ones several times
    else:
        np.testing.assert_array_equal(after, before)
        assert localizer.weights.std() > 0
        assert localizer.weights.sum() == pytest.approx(1.0)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=200).filter(lambda w: sum(w) > 1e-3), st.integers(0, 2**32 - 1))
def test_low_variance_resampling_keeps_each_particle_in_proportion(raw: list[float], seed: int) -> None:
    w = np.array(raw) / sum(raw)
    counts = np.bincount(low_variance_resample(w, np.random.default_rng(seed)), minlength=len(w))
    assert counts.sum() == len(w)
    assert np.all(np.abs(counts - len(w) * w) < 1.0 + 1e-9)  # floor or ceiling of N w: the low variance


def test_effective_sample_size() -> None:
    assert effective_sample_size(np.full(8, 1 / 8)) == pytest.approx(8.0)
    assert effective_sample_size(np.array([1.0, 0.0, 0.0])) == pytest.approx(1.0)
    assert effective_sample_size(np.array([0.5, 0.5, 0.0, 0.0])) == pytest.approx(2.0)


# --- Motion model -----------------------------------------------------------------------


motions = st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-1.0, 1.0)).filter(lambda m: math.hypot(m[0], m[1]) > 0.02 or abs(m[2]) > 0.05)


@settings(max_examples=40, deadline=None)
@given(motions, st.lists(st.floats(0.01, 0.2), min_size=4, max_size=4), st.floats(1.5, 5.0))
def test_motion_spread_grows_with_alpha(motion: tuple[float, float, float], alpha: list[float], scale: float) -> None:
    start = np.tile([1.0, 2.0, 0.3], (500, 1))
    previous, current = Pose2D(0.0, 0.0, 0.0), Pose2D(*motion)

    def spread(a: list[float]) -> np.ndarray:
        p = sample_motion_model_odometry(start, previous, current, a, np.random.default_rng(0))
        heading = np.angle(np.exp(1j * (p[:, 2] - np.angle(np.mean(np.exp(1j * p[:, 2]))))))
        return np.array([np.trace(np.cov(p[:, :2].T)), heading.std()])

    assert np.all(spread([a * scale for a in alpha]) > spread(alpha))


@settings(max_examples=40, deadline=None)
@given(motions, st.floats(-math.pi, math.pi))
def test_motion_without_noise_is_the_odometry_increment(motion: tuple[float, float, float], heading: float) -> None:
    particle = np.array([[1.0, -2.0, heading]])
    previous = Pose2D(0.5, 0.5, 0.7)
    current = previous.compose(Pose2D(*motion))
    moved = sample_motion_model_odometry(particle, previous, current, [0.0] * 4, np.random.default_rng(0))[0]
    expected = Pose2D(*particle[0]).compose(Pose2D(*motion))
    np.testing.assert_allclose(moved[:2], [expected.x, expected.y], atol=1e-9)
    assert math.remainder(moved[2] - expected.theta, math.tau) == pytest.approx(0.0, abs=1e-9)


def test_driving_backwards_is_not_noisier_than_forwards() -> None:
    start = np.zeros((2000, 3))
    alpha = [0.05] * 4

    def spread(dx: float) -> float:
        p = sample_motion_model_odometry(start, Pose2D(), Pose2D(dx, 0.0, 0.0), alpha, np.random.default_rng(0))
        return float(np.std(p[:, 2]))

    assert spread(-0.1) == pytest.approx(spread(0.1), rel=0.1)


# --- Sensor model -----------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_the_likelihood_field_matches_a_per_endpoint_lookup(seed: int) -> None:
    """The fused matrix-product indexing against the map's own world_to_cell, on and off the map."""
    m = room_map()
    field = LikelihoodField(m, sigma_hit=0.05, z_hit=0.9, z_rand=0.1, max_distance=1.0, range_max=30.0)
    rng = np.random.default_rng(seed)
    particles = np.column_stack([rng.uniform(-1.5, 2.5, 50), rng.uniform(-1.0, 2.0, 50), rng.uniform(-math.pi, math.pi, 50)])
    endpoints = rng.uniform(-1.5, 1.5, (20, 2))
    c, s = np.cos(particles[:, 2])[:, None], np.sin(particles[:, 2])[:, None]
    xy = np.stack([particles[:, :1] + c * endpoints[:, 0] - s * endpoints[:, 1], particles[:, 1:2] + s * endpoints[:, 0] + c * endpoints[:, 1]], axis=-1)
    rc = m.world_to_cell(xy)
    inside = m.inside(rc)
    d = np.where(inside, surface_distance(m, 1.0)[np.clip(rc[..., 0], 0, 39), np.clip(rc[..., 1], 0, 59)], 1.0)
    # float32 cell coordinates may round an endpoint within 1e-4 of a cell edge into its neighbour
    edge = np.abs((xy - [-1.0, -0.5]) / 0.05 - np.round((xy - [-1.0, -0.5]) / 0.05)).min(axis=-1) < 1e-3
    expected = np.log(beam_likelihood(d, 0.05, 0.9, 0.1, 30.0))
    got = np.take(field.log_p, field.cells(particles, endpoints))
    np.testing.assert_allclose(got[~edge], expected[~edge], rtol=1e-5, atol=1e-5)
    assert inside.any() and not inside.all()  # both cases were tried
    np.testing.assert_allclose(field.log_likelihood(particles, endpoints), got.sum(axis=1), rtol=1e-5)


def test_surface_distance_is_measured_to_the_wall_from_both_sides() -> None:
    grid = np.zeros((1, 12), dtype=np.int8)
    grid[0, 4:8] = 100  # a wall four cells thick
    d = surface_distance(OccupancyMap(grid, 0.1, (0.0, 0.0, 0.0)), 1.0)
    np.testing.assert_allclose(d[0], [0.35, 0.25, 0.15, 0.05, 0.05, 0.15, 0.15, 0.05, 0.05, 0.15, 0.25, 0.35], atol=1e-6)


# --- Bad maps and poses ---------------------------------------------------------------------


def test_an_estimate_inside_an_obstacle_is_unhealthy(cfg: PfdConfig) -> None:
    m = room_map()
    box = m.cell_to_world(np.array([[12, 32]]))[0]
    localizer = MonteCarloLocalizer(m, cfg, Pose2D(float(box[0]), float(box[1]), 0.0), spread=(0.01, 0.01))
    est = localizer.estimate()
    assert not est.healthy and "not in the map's free space" in est.reason


def test_a_wide_initial_spread_is_unhealthy(cfg: PfdConfig) -> None:
    est = MonteCarloLocalizer(room_map(), cfg, Pose2D(0.5, 0.5, 0.0), spread=(0.5, 0.05)).estimate()
    assert not est.healthy and "position too uncertain" in est.reason
    est = MonteCarloLocalizer(room_map(), cfg, Pose2D(0.5, 0.5, 0.0), spread=(0.05, 0.5)).estimate()
    assert not est.healthy and "heading too uncertain" in est.reason


def test_a_map_without_free_space_is_refused(cfg: PfdConfig) -> None:
    with pytest.raises(ConfigError, match="no free cell"):
        MonteCarloLocalizer(OccupancyMap(np.full((5, 5), -1, dtype=np.int8), 0.05, (0.0, 0.0, 0.0)), cfg, Pose2D())


def test_defaults_come_from_the_configuration() -> None:
    cfg = with_overrides(load_config(None), navigation={"particles": 300})
    localizer = MonteCarloLocalizer(room_map(), cfg, Pose2D(0.5, 0.5, 0.0))
    assert localizer.particles.shape == (300, 3)
    est = localizer.estimate()
    assert (est.healthy, est.updates, est.recoveries, est.effective_sample_size) == (True, 0, 0, 300.0)
    assert math.isnan(est.t)
