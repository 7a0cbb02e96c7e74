"""The paper's metrics on hand-built paths."""

import numpy as np
import pytest

from pfd.evaluation import metrics as m


def test_completion_ratio_against_follow_distance():
    path = [[0, 0], [10, 0]]
    assert m.completion_ratio(path, [9.0, 0.1], 1.0) == pytest.approx(1.0)
    assert m.completion_ratio(path, [4.5, -0.2], 1.0) == pytest.approx(0.5)
    assert m.completion_ratio(path, [-1.0, 0.0], 1.0) == 0.0
    assert m.completion_ratio(path, [9.9, 0.0], 1.0) == 1.0  # capped


def test_length_ratio():
    assert m.length_ratio([[0, 0], [5, 0]], [[0, 0], [10, 0]]) == pytest.approx(0.5)
    assert m.length_ratio([[0, 0], [5, 0]], [[1, 1]]) == 0.0


def test_path_error_resamples_every_centimetre_and_skips_the_approach():
    ground = [[0, 0], [10, 0]]
    # Approach from 1.2 m behind the start, then 0.1 m to the left of the path for 5 m.
    robot = [[-1.2, 0.0], [0.0, 0.1], [5.0, 0.1]]
    e = m.path_errors(robot, ground)
    assert len(e) == pytest.approx(501, abs=2)
    np.testing.assert_allclose(e, 0.1, atol=1e-9)


def test_decimate_keeps_ends_and_drops_standstill():
    p = np.array([[0, 0], [0, 0.001], [0, 0.002], [1, 0], [1, 0]])
    d = m.decimate_path(p, 0.01)
    np.testing.assert_allclose(d, [[0, 0], [1, 0], [1, 0]])


def test_summary_uses_sample_std():
    s = m.Summary.of([1.0, 2.0, 3.0])
    assert (s.mean, s.max, s.min) == (2.0, 3.0, 1.0) and s.std == pytest.approx(1.0)
