"""Adaptive strategy and bad input: maps that do not fit the configuration, impossible start poses, a
person standing inside an inflated obstacle, scans with no valid beam. Each gets one clear message and a
stopped robot, never a crash or a drive into an obstacle."""

import dataclasses
import math
import pickle

import numpy as np
import pytest

from pfd.cli import main
from pfd.config import with_overrides
from pfd.daemon.loop import ControlLoop, read_inputs
from pfd.drivers.pure.codec import PureDecodeError
from pfd.errors import ConfigError, CourseError, DeviceStatusError, MotionError
from pfd.evaluation.trials import build_bench, run_trial
from pfd.navigation.map_setup import start_pose
from pfd.pipeline_setup import navigation_map
from pfd.formats.map_server import save_map
from pfd.navigation.site_map import render_course
from pfd.navigation.planner import robot_radius
from pfd.pipeline_setup import build_pipeline
from pfd.sim_drivers.course import (
    course_from_dict,
    load_course,
    polyline_polygon_distance,
)


@pytest.fixture(scope="module")
def slalom():
    return load_course("slalom")


@pytest.fixture
def adaptive(cfg):
    return with_overrides(cfg, algorithm="adaptive")


@pytest.fixture
def map_file(tmp_path, slalom):
    return save_map(render_course(slalom, resolution=0.05), tmp_path / "hall.yaml")


# --- The map and the start pose -------------------------------------------------------------------


def test_a_map_with_the_configured_resolution_and_origin_is_taken(adaptive, map_file, slalom):
    m = render_course(slalom, resolution=0.05)
    cfg = with_overrides(adaptive, navigation={"map": str(map_file), "map_resolution": 0.05, "map_origin": list(m.origin)})
    assert navigation_map(cfg).shape == m.shape


@pytest.mark.parametrize(
    ("navigation", "message"),
    [
        ({"map_resolution": 0.1}, "resolution: the map has 0.05 m per cell, navigation.map_resolution says 0.1"),
        ({"map_origin": [0.0, 0.0, 0.0]}, "origin: the map's origin is [-4.05, -4.05, 0], navigation.map_origin says [0, 0, 0]"),
    ],
)
def test_a_map_that_disagrees_with_the_configuration_is_refused(adaptive, map_file, navigation, message):
    cfg = with_overrides(adaptive, navigation={"map": str(map_file), **navigation})
    with pytest.raises(ConfigError) as err:
        navigation_map(cfg)
    assert str(err.value) == f"{map_file}: {message}"


def test_without_a_map_or_a_course_there_is_nothing_to_plan_on(adaptive):
    with pytest.raises(ConfigError, match="navigation.map: the adaptive algorithm needs a pre-built map"):
        navigation_map(adaptive)


@pytest.mark.parametrize(
    ("pose", "message"),
    [
        ([3.1, 0.0, 0.0], "the start (3.10, 0.00) is inside an obstacle or unknown space of the map"),  # the first box
        ([50.0, 0.0, 0.0], "the start (50.00, 0.00) is outside the map"),
    ],
)
def test_a_start_pose_off_the_free_space_is_refused(adaptive, slalom, pose, message):
    cfg = with_overrides(adaptive, navigation={"initial_pose": pose})
    occupancy = navigation_map(cfg, slalom)
    with pytest.raises(ConfigError) as err:
        start_pose(cfg, occupancy, slalom)
    assert str(err.value) == f"configuration: navigation.initial_pose: {message}"


def test_the_configured_start_pose_wins_over_the_course(adaptive, slalom):
    cfg = with_overrides(adaptive, navigation={"initial_pose": [-1.0, 0.5, 0.1]})
    pose = start_pose(cfg, navigation_map(cfg, slalom), slalom)
    assert (pose.x, pose.y, pose.theta) == (-1.0, 0.5, 0.1)
    assert start_pose(adaptive, navigation_map(adaptive, slalom), slalom) == slalom.robot_pose


def test_pfd_trial_refuses_a_bad_start_pose_in_one_line(tmp_path, capsys):
    config = tmp_path / "pfd.toml"
    config.write_text('algorithm = "adaptive"\n[navigation]\ninitial_pose = [3.1, 0.0, 0.0]\n')
    assert main(["trial", "-c", str(config), "--course", "slalom", "--trials", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pfd: error: configuration: navigation.initial_pose: the start (3.10, 0.00) is inside an obstacle or unknown space of the map"]


@pytest.mark.parametrize(
    "error",
    [
        ConfigError("a.toml", "navigation.map", "bad"),
        CourseError("b.toml", "", "worse"),
        DeviceStatusError("status 3", 3, "bad checksum"),
        MotionError("pan stalled", "pan"),
        PureDecodeError("short", "truncated"),
    ],
)
def test_errors_cross_process_boundaries_whole(error):
    """Trials run in worker processes: their errors come back pickled."""
    back = pickle.loads(pickle.dumps(error))
    assert type(back) is type(error) and str(back) == str(error) and vars(back) == vars(error)


# --- While running --------------------------------------------------------------------------------


def _blank(scan):
    return dataclasses.replace(scan, ranges=np.full_like(np.asarray(scan.ranges, dtype=float), np.inf))


def test_scans_with_no_valid_beam_stop_the_robot_until_good_ones_return(adaptive, slalom):
    cfg = with_overrides(adaptive, sim={"max_time_s": 20.0})
    bench, devices = build_bench(slalom, cfg, 0)
    pipeline = build_pipeline(slalom, cfg, 0)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    devices.pan.home()
    rate = cfg.loop.rate_hz
    outs = {}
    for k in range(int(12 * rate)):
        t = k / rate
        if 8.0 <= t < 9.0:
            bench.advance(t - bench.t)
            inp = read_inputs(devices, t)
            out = pipeline.step(dataclasses.replace(inp, scan=_blank(inp.scan)))
            devices.base.command(out.v, out.omega)
            devices.pan.command_rate(out.pan_rate)
        else:
            out = loop.tick(t)
        outs[round(t, 3)] = out
    before = [o for t, o in outs.items() if 6.0 <= t < 8.0]
    blind = [o for t, o in outs.items() if 8.1 <= t < 9.0]
    after = [o for t, o in outs.items() if 10.0 <= t < 12.0]
    assert max(o.v for o in before) > 0.2  # it was following
    assert all((o.v, o.omega) == (0.0, 0.0) and o.mode == "stopped" for o in blind)
    assert all(o.stop_reason.startswith("laser blind") for o in blind)  # caught before localization sees it
    assert max(o.v for o in after) > 0.2  # and follows again on good scans
    assert bench.world.collisions == 0


def test_a_person_standing_inside_an_inflated_obstacle_is_approached_to_a_free_point(adaptive):
    box = [[4.8, 0.45], [5.3, 0.45], [5.3, 0.95], [4.8, 0.95]]  # the person stops 0.45 m from it
    course = course_from_dict(
        {
            "name": "box",
            "obstacle": [{"polygon": box, "height": 0.8}],
            "wall": [{"points": [[-3.0, -2.0], [9.0, -2.0], [9.0, 2.0], [-3.0, 2.0], [-3.0, -2.0]]}],
            "person": {"path": [[0.0, 0.0], [5.0, 0.0]], "speed": 0.5, "start_after": 2.5},
            "robot": {"pose": [-1.2, 0.0, 0.0]},
        },
        "box.toml",
    )
    cfg = with_overrides(adaptive, sim={"max_time_s": 25.0})
    pipeline = build_pipeline(course, cfg, 0)
    assert not pipeline.navigator.planner.free[tuple(pipeline.navigator.occupancy.world_to_cell([5.0, 0.0]))]
    result = run_trial(course, cfg, seed=0)
    end = result.robot_path[-1]
    assert result.collisions == 0
    assert polyline_polygon_distance(end[None, :], np.array(box)) >= robot_radius(cfg)  # the footprint clear of the box
    assert math.hypot(*(end - [5.0, 0.0])) <= cfg.follower.follow_distance + 0.3  # and it came to the person


def test_a_course_that_leaves_the_given_map_is_refused(adaptive, tmp_path, slalom):
    """Once accepted, then the log filled with "outside the map" at every re-plan."""
    small = save_map(render_course(load_course("short"), resolution=0.05), tmp_path / "room.yaml")
    cfg = with_overrides(adaptive, navigation={"map": str(small)})
    with pytest.raises(ConfigError, match=r"builtin:slalom: person.path leaves the map at \(.*\): the map does not cover the course"):
        navigation_map(cfg, slalom)
    assert navigation_map(cfg, load_course("short")).shape  # its own course fits
