"""`pfd diag bringup`: the checklist, and each step against its emulator, right and wrong way round."""

from __future__ import annotations

import json

import pytest

from pfd.cli import main
from pfd.diag.bringup import STEPS


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict]:
    capsys.readouterr()
    code = main(["diag", "bringup", *argv, "--json"])
    return code, json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_the_checklist_names_one_command_a_step(capsys: pytest.CaptureFixture[str]) -> None:
    code, report = run(capsys)
    assert code == 0
    assert [s["command"] for s in report["steps"]] == [f"pfd diag bringup {s.name}" for s in STEPS]
    assert [s["step"] for s in report["steps"]] == ["laser", "pan", "kinect", "base", "estop"]
    assert all(s["look_for"] and s["setup"] for s in report["steps"])
    assert "WHEELS OFF THE GROUND" in next(s for s in report["steps"] if s["step"] == "base")["setup"]


BRISK_HOMING = "[biclops]\npan_home_speed_deg = 360.0\npan_home_accel_deg = 5000.0\ntilt_home_speed_deg = 240.0\ntilt_home_accel_deg = 5000.0\n"
"""The pan step homes the emulated unit first: at the vendor's homing speeds that takes 12 s."""


@pytest.mark.parametrize("step", ["laser", "pan", "kinect", "base", "estop"])
def test_each_step_passes_on_a_device_wired_as_pfd_expects(capsys: pytest.CaptureFixture[str], tmp_path, step: str) -> None:
    config = tmp_path / "pfd.toml"
    config.write_text(BRISK_HOMING)
    code, report = run(capsys, step, "--emulate", "--config", str(config))
    assert code == 0 and report["ok"] is True and report["step"] == step
    if step in ("laser", "kinect", "base"):
        assert report["verdict"].startswith("left")


@pytest.mark.parametrize(
    ("step", "toml"),
    [("laser", "[s300]\ninverted = true\n"), ("kinect", "[kinect]\nmirrored = false\n")],
)
def test_a_sign_the_wrong_way_round_is_named(capsys: pytest.CaptureFixture[str], tmp_path, step: str, toml: str) -> None:
    config = tmp_path / "pfd.toml"
    config.write_text(toml)
    code, report = run(capsys, step, "--emulate", "--config", str(config))
    assert code == 1 and report["ok"] is False and report["verdict"].startswith("right")
