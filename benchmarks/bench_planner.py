"""pfd planner figures: one plan on a 400 x 400 grid at 5 cm, against scipy's Dijkstra on the same grid.

Run ``python benchmarks/bench_planner.py`` (``--plans N``, ``--seed S``). The map is 20 m x 20 m of seeded
scattered boxes; each plan goes from a random free cell to a person at least 2 m away in the same free
space. The reference is scipy.sparse.csgraph.dijkstra solving the whole grid from the same start on the
planner's own graph, timed in the same run, so the ratio does not depend on the machine. Target: median
plan <= 20 ms.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.sparse.csgraph import dijkstra

from pfd.config import load_config
from pfd.geometry import Pose2D
from pfd.navigation.occupancy_map import OCCUPIED, OccupancyMap
from pfd.navigation.planner import GridPlanner

SIZE = 400
RESOLUTION = 0.05


def scattered_map(rng: np.random.Generator, boxes: int = 150) -> OccupancyMap:
    """Boxes of 10-60 cm a side, scattered over the whole map."""
    grid = np.zeros((SIZE, SIZE), dtype=np.int8)
    for _ in range(boxes):
        r, c = rng.integers(0, SIZE, 2)
        h, w = rng.integers(2, 13, 2)
        grid[r : r + h, c : c + w] = OCCUPIED
    return OccupancyMap(grid, RESOLUTION, (0.0, 0.0, 0.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    occupancy = scattered_map(rng)
    t0 = time.perf_counter()
    planner = GridPlanner(occupancy, load_config(None))
    setup = time.perf_counter() - t0
    free = np.argwhere(planner.free)
    plan_s, ref_s, expanded, lengths = [], [], [], []
    while len(plan_s) < args.plans:
        a, b = free[rng.integers(len(free), size=2)]
        start, person = occupancy.cell_to_world(a), occupancy.cell_to_world(b)
        if np.hypot(*(person - start)) < 2.0:
            continue
        t0 = time.perf_counter()
        result = planner.plan(Pose2D(*start), person)
        t1 = time.perf_counter()
        if result.path is None:  # the person stands in free space the robot cannot reach
            continue
        node = int(np.searchsorted(np.flatnonzero(planner.free), a[0] * SIZE + a[1]))
        t2 = time.perf_counter()
        dijkstra(planner.graph, indices=node, return_predecessors=True)
        ref_s.append(time.perf_counter() - t2)
        plan_s.append(t1 - t0)
        expanded.append(result.expanded)
        lengths.append(result.length_m)
    plan_med, ref_med = float(np.median(plan_s)), float(np.median(ref_s))
    print(f"map {SIZE}x{SIZE} at {RESOLUTION * 100:.0f} cm, {planner.graph.shape[0]} free cells, "
          f"{planner.graph.nnz} directed edges; planner set-up {setup * 1e3:.0f} ms")
    print(f"plan (robot radius + margin {planner.radius:.2f} m, paths {np.median(lengths):.1f} m median): "
          f"median {plan_med * 1e3:.2f} ms, p90 {np.percentile(plan_s, 90) * 1e3:.2f} ms over {len(plan_s)} plans "
          f"(target median <= 20 ms); cells settled {np.median(expanded) / planner.graph.shape[0]:.0%} of the free cells")
    print(f"scipy.sparse.csgraph.dijkstra, whole grid from the same start: median {ref_med * 1e3:.2f} ms; "
          f"plan / dijkstra = {plan_med / ref_med:.2f}")


if __name__ == "__main__":
    main()
