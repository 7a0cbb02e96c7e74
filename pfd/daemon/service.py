"""The daemon's lifecycle: start the devices, run the loop, and always leave the robot safe.

Start-up supervises each device: one that fails to start (unplugged, powered off, still booting) is
tried again with a growing delay while the others wait, and the daemon tells systemd it is ready only
once all four are up. A configuration error is not retried: it ends the daemon (exit status 2). Then
the loop runs; after every tick the daemon's state is derived (:mod:`pfd.daemon.states`), systemd's
watchdog is fed from the loop itself (a stalled loop gets the process restarted), the tick is
recorded and the status socket updated.

SIGINT and SIGTERM zero the base at once and end the loop; whatever ends it (a signal, a finished job,
an exception), the base is commanded to zero, the pan axis parked and every device stopped before the
coroutine returns.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import time
from collections.abc import Callable
from concurrent.futures import Executor
from typing import TYPE_CHECKING, Any

from pfd.config import PfdConfig
from pfd.daemon.loop import FAILURE_LOG_EVERY, Clock, ControlLoop, Devices, Episodes, stop_motion
from pfd.daemon.sd_notify import Notifier, encode
from pfd.daemon.states import StateChange, StateMachine
from pfd.daemon.status import StatusServer
from pfd.drivers.interfaces import Device
from pfd.errors import DeviceError
from pfd.log import get_logger
from pfd.pipeline import FollowPipeline, TickOutputs

if TYPE_CHECKING:
    from pfd.daemon.telemetry import TelemetryWriter

log = get_logger("service")

START_GRACE_S = 30.0
"""While a device is being waited for, systemd's start timeout is pushed this far past the next retry."""


class TickNarrator:
    """Logs what the daemon does: mode and safety changes at once, a status line every ``every_s``."""

    def __init__(self, every_s: float = 1.0) -> None:
        self.every_s = every_s
        self._last_status = float("-inf")
        self._mode = ""
        self._reason = ""
        self._lost: bool | None = None
        self._acquired = False
        self._unusable = Episodes("depth frames unusable: too few pixels hold depth (is the camera covered or blinded?)", "depth frames usable again", log)

    def __call__(self, out: TickOutputs) -> None:
        self._frames(out)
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
            if out.stop_reason and self._reason:  # the same hold, for another reason now: no second warning
                log.info("base still held", t=round(out.t, 2), reason=out.stop_reason, was=self._reason)
            elif out.stop_reason:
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


    def _frames(self, out: TickOutputs) -> None:
        """An episode of frames too empty to use (a covered or blinded camera): logged at its start and end."""
        if out.frame_untrusted:
            self._unusable.event(out.t)
        elif out.frame_processed:
            self._unusable.quiet(out.t)


class _Quiet:
    """Runs a side task of the tick (recording, status) so that its failure is logged once and counted,
    never taken for a failure of the control loop."""

    def __init__(self, what: str) -> None:
        self.what = what
        self.failures = 0

    def __call__(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except Exception:
            self.failures += 1
            if self.failures == 1 or self.failures % FAILURE_LOG_EVERY == 0:
                log.exception(f"{self.what} failed; the robot carries on", failures=self.failures)


async def _start_supervised(device: Device, name: str, cfg: PfdConfig, stop: asyncio.Event, waiting: Callable[[str], None]) -> bool:
    """Start one device, trying again with a growing delay until it starts or ``stop`` is set.

    Device errors are retried (each new error is logged once, with what it says to check); anything
    else (a configuration error) ends the start-up.
    """
    delay, last = cfg.service.start_retry_min_s, ""
    while not stop.is_set():
        try:
            await device.start()
            if last:
                log.info("device started", device=name)
            return True
        except DeviceError as exc:
            if str(exc) != last:
                last = str(exc)
                log.error("device not starting; trying again", device=name, error=last, retry_s=delay)
            waiting(f"waiting for the {name}: {last}")
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), delay)
            delay = min(2.0 * delay, cfg.service.start_retry_max_s)
    return False


async def run_service(
    devices: Devices,
    pipeline: FollowPipeline,
    cfg: PfdConfig,
    clock: Clock,
    before_tick: Callable[[float], None] | None = None,
    after_tick: Callable[[TickOutputs], bool] | None = None,
    handle_signals: bool = True,
    *,
    notifier: Notifier | None = None,
    telemetry: TelemetryWriter | None = None,
    status: StatusServer | None = None,
    motion: bool = True,
    status_every_s: float = 1.0,
    step_executor: Executor | None = None,
) -> ControlLoop:
    """Start the devices (supervised), run the loop until stopped; leave the robot safe.

    ``notifier`` speaks to systemd, ``telemetry`` records every tick, ``status`` serves the state to
    `pfd status`; with ``motion`` off (a dry run) the base and pan get zeros only and the pan is not parked.
    ``step_executor`` is where the loop runs the pipeline's step (see :class:`ControlLoop`).
    """
    notify = notifier if notifier is not None else Notifier.from_environment({})
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    signals = (signal.SIGINT, signal.SIGTERM) if handle_signals else ()

    received: list[signal.Signals] = []

    def on_signal(sig: signal.Signals) -> None:
        received.append(sig)
        stop.set()
        _safely(stop_motion, devices)  # zero now, not at the next tick

    for sig in signals:
        loop.add_signal_handler(sig, on_signal, sig)
    machine = StateMachine(clock.now())
    narrator = TickNarrator(status_every_s)
    record = _Quiet("recording")
    names = {id(d): n for n, d in zip(("pan unit", "laser scanner", "camera", "base"), devices.all())}

    def changed(change: StateChange | None) -> None:
        if change is None:
            return
        log.info("state", state=change.state.value, previous=change.previous.value, reason=change.reason or None, t=round(change.t, 2))
        notify.status(change.describe())
        if telemetry is not None:
            record(telemetry.write_event, change.t, "info", f"state {change.describe()}", previous=change.previous.value)
        if status is not None:
            status.update(state=change.state.value, reason=change.reason, since=round(change.t, 3))

    def finish_tick(out: TickOutputs) -> bool:
        notify.keepalive(time.monotonic())
        inputs = control.last_inputs
        pan = inputs.pan if inputs is not None else None
        changed(machine.tick(out.t, out, pan is not None and pan.homed))
        narrator(out)
        if telemetry is not None and inputs is not None and control.fresh:  # a held tick ran no step: nothing new
            record(telemetry.write_tick, inputs, out)
        return after_tick(out) if after_tick is not None else True

    control = ControlLoop(
        devices, pipeline, cfg.loop.rate_hz, clock, before_tick, finish_tick, overrun_stop_s=cfg.loop.overrun_stop_s, motion=motion,
        step_executor=step_executor,
    )
    control.interrupted_by = received  # the signals that stopped the run, if any
    started: list[Device] = []
    try:
        if status is not None:
            await status.start()
            status.latest = lambda: _snapshot(control)
            status.on_request = lambda request: _queue_request(control, request)
            status.update(pid=os.getpid(), algorithm=cfg.algorithm, dry_run=not motion, state=machine.state.value, reason=machine.reason)
        notify.status(machine.state.value + ": " + machine.reason)

        async def start_one(device: Device) -> None:
            def waiting(what: str) -> None:
                changed(machine.waiting_for(clock.now(), what))
                # Waiting for a device is not a hung start: keep systemd's start timeout ahead of the retries.
                notify.send(encode(EXTEND_TIMEOUT_USEC=int((cfg.service.start_retry_max_s + START_GRACE_S) * 1e6)))

            if await _start_supervised(device, names[id(device)], cfg, stop, waiting):
                started.append(device)

        await asyncio.gather(*(start_one(d) for d in devices.all()))
        if not stop.is_set():
            capped = pipeline.adopt_base_limits(devices.base.limits())
            if capped:
                log.warning("base speed capped", reason=capped)
            pan = devices.pan.state()
            if pan is None or not pan.homed:
                devices.pan.home()
            notify.ready("running: devices up")
            log.info("daemon running", rate_hz=cfg.loop.rate_hz, algorithm=cfg.algorithm, dry_run=not motion)
            await control.run(stop)
    finally:
        notify.stopping()
        changed(machine.shutting_down(clock.now(), "shutting down"))
        _safely(stop_motion, devices)
        if motion:
            _safely(devices.pan.park)
        for device in reversed(started):
            try:
                await device.stop()
            except Exception:
                log.exception("device did not stop cleanly", device=names[id(device)])
        for sig in signals:
            loop.remove_signal_handler(sig)
        if telemetry is not None:
            _safely(telemetry.close)
        if status is not None:
            await status.stop()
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


def _safely(fn: Callable[..., Any], *args: Any) -> None:
    """Shutdown steps: each is tried whatever the previous one did."""
    try:
        fn(*args)
    except Exception:
        log.exception("shutdown step failed", step=getattr(fn, "__name__", str(fn)))


def _queue_request(control: ControlLoop, request: str) -> dict[str, Any]:
    """An operator's follow or release, handed to the next tick."""
    control.requests.append(request)
    log.info("operator request", request=request)
    return {"note": "taken on the next tick", "engagement": control.pipeline.engagement_status}


def _snapshot(control: ControlLoop) -> dict[str, Any]:
    """What `pfd status` shows of the latest tick (nothing before the first)."""
    out, stats = control.last, control.stats
    engagement = control.pipeline.engagement_status
    if out is None:
        return {"ticks": stats.ticks, "engagement": engagement}
    track = out.track
    return {
        "t": round(out.t, 3),
        "engagement": engagement,
        "mode": out.mode,
        "stop_reason": out.stop_reason,
        "v": round(out.v, 3),
        "omega": round(out.omega, 3),
        "person": None if out.person_f0 is None else [round(float(c), 3) for c in out.person_f0],
        "track_id": None if track is None else track.track_id,
        "loss_events": None if track is None else track.loss_events,
        "ticks": stats.ticks,
        "held_ticks": stats.held_ticks,
        "overruns": stats.overruns,
        "failures": stats.failures,
        "max_lateness_s": round(stats.max_lateness, 4),
    }
