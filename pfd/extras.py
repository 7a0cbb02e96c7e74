"""The optional parts of pfd and what a missing one says.

``pip install pfd`` installs what the daemon on the robot needs. Plots, progress bars, compressed PCD
captures and the Kinect's USB listing need packages that only some users want; each lives in an extra,
and a command that needs a missing one ends with one line naming the ``pip install`` that brings it.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from pfd.errors import MissingExtraError

EXTRA_OF: dict[str, tuple[str, str]] = {
    "matplotlib": ("plot", "matplotlib"),
    "tqdm": ("sim", "tqdm"),
    "lzf": ("captures", "python-lzf"),
    "usb": ("kinect", "pyusb"),
}
"""Top-level module -> (pfd's extra that installs it, the distribution's name on PyPI)."""


def install_hint(module: str) -> str:
    """"DIST, which is not installed: pip install 'pfd[EXTRA]'" for the extra that brings ``module``."""
    extra, dist = EXTRA_OF[module]
    return f"{dist}, which is not installed: pip install 'pfd[{extra}]'"


def require(module: str, needed_by: str) -> ModuleType:
    """Import ``module`` (a key of :data:`EXTRA_OF`, or a submodule of one) for ``needed_by`` (a command or
    option, as the user typed it); raise MissingExtraError naming the extra when it is not installed."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(f"{needed_by} needs {install_hint(module.partition('.')[0])}") from None
