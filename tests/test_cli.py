"""The `pfd` command line: config show/check, trial, sim, detect; exit codes and one-line errors."""

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from pfd.cli import main
from pfd.config import load_config

PCD = Path(__file__).parent / "data" / "person.pcd"


def test_config_show_prints_valid_toml_of_the_defaults(capsys, tmp_path):
    assert main(["config", "show"]) == 0
    out = capsys.readouterr().out
    f = tmp_path / "shown.toml"
    f.write_text(out)
    assert load_config(f) == load_config(None)
    assert "k0 = 20.0" in out and "# " in out


def test_config_show_with_a_file_shows_its_values(capsys, tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text("[follower]\nfollow_distance = 1.5\n")
    assert main(["config", "show", "--bare", "--config", str(f)]) == 0
    out = capsys.readouterr().out
    assert "follow_distance = 1.5" in out and "#" not in out


def test_config_check_ok_and_bad(capsys, tmp_path):
    assert main(["config", "check", "systemd/pfd.toml"]) == 0
    assert "ok" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("[pan]\nkp = 'fast'\n")
    assert main(["config", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pan.kp" in err and str(bad) in err


def test_bad_config_refuses_to_start_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[follower]\nu1 = -0.5\n")
    proc = subprocess.run([sys.executable, "-m", "pfd.cli", "trial", "--config", str(bad)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [f"pfd: error: {bad}: follower.u1: Input should be greater than or equal to 0.05 (got -0.5)"]


def test_bad_course_file_is_one_line_exit_2(capsys, tmp_path):
    bad = tmp_path / "course.toml"
    bad.write_text("name = 'x'\n[person]\npath = [[0, 0]]\nspeed = 0.5\n[robot]\npose = [0, 0, 0]\n")
    assert main(["trial", "--course", str(bad), "--trials", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "person.path" in err


def test_trial_writes_json_and_plots(capsys, tmp_path):
    js, plots = tmp_path / "r.json", tmp_path / "plots"
    code = main(["trial", "--course", "short", "--trials", "2", "--seed", "5", "--json", str(js), "--plot-dir", str(plots), "--no-progress"])
    assert code == 0
    doc = json.loads(js.read_text())
    assert [t["seed"] for t in doc["trials"]] == [5, 6]
    assert doc["summary"]["collisions"]["max"] == 0
    assert sorted(p.name for p in plots.iterdir()) == ["short-seed5.png", "short-seed6.png"]
    assert "Robot path length to person path length ratio [%]" in capsys.readouterr().out


@pytest.mark.realtime
def test_sim_runs_the_daemon_and_prints_metrics(capsys, tmp_path):
    plot = tmp_path / "sim.png"
    assert main(["sim", "--course", "short", "--speed-up", "4", "--plot", str(plot)]) == 0
    out = capsys.readouterr().out
    completion = float(re.search(r"completion ([0-9.]+) %", out).group(1))
    assert 99.0 <= completion <= 100.0
    assert "collisions 0" in out and plot.stat().st_size > 10_000


def test_detect_on_the_real_capture(capsys):
    assert main(["detect", str(PCD), "--json"]) == 2  # no floor in view: said on stderr
    doc = json.loads(capsys.readouterr().out)
    assert doc["size"] == [640, 480] and doc["valid_pixels"] == 242_749
    blob = doc["nearest_blob"]
    assert blob is not None and 0.70 < blob["depth"] < 0.80


@pytest.mark.parametrize(
    "argv",
    [
        ["trial", "--trials", "0"],
        ["sim", "--devices", "emulated", "--speed-up", "2"],
        # nan passes a check written as "<= 0"; 1e9 made the start-up delay one blocking call of 1e8 simulated
        # seconds, which ignored SIGTERM; 1e-9 never got anywhere.
        *(["sim", "--course", "short", "--speed-up", x] for x in ("0", "-1", "nan", "inf", "1e9", "1e-9", "40")),
        *(["map", "render", "--course", "short", "--resolution", x] for x in ("nan", "inf", "0", "1e-6", "5")),
        # A baud of 0 was taken for "not given"; negative ones and 2^63 counts failed deep in the codec.
        *(["diag", "biclops", "--emulate", *a] for a in (["--baud", "0"], ["--baud", "-9600"], ["--counts-per-rev", "9223372036854775808"])),
        ["diag", "s300", "--emulate", "--baud", "0"],
        ["diag", "s300", "--emulate", "--count", "-5"],  # once taken as 1
        ["trial", "--course", "short", "--trials", "1", "--jobs", "-2"],  # once taken as "one per core"
    ],
)
def test_bad_arguments_exit_2(capsys, tmp_path, argv):
    assert main([*argv, "--out", str(tmp_path)] if argv[0] == "map" else argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("pfd: error:") and err.count("\n") == 1
    assert not any(tmp_path.iterdir())


def test_a_sim_whose_loop_fell_behind_says_its_figures_are_not_the_algorithms(capsys):
    from pfd.cli import _say_if_late
    from pfd.daemon.loop import LoopStats

    _say_if_late(LoopStats(ticks=300), 4.0)
    assert capsys.readouterr().out == ""
    late = LoopStats(ticks=300, overruns=41, held_ticks=7, max_lateness=0.0487)
    _say_if_late(late, 8.0)
    out = capsys.readouterr().out
    assert "--speed-up 8: 41 of 300 ticks late (up to 49 ms), 7 held" in out and "`pfd trial`" in out


def test_map_render_then_show(capsys, tmp_path):
    assert main(["map", "render", "--course", "short", "--out", str(tmp_path)]) == 0
    yaml_path = tmp_path / "short.yaml"
    assert yaml_path.exists() and str(yaml_path) in capsys.readouterr().out
    assert main(["map", "show", str(yaml_path), "--json", "--png", str(tmp_path / "short.png")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["resolution_m"] == 0.05 and 0 < summary["occupied_fraction"] < 0.5 and summary["unknown_fraction"] == 0
    assert (tmp_path / "short.png").stat().st_size > 1000


def test_a_malformed_map_is_one_line_and_exit_2(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    assert main(["map", "show", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pfd: error:") and "bad.yaml" in err and "Traceback" not in err


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
@pytest.mark.realtime
def test_a_sim_stopped_by_a_signal_says_so_and_exits_128_plus_the_signal(capsys, monkeypatch, sig, code):
    """Once it exited 0 and printed the metrics as if the course had been done."""
    from pfd.evaluation.trials import TrialRecorder

    record = TrialRecorder.record_tick
    ticks = []

    def interrupting(self, out):
        ticks.append(out.t)
        if len(ticks) == 30:
            os.kill(os.getpid(), sig)
        return record(self, out)

    monkeypatch.setattr(TrialRecorder, "record_tick", interrupting)
    assert main(["sim", "--course", "short", "--speed-up", "10"]) == code
    out = capsys.readouterr().out
    assert f"stopped by {sig.name} before the course was done" in out
    assert len(ticks) < 60  # it stopped at once
