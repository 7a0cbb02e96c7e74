"""A headless one-trial run on the short course: the whole pipeline against the world's ground truth."""

import json

from pfd.evaluation.trials import METRICS, format_table, report, run_trial


def test_short_course_trial_follows_the_person(cfg, short_course):
    r = run_trial(short_course, cfg, seed=3)
    assert r.completion_ratio > 0.99
    assert r.collisions == 0
    assert r.loss_of_track_events <= 1
    assert 0.95 <= r.length_ratio <= 1.15  # the robot also drives its 1.2 m approach
    assert r.path_error_mean_m < 0.11 and r.path_error_max_m < 0.40
    assert r.sim_time_s < 30.0  # ended by the settle rule, not the time limit


def test_report_json_shape(cfg, short_course):
    r = run_trial(short_course, cfg, seed=1)
    doc = json.loads(json.dumps(report("path-following", short_course, [r, r])))
    assert doc["algorithm"] == "path-following" and doc["course"] == "short"
    assert set(doc["trials"][0]) == {"seed", *METRICS}
    for m in METRICS:
        assert set(doc["summary"][m]) == {"mean", "max", "min", "std"}
    assert doc["summary"]["completion_ratio"]["std"] == 0.0
    table = format_table("path-following", short_course, [r])
    assert "Path-completion success ratio [%]" in table and "Path error" in table
