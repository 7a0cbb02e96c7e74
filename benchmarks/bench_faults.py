"""pfd fault figures on the all-emulated bench: stale safety input to zero command, recovery, loop overruns.

Run ``python benchmarks/bench_faults.py`` (``--faults s300_unplug base_silent`` for some; ``--runs N`` to
repeat each). Every fault of the catalogue gets its own real-time run on the short course, injected 2 s after
the person starts walking. For the faults that take a safety reading away (the S300's scan, the base's
odometry) it prints the time from the reading going stale to the loop's zero command (target: at most one
tick, 33 ms) and, where the base still hears the daemon, to the base emulator taking the zero; for every
fault, the time from its end to a fresh reading and to the robot following again, and the loop's overruns
while it lasted.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
from pathlib import Path

from pfd.config import PfdConfig, with_overrides
from pfd.evaluation.emulated import FAST_HOMING, EmulatedBench
from pfd.evaluation.fault_runs import BenchRecord, run_bench
from pfd.evaluation.faults import (
    CATALOGUE,
    fault,
    recovery,
    stale_episodes,
    zero_at,
)
from pfd.sim_drivers.course import load_course

SAFETY_READINGS = ("scan", "odometry")


def _ms(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0] * 1e3:.1f} ms"
    return f"median {statistics.median(values) * 1e3:.1f} ms, max {max(values) * 1e3:.1f} ms over {len(values)}"


def _s(values: list[float | None]) -> str:
    got = [v for v in values if v is not None]
    missing = len(values) - len(got)
    text = "-" if not got else f"{got[0]:.2f} s" if len(got) == 1 else f"median {statistics.median(got):.2f} s, max {max(got):.2f} s"
    return text + (f" ({missing} runs never)" if missing else "")


def run_fault(name: str, seed: int) -> BenchRecord:
    home = Path(tempfile.mkdtemp(prefix="pfd-bench-")) / "biclops.home"
    cfg = with_overrides(PfdConfig(), biclops={**FAST_HOMING, "home_file": str(home)})
    return asyncio.run(run_bench(EmulatedBench(load_course("short"), cfg, seed), fault(name)))


def report(name: str, records: list[BenchRecord]) -> None:
    kind = CATALOGUE[name]
    reading = kind.affects
    held: list[float] = []
    at_base: list[float] = []
    fresh: list[float | None] = []
    following: list[float | None] = []
    overruns: list[int] = []
    late_ticks, worst = 0, 0.0
    for record in records:
        episode = record.episode
        assert episode is not None and episode.ended_at is not None
        start, end = episode.applied_at or episode.injected_at, episode.ended_at
        if reading in SAFETY_READINGS:
            for stale in stale_episodes(record.samples, reading, record.cfg):
                if not start <= stale.stale_at <= end:
                    continue
                held.append(stale.delay_s)
                late_ticks += stale.ticks_late
                zero = zero_at(record.commands, stale.held_at)
                if zero is not None:
                    at_base.append(zero - stale.stale_at)
        rec = recovery(record.samples, episode, record.cfg)
        fresh.append(rec.fresh_s)
        following.append(rec.following_s)
        late = [e["lateness_s"] for e in record.events if e["event"] == "loop overrun" and start <= e["t"] <= end]
        overruns.append(len(late))
        worst = max([worst, *late])
    period = 1.0 / records[0].cfg.loop.rate_hz
    injected = fault(name)  # what run_fault injects
    share = f"{injected.share * 100:g} %, " if injected.share else ""
    print(f"{name} ({kind.what}; {share}{injected.duration_s:.1f} s):")
    if reading in SAFETY_READINGS and not held:
        print(f"  the {reading} never went stale while the robot moved")
    elif reading in SAFETY_READINGS:
        # Without the base's link, the zero cannot reach it: its own watchdog stops it.
        at = "at the base emulator" if reading == "scan" else "at the base emulator (by its own watchdog, if it hears nothing)"
        print(
            f"  {reading} stale -> zero command: {_ms(held)} (target <= {period * 1e3:.1f} ms, one tick); "
            f"ticks that moved after it went stale: {late_ticks}; -> zero {at}: {_ms(at_base)}"
        )
    print(f"  recovery from the fault's end: {reading} fresh after {_s(fresh)}, following again after {_s(following)}")
    print(f"  loop overruns during the fault: {sum(overruns)} in {len(records)} run(s) (max {worst * 1e3:.1f} ms late; target 0)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--faults", nargs="+", choices=list(CATALOGUE), default=list(CATALOGUE), help="the faults to run (default: all)")
    p.add_argument("--runs", type=int, default=1, help="runs of each fault (seeds 0, 1, ...)")
    args = p.parse_args(argv)
    print(f"pfd fault figures on the all-emulated bench (short course, real time), Python {sys.version.split()[0]}")
    for name in args.faults:
        report(name, [run_fault(name, seed) for seed in range(args.runs)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
