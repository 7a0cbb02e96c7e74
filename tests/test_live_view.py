"""The live view: the telemetry's messages on a Foxglove WebSocket server bound to this computer."""

import socket

import pytest
from mcap.reader import make_reader

from pfd.config import with_overrides
from pfd.daemon.live_view import LiveView
from pfd.daemon.loop import ControlLoop
from pfd.daemon.telemetry import open_telemetry
from pfd.errors import ConfigError
from pfd.evaluation.trials import build_bench
from pfd.pipeline import FollowPipeline

import foxglove


def test_the_live_view_serves_what_the_telemetry_makes_without_writing_a_file(cfg, short_course, tmp_path):
    cfg = with_overrides(cfg, telemetry={"live": True, "live_port": 0, "directory": str(tmp_path / "unused")})
    bench, devices = build_bench(short_course, cfg, 0)
    loop = ControlLoop(devices, FollowPipeline(cfg), cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    telemetry = open_telemetry(cfg)
    live = telemetry.live
    assert isinstance(live, LiveView)
    with socket.create_connection(("127.0.0.1", live.port), timeout=2.0):
        pass  # listening, on this computer
    seen = tmp_path / "seen.mcap"
    watcher = foxglove.open_mcap(seen, context=live.context)  # a second sink of the same channels
    for k in range(90):  # the person engages (stands still 2 s) and the scene shows them
        out = loop.tick(k / cfg.loop.rate_hz)
        telemetry.write_tick(loop.last_inputs, out)
    telemetry.close()
    watcher.close()
    assert telemetry.files == [] and not (tmp_path / "unused").exists()  # the view alone writes nothing
    with open(seen, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        schemas = {s.id: s for s in summary.schemas.values()}
        counts = {topics_id.topic: summary.statistics.channel_message_counts[cid] for cid, topics_id in summary.channels.items()}
    assert {"/pfd/tick", "/pfd/scan", "/tf", "/pfd/scene"} <= set(topics)
    assert counts["/pfd/tick"] == 90
    scan = topics["/pfd/scan"]
    assert scan.message_encoding == "protobuf" and schemas[scan.schema_id].name == "foxglove.LaserScan"
    assert schemas[scan.schema_id].encoding == "protobuf"
    assert topics["/pfd/tick"].message_encoding == "json" and schemas[topics["/pfd/tick"].schema_id].encoding == "jsonschema"


def test_a_port_in_use_is_refused_clearly(cfg):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=f"telemetry.live_port: cannot serve the live view on 127.0.0.1:{port}"):
            LiveView(with_overrides(cfg, telemetry={"live_port": port}), foxglove.Context())
