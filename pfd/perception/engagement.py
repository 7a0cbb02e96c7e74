"""Who the robot follows: nobody until someone asks, and after a loss only the person who asked.

A daemon that starts at boot must not drive after the first passer-by. A person engages by standing
still in front of the robot (within ``engage_min_range``-``engage_max_range`` and ``engage_max_bearing``
of the camera's axis) for ``engage_s``, or an operator sends ``follow``, which takes the nearest person in
front (``acquire_max_range``, ``acquire_max_bearing``) within ``follow_window_s``. ``release`` lets the
target go. While the target is tracked its body signature (height, shoulder width: medians over the
frames that showed the whole upper body) is learnt; a lost target is taken up again only by a person
who matches it. Pure: time is an argument.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass

import numpy as np

from pfd.config import TrackingConfig
from pfd.geometry import FloatArray, Pose2D

SIGNATURE_FRAMES = 90
"""The signature is the median of the last this many measurements (3 s at 30 Hz)."""
MIN_SIGNATURE_FRAMES = 5
"""Fewer measurements than this say nothing: every person matches."""
STRAY_S = 0.5
"""A candidate for engaging not seen for this long is forgotten (s)."""
RELEASED_RADIUS = 0.5
"""A released target does not engage again by standing where they were released (m): they must step away first."""


@dataclass(frozen=True)
class Signature:
    """The engaged target's body: height and shoulder width (m, medians), from ``frames`` measurements."""

    height: float
    shoulder_width: float
    frames: int

    def matches(self, height: float, shoulder_width: float, cfg: TrackingConfig) -> bool:
        """Whether a person measured so could be the target; unmeasured values (NaN) rule nobody out.

        Shoulders seen from the side are narrower than from the front, so a person may be narrower than
        the signature by any amount, but not much wider.
        """
        if self.frames < MIN_SIGNATURE_FRAMES:
            return True
        if math.isfinite(height) and abs(height - self.height) > cfg.signature_height_tolerance:
            return False
        return not (math.isfinite(shoulder_width) and shoulder_width > self.shoulder_width + cfg.signature_width_tolerance)

    def as_json(self) -> dict[str, object]:
        return {"height_m": round(self.height, 3), "shoulder_width_m": round(self.shoulder_width, 3), "frames": self.frames}


class SignatureLearner:
    """Medians of the target's recent height and shoulder-width measurements."""

    def __init__(self) -> None:
        self._heights: deque[float] = deque(maxlen=SIGNATURE_FRAMES)
        self._widths: deque[float] = deque(maxlen=SIGNATURE_FRAMES)

    def add(self, height: float, shoulder_width: float) -> None:
        if math.isfinite(height) and math.isfinite(shoulder_width):
            self._heights.append(height)
            self._widths.append(shoulder_width)

    def signature(self) -> Signature:
        if not self._heights:
            return Signature(math.nan, math.nan, 0)
        # statistics.median: a sort of at most SIGNATURE_FRAMES floats, not an array built every frame.
        return Signature(float(statistics.median(self._heights)), float(statistics.median(self._widths)), len(self._heights))


@dataclass
class _Candidate:
    since: float
    at: FloatArray  # where they stood first (F0)
    seen: float


class Engagement:
    """Decides when a person becomes the target; the tracker follows them from there.

    ``choose`` is asked with each frame's people while nobody is engaged and returns the index of the
    one to follow, if any. :meth:`follow` arms a one-off pick of the nearest person in front, :meth:`release`
    drops the target, :meth:`track` follows the track between following, searching and lost.
    """

    def __init__(self, cfg: TrackingConfig) -> None:
        self.cfg = cfg
        self.state = "idle"  # idle | following | searching | lost
        self._lost_since: float | None = None  # when the target's track was lost
        self.how = ""  # how the target engaged: "standing still" or "follow command"
        self._candidates: list[_Candidate] = []
        self._follow_until = -math.inf
        self._released: FloatArray | None = None  # where a released target stood, until nobody is there
        self.learner = SignatureLearner()

    def follow(self, t: float) -> None:
        """An operator's ``follow``: the nearest person in front, within the next ``follow_window_s``."""
        self._follow_until = t + self.cfg.follow_window_s

    def release(self, where: FloatArray | None = None) -> None:
        """Let the target go: back to waiting for someone to engage. ``where`` (F0) is where the target
        was: whoever stands there does not engage by standing until they have left the spot."""
        self.state, self.how = "idle", ""
        self._lost_since = None
        self._released = None if where is None else np.asarray(where, dtype=float).copy()
        self._candidates.clear()
        self._follow_until = -math.inf
        self.learner = SignatureLearner()

    def track(self, t: float, lost: bool) -> None:
        """The engaged target's track at ``t`` is lost or held. Lost, the robot searches for them for
        ``search_s`` (only a match is taken up again), then waits for them ("lost")."""
        if self.state == "idle":
            return
        if not lost:
            self.state, self._lost_since = "following", None
            return
        if self._lost_since is None:
            self._lost_since = t
        self.state = "searching" if t - self._lost_since < self.cfg.search_s else "lost"

    @property
    def follow_pending(self) -> bool:
        return self._follow_until > -math.inf

    def choose(self, t: float, people_f0: FloatArray, viewpoint: Pose2D) -> int | None:
        """The person (index into ``people_f0``) who engages at ``t``, or None; only while idle."""
        if self.state != "idle":
            return None
        rel = viewpoint.inverse_apply(people_f0) if len(people_f0) else np.zeros((0, 2))
        rng = np.hypot(rel[:, 0], rel[:, 1])
        bearing = np.abs(np.arctan2(rel[:, 1], rel[:, 0]))
        cfg = self.cfg
        if self.follow_pending:
            if t > self._follow_until:
                self._follow_until = -math.inf
            else:
                ahead = (rng <= cfg.acquire_max_range) & (bearing <= math.radians(cfg.acquire_max_bearing_deg))
                if ahead.any():
                    return self._engage(int(np.flatnonzero(ahead)[np.argmin(rng[ahead])]), "follow command")
        zone = (rng >= cfg.engage_min_range) & (rng <= cfg.engage_max_range) & (bearing <= math.radians(cfg.engage_max_bearing_deg))
        return self._watch(t, people_f0, zone, rng)

    def _watch(self, t: float, people: FloatArray, zone: np.ndarray, rng: FloatArray) -> int | None:
        """Follow the people in the zone from frame to frame; one who stood still for engage_s engages."""
        self._candidates = [c for c in self._candidates if t - c.seen <= STRAY_S]
        if self._released is not None:  # the spot is free once nobody is on it
            on_spot = np.hypot(*(people - self._released).T) <= RELEASED_RADIUS if len(people) else np.zeros(0, bool)
            if on_spot.any():
                zone = zone & ~on_spot
            else:
                self._released = None
        best: tuple[float, int] | None = None
        for i in np.flatnonzero(zone):
            p = people[i]
            near = [c for c in self._candidates if math.hypot(*(p - c.at)) <= self.cfg.engage_still_m]
            if not near:
                self._candidates.append(_Candidate(t, p.copy(), t))
                continue
            c = min(near, key=lambda c: c.since)
            c.seen = t
            if t - c.since >= self.cfg.engage_s - 1e-9 and (best is None or rng[i] < best[0]):
                best = (float(rng[i]), int(i))
        return None if best is None else self._engage(best[1], "standing still")

    def _engage(self, index: int, how: str) -> int:
        self.state, self.how = "following", how
        self._lost_since = None
        self._candidates.clear()
        self._follow_until = -math.inf
        return index

    def as_json(self) -> dict[str, object]:
        """For `pfd status`: the state, how the target engaged, and its signature."""
        return {
            "state": self.state,
            "how": self.how or None,
            "follow_pending": self.follow_pending,
            "signature": self.learner.signature().as_json() if self.state != "idle" else None,
        }
