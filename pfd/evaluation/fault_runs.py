"""One run of the all-emulated bench with a fault of the catalogue injected, and its record.

Apart from :mod:`pfd.evaluation.faults` (the catalogue, the world's side and the judges), which the bench
itself imports, so that nothing imports in a circle.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, cast

import structlog

from pfd.config import PfdConfig
from pfd.daemon.loop import LoopStats
from pfd.daemon.service import run_service
from pfd.evaluation.emulated import EmulatedBench
from pfd.evaluation.faults import BaseCommand, Fault, FaultEpisode, TickSample, tick_sample
from pfd.log import get_logger
from pfd.pipeline import FollowPipeline, TickInputs, TickOutputs

log = get_logger("faults")


class ObservedPipeline(FollowPipeline):
    """The pipeline, keeping the inputs of its latest tick (what the loop holds as ``last_inputs``)."""

    last_inputs: TickInputs | None = None

    def step(self, inp: TickInputs) -> TickOutputs:
        self.last_inputs = inp
        return super().step(inp)


@dataclass
class BenchRecord:
    """What one bench run saw: every tick, every log event (stamped ``t``), the loop's counters, each
    device's health at the end, and the base emulator's drive targets from the injection (or the start) on."""

    cfg: PfdConfig
    episode: FaultEpisode | None
    samples: list[TickSample]
    events: list[dict[str, Any]]
    stats: LoopStats
    health: dict[str, Any]
    commands: list[BaseCommand]


_LEVELS = {"warn": "warning", "exception": "error"}


@contextmanager
def recorded_logs(clock: Callable[[], float]) -> Iterator[list[dict[str, Any]]]:
    """Every log event while in the block, stamped ``t`` on ``clock``, instead of printed.

    Like :func:`structlog.testing.capture_logs`, the configured processor list is changed in place (bound
    loggers hold on to it) and restored afterwards.
    """
    events: list[dict[str, Any]] = []

    def keep(logger: Any, method: str, event: dict[str, Any]) -> dict[str, Any]:
        events.append({**event, "t": clock(), "log_level": _LEVELS.get(method, method)})
        raise structlog.DropEvent

    processors = structlog.get_config()["processors"]
    saved = list(processors)
    processors[:] = [keep]
    structlog.configure(processors=processors)
    try:
        yield events
    finally:
        processors[:] = saved
        structlog.configure(processors=processors)


REPORT_GRACE_S = 1.0
"""A world that has not reported a fault's end this long after it was due ends the run anyway."""


DEVICE_NAMES = ("pan", "laser", "camera", "base")
"""The keys of :attr:`BenchRecord.health`, in the order of :meth:`Devices.all <pfd.daemon.loop.Devices.all>`."""


class _Schedule:
    """The after-tick hook of a run: records the tick, injects the fault when due, says when to end."""

    def __init__(self, bench: EmulatedBench, pipeline: ObservedPipeline, fault: Fault | None, at_s: float, recovery_s: float,
                 on_tick: Callable[[TickSample], None] | None) -> None:  # fmt: skip
        self.bench, self.pipeline, self.fault, self.recovery_s, self.on_tick = bench, pipeline, fault, recovery_s, on_tick
        self.inject_at = bench.walking_at + at_s
        self.samples: list[TickSample] = []
        self.episode: FaultEpisode | None = None
        self._end_logged = False

    def __call__(self, out: TickOutputs) -> bool:
        inp = self.pipeline.last_inputs
        if inp is not None:
            self.samples.append(tick_sample(inp, out))
            if self.on_tick is not None:
                self.on_tick(self.samples[-1])
        if self.fault is not None and self.episode is None and out.t >= self.inject_at:
            self.episode = self.bench.inject(self.fault)
            log.info("fault injected", fault=self.fault.name, duration_s=self.fault.duration_s, share=self.fault.share or None)
        episode = self.episode
        if episode is not None and episode.ended_at is not None and out.t >= episode.ended_at and not self._end_logged:
            self._end_logged = True
            log.info("fault ended", fault=episode.fault.name, lasted_s=round(episode.ended_at - (episode.applied_at or episode.injected_at), 3))
        return self.bench.running(out) and out.t < self._end()

    def _end(self) -> float:
        """Loop time at which the run ends: ``recovery_s`` after the fault's end (never without a fault)."""
        if self.fault is None:
            return math.inf
        episode = self.episode
        if episode is not None and episode.ended_at is not None:
            return episode.ended_at + self.recovery_s
        due = (self.inject_at if episode is None else episode.injected_at) + self.fault.duration_s
        return due + REPORT_GRACE_S + self.recovery_s


async def run_bench(
    bench: EmulatedBench,
    fault: Fault | None,
    *,
    at_s: float = 2.0,
    recovery_s: float = 3.0,
    on_tick: Callable[[TickSample], None] | None = None,
    handle_signals: bool = False,
) -> BenchRecord:
    """Start ``bench``, run the daemon on it with ``fault`` injected ``at_s`` after the person starts
    walking, until ``recovery_s`` after the fault's end (without a fault: until the world is done or a
    signal stops the daemon); then stop the bench. ``on_tick`` sees each tick's sample as it is taken."""
    with recorded_logs(bench.clock.now) as events:
        try:
            await bench.start()
            pipeline = ObservedPipeline(bench.cfg)
            schedule = _Schedule(bench, pipeline, fault, at_s, recovery_s, on_tick)
            control = await run_service(
                bench.devices, pipeline, bench.cfg, bench.clock, after_tick=schedule, handle_signals=handle_signals
            )
            episode = schedule.episode
            commands = await bench.world.base_commands(episode.injected_at if episode is not None else 0.0)
            # each driver has its own health() report; the device interfaces declare none
            health = {name: cast(Any, device).health() for name, device in zip(DEVICE_NAMES, bench.devices.all())}
        finally:
            await bench.stop()
    return BenchRecord(bench.cfg, episode, schedule.samples, events, control.stats, health, commands)
