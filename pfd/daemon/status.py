"""The daemon's status on a local UNIX socket, for `pfd status` (and, when it is not running, the last
state it logged to the journal).

The daemon keeps one JSON snapshot up to date (state, reason, loop counters, device health) and hands it
to whoever connects, one line per connection. A client may first send one short line: ``follow`` (follow
the nearest person in front) or ``release`` (stop following), answered with the request's outcome; a
client that sends nothing (or ``status``) gets the snapshot. Each connection is its own task with a
bounded read and a timeout, so a stuck or hostile client cannot slow the loop. The socket lives in
systemd's RuntimeDirectory (/run/pfd) and is readable and writable by the pfd group only.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import socket
import stat
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pfd.errors import ConfigError, PfdError
from pfd.log import get_logger

log = get_logger("status")

SOCKET_MODE = 0o660
READ_LIMIT = 1 << 20  # a status line is a few kB; this bounds a confused peer
REQUEST_LIMIT = 64
"""A request line is a word; a longer one is refused."""
REQUEST_WAIT_S = 0.2
"""How long the server waits for a request line before answering with the status (older clients send none)."""
REQUESTS = ("follow", "release")


class StatusUnavailableError(PfdError):
    """No daemon answers on the status socket."""


class StatusServer:
    """Serves the latest snapshot on ``path`` while the daemon runs."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.snapshot: dict[str, Any] = {}
        self.latest: Callable[[], dict[str, Any]] | None = None
        """Fields of the moment (the latest tick's), computed only when someone asks: not on every tick."""
        self.on_request: Callable[[str], dict[str, Any]] | None = None
        """Takes a request (follow, release) and says what became of it; None: requests are refused."""
        self._server: asyncio.AbstractServer | None = None
        self._inode: int | None = None  # the socket this server bound, removed on stop only if still there

    async def start(self) -> None:
        """Bind the socket, replacing only a socket that a killed daemon left behind: anything else at the
        path (a file, a folder, a link, a socket another daemon answers on) is refused, never removed."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._clear_stale()
            self._server = await asyncio.start_unix_server(self._answer, path=str(self.path))
            os.chmod(self.path, SOCKET_MODE)
            self._inode = os.lstat(self.path).st_ino
        except OSError as exc:
            raise ConfigError("configuration", "service.status_socket", f"cannot serve the status on {self.path}: {exc.strerror or exc}") from exc

    def _clear_stale(self) -> None:
        try:
            mode = os.lstat(self.path).st_mode
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(mode):
            what = "a folder" if stat.S_ISDIR(mode) else "a link" if stat.S_ISLNK(mode) else "a file"
            raise ConfigError("configuration", "service.status_socket", f"{self.path} is {what}, not a socket: pfd replaces only the socket a stopped daemon left there")
        if _answers(self.path):
            raise ConfigError("configuration", "service.status_socket", f"another pfd daemon serves its status on {self.path}")
        self.path.unlink()

    def update(self, **fields: Any) -> None:
        """Replace some fields of the snapshot (the state, when it changes)."""
        self.snapshot.update(fields)

    def current(self) -> dict[str, Any]:
        """The snapshot with the fields of the moment."""
        return {**self.snapshot, **(self.latest() if self.latest is not None else {})}

    async def _answer(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            request = await _request_line(reader)
            writer.write(json.dumps(self._reply(request), default=str).encode() + b"\n")
            await writer.drain()
        except (ConnectionError, OSError):
            pass  # the client went away: nothing to do
        finally:
            writer.close()

    def _reply(self, request: str) -> dict[str, Any]:
        if request in ("", "status"):
            return self.current()
        if request not in REQUESTS or self.on_request is None:
            return {"ok": False, "error": f"unknown request {request[:REQUEST_LIMIT]!r}: send follow, release or status"}
        return {"ok": True, "request": request, **self.on_request(request)}

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        with contextlib.suppress(FileNotFoundError):
            st = os.lstat(self.path)
            if self._inode is not None and st.st_ino == self._inode and stat.S_ISSOCK(st.st_mode):
                self.path.unlink()
        self._inode = None


def _answers(path: Path) -> bool:
    """Whether something accepts connections on the UNIX socket ``path`` (a live daemon, not a stale file)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.5)
        try:
            probe.connect(str(path))
        except OSError:
            return False
    return True


async def _request_line(reader: asyncio.StreamReader) -> str:
    """The client's request word, or "" when it sends none in time (then it wants the status)."""
    try:
        line = await asyncio.wait_for(reader.readline(), REQUEST_WAIT_S)
    except (asyncio.TimeoutError, ValueError):  # ValueError: a line over the stream's limit
        return ""
    return line[: REQUEST_LIMIT + 1].decode(errors="replace").strip()


def read_status(path: str | Path, timeout: float = 2.0, request: str = "") -> dict[str, Any]:
    """The running daemon's snapshot, or its answer to ``request`` (follow, release); StatusUnavailableError
    when none answers."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout)
    try:
        sock.connect(str(path))
        sock.sendall((request or "status").encode() + b"\n")
        data = b""
        while not data.endswith(b"\n") and len(data) < READ_LIMIT:
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    except FileNotFoundError:
        raise StatusUnavailableError(f"pfd is not running (no status socket at {path})") from None
    except (ConnectionRefusedError, TimeoutError) as exc:
        raise StatusUnavailableError(f"no pfd daemon answers on {path} ({exc.__class__.__name__})") from None
    except PermissionError:
        raise StatusUnavailableError(f"not allowed to read {path}: run as root or a member of the pfd group") from None
    except OSError as exc:  # a path longer than a UNIX socket's address, not a socket, ...
        raise StatusUnavailableError(f"cannot reach a daemon on {path}: {exc.strerror or exc}") from None
    finally:
        sock.close()
    try:
        answer = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        answer = None
    if not isinstance(answer, dict):
        raise StatusUnavailableError(f"{path}: the daemon's answer is not a status line")
    return answer


JournalReader = Callable[[list[str]], str]


def _journalctl(argv: list[str]) -> str:
    if shutil.which(argv[0]) is None:
        return ""
    done = subprocess.run(argv, capture_output=True, text=True, timeout=10, check=False)
    return done.stdout if done.returncode == 0 else ""


def state_from_journal(unit: str = "pfd.service", read: JournalReader = _journalctl) -> dict[str, Any] | None:
    """The last state the service logged (its JSON log lines under systemd), or None without a journal or one."""
    text = read(["journalctl", "--unit", unit, "--output", "cat", "--lines", "2000", "--no-pager"])
    for line in reversed(text.splitlines()):
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict) and entry.get("event") == "state":
            return entry
    return None
