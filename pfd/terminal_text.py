"""Text from elsewhere (a status socket, a journal, a recording) made safe to print on a terminal: control
characters, escape sequences among them, are shown as escapes instead of acting on the terminal."""

from __future__ import annotations

import re

_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def printable(value: object) -> str:
    """``value`` as text with every control character (ESC, CR, BEL, C1 ...) written as an escape."""
    return _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), str(value))
