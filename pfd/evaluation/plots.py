"""Trial plots in the style of the paper's Figures 3 and 4: map, obstacles, person path and robot path, and
for the adaptive strategy the paths it planned."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")  # headless: trials run on robots and CI machines without a display

import matplotlib.pyplot as plt
from matplotlib.patches import Polygon

from pfd.evaluation.trials import TrialResult
from pfd.sim_drivers.course import Course


def plot_trial(course: Course, result: TrialResult, path: str | Path, title: str = "") -> Path:
    """Save one trial's plot as PNG (or any format matplotlib infers from the suffix)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    pts = [course.person.path, result.robot_path, *(fp for w in course.walls for fp in w.footprints())]
    span = np.ptp(np.vstack(pts), axis=0) + 1.0
    fig, ax = plt.subplots(figsize=(10, float(np.clip(10 * span[1] / span[0], 3.5, 10)) + 1.0), dpi=110)
    for wall in course.walls:
        for fp in wall.footprints():
            ax.add_patch(Polygon(fp, closed=True, facecolor="0.35", edgecolor="0.2", lw=0.5))
    for ob in course.obstacles:
        ax.add_patch(Polygon(ob.polygon, closed=True, facecolor="#e6a23c", edgecolor="#8a5a12", alpha=0.8))
        cx, cy = ob.polygon.mean(axis=0)
        ax.text(cx, cy, f"{ob.height:.2f} m", ha="center", va="center", fontsize=6)
    g = course.person.path
    ax.plot(g[:, 0], g[:, 1], "--", color="0.5", lw=1.0, label="marked ground path")
    for k, plan in enumerate(result.plans):
        label = f"planned paths ({len(result.plans)})" if k == 0 else None
        ax.plot(plan[:, 0], plan[:, 1], color="#00acc1", lw=0.8, zorder=3, label=label)  # over the robot's path
        ax.plot(*plan[-1], ".", color="#00838f", ms=3, zorder=3)
    ax.plot(result.person_path[:, 0], result.person_path[:, 1], color="#2e7d32", lw=1.6, label="person")
    ax.plot(result.robot_path[:, 0], result.robot_path[:, 1], color="#1565c0", lw=1.6, label="robot (Pm)")
    ax.plot(*result.robot_path[0], "o", color="#1565c0")
    ax.plot(*result.robot_path[-1], "s", color="#1565c0")
    for b in course.bystanders:
        ax.plot(b.path[:, 0], b.path[:, 1], ":", color="#8e24aa", lw=1.0, label="bystander path")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.grid(True, lw=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    metrics = (
        f"completion {result.completion_ratio * 100:.2f} %, length ratio {result.length_ratio * 100:.1f} %, "
        f"{result.path_error_text(1)}, "
        f"loss-of-track {result.loss_of_track_events}, collisions {result.collisions}"
    )
    ax.set_title((title + "\n" if title else "") + metrics, fontsize=8)
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
