"""The pseudo-terminal the serial emulators stand behind: line settings, data both ways, unplug and replug."""

import os

import pytest
import serial

from pfd.sim_drivers.pty_link import PtyLink


@pytest.mark.parametrize("baud", [9600, 500000, 416667])
def test_initial_setting_then_the_hosts_own(baud):
    with PtyLink("dev", baud=baud) as link:
        assert link.line_settings().baud == baud
        with serial.Serial(link.port, 115200, stopbits=2, timeout=0.2) as host:
            assert (link.line_settings().baud, link.line_settings().stop_bits) == (115200, 2)
            host.baudrate = 416667  # non-standard rates reach the emulator too
            assert link.line_settings().baud == 416667


def test_bytes_both_ways_and_a_replug_at_the_same_path():
    with PtyLink("dev") as link:
        host = serial.Serial(link.port, 9600, timeout=0.2)
        host.write(b"\x00\x71\x00\x8f")
        assert link.read(0.5) == b"\x00\x71\x00\x8f"
        assert link.write(b"\x00\x00") == 2 and host.read(2) == b"\x00\x00"
        link.unplug()
        assert not link.connected and not os.path.lexists(link.port) and link.write(b"x") == 0
        with pytest.raises(serial.SerialException):
            host.read(1)
        host.close()
        link.replug()
        with serial.Serial(link.port, 9600, timeout=0.2) as again:
            again.write(b"ok")
            assert link.read(0.5) == b"ok"
