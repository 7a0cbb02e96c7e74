"""Detection scores on hand-made frames: closest pairs first within 0.5 m, one to one, and the totals."""

from __future__ import annotations

import math

import pytest

from pfd.evaluation.detection_scores import MATCH_RADIUS, FrameScore, Match, match, score_frame, total


def test_a_perfect_frame() -> None:
    s = score_frame([(2.0, 0.1), (3.0, -0.5)], [(3.0, -0.45), (2.02, 0.1)])
    assert (s.people, s.found, s.missed, s.false) == (2, 2, 0, 0)
    assert {(m.detection, m.person) for m in s.matches} == {(0, 1), (1, 0)}
    assert sorted(m.error for m in s.matches) == pytest.approx([0.02, 0.05])


def test_closest_pairs_first_not_each_person_in_turn() -> None:
    """A detection between two people goes to the nearer one, whichever is listed first.

    Taking each true person in turn would give the detection to A (0.35 m, the first listed) and miss B;
    closest pairs first gives it to B (0.25 m) and misses A.
    """
    a, b = (0.0, 0.0), (0.6, 0.0)
    s = score_frame([(0.35, 0.0)], [a, b])
    assert s.matches == (Match(0, 1, pytest.approx(0.25)),)
    assert (s.found, s.missed, s.false) == (1, 1, 0)
    assert score_frame([(0.35, 0.0)], [b, a]).matches == (Match(0, 0, pytest.approx(0.25)),)  # the order of the list does not matter


def test_a_pair_taken_first_blocks_a_longer_one_even_if_fewer_are_found() -> None:
    """The rule is the closest pair first, not the most matches: B's nearer detection is B's, and A's only
    candidate in range was that same detection."""
    s = score_frame([(0.35, 0.0), (0.9, 0.0)], [(0.0, 0.0), (0.6, 0.0)])
    assert [(m.detection, m.person) for m in s.matches] == [(0, 1)]
    assert (s.found, s.missed, s.false) == (1, 1, 1)


def test_one_to_one() -> None:
    s = score_frame([(2.0, 0.0), (2.1, 0.0), (2.05, 0.05)], [(2.0, 0.0)])
    assert [(m.detection, m.person, m.error) for m in s.matches] == [(0, 0, 0.0)]
    assert (s.found, s.missed, s.false) == (1, 0, 2)


def test_the_radius_is_inclusive_and_nothing_beyond_it_matches() -> None:
    assert score_frame([(2.5, 0.0)], [(2.0, 0.0)]).found == 1
    s = score_frame([(2.5001, 0.0)], [(2.0, 0.0)])
    assert (s.found, s.missed, s.false) == (0, 1, 1)
    assert score_frame([(2.3, 0.0)], [(2.0, 0.0)], radius=0.2).found == 0
    assert MATCH_RADIUS == 0.5


def test_equal_distances_go_by_index() -> None:
    s = score_frame([(1.0, 0.2), (1.0, -0.2)], [(1.0, 0.0)])
    assert [(m.detection, m.person) for m in s.matches] == [(0, 0)]


def test_empty_frames_and_nonsense_positions() -> None:
    assert score_frame([], []) == FrameScore(0, 0, ())
    nobody = score_frame([(2.0, 0.0)], [])
    assert (nobody.found, nobody.missed, nobody.false) == (0, 0, 1)
    missed = score_frame([], [(2.0, 0.0)])
    assert (missed.found, missed.missed, missed.false) == (0, 1, 0)
    assert score_frame([(math.nan, 0.0)], [(2.0, 0.0)]).found == 0  # a NaN position matches no one


def test_matches_come_closest_first() -> None:
    assert [m.error for m in match([(0.0, 0.3), (5.0, 0.1)], [(5.0, 0.0), (0.0, 0.0)])] == pytest.approx([0.1, 0.3])


def test_totals() -> None:
    frames = [
        score_frame([(2.0, 0.1)], [(2.0, 0.0)]),  # found, 10 cm
        score_frame([(3.0, 0.0), (4.0, 1.0)], [(3.0, 0.3), (1.0, 0.0)]),  # found (30 cm), missed, false
        score_frame([], [(2.0, 0.0)]),  # missed
        score_frame([(1.0, 1.0)], []),  # false
    ]
    t = total(frames)
    assert (t.frames, t.people, t.found, t.missed, t.false) == (4, 4, 2, 2, 2)
    assert t.found_fraction == 0.5 and t.false_per_frame == 0.5 and t.mean_error == pytest.approx(0.2)
    assert t.as_json() == {
        "frames": 4, "people": 4, "found": 2, "found_fraction": 0.5, "missed": 2,
        "false_detections": 2, "false_per_frame": 0.5, "mean_error_m": 0.2,
    }
    assert t.describe() == (
        "4 frames: people found 2/4 (50.0 %), missed 2, false detections 2 (0.50 a frame), mean position error 20.0 cm"
    )


def test_totals_with_nothing_to_divide_by() -> None:
    t = total([score_frame([(1.0, 0.0)], [])])
    assert t.found_fraction is None and t.mean_error is None and t.false_per_frame == 1.0
    assert t.as_json()["found_fraction"] is None and "none matched" in t.describe()
    empty = total([])
    assert empty.frames == 0 and empty.false_per_frame is None


def test_a_frame_score_as_json() -> None:
    doc = score_frame([(2.0, 0.0), (9.0, 9.0)], [(2.0, 0.123456)]).as_json()
    assert doc == {"people": 1, "found": 1, "missed": 0, "false_detections": 1, "matches": [{"detection": 0, "person": 0, "error_m": 0.123}]}
