"""Outputs the user names are checked before anything runs or is written: a folder where a file is meant
and the reverse, a missing folder, a link planted where pfd writes, a course name that climbs out of the
folder named. Each is one line and exit status 2, and nothing is written anywhere."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import pytest

from pfd.cli import main


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], says: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("pfd: error:") and err.count("\n") == 1 and says in err, err


def _listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_trial_json_naming_a_folder_is_refused_before_any_trial(capsys, tmp_path):
    _refused(capsys, ["trial", "--course", "short", "--trials", "1", "--no-progress", "--json", str(tmp_path)], f"--json: {tmp_path} is a folder")
    assert _listing(tmp_path) == []


def test_trial_plot_dir_naming_a_file_is_refused(capsys, tmp_path):
    taken = tmp_path / "plots"
    taken.write_text("mine")
    _refused(capsys, ["trial", "--course", "short", "--trials", "1", "--no-progress", "--plot-dir", str(taken)], "is a file; name a folder")
    assert taken.read_text() == "mine"


def test_a_link_planted_in_the_plot_folder_is_not_written_through(capsys, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    plots = tmp_path / "plots"
    plots.mkdir()
    (plots / "short-seed0.png").symlink_to(victim)
    _refused(capsys, ["trial", "--course", "short", "--trials", "1", "--no-progress", "--plot-dir", str(plots)], "is a link")
    assert victim.read_text() == "precious"


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["sim", "--course", "short", "--plot", "{tmp}/missing/run.png"], "--plot: folder"),
        (["map", "render", "--course", "short", "--out", "{tmp}/file"], "--out: {tmp}/file is a file"),
        (["map", "show", "{map}", "--png", "{tmp}/missing/map.png"], "--png: folder"),
    ],
)
def test_outputs_that_cannot_be_written_as_asked(capsys, tmp_path, argv, says):
    (tmp_path / "file").write_text("mine")
    shipped = resources.files("pfd.sim_drivers") / "courses" / "short.toml"
    assert main(["map", "render", "--course", str(shipped), "--out", str(tmp_path / "maps")]) == 0
    capsys.readouterr()
    fill = {"tmp": str(tmp_path), "map": str(tmp_path / "maps" / "short.yaml")}
    _refused(capsys, [a.format(**fill) for a in argv], says.format(**fill))
    assert not (tmp_path / "missing").exists() and (tmp_path / "file").read_text() == "mine"


def test_a_course_named_like_a_path_writes_nothing_outside_the_folder(capsys, tmp_path):
    shipped = (resources.files("pfd.sim_drivers") / "courses" / "short.toml").read_text()
    course = tmp_path / "course.toml"
    course.write_text(shipped.replace('name = "short"', 'name = "../../escaped"'))
    out = tmp_path / "a" / "b"
    _refused(capsys, ["map", "render", "--course", str(course), "--out", str(out)], "not a path")
    assert _listing(tmp_path) == ["course.toml"]


def test_a_map_too_fine_for_its_course_is_refused_before_anything_is_made(capsys, tmp_path):
    course = tmp_path / "hall.toml"
    course.write_text(
        'name = "hall"\n[[wall]]\npoints = [[-99.0, -99.0], [99.0, -99.0], [99.0, 99.0]]\n'
        "[person]\npath = [[0.0, 0.0], [3.0, 0.0]]\nspeed = 1.0\nstart_after = 2.5\n[robot]\npose = [-1.2, 0.0, 0.0]\n"
    )
    _refused(capsys, ["map", "render", "--course", str(course), "--out", str(tmp_path / "maps"), "--resolution", "0.01"], "20010 x 20010 map")
    assert _listing(tmp_path) == ["hall.toml"]


def test_a_course_too_narrow_for_the_configured_robot_is_refused(capsys, tmp_path):
    """The course's clearance was checked against the default 0.4 m robot whatever robot.width said."""
    cfg = tmp_path / "wide.toml"
    cfg.write_text("[robot]\nwidth = 2.0\n")
    for argv in (["trial", "--trials", "1", "--no-progress"], ["sim"], ["map", "render", "--out", str(tmp_path / "maps")]):
        _refused(capsys, [*argv, "--course", "short", "-c", str(cfg)], "clearance")
    assert _listing(tmp_path) == ["wide.toml"]
