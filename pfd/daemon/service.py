"""The daemon's lifecycle: start the devices, run the loop, and always leave the robot safe.

SIGINT and SIGTERM end the loop; whatever ends it (a signal, a finished job, an exception), the base is
commanded to zero, the pan axis parked and every device stopped before the coroutine returns.
"""

from __future__ import annotations

import asyncio
import math
import signal
from collections.abc import Callable

from pfd.config import PfdConfig
from pfd.daemon.loop import Clock, ControlLoop, Devices, stop_motion
from pfd.log import get_logger
from pfd.pipeline import FollowPipeline, TickOutputs

log = get_logger("service")


class TickNarrator:
    """Logs what the daemon does: mode and safety changes at once, a status line every ``every_s``."""

    def __init__(self, every_s: float = 1.0) -> None:
        self.every_s = every_s
        self._last_status = float("-inf")
        self._mode = ""
        self._reason = ""
        self._lost: bool | None = None
        self._acquired = False

    def __call__(self, out: TickOutputs) -> None:
        track = out.track
        if track is not None and track.position is not None and not self._acquired:
            self._acquired = True
            log.info("person acquired", t=round(out.t, 2), track_id=track.track_id, x=round(float(track.position[0]), 2), y=round(float(track.position[1]), 2))
        if track is not None and self._lost is not None and track.lost != self._lost:
            log.info("person lost" if track.lost else "person re-acquired", t=round(out.t, 2), loss_events=track.loss_events)
        if track is not None:
            self._lost = track.lost
        if out.mode != self._mode:
            log.info("follower mode", t=round(out.t, 2), mode=out.mode, previous=self._mode or None)
            self._mode = out.mode
        if out.stop_reason != self._reason:
            if out.stop_reason:
                log.warning("base held at zero", t=round(out.t, 2), reason=out.stop_reason)
            else:
                log.info("base released", t=round(out.t, 2))
            self._reason = out.stop_reason
        if out.t - self._last_status >= self.every_s:
            self._last_status = out.t
            log.info(
                "status",
                t=round(out.t, 2),
                mode=out.mode,
                v=round(out.v, 3),
                omega=round(out.omega, 3),
                pan_rate=round(out.pan_rate, 3),
                robot=None if out.pose is None else [round(out.pose.x, 2), round(out.pose.y, 2), round(math.degrees(out.pose.theta))],
                person=None if out.person_f0 is None else [round(float(c), 2) for c in out.person_f0],
                gap_m=None if out.gap is None else round(out.gap, 2),
                safety=round(out.safety_scale, 2),
            )


async def run_service(
    devices: Devices,
    pipeline: FollowPipeline,
    cfg: PfdConfig,
    clock: Clock,
    before_tick: Callable[[float], None] | None = None,
    after_tick: Callable[[TickOutputs], bool] | None = None,
    handle_signals: bool = True,
) -> ControlLoop:
    """Start the devices, home the pan unit, run the loop until stopped; leave the robot safe."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    signals = (signal.SIGINT, signal.SIGTERM) if handle_signals else ()
    for sig in signals:
        loop.add_signal_handler(sig, stop.set)
    narrator = TickNarrator()

    def finish_tick(out: TickOutputs) -> bool:
        narrator(out)
        return after_tick(out) if after_tick is not None else True

    control = ControlLoop(devices, pipeline, cfg.loop.rate_hz, clock, before_tick, finish_tick)
    started: list = []
    try:
        for device in devices.all():
            await device.start()
            started.append(device)
        pan = devices.pan.state()
        if pan is None or not pan.homed:
            devices.pan.home()
        log.info("daemon running", rate_hz=cfg.loop.rate_hz, algorithm=cfg.algorithm)
        await control.run(stop)
    finally:
        stop_motion(devices)
        devices.pan.park()
        for device in reversed(started):
            await device.stop()
        for sig in signals:
            loop.remove_signal_handler(sig)
        stats = control.stats
        log.info(
            "daemon stopped",
            ticks=stats.ticks,
            overruns=stats.overruns,
            failures=stats.failures,
            total_lateness_s=round(stats.total_lateness, 4),
            max_lateness_s=round(stats.max_lateness, 4),
        )
    return control
