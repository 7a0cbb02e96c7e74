"""`pfd replay`: a recorded run re-run through the pipeline gives the recorded commands and, with the ground
truth of a simulated run, the trial's metrics."""

import json

import pytest

from pfd.cli import main
from pfd.config import with_overrides
from pfd.daemon.loop import ControlLoop
from pfd.daemon.telemetry import TelemetryWriter
from pfd.evaluation.replay import replay
from pfd.evaluation.trials import TrialRecorder, build_bench
from pfd.pipeline_setup import build_pipeline
from pfd.sim_drivers.course import load_course


def _record(course, cfg, directory, seconds):
    """A simulated run on the trial clock, recorded with its ground truth; its metrics as a trial reports them."""
    bench, devices = build_bench(course, cfg, 0)
    pipeline = build_pipeline(course, cfg, 0)
    recorder = TrialRecorder.for_pipeline(course, cfg, bench.world, 0, pipeline)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    devices.pan.home()
    with TelemetryWriter(cfg, directory, meta={"mode": "sim", "course": course.source.removeprefix("builtin:"), "seed": "0"}) as telemetry:
        for k in range(int(seconds * cfg.loop.rate_hz)):
            out = loop.tick(k / cfg.loop.rate_hz)
            telemetry.write_tick(loop.last_inputs, out)
            telemetry.write_truth(out.t, bench.world.robot_pose, bench.world.person_position)
            recorder.record_tick(out)
    return recorder.result()


@pytest.mark.parametrize("algorithm", ["path-following", "adaptive"])
def test_a_replay_gives_the_recorded_commands_and_the_trials_metrics(cfg, short_course, tmp_path, algorithm):
    course = short_course if algorithm == "path-following" else load_course("slalom")  # adaptive needs walls to localize on
    cfg = with_overrides(cfg, algorithm=algorithm, telemetry={"depth_rate_hz": 0.0})  # detections alone suffice
    trial = _record(course, cfg, tmp_path, 12.0)
    report = replay(tmp_path)
    assert report.ticks == int(12.0 * cfg.loop.rate_hz) and not report.truncated
    assert report.same_commands == report.ticks and report.max_difference == 0.0
    r = report.result
    assert r is not None
    assert (r.completion_ratio, r.length_ratio, r.path_error_mean_m) == pytest.approx(
        (trial.completion_ratio, trial.length_ratio, trial.path_error_mean_m), abs=1e-9
    )
    assert trial.length_ratio > 0.5  # the robot did follow


def test_a_replay_with_another_configuration_shows_where_the_commands_change(cfg, short_course, tmp_path):
    _record(short_course, cfg, tmp_path, 8.0)
    report = replay(tmp_path, with_overrides(cfg, follower={"follow_distance": 1.6}))
    assert report.ticks == 240
    assert report.same_commands < report.ticks and report.max_difference > 0.1  # 1.0 -> 1.6 m behind shows


def test_pfd_replay_prints_the_comparison_and_the_metrics(cfg, short_course, tmp_path, capsys):
    _record(short_course, cfg, tmp_path, 8.0)
    capsys.readouterr()  # the recording's own log lines
    assert main(["replay", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["same_commands"] == summary["ticks"] == 240
    assert 0.0 < summary["completion_ratio"] <= 1.0


def test_pfd_replay_refuses_a_file_that_is_not_a_recording(tmp_path, capsys):
    bogus = tmp_path / "notes.mcap"
    bogus.write_text("not a recording")
    assert main(["replay", str(bogus)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"pfd: error: {bogus}: not an MCAP recording")


def test_pfd_replay_refuses_a_course_other_than_the_recordings(cfg, short_course, tmp_path, capsys):
    """`--course slalom` on a recording of `short` once computed metrics against the wrong path, without a word."""
    _record(short_course, cfg, tmp_path, 2.0)
    capsys.readouterr()
    assert main(["replay", str(tmp_path), "--course", "slalom"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "recorded on the course 'short', not 'slalom'" in err
    assert main(["replay", str(tmp_path), "--course", "short"]) == 0  # the same course, named again: fine


def _rewritten(source, target, metadata=None, message=None, encoding=None):
    """``source`` written again with its pfd metadata replaced by ``metadata(old)``, each message's data
    by ``message(topic, data)`` and each channel's encoding by ``encoding(topic, old)``: a well-formed recording
    that says something pfd never wrote."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from pfd.formats.mcap_messages import METADATA_NAME

    with open(source, "rb") as f:
        reader = make_reader(f)
        meta = next(m for m in reader.iter_metadata() if m.name == METADATA_NAME).metadata
        entries = list(reader.iter_messages())
    with open(target, "wb") as out:
        w = Writer(out)
        w.start()
        w.add_metadata(METADATA_NAME, metadata(dict(meta)) if metadata else dict(meta))
        schemas, channels = {}, {}
        for schema, channel, msg in entries:
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                enc = encoding(channel.topic, channel.message_encoding) if encoding else channel.message_encoding
                channels[channel.id] = w.register_channel(channel.topic, enc, schemas[schema.id])
            data = message(channel.topic, msg.data) if message else msg.data
            w.add_message(channels[channel.id], msg.log_time, data, msg.publish_time)
        w.finish()
    return target


@pytest.mark.parametrize(
    ("metadata", "message", "says"),
    [
        (lambda m: {k: v for k, v in m.items() if k != "config"}, None, "holds no configuration"),
        (lambda m: {**m, "config": "[follower\nk0 = "}, None, "recorded configuration): invalid TOML"),
        (lambda m: {**m, "config": "[follower]\nk0 = -3\n"}, None, "follower.k0"),
        (lambda m: {**m, "seed": "seven"}, None, "seed 'seven' is not a number"),
        (None, lambda topic, data: b"{not json" if topic == "/pfd/tick" else data, "a /pfd/tick message that is not JSON"),
        (None, lambda topic, data: b"[1, 2]" if topic == "/pfd/scan/info" else data, "a /pfd/scan/info message that is not a JSON object"),
        (None, lambda topic, data: data.replace(b'"range_max":', b'"range_max":NaN,"w":') if topic == "/pfd/scan/info" else data, "pfd writes no NaN or Infinity"),
        (None, lambda topic, data: data.replace(b'"odometry"', b'"odometer"') if topic == "/pfd/tick" else data, "a /pfd/tick message pfd did not write (KeyError"),
        (None, lambda topic, data: data.replace(b'"fault":', b'"fault":"x",[') if topic == "/pfd/scan/info" else data, "not JSON"),
        (None, lambda topic, data: data.replace(b'"range_max":', b'"range_max":"far","x":') if topic == "/pfd/scan/info" else data, "a /pfd/scan/info message pfd did not write"),
        (None, lambda topic, data: data.replace(b'"pan_rate":', b'"pan_rate":"fast","y":') if topic == "/pfd/tick" else data, "a /pfd/tick message pfd did not write"),
        (None, lambda topic, data: data.replace(b'"x":', b'"x":"here","z":', 1) if topic == "/pfd/tick" else data, "a /pfd/tick message pfd did not write"),
        (None, lambda topic, data: data[:-3] if topic == "/pfd/scan" else data, "a /pfd/scan message that is not a foxglove.LaserScan"),
        (None, lambda topic, data: b"" if topic == "/pfd/scan/info" else data, "a /pfd/scan/info message that is not JSON"),
    ],
)
def test_a_well_formed_recording_that_pfd_did_not_write_is_one_line(cfg, short_course, tmp_path, capsys, metadata, message, says):
    """Corrupted metadata has no checksum, so its configuration text reaches the parser; well-formed records
    can still be wrong (a missing key, a mistyped field, a message that is not JSON): one line, exit 2."""
    (tmp_path / "run").mkdir()
    _record(short_course, cfg, tmp_path / "run", 1.0)
    (original,) = (tmp_path / "run").glob("*.mcap")
    bad = _rewritten(original, tmp_path / "bad.mcap", metadata, message)
    capsys.readouterr()
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err and str(bad) in err and "Traceback" not in err, err


def test_a_recording_with_json_scans_is_refused_in_one_line(cfg, short_course, tmp_path, capsys):
    """pfd once wrote its scans and images as JSON: this reader reads Foxglove's protobuf schemas, and says so."""
    (tmp_path / "run").mkdir()
    _record(short_course, cfg, tmp_path / "run", 1.0)
    (original,) = (tmp_path / "run").glob("*.mcap")
    old = _rewritten(original, tmp_path / "old.mcap", encoding=lambda topic, enc: "json" if topic == "/pfd/scan" else enc)
    capsys.readouterr()
    assert main(["replay", str(old)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "its /pfd/scan messages are json, not protobuf (foxglove.LaserScan)" in err, err
