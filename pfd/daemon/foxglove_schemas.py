"""JSON Schemas of the messages in pfd's MCAP recordings.

Foxglove recognises a channel by its schema name (``foxglove.LaserScan``, ...) and reads JSON messages
natively; the field names and types below follow Foxglove's published message schemas. Foxglove's schemas
leave extra properties allowed, so pfd adds the few fields it needs to rebuild its own readings exactly
(the loop time ``t``, sequence numbers, ...) and declares them here. ``pfd.*`` schemas are pfd's own.
A schema lists what pfd writes; optional Foxglove fields that pfd never sets are left out.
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
    """An object schema requiring every property except ``optional`` ones."""
    schema: Schema = {"type": "object"}
    if title:
        schema["title"] = title
    if description:
        schema["description"] = description
    schema["properties"] = properties
    schema["required"] = [name for name in properties if name not in optional]
    return schema


def _nullable(schema: Schema) -> Schema:
    """``schema`` or null (pfd writes null for a reading it did not have)."""
    return {"anyOf": [schema, {"type": "null"}]}


def _array(items: Schema, length: int | None = None) -> Schema:
    schema: Schema = {"type": "array", "items": items}
    if length is not None:
        schema["minItems"] = schema["maxItems"] = length
    return schema


def _enum(title: str, values: dict[str, int]) -> Schema:
    """An integer enumeration as Foxglove writes them: one constant per named value."""
    return {"title": title, "oneOf": [{"title": name, "const": value} for name, value in values.items()]}


XY = _array(NUMBER, 2)
XY_OR_NULL = _nullable(XY)

TIME = _obj(
    {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "Seconds and nanoseconds since the Unix epoch",
    title="time",
)
DURATION = _obj({"sec": INTEGER, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, title="duration")
VECTOR3 = _obj({"x": NUMBER, "y": NUMBER, "z": NUMBER}, title="foxglove.Vector3")
POINT3 = _obj({"x": NUMBER, "y": NUMBER, "z": NUMBER}, title="foxglove.Point3")
QUATERNION = _obj({"x": NUMBER, "y": NUMBER, "z": NUMBER, "w": NUMBER}, title="foxglove.Quaternion")
POSE = _obj({"position": VECTOR3, "orientation": QUATERNION}, title="foxglove.Pose")
COLOR = _obj({"r": NUMBER, "g": NUMBER, "b": NUMBER, "a": NUMBER}, "RGBA, each between 0 and 1", title="foxglove.Color")
KEY_VALUE = _obj({"key": STRING, "value": STRING}, title="foxglove.KeyValuePair")

LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
"""Foxglove's log levels (0 is UNKNOWN, which pfd never writes)."""

LINE_STRIP = 0
DELETE_MATCHING_ID = 0


LASER_SCAN = _obj(
    {
        "timestamp": TIME,
        "frame_id": STRING,
        "pose": POSE,
        "start_angle": NUMBER,
        "end_angle": NUMBER,
        "ranges": _array(NUMBER_OR_NULL),
        "intensities": _array(NUMBER),
        "t": NUMBER,
        "sequence": INTEGER,
        "range_max": NUMBER,
        "fault": STRING,
        "angles_uniform": BOOLEAN,
        "angles": _array(NUMBER),
    },
    "A planar scan. Foxglove's fields, plus pfd's: the loop time t, the scanner's sequence number, range_max, "
    "its fault text, and the beam angles: equally spaced from start_angle to end_angle when angles_uniform, "
    "else those of the last scan message that listed them. A null range is a beam with no return.",
    title="foxglove.LaserScan",
    optional=("angles",),
)

RAW_IMAGE = _obj(
    {
        "timestamp": TIME,
        "frame_id": STRING,
        "width": {"type": "integer", "minimum": 0},
        "height": {"type": "integer", "minimum": 0},
        "encoding": STRING,
        "step": {"type": "integer", "minimum": 0},
        "data": {"type": "string", "contentEncoding": "base64"},
        "t": NUMBER,
        "sequence": INTEGER,
        "stride": {"type": "integer", "minimum": 1},
    },
    "A depth image (32FC1: metres as little-endian float32, row-major, NaN where invalid), plus pfd's loop "
    "time t, the frame's sequence number and the stride at which the camera's image was subsampled.",
    title="foxglove.RawImage",
)

CAMERA_CALIBRATION = _obj(
    {
        "timestamp": TIME,
        "frame_id": STRING,
        "width": {"type": "integer", "minimum": 0},
        "height": {"type": "integer", "minimum": 0},
        "distortion_model": STRING,
        "D": _array(NUMBER),
        "K": _array(NUMBER, 9),
        "R": _array(NUMBER, 9),
        "P": _array(NUMBER, 12),
    },
    "Pinhole intrinsics of the recorded depth images: K and P row-major, R the identity.",
    title="foxglove.CameraCalibration",
)

FRAME_TRANSFORM = _obj(
    {"timestamp": TIME, "parent_frame_id": STRING, "child_frame_id": STRING, "translation": VECTOR3, "rotation": QUATERNION},
    "Pose of the child frame in the parent frame",
    title="foxglove.FrameTransform",
)
FRAME_TRANSFORMS = _obj({"transforms": _array(FRAME_TRANSFORM)}, "Transforms between frames", title="foxglove.FrameTransforms")

CYLINDER = _obj(
    {"pose": POSE, "size": VECTOR3, "bottom_scale": NUMBER, "top_scale": NUMBER, "color": COLOR},
    "A cylinder with its flat faces normal to z",
    title="foxglove.CylinderPrimitive",
)
LINE = _obj(
    {
        "type": _enum("foxglove.LineType", {"LINE_STRIP": 0, "LINE_LOOP": 1, "LINE_LIST": 2}),
        "pose": POSE,
        "thickness": NUMBER,
        "scale_invariant": BOOLEAN,
        "points": _array(POINT3),
        "color": COLOR,
        "colors": _array(COLOR),
        "indices": _array({"type": "integer", "minimum": 0}),
    },
    "Points joined by lines",
    title="foxglove.LinePrimitive",
)
SCENE_ENTITY = _obj(
    {
        "timestamp": TIME,
        "frame_id": STRING,
        "id": STRING,
        "lifetime": DURATION,
        "frame_locked": BOOLEAN,
        "metadata": _array(KEY_VALUE),
        "cylinders": _array(CYLINDER),
        "lines": _array(LINE),
    },
    "A visual element; it replaces an earlier entity with the same id",
    title="foxglove.SceneEntity",
)
SCENE_ENTITY_DELETION = _obj(
    {"timestamp": TIME, "type": _enum("foxglove.SceneEntityDeletionType", {"MATCHING_ID": 0, "ALL": 1}), "id": STRING},
    "Removes earlier entities",
    title="foxglove.SceneEntityDeletion",
)
SCENE_UPDATE = _obj(
    {"deletions": _array(SCENE_ENTITY_DELETION), "entities": _array(SCENE_ENTITY)},
    "The person being followed and the follower's path",
    title="foxglove.SceneUpdate",
)

LOG = _obj(
    {
        "timestamp": TIME,
        "level": _enum("foxglove.LogLevel", {name.upper(): value for name, value in LOG_LEVELS.items()}),
        "message": STRING,
        "name": STRING,
        "file": STRING,
        "line": {"type": "integer", "minimum": 0},
        "t": NUMBER,
        "fields": {"type": "object"},
    },
    "A daemon event (state change, fault, recovery), plus pfd's loop time t and the event's fields.",
    title="foxglove.Log",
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
    },
    "A depth frame the loop saw for the first time: its identity, and the people the detector found in it "
    "(ground x, y in the frame's Fk; null when the pipeline did not process the frame), with each one's "
    "height and shoulder width (m; null where not measured) in bodies.",
    title="pfd.Detections",
    optional=("bodies",),
)

TRUTH = _obj(
    {"timestamp": TIME, "t": NUMBER, "robot": POSE_2D, "person": XY_OR_NULL},
    "Ground truth of a simulated run: the robot's true pose and the person's position in the world.",
    title="pfd.Truth",
)

SCHEMAS: dict[str, Schema] = {
    schema["title"]: schema
    for schema in (LASER_SCAN, RAW_IMAGE, CAMERA_CALIBRATION, FRAME_TRANSFORMS, SCENE_UPDATE, LOG, TICK, DETECTIONS, TRUTH)
}
"""Every schema a recording uses, by name."""


def schema_bytes(name: str) -> bytes:
    """A schema as stored in the MCAP Schema record (``encoding="jsonschema"``)."""
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()
