"""Monte Carlo localization of the robot on a pre-built occupancy map (the adaptive algorithm, paper III-E).

The particle filter of Thrun, Burgard and Fox, *Probabilistic Robotics*: the odometry motion model
(``sample_motion_model_odometry``, table 5.6), the likelihood-field range model (table 6.3) on the distance
to the map's obstacle surfaces, low-variance resampling (table 4.4) whenever the effective sample size drops, and augmented
MCL's short- and long-term averages of the measurement likelihood (table 8.3) to notice that the weights
have collapsed, after which random particles are injected in free space. As in ROS's AMCL the filter only
updates after the robot has moved a little, so that one view of the world is not counted again and again
at the same pose (which would make the filter overconfident); between updates the estimate follows odometry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import distance_transform_edt

from pfd.config import PfdConfig
from pfd.core.readings import LaserScan, Odometry
from pfd.errors import ConfigError
from pfd.geometry import FloatArray, Pose2D, wrap_angle
from pfd.navigation.occupancy_map import OccupancyMap

ALPHA_SLOW = 0.001
"""Rate of the long-term average of the measurement likelihood (augmented MCL's alpha_slow)."""
ALPHA_FAST = 0.1
"""Rate of the short-term average (alpha_fast): it falls within a few updates once the scans stop fitting."""
COLLAPSE_RATIO = 0.1
"""The weights have collapsed when the short-term average falls below this fraction of the long-term one
(a kidnap, a map that no longer fits). The averages are per beam (see ``_sensor_update``), so 0.1 means the
beams fit ten times worse than usual: far more than a person walking through the scan makes them."""
COLLAPSE_MISS = 2.0
"""... or when the belief itself fits the scans worse than a scan whose every beam misses the map by this many
sigma_hit: about what a quarter of the beams explained by nothing gives. The relative rule cannot see a
filter that starts lost, and in a hall of repeated features a lost filter settles on poses where only half
the beams fit. The fit is taken at the posterior (weighted after the scan), not over the prior: a start
spread wider than sigma_hit fits poorly on average even when the truth is among the particles."""
MAX_POSITION_STD = 0.2
"""A healthy estimate's position standard deviation (m, the larger axis) is at most this."""
MAX_ANGLE_STD = math.radians(10.0)
"""A healthy estimate's heading standard deviation (rad) is at most this."""
MIN_HEADING_TRANSLATION = 0.01
"""Below this translation (m) the direction of travel is noise: the noise model takes a turn on the spot."""


@dataclass(frozen=True)
class LocalizationEstimate:
    """Where the filter puts the robot, how sure it is, and whether the pose can be driven on."""

    t: float  # time of the odometry of the last update (NaN before the first)
    pose: Pose2D  # pose of Fm in the map frame
    covariance: np.ndarray  # 3x3 over (x, y, theta); theta deviations taken from the circular mean
    healthy: bool
    reason: str  # "ok", or why the estimate must not be trusted
    effective_sample_size: float  # 1 / sum(w^2) after the last scan's weighting, before any resampling
    updates: int  # scans taken into the filter
    recoveries: int  # updates at which random particles were injected


# --- The filter's building blocks -------------------------------------------------------------


def odometry_increments(previous: Pose2D, current: Pose2D) -> tuple[float, float, float]:
    """(rot1, trans, rot2) of table 5.6: turn toward the new position, drive there, turn to the new heading."""
    dx, dy = current.x - previous.x, current.y - previous.y
    trans = math.hypot(dx, dy)
    rot1 = float(wrap_angle(math.atan2(dy, dx) - previous.theta)) if trans > 0 else 0.0
    rot2 = float(wrap_angle(current.theta - previous.theta - rot1))
    return rot1, trans, rot2


def _undirected(rot: float) -> float:
    """A turn's size for the noise model, taking driving backwards (rot1 near pi) as a small turn, as AMCL does."""
    return min(abs(rot), math.pi - abs(rot))


def sample_motion_model_odometry(
    particles: FloatArray, previous: Pose2D, current: Pose2D, alpha: Sequence[float], rng: np.random.Generator
) -> FloatArray:
    """Move (N, 3) particles by the odometry motion from ``previous`` to ``current``, with noise (table 5.6).

    alpha1..4 scale the variance of: rotation from rotation, rotation from translation, translation from
    translation, translation from rotation.
    """
    a1, a2, a3, a4 = alpha
    rot1, trans, rot2 = odometry_increments(previous, current)
    if trans >= MIN_HEADING_TRANSLATION:
        r1, r2 = _undirected(rot1), _undirected(rot2)
    else:  # rot1 and rot2 may be large and opposite: only their sum, the turn, is real
        r1, r2 = 0.0, abs(float(wrap_angle(rot1 + rot2)))
    e = rng.standard_normal((3, len(particles)))
    rot1_hat = rot1 - math.sqrt(a1 * r1 * r1 + a2 * trans * trans) * e[0]
    trans_hat = trans - math.sqrt(a3 * trans * trans + a4 * (r1 * r1 + r2 * r2)) * e[1]
    rot2_hat = rot2 - math.sqrt(a1 * r2 * r2 + a2 * trans * trans) * e[2]
    heading = particles[:, 2] + rot1_hat
    return np.column_stack(
        [particles[:, 0] + trans_hat * np.cos(heading), particles[:, 1] + trans_hat * np.sin(heading), wrap_angle(heading + rot2_hat)]
    )


def beam_likelihood(distance: FloatArray | float, sigma_hit: float, z_hit: float, z_rand: float, range_max: float) -> FloatArray:
    """p(z | x, m) of one beam ending ``distance`` from the nearest obstacle (table 6.3): hit or random."""
    p_hit = np.exp(-0.5 * (np.asarray(distance, dtype=float) / sigma_hit) ** 2) / (sigma_hit * math.sqrt(2.0 * math.pi))
    return z_hit * p_hit + z_rand / range_max


def surface_distance(occupancy: OccupancyMap, max_distance: float) -> FloatArray:
    """Metres from each cell's centre to the nearest obstacle surface, from outside or inside, saturated.

    The map's distance field runs between cell centres and is 0 all through an obstacle. A beam ends on an
    occupied cell's surface, half a cell nearer than its centre, and never deep inside a wall: measured to
    the surface from both sides, an endpoint's likelihood peaks there and falls off on either side, instead
    of having a flat floor as wide as the wall that lets the estimate slide toward it.
    """
    occupied = occupancy.occupied()
    outside = occupancy.distance_field(max_distance).astype(np.float64)
    inside = distance_transform_edt(occupied, sampling=occupancy.resolution)
    return np.clip(np.where(occupied, inside, outside) - occupancy.resolution / 2, 0.0, max_distance)


def effective_sample_size(weights: FloatArray) -> float:
    """1 / sum(w^2) of normalised weights: N when they are equal, 1 when one particle holds them all."""
    return float(1.0 / np.dot(weights, weights))


def low_variance_resample(weights: FloatArray, rng: np.random.Generator) -> NDArray[np.intp]:
    """Indices of the particles kept by the low-variance sampler (table 4.4): one random offset, N even steps."""
    n = len(weights)
    positions = (rng.random() + np.arange(n)) / n
    return np.minimum(np.searchsorted(np.cumsum(weights), positions, side="right"), n - 1)


class LikelihoodField:
    """log p(z | x, m) of one beam endpoint for every map cell (table 6.3), looked up by integer indexing.

    The table is padded by one cell of the saturated value on every side, so that clipping an endpoint's
    cell coordinates into the padded table sends every endpoint off the map to the saturated value without
    a separate inside test. The (beams x particles) arrays of a lookup live in work buffers kept from one
    call to the next: allocating them afresh costs more than the arithmetic (the allocator hands the pages
    back to the system and faults them in again), and matrix products would call a multithreaded BLAS that
    stalls when another process holds the other cores.
    """

    def __init__(self, occupancy: OccupancyMap, sigma_hit: float, z_hit: float, z_rand: float, max_distance: float, range_max: float) -> None:
        d = np.pad(surface_distance(occupancy, max_distance), 1, constant_values=max_distance)
        self.log_p = np.log(beam_likelihood(d, sigma_hit, z_hit, z_rand, range_max)).astype(np.float32).ravel()
        # the per-beam likelihood below which the weights have collapsed
        self.collapse_floor = float(beam_likelihood(COLLAPSE_MISS * sigma_hit, sigma_hit, z_hit, z_rand, range_max))
        rows, cols = occupancy.shape
        self._stride = cols + 2
        self._max_col, self._max_row = float(cols + 1), float(rows + 1)  # the far padding
        self._scale = 1.0 / occupancy.resolution
        self._origin = (float(occupancy.origin[0]), float(occupancy.origin[1]))
        self._work: tuple[NDArray[np.float32], ...] = ()
        self._index: NDArray[np.int32] = np.zeros((0, 0), dtype=np.int32)

    def _buffers(self, beams: int, particles: int) -> None:
        if self._index.shape != (beams, particles):
            self._work = tuple(np.empty((beams, particles), dtype=np.float32) for _ in range(3))
            self._index = np.empty((beams, particles), dtype=np.int32)

    def _cells(self, particles: FloatArray, endpoints: FloatArray) -> NDArray[np.int32]:
        """(B, N) flat indices into :attr:`log_p`, in the work buffer (valid until the next call)."""
        self._buffers(len(endpoints), len(particles))
        col, row, tmp = self._work
        index = self._index
        c, s = np.cos(particles[:, 2]).astype(np.float32), np.sin(particles[:, 2]).astype(np.float32)
        ex = (endpoints[:, :1] * self._scale).astype(np.float32)  # (B, 1), in cells
        ey = (endpoints[:, 1:] * self._scale).astype(np.float32)
        np.multiply(ex, c, out=col)
        col -= np.multiply(ey, s, out=tmp)
        col += ((particles[:, 0] - self._origin[0]) * self._scale + 1.0).astype(np.float32)  # + 1: the padding
        np.multiply(ex, s, out=row)
        row += np.multiply(ey, c, out=tmp)
        row += ((particles[:, 1] - self._origin[1]) * self._scale + 1.0).astype(np.float32)
        np.clip(col, 0.0, self._max_col, out=col)
        np.clip(row, 0.0, self._max_row, out=row)
        index[...] = row  # truncation is the floor: both are non-negative
        index *= self._stride
        index += col.astype(np.int32)
        return index

    def cells(self, particles: FloatArray, endpoints: FloatArray) -> NDArray[np.int32]:
        """(N, B) flat indices into :attr:`log_p` of each of (N, 3) particles' beam endpoints (given (B, 2) in Fm)."""
        return self._cells(particles, endpoints).T.copy()

    def log_likelihood(self, particles: FloatArray, endpoints: FloatArray) -> FloatArray:
        """Sum over the beams of log p for each of (N, 3) particles: (N,) float64."""
        per_beam = np.take(self.log_p, self._cells(particles, endpoints), out=self._work[2])
        return per_beam.sum(axis=0).astype(np.float64)


# --- The filter -----------------------------------------------------------------------------


class MonteCarloLocalizer:
    """Particle filter over the robot pose (x, y, theta) in the map frame, fed with odometry and laser scans.

    The caller passes odometry taken at the scan's time (the pipeline interpolates its odometry timeline).
    """

    def __init__(self, occupancy: OccupancyMap, cfg: PfdConfig, initial: Pose2D, *, seed: int = 0, spread: tuple[float, float] = (0.1, 0.05)) -> None:
        """Start with ``cfg.navigation.particles`` particles normally spread (position std m, heading std rad) around ``initial``."""
        if spread[0] < 0 or spread[1] < 0:
            raise ValueError("the initial spread must not be negative")
        self._map = occupancy
        self._nav = cfg.navigation
        self._laser = (float(cfg.robot.laser_x), float(cfg.robot.laser_y))
        self._rng = np.random.default_rng(seed)
        self._free = occupancy.free()
        self._spawn_cells = self._free_cells(occupancy, self._free, cfg.robot.width / 2)
        n = self._nav.particles
        noise = self._rng.standard_normal((n, 3)) * [spread[0], spread[0], spread[1]]
        self._particles = np.column_stack([initial.x + noise[:, 0], initial.y + noise[:, 1], wrap_angle(initial.theta + noise[:, 2])])
        self._weights = np.full(n, 1.0 / n)
        self._fields: dict[float, LikelihoodField] = {}
        self._odom_ref: Pose2D | None = None  # odometry pose the particles were last moved to
        self._odom_now: Pose2D | None = None
        self._posterior = self._weighted_mean()  # mean pose and covariance after the last scan's weighting
        self._posterior_odom: Pose2D | None = None  # odometry pose the posterior holds at
        self._needs_scan = True
        self._w_slow = self._w_fast = 0.0
        self._fit = 0.0  # short-term average of the per-beam likelihood at the posterior (how well the belief fits)
        self._collapse_floor = 0.0
        self._t = math.nan
        self._ess = float(n)
        self._updates = self._recoveries = 0
        self._scan_problem = ""

    @staticmethod
    def _free_cells(occupancy: OccupancyMap, free: NDArray[np.bool_], clearance: float) -> NDArray[np.intp]:
        """(K, 2) cells where the robot may stand, for injected particles: free and clear of obstacles if any is."""
        clear = free & ~occupancy.inflated(clearance)
        cells = np.argwhere(clear if clear.any() else free)
        if len(cells) == 0:
            raise ConfigError("navigation.map", "", "the map has no free cell to localize the robot in")
        return cells

    # --- Properties -------------------------------------------------------------------------

    @property
    def particles(self) -> FloatArray:
        """The particles (N, 3) as of the last update (a copy)."""
        return self._particles.copy()

    @property
    def weights(self) -> FloatArray:
        """Their normalised weights (a copy)."""
        return self._weights.copy()

    # --- Updates ----------------------------------------------------------------------------

    def update(self, odometry: Odometry, scan: LaserScan | None) -> LocalizationEstimate:
        """Move the particles by the odometry since the last motion update once the robot has moved enough,
        then weigh them with the scan (if any) when they have moved since the last scan taken in, on the
        first, and on every scan while the weights have collapsed (the pipeline holds the robot still then).

        A scan the filter cannot use (a scanner fault, no valid beam) makes the estimate unhealthy until a
        usable one arrives, whether or not the filter was due to take it in.
        """
        self._t = odometry.t
        pose = odometry.pose
        if self._odom_ref is None:
            self._odom_ref = self._posterior_odom = pose
        self._odom_now = pose
        if self._moved_enough(self._odom_ref, pose):
            self._particles = sample_motion_model_odometry(self._particles, self._odom_ref, pose, self._nav.alpha, self._rng)
            self._odom_ref = pose
            self._needs_scan = True
        elif self._collapsed():
            self._needs_scan = True  # a robot held still by a lost filter must still be able to recover
        if scan is None:
            return self.estimate()
        endpoints = self._endpoints(scan)
        if scan.fault:
            self._scan_problem = f"scanner fault: {scan.fault}"
        elif len(endpoints) == 0:
            self._scan_problem = "no valid beam in the scan"
        else:
            self._scan_problem = ""
            if self._needs_scan:
                self._sensor_update(endpoints, scan.range_max)
        return self.estimate()

    def _moved_enough(self, previous: Pose2D, current: Pose2D) -> bool:
        """update_distance of travel or update_angle_deg of turning (any motion at all when they are 0)."""
        moved = math.hypot(current.x - previous.x, current.y - previous.y)
        turned = abs(float(wrap_angle(current.theta - previous.theta)))
        nav = self._nav
        return (moved > 0 and moved >= nav.update_distance) or (turned > 0 and turned >= math.radians(nav.update_angle_deg))

    def _endpoints(self, scan: LaserScan) -> FloatArray:
        """(B, 2) endpoints in Fm of up to ``beams`` valid beams spread evenly over the valid ones."""
        r = np.asarray(scan.ranges, dtype=float)
        a = np.asarray(scan.angles, dtype=float)
        valid = np.flatnonzero(np.isfinite(r) & (r > 0) & (r < scan.range_max))
        beams = self._nav.beams
        if len(valid) > beams:
            valid = valid[np.round(np.linspace(0, len(valid) - 1, beams)).astype(np.intp)]
        rr, aa = r[valid], a[valid]
        return np.column_stack([self._laser[0] + rr * np.cos(aa), self._laser[1] + rr * np.sin(aa)])

    def _field(self, range_max: float) -> LikelihoodField:
        """The likelihood table for a scanner's maximum range (z_rand is uniform over [0, range_max])."""
        field = self._fields.get(range_max)
        if field is None:
            nav = self._nav
            field = LikelihoodField(self._map, nav.sigma_hit, nav.z_hit, nav.z_rand, nav.max_field_distance, range_max)
            self._fields[range_max] = field
        return field

    def _sensor_update(self, endpoints: FloatArray, range_max: float) -> None:
        """Weigh the particles by the scan's beam endpoints (B, 2) in Fm, track the likelihood averages, resample and inject as needed.

        The averages are taken per beam: each particle's likelihood to the power 1/B (the geometric mean of
        its beams' likelihoods), weighted by the particle weights. The plain mean of table 8.3 spans hundreds
        of orders of magnitude over 60 beams, and a scan with fewer valid beams would look better for it.
        """
        self._needs_scan = False
        self._updates += 1
        field = self._field(range_max)
        self._collapse_floor = field.collapse_floor
        loglik = field.log_likelihood(self._particles, endpoints)
        per_beam = np.exp(loglik / len(endpoints))
        w_avg = float(self._weights @ per_beam)
        w = self._weights * np.exp(loglik - loglik.max())
        self._weights = w / w.sum()
        fit = float(self._weights @ per_beam)
        if self._updates == 1:
            self._w_slow = self._w_fast = w_avg
            self._fit = fit
        self._w_slow += ALPHA_SLOW * (w_avg - self._w_slow)
        self._w_fast += ALPHA_FAST * (w_avg - self._w_fast)
        self._fit += ALPHA_FAST * (fit - self._fit)
        self._ess = effective_sample_size(self._weights)
        self._posterior, self._posterior_odom = self._weighted_mean(), self._odom_ref
        collapsed = self._collapsed()
        if collapsed or self._ess < self._nav.resample_ess * len(w):
            self._particles = self._particles[low_variance_resample(self._weights, self._rng)]
            self._weights = np.full(len(w), 1.0 / len(w))
        if collapsed:
            self._inject()

    def _collapsed(self) -> bool:
        return self._updates > 0 and (self._w_fast < COLLAPSE_RATIO * self._w_slow or self._fit < self._collapse_floor)

    def _inject(self) -> None:
        """Replace a random ``recovery_fraction`` of the (just resampled, equally weighted) particles by
        uniformly random poses in free space."""
        n = len(self._particles)
        k = round(self._nav.recovery_fraction * n)
        if k == 0:
            return
        self._recoveries += 1
        cells = self._spawn_cells[self._rng.integers(len(self._spawn_cells), size=k)]
        xy = self._map.cell_to_world(cells) + (self._rng.random((k, 2)) - 0.5) * self._map.resolution
        theta = self._rng.uniform(-math.pi, math.pi, k)
        self._particles[self._rng.choice(n, size=k, replace=False)] = np.column_stack([xy, theta])

    # --- Estimate ---------------------------------------------------------------------------

    def _weighted_mean(self) -> tuple[Pose2D, FloatArray]:
        """Weighted mean pose (circular mean heading) and covariance of the particles."""
        p, w = self._particles, self._weights
        theta = math.atan2(float(w @ np.sin(p[:, 2])), float(w @ np.cos(p[:, 2])))
        mean = np.array([w @ p[:, 0], w @ p[:, 1], theta])
        dev = p - mean
        dev[:, 2] = wrap_angle(dev[:, 2])
        return Pose2D(float(mean[0]), float(mean[1]), theta), (dev * w[:, None]).T @ dev

    def estimate(self) -> LocalizationEstimate:
        """The posterior of the last scan, carried forward by the odometry since.

        Taken after the scan's weighting and before resampling and injection: resampling only adds noise,
        and injected particles are guesses to be tested by the next scan, not part of the belief.
        """
        pose, covariance = self._posterior
        if self._posterior_odom is not None and self._odom_now is not None:
            pose = pose.compose(self._posterior_odom.inverse().compose(self._odom_now))
        reason = self._problem(pose, covariance)
        return LocalizationEstimate(
            t=self._t, pose=pose, covariance=covariance.copy(), healthy=not reason, reason=reason or "ok",
            effective_sample_size=self._ess, updates=self._updates, recoveries=self._recoveries,
        )

    def _problem(self, pose: Pose2D, covariance: FloatArray) -> str:
        """Why the estimate must not be trusted, or "" when it can."""
        if self._scan_problem:
            return self._scan_problem
        if self._collapsed():
            return "the scans no longer fit the map around the particles (weights collapsed): recovering"
        position_std = math.sqrt(max(float(np.linalg.eigvalsh(covariance[:2, :2])[-1]), 0.0))
        if position_std > MAX_POSITION_STD:
            return f"position too uncertain: std {position_std:.2f} m > {MAX_POSITION_STD:.2f} m"
        angle_std = math.sqrt(max(float(covariance[2, 2]), 0.0))
        if angle_std > MAX_ANGLE_STD:
            return f"heading too uncertain: std {math.degrees(angle_std):.1f} deg > {math.degrees(MAX_ANGLE_STD):.0f} deg"
        rc = self._map.world_to_cell(np.array([[pose.x, pose.y]]))
        if not (self._map.inside(rc)[0] and self._free[rc[0, 0], rc[0, 1]]):
            return f"the estimate ({pose.x:.2f}, {pose.y:.2f}) is not in the map's free space"
        return ""
