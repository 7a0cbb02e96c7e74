"""Faults on the all-emulated bench: each fault of the catalogue in its own real-time run on the short course.

Through every fault the daemon must tick on, never command motion from stale data, hold the base within one
tick of a safety reading going stale, have the component that noticed the fault log it once (saying what to
check) and log its recovery, and follow again soon after the fault is over. SIGTERM while the robot moves
must zero the base within 100 ms, as the base emulator sees it, and end the service normally.

Real time: the four real drivers against their emulators over pseudo-terminals and UDP, the world in its
own process (the ``realtime`` marker; CI runs them on their own).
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
    TickSample,
    fault,
    following,
    fresh,
    longest_gap,
    recovery,
    stale_episodes,
    stale_limit,
    unsafe_ticks,
    zero_at,
)
from pfd.sim_drivers.course import load_course


pytestmark = pytest.mark.realtime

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
