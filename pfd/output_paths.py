"""Where pfd writes what a user asked for: checked before anything is written, one rule for every command.

A file the user names (``--json FILE``, ``--plot FILE``) is written there, but never over a folder, and its
folder must exist: pfd creates nothing outside the place named. A folder the user names (``--plot-dir DIR``,
``--out DIR``) is created if missing, never taken over from a file. A file pfd names inside such a folder
is never written through a link found there (planted by someone else, it could point anywhere).
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterator
from pathlib import Path

from pfd.errors import OutputPathError


def file_to_write(path: str | Path, option: str) -> Path:
    """The file ``option`` names, checked: not a folder, in a folder that exists."""
    out = Path(path)
    if out.is_dir():
        raise OutputPathError(option, "", f"{out} is a folder; name a file")
    if not out.parent.is_dir():
        raise OutputPathError(option, "", f"folder {out.parent} does not exist (pfd creates nothing outside the place named)")
    if not os.access(out.parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise OutputPathError(option, "", f"{out} cannot be written here (permission)")
    return out


def folder_to_fill(path: str | Path, option: str) -> Path:
    """The folder ``option`` names, created (with its parents) if missing; never a file."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise OutputPathError(option, "", f"{out} is a file; name a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(option, "", f"cannot create folder {out}: {exc.strerror or exc}") from exc
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputPathError(option, "", f"folder {out} cannot be written (permission)")
    return out


def file_in(folder: Path, name: str, option: str) -> Path:
    """``folder / name`` for pfd to write: ``name`` a plain file name, and nothing there but a file."""
    if not name or name in (".", "..") or "/" in name or "\0" in name:
        raise OutputPathError(option, "", f"{name!r} is not a file name")
    out = folder / name
    try:
        mode = os.lstat(out).st_mode
    except FileNotFoundError:
        return out
    if stat.S_ISLNK(mode):
        raise OutputPathError(option, "", f"{out} is a link: pfd does not write through links it finds in {folder}")
    if not stat.S_ISREG(mode):
        raise OutputPathError(option, "", f"{out} exists and is not a file")
    return out


@contextlib.contextmanager
def writing(path: Path, option: str) -> Iterator[None]:
    """Around the write of an output checked above: what the checks could not foresee (a file system that
    refuses files, a full disk) is one line naming the option and the file."""
    try:
        yield
    except OSError as exc:
        raise OutputPathError(option, "", f"cannot write {path}: {exc.strerror or exc}") from None
