"""`pfd run` as systemd runs it: the real drivers against the emulated world (the camera replays the real
capture), systemd's notifications on a datagram socket, `pfd status`, and SIGTERM ending it cleanly."""

import asyncio
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pfd.config import PfdConfig, render_toml, with_overrides
from pfd.formats.mcap_recording import read_recording
from pfd.daemon.status import StatusUnavailableError, read_status
from pfd.evaluation.emulated import FAST_HOMING, EmulatedWorld
from pfd.formats.pcd import depth_frame_from_pcd, read_pcd
from pfd.sim_drivers.course import load_course

CAPTURE = Path(__file__).parent / "data" / "person.pcd"
PFD = [sys.executable, "-m", "pfd.cli"]


def _messages(sock, until, timeout):
    """Datagrams from the daemon until one contains ``until`` (or the timeout)."""
    got, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            got.append(sock.recv(4096).decode())
        except socket.timeout:
            break
        if until in got[-1]:
            break
    return got


@pytest.fixture
def emulated_robot(tmp_path):
    """The emulated world's devices, and a configuration file for `pfd run` pointing at them."""
    world = EmulatedWorld(load_course("short"), PfdConfig(), 0, origin=0.0)
    loop = asyncio.new_event_loop()
    try:
        loop.run_until_complete(world.start())
        cfg = with_overrides(
            world.config(PfdConfig()),
            biclops={**FAST_HOMING, "home_file": str(tmp_path / "biclops.home")},
            kinect={"backend": "replay", "replay_path": str(CAPTURE)},
            service={"status_socket": str(tmp_path / "status.sock")},
        )
        path = tmp_path / "pfd.toml"
        path.write_text(render_toml(cfg))
        world.go()
        yield path, cfg
    finally:
        loop.run_until_complete(world.stop())
        loop.close()


@pytest.mark.realtime
def test_pfd_run_tells_systemd_serves_its_status_and_stops_on_sigterm_watchdog_every_half_second_on_an_idle_machine(emulated_robot, tmp_path):
    config, cfg = emulated_robot
    systemd = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    systemd.bind(str(tmp_path / "notify"))
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "1000000"}
    daemon = subprocess.Popen([*PFD, "--log-json", "run", "--config", str(config)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        started = _messages(systemd, "READY=1", 40.0)
        assert any("READY=1" in m for m in started), (started, daemon.poll())
        assert any(m.startswith("STATUS=starting") for m in started)
        running = _messages(systemd, "never", 2.0)
        assert sum("WATCHDOG=1" in m for m in running) >= 3  # every half second, from the loop
        status = subprocess.run([*PFD, "status", "--config", str(config), "--json"], capture_output=True, text=True, timeout=10)
        assert status.returncode == 0, status.stderr
        snapshot = json.loads(status.stdout)
        assert snapshot["state"] in ("homing", "waiting_for_person", "following", "lost") and snapshot["ticks"] > 30
        assert snapshot["pid"] == daemon.pid and snapshot["dry_run"] is False
        daemon.send_signal(signal.SIGTERM)
        out, err = daemon.communicate(timeout=15)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert daemon.returncode == 0, err[-2000:]
    assert any("STOPPING=1" in m for m in _messages(systemd, "STOPPING=1", 1.0) + running)
    events = [json.loads(line)["event"] for line in err.splitlines() if line.startswith("{")]
    assert "daemon running" in events and events[-1] == "daemon stopped"
    assert not Path(cfg.service.status_socket).exists()


@pytest.mark.realtime
def test_pfd_run_dry_run_works_with_none_of_the_extras_installed(emulated_robot, tmp_path):
    """What `pip install pfd` brings is enough for the daemon: its extras' packages cannot even be imported here."""
    config, cfg = emulated_robot
    # The capture replayed as .npy frames: a binary_compressed PCD is the captures extra's to decode.
    frames = tmp_path / "frames"
    frames.mkdir()
    frame = depth_frame_from_pcd(read_pcd(CAPTURE), t=0.0)
    np.save(frames / "0000.npy", frame.depth_m)
    (frames / "intrinsics.json").write_text(json.dumps(dataclasses.asdict(frame.intrinsics)))
    config.write_text(render_toml(with_overrides(cfg, kinect={"replay_path": str(frames)})))
    extras = ("matplotlib", "tqdm", "lzf", "usb", "pylibfreenect2")
    blocked = f"import sys; sys.modules.update(dict.fromkeys({extras!r})); from pfd.cli import main; sys.exit(main())"
    systemd = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    systemd.bind(str(tmp_path / "notify"))
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify")}
    argv = [sys.executable, "-c", blocked, "--log-json", "run", "--dry-run", "--config", str(config)]
    daemon = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        started = _messages(systemd, "READY=1", 40.0)
        assert any("READY=1" in m for m in started), (started, daemon.poll(), daemon.stderr.read() if daemon.poll() is not None else "")
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=15)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert daemon.returncode == 0, err[-2000:]
    events = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    assert any(e["event"] == "daemon running" and e.get("dry_run") for e in events), events[:5]


def test_pfd_run_with_a_bad_map_stops_at_start_with_one_line_and_status_2(tmp_path):
    config = tmp_path / "pfd.toml"
    config.write_text(f'algorithm = "adaptive"\n[navigation]\nmap = "{tmp_path / "missing.yaml"}"\n')
    done = subprocess.run([*PFD, "run", "--config", str(config)], capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pfd: error: ") and "missing.yaml" in lines[0]


@pytest.mark.realtime
def test_pfd_run_killed_while_recording_leaves_a_recording_up_to_its_last_flush(emulated_robot, tmp_path):
    """kill -9 (no chance to close the file): the recording opens and holds every tick up to the last flush."""
    config, cfg = emulated_robot
    recordings = tmp_path / "recordings"
    config.write_text(render_toml(with_overrides(cfg, telemetry={"directory": str(recordings), "flush_interval_s": 0.5})))
    daemon = subprocess.Popen([*PFD, "--log-json", "run", "--config", str(config), "--record"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline and daemon.poll() is None:
            try:
                if read_status(cfg.service.status_socket).get("ticks", 0) > 120:  # 4 s of ticks
                    break
            except StatusUnavailableError:
                pass
            time.sleep(0.2)
        status = read_status(cfg.service.status_socket)
        steps_before_kill = status["ticks"] - status["held_ticks"]  # a held tick ran no step: nothing to record
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(timeout=10)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    recording = read_recording(recordings)
    assert recording.truncated  # no footer: the writer never closed the file
    assert recording.config().telemetry.flush_interval_s == 0.5 and recording.metadata["mode"] == "run"
    # Everything up to the last flush, at most 0.5 s (15 ticks) and the time to read the status before the kill.
    assert recording.tick_count >= steps_before_kill - 30
    ticks = list(recording.ticks())
    assert len(ticks) == recording.tick_count and all(b.inputs.t > a.inputs.t for a, b in zip(ticks, ticks[1:]))
