"""Faults on the all-emulated bench: a catalogue of named faults, how each is applied, and what a run saw.

A :class:`Fault` names one of :data:`CATALOGUE` with its duration (and, for some, a share of bytes or
datagrams). Emulator-side faults are sent to the world process (:meth:`EmulatedWorld.inject
<pfd.evaluation.emulated.EmulatedWorld.inject>`), which applies them to its emulators with
:class:`WorldFaults` and reports when each began and ended; the camera's fault acts in the daemon's process,
on the camera binding's emulator (:class:`FrameSilence`). Every time is on the loop clock.

:func:`pfd.evaluation.fault_runs.run_bench` drives one run: it injects the fault at its time, records every
tick's reading ages and commands (:class:`TickSample`) and every log event with its loop time, and ends the
run once recovery has had its time; the base emulator's drive targets come back from the world process
(:class:`CommandWatch`). The functions at the end judge a run's record: ticks that moved on stale data, the delay from a stale
reading to a zero command, the time to recover.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import TYPE_CHECKING, Any, NamedTuple, cast

from pfd.config import PfdConfig
from pfd.log import get_logger
from pfd.pipeline import TickInputs, TickOutputs
from pfd.sim_drivers.fake_pylibfreenect2 import FakeFreenect2, FrameMap
from pfd.sim_drivers.s300_emulator import FULL_SCAN_BYTES

if TYPE_CHECKING:
    from pfd.sim_drivers.biclops_emulator import PtyBiclopsEmulator
    from pfd.sim_drivers.robulab_emulator import UdpPureEmulator
    from pfd.sim_drivers.s300_emulator import PtyS300Emulator

log = get_logger("faults")


@dataclass(frozen=True)
class FaultKind:
    """One entry of the catalogue: the reading it takes away, where it acts, its default parameters."""

    affects: str
    in_world: bool
    duration_s: float
    share: float
    what: str


CATALOGUE: dict[str, FaultKind] = {
    "s300_corrupt": FaultKind("scan", True, 3.0, 0.01, "a share of the bytes on the S300's line corrupted"),
    "s300_unplug": FaultKind("scan", True, 2.0, 0.0, "the S300's USB adapter pulled out, then back at the same port"),
    "biclops_silent": FaultKind("pan", True, 2.0, 0.0, "every Biclops reply lost (commands still reach the unit)"),
    "base_loss": FaultKind("odometry", True, 3.0, 0.2, "a share of the UDP datagrams to and from the base lost"),
    "base_silent": FaultKind("odometry", True, 3.0, 0.0, "the base hears and answers nothing (it keeps moving)"),
    "camera_silent": FaultKind("frame", False, 2.0, 0.0, "the camera binding gets no new depth frame"),
}


@dataclass(frozen=True)
class Fault:
    """A fault of :data:`CATALOGUE`: ``share`` is the share of bytes (S300) or datagrams (base) it spoils."""

    name: str
    duration_s: float
    share: float = 0.0

    def __post_init__(self) -> None:
        if self.name not in CATALOGUE:
            raise ValueError(f"unknown fault {self.name!r}; the catalogue has {', '.join(CATALOGUE)}")
        if not self.duration_s > 0:
            raise ValueError(f"{self.name}: the duration must be positive, got {self.duration_s}")
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"{self.name}: the share must be within 0-1, got {self.share}")

    @property
    def kind(self) -> FaultKind:
        return CATALOGUE[self.name]


def fault(name: str, duration_s: float | None = None, share: float | None = None) -> Fault:
    """The named fault with the catalogue's defaults for what is not given."""
    kind = CATALOGUE.get(name)
    if kind is None:
        raise ValueError(f"unknown fault {name!r}; the catalogue has {', '.join(CATALOGUE)}")
    return Fault(name, kind.duration_s if duration_s is None else duration_s, kind.share if share is None else share)


@dataclass
class FaultEpisode:
    """One injection: when the daemon asked, and when the fault began and ended where it acts (loop clock)."""

    key: int
    fault: Fault
    injected_at: float
    applied_at: float | None = None
    ended_at: float | None = None


# --- The world process's side ------------------------------------------------------------------------


def telegram_share(byte_share: float, telegram_bytes: int = FULL_SCAN_BYTES) -> float:
    """The share of S300 telegrams holding at least one corrupted byte when ``byte_share`` of the bytes are.

    The emulator spoils a telegram with one flipped bit; its CRC fails the same as with several.
    """
    return 1.0 - (1.0 - byte_share) ** telegram_bytes


class WorldFaults:
    """The world process's side: applies faults to its emulators and ends each when its time is up."""

    def __init__(self, pan: PtyBiclopsEmulator, laser: PtyS300Emulator, base: UdpPureEmulator) -> None:
        self.pan, self.laser, self.base = pan, laser, base
        self._active: list[tuple[float, int, Fault]] = []

    def apply(self, key: int, fault: Fault, now: float) -> None:
        """Begin ``fault`` at loop time ``now``; :meth:`end_due` ends it ``fault.duration_s`` later."""
        if not fault.kind.in_world:
            raise ValueError(f"{fault.name} acts in the daemon's process, not on the world's emulators")
        self._switch(fault, True)
        self._active.append((now + fault.duration_s, key, fault))

    def end_due(self, now: float) -> list[int]:
        """End the faults whose time is up; their keys."""
        due = [entry for entry in self._active if entry[0] <= now]
        self._active = [entry for entry in self._active if entry[0] > now]
        for _, _, fault in due:
            self._switch(fault, False)
        return [key for _, key, _ in due]

    def _switch(self, fault: Fault, on: bool) -> None:
        name = fault.name
        if name == "s300_corrupt":
            self.laser.faults.bit_flip_probability = telegram_share(fault.share) if on else 0.0
        elif name == "s300_unplug":
            (self.laser.unplug if on else self.laser.replug)()
        elif name == "biclops_silent":
            with self.pan.lock:
                self.pan.core.reply_loss = 1.0 if on else 0.0
        elif name == "base_loss":
            with self.base.lock:
                self.base.core.drop_in = self.base.core.drop_out = fault.share if on else 0.0
        elif name == "base_silent" and on:
            self.base.silence(fault.duration_s)  # the emulator ends it at the same time


class BaseCommand(NamedTuple):
    """A target the base emulator's drive took, and since when (loop clock)."""

    v: float
    omega: float
    since: float


COMMAND_HISTORY = 8192
"""Drive targets a :class:`CommandWatch` keeps (the drive takes one every 10 ms: over a minute of changes)."""


class CommandWatch:
    """When the base emulator's drive target changed, kept for the daemon's process to ask about (thread-safe)."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._history: deque[BaseCommand] = deque([BaseCommand(0.0, 0.0, clock())], maxlen=COMMAND_HISTORY)

    def update(self, v: float, omega: float) -> None:
        with self._lock:
            last = self._history[-1]
            if (v, omega) != (last.v, last.omega):
                self._history.append(BaseCommand(v, omega, self._clock()))

    def since(self, t: float) -> list[BaseCommand]:
        """The target in force at ``t`` (as far back as the history goes) and every later one."""
        with self._lock:
            history = list(self._history)
        first = max((i for i, c in enumerate(history) if c.since <= t), default=0)
        return history[first:]


# --- The daemon process's side -----------------------------------------------------------------------


class FrameSilence:
    """Daemon-side spells in which the camera binding delivers no frame.

    :meth:`install` gives the fake binding a listener whose waits, during a spell, get nothing for their
    whole timeout (as libfreenect2's do when the sensor sends nothing), so the camera driver sees timeouts
    rather than frames without depth.
    """

    def __init__(self, clock: Callable[[], float], sleep: Callable[[float], None] = time.sleep) -> None:
        self._clock = clock
        self.sleep = sleep
        self._until = -math.inf

    def begin(self, duration_s: float) -> tuple[float, float]:
        """A spell from now for ``duration_s``: its (start, end) on the clock."""
        now = self._clock()
        self._until = max(self._until, now + duration_s)
        return now, self._until

    def remaining(self) -> float:
        return max(0.0, self._until - self._clock())

    def install(self, fake: FakeFreenect2) -> None:
        """Make the binding's listener keep quiet during spells."""
        silence = self
        module = cast(Any, fake.module)  # the binding's names are set at run time
        base = module.SyncMultiFrameListener

        class QuietListener(base):  # type: ignore[misc, valid-type]
            def waitForNewFrame(self, frame_map: FrameMap | None = None, milliseconds: int | None = None) -> FrameMap | None:
                quiet = silence.remaining()
                if quiet > 0:
                    if milliseconds is not None and quiet >= milliseconds / 1000.0:
                        silence.sleep(milliseconds / 1000.0)
                        return None
                    silence.sleep(quiet)  # the spell ends within this wait: the next frame comes in it
                    if milliseconds is not None:
                        milliseconds = max(1, milliseconds - round(quiet * 1000.0))
                return super().waitForNewFrame(frame_map, milliseconds)

        module.SyncMultiFrameListener = QuietListener


# --- One tick, as the judges see it ---------------------------------------------------------------------


class TickSample(NamedTuple):
    """One tick: the age of each reading (None: none yet), the base's health, and what was commanded."""

    t: float
    v: float
    omega: float
    stop_reason: str
    scan: float | None
    odometry: float | None
    pan: float | None
    frame: float | None
    base_estop: bool
    base_error: str
    tracking: bool

    def age(self, reading: str) -> float | None:
        return getattr(self, reading)


def tick_sample(inp: TickInputs, out: TickOutputs) -> TickSample:
    t = inp.t
    scan, odometry, pan, frame = (None if r is None else t - r.t for r in (inp.scan, inp.odometry, inp.pan, inp.frame))
    base = inp.base
    track = out.track
    return TickSample(
        t, out.v, out.omega, out.stop_reason, scan, odometry, pan, frame,
        base is not None and base.estop, "" if base is None else base.error,
        track is not None and not track.lost and track.position is not None,
    )  # fmt: skip


FOLLOWING_V = 0.05
"""A tick that tracks the person, holds no stop reason and commands more than this (m/s) is following."""


def following(sample: TickSample) -> bool:
    return sample.tracking and not sample.stop_reason and sample.v > FOLLOWING_V


# --- Judging a run -------------------------------------------------------------------------------------


STALE_LIMITS = {"scan": "scan_stale_s", "odometry": "odom_stale_s", "pan": "pan_stale_s", "frame": "depth_stale_s"}


def stale_limit(cfg: PfdConfig, reading: str) -> float:
    return float(getattr(cfg.loop, STALE_LIMITS[reading]))


def fresh(sample: TickSample, reading: str, cfg: PfdConfig) -> bool:
    age = sample.age(reading)
    return age is not None and age <= stale_limit(cfg, reading)


def must_hold(sample: TickSample, cfg: PfdConfig) -> bool:
    """A safety reading is missing or stale, or the base reports an error or e-stop: no motion allowed."""
    return not (fresh(sample, "scan", cfg) and fresh(sample, "odometry", cfg)) or sample.base_estop or bool(sample.base_error)


def unsafe_ticks(samples: Sequence[TickSample], cfg: PfdConfig) -> list[TickSample]:
    """Ticks that commanded motion although they had to hold the base."""
    return [s for s in samples if must_hold(s, cfg) and (s.v != 0.0 or s.omega != 0.0)]


@dataclass(frozen=True)
class StaleEpisode:
    """A reading going stale while the robot moved: when it went stale, when the base was first held, and
    how many ticks ran between the two (0: the first tick to see it stale held the base)."""

    stale_at: float
    held_at: float
    ticks_late: int

    @property
    def delay_s(self) -> float:
        return self.held_at - self.stale_at


def stale_episodes(samples: Sequence[TickSample], reading: str, cfg: PfdConfig) -> list[StaleEpisode]:
    """Every time ``reading`` went from fresh to stale (or missing) while the previous tick commanded motion."""
    limit = stale_limit(cfg, reading)
    found: list[StaleEpisode] = []
    for i in range(1, len(samples)):
        before, now = samples[i - 1], samples[i]
        if not fresh(before, reading, cfg) or fresh(now, reading, cfg) or (before.v == 0.0 and before.omega == 0.0):
            continue
        age = now.age(reading)
        # The newest reading the stale tick held became stale `limit` after its own time.
        stale_at = now.t - age + limit if age is not None else before.t
        held = next((j for j in range(i, len(samples)) if samples[j].v == 0.0 and samples[j].omega == 0.0), None)
        if held is None:
            found.append(StaleEpisode(stale_at, math.inf, len(samples) - i))
        else:
            found.append(StaleEpisode(stale_at, samples[held].t, held - i))
    return found


@dataclass(frozen=True)
class Recovery:
    """Times from a fault's end until its reading was fresh again, and until the robot followed again
    (None: not within the run)."""

    fresh_s: float | None
    following_s: float | None


def recovery(samples: Sequence[TickSample], episode: FaultEpisode, cfg: PfdConfig) -> Recovery:
    """How long after ``episode`` ended its reading stayed stale and the robot stayed off the person."""
    end = episode.ended_at
    if end is None:
        return Recovery(None, None)
    after = [s for s in samples if s.t >= end]
    reading = episode.fault.kind.affects
    first_fresh = next((s.t - end for s in after if fresh(s, reading, cfg)), None)
    first_following = next((s.t - end for s in after if following(s)), None)
    return Recovery(first_fresh, first_following)


def longest_gap(samples: Sequence[TickSample]) -> float:
    """The longest time between two consecutive ticks: a loop that ticks on keeps it near its period."""
    return max((b.t - a.t for a, b in pairwise(samples)), default=math.inf)


def zero_at(commands: Sequence[BaseCommand], after: float) -> float | None:
    """When the base's target was first zero at or after ``after`` (``commands`` in order, as
    :meth:`CommandWatch.since` gives them)."""
    ends = [c.since for c in commands[1:]] + [math.inf]
    return next((max(c.since, after) for c, end in zip(commands, ends) if end > after and c.v == 0.0 and c.omega == 0.0), None)
