"""The live view: the telemetry's messages served to Foxglove over a WebSocket while the daemon runs.

The same messages as the recording (the scan, the transforms, the person and the path, the depth images,
the events), published by the telemetry's writer thread as it makes them, so the loop pays nothing more
for the view. The server binds to 127.0.0.1 by default: the robot's state is not for the whole network;
open it from another computer through an SSH tunnel (``ssh -L 8765:localhost:8765 robot``). It needs the
optional foxglove-sdk (``pip install "pfd[viz]"``).
"""

from __future__ import annotations

from typing import Any

from pfd.config import PfdConfig
from pfd.daemon.foxglove_schemas import schema_bytes
from pfd.daemon.telemetry_messages import CHANNELS, Message
from pfd.errors import ConfigError
from pfd.log import get_logger

log = get_logger("live_view")


def _sdk() -> Any:
    try:
        import foxglove
    except ImportError:
        raise ConfigError(
            "configuration", "telemetry.live", 'the live view needs the foxglove-sdk package: pip install "pfd[viz]"'
        ) from None
    return foxglove


class LiveView:
    """A Foxglove WebSocket server with one channel per telemetry topic (its own context: nothing else's)."""

    def __init__(self, cfg: PfdConfig) -> None:
        foxglove = _sdk()
        tel = cfg.telemetry
        self._foxglove = foxglove
        self.context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="pfd", host=tel.live_host, port=tel.live_port, context=self.context)
        except Exception as exc:  # the SDK's own error type: a port in use, an address not on this host
            raise ConfigError("configuration", "telemetry.live_port", f"cannot serve the live view on {tel.live_host}:{tel.live_port} ({exc})") from None
        self._channels: dict[str, Any] = {}
        self.port = int(self._server.port)
        log.info("live view", url=f"ws://{tel.live_host}:{self.port}", note="open it in Foxglove: Open connection, Foxglove WebSocket")
        if tel.live_allow_remote:
            log.warning(
                "live view reachable from other computers, without authentication, with depth images of people",
                host=tel.live_host, port=self.port, key="telemetry.live_allow_remote",
            )  # fmt: skip

    def _channel(self, topic: str) -> Any:
        channel = self._channels.get(topic)
        if channel is None:
            name = CHANNELS[topic]
            schema = self._foxglove.Schema(name=name, encoding="jsonschema", data=schema_bytes(name))
            channel = self._foxglove.Channel(topic, schema=schema, message_encoding="json", context=self.context)
            self._channels[topic] = channel
        return channel

    def publish(self, messages: list[Message]) -> None:
        """Send messages (topic, log time in ns, JSON) to whoever is watching (from the writer thread)."""
        for topic, ns, data in messages:
            self._channel(topic).log(data, log_time=ns)

    def close(self) -> None:
        self._server.stop()
