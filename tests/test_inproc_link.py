"""The in-process serial line and the virtual clock the serial emulators run on in tests."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest
import serial

from pfd.drivers.serial_port import open_serial
from pfd.errors import DeviceConnectionError, DeviceTimeoutError
from pfd.sim_drivers.inproc_link import InProcessLink
from pfd.sim_drivers.pty_link import LineSettings
from pfd.sim_drivers.virtual_clock import VirtualClock


class Echo:
    """Sends back what it hears ``latency`` s later, at the line setting it hears it at."""

    def __init__(self, clock: VirtualClock, latency: float = 0.005) -> None:
        self.latency = latency
        self.heard: list[tuple[float, bytes, LineSettings]] = []
        self._out: list[tuple[float, bytes]] = []
        self.link = InProcessLink(clock, self, "echo", baud=9600)

    def run_to(self, now: float) -> None:
        while self._out and self._out[0][0] <= now:
            self.link.write(self._out.pop(0)[1])

    def next_due(self) -> float:
        return self._out[0][0] if self._out else float("inf")

    def receive(self, now: float, data: bytes) -> None:
        self.heard.append((now, data, self.link.line_settings()))
        self._out.append((now + self.latency, data.upper()))


@pytest.fixture
def echo() -> Iterator[Echo]:
    device = Echo(VirtualClock(start=100.0))
    yield device
    device.link.close()


def _open(echo: Echo, timeout: float = 0.1, baud: int = 9600) -> serial.SerialBase:
    return serial.serial_for_url(echo.link.port, baudrate=baud, timeout=timeout, exclusive=True)


def test_bytes_both_ways_in_write_order_after_the_latency(echo: Echo) -> None:
    clock = echo.link.clock
    with _open(echo) as ser:
        ser.write(b"ab")
        clock.sleep(0.002)
        ser.write(b"cd")
        assert ser.read(4) == b"ABCD"
        assert clock() == pytest.approx(100.007)  # the second reply came 5 ms after its command
        assert [(t, d) for t, d, _ in echo.heard] == [(100.0, b"ab"), (pytest.approx(100.002), b"cd")]


def test_a_read_timeout_advances_virtual_time_exactly(echo: Echo) -> None:
    clock = echo.link.clock
    with _open(echo, timeout=0.25) as ser:
        assert ser.read(1) == b""
        assert clock() == 100.25
        ser.write(b"x")
        assert ser.read(2) == b"X"  # one byte came, the second never: the whole timeout from the read
        assert clock() == 100.5
        ser.timeout = 0
        ser.write(b"y")
        assert ser.read(1) == b"" and clock() == 100.5  # non-blocking: nothing is due yet
        assert ser.in_waiting == 0
        clock.sleep(0.005)
        assert ser.in_waiting == 1 and ser.read(1) == b"Y"


def test_flush_drops_what_has_arrived_and_the_host_line_settings_reach_the_device(echo: Echo) -> None:
    clock = echo.link.clock
    with serial.serial_for_url(echo.link.port, baudrate=57600, stopbits=serial.STOPBITS_TWO, timeout=0.1) as ser:
        ser.write(b"a")
        clock.sleep(0.01)
        ser.reset_input_buffer()
        assert ser.read(1) == b""
        ser.baudrate = 416667
        ser.stopbits = serial.STOPBITS_ONE
        ser.write(b"b")
    assert [line for *_, line in echo.heard] == [LineSettings(57600, 2), LineSettings(416667, 1)]


def test_unplug_fails_the_open_handle_as_a_vanished_tty_does(echo: Echo) -> None:
    ser = _open(echo)
    echo.link.unplug()
    with pytest.raises(serial.SerialException, match="disconnected"):
        ser.read(1)
    with pytest.raises(serial.SerialException, match="Input/output error"):
        ser.write(b"a")
    with pytest.raises(DeviceConnectionError, match="cannot open the echo on emu://echo"):
        open_serial(echo.link.port, 9600, timeout=0.1, device="the echo", key="echo.port")
    echo.link.replug()
    with pytest.raises(serial.SerialException):
        ser.read(1)  # the old handle stays dead, as with a new pts behind the same name
    ser.close()
    with _open(echo) as again:
        again.write(b"z")
        assert again.read(1) == b"Z"


def test_exclusive_open_and_unknown_ports(echo: Echo) -> None:
    with _open(echo), pytest.raises(serial.SerialException, match="exclusively"):
        _open(echo)
    with _open(echo):  # released on close
        pass
    with pytest.raises(DeviceConnectionError, match="emu://nothing-here"):
        open_serial("emu://nothing-here", 9600, timeout=0.1, device="the echo", key="echo.port")
    echo.link.close()
    with pytest.raises(serial.SerialException, match="No such file"):
        _open(echo)


def test_a_held_clock_parks_a_waiting_thread_until_run_on() -> None:
    clock = VirtualClock()
    clock.hold()
    stop = threading.Event()
    ticks: list[float] = []

    def worker() -> None:
        while not clock.wait(stop, 0.1):
            ticks.append(clock())

    thread = threading.Thread(target=worker)
    thread.start()
    clock.run_until(0.35)
    assert ticks == pytest.approx([0.1, 0.2, 0.3]) and clock() == 0.35
    clock.advance(0.1)
    assert ticks == pytest.approx([0.1, 0.2, 0.3, 0.4]) and clock() == pytest.approx(0.45)
    stop.set()
    clock.release()
    thread.join()
    assert len(ticks) == 4  # the set event was seen at once, without time passing


def test_run_until_says_when_no_thread_waits_on_the_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("pfd.sim_drivers.virtual_clock.STALL_S", 0.05)
    clock = VirtualClock()
    with pytest.raises(DeviceTimeoutError, match="no thread on the virtual clock reached"):
        clock.run_until(1.0)
