"""`pfd run`: the daemon on the robot, with the four real drivers, systemd's notifications, the status
socket and (optionally) a recording of every tick."""

from __future__ import annotations

import asyncio
import faulthandler

from pfd.config import PfdConfig, with_overrides
from pfd.daemon.devices import robot_devices
from pfd.daemon.loop import ControlLoop, MonotonicClock
from pfd.daemon.sd_notify import Notifier
from pfd.daemon.service import run_service
from pfd.daemon.status import StatusServer
from pfd.daemon.telemetry import open_telemetry
from pfd.pipeline_setup import build_pipeline


async def run_robot(
    cfg: PfdConfig, *, record: bool = False, live: bool = False, dry_run: bool = False, status_socket: str | None = None
) -> ControlLoop:
    """Run until SIGTERM/SIGINT. The map, start pose and recording directory are checked before any device
    is touched, so a bad configuration ends the daemon at once with one line (exit status 2)."""
    if record or live:
        cfg = with_overrides(cfg, telemetry={"record": record or cfg.telemetry.record, "live": live or cfg.telemetry.live})
    pipeline = build_pipeline(None, cfg)
    telemetry = open_telemetry(cfg, meta={"mode": "dry-run" if dry_run else "run"})
    with Notifier.from_environment() as notifier:
        return await run_service(
            robot_devices(cfg),
            pipeline,
            cfg,
            MonotonicClock(),
            notifier=notifier,
            telemetry=telemetry,
            status=StatusServer(status_socket or cfg.service.status_socket),
            motion=not dry_run,
            status_every_s=cfg.service.status_log_s,
        )


def main(cfg: PfdConfig, *, record: bool = False, live: bool = False, dry_run: bool = False, status_socket: str | None = None) -> int:
    faulthandler.enable()  # a watchdog abort (SIGABRT) leaves every thread's stack in the journal
    asyncio.run(run_robot(cfg, record=record, live=live, dry_run=dry_run, status_socket=status_socket))
    return 0
