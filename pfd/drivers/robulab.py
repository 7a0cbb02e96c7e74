"""The Robosoft robuLAB10 base as pfd's mobile base, over a PURE client (:mod:`pfd.drivers.pure.client`).

:class:`RobulabBase` is the :class:`~pfd.drivers.interfaces.MobileBase` the daemon uses. It discovers the
services through the Directory (instance numbers differ between Robosoft robots), reads the limits and
the wheel track, subscribes to the drive status, the pose and the battery, and keeps the base's 1 s
watchdog fed by resending the latest velocity command at a fixed rate, changed or not: a loop that sent
only changes would make the robot stutter. When the status streams go stale (the controller restarted,
or the network went away) it reports the link lost, which stops the pipeline, and re-subscribes with
backoff until they flow again.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import math
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

from pfd.config import PfdConfig
from pfd.core.readings import BaseLimits, BaseStatus, Odometry
from pfd.drivers.interfaces import MobileBase
from pfd.drivers.pure import codec as pc
from pfd.drivers.pure.client import DatagramEndpoint, PureClient, Slot, Trace, discover
from pfd.errors import DeviceConnectionError, DeviceError, DeviceInitError
from pfd.geometry import Pose2D
from pfd.log import get_logger

log = get_logger("robulab")

SUPERVISE_PERIOD_S = 0.05
"""How often the stream ages are judged."""
RESUBSCRIBE_BACKOFF_S = (0.2, 2.0)
"""First and longest wait between re-subscription attempts while a stream stays stale."""
STALE_PERIODS = 3
LOSS_WINDOW_S = 2.0
"""The drive status rate is judged over this much recent time ..."""
LOSS_WARN_FRACTION = 0.85
"""... a rate under this fraction of the subscribed one means datagrams are being lost ..."""
LOSS_CLEAR_FRACTION = 0.95
"""... and the loss is over once it is back above this."""
"""A periodic stream is stale after this many periods without a notification (never sooner than link_loss_s)."""
STOP_FRAMES = 3
STOP_FRAME_GAP_S = 0.01
"""Stop frames are spaced a little: UDP losses come in bursts."""


class RobulabBase(MobileBase):
    """The robuLAB10 as pfd's mobile base; nothing the control loop calls ever blocks or raises."""

    def __init__(
        self,
        cfg: PfdConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        trace: Trace | None = None,
        endpoint: DatagramEndpoint | None = None,
    ) -> None:
        self.cfg = cfg
        self._rc = cfg.robulab
        self._sign = float(cfg.robulab.omega_sign)
        self.client = PureClient(cfg.robulab, clock=clock, trace=trace, endpoint=endpoint)
        self._clock = clock
        self.services: pc.ServiceMap | None = None
        self.properties: pc.DifferentialProperties | None = None
        r = cfg.robot
        self._limits = BaseLimits(r.max_v, r.max_omega, r.max_accel, r.max_alpha)
        self._v_range = (-r.max_v, r.max_v)
        self._w_range = (-r.max_omega, r.max_omega)
        self._target = (0.0, 0.0)
        """The latest command in the base's own convention (omega_sign applied)."""
        self._commanded_at: float | None = None
        self._enable_since: float | None = None
        self._timed_out = False
        self._slots: dict[str, Slot] = {}
        self._periods: dict[str, int] = {}
        self._subscribed_at: dict[str, float] = {}
        self._initial: Odometry | None = None
        self._last_ticks: int | None = None
        self._disabled_since: float | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._started = False
        self._link_lost = False
        self._rate_samples: deque[tuple[float, int]] = deque()  # (time, drive statuses received so far)
        self._lossy = False
        self._up_at = -math.inf
        self._stats = {
            "link_losses": 0,
            "resubscriptions": 0,
            "resubscribe_failures": 0,
            "command_timeouts": 0,
            "keepalive_sent": 0,
            "keepalive_late": 0,
            "keepalive_errors": 0,
            "restarts_seen": 0,
            "lossy_episodes": 0,
        }
        self._last_error = ""
        self._variant_warned = False

    # -- lifecycle ---------------------------------------------------------------------------------

    async def start(self) -> None:
        """Discover, read the limits and the pose, subscribe, then keep the drive command flowing."""
        if self._started:
            return
        await self.client.open()
        try:
            await self._connect()
        except BaseException:
            self.client.close()
            raise
        self._started = True
        self._up_at = self._clock()
        self._commanded_at, self._timed_out = None, False  # nothing commanded before this start moves the base
        self._tasks = [
            asyncio.create_task(self._keepalive(), name="robulab-keepalive"),
            asyncio.create_task(self._supervise(), name="robulab-supervise"),
        ]
        atexit.register(self._exit_stop)

    async def _connect(self) -> None:
        client, rc = self.client, self._rc
        services = self.services = await discover(client)
        drive, pose = services.instances["differential"], services.instances["localization"]
        reply = await client.request(pc.Action.GET, drive)
        try:
            self._set_limits(pc.parse_properties(reply.payload))
            initial = pc.parse_pose((await client.request(pc.Action.GET, pose)).payload)
        except pc.PureDecodeError as exc:
            raise DeviceInitError(f"unexpected reply from the robuLAB10 at {client.where}: {exc}") from None
        self._initial = Odometry(self._clock(), self._to_rep103(initial), 0.0, 0.0)
        self._slots["drive"] = client.route(drive, pc.parse_drive_status, self._on_drive)
        self._slots["pose"] = client.route(pose, pc.parse_pose_status)
        self._periods = {"drive": rc.drive_period, "pose": rc.pose_period}
        battery = services.get("battery")
        if battery is not None:
            self._slots["battery"] = client.route(battery, pc.parse_battery_status)
            self._periods["battery"] = rc.battery_period
        for stream in ("drive", "pose"):
            await self._subscribe(stream)
        if battery is not None:
            try:
                await self._subscribe("battery")
            except DeviceError as exc:
                log.warning("robulab_battery_unavailable", error=str(exc))

    async def stop(self) -> None:
        """Stop frames (enable 0, zero speeds) three times, unsubscribe, close; a second stop does nothing."""
        if not self._started:
            return
        self._started = False
        atexit.unregister(self._exit_stop)
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        for i in range(STOP_FRAMES):
            if i:
                await asyncio.sleep(STOP_FRAME_GAP_S)
            self.client.send(self._stop_frame())
        instances = [self.services.instances[_SERVICE[s]] for s in self._slots] if self.services else []
        results = await asyncio.gather(
            *(
                self.client.request(
                    pc.Action.DELETE, pc.NOTIFICATION_INSTANCE, pc.unsubscribe_payload(i), idempotent=True
                )
                for i in instances
            ),
            return_exceptions=True,
        )
        failed = [str(r) for r in results if isinstance(r, Exception)]
        if failed:
            log.info("robulab_unsubscribe_incomplete", errors=failed[:1], note="the server drops them when it restarts")
        self.client.close()
        log.info("robulab_stopped", **self._stats)

    # -- what the control loop calls ---------------------------------------------------------------

    def command(self, v: float, omega: float) -> None:
        """Store the twist (clamped to config and base limits) for the keep-alive task to send."""
        if not (math.isfinite(v) and math.isfinite(omega)):
            v = omega = 0.0
        w = omega * self._sign
        self._target = (
            min(max(v, self._v_range[0]), self._v_range[1]),
            min(max(w, self._w_range[0]), self._w_range[1]),
        )
        self._commanded_at = self._clock()

    def odometry(self) -> Odometry | None:
        """The newest pose notification (or the start-up GET) with the measured speeds of the drive status."""
        slot = self._slots.get("pose")
        if slot is None or slot.value is None:
            return self._initial
        drive = self._slots["drive"].value
        v, w = (drive.current_v, drive.current_omega * self._sign) if drive is not None else (0.0, 0.0)
        return Odometry(slot.received, self._to_rep103(slot.value), v, w)

    def status(self) -> BaseStatus:
        now = self._clock()
        slot = self._slots.get("drive")
        if not self._started or slot is None:
            return BaseStatus(now, False, False, error="not started")
        drive: pc.DriveStatus | None = slot.value
        t = slot.received if drive is not None else now
        if self._drive_silence(now) > self._rc.link_loss_s:
            return BaseStatus(t, False, False, error="link lost")
        if drive is None:
            return BaseStatus(t, False, False)
        if drive.state is pc.DriveState.ERROR:
            return BaseStatus(t, False, False, error="base error")
        if drive.state is pc.DriveState.DISABLED:
            return BaseStatus(t, False, False, error=self._disabled_error(now))
        return BaseStatus(t, True, False)

    def limits(self) -> BaseLimits:
        return self._limits

    # -- extras ------------------------------------------------------------------------------------

    async def reset_pose(self, x: float = 0.0, y: float = 0.0, theta: float = 0.0) -> None:
        """Set the base's odometry pose (REPLACE on the Localization service)."""
        if self.services is None:
            raise DeviceConnectionError("the robuLAB10 is not started; start() it first")
        instance = self.services.instances["localization"]
        payload = pc.pose_replace_payload(x, y * self._sign, theta * self._sign)
        await self.client.request(pc.Action.REPLACE, instance, payload)
        slot = self._slots["pose"]
        slot.value = pc.LocalizationPose(x, y * self._sign, theta * self._sign)
        slot.received = self._clock()

    def drive_status(self) -> pc.DriveStatus | None:
        """The newest Differential status as the base sent it (its own omega sign), for diagnostics."""
        slot = self._slots.get("drive")
        return None if slot is None else slot.value

    def battery(self) -> tuple[pc.BatteryState, int] | None:
        slot = self._slots.get("battery")
        if slot is None or slot.value is None:
            return None
        return slot.value.state, slot.value.percent

    def health(self) -> dict[str, Any]:
        """Stream ages and rates, link counters and recoveries, for diagnostics and supervision."""
        now = self._clock()
        c = self.client.counters
        streams: dict[str, dict[str, Any]] = {
            name: {
                "age_s": round(now - slot.received, 3) if slot.count else None,
                "rate_hz": round(slot.rate(now), 2),
                "count": slot.count,
                "period": self._periods.get(name),
            }
            for name, slot in self._slots.items()
        }
        return {
            "connected": self._started and self._drive_silence(now) <= self._rc.link_loss_s,  # as status() judges
            "where": self.client.where,
            "services": dict(self.services.instances) if self.services else {},
            "streams": streams,
            "notifications_per_s": round(sum(s["rate_hz"] for s in streams.values()), 2),
            **asdict(c),
            "bad_datagrams": c.bad_datagrams,
            **self._stats,
            "commanding": self._commanded_at is not None and not self._timed_out,
            "last_error": self._last_error,
        }

    # -- internals ---------------------------------------------------------------------------------

    def _set_limits(self, props: pc.DifferentialProperties) -> None:
        """Take the stricter of the configuration and the base's own limits (ignoring nonsense values)."""
        self.properties = props
        r = self.cfg.robot
        self._v_range = (_lower(-r.max_v, props.min_v), _upper(r.max_v, props.max_v))
        w_lo, w_hi = _lower(-r.max_omega, props.min_omega), _upper(r.max_omega, props.max_omega)
        self._w_range = (w_lo, w_hi)
        width = {"track_width": props.width} if math.isfinite(props.width) and props.width > 0 else {}
        self._limits = BaseLimits(
            max_v=self._v_range[1],
            max_omega=min(w_hi, -w_lo),
            max_accel=_upper(_upper(r.max_accel, props.max_accel), props.max_decel),
            max_alpha=_upper(_upper(r.max_alpha, props.max_alpha), props.max_alpha_decel),
            **width,
        )
        log.info("robulab_properties", **props._asdict(), effective=asdict(self._limits))

    def _disabled_error(self, now: float) -> str:
        """Disabled although enabled commands have gone out for a while: the base refuses to move."""
        if self._enable_since is None or self._disabled_since is None:
            return ""
        if now - max(self._enable_since, self._disabled_since) <= self._rc.link_loss_s:
            return ""
        return "disabled while commanded (e-stop, bumper, or motor power off?)"

    def _to_rep103(self, pose: pc.LocalizationPose) -> Pose2D:
        """A base turning clockwise for positive omega (omega_sign -1) has a mirrored frame: flip y and theta."""
        return Pose2D(pose.x, pose.y * self._sign, pose.theta * self._sign)

    def _drive_instance(self) -> int:
        return self.services.instances["differential"] if self.services else pc.ROBULAB10_INSTANCES["differential"]

    def _stop_frame(self) -> bytes:
        return pc.build_drive_command(self._drive_instance(), 0.0, 0.0, enable=False, variant=self._rc.variant)

    async def _subscribe(self, stream: str) -> None:
        assert self.services is not None
        payload = pc.subscribe_payload(self.services.instances[_SERVICE[stream]], self._periods[stream])
        await self.client.request(pc.Action.INSERT, pc.NOTIFICATION_INSTANCE, payload, idempotent=True)
        self._subscribed_at[stream] = self._clock()

    def _stream_age(self, stream: str, now: float) -> float:
        """Time since the stream last delivered or was (re-)subscribed: when to subscribe it again."""
        return now - max(self._slots[stream].received, self._subscribed_at.get(stream, -math.inf))

    def _drive_silence(self, now: float) -> float:
        """Time since the last drive status (or since start-up, before the first): the link's health.

        A re-subscription does not reset it: until a status arrives, the last one says nothing of now.
        """
        slot = self._slots["drive"]
        return now - (slot.received if slot.count else self._up_at)

    def _stale_after(self, stream: str) -> float | None:
        """How old a stream may get; None for a non-drive stream with period 0 (its rate is not defined)."""
        if stream == "drive":
            return self._rc.link_loss_s
        period = self._periods[stream]
        return max(self._rc.link_loss_s, STALE_PERIODS * period * pc.TICK_S) if period else None

    def _on_drive(self, status: pc.DriveStatus, t: float) -> None:
        if self._last_ticks is not None and status.timestamp < self._last_ticks:
            self._stats["restarts_seen"] += 1
            log.warning(
                "robulab_controller_restarted",
                ticks=status.timestamp,
                before=self._last_ticks,
                restarts=self._stats["restarts_seen"],
            )
        self._last_ticks = status.timestamp
        if status.state is not pc.DriveState.DISABLED:
            self._disabled_since = None
        elif self._disabled_since is None:
            self._disabled_since = t
        layout = "robulab10" if status.state is not None else "roburoc4"
        if layout != self._rc.variant and not self._variant_warned:
            self._variant_warned = True
            log.warning(
                "robulab_variant_mismatch",
                configured=self._rc.variant,
                seen=layout,
                note=f'the base sends {layout}-layout drive statuses: set robulab.variant = "{layout}"',
            )

    def _next_command(self, now: float) -> tuple[bool, float, float]:
        """(enable, v, omega) to send: the latest command, zero once it is older than command_timeout_s."""
        if self._commanded_at is None:
            return False, 0.0, 0.0
        if now - self._commanded_at > self._rc.command_timeout_s:
            if not self._timed_out:
                self._timed_out = True
                self._stats["command_timeouts"] += 1
                log.warning(
                    "robulab_command_timeout",
                    after_s=self._rc.command_timeout_s,
                    note="the control loop stopped commanding; holding the base at zero",
                )
            return True, 0.0, 0.0
        if self._timed_out:
            self._timed_out = False
            log.info("robulab_commands_resumed", command_timeouts=self._stats["command_timeouts"])
        return True, *self._target

    async def _keepalive(self) -> None:
        """Send the drive command at keepalive_hz whatever happens; no error leaves this task."""
        loop = asyncio.get_running_loop()
        period = 1.0 / self._rc.keepalive_hz
        deadline = loop.time()
        while True:
            try:
                enable, v, w = self._next_command(self._clock())
                if enable and self._enable_since is None:
                    self._enable_since = self._clock()
                elif not enable:
                    self._enable_since = None
                if self.client.send(
                    pc.build_drive_command(self._drive_instance(), v, w, enable=enable, variant=self._rc.variant)
                ):
                    self._stats["keepalive_sent"] += 1
            except Exception as exc:
                self._stats["keepalive_errors"] += 1
                self._last_error = f"keep-alive: {exc}"
                log.exception("robulab_keepalive_error", errors=self._stats["keepalive_errors"])
                self.client.send(self._stop_frame())
            deadline += period
            delay = deadline - loop.time()
            if delay < 0:
                self._stats["keepalive_late"] += 1
                deadline, delay = loop.time(), 0.0
            await asyncio.sleep(delay)

    async def _supervise(self) -> None:
        """Judge the stream ages; report the link lost and re-subscribe stale streams with backoff."""
        backoff = RESUBSCRIBE_BACKOFF_S[0]
        next_try = -math.inf
        while True:
            await asyncio.sleep(SUPERVISE_PERIOD_S)
            now = self._clock()
            stale = [
                s
                for s in self._slots
                if (limit := self._stale_after(s)) is not None and self._stream_age(s, now) > limit
            ]
            self._judge_link(self._drive_silence(now) > self._rc.link_loss_s)
            self._judge_rate(now)
            if not stale:
                backoff, next_try = RESUBSCRIBE_BACKOFF_S[0], -math.inf
                continue
            if now < next_try:
                continue
            next_try = now + backoff
            backoff = min(2 * backoff, RESUBSCRIBE_BACKOFF_S[1])
            results = await asyncio.gather(*(self._subscribe(s) for s in stale), return_exceptions=True)
            for stream, result in zip(stale, results):
                if isinstance(result, BaseException) and not isinstance(result, Exception):
                    raise result
                if isinstance(result, Exception):
                    self._stats["resubscribe_failures"] += 1
                    self._last_error = str(result)
                else:
                    self._stats["resubscriptions"] += 1
                    log.info("robulab_resubscribed", stream=stream, resubscriptions=self._stats["resubscriptions"])

    def _judge_rate(self, now: float) -> None:
        """Notice datagrams lost on the way (drive statuses arriving slower than subscribed), once per episode."""
        period = self._periods.get("drive", 0) * pc.TICK_S
        samples = self._rate_samples
        samples.append((now, self._slots["drive"].count))
        while samples and now - samples[0][0] > LOSS_WINDOW_S:
            samples.popleft()
        if period <= 0 or self._link_lost or now - samples[0][0] < 0.9 * LOSS_WINDOW_S:
            return
        fraction = (samples[-1][1] - samples[0][1]) * period / (now - samples[0][0])
        if not self._lossy and fraction < LOSS_WARN_FRACTION:
            self._lossy = True
            self._stats["lossy_episodes"] += 1
            log.warning(
                "robulab_datagrams_lost",
                where=self.client.where,
                received_percent=round(100 * fraction),
                note="drive statuses arrive slower than subscribed: datagrams are lost between this computer and the "
                "base. Check the network to robulab.host (cable, switch, Wi-Fi signal) and what else loads it.",
            )
        elif self._lossy and fraction > LOSS_CLEAR_FRACTION:
            self._lossy = False
            log.info("robulab_datagrams_back", received_percent=round(100 * fraction), timeouts=self.client.counters.timeouts)

    def _judge_link(self, drive_stale: bool) -> None:
        if drive_stale and not self._link_lost:
            self._link_lost = True
            self._stats["link_losses"] += 1
            self._last_error = "link lost"
            log.warning(
                "robulab_link_lost",
                where=self.client.where,
                after_s=self._rc.link_loss_s,
                link_losses=self._stats["link_losses"],
                note="no drive status; the base is held at zero. Is the base powered, its controller running and "
                "this computer on its network? Re-subscribing until it answers.",
            )
        elif not drive_stale and self._link_lost:
            self._link_lost = False
            log.info(
                "robulab_link_back",
                link_losses=self._stats["link_losses"],
                resubscriptions=self._stats["resubscriptions"],
                timeouts=self.client.counters.timeouts,
            )

    def _exit_stop(self) -> None:
        """At interpreter exit with the base still started, send stop frames from a plain socket."""
        remote = self.client.remote
        if remote is None:
            return
        family = socket.AF_INET6 if len(remote) == 4 else socket.AF_INET
        with contextlib.suppress(OSError), socket.socket(family, socket.SOCK_DGRAM) as sock:
            for _ in range(STOP_FRAMES):
                sock.sendto(self._stop_frame(), remote)


_SERVICE = {"drive": "differential", "pose": "localization", "battery": "battery"}


def _upper(config: float, base: float) -> float:
    """The smaller positive limit; a base value that is not a positive number is ignored."""
    return min(config, base) if math.isfinite(base) and base > 0 else config


def _lower(config: float, base: float) -> float:
    """The larger negative limit; a base value that is not a negative number is ignored."""
    return max(config, base) if math.isfinite(base) and base < 0 else config
