"""Configuration defaults are the paper's values; bad files are refused with one precise line."""

import math

import pytest

from pfd.config import config_to_dict, load_config
from pfd.errors import ConfigError


def test_defaults_are_the_papers_values():
    c = load_config(None)
    assert (c.follower.u1, c.follower.k0, c.follower.l1, c.follower.l2) == (0.5, 20.0, 0.15, 0.0)
    assert c.follower.theta_e_max == pytest.approx(math.radians(60))
    assert c.pan.kp == 4.0 and c.pan.max_rate_deg == 170 and c.pan.max_accel_deg == 3000
    assert c.path.max_accel_g == 1.0 and c.path.max_speed == 1.5 and c.path.jitter_radius == 0.15
    assert c.path.smoothing_span == 5 and c.path.spacing == 0.02
    assert (c.safety.stop_distance, c.safety.slow_distance) == (0.3, 1.0)
    assert c.tracking.loss_timeout_s == 0.5 and c.pan.loss_hold_s == 0.5
    assert c.robot.kinect_fm == (-0.08, 0.0)
    assert c.follower.follow_distance == 1.0


def test_example_file_is_valid_and_complete():
    c = load_config("systemd/pfd.toml")
    assert config_to_dict(c) == config_to_dict(load_config(None))


@pytest.mark.parametrize(
    ("text", "key", "reason"),
    [
        ("[follower]\nbogus = 1\n", "follower.bogus", "unknown key"),
        ("[follower]\nk0 = \"20\"\n", "follower.k0", "valid number"),
        ("[pan]\nkp = -1\n", "pan.kp", "greater than or equal to 0.1"),
        ("[path]\nsmoothing_span = 2.5\n", "path.smoothing_span", "valid integer"),
        ("[nope]\n", "nope", "unknown key"),
        ("algorithm = \"teleport\"\n", "algorithm", "path-following"),
        # Faster than the base can stop within the laser's slowing band (1.5^2 / 2 = 1.13 m > 0.7 m).
        ("[robot]\nmax_v = 1.5\n", "robot.max_v", "needs 1.12 m to stop"),
        ("[robot]\nmax_accel = 0.5\n", "robot.max_v", "more than the laser's slowing band"),
        # Not a number, or one too small to mean anything (nan once passed and a trial died of an IndexError;
        # rotate_mb = 0.001 wrote 570 files in 19 s).
        ("[navigation]\nalpha = [nan, nan, nan, nan]\n", "navigation.alpha[0]", "finite number"),
        ("[navigation]\nalpha = [-1.0, 0.05, 0.05, 0.05]\n", "navigation.alpha[0]", "greater than or equal to 0"),
        ("[navigation]\nalpha = [1e308, 0.05, 0.05, 0.05]\n", "navigation.alpha[0]", "less than or equal to 10"),
        ("[navigation]\ninitial_pose = [1e300, 0.0, 0.0]\n", "navigation.initial_pose[0]", "less than or equal to 1000"),
        ("[follower]\nk0 = inf\n", "follower.k0", "finite number"),
        ("[telemetry]\nrotate_mb = 0.001\n", "telemetry.rotate_mb", "greater than or equal to 0.1"),
        ("[follower]\nu1 = 1e-300\n", "follower.u1", "greater than or equal to 0.05"),
        ("[biclops]\npan_counts_per_rev = 9223372036854775808\n", "biclops.pan_counts_per_rev", "less than or equal to 1000000"),
        ("[biclops]\npower_on_baud = -9600\n", "biclops.power_on_baud", "greater than or equal to 300"),
        ("[biclops]\ntarget_baud = 0\n", "biclops.target_baud", "greater than or equal to 300"),
        ("[s300]\nbaud = 9223372036854775807\n", "s300.baud", "less than or equal to 4000000"),
        ("[biclops]\nbaud_search = []\n", "biclops.baud_search", "at least 1 item"),
        # Keys that contradict each other.
        ("[safety]\nstop_distance = 1.0\nslow_distance = 0.5\n", "safety", "stop_distance 1 must be below slow_distance 0.5"),
        ("[detector]\nmin_person_height = 2.4\nmax_person_height = 1.5\n", "detector", "heights must be in order"),
        ("[detector]\nmin_point_height = 0.9\nmax_point_height = 0.6\n", "detector", "heights must be in order"),
        ("[service]\nstart_retry_min_s = 30.0\nstart_retry_max_s = 1.0\n", "service", "must not exceed start_retry_max_s"),
        ("[path]\nsmoothing_span = 4\n", "path", "must be odd"),
        ("[follower]\nu1 = 1.5\n", "follower.u1", "above robot.max_v"),
        ("[pan]\nlimit_deg = 170.0\n[biclops]\npan_hard_limit_deg = 120.0\n", "pan.limit_deg", "beyond the pan unit's hard stops"),
        ("[navigation]\nz_hit = 0.0\nz_rand = 0.0\n", "navigation", "both 0"),
        ("[detector]\nmax_range = 2.0\n", "tracking.engage_max_range", "not within the detector's range"),
        ("[follower]\nfollow_distance = 4.8\n", "follower.follow_distance", "not within the detector's range"),
        # An unauthenticated WebSocket with depth images of people on every interface.
        ('[telemetry]\nlive_host = "0.0.0.0"\n', "telemetry", "live_host: 0.0.0.0 is reachable from other computers"),
        ('[telemetry]\nlive_host = "robot.lab"\n', "telemetry", "set live_allow_remote = true"),
    ],
)
def test_bad_values_name_file_key_and_reason(tmp_path, text, key, reason):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(f)
    msg = str(exc.value)
    assert msg.startswith(str(f)) and f": {key}:" in msg and reason in msg
    assert "\n" not in msg


def test_integers_accepted_for_floats(tmp_path):
    f = tmp_path / "ok.toml"
    f.write_text("[follower]\nk0 = 25\n")
    assert load_config(f).follower.k0 == 25.0


def test_syntax_error_and_missing_file(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[follower\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(f)
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "absent.toml")


def test_a_faster_robot_is_accepted_with_a_wider_slowing_band(tmp_path):
    f = tmp_path / "fast.toml"
    f.write_text("[robot]\nmax_v = 1.5\n[safety]\nslow_distance = 1.5\n")
    assert load_config(f).robot.max_v == 1.5


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"\xff\xfe[robot]\n", "not UTF-8 text"),
        (("a = " + "[" * 5000 + "]" * 5000 + "\n").encode(), "nested too deeply"),  # once a RecursionError
        (b'[navigation]\nmap = "maps/a\\u0000b.yaml"\n', "navigation.map: a NUL byte"),  # once accepted, then "embedded null byte"
        (b'[telemetry]\ndirectory = "/var/lib/pfd\\u0000"\n', "telemetry.directory: a NUL byte"),
        (b'[robulab]\nhost = "10.0.0.2\\u0000"\n', "robulab.host: a NUL byte"),
        (b"# " + b"x" * (1 << 20) + b"\n", "larger than 1024 KiB"),
    ],
)
def test_unreadable_configurations_are_one_line(tmp_path, content, reason):
    path = tmp_path / "pfd.toml"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert reason in str(err.value) and str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_device_or_a_pipe_is_not_read_as_a_configuration(tmp_path):
    """/dev/zero read until memory ran out; opening a named pipe waits for a writer for ever."""
    import os

    with pytest.raises(ConfigError, match="/dev/zero: not a regular file"):
        load_config("/dev/zero")
    os.mkfifo(tmp_path / "pipe")
    with pytest.raises(ConfigError, match="pipe: not a regular file"):
        load_config(tmp_path / "pipe")


def test_a_remote_live_view_needs_saying_so(tmp_path):
    f = tmp_path / "pfd.toml"
    f.write_text('[telemetry]\nlive_host = "0.0.0.0"\nlive_allow_remote = true\n')
    assert load_config(f).telemetry.live_host == "0.0.0.0"
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        f.write_text(f'[telemetry]\nlive_host = "{host}"\n')
        assert load_config(f).telemetry.live_host == host
