"""JSON Schemas of pfd's own channels in its MCAP recordings.

What Foxglove has a schema for (the scan's ranges, depth images, transforms, the scene, the log) is written
in Foxglove's own protobuf schemas through foxglove-sdk (:mod:`pfd.formats.mcap_messages`). What no
Foxglove schema holds (each tick's inputs and outputs, the readings' identity and the fields a replay needs
to rebuild them exactly, ground truth) goes on ``pfd.*`` channels as JSON, declared by these schemas; every
property is listed and required unless marked optional, and nothing else is allowed.
"""

from __future__ import annotations

import json
from typing import Any

Schema = dict[str, Any]

NUMBER: Schema = {"type": "number"}
NUMBER_OR_NULL: Schema = {"type": ["number", "null"]}
INTEGER: Schema = {"type": "integer"}
STRING: Schema = {"type": "string"}
BOOLEAN: Schema = {"type": "boolean"}


def _obj(properties: dict[str, Schema], description: str = "", *, title: str = "", optional: tuple[str, ...] = ()) -> Schema:
    """An object schema requiring every property except ``optional`` ones, and no others."""
    schema: Schema = {"type": "object"}
    if title:
        schema["title"] = title
    if description:
        schema["description"] = description
    schema["properties"] = properties
    schema["required"] = [name for name in properties if name not in optional]
    schema["additionalProperties"] = False
    return schema


def _nullable(schema: Schema) -> Schema:
    """``schema`` or null (pfd writes null for a reading it did not have)."""
    return {"anyOf": [schema, {"type": "null"}]}


def _array(items: Schema, length: int | None = None) -> Schema:
    schema: Schema = {"type": "array", "items": items}
    if length is not None:
        schema["minItems"] = schema["maxItems"] = length
    return schema


XY = _array(NUMBER, 2)
XY_OR_NULL = _nullable(XY)

TIME = _obj(
    {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "Seconds and nanoseconds since the Unix epoch",
    title="time",
)
POSE_2D = _obj({"x": NUMBER, "y": NUMBER, "theta": NUMBER}, "A planar pose (m, m, rad)")
INTRINSICS = _obj(
    {
        "width": INTEGER,
        "height": INTEGER,
        "fx": NUMBER,
        "fy": NUMBER,
        "cx": NUMBER,
        "cy": NUMBER,
        "pixel_offset": NUMBER,
    },
    "pfd's CameraIntrinsics of the frame as the camera delivered it",
)
READING_REF = _nullable(_obj({"sequence": INTEGER, "t": NUMBER}, "The reading a tick saw, by sequence number and time"))

TICK = _obj(
    {
        "t": NUMBER,
        "odometry": _nullable(_obj({"t": NUMBER, "x": NUMBER, "y": NUMBER, "theta": NUMBER, "v": NUMBER, "omega": NUMBER})),
        "pan": _nullable(_obj({"t": NUMBER, "angle": NUMBER, "rate": NUMBER, "homed": BOOLEAN})),
        "base": _nullable(
            _obj(
                {"t": NUMBER, "enabled": BOOLEAN, "estop": BOOLEAN, "battery_v": NUMBER_OR_NULL, "error": STRING},
                "battery_v is null when the base does not report it",
            )
        ),
        "scan": READING_REF,
        "frame": READING_REF,
        "out": _obj(
            {
                "v": NUMBER,
                "omega": NUMBER,
                "pan_rate": NUMBER,
                "mode": STRING,
                "stop_reason": STRING,
                "safety_scale": NUMBER,
                "gap": NUMBER_OR_NULL,
                "n_detections": INTEGER,
                "frame_processed": BOOLEAN,
                "replanned": BOOLEAN,
                "person_f0": XY_OR_NULL,
                "pose": _nullable(POSE_2D),
                "track": _nullable(
                    _obj(
                        {
                            "t": NUMBER,
                            "track_id": INTEGER,
                            "lost": BOOLEAN,
                            "loss_events": INTEGER,
                            "measured": BOOLEAN,
                            "position": XY_OR_NULL,
                            "velocity": XY,
                            "time_since_update": NUMBER_OR_NULL,
                        },
                        "time_since_update is null before the first detection",
                    )
                ),
                "localization": _nullable(
                    _obj(
                        {
                            "t": NUMBER_OR_NULL,
                            "x": NUMBER,
                            "y": NUMBER,
                            "theta": NUMBER,
                            "healthy": BOOLEAN,
                            "reason": STRING,
                            "effective_sample_size": NUMBER_OR_NULL,
                        }
                    )
                ),
                "new_path": _array(XY),
                "engagement": STRING,
            },
            "What the tick decided; engagement: idle, following, searching or lost",
            optional=("engagement",),
        ),
        "request": STRING,
    },
    "One control tick: the readings it saw (scan and frame by reference), an operator's request delivered "
    "with it (follow, release; empty for none), and what it decided.",
    title="pfd.Tick",
    optional=("request",),
)

DETECTIONS = _obj(
    {
        "timestamp": TIME,
        "t": NUMBER,
        "sequence": INTEGER,
        "source": STRING,
        "decimation": INTEGER,
        "intrinsics": INTRINSICS,
        "processed": BOOLEAN,
        "people": _nullable(_array(XY)),
        "bodies": _nullable(_array(_array(NUMBER_OR_NULL, 2))),
        "image_stride": _nullable({"type": "integer", "minimum": 1}),
    },
    "A depth frame the loop saw for the first time: its identity, and the people the detector found in it "
    "(ground x, y in the frame's Fk; null when the pipeline did not process the frame), with each one's "
    "height and shoulder width (m; null where not measured) in bodies. image_stride: the frame's depth image "
    "follows on /pfd/depth (foxglove.RawImage, same timestamp), subsampled at that stride; null when none does.",
    title="pfd.Detections",
)

SCAN_INFO = _obj(
    {
        "timestamp": TIME,
        "t": NUMBER,
        "sequence": INTEGER,
        "range_max": NUMBER,
        "fault": STRING,
        "angles_uniform": BOOLEAN,
        "angles": _array(NUMBER),
    },
    "What a replay needs of the scan that follows on /pfd/scan (foxglove.LaserScan, same timestamp) beyond "
    "Foxglove's fields: the loop time t, the scanner's sequence number, range_max, its fault text, and the beam "
    "angles: equally spaced from start_angle to end_angle when angles_uniform, else those of the last "
    "pfd.ScanInfo that listed them.",
    title="pfd.ScanInfo",
    optional=("angles",),
)

EVENT = _obj(
    {
        "timestamp": TIME,
        "t": NUMBER,
        "level": {"enum": ["debug", "info", "warning", "error", "fatal"]},
        "message": STRING,
        "fields": {"type": "object", "additionalProperties": {"type": ["string", "integer", "number", "boolean"]}},
    },
    "A daemon event (state change, fault, recovery) as pfd logged it: the loop time t and the event's own "
    "fields, which the foxglove.Log on /pfd/events, for Foxglove's log panel, only has as text.",
    title="pfd.Event",
)

TRUTH = _obj(
    {"timestamp": TIME, "t": NUMBER, "robot": POSE_2D, "person": XY_OR_NULL},
    "Ground truth of a simulated run: the robot's true pose and the person's position in the world.",
    title="pfd.Truth",
)

SCHEMAS: dict[str, Schema] = {
    schema["title"]: schema
    for schema in (TICK, DETECTIONS, SCAN_INFO, EVENT, TRUTH)
}
"""pfd's own schemas, by name."""


def schema_bytes(name: str) -> bytes:
    """A schema as stored in the MCAP Schema record (``encoding="jsonschema"``)."""
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()
