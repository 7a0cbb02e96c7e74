"""Faults on the all-emulated bench: each fault of the catalogue in its own real-time run on the short course.

Through every fault the daemon must tick on, never command motion from stale data, hold the base within one
tick of a safety reading going stale, have the component that noticed the fault log it once (saying what to
check) and log its recovery, and follow again soon after the fault is over. SIGTERM while the robot moves
must zero the base within 100 ms, as the base emulator sees it, and end the service normally.
"""

import asyncio
import os
import re
import signal
from itertools import pairwise

import pytest

from pfd.config import PfdConfig, load_config, with_overrides
from pfd.evaluation.emulated import FAST_HOMING, EmulatedBench
from pfd.evaluation.fault_runs import BenchRecord, run_bench
from pfd.evaluation.faults import (
    CATALOGUE,
    CommandWatch,
    Fault,
    FaultEpisode,
    FrameSilence,
    TickSample,
    WorldFaults,
    fault,
    following,
    fresh,
    longest_gap,
    recovery,
    stale_episodes,
    stale_limit,
    telegram_share,
    unsafe_ticks,
    zero_at,
)
from pfd.sim_drivers.course import load_course

SEED = 0
NOTICED_BY = {
    "s300_corrupt": "s300",
    "s300_unplug": "s300",
    "biclops_silent": "biclops",
    "base_loss": "robulab",
    "base_silent": "robulab",
    "camera_silent": "kinect",
}
"""The component that sees each fault first, and so must log it."""
SAYS = {
    "s300_corrupt": r"CRC|corrupt",
    "s300_unplug": r"lost|gone|unplugged",
    "biclops_silent": r"no reply|timeout",
    "base_loss": r"loss|lost|missing|rate",
    "base_silent": r"lost|no drive status",
    "camera_silent": r"no depth frame|stopped sending",
}
"""What the notice of each fault speaks of (so that another warning of the same component does not pass for it)."""
RECOVERY_BOUNDS_S = {
    "s300_corrupt": (0.5, 1.5),
    "s300_unplug": (1.5, 2.5),  # the reader retries the port with a backoff of up to 1 s
    "biclops_silent": (2.5, 2.5),  # reconnecting takes a baud search, with a backoff of up to 2 s
    "base_loss": (0.5, 1.5),
    "base_silent": (0.5, 1.5),
    "camera_silent": (1.0, 2.0),
}
"""(fresh reading, following again) at most this long after each fault's end."""
SAFETY_READINGS = ("scan", "odometry")
TICK_JITTER_S = 0.01
"""How late a tick may start without the loop counting an overrun (the event loop's wake-up)."""
HINT = re.compile(r"\?|check|try ", re.IGNORECASE)
"""A log event says what to check: a question to the operator, or a check or command to try."""


def _config(tmp_path_factory: pytest.TempPathFactory) -> PfdConfig:
    home = tmp_path_factory.mktemp("biclops") / "biclops.home"
    return with_overrides(load_config(None), biclops={**FAST_HOMING, "home_file": str(home)})


@pytest.fixture(scope="module", params=list(CATALOGUE))
def run(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> BenchRecord:
    """One run of the bench with the fault, injected 2 s after the person starts walking."""
    bench = EmulatedBench(load_course("short"), _config(tmp_path_factory), SEED)
    return asyncio.run(run_bench(bench, fault(request.param)))


def _window(record: BenchRecord) -> tuple[float, float]:
    episode = record.episode
    assert episode is not None and episode.applied_at is not None and episode.ended_at is not None, episode
    return episode.injected_at, episode.ended_at


def _during(record: BenchRecord) -> list[TickSample]:
    start, end = _window(record)
    return [s for s in record.samples if start <= s.t <= end]


def _events(record: BenchRecord, since: float, **match: object) -> list[dict]:
    """Events from ``since`` to the last tick (not the shutdown's) with the given fields."""
    until = record.samples[-1].t
    return [e for e in record.events if since <= e["t"] <= until and all(e.get(k) == v for k, v in match.items())]


def _warnings(record: BenchRecord, component: str) -> list[dict]:
    """The warnings and errors ``component`` logged from the injection on."""
    start, _ = _window(record)
    return [e for e in _events(record, start, component=component) if e["log_level"] in ("warning", "error")]


def _said(event: dict) -> str:
    return " ".join(str(event.get(k, "")) for k in ("event", "error", "note", "hint"))


def _notices(record: BenchRecord) -> list[dict]:
    """The warnings of the component that noticed the fault, about the fault."""
    name = _name(record)
    return [e for e in _warnings(record, NOTICED_BY[name]) if re.search(SAYS[name], _said(e), re.IGNORECASE)]


def _name(record: BenchRecord) -> str:
    assert record.episode is not None
    return record.episode.fault.name


# --- The catalogue and its plumbing (no bench) ------------------------------------------------------------


def test_catalogue_defaults_and_validation():
    assert fault("s300_corrupt") == Fault("s300_corrupt", 3.0, 0.01)
    assert fault("base_loss", duration_s=1.0) == Fault("base_loss", 1.0, 0.2)
    assert [n for n, k in CATALOGUE.items() if not k.in_world] == ["camera_silent"]
    with pytest.raises(ValueError, match="unknown fault"):
        fault("s300_melt")
    with pytest.raises(ValueError, match="duration"):
        Fault("base_silent", 0.0)
    with pytest.raises(ValueError, match="share"):
        Fault("base_loss", 1.0, 1.5)


def test_one_percent_of_the_bytes_spoils_nearly_every_telegram():
    assert telegram_share(0.0) == 0.0
    assert telegram_share(0.01) == pytest.approx(1 - 0.99**1108)
    assert telegram_share(0.01) > 0.9999
    assert telegram_share(1e-5) == pytest.approx(0.011, rel=0.01)


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds


def test_frame_silence_times_waits_out_then_lets_frames_through():
    from pfd.sim_drivers.fake_pylibfreenect2 import FakeFreenect2, FrameType

    clock = _Clock()
    fake = FakeFreenect2(step=True, clock=clock, sleep=clock.sleep)
    silence = FrameSilence(clock, clock.sleep)
    silence.install(fake)
    lib = fake.module
    device = lib.Freenect2().openDefaultDevice()
    listener = lib.SyncMultiFrameListener(FrameType.Depth)
    device.setIrAndDepthFrameListener(listener)
    device.startStreams(rgb=False, depth=True)
    assert silence.begin(1.2) == (0.0, 1.2)
    assert listener.waitForNewFrame(milliseconds=500) is None and clock.t == pytest.approx(0.5)
    assert listener.waitForNewFrame(milliseconds=500) is None and clock.t == pytest.approx(1.0)
    frames = listener.waitForNewFrame(milliseconds=500)  # the spell ends within this wait: a frame comes
    assert frames is not None and clock.t == pytest.approx(1.2)
    listener.release(frames)
    assert listener.waitForNewFrame(milliseconds=500) is not None and clock.t == pytest.approx(1.2)


class _Recorder:
    """Stands in for an emulator: records the fault hooks the world calls."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.lock = self
        self.faults = self
        self.core = self

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None

    def __setattr__(self, name: str, value: object) -> None:
        if name in ("bit_flip_probability", "reply_loss", "drop_in", "drop_out"):
            self.calls.append((name, value))
        object.__setattr__(self, name, value)

    def unplug(self) -> None:
        self.calls.append(("unplug",))

    def replug(self) -> None:
        self.calls.append(("replug",))

    def silence(self, seconds: float) -> None:
        self.calls.append(("silence", seconds))


def test_world_faults_begin_and_end_on_time():
    pan, laser, base = _Recorder(), _Recorder(), _Recorder()
    world = WorldFaults(pan, laser, base)  # type: ignore[arg-type]
    world.apply(1, fault("s300_unplug", 2.0), now=10.0)
    world.apply(2, fault("base_loss", 1.0, 0.2), now=10.5)
    world.apply(3, fault("base_silent", 3.0), now=10.5)
    world.apply(4, fault("biclops_silent", 2.0), now=11.0)
    assert laser.calls == [("unplug",)] and base.calls == [("drop_in", 0.2), ("drop_out", 0.2), ("silence", 3.0)]
    assert pan.calls == [("reply_loss", 1.0)]
    assert world.end_due(11.4) == []
    assert world.end_due(11.5) == [2] and base.calls[-2:] == [("drop_in", 0.0), ("drop_out", 0.0)]
    assert world.end_due(12.0) == [1] and laser.calls[-1] == ("replug",)
    assert world.end_due(20.0) == [3, 4] and pan.calls[-1] == ("reply_loss", 0.0)
    assert len(base.calls) == 5  # the base's silence ends by itself
    with pytest.raises(ValueError, match="daemon's process"):
        world.apply(5, fault("camera_silent"), now=0.0)


def _sample(t: float, v: float = 0.5, scan: float | None = 0.05, odometry: float | None = 0.02, reason: str = "") -> TickSample:
    return TickSample(t, v, 0.0, reason, scan, odometry, 0.01, 0.02, False, "", True)


def test_judging_a_record_finds_motion_on_stale_data_and_measures_the_hold():
    cfg = load_config(None)
    period = 1 / 30
    ticks = [_sample(i * period) for i in range(10)]
    ticks += [_sample(10 * period, 0.0, scan=0.21, reason="stale"), _sample(11 * period, 0.0, scan=0.24, reason="stale")]
    assert unsafe_ticks(ticks, cfg) == []
    (episode,) = stale_episodes(ticks, "scan", cfg)
    assert episode.ticks_late == 0 and episode.delay_s == pytest.approx(0.01)
    moved = [*ticks[:10], _sample(10 * period, 0.5, scan=0.21), _sample(11 * period, 0.0, scan=0.24, reason="stale")]
    assert unsafe_ticks(moved, cfg) == [moved[10]]
    assert stale_episodes(moved, "scan", cfg)[0].ticks_late == 1
    assert unsafe_ticks([_sample(0.0, odometry=None)], cfg) and stale_episodes(ticks, "odometry", cfg) == []


def test_recovery_times_count_from_the_fault_end():
    cfg = load_config(None)
    episode = FaultEpisode(0, fault("s300_unplug"), 0.9, 1.0, 3.0)
    ticks = [_sample(t, 0.0, scan=t - 0.9, reason="stale") for t in (2.9, 3.0, 3.1)]
    ticks += [_sample(3.2, 0.0, scan=0.05, reason="released next tick"), _sample(3.3), _sample(3.4)]
    rec = recovery(ticks, episode, cfg)
    assert rec.fresh_s == pytest.approx(0.2) and rec.following_s == pytest.approx(0.3)
    assert recovery(ticks[:4], episode, cfg).following_s is None


def test_command_watch_keeps_the_targets_and_finds_the_zero():
    clock = _Clock()
    watch = CommandWatch(clock)
    for t, v in ((1.0, 0.3), (1.01, 0.3), (2.0, 0.5), (3.0, 0.0), (4.0, 0.2)):
        clock.t = t
        watch.update(v, 0.0)
    history = watch.since(2.5)
    assert [(c.v, c.since) for c in history] == [(0.5, 2.0), (0.0, 3.0), (0.2, 4.0)]
    assert zero_at(history, 2.5) == 3.0
    assert zero_at(watch.since(0.0), 0.5) == 0.5  # already at rest then
    assert zero_at(watch.since(0.0), 3.5) == 3.5 and zero_at(history, 4.5) is None


# --- Each fault on the bench ------------------------------------------------------------------------------


def test_daemon_ticks_on(run: BenchRecord):
    start, end = _window(run)
    assert run.stats.failures == 0
    assert longest_gap(run.samples) < 0.5
    assert run.samples[-1].t >= end + 2.5, "the run ended before recovery had its time"
    assert run.samples[0].t < start


def test_the_fault_takes_its_reading_away(run: BenchRecord):
    reading = CATALOGUE[_name(run)].affects
    ages = [s.age(reading) for s in _during(run)]
    worst = max(float("inf") if a is None else a for a in ages)
    # 20 % datagram loss leaves gaps of a notification or two, not a stale pose.
    assert worst > (0.08 if _name(run) == "base_loss" else stale_limit(run.cfg, reading))
    if _name(run) == "s300_corrupt":
        assert run.health["laser"].crc_failures > 0.8 * 25 * run.episode.fault.duration_s


def test_no_motion_from_stale_data(run: BenchRecord):
    assert unsafe_ticks(run.samples, run.cfg) == []


def test_base_held_within_one_tick_of_a_stale_safety_reading(run: BenchRecord):
    reading = CATALOGUE[_name(run)].affects
    if reading not in SAFETY_READINGS:
        pytest.skip(f"the {reading} is not a safety reading: the base may move without it")
    start, end = _window(run)
    episodes = [e for e in stale_episodes(run.samples, reading, run.cfg) if start <= e.stale_at <= end]
    if _name(run) != "base_loss":
        assert episodes, f"the {reading} never went stale while the robot moved"
    period = 1.0 / run.cfg.loop.rate_hz
    for episode in episodes:
        assert episode.ticks_late == 0, episode
        overran = _events(run, episode.stale_at - period, event="loop overrun")
        if not [e for e in overran if e["t"] <= episode.held_at + period]:
            assert episode.delay_s <= period + TICK_JITTER_S, episode
        if reading == "scan":  # the base still hears the daemon: it must have taken the zero
            zero = zero_at(run.commands, episode.held_at)
            assert zero is not None and zero - episode.stale_at <= 0.1, (episode, zero)


def test_fault_logged_once_by_the_component_that_noticed_it(run: BenchRecord):
    component = NOTICED_BY[_name(run)]
    notices = _notices(run)
    assert notices, f"{component} logged nothing about {_name(run)}"
    kinds = [(e["event"], e.get("kind")) for e in _warnings(run, component)]
    assert len(kinds) == len(set(kinds)), f"logged more than once: {kinds}"
    for e in notices:
        assert HINT.search(_said(e)), f"says nothing of what to check: {_said(e)}"


def test_fault_recovery_logged_after_the_fault(run: BenchRecord):
    component = NOTICED_BY[_name(run)]
    start, end = _window(run)
    notices = _notices(run)
    assert notices, f"{component} logged nothing about {_name(run)}, so no recovery either"
    after = [e for e in _events(run, notices[0]["t"], component=component) if e["log_level"] == "info"]
    assert after, f"{component} logged no recovery from {_name(run)}"
    assert after[0]["t"] >= end, f"{component} logged {after[0]['event']!r} while {_name(run)} still lasted"
    if _events(run, start, event="base held at zero"):
        assert _events(run, end, event="base released")


def test_service_logs_each_hold_and_state_once(run: BenchRecord):
    start, _ = _window(run)
    held = [e["event"] for e in _events(run, start, component="service") if e["event"] in ("base held at zero", "base released")]
    repeats = sum(a == b == "base held at zero" for a, b in pairwise(held))
    assert repeats == 0, f"'base held at zero' logged {repeats} more times than the base was held"
    states = [(e["state"], re.sub(r"[\d.]+", "#", e.get("reason") or "")) for e in _events(run, start, event="state")]
    same = sum(a == b for a, b in pairwise(states))
    assert same == 0, f"{same} state changes to the same state for the same reason, e.g. {states[:3]}"


def test_reading_fresh_and_following_again_after_the_fault(run: BenchRecord):
    assert run.episode is not None
    rec = recovery(run.samples, run.episode, run.cfg)
    fresh_bound, following_bound = RECOVERY_BOUNDS_S[_name(run)]
    assert rec.fresh_s is not None and rec.fresh_s <= fresh_bound, rec
    assert rec.following_s is not None and rec.following_s <= following_bound, rec
    reading = CATALOGUE[_name(run)].affects
    settled = [s for s in run.samples if s.t >= run.episode.ended_at + rec.following_s]
    assert len(settled) > 15 and sum(fresh(s, reading, run.cfg) for s in settled) >= 0.95 * len(settled)


# --- SIGTERM while moving ---------------------------------------------------------------------------------


def test_sigterm_while_moving_zeroes_the_base_within_100_ms(tmp_path_factory):
    bench = EmulatedBench(load_course("short"), _config(tmp_path_factory), SEED)
    signalled: list[float] = []

    def on_tick(sample: TickSample) -> None:
        if not signalled and following(sample) and sample.v > 0.3 and sample.t > bench.walking_at + 2.0:
            signalled.append(bench.clock.now())
            os.kill(os.getpid(), signal.SIGTERM)

    record = asyncio.run(run_bench(bench, None, on_tick=on_tick, handle_signals=True))  # returns: the service ended
    assert signalled, "the robot never moved"
    t = signalled[0]
    assert record.stats.failures == 0
    assert [s for s in record.samples if s.t > t and (s.v or s.omega)] == []
    moving = [c for c in record.commands if c.since <= t][-1]
    assert moving.v > 0.1, "the base was not moving when the signal came"
    zero = zero_at(record.commands, t)
    assert zero is not None and zero - t <= 0.1, (zero, t)
    assert all(c.v == 0.0 and c.omega == 0.0 for c in record.commands if c.since >= zero), "the base moved again"
    assert [e for e in record.events if e["t"] >= t and e["event"] == "daemon stopped"]
