"""Monte Carlo localization: one filter update (motion and scan, 2000 particles x 60 beams) on the slalom map.

Run ``python benchmarks/bench_localization.py``. The update's median and p99 are printed with their ratio
to the bare cost of looking up the distance field at as many (particle, beam) cells (random ones, by
integer indexing), measured in the same process: the least any likelihood-field filter must pay.
Target: median <= 6 ms.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from pfd.config import load_config, with_overrides
from pfd.core.readings import Odometry
from pfd.geometry import Pose2D
from pfd.navigation.localization import MonteCarloLocalizer
from pfd.navigation.site_map import render_course
from pfd.sim_drivers.course import load_course
from pfd.sim_drivers.world import World


def _times(fn: Callable[[int], object], repeats: int) -> np.ndarray:
    out = np.empty(repeats)
    for k in range(repeats):
        t0 = time.perf_counter()
        fn(k)
        out[k] = time.perf_counter() - t0
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300, help="timed updates")
    args = parser.parse_args()

    cfg = with_overrides(load_config(None), navigation={"particles": 2000, "beams": 60})
    course = load_course("slalom")
    occupancy = render_course(course, height=cfg.robot.laser_height)
    world = World(course, cfg, seed=0)
    scan = world.scan()
    start = world.robot_pose
    localizer = MonteCarloLocalizer(occupancy, cfg, start, seed=0)
    step = 2.0 * cfg.navigation.update_distance  # every call moves far enough to update the filter

    def update(k: int) -> object:
        # Back and forth along x, so the scan keeps fitting and the weights stay informative.
        pose = Pose2D(start.x + step * (k % 2), start.y, start.theta)
        return localizer.update(Odometry(float(k), pose, 0.0, 0.0), scan)

    update_times = _times(update, args.repeats + 10)[10:]  # the first calls build the likelihood table
    assert localizer.estimate().updates >= args.repeats

    rng = np.random.default_rng(0)
    field = occupancy.distance_field(cfg.navigation.max_field_distance)
    rows = rng.integers(0, field.shape[0], (cfg.navigation.particles, cfg.navigation.beams))
    cols = rng.integers(0, field.shape[1], rows.shape)
    lookup_times = _times(lambda _: field[rows, cols], args.repeats)

    med, p99 = float(np.median(update_times)), float(np.percentile(update_times, 99))
    ref = float(np.median(lookup_times))
    print(
        f"localization update, {cfg.navigation.particles} particles x {cfg.navigation.beams} beams on the {occupancy.shape[1]}x{occupancy.shape[0]} "
        f"slalom map: median {med * 1e3:.2f} ms, p99 {p99 * 1e3:.2f} ms (target median <= 6 ms); "
        f"bare distance-field lookups {ref * 1e3:.2f} ms: median {med / ref:.1f}x, p99 {p99 / ref:.1f}x"
    )


if __name__ == "__main__":
    main()
