"""Depth images on disk in pfd's own replay format, and the JSON that describes a camera.

A replay folder holds ``.npy`` frames (depth in metres) with an ``intrinsics.json``, or ``.pcd`` captures;
the camera's replay backend plays them and ``pfd detect`` scores the detector on them. Every unusable
input is one error naming the file and the key.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pfd.config import read_text_file
from pfd.core.readings import KINECT_V2_DEPTH, CameraIntrinsics
from pfd.errors import ConfigError, DataFormatError


def depth_to_metres(depth: NDArray[np.floating] | NDArray[np.integer], scale: float = 0.001) -> NDArray[np.float32]:
    """A new float32 image ``depth * scale`` (mm to m by default) with NaN where there is no data (<= 0, NaN, inf)."""
    metres = np.multiply(depth, np.float32(scale), dtype=np.float32)
    metres[~((metres > 0) & (metres < np.inf))] = np.nan
    return metres


def depth_to_millimetres(metres: NDArray[np.floating]) -> NDArray[np.uint16]:
    """A depth image in metres as 16-bit millimetres, 0 where there is no data: the 16UC1 depth images of
    ROS (REP 118) and Foxglove, at the Kinect's own resolution; depths beyond 65.535 m are clipped."""
    mm = np.where(np.isfinite(metres) & (metres > 0), np.round(np.asarray(metres, dtype=np.float64) * 1000.0), 0.0)
    return np.minimum(mm, np.iinfo(np.uint16).max).astype(np.uint16)


def replay_files(path: str) -> tuple[list[Path], str, CameraIntrinsics | None]:
    """The frames of a replay path: (files in name order, "pcd" or "npy", intrinsics from intrinsics.json if any).

    npy frames without intrinsics.json are taken as Kinect v2 depth; PCD intrinsics are left to the caller.
    """
    key = "kinect.replay_path"
    if not path:
        raise ConfigError("<config>", key, 'is empty; set it to a .pcd file or a folder of .pcd or .npy frames for kinect.backend = "replay"')
    p = Path(path).expanduser()
    if p.is_file():
        if p.suffix.lower() != ".pcd":
            raise ConfigError("<config>", key, f"{p} is a file but not a .pcd capture; give a folder for .npy frames")
        files, kind = [p], "pcd"
    elif p.is_dir():
        pcd, npy = sorted(p.glob("*.pcd")), sorted(p.glob("*.npy"))
        if pcd and npy:
            raise ConfigError("<config>", key, f"{p} mixes .pcd and .npy frames; keep one kind per folder")
        if not (pcd or npy):
            raise ConfigError("<config>", key, f"{p} holds no .pcd or .npy frames")
        files, kind = (pcd, "pcd") if pcd else (npy, "npy")
    else:
        raise ConfigError("<config>", key, f"{p} does not exist")
    intrinsics = read_intrinsics(files[0].parent / "intrinsics.json")
    return files, kind, intrinsics if intrinsics is not None or kind == "pcd" else KINECT_V2_DEPTH


def read_npy_depth(path: Path, intrinsics: CameraIntrinsics) -> NDArray[np.float32]:
    """One replayed .npy frame: depth in metres of the intrinsics' size, NaN where there is no data."""
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DataFormatError(f"{path}: not a readable .npy array ({exc})") from None
    shape = (intrinsics.height, intrinsics.width)
    if array.shape != shape or array.dtype.kind not in "fiu":
        raise DataFormatError(f"{path}: a {array.dtype} array of shape {array.shape}; expected {shape} depth in metres")
    return depth_to_metres(array, 1.0)


INTRINSICS_KEYS = ("width", "height", "fx", "fy", "cx", "cy")
"""The keys an intrinsics object must have; ``pixel_offset`` is optional (0, the OpenNI convention)."""


def read_intrinsics(path: Path) -> CameraIntrinsics | None:
    """intrinsics.json (width, height, fx, fy, cx, cy, optional pixel_offset), or None if there is none."""
    if not path.is_file():
        return None
    return intrinsics_from_json(read_json_file(path), str(path))


def read_json_file(path: Path) -> Any:
    """A JSON file's content; a DataFormatError naming the file when it is missing or not JSON."""
    if not path.exists():
        raise DataFormatError(f"{path}: no such file")
    text = read_text_file(path, lambda _source, _key, reason: DataFormatError(f"{path}: {reason}"))  # a regular file of sane size
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise DataFormatError(f"{path}: cannot read it as JSON ({'nested too deeply' if isinstance(exc, RecursionError) else exc})") from None


def json_number(data: dict[str, Any], key: str, source: str, default: float | None = None) -> float:
    """``data[key]`` as a finite number (``default`` when absent, if given); else a DataFormatError naming ``source`` and the key."""
    if key not in data:
        if default is None:
            raise DataFormatError(f"{source}: {key}: required key is missing")
        return default
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DataFormatError(f"{source}: {key}: must be a finite number, not {value!r}")
    return float(value)


def intrinsics_from_json(data: object, source: str) -> CameraIntrinsics:
    """An intrinsics object from JSON, checked: finite numbers, whole positive sizes, positive focal lengths.

    Shared by replay folders (intrinsics.json) and depth captures (``--intrinsics``, manifests), so that one
    set of rules says what a camera is; errors name ``source`` and the key.
    """
    if not isinstance(data, dict):
        raise DataFormatError(f"{source}: must hold one object with {', '.join(INTRINSICS_KEYS)}")
    values = {key: json_number(data, key, source) for key in INTRINSICS_KEYS}
    for key in ("width", "height"):
        if values[key] < 1 or values[key] != int(values[key]):
            raise DataFormatError(f"{source}: {key}: must be a whole number of pixels of at least 1, not {data[key]!r}")
    for key in ("fx", "fy"):
        if values[key] <= 0:
            raise DataFormatError(f"{source}: {key}: must be positive, not {data[key]!r}")
    return CameraIntrinsics(
        int(values["width"]), int(values["height"]), values["fx"], values["fy"], values["cx"], values["cy"],
        json_number(data, "pixel_offset", source, 0.0),
    )
