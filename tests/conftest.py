"""Shared fixtures: configurations and courses used across the pipeline, trial and CLI tests, and the real
depth captures of tests/data/real."""

from pathlib import Path

import pytest

from pfd.config import PfdConfig, load_config
from pfd.sim_drivers.course import Course, course_from_dict, load_course

REAL_DATA = Path(__file__).parent / "data" / "real"
"""The development set of real depth captures (tests/data/real/README.md)."""


@pytest.fixture
def real_frames() -> Path:
    """The development set's frames.json manifest (its depth files are next to it)."""
    path = REAL_DATA / "frames.json"
    assert path.is_file(), f"{path} is missing: the development set is part of the tests (tests/data/README.md)"
    return path


@pytest.fixture
def cfg() -> PfdConfig:
    return load_config(None)


@pytest.fixture
def short_course() -> Course:
    return load_course("short")


@pytest.fixture
def hidden_person_course() -> Course:
    """The robot faces away from a person who walks behind it: the camera never sees them."""
    return course_from_dict(
        {
            "name": "hidden",
            "person": {"path": [[0.0, 0.0], [3.0, 0.0]], "speed": 0.5, "start_after": 0.5},
            "robot": {"pose": [-1.2, 0.0, 3.14159]},
        },
        "hidden.toml",
    )
