"""`pfd diag s300 | biclops`: the report against the emulators, and one clear line when the device is not there.

With ``--emulate`` the serial devices' emulators are behind in-process ports on a virtual clock (as is an
``emu://`` port given with ``--port``); the S300 tests with ``--port`` use a pty."""

import importlib.util
import json

import pytest

from pfd.cli import main
from pfd.sim_drivers.s300_emulator import PtyS300Emulator, constant_scene


def _json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_s300_against_its_emulator_reports_scans_and_ranges(capsys, tmp_path):
    plot = tmp_path / "scan.png"
    assert main(["diag", "s300", "--emulate", "--json", "--count", "10", "--plot", str(plot)]) == 0
    report = _json(capsys)
    assert report["ok"] is True and report["baud"] == 500000 and "(emulated)" in report["port"]
    assert report["scans"] == 10 and report["crc_errors"] == 0 and report["protocol"] == "1.03-fields"
    assert report["scan_rate_hz"] == 25.0  # arrivals on the emulated scanner's virtual clock
    ranges = report["ranges_m"]
    assert 0.5 < ranges["min"] <= ranges["median"] <= ranges["max"] < 10
    assert plot.stat().st_size > 1000


def test_s300_text_report_reads_the_scene(capsys):
    with PtyS300Emulator(constant_scene(250)) as emu:
        assert main(["diag", "s300", "--port", emu.port, "--count", "5"]) == 0
    out = capsys.readouterr().out
    assert "ok: True" in out and "median 2.5" in out


def test_s300_at_the_wrong_baud_is_one_clear_failure(capsys):
    with PtyS300Emulator(constant_scene(250), on_baud_mismatch="silence") as emu:
        assert main(["diag", "s300", "--port", emu.port, "--baud", "115200", "--json", "--count", "5"]) == 1
    report = _json(capsys)
    assert report["ok"] is False and report["baud"] == 115200
    assert "115200" in report["error"] and "baud" in report["error"]


@pytest.mark.parametrize("device", ["s300", "biclops"])
def test_a_missing_port_is_one_line_and_a_non_zero_status(capsys, device):
    extra = ["--counts-per-rev", "12000"] if device == "biclops" else []
    assert main(["diag", device, "--port", "/dev/ttyPFD-NONE", *extra]) == 1
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("pfd: error:")]
    assert len(lines) == 1 and "/dev/ttyPFD-NONE" in lines[0] and "Traceback" not in err


FAST_HOMING = [
    "[biclops]",
    "pan_home_speed_deg = 180.0",
    "pan_home_accel_deg = 2000.0",
    "tilt_home_speed_deg = 120.0",
    "tilt_home_accel_deg = 2000.0",
]


def test_biclops_against_its_emulator_homes_and_sweeps(capsys, tmp_path):
    config = tmp_path / "pfd.toml"
    config.write_text("\n".join([*FAST_HOMING, f'home_file = "{tmp_path / "biclops.home"}"']) + "\n")
    args = ["diag", "biclops", "--emulate", "--json", "--config", str(config), "--home", "--sweep"]
    assert main(args) == 0
    report = _json(capsys)
    assert report["ok"] is True and report["baud"] == 416667 and "(emulated)" in report["port"]
    assert report["version"].startswith("family 2") and "2 axes" in report["version"]
    assert report["sample_time_us"] == 205.0
    assert report["homed"] == {"pan": True, "tilt": True} and report["sweep_max_error_deg"] < 0.1
    assert abs(report["pan_deg"]) < 0.1 and report["cycles_per_s"] > 20
    assert report["link"]["retries"] == 0
    assert 0 < report["homing_s"] < 30  # virtual seconds: the emulated unit's own pace


def test_biclops_unhomed_reads_only_and_refuses_to_sweep(capsys):
    assert main(["diag", "biclops", "--emulate", "--json"]) == 0
    report = _json(capsys)
    assert report["homed"] == {"pan": False, "tilt": False} and "not homed" in report["cycle_test"]
    assert main(["diag", "biclops", "--emulate", "--json", "--sweep"]) == 1
    assert "--home" in _json(capsys)["error"]


def test_biclops_at_another_baud_needs_the_baud_scan(capsys):
    from pfd.sim_drivers.biclops_emulator import (
        BiclopsEmulatorCore,
        BiclopsEmulatorOptions,
        InProcessBiclopsEmulator,
    )
    from pfd.sim_drivers.virtual_clock import VirtualClock

    core = BiclopsEmulatorCore(BiclopsEmulatorOptions(power_on_baud=57600))
    with InProcessBiclopsEmulator(core, clock=VirtualClock()) as emu:
        base = ["diag", "biclops", "--port", emu.port, "--counts-per-rev", "12000", "--json"]
        assert main(base) == 1
        failed = _json(capsys)
        assert failed["ok"] is False and failed["baud"] == 9600 and "--scan-baud" in failed["error"]
        assert main([*base, "--scan-baud"]) == 0
        assert _json(capsys)["baud"] == 416667


def test_kinect_against_its_emulator_sees_the_person(capsys):
    assert main(["diag", "kinect", "--emulate", "--json", "--frames", "10"]) == 0
    report = _json(capsys)
    assert report["ok"] is True and report["backend"] == "kinect2 (emulated)" and report["frames"] == 10
    assert report["intrinsics"]["width"] == 512 and report["intrinsics"]["pixel_offset"] == 0.5
    assert 0.5 <= report["depth_m"]["min"] < report["depth_m"]["median"] < report["depth_m"]["max"] <= 4.5
    assert len(report["people"]) == 1 and 0.8 < report["people"][0]["range"] < 2.0


def test_kinect_replays_a_capture(capsys):
    assert main(["diag", "kinect", "--replay", "tests/data/person.pcd", "--json", "--frames", "3"]) == 0
    report = _json(capsys)
    assert report["backend"] == "replay" and report["people"] and report["intrinsics"]["width"] == 640


def test_kinect_without_the_binding_says_how_to_install_it(capsys):
    if importlib.util.find_spec("pylibfreenect2") is not None:
        pytest.skip("pylibfreenect2 is installed here")
    assert main(["diag", "kinect", "--backend", "kinect2"]) == 1
    err = capsys.readouterr().err
    assert "pip install" in err and "pfd[kinect]" in err and "Traceback" not in err
