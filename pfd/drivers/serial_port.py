"""Opening a serial device the way every pfd driver needs it: raw 8N1 (or 8N2), no flow control, exclusive."""

from __future__ import annotations

import serial

from pfd.errors import DeviceConnectionError


def open_serial(url: str, baud: int, *, timeout: float, stop_bits: int = 1, device: str, key: str) -> serial.Serial:
    """Open ``url`` (a device path or any pyserial URL); a missing or busy port raises DeviceConnectionError.

    ``device`` and ``key`` (the config key holding the port) go into the message.
    """
    try:
        return serial.serial_for_url(
            url,
            baudrate=baud,
            bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_TWO if stop_bits == 2 else serial.STOPBITS_ONE,
            timeout=timeout,
            xonxoff=False,
            rtscts=False,
            dsrdtr=False,
            exclusive=True,
        )
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DeviceConnectionError(
            f"cannot open {device} on {url} at {baud} baud ({exc}); is the adapter plugged in (`ls /dev/ttyUSB*`), "
            f"is no other program using it, is {key} right?"
        ) from None
