"""`pfd status` against answers a daemon would never give: text that would drive the terminal, JSON that
is not a status, a socket path too long for a UNIX socket. One line each, nothing raw on the terminal."""

from __future__ import annotations

import socket
import threading
from pathlib import Path

import pytest

from pfd.cli import _status_lines, main
from pfd.daemon.status import StatusUnavailableError, read_status
from pfd.terminal_text import printable


def _answering(path: Path, answer: bytes) -> threading.Thread:
    """A socket at ``path`` that answers one client with ``answer``."""
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)

    def serve() -> None:
        with server:
            conn, _ = server.accept()
            with conn:
                conn.recv(64)
                conn.sendall(answer)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return thread


def test_escape_sequences_from_the_socket_do_not_reach_the_terminal(tmp_path, capsys):
    path = tmp_path / "s.sock"
    hostile = '{"state": "following\\u001b[2J\\u001b]0;owned\\u0007", "reason": "x\\r\\u009b31m", "mode": "\\u001b[5m", "engagement": {"state": "following", "how": "\\u001b[8m", "signature": {"frames": 3, "height_m": "tall", "shoulder_width_m": null}}}\n'
    thread = _answering(path, hostile.encode())
    assert main(["status", "--status-socket", str(path)]) == 0
    thread.join(2)
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out and "\r" not in out and "\x9b" not in out
    assert "following\\x1b[2J" in out and "mode: \\x1b[5m" in out


@pytest.mark.parametrize("answer", [b"[1, 2, 3]\n", b'"following"\n', b"\xff\xfe\n", b"null\n"])
def test_an_answer_that_is_not_a_status_is_one_line(tmp_path, answer):
    path = tmp_path / "s.sock"
    thread = _answering(path, answer)
    with pytest.raises(StatusUnavailableError, match="not a status line"):
        read_status(path)
    thread.join(2)


def test_a_socket_path_too_long_for_a_unix_socket_is_one_line(tmp_path, capsys):
    long_path = tmp_path / ("d" * 200) / "status.sock"
    with pytest.raises(StatusUnavailableError, match="cannot reach a daemon on"):
        read_status(long_path)


def test_printable_escapes_only_control_characters():
    assert printable("Größe 1.75 m → ok") == "Größe 1.75 m → ok"
    assert printable("a\x1b[31mb\nc\x00") == "a\\x1b[31mb\\nc\\x00"
    assert _status_lines({"state": "following", "ticks": 4}) == "pfd following\n  ticks: 4"
