"""Telemetry messages: a control tick's readings and decisions in Foxglove's schemas, and pfd's own.

Where Foxglove has a schema (the scan, depth images and their calibration, transforms, the scene, the log),
messages are foxglove-sdk's typed messages, which the SDK encodes as protobuf with Foxglove's published
schemas, so Foxglove and any protobuf reader take them as they are. What no Foxglove schema holds (each tick,
the readings' identity and what a replay needs to rebuild them exactly, ground truth) goes on ``pfd.*``
channels as JSON declared by :mod:`pfd.formats.mcap_schemas`.

The encoder keeps what it last wrote (the scan, the frame, the beam angles, the person, the path) so that
each tick writes only what changed; :mod:`pfd.daemon.telemetry` runs it on its writer thread and logs the
messages to its channels, :mod:`pfd.formats.mcap_recording` reads them back.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable, Mapping
from typing import Any

import foxglove
import numpy as np
from foxglove import channels as fc
from foxglove import messages as fm

from pfd.config import PfdConfig
from pfd.core.readings import CameraIntrinsics, DepthFrame, LaserScan
from pfd.formats.mcap_schemas import schema_bytes
from pfd.formats.depth_files import depth_to_millimetres
from pfd.geometry import FloatArray, Pose2D
from pfd.pipeline import TickInputs, TickOutputs

METADATA_NAME = "pfd"
"""Name of the MCAP metadata record holding the version, configuration and run identity."""
FILE_PATTERN = "pfd-*.mcap"
"""How pfd names its recording files; a run's files sort in the order they were written."""

TOPIC_TICK = "/pfd/tick"
TOPIC_SCAN = "/pfd/scan"
TOPIC_SCAN_INFO = "/pfd/scan/info"
TOPIC_DETECTIONS = "/pfd/detections"
TOPIC_DEPTH = "/pfd/depth"
TOPIC_CALIBRATION = "/pfd/depth/calibration"
TOPIC_TF = "/tf"
TOPIC_SCENE = "/pfd/scene"
TOPIC_EVENTS = "/pfd/events"
TOPIC_EVENT_DETAIL = "/pfd/events/detail"
TOPIC_TRUTH = "/pfd/truth"

_TYPED_CHANNELS: dict[str, Any] = {
    TOPIC_SCAN: fc.LaserScanChannel,
    TOPIC_DEPTH: fc.RawImageChannel,
    TOPIC_CALIBRATION: fc.CameraCalibrationChannel,
    TOPIC_TF: fc.FrameTransformsChannel,
    TOPIC_SCENE: fc.SceneUpdateChannel,
    TOPIC_EVENTS: fc.LogChannel,
}
_JSON_CHANNELS = {
    TOPIC_TICK: "pfd.Tick",
    TOPIC_SCAN_INFO: "pfd.ScanInfo",
    TOPIC_DETECTIONS: "pfd.Detections",
    TOPIC_EVENT_DETAIL: "pfd.Event",
    TOPIC_TRUTH: "pfd.Truth",
}

PROTOBUF_SCHEMAS: dict[str, Any] = {
    TOPIC_SCAN: fm.LaserScan,
    TOPIC_DEPTH: fm.RawImage,
    TOPIC_CALIBRATION: fm.CameraCalibration,
    TOPIC_TF: fm.FrameTransforms,
    TOPIC_SCENE: fm.SceneUpdate,
    TOPIC_EVENTS: fm.Log,
}
"""The foxglove-sdk message class of each protobuf topic (its ``get_schema()`` is what the file holds)."""

CHANNELS: dict[str, str] = {**{topic: cls.get_schema().name for topic, cls in PROTOBUF_SCHEMAS.items()}, **_JSON_CHANNELS}
"""Schema name of each topic."""

ENCODINGS: dict[str, str] = {topic: "protobuf" if topic in PROTOBUF_SCHEMAS else "json" for topic in CHANNELS}
"""Message encoding of each topic."""

LOG_LEVELS: dict[str, Any] = {
    "debug": fm.LogLevel.Debug,
    "info": fm.LogLevel.Info,
    "warning": fm.LogLevel.Warning,
    "error": fm.LogLevel.Error,
    "fatal": fm.LogLevel.Fatal,
}
"""pfd's event levels and Foxglove's."""

IMAGE_SLACK_S = 1e-6
"""Frame times are sums of periods: allow this much rounding when deciding a depth image is due."""

PERSON_MOVE_M = 0.01
"""The person is drawn again once the estimate has moved this far (or was lost or found)."""

PERSON_HEIGHT_M = 1.7
PERSON_DIAMETER_M = 0.45
PATH_THICKNESS_M = 0.03
PERSON_COLOR = fm.Color(r=0.1, g=0.8, b=0.2, a=0.8)
LOST_PERSON_COLOR = fm.Color(r=1.0, g=0.55, b=0.0, a=0.6)
PATH_COLOR = fm.Color(r=0.2, g=0.5, b=1.0, a=1.0)

OPTICAL_ROTATION = fm.Quaternion(x=-0.5, y=0.5, z=-0.5, w=0.5)
"""kinect (x forward, z up) to kinect_optical (z forward, x right, y down), where images live."""

Message = tuple[str, int, Any]
"""(topic, log time in ns, message) of one message: a foxglove-sdk message on a protobuf topic, JSON bytes on a
``pfd.*`` one."""


def open_channels(context: Any) -> dict[str, Any]:
    """One foxglove-sdk channel per topic in ``context``: whatever sinks it has (files, the live view) get them all."""
    channels = {topic: make(topic, context=context) for topic, make in _TYPED_CHANNELS.items()}
    for topic, name in _JSON_CHANNELS.items():
        schema = foxglove.Schema(name=name, encoding="jsonschema", data=schema_bytes(name))
        channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json", context=context)
    return channels


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _stamp(ns: int) -> dict[str, int]:
    sec, nsec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _timestamp(ns: int) -> Any:
    sec, nsec = divmod(ns, 1_000_000_000)
    return fm.Timestamp(sec, nsec)


def _bodies(bodies: FloatArray | None, n: int) -> list[list[float | None]]:
    """Each person's height and shoulder width for the recording, null where not measured."""
    rows = np.full((n, 2), np.nan) if bodies is None else np.asarray(bodies, dtype=float).reshape(-1, 2)
    return [[_finite(h), _finite(w)] for h, w in rows]


def _finite(x: float) -> float | None:
    """JSON has no NaN or infinity: such values are written as null."""
    return float(x) if math.isfinite(x) else None


def _xy(p: Any) -> list[float] | None:
    return None if p is None else [float(p[0]), float(p[1])]


def _pose2d(p: Pose2D) -> dict[str, float]:
    return {"x": float(p.x), "y": float(p.y), "theta": float(p.theta)}


def _yaw(theta: float) -> Any:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def _pose3d(x: float, y: float, z: float, theta: float = 0.0) -> Any:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=_yaw(theta))


def _transform(ns: int, parent: str, child: str, xyz: tuple[float, float, float], rotation: Any) -> Any:
    translation = fm.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))
    return fm.FrameTransform(timestamp=_timestamp(ns), parent_frame_id=parent, child_frame_id=child, translation=translation, rotation=rotation)


def _ref(reading: LaserScan | DepthFrame | None) -> dict[str, Any] | None:
    return None if reading is None else {"sequence": int(reading.sequence), "t": float(reading.t)}


KEY_TICK_S = 1.0
"""At least this often (s of loop time) a tick repeats everything a reader needs to rebuild the ticks after
it (its scan with the beam angles, its frame's identity and detections, the calibration): a reader that
passes over a damaged chunk starts again at the next such tick, not at the next file."""


class Epoch:
    """Maps loop time to log time: the wall clock at the first message plus the loop time since."""

    def __init__(self, wall_clock: Callable[[], float]) -> None:
        self._wall_clock = wall_clock
        self._lock = threading.Lock()
        self._origin: tuple[float, int] | None = None

    def start(self, t: float) -> None:
        if self._origin is None:
            with self._lock:
                if self._origin is None:
                    self._origin = (float(t), round(self._wall_clock() * 1e9))

    def ns(self, t: float) -> int:
        assert self._origin is not None, "start() comes first"
        t0, wall0 = self._origin
        return max(0, wall0 + round((t - t0) * 1e9))


class Encoder:
    """Turns ticks into messages; runs on the writer thread and remembers what it already wrote."""

    def __init__(self, cfg: PfdConfig, ns: Callable[[float], int]) -> None:
        robot, tel = cfg.robot, cfg.telemetry
        self._ns = ns
        self._f0 = "map" if cfg.algorithm == "adaptive" else "odom"
        self._laser = (float(robot.laser_x), float(robot.laser_y), float(robot.laser_height))
        self._kinect = (*robot.kinect_fm, float(robot.camera_height))
        self._image_period = 1.0 / tel.depth_rate_hz if tel.depth_rate_hz > 0 else None
        self._stride = tel.depth_stride
        self.resend = True  # the next tick repeats its scan and frame: a new file, or ticks were lost
        self._last_full_t = -math.inf
        self._scan_key: tuple[int, float] | None = None
        self._angles: np.ndarray | None = None
        self._angles_uniform = True
        self._frame_key: tuple[int, float] | None = None
        self._detections = b""
        self._image: tuple[Any, CameraIntrinsics, float] | None = None
        self._last_image_t = -math.inf
        self._calibration: CameraIntrinsics | None = None
        self._person: tuple[float, float, bool] | None = None
        self._path_first = 0  # ids path-{first} .. path-{next - 1} draw the current path
        self._path_next = 0
        self._path_end: list[float] | None = None

    def tick(self, inp: TickInputs, out: TickOutputs) -> list[Message]:
        ns = self._ns(inp.t)
        full, self.resend = self.resend or inp.t - self._last_full_t >= KEY_TICK_S, False
        if full:
            self._last_full_t = inp.t
        if full:
            self._calibration = None
            self._person = None
        msgs: list[Message] = []
        scan = inp.scan
        if scan is not None and (full or self._scan_key != (scan.sequence, scan.t)):
            self._scan_key = (scan.sequence, scan.t)
            msgs += self._scan(scan, full, ns)
        if inp.frame is not None:
            msgs += self._frame(inp.frame, out, ns, full)
        msgs.append((TOPIC_TICK, ns, _dumps(self._tick(inp, out))))
        msgs.append((TOPIC_TF, ns, self._tf(inp, out, ns)))
        scene = self._scene(out, ns)
        if scene is not None:
            msgs.append((TOPIC_SCENE, ns, scene))
        return msgs

    # --- readings ---------------------------------------------------------------------------

    def _scan(self, scan: LaserScan, full: bool, ns: int) -> list[Message]:
        """The scan's pfd.ScanInfo, then the foxglove.LaserScan with its ranges (+inf where a beam had no return)."""
        angles = scan.angles
        n = len(angles)
        start, end = (float(angles[0]), float(angles[-1])) if n else (0.0, 0.0)
        changed = self._angles is None or (angles is not self._angles and not np.array_equal(angles, self._angles))
        if changed:
            self._angles = angles
            self._angles_uniform = bool(np.array_equal(np.linspace(start, end, n), angles))
        stamp = self._ns(scan.t)
        info: dict[str, Any] = {
            "timestamp": _stamp(stamp),
            "t": float(scan.t),
            "sequence": int(scan.sequence),
            "range_max": float(scan.range_max),
            "fault": scan.fault,
            "angles_uniform": self._angles_uniform,
        }
        if not self._angles_uniform and (changed or full):
            info["angles"] = angles.tolist()
        ranges = np.where(np.isfinite(scan.ranges), scan.ranges, math.inf).tolist()
        msg = fm.LaserScan(timestamp=_timestamp(stamp), frame_id="laser", pose=_pose3d(0.0, 0.0, 0.0), start_angle=start, end_angle=end, ranges=ranges)
        return [(TOPIC_SCAN_INFO, ns, _dumps(info)), (TOPIC_SCAN, ns, msg)]

    def _frame(self, frame: DepthFrame, out: TickOutputs, ns: int, full: bool) -> list[Message]:
        """The frame's identity and detections when it is new (or repeated), its image and calibration."""
        key = (frame.sequence, frame.t)
        if key != self._frame_key:
            self._frame_key = key
            self._image = self._depth_image(frame) if self._image_due(frame, out) else None
            self._detections = _dumps(self._frame_info(frame, out, self._image is not None))
        elif not full:
            return []
        msgs: list[Message] = [(TOPIC_DETECTIONS, ns, self._detections)]
        if self._image is not None:
            image, intrinsics, t = self._image
            msgs.append((TOPIC_DEPTH, ns, image))
            if intrinsics != self._calibration:
                self._calibration = intrinsics
                msgs.append((TOPIC_CALIBRATION, ns, self._calibration_msg(intrinsics, t)))
        return msgs

    def _frame_info(self, frame: DepthFrame, out: TickOutputs, imaged: bool) -> dict[str, Any]:
        k = frame.intrinsics
        people = out.detections_fk if out.frame_processed else None
        return {
            "timestamp": _stamp(self._ns(frame.t)),
            "t": float(frame.t),
            "sequence": int(frame.sequence),
            "source": frame.source,
            "decimation": int(frame.decimation),
            "intrinsics": {
                "width": int(k.width),
                "height": int(k.height),
                "fx": float(k.fx),
                "fy": float(k.fy),
                "cx": float(k.cx),
                "cy": float(k.cy),
                "pixel_offset": float(k.pixel_offset),
            },
            "processed": bool(out.frame_processed),
            "people": None if people is None else np.asarray(people, dtype=float).reshape(-1, 2).tolist(),
            "bodies": None if people is None else _bodies(out.bodies, len(people)),
            "image_stride": self._stride if imaged else None,
        }

    def _image_due(self, frame: DepthFrame, out: TickOutputs) -> bool:
        if self._image_period is None or not out.frame_processed:
            return False
        if frame.t - self._last_image_t < self._image_period - IMAGE_SLACK_S:
            return False
        self._last_image_t = frame.t
        return True

    def _depth_image(self, frame: DepthFrame) -> tuple[Any, CameraIntrinsics, float]:
        s = self._stride
        image = np.ascontiguousarray(depth_to_millimetres(frame.depth_m[::s, ::s]), dtype="<u2")
        height, width = image.shape
        msg = fm.RawImage(
            timestamp=_timestamp(self._ns(frame.t)),
            frame_id="kinect_optical",
            width=width,
            height=height,
            encoding="16UC1",
            step=2 * width,
            data=image.tobytes(),
        )
        return msg, frame.intrinsics.scaled(s), frame.t

    def _calibration_msg(self, k: CameraIntrinsics, t: float) -> Any:
        # pfd's pixel_offset shifts pixel centres; the pinhole matrix wants the principal point in index units.
        cx, cy = float(k.cx - k.pixel_offset), float(k.cy - k.pixel_offset)
        fx, fy = float(k.fx), float(k.fy)
        return fm.CameraCalibration(
            timestamp=_timestamp(self._ns(t)),
            frame_id="kinect_optical",
            width=int(k.width),
            height=int(k.height),
            distortion_model="plumb_bob",
            D=[0.0] * 5,
            K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        )

    # --- the tick ---------------------------------------------------------------------------

    def _tick(self, inp: TickInputs, out: TickOutputs) -> dict[str, Any]:
        o, p, b = inp.odometry, inp.pan, inp.base
        return {
            "t": float(inp.t),
            "odometry": None
            if o is None
            else {"t": float(o.t), **_pose2d(o.pose), "v": float(o.v), "omega": float(o.omega)},
            "pan": None if p is None else {"t": float(p.t), "angle": float(p.angle), "rate": float(p.rate), "homed": bool(p.homed)},
            "base": None
            if b is None
            else {
                "t": float(b.t),
                "enabled": bool(b.enabled),
                "estop": bool(b.estop),
                "battery_v": _finite(b.battery_v),
                "error": b.error,
            },
            "scan": _ref(inp.scan),
            "frame": _ref(inp.frame),
            "out": self._outputs(out),
            "request": inp.request,
        }

    @staticmethod
    def _outputs(out: TickOutputs) -> dict[str, Any]:
        track, loc = out.track, out.localization
        return {
            "v": float(out.v),
            "omega": float(out.omega),
            "pan_rate": float(out.pan_rate),
            "mode": out.mode,
            "stop_reason": out.stop_reason,
            "safety_scale": float(out.safety_scale),
            "gap": None if out.gap is None else float(out.gap),
            "n_detections": int(out.n_detections),
            "engagement": out.engagement,
            "frame_processed": bool(out.frame_processed),
            "replanned": bool(out.replanned),
            "person_f0": _xy(out.person_f0),
            "pose": None if out.pose is None else _pose2d(out.pose),
            "track": None
            if track is None
            else {
                "t": float(track.t),
                "track_id": int(track.track_id),
                "lost": bool(track.lost),
                "loss_events": int(track.loss_events),
                "measured": bool(track.measured),
                "position": _xy(track.position),
                "velocity": _xy(track.velocity),
                "time_since_update": _finite(track.time_since_update),
            },
            "localization": None
            if loc is None
            else {
                "t": _finite(loc.t),
                **_pose2d(loc.pose),
                "healthy": bool(loc.healthy),
                "reason": loc.reason,
                "effective_sample_size": _finite(loc.effective_sample_size),
            },
            "new_path": np.asarray(out.new_path, dtype=float).reshape(-1, 2).tolist(),
        }

    def _tf(self, inp: TickInputs, out: TickOutputs, ns: int) -> Any:
        """F0 -> base_link at the odometry's time, base_link -> laser and -> kinect (turned by the pan), kinect -> optical."""
        transforms = []
        if out.pose is not None and inp.odometry is not None:  # out.pose: on the map in adaptive mode
            pose = out.pose
            transforms.append(_transform(self._ns(inp.odometry.t), self._f0, "base_link", (pose.x, pose.y, 0.0), _yaw(pose.theta)))
        transforms.append(_transform(ns, "base_link", "laser", self._laser, _yaw(0.0)))
        if inp.pan is not None:
            transforms.append(_transform(self._ns(inp.pan.t), "base_link", "kinect", self._kinect, _yaw(inp.pan.angle)))
        transforms.append(_transform(ns, "kinect", "kinect_optical", (0.0, 0.0, 0.0), OPTICAL_ROTATION))
        return fm.FrameTransforms(transforms=transforms)

    # --- the scene --------------------------------------------------------------------------

    def _scene(self, out: TickOutputs, ns: int) -> Any:
        """The person's cylinder when it moved, and the path's new stretch; None when nothing changed."""
        entities: list[Any] = []
        deletions: list[Any] = []
        person = _xy(out.person_f0)
        lost = out.track is None or out.track.lost
        if person is None:
            if self._person is not None:
                deletions.append(self._deletion(ns, "person"))
                self._person = None
        elif self._person is None or lost != self._person[2] or math.dist(person, self._person[:2]) >= PERSON_MOVE_M:
            self._person = (person[0], person[1], lost)
            track_id = out.track.track_id if out.track is not None else 0
            entities.append(self._person_entity(ns, person, lost, track_id))
        new_path = np.asarray(out.new_path, dtype=float).reshape(-1, 2)
        if len(new_path):
            if out.replanned:  # a new plan replaces the whole path (under a new id: Foxglove applies deletions last)
                deletions += [self._deletion(ns, f"path-{k}") for k in range(self._path_first, self._path_next)]
                self._path_first, self._path_end = self._path_next, None
            points = ([self._path_end] if self._path_end is not None else []) + new_path.tolist()
            entities.append(self._path_entity(ns, f"path-{self._path_next}", points))
            self._path_next += 1
            self._path_end = points[-1]
        if not entities and not deletions:
            return None
        return fm.SceneUpdate(deletions=deletions, entities=entities)

    @staticmethod
    def _deletion(ns: int, entity_id: str) -> Any:
        return fm.SceneEntityDeletion(timestamp=_timestamp(ns), type=fm.SceneEntityDeletionType.MatchingId, id=entity_id)

    def _entity(self, ns: int, entity_id: str, **primitives: Any) -> Any:
        return fm.SceneEntity(timestamp=_timestamp(ns), frame_id=self._f0, id=entity_id, lifetime=fm.Duration(0, 0), frame_locked=False, **primitives)

    def _person_entity(self, ns: int, xy: list[float], lost: bool, track_id: int) -> Any:
        cylinder = fm.CylinderPrimitive(
            pose=_pose3d(xy[0], xy[1], PERSON_HEIGHT_M / 2.0),
            size=fm.Vector3(x=PERSON_DIAMETER_M, y=PERSON_DIAMETER_M, z=PERSON_HEIGHT_M),
            bottom_scale=1.0,
            top_scale=1.0,
            color=LOST_PERSON_COLOR if lost else PERSON_COLOR,
        )
        metadata = [fm.KeyValuePair(key="track_id", value=str(track_id)), fm.KeyValuePair(key="lost", value=str(lost).lower())]
        return self._entity(ns, "person", metadata=metadata, cylinders=[cylinder])

    def _path_entity(self, ns: int, entity_id: str, points: list[list[float]]) -> Any:
        line = fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip,
            pose=_pose3d(0.0, 0.0, 0.0),
            thickness=PATH_THICKNESS_M,
            scale_invariant=False,
            points=[fm.Point3(x=x, y=y, z=0.01) for x, y in points],
            color=PATH_COLOR,
        )
        return self._entity(ns, entity_id, lines=[line])


def event_messages(ns: int, t: float, level: str, message: str, fields: Mapping[str, Any]) -> list[Message]:
    """A daemon event: a ``foxglove.Log`` with the fields in its text, which is what Foxglove's log panel shows,
    and the ``pfd.Event`` with the fields as they are, for a reader."""
    text = " ".join([message, *(f"{k}={v}" for k, v in fields.items())])
    log = fm.Log(timestamp=_timestamp(ns), level=LOG_LEVELS[level], message=text, name="pfd")
    # Fields that JSON cannot hold as they are (paths, exceptions, NaN) are kept as their text.
    safe = {k: v if isinstance(v, (str, int, bool)) or (isinstance(v, float) and math.isfinite(v)) else str(v) for k, v in fields.items()}
    detail = {"timestamp": _stamp(ns), "t": float(t), "level": level, "message": text, "fields": safe}
    return [(TOPIC_EVENTS, ns, log), (TOPIC_EVENT_DETAIL, ns, _dumps(detail))]


def truth_message(ns: int, t: float, robot: Pose2D, person_xy: Any) -> bytes:
    """The ground truth of a simulated run at loop time ``t`` (``person_xy`` None: no person)."""
    return _dumps({"timestamp": _stamp(ns), "t": float(t), "robot": _pose2d(robot), "person": _xy(person_xy)})
