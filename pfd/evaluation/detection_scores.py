"""Scores of a person detector against ground truth: people found, missed, false detections, position error.

Detections and true people are matched on the floor, one to one, within ``MATCH_RADIUS``, closest pairs
first: every detection-person pair within the radius is taken in order of distance, skipping pairs whose
detection or person is already matched. Unlike matching each true person in turn to their nearest
detection, the result does not depend on the order the people are listed in, and a detection lying between
two people goes to the nearer one. A matched person is found, an unmatched person missed, an unmatched
detection a false detection; the position error is the floor distance of a match.

Pure: positions are (x, y) pairs in metres, in any one frame per call.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

MATCH_RADIUS = 0.5
"""A detection farther than this from a person (m, on the floor) is not them."""

Point = tuple[float, float]


@dataclass(frozen=True)
class Match:
    """Detection ``detection`` is true person ``person`` (indices into the frame's lists), ``error`` m apart."""

    detection: int
    person: int
    error: float


@dataclass(frozen=True)
class FrameScore:
    """One frame's matches, and how many people and detections it had."""

    people: int
    detections: int
    matches: tuple[Match, ...]

    @property
    def found(self) -> int:
        return len(self.matches)

    @property
    def missed(self) -> int:
        return self.people - self.found

    @property
    def false(self) -> int:
        return self.detections - self.found

    def as_json(self) -> dict[str, object]:
        """Plain data for reports (metres)."""
        return {
            "people": self.people,
            "found": self.found,
            "missed": self.missed,
            "false_detections": self.false,
            "matches": [{"detection": m.detection, "person": m.person, "error_m": round(m.error, 3)} for m in self.matches],
        }


@dataclass(frozen=True)
class ScoreTotals:
    """Scores over frames; the ratios are None where they have nothing to divide by."""

    frames: int
    people: int
    found: int
    false: int
    error_sum: float

    @property
    def missed(self) -> int:
        return self.people - self.found

    @property
    def found_fraction(self) -> float | None:
        return self.found / self.people if self.people else None

    @property
    def false_per_frame(self) -> float | None:
        return self.false / self.frames if self.frames else None

    @property
    def mean_error(self) -> float | None:
        """Mean position error of the matches (m)."""
        return self.error_sum / self.found if self.found else None

    def as_json(self) -> dict[str, object]:
        """Plain data for reports (metres)."""
        return {
            "frames": self.frames,
            "people": self.people,
            "found": self.found,
            "found_fraction": _rounded(self.found_fraction, 4),
            "missed": self.missed,
            "false_detections": self.false,
            "false_per_frame": _rounded(self.false_per_frame, 4),
            "mean_error_m": _rounded(self.mean_error, 4),
        }

    def describe(self) -> str:
        """One line for people."""
        found = f"{self.found}/{self.people}" + ("" if self.found_fraction is None else f" ({100 * self.found_fraction:.1f} %)")
        per_frame = "" if self.false_per_frame is None else f" ({self.false_per_frame:.2f} a frame)"
        error = "none matched" if self.mean_error is None else f"{100 * self.mean_error:.1f} cm"
        return (
            f"{self.frames} frames: people found {found}, missed {self.missed}, "
            f"false detections {self.false}{per_frame}, mean position error {error}"
        )


def match(detections: Sequence[Point], people: Sequence[Point], radius: float = MATCH_RADIUS) -> tuple[Match, ...]:
    """One-to-one matches within ``radius``, closest pairs first (ties: lower detection, then person index),
    in that order."""
    pairs = sorted(
        (math.dist(d, p), i, j)
        for i, d in enumerate(detections)
        for j, p in enumerate(people)
        if math.dist(d, p) <= radius
    )
    used_d: set[int] = set()
    used_p: set[int] = set()
    matches = []
    for error, i, j in pairs:
        if i not in used_d and j not in used_p:
            used_d.add(i)
            used_p.add(j)
            matches.append(Match(i, j, error))
    return tuple(matches)


def score_frame(detections: Sequence[Point], people: Sequence[Point], radius: float = MATCH_RADIUS) -> FrameScore:
    """A frame's detections against its true people."""
    return FrameScore(len(people), len(detections), match(detections, people, radius))


def total(scores: Iterable[FrameScore]) -> ScoreTotals:
    """The scores of many frames together."""
    frames = people = found = false = 0
    error_sum = 0.0
    for s in scores:
        frames += 1
        people += s.people
        found += s.found
        false += s.false
        error_sum += sum(m.error for m in s.matches)
    return ScoreTotals(frames, people, found, false, error_sum)


def _rounded(value: float | None, digits: int) -> float | None:
    return None if value is None else round(value, digits)
