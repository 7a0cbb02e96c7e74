"""pfd daemon memory over a long all-emulated run: the daemon's resident memory must stay flat.

Run ``python benchmarks/bench_memory.py [--minutes 30] [--record DIR]``. The daemon runs with its four real
drivers against the emulated world while a person walks laps of a 6 m x 4 m room for the whole run (so
the tracker, the path generator and the follower work all the time); the daemon's resident set size is
sampled every 10 s. Printed: the first sample after warm-up, the last, the peak, and the growth per
10 minutes fitted over the second half of the run, against the first sample (the reference: flat is 0).
"""

from __future__ import annotations

import argparse
import asyncio
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pfd.config import PfdConfig, with_overrides
from pfd.daemon.service import run_service
from pfd.evaluation.emulated import FAST_HOMING, EmulatedBench
from pfd.pipeline import FollowPipeline
from pfd.sim_drivers.course import course_from_dict

SAMPLE_S = 10.0
WARM_UP_S = 60.0


def laps_course(minutes: float):
    """A person walking laps of a rounded rectangle in a walled room for ``minutes`` (and a bit)."""
    lap = [[0.0, 0.0], [3.0, 0.0], [3.6, 0.6], [3.6, 1.4], [3.0, 2.0], [0.0, 2.0], [-0.6, 1.4], [-0.6, 0.6]]
    lap_length = 3.0 + 2 * 0.849 + 0.8 + 3.0 + 2 * 0.849 + 0.8
    laps = int(minutes * 60 * 0.5 / lap_length) + 2
    path = [p for _ in range(laps) for p in lap] + [[0.0, 0.0]]
    return course_from_dict(
        {
            "name": "laps",
            "wall": [{"points": [[-2.6, -1.5], [5.6, -1.5], [5.6, 3.5], [-2.6, 3.5], [-2.6, -1.5]]}],
            "person": {"path": path, "speed": 0.5, "start_after": 2.5},
            "robot": {"pose": [-1.2, 0.0, 0.0]},
        },
        "laps",
    )


def rss_mib() -> float:
    """This process's resident set size now (Linux /proc), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


async def run(minutes: float, record: str | None) -> list[tuple[float, float]]:
    cfg = with_overrides(
        PfdConfig(),
        sim={"max_time_s": minutes * 60 + 120},
        biclops={**FAST_HOMING, "home_file": str(Path(tempfile.mkdtemp()) / "biclops.home")},
    )
    bench = EmulatedBench(laps_course(minutes), cfg, 0)
    samples: list[tuple[float, float]] = []
    start = time.monotonic()
    next_sample = start
    telemetry = None
    try:
        await bench.start()
        if record:
            from pfd.daemon.telemetry import TelemetryWriter

            telemetry = TelemetryWriter(with_overrides(bench.cfg, telemetry={"record": True, "directory": record}))

        def until(out) -> bool:
            nonlocal next_sample
            now = time.monotonic()
            if now >= next_sample:
                samples.append((now - start, rss_mib()))
                next_sample += SAMPLE_S
            return now - start < minutes * 60

        await run_service(bench.devices, FollowPipeline(bench.cfg), bench.cfg, bench.clock, after_tick=until, handle_signals=False, telemetry=telemetry)
    finally:
        await bench.stop()
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--record", metavar="DIR", help="record telemetry to DIR while running")
    args = parser.parse_args()
    samples = asyncio.run(run(args.minutes, args.record))
    t, rss = (np.array(v) for v in zip(*samples))
    warm = t >= min(WARM_UP_S, t[-1] / 2)
    late = t >= t[-1] / 2
    slope = float(np.polyfit(t[late], rss[late], 1)[0]) * 600.0 if late.sum() >= 2 else float("nan")
    first = float(rss[warm][0])
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(f"pfd daemon memory, all-emulated bench, {t[-1] / 60:.1f} min, Python {sys.version.split()[0]}" + (", recording" if args.record else ""))
    print(
        f"resident: {first:.1f} MiB after warm-up, {rss[-1]:.1f} MiB at the end ({rss[-1] / first:.3f} x), peak {peak_kib / 1024:.1f} MiB; "
        f"growth over the second half {slope:+.2f} MiB per 10 min (target: flat, 0)"
    )


if __name__ == "__main__":
    main()
