"""A pseudo-terminal standing in for a USB-serial adapter, for the serial device emulators.

The driver opens :attr:`PtyLink.port` with pyserial exactly as it would open ``/dev/ttyUSB0``; the
emulator reads and writes the master side. Linux shares one termios between the two ends of a pty, so the
emulator can see which baud rate and stop bits the driver set (non-standard rates too, through TCGETS2)
and behave like a device whose line settings do not match.

:attr:`port` is a symbolic link that stays valid across :meth:`unplug` / :meth:`replug`, the way a udev
name survives an adapter being pulled out and plugged in again while the pts number behind it changes.
"""

from __future__ import annotations

import array
import fcntl
import os
import pty
import select
import sys
import tempfile
import termios
import tty
from dataclasses import dataclass
from pathlib import Path

_TCGETS2 = 0x802C542A
"""ioctl reading ``struct termios2`` (Linux, asm-generic layout); it carries the exact speed."""
_TCSETS2 = 0x402C542B
_TERMIOS2_CFLAG = 2
_TERMIOS2_ISPEED = 9
"""Index of c_ispeed in termios2 read as 32-bit ints (4 flag words, c_line + 19 c_cc bytes = 5 ints)."""
_BOTHER = 0o010000
"""c_cflag speed code meaning "the exact rate is in c_ispeed / c_ospeed"."""


@dataclass(frozen=True)
class LineSettings:
    """What the host set on its end of the line."""

    baud: int
    stop_bits: int


class PtyLink:
    """One pseudo-terminal pair; the emulator owns the master side."""

    def __init__(self, name: str = "tty", baud: int = 9600) -> None:
        """``baud`` is the line's setting until the host sets its own (a standard rate)."""
        self._dir = tempfile.TemporaryDirectory(prefix="pfd-pty-")
        self.port = str(Path(self._dir.name) / name)
        self.master = -1
        self._slave = -1
        self._baud = baud
        self._open()

    def _open(self) -> None:
        self.master, self._slave = pty.openpty()
        tty.setraw(self.master)
        self._set_speed(self._baud)
        os.set_blocking(self.master, False)
        tmp = self.port + ".new"
        os.symlink(os.ttyname(self._slave), tmp)
        os.replace(tmp, self.port)

    def _set_speed(self, baud: int) -> None:
        speed = getattr(termios, f"B{baud}", None)
        if speed is not None:
            attrs = termios.tcgetattr(self.master)
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(self.master, termios.TCSANOW, attrs)
        elif sys.platform.startswith("linux"):  # a non-standard rate: termios2 with BOTHER
            buf = array.array("i", [0] * 64)
            fcntl.ioctl(self.master, _TCGETS2, buf)
            buf[_TERMIOS2_CFLAG] = (buf[_TERMIOS2_CFLAG] & ~termios.CBAUD) | _BOTHER
            buf[_TERMIOS2_ISPEED] = buf[_TERMIOS2_ISPEED + 1] = baud
            fcntl.ioctl(self.master, _TCSETS2, buf)

    @property
    def connected(self) -> bool:
        """False between :meth:`unplug` and :meth:`replug`."""
        return self.master >= 0

    def line_settings(self) -> LineSettings:
        """The baud rate and stop bits currently set on the line (by the host, or the initial setting)."""
        if sys.platform.startswith("linux"):
            buf = array.array("i", [0] * 64)
            fcntl.ioctl(self.master, _TCGETS2, buf)
            baud = buf[_TERMIOS2_ISPEED]
        else:  # pragma: no cover - other platforms report standard rates only
            baud = int(termios.tcgetattr(self.master)[4])
        cflag = termios.tcgetattr(self.master)[2]
        return LineSettings(baud=baud, stop_bits=2 if cflag & termios.CSTOPB else 1)

    def read(self, timeout: float) -> bytes:
        """Bytes the host wrote, waiting at most ``timeout`` s for the first; b"" if none (or unplugged)."""
        if self.master < 0:
            return b""
        ready, _, _ = select.select([self.master], [], [], timeout)
        if not ready:
            return b""
        try:
            return os.read(self.master, 65536)
        except (BlockingIOError, OSError):
            return b""

    def write(self, data: bytes) -> int:
        """Send bytes to the host; returns how many went out (0 when unplugged or the buffer is full)."""
        if self.master < 0 or not data:
            return 0
        sent = 0
        view = memoryview(data)
        while sent < len(data):
            try:
                sent += os.write(self.master, view[sent:])
            except BlockingIOError:
                if not select.select([], [self.master], [], 0.05)[1]:
                    break
            except OSError:
                break
        return sent

    def unplug(self) -> None:
        """Close the pty pair, as if the adapter was pulled out: the host's reads fail, the port vanishes."""
        if self.master < 0:
            return
        for fd in (self.master, self._slave):
            os.close(fd)
        self.master = self._slave = -1
        if os.path.lexists(self.port):
            os.unlink(self.port)

    def replug(self) -> None:
        """A new pty pair behind the same :attr:`port` path."""
        if self.master < 0:
            self._open()

    def close(self) -> None:
        """Release the pty pair and the directory holding the port link."""
        self.unplug()
        self._dir.cleanup()

    def __enter__(self) -> PtyLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
