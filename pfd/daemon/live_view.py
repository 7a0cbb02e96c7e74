"""The live view: the telemetry's messages served to Foxglove over a WebSocket while the daemon runs.

The server is a sink of the recording's foxglove-sdk context, beside the file: the writer thread logs each
message once and both get it, so the loop pays nothing more for the view. The server binds to 127.0.0.1 by
default: the robot's state is not for the whole network; open it from another computer through an SSH
tunnel (``ssh -L 8765:localhost:8765 robot``).
"""

from __future__ import annotations

from typing import Any

import foxglove

from pfd.config import PfdConfig
from pfd.errors import ConfigError
from pfd.log import get_logger

log = get_logger("live_view")


class LiveView:
    """A Foxglove WebSocket server on ``context`` (the recording's: it serves those channels and nothing else's)."""

    def __init__(self, cfg: PfdConfig, context: Any) -> None:
        tel = cfg.telemetry
        self.context = context
        try:
            self._server = foxglove.start_server(name="pfd", host=tel.live_host, port=tel.live_port, context=context)
        except Exception as exc:  # the SDK's own error type: a port in use, an address not on this host
            raise ConfigError("configuration", "telemetry.live_port", f"cannot serve the live view on {tel.live_host}:{tel.live_port} ({exc})") from None
        self.port = int(self._server.port)
        log.info("live view", url=f"ws://{tel.live_host}:{self.port}", note="open it in Foxglove: Open connection, Foxglove WebSocket")
        if tel.live_allow_remote:
            log.warning(
                "live view reachable from other computers, without authentication, with depth images of people",
                host=tel.live_host, port=self.port, key="telemetry.live_allow_remote",
            )  # fmt: skip

    def close(self) -> None:
        self._server.stop()
