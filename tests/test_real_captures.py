"""The detector on real Kinect captures of people (tests/data/real: 27 frames, 28 people, a lab and a
home, annotated by the source's own people tracker), scored as `pfd detect` scores them.

The figures are the product's: at least 95 % of the people found, at most 0.1 false detections a frame,
a mean position error of at most 10 cm with the camera's height and tilt from the manifest; and at least
90 % found with the floor from the data alone (no tilt given, the height given only to within 0.3 m).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from pfd.config import DetectorConfig
from pfd.evaluation.detection_scores import ScoreTotals, score_frame, total
from pfd.formats.captures import read_captures
from pfd.perception.detector import detect
from pfd.perception.floor import Floor


def _score(manifest: Path, cfg: DetectorConfig, prior_of) -> ScoreTotals:
    scores = []
    for capture, frame in read_captures(manifest):
        found = detect(frame, prior_of(capture), cfg)
        assert capture.people is not None
        scores.append(score_frame([(p.x, p.y) for p in found.people], [(q.x, q.y) for q in capture.people]))
    return total(scores)


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_people_in_the_development_set_are_found_where_they_stand(real_frames: Path, stride: int) -> None:
    totals = _score(real_frames, DetectorConfig(stride=stride), lambda c: Floor.from_mount(c.camera_height, c.tilt))
    assert totals.frames == 27 and totals.people == 28
    assert totals.found_fraction >= 0.95, totals.describe()
    assert totals.false_per_frame <= 0.1, totals.describe()
    assert totals.mean_error <= 0.10, totals.describe()


@pytest.mark.parametrize("height_error", [-0.3, 0.3])
def test_the_floor_from_the_data_alone_finds_them_too(real_frames: Path, height_error: float) -> None:
    """No tilt given (the cameras look 8 deg up to 2 deg down), the height 0.3 m off: the fit finds the floor."""
    totals = _score(real_frames, DetectorConfig(), lambda c: Floor.from_mount(c.camera_height + height_error, 0.0))
    assert totals.found_fraction >= 0.90, totals.describe()
    assert totals.false_per_frame <= 0.1, totals.describe()


def test_the_fitted_floor_agrees_with_the_manifest(real_frames: Path) -> None:
    """The manifest's height and tilt come from the source's own floor fit (a few cm, about a degree)."""
    for capture, frame in read_captures(real_frames):
        floor = detect(frame, Floor.from_mount(capture.camera_height + 0.2, 0.0), DetectorConfig()).floor
        assert floor.fitted, capture.name
        assert floor.height == pytest.approx(capture.camera_height, abs=0.05), capture.name
        assert math.degrees(floor.tilt) == pytest.approx(math.degrees(capture.tilt), abs=1.5), capture.name
