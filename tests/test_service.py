"""The robot service: states, supervised start-up, systemd notifications, the status socket, dry runs and
the loop's own safety stop."""

import asyncio
import dataclasses
import socket
import threading

import numpy as np
import pytest

from pfd.config import with_overrides
from pfd.daemon.loop import ControlLoop, ScaledClock
from pfd.daemon.sd_notify import Notifier
from pfd.daemon.service import run_service
from pfd.daemon.states import DaemonState, StateMachine
from pfd.daemon.status import (
    StatusServer,
    StatusUnavailableError,
    read_status,
    state_from_journal,
)
from pfd.errors import ConfigError, DeviceConnectionError
from pfd.evaluation.trials import build_bench
from pfd.perception.tracker import TrackState
from pfd.pipeline import FollowPipeline, TickOutputs
from pfd.sim_drivers.course import course_from_dict
from virtual_loop import InlineExecutor, LoopClock, run_virtual

# --- States ---------------------------------------------------------------------------------------


def _out(stop_reason="", track=None, engagement=None):
    engagement = engagement or ("idle" if track is None else "searching" if track.lost else "following")
    return TickOutputs(
        1.0, 0.0, 0.0, 0.0, "stopped" if stop_reason else "idle", stop_reason, track, -1, np.zeros((0, 2)), 1.0, None, engagement=engagement
    )


def _track(lost=False):
    return TrackState(1.0, np.array([1.0, 0.0]), np.zeros(2), 0.0, lost, 1, 0, True)


def test_states_follow_the_daemon_from_start_to_following_and_lost():
    m = StateMachine()
    assert (m.state, m.reason) == (DaemonState.STARTING, "connecting the devices")
    change = m.waiting_for(0.5, "waiting for the laser scanner: no such port")
    assert change.describe() == "starting: waiting for the laser scanner: no such port"
    assert m.tick(1.0, _out(), pan_homed=False).state == DaemonState.HOMING
    assert m.tick(2.0, _out(), pan_homed=True).state == DaemonState.WAITING_FOR_PERSON
    assert m.tick(3.0, _out(track=_track()), pan_homed=True).state == DaemonState.FOLLOWING
    assert m.tick(3.1, _out(track=_track()), pan_homed=True) is None  # no change, no news
    searching = m.tick(4.0, _out(track=_track(lost=True)), pan_homed=True)
    assert (searching.state, searching.previous) == (DaemonState.SEARCHING, DaemonState.FOLLOWING)
    lost = m.tick(4.5, _out(track=_track(lost=True), engagement="lost"), pan_homed=True)  # searched long enough
    assert (lost.state, lost.previous) == (DaemonState.LOST, DaemonState.SEARCHING) and "stopped" in lost.reason
    assert m.tick(5.0, _out(track=_track()), pan_homed=True).state == DaemonState.FOLLOWING
    assert m.since == 5.0
    released = m.tick(6.0, _out(), pan_homed=True)  # `pfd release`: waiting for someone to engage again
    assert released.state == DaemonState.WAITING_FOR_PERSON and "pfd follow" in released.reason


def test_safe_stop_from_any_state_ends_when_the_reason_clears():
    m = StateMachine()
    m.tick(1.0, _out(track=_track()), pan_homed=True)
    stop = m.tick(2.0, _out("laser scan stale (0.31 s)", _track()), pan_homed=True)
    assert stop.describe() == "safe_stop: laser scan stale (0.31 s)"
    again = m.tick(2.1, _out("odometry stale (0.25 s)", _track()), pan_homed=True)
    assert again.reason == "odometry stale (0.25 s)" and m.since == 2.0  # a new reason, the same stop
    assert m.tick(3.0, _out(track=_track()), pan_homed=True).state == DaemonState.FOLLOWING
    assert m.shutting_down(4.0, "shutting down").state == DaemonState.SAFE_STOP


# --- The status socket ----------------------------------------------------------------------------


def test_status_socket_serves_the_latest_snapshot(tmp_path):
    path = tmp_path / "run" / "status.sock"
    path.parent.mkdir()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # left behind by a killed daemon: a socket nobody listens on

    async def main():
        server = StatusServer(path)
        await server.start()
        server.update(state="following", ticks=3)
        server.update(ticks=4)
        answer = await asyncio.to_thread(read_status, path)
        await server.stop()
        return answer

    assert asyncio.run(main()) == {"state": "following", "ticks": 4}
    assert not path.exists()  # removed on stop


@pytest.mark.parametrize("what", ["file", "folder", "link"])
def test_the_status_socket_never_replaces_anything_but_a_stale_socket(tmp_path, what):
    """`pfd run --status-socket /etc/pfd/pfd.toml` once removed the configuration: only a socket that a
    stopped daemon left is replaced; a file, a folder or a link (to a file) stays as it was, refused."""
    target = tmp_path / "pfd.toml"
    target.write_text("[robot]\n")
    path = tmp_path / "status.sock"
    if what == "file":
        path = target
    elif what == "folder":
        path.mkdir()
    else:
        path.symlink_to(target)
    with pytest.raises(ConfigError, match=rf"service.status_socket.*is a {what}, not a socket"):
        asyncio.run(StatusServer(path).start())
    assert target.read_text() == "[robot]\n"
    assert path.is_dir() if what == "folder" else path.exists()


def test_the_status_socket_of_a_running_daemon_is_not_taken_over(tmp_path):
    path = tmp_path / "status.sock"

    async def main():
        first = StatusServer(path)
        await first.start()
        first.update(state="following")
        try:
            with pytest.raises(ConfigError, match="another pfd daemon serves its status"):
                await StatusServer(path).start()
            return await asyncio.to_thread(read_status, path)
        finally:
            await first.stop()

    assert asyncio.run(main()) == {"state": "following"}
    assert not path.exists()


def test_no_daemon_on_the_status_socket_is_one_clear_line(tmp_path):
    with pytest.raises(StatusUnavailableError, match=r"pfd is not running \(no status socket at .*status.sock\)"):
        read_status(tmp_path / "status.sock")
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # a socket file nobody listens on
    with pytest.raises(StatusUnavailableError, match="no pfd daemon answers"):
        read_status(stale)


# --- Start-up, notifications, shutdown --------------------------------------------------------------


class FlakyStart:
    """Wraps a device whose first ``failures`` starts fail as an unplugged one does."""

    def __init__(self, device, failures, error=None):
        self._device, self.failures, self.tries = device, failures, 0
        self._error = error or DeviceConnectionError("cannot open the S300 laser scanner on /dev/pfd-s300; is the adapter plugged in?")

    async def start(self):
        self.tries += 1
        if self.tries <= self.failures:
            raise self._error
        await self._device.start()

    def __getattr__(self, name):
        return getattr(self._device, name)


class NotifySocket:
    """A datagram socket standing in for systemd's, collecting what the daemon says as it says it
    (the kernel queues only a few datagrams)."""

    def __init__(self, path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.05)
        self.path = path
        self.messages = []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._collect, daemon=True)
        self._thread.start()

    def _collect(self):
        while not self._done.is_set():
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except socket.timeout:
                continue

    def drain(self):
        self._done.set()
        self._thread.join()
        self.sock.setblocking(False)
        while True:  # what arrived after the collector's last look
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except BlockingIOError:
                return self.messages


def _service_run(cfg, course, seconds, *, devices=None, bench=None, **kwargs):
    if bench is None:
        bench, devices = build_bench(course, cfg, 0)
    ticks = []

    def until(out):
        ticks.append(out)
        return out.t < seconds

    control = run_virtual(
        run_service(
            devices, FollowPipeline(cfg), cfg, LoopClock(), lambda t: bench.advance(t - bench.t), until, handle_signals=False,
            step_executor=InlineExecutor(), **kwargs,
        )
    )  # fmt: skip
    return control, ticks, bench


def test_a_device_that_fails_to_start_is_tried_again_until_it_comes_up(cfg, short_course, tmp_path):
    cfg = with_overrides(cfg, service={"start_retry_min_s": 0.05, "start_retry_max_s": 0.1})
    # The person waits long enough to engage once the daemon is up (the retries take loop time too).
    course = dataclasses.replace(short_course, person=dataclasses.replace(short_course.person, start_after=5.0))
    bench, devices = build_bench(course, cfg, 0)
    flaky = FlakyStart(devices.laser, failures=3)
    devices = dataclasses.replace(devices, laser=flaky)
    systemd = NotifySocket(tmp_path / "notify")
    notifier = Notifier.from_environment({"NOTIFY_SOCKET": str(systemd.path), "WATCHDOG_USEC": "200000"})
    control, ticks, _ = _service_run(cfg, course, 9.0, devices=devices, bench=bench, notifier=notifier)
    messages = systemd.drain()
    assert flaky.tries == 4
    waiting = [m for m in messages if "waiting for the laser scanner: cannot open the S300" in m]
    ready = next(i for i, m in enumerate(messages) if "READY=1" in m)
    assert waiting and messages.index(waiting[0]) < ready  # ready only once every device is up
    assert sum("WATCHDOG=1" in m for m in messages) >= 3  # fed from the loop
    assert "STOPPING=1" in messages[-2] and messages[-1] == "STATUS=safe_stop: shutting down"
    assert notifier.send_errors == 0
    assert max(o.v for o in ticks) > 0.2  # and then it followed


def test_a_configuration_error_at_start_is_not_retried(cfg, short_course):
    bench, devices = build_bench(short_course, cfg, 0)
    bad = FlakyStart(devices.pan, failures=99, error=ConfigError("configuration", "biclops.pan_counts_per_rev", "not set"))
    with pytest.raises(ConfigError, match="pan_counts_per_rev"):
        _service_run(cfg, short_course, 1.0, devices=dataclasses.replace(devices, pan=bad), bench=bench)
    assert bad.tries == 1


@pytest.mark.realtime
def test_the_status_socket_follows_the_daemon_ticking_on_an_idle_machine(cfg, short_course, tmp_path):
    path = tmp_path / "status.sock"
    seen = {}

    async def peek():
        await asyncio.sleep(0.6)
        seen.update(await asyncio.to_thread(read_status, path))

    async def main():
        bench, devices = build_bench(short_course, cfg, 0)

        def until(out):
            return out.t < 4.0

        server = StatusServer(path)
        task = asyncio.create_task(peek())
        await run_service(devices, FollowPipeline(cfg), cfg, ScaledClock(4.0), lambda t: bench.advance(t - bench.t), until, False, status=server)
        await task

    asyncio.run(main())
    assert seen["state"] in ("waiting_for_person", "following") and seen["ticks"] > 10
    assert seen["algorithm"] == "path-following" and seen["dry_run"] is False


@pytest.mark.realtime
def test_pfd_follow_and_release_reach_the_daemon_through_its_socket(cfg, tmp_path):
    """A person waits 3 m in front, too far to engage by standing: nothing moves until `follow`."""
    course = course_from_dict(
        {
            "name": "waiting",
            "wall": [{"points": [[-3.0, -3.0], [8.0, -3.0], [8.0, 3.0], [-3.0, 3.0], [-3.0, -3.0]]}],
            "person": {"path": [[1.8, 0.0], [5.0, 0.0]], "speed": 0.5, "start_after": 2.0},
            "robot": {"pose": [-1.2, 0.0, 0.0]},
        },
        "waiting.toml",
    )
    path = tmp_path / "status.sock"
    answers = {}
    running, followed = asyncio.Event(), asyncio.Event()  # set by the loop's own ticks

    async def operator():
        await asyncio.wait_for(running.wait(), 30.0)
        answers["before"] = await asyncio.to_thread(read_status, path)
        answers["dance"] = await asyncio.to_thread(read_status, path, 2.0, "dance")
        answers["follow"] = await asyncio.to_thread(read_status, path, 2.0, "follow")
        await asyncio.wait_for(followed.wait(), 30.0)
        answers["after"] = await asyncio.to_thread(read_status, path)

    ticks = []

    async def main():
        bench, devices = build_bench(course, cfg, 0)

        def until(out):
            ticks.append(out)
            if len(ticks) >= 10:
                running.set()
            if out.engagement == "following":
                followed.set()
            return out.t < 8.0

        task = asyncio.create_task(operator())
        await run_service(devices, FollowPipeline(cfg), cfg, ScaledClock(4.0), lambda t: bench.advance(t - bench.t), until, False, status=StatusServer(path))
        await task

    asyncio.run(main())
    assert answers["before"]["state"] == "waiting_for_person" and answers["before"]["engagement"]["state"] == "idle"
    assert answers["dance"]["ok"] is False and "follow, release" in answers["dance"]["error"]
    assert answers["follow"]["ok"] is True and answers["follow"]["request"] == "follow"
    assert answers["after"]["engagement"]["state"] == "following" and answers["after"]["engagement"]["how"] == "follow command"
    engaged = next(o.t for o in ticks if o.engagement == "following")
    assert all(o.v == 0.0 for o in ticks if o.t < engaged) and max(o.v for o in ticks) > 0.2


def test_a_dry_run_sends_no_motion(cfg, short_course):
    bench, devices = build_bench(short_course, cfg, 0)
    sent = []
    command = devices.base.command
    devices.base.command = lambda v, omega: (sent.append((v, omega)), command(v, omega))
    _, ticks, bench = _service_run(cfg, short_course, 4.0, devices=devices, bench=bench, motion=False)
    assert max(o.v for o in ticks) > 0.2  # the pipeline would have driven
    assert all(c == (0.0, 0.0) for c in sent)
    assert bench.world.robot_pose.x == pytest.approx(short_course.robot_pose.x, abs=1e-6)


def test_a_tick_that_starts_badly_late_holds_the_base(cfg, short_course):
    bench, devices = build_bench(short_course, cfg, 0)
    loop = ControlLoop(devices, FollowPipeline(cfg), 30.0, before_tick=lambda t: bench.advance(t - bench.t), overrun_stop_s=0.1)
    outs = [loop.tick(k / 30) for k in range(150)]
    assert outs[-1].v > 0.2
    late = loop.tick(150 / 30, late_s=0.15)
    assert (late.v, late.omega, late.mode) == (0.0, 0.0, "stopped")
    assert late.stop_reason == "loop overran: tick 150 ms late"
    assert loop.tick(151 / 30, late_s=0.01).v > 0.0  # and resumes at the next tick on time


def test_the_last_state_is_read_from_the_journal_when_no_daemon_answers():
    journal = "\n".join(
        [
            '{"component": "service", "state": "following", "event": "state", "timestamp": "t1"}',
            "pfd: error: something not JSON",
            '{"component": "service", "state": "safe_stop", "reason": "shutting down", "event": "state", "timestamp": "t2"}',
            '{"component": "service", "ticks": 10, "event": "daemon stopped"}',
        ]
    )
    asked = []
    last = state_from_journal(read=lambda argv: (asked.append(argv), journal)[1])
    assert last["state"] == "safe_stop" and last["reason"] == "shutting down"
    assert asked[0][:3] == ["journalctl", "--unit", "pfd.service"]
    assert state_from_journal(read=lambda argv: "") is None


def test_unusable_depth_frames_are_one_warning_and_one_recovery():
    """A covered camera is logged when its frames turn unusable, and once more, with the count, when they
    have been usable for a while: not at every frame."""
    from structlog.testing import capture_logs

    from pfd.daemon.service import TickNarrator

    narrator = TickNarrator(every_s=1e9)
    with capture_logs() as logs:
        for k in range(200):
            t = k / 30
            covered = 30 <= k < 90
            narrator(dataclasses.replace(_out(), t=t, frame_untrusted=covered, frame_processed=not covered))
    said = [(e["event"], e.get("count")) for e in logs if "depth frames" in e["event"]]
    assert said == [("depth frames unusable: too few pixels hold depth (is the camera covered or blinded?)", None), ("depth frames usable again", 60)]
