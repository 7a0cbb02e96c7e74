"""Real depth captures on disk, as depth frames: what the detector is run and scored on off the robot.

A capture path is any of:

- a PCD file: an organised cloud whose z is the depth image (OpenNI's intrinsics unless others are given);
- a 16-bit greyscale PNG of depth in millimetres, 0 = no depth (the usual storage of depth images); a PNG
  carries no intrinsics, so they are given (``--intrinsics FILE.json``) or come from a manifest;
- a folder of ``.npy`` frames in metres with ``intrinsics.json``, or of ``.pcd`` files: the replay camera's
  format, read by :func:`pfd.formats.depth_files.replay_files`;
- a ``frames.json`` manifest (or a folder holding one): per frame a depth file, its intrinsics, an
  estimate of the camera's height and tilt, and optionally the people in view (ground truth).

Listing a path checks everything that can be checked without decoding (files exist, a manifest's keys
and values), so a bad input is refused before any frame is used; :meth:`Capture.frame` then decodes
one frame at a time, so a long recording is never held in memory. Every unusable input is a
:class:`~pfd.errors.DataFormatError` naming the file (and a manifest's frame and key) and the reason.
Pure file reading: nothing here knows about the detector.
"""

from __future__ import annotations

import io
import math
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from pfd.core.readings import KINECT_V1_REGISTERED, KINECT_V2_DEPTH, CameraIntrinsics, DepthFrame
from pfd.formats.depth_files import (
    depth_to_metres,
    intrinsics_from_json,
    json_number,
    read_intrinsics,
    read_json_file,
    read_npy_depth,
    replay_files,
)
from pfd.errors import ConfigError, DataFormatError
from pfd.formats.files import png_chunk_problem, read_file_bytes
from pfd.formats.pcd import depth_frame_from_pcd, read_pcd
from pfd.log import get_logger

log = get_logger("captures")

MANIFEST_NAME = "frames.json"
"""The manifest a folder may hold; any other ``.json`` path is read as a manifest too."""

FRAME_SUFFIXES = (".pcd", ".png", ".npy")
"""The files that hold one frame each."""

MAX_TILT_DEG = 90.0
"""A camera tilted this far (or further) looks straight down or upside down: it has no forward view of the floor."""

MAX_PNG_BYTES = 64 << 20
"""The largest depth PNG read: a 16-bit 1920 x 1080 image stored raw is 4 MiB."""

PNG_DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I")
"""Pillow's modes for a 16-bit greyscale PNG (older Pillows decode it as 32-bit "I")."""

_FRAME_KEYS = {"name", "depth", "mask", "intrinsics", "camera_height_m", "tilt_down_deg", "people", "note"}
_PERSON_KEYS = {"x_m", "y_m", "top_m", "mask_label"}


@dataclass(frozen=True)
class Calibration:
    """A capture's camera: its pinhole intrinsics and the size of one stored depth step in a PNG (m)."""

    intrinsics: CameraIntrinsics
    depth_unit: float = 0.001


@dataclass(frozen=True)
class TruePerson:
    """A person in a capture's ground truth: ``x`` forward, ``y`` left on the floor below the camera (m,
    REP-103); ``top`` the top of the head above the floor; ``mask_label`` their label in the capture's mask."""

    x: float
    y: float
    top: float | None = None
    mask_label: int | None = None


@dataclass(frozen=True)
class Capture:
    """One depth frame on disk and what its source says about it; :meth:`frame` decodes it.

    ``calibration`` None means the file's own (a PCD: OpenNI's intrinsics). ``camera_height`` (m) and
    ``tilt`` (rad, positive looking down) are the source's estimate of the mount, None when it gives
    none. ``people`` is the ground truth, None when there is none (an empty tuple: nobody in view).
    """

    name: str
    path: Path
    calibration: Calibration | None = None
    camera_height: float | None = None
    tilt: float | None = None
    people: tuple[TruePerson, ...] | None = None
    sequence: int = 0

    def frame(self) -> DepthFrame:
        """The depth image in metres (NaN where there is no depth), with its intrinsics."""
        suffix = self.path.suffix.lower()
        if suffix == ".png":
            if self.calibration is None:
                raise DataFormatError(_no_intrinsics(self.path))
            frame = read_depth_png(self.path, self.calibration)
        elif suffix == ".npy":
            intrinsics = self._intrinsics()
            frame = DepthFrame(0.0, read_npy_depth(self.path, intrinsics), intrinsics, source="npy")
        elif suffix == ".pcd":
            frame = _read_pcd_frame(self.path, self._intrinsics())
        else:
            raise DataFormatError(_unknown_kind(self.path))
        return replace(frame, sequence=self.sequence)

    def _intrinsics(self) -> CameraIntrinsics:
        return KINECT_V1_REGISTERED if self.calibration is None else self.calibration.intrinsics


def list_captures(path: str | Path, calibration: Calibration | None = None) -> list[Capture]:
    """The captures at ``path``, checked but not decoded; ``calibration`` (from ``--intrinsics``) replaces
    every frame's own intrinsics."""
    p = Path(path).expanduser()
    if p.is_dir():
        if (p / MANIFEST_NAME).is_file():
            return read_manifest(p / MANIFEST_NAME, calibration)
        return _folder(p, calibration)
    if not p.is_file():
        raise DataFormatError(f"{p}: not a file or folder of captures" if p.exists() else f"{p}: no such file or folder")
    suffix = p.suffix.lower()
    if suffix == ".json":
        return read_manifest(p, calibration)
    if suffix not in FRAME_SUFFIXES:
        raise DataFormatError(_unknown_kind(p))
    if suffix == ".png" and calibration is None:
        raise DataFormatError(_no_intrinsics(p))
    if suffix == ".npy" and calibration is None:  # as in a replay folder: its intrinsics.json, else the Kinect v2's
        calibration = Calibration(read_intrinsics(p.parent / "intrinsics.json") or KINECT_V2_DEPTH)
    return [Capture(str(path), p, calibration)]


def read_captures(path: str | Path, calibration: Calibration | None = None) -> Iterator[tuple[Capture, DepthFrame]]:
    """Every capture at ``path`` with its decoded frame, one at a time."""
    for capture in list_captures(path, calibration):
        yield capture, capture.frame()


def read_calibration(path: str | Path) -> Calibration:
    """An intrinsics JSON file: the keys of a manifest frame's ``intrinsics`` object."""
    p = Path(path).expanduser()
    return calibration_from_json(read_json_file(p), str(p))


def calibration_from_json(data: object, source: str) -> Calibration:
    """width, height, fx, fy, cx, cy, optional pixel_offset (0) and depth_unit_m (0.001), checked; errors name ``source``."""
    intrinsics = intrinsics_from_json(data, source)
    assert isinstance(data, dict)  # intrinsics_from_json refuses anything else
    unit = json_number(data, "depth_unit_m", source, 0.001)
    if unit <= 0:
        raise DataFormatError(f"{source}: depth_unit_m: must be positive, not {data['depth_unit_m']!r}")
    return Calibration(intrinsics, unit)


def read_depth_png(path: str | Path, calibration: Calibration) -> DepthFrame:
    """A 16-bit greyscale depth PNG as a frame in metres: stored value x ``depth_unit``, 0 = no depth (NaN).

    An 8-bit or colour PNG is refused rather than scaled: its values are not depths in any unit.
    """
    p = Path(path)
    intr = calibration.intrinsics
    data = read_file_bytes(p, MAX_PNG_BYTES, "a depth PNG")
    problem = png_chunk_problem(data)
    if problem:
        raise DataFormatError(f"{p}: cannot read it as a PNG image ({problem})")
    try:
        with Image.open(io.BytesIO(data)) as image:
            kind, mode, size = image.format, image.mode, image.size
            if kind != "PNG":
                raise DataFormatError(f"{p}: a {kind} image, not a PNG")
            # The header's size is checked before a pixel is decoded: a small file may announce gigapixels.
            if size != (intr.width, intr.height):
                raise DataFormatError(f"{p}: the image is {size[0]}x{size[1]} but its intrinsics are for {intr.width}x{intr.height}")
            raw = np.asarray(image) if mode in PNG_DEPTH_MODES else None
    except (OSError, UnidentifiedImageError, ValueError, EOFError, zlib.error, struct.error, Image.DecompressionBombError, SyntaxError) as exc:
        # Pillow reports a broken PNG chunk as a SyntaxError, and a too-large one as a DecompressionBombError.
        raise DataFormatError(f"{p}: cannot read it as a PNG image ({exc})") from None
    if raw is None or (mode == "I" and raw.size and (int(raw.min()) < 0 or int(raw.max()) > 0xFFFF)):
        raise DataFormatError(f"{p}: a {_png_kind(mode)} PNG (mode {mode}); depth PNGs are 16-bit greyscale, one depth step per value")
    return DepthFrame(0.0, depth_to_metres(raw, calibration.depth_unit), intr, source="png")


def read_manifest(path: str | Path, calibration: Calibration | None = None) -> list[Capture]:
    """The frames of a manifest (the format of tests/data/real/frames.json), every key checked and every
    depth file found; relative paths are from the manifest's folder."""
    p = Path(path).expanduser()
    data = read_json_file(p)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise DataFormatError(f"{p}: frames: a manifest is one object with a list of frames under \"frames\"")
    if not data["frames"]:
        raise DataFormatError(f"{p}: frames: the list is empty")
    return [_manifest_frame(p, i, entry, calibration) for i, entry in enumerate(data["frames"])]


def tilt_from_deg(value: float, source: str) -> float:
    """A tilt in degrees (positive looking down) as radians; ±90° or beyond is refused."""
    if not (math.isfinite(value) and abs(value) < MAX_TILT_DEG):
        raise DataFormatError(f"{source}: {value:g} deg is not a camera tilt: it must be between -{MAX_TILT_DEG:g} and +{MAX_TILT_DEG:g} deg, both excluded (positive looking down)")
    return math.radians(value)


def _manifest_frame(manifest: Path, index: int, entry: object, calibration: Calibration | None) -> Capture:
    where = f"{manifest}: frame {index}"
    if not isinstance(entry, dict):
        raise DataFormatError(f"{where}: must be an object")
    name = entry.get("name", None)
    if name is not None:
        if not isinstance(name, str) or not name:
            raise DataFormatError(f"{where}: name: must be a non-empty string")
        where = f"{manifest}: frame {index} ({name})"
    unknown = sorted(set(entry) - _FRAME_KEYS)
    if unknown:
        log.warning("manifest_keys_ignored", manifest=str(manifest), frame=name or index, keys=unknown)
    if not isinstance(entry.get("depth"), str):
        raise DataFormatError(f"{where}: depth: " + ("required key is missing" if "depth" not in entry else "must be a file name"))
    depth = manifest.parent / entry["depth"]
    if not depth.is_file():
        raise DataFormatError(f"{where}: depth: {depth} does not exist")
    if depth.suffix.lower() not in FRAME_SUFFIXES:
        raise DataFormatError(f"{where}: depth: {_unknown_kind(depth)}")
    if "intrinsics" not in entry:
        raise DataFormatError(f"{where}: intrinsics: required key is missing")
    own = calibration_from_json(entry["intrinsics"], f"{where}: intrinsics")
    height = None
    if "camera_height_m" in entry:
        height = json_number(entry, "camera_height_m", where)
        if height <= 0:
            raise DataFormatError(f"{where}: camera_height_m: must be positive, not {entry['camera_height_m']!r}")
    tilt = tilt_from_deg(json_number(entry, "tilt_down_deg", where), f"{where}: tilt_down_deg") if "tilt_down_deg" in entry else None
    people = None
    if "people" in entry:
        if not isinstance(entry["people"], list):
            raise DataFormatError(f"{where}: people: must be a list")
        people = tuple(_person(person, f"{where}: people[{k}]") for k, person in enumerate(entry["people"]))
    return Capture(name or depth.stem, depth, own if calibration is None else calibration, height, tilt, people, index)


def _person(data: object, where: str) -> TruePerson:
    if not isinstance(data, dict):
        raise DataFormatError(f"{where}: must be an object with x_m and y_m")
    unknown = sorted(set(data) - _PERSON_KEYS)
    if unknown:
        raise DataFormatError(f"{where}: unknown keys {', '.join(unknown)} (expected {', '.join(sorted(_PERSON_KEYS))})")
    top = json_number(data, "top_m", where) if "top_m" in data else None
    label = data.get("mask_label")
    if label is not None and (isinstance(label, bool) or not isinstance(label, int)):
        raise DataFormatError(f"{where}: mask_label: must be a whole number, not {label!r}")
    return TruePerson(json_number(data, "x_m", where), json_number(data, "y_m", where), top, label)


def _folder(path: Path, calibration: Calibration | None) -> list[Capture]:
    try:
        files, _, intrinsics = replay_files(str(path))
    except ConfigError as exc:  # worded for kinect.replay_path; here the folder is a command-line input
        raise DataFormatError(exc.reason if exc.source == "<config>" else str(exc)) from None
    if calibration is None and intrinsics is not None:
        calibration = Calibration(intrinsics)
    return [Capture(str(f), f, calibration, sequence=i) for i, f in enumerate(files)]


def _read_pcd_frame(path: Path, intrinsics: CameraIntrinsics) -> DepthFrame:
    cloud = read_pcd(path)
    try:
        return depth_frame_from_pcd(cloud, intrinsics)
    except DataFormatError as exc:
        raise DataFormatError(f"{path}: {exc}") from None


def _png_kind(mode: str) -> str:
    return {"1": "1-bit", "L": "8-bit greyscale", "LA": "8-bit greyscale with alpha", "P": "8-bit palette", "I": "32-bit"}.get(mode, "colour")


def _no_intrinsics(path: Path) -> str:
    return f"{path}: a PNG carries no intrinsics; give them with --intrinsics FILE.json or in a {MANIFEST_NAME} manifest"


def _unknown_kind(path: Path) -> str:
    return (
        f"{path}: not a capture pfd reads ({path.suffix or 'no extension'}): give a .pcd, a 16-bit depth .png, "
        f"a .npy frame, a folder of .npy or .pcd frames, or a {MANIFEST_NAME} manifest"
    )
