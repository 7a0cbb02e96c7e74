"""An in-process serial line standing in for a pseudo-terminal, on a virtual clock.

The driver opens :attr:`InProcessLink.port` (``emu://NAME``) through pyserial's URL handlers, as it opens
``/dev/ttyUSB0`` or ``loop://``, and makes the same calls; the emulator behind it is a
:class:`LineDevice`, run up to the clock's time whenever the host touches the line. A read with a timeout
advances the shared :class:`~pfd.sim_drivers.virtual_clock.VirtualClock` to the next byte the device sends
(or to the timeout), so a driver and its emulator run deterministically, faster than real time. The line
settings the host sets are visible to the emulator as on a pty, and :meth:`unplug` makes the open handle
fail the way a vanished tty does.
"""

from __future__ import annotations

import itertools
import math
import threading
import urllib.parse
from typing import TYPE_CHECKING, Any, Protocol

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from pfd.sim_drivers.pty_link import LineSettings
from pfd.sim_drivers.virtual_clock import VirtualClock

if TYPE_CHECKING:
    from typing_extensions import Buffer

SCHEME = "emu"
_HANDLERS = "pfd.sim_drivers.urlhandler"
if _HANDLERS not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(_HANDLERS)

_LINKS: dict[str, InProcessLink] = {}
_NAMES = itertools.count(1)
_REGISTRY_LOCK = threading.Lock()


class LineDevice(Protocol):
    """The emulator's side of an in-process line."""

    def run_to(self, now: float) -> None:
        """Do what is due up to clock time ``now`` (write bytes to the link, heard or not)."""
        ...

    def next_due(self) -> float:
        """Clock time of the next thing the device has to do (inf: nothing until the host writes)."""
        ...

    def receive(self, now: float, data: bytes) -> None:
        """Bytes from the host at clock time ``now``."""
        ...


class InProcessLink:
    """One in-process line; the emulator owns it, the host opens :attr:`port` with pyserial."""

    def __init__(self, clock: VirtualClock, device: LineDevice, name: str = "tty", baud: int = 9600) -> None:
        """``baud`` is the line's setting until the host sets its own."""
        self.clock = clock
        self.device = device
        self.lock = threading.RLock()
        """Held while the device runs: hold it too to look at or change the emulator from a test."""
        self._line = LineSettings(baud=baud, stop_bits=1)
        self._to_host = bytearray()
        self._generation = 0
        self._connected = True
        self._exclusive: object | None = None
        with _REGISTRY_LOCK:
            self._key = f"{name}-{next(_NAMES)}"
            _LINKS[self._key] = self
        self.port = f"{SCHEME}://{self._key}"

    # the emulator's side

    @property
    def connected(self) -> bool:
        return self._connected

    def line_settings(self) -> LineSettings:
        """The baud rate and stop bits the host set on the line (or the initial setting)."""
        return self._line

    def write(self, data: bytes) -> int:
        """Send bytes to the host (lost while unplugged)."""
        if not self._connected:
            return 0
        self._to_host += data
        return len(data)

    def sync(self) -> None:
        """Run the device up to the clock's time (call with :attr:`lock` held)."""
        self.device.run_to(self.clock())

    def unplug(self) -> None:
        """The adapter is pulled out: the open handle fails, the port cannot be opened, bytes in flight are lost."""
        with self.lock:
            self._connected = False
            self._generation += 1
            self._exclusive = None
            self._to_host.clear()

    def replug(self) -> None:
        with self.lock:
            self._connected = True

    def close(self) -> None:
        """Remove the port (final)."""
        self.unplug()
        with _REGISTRY_LOCK:
            _LINKS.pop(self._key, None)

    # the host's side, for Serial

    def _attach(self, handle: Serial, exclusive: bool) -> int:
        with self.lock:
            self.sync()  # the device may plug itself back in meanwhile
            if not self._connected:
                raise SerialException(2, f"could not open port {handle.port}: [Errno 2] No such file or directory")
            if self._exclusive is not None and self._exclusive is not handle:
                raise SerialException(11, f"Could not exclusively lock port {handle.port}: [Errno 11] busy")
            if exclusive:
                self._exclusive = handle
            return self._generation

    def _detach(self, handle: Serial) -> None:
        with self.lock:
            if self._exclusive is handle:
                self._exclusive = None

    def _set_line(self, line: LineSettings) -> None:
        with self.lock:
            self.sync()  # bytes already sent were sent at the old setting
            self._line = line

    def _check(self, generation: int) -> None:
        if generation != self._generation:
            raise SerialException("device reports readiness to read but returned no data (device disconnected or multiple access on port?)")

    def _host_write(self, generation: int, data: bytes) -> None:
        with self.lock:
            if generation != self._generation:
                raise SerialException(5, "write failed: [Errno 5] Input/output error")
            now = self.clock()
            self.device.run_to(now)
            self.device.receive(now, data)

    def _take(self, generation: int, n: int) -> tuple[bytes, float]:
        """Up to n bytes that have reached the host by now, and when more can come."""
        with self.lock:
            self._check(generation)
            self.sync()
            data = bytes(self._to_host[:n])
            del self._to_host[:n]
            return data, self.device.next_due()

    def _waiting(self, generation: int) -> int:
        with self.lock:
            self._check(generation)
            self.sync()
            return len(self._to_host)

    def _flush(self, generation: int) -> None:
        with self.lock:
            self._check(generation)
            self.sync()
            self._to_host.clear()


def clock_for(port: str) -> VirtualClock | None:
    """The virtual clock of the in-process link at ``port``, None for any other port."""
    if not port.startswith(f"{SCHEME}://"):
        return None
    with _REGISTRY_LOCK:
        link = _LINKS.get(urllib.parse.urlsplit(port).netloc)
    return None if link is None else link.clock


def _link_for(url: str) -> InProcessLink:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != SCHEME:
        raise SerialException(f"expected an {SCHEME}://NAME port, not {url!r}")
    with _REGISTRY_LOCK:
        link = _LINKS.get(parts.netloc)
    if link is None:
        raise SerialException(2, f"could not open port {url}: [Errno 2] No such file or directory")
    return link


class Serial(SerialBase):
    """pyserial's face of an :class:`InProcessLink` (``serial.serial_for_url("emu://NAME", ...)``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._link: InProcessLink | None = None
        self._generation = -1
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self.port is None:
            raise SerialException("Port must be configured before it can be used.")
        link = _link_for(self.port)
        self._generation = link._attach(self, bool(self.exclusive))
        self._link = link
        self.is_open = True
        self._reconfigure_port()

    def close(self) -> None:
        if self._link is not None:
            self._link._detach(self)
        self.is_open = False
        super().close()

    def _reconfigure_port(self) -> None:
        baud = self.baudrate
        if not isinstance(baud, int) or not 0 < baud < 2**32:
            raise ValueError(f"invalid baudrate: {baud!r}")
        if self._link is not None and self.is_open:
            self._link._set_line(LineSettings(baud=baud, stop_bits=2 if self.stopbits == serial.STOPBITS_TWO else 1))

    def _open_link(self) -> InProcessLink:
        if not self.is_open or self._link is None:
            raise PortNotOpenError()
        return self._link

    @property
    def in_waiting(self) -> int:
        return self._open_link()._waiting(self._generation)

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes; waits for them on the virtual clock at most the timeout (None: for ever)."""
        link = self._open_link()
        clock = link.clock
        deadline = math.inf if self.timeout is None else clock() + self.timeout
        data = bytearray()
        while True:
            chunk, due = link._take(self._generation, size - len(data))
            data += chunk
            if len(data) >= size or clock() >= deadline:
                return bytes(data)
            wake = min(due, deadline)
            if math.isinf(wake):
                raise SerialException(f"{self.port}: a read without a timeout would wait for ever (nothing is due)")
            clock.sleep_until(wake)

    def write(self, data: Buffer, /) -> int:
        payload = bytes(data)
        self._open_link()._host_write(self._generation, payload)
        return len(payload)

    def reset_input_buffer(self) -> None:
        self._open_link()._flush(self._generation)

    def reset_output_buffer(self) -> None:
        self._open_link()

    def _update_rts_state(self) -> None:
        """No modem lines on an emulated device."""

    def _update_dtr_state(self) -> None:
        """No modem lines on an emulated device."""

    def _update_break_state(self) -> None:
        """No break condition on an emulated device."""
