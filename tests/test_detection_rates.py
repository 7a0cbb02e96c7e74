"""The detector on simulated people of parts (pfd's renderer with the Kinect v2's artefacts): the issue's
figures on a fixed sample of cases, the same every run. benchmarks/bench_detection.py prints them on more."""

from __future__ import annotations

from pfd.config import PfdConfig
from pfd.evaluation.detection_rates import groups, single_person


def test_a_person_anywhere_in_view_is_found_in_98_percent_of_frames() -> None:
    """1.50-1.95 m, 0.8-4.5 m away, any bearing in view, any heading, walking or standing, arms out or in
    dark clothes now and then."""
    rate = single_person(PfdConfig(), 300, seed=1)
    assert rate.fraction >= 0.98, rate.describe()
    assert rate.false == 0, rate.describe()


def test_a_group_of_three_shoulder_to_shoulder_is_three_people_in_95_percent_of_frames() -> None:
    rate = groups(PfdConfig(), 100, seed=2)
    assert rate.fraction >= 0.95, rate.describe()
    assert rate.false == 0, rate.describe()
