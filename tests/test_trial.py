"""A headless one-trial run on the short course: the whole pipeline against the world's ground truth."""

import json

import pytest

from pfd.config import load_config
from pfd.evaluation.trials import METRICS, TrialResult, format_table, report, run_trial
from pfd.sim_drivers.course import load_course


@pytest.fixture(scope="module")
def followed() -> TrialResult:
    """One trial on the short course, for the tests of what is made of a result (a trial's figures are checked by the first test)."""
    return run_trial(load_course("short"), load_config(None), seed=1)


def test_short_course_trial_follows_the_person(cfg, short_course):
    r = run_trial(short_course, cfg, seed=3)
    assert r.completion_ratio > 0.99
    assert r.collisions == 0
    assert r.loss_of_track_events <= 1
    assert 0.95 <= r.length_ratio <= 1.15  # the robot also drives its 1.2 m approach
    assert r.path_error_mean_m < 0.11 and r.path_error_max_m < 0.40
    assert r.sim_time_s < 30.0  # ended by the settle rule, not the time limit


def test_report_json_shape(short_course, followed):
    r = followed
    doc = json.loads(json.dumps(report("path-following", short_course, [r, r])))
    assert doc["algorithm"] == "path-following" and doc["course"] == "short"
    assert set(doc["trials"][0]) == {"seed", *METRICS}
    for m in METRICS:
        assert set(doc["summary"][m]) == {"mean", "max", "min", "std"}
    assert doc["summary"]["completion_ratio"]["std"] == 0.0
    table = format_table("path-following", short_course, [r])
    assert "Path-completion success ratio [%]" in table and "Path error" in table


def test_a_trial_whose_robot_never_joined_the_path_has_no_path_error_not_zero(cfg, short_course, followed):
    """A failed trial once reported 0.00 cm, which pulled a table's averages down; now its path error is
    not measured: left out of the figures, said under the table, and null in the JSON (which has no NaN)."""
    import math

    import numpy as np

    from pfd.evaluation.trials import trial_result

    start = short_course.robot_pose.position
    never = trial_result(short_course, cfg, 1, np.array([start, start]), short_course.person.path, loss_of_track_events=0, collisions=0, sim_time_s=5.0, wall_time_s=0.1)
    assert math.isnan(never.path_error_mean_m) and math.isnan(never.path_error_max_m) and "not measured" in never.path_error_text()
    table = format_table("path-following", short_course, [followed, never])
    mean_row = next(line for line in table.splitlines() if line.startswith("Path error, mean per trial"))
    assert float(mean_row.split()[-4]) == round(followed.path_error_mean_m * 100, 2)  # the failed trial is not a 0 in it
    assert "1 of 2 trials never joined the person's path" in table
    doc = json.loads(json.dumps(report("path-following", short_course, [followed, never]), allow_nan=False))
    assert doc["trials"][1]["path_error_mean_m"] is None
