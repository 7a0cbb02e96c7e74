"""Occupancy grid maps in the ROS map_server format, read into and written from navigation's :class:`OccupancyMap`.

A map is a YAML file (image, resolution, origin, negate, occupied_thresh, free_thresh, mode) next to a
PGM or PNG image, as map_server, Nav2's map_io and slam_toolbox read and write it, so a map made with any
ROS tool loads as it is. The image is read the way Nav2 reads it: colour channels are averaged, the
occupancy probability is p = (255 - v) / 255 (v / 255 with ``negate``), p above ``occupied_thresh`` is
occupied, below ``free_thresh`` free, in between unknown (``trinary``) or a cost 0..100 (``scale``, where
a transparent pixel is unknown); ``raw`` takes the pixel value itself as the cell value. Every problem
with a map file is one :class:`~pfd.errors.DataFormatError` line naming the file, the key and the reason.
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray
from PIL import Image

from pfd.config import read_text_file
from pfd.errors import DataFormatError
from pfd.formats.files import png_chunk_problem, read_file_bytes
from pfd.navigation.occupancy_map import FREE, OCCUPIED, UNKNOWN, YAW_TOLERANCE, OccupancyMap

OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196
"""The thresholds map_server's map_saver writes; with them the trinary shades 0 / 254 / 205 load back exactly."""
_SHADE = {OCCUPIED: 0, FREE: 254, UNKNOWN: 205}
"""Trinary image shades written for occupied, free and unknown cells."""
MAX_IMAGE_BYTES = 256 << 20
"""The largest map image read: a 16-bit PGM of the largest map pfd renders is 32 MiB."""
_MODES = ("trinary", "scale", "raw")
_IMAGE_FORMATS = ("pgm", "png")


# --- Reading --------------------------------------------------------------------------------


def _error(source: Path, key: str, reason: str) -> DataFormatError:
    return DataFormatError(f"{source}: {key}: {reason}" if key else f"{source}: {reason}")


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise _error(path, "", "no such map file")
    text = read_text_file(path, lambda _source, key, reason: _error(path, key, reason))  # a regular file of sane size
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or " ".join(str(exc).split())
        raise _error(path, "", f"invalid YAML{where}: {problem}") from None
    if not isinstance(data, dict):
        raise _error(path, "", "not a map_server YAML (expected keys image, resolution, origin, ...)")
    return data


def _required(path: Path, data: dict[str, Any], key: str) -> Any:
    if key not in data:
        raise _error(path, key, "missing (a map_server YAML needs image, resolution, origin, negate, occupied_thresh, free_thresh)")
    return data[key]


_YAML12_NUMBER = re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?")
"""A number as YAML 1.2 (and yaml-cpp, which map_server uses) reads it. PyYAML follows YAML 1.1, whose
floats need a dot: it reads ``5e-2`` as a string, though map_server reads it as 0.05."""


def _number(path: Path, key: str, value: Any) -> float:
    if isinstance(value, str) and _YAML12_NUMBER.fullmatch(value.strip()):
        value = float(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _error(path, key, f"expected a finite number, got {value!r}")
    return float(value)


def _fraction(path: Path, data: dict[str, Any], key: str) -> float:
    value = _number(path, key, _required(path, data, key))
    if not 0.0 <= value <= 1.0:
        raise _error(path, key, f"must be between 0 and 1, got {value}")
    return value


def _origin(path: Path, value: Any) -> tuple[float, float, float]:
    if not isinstance(value, list) or len(value) != 3:
        raise _error(path, "origin", f"expected [x, y, yaw], got {value!r}")
    x, y, yaw = (_number(path, "origin", v) for v in value)
    if abs(yaw) > YAW_TOLERANCE:
        raise _error(path, "origin", f"rotated maps are not supported: yaw must be 0, got {yaw}")
    return x, y, 0.0


def _negate(path: Path, value: Any) -> bool:
    if value in (0, 1):  # also True / False
        return bool(value)
    raise _error(path, "negate", f"expected 0 or 1, got {value!r}")


def _read_image(path: Path, image: Path) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """The image's gray level and alpha (None when opaque by format) as fractions of full scale, top row first."""
    try:
        data = read_file_bytes(image, MAX_IMAGE_BYTES, "a map image")
    except DataFormatError as exc:
        raise _error(path, "image", str(exc)) from None
    problem = png_chunk_problem(data)
    if problem:
        raise _error(path, "image", f"{image}: cannot decode: {problem}")
    im: Image.Image
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.load()
    except (OSError, ValueError, SyntaxError, EOFError, Image.DecompressionBombError) as exc:
        raise _error(path, "image", f"{image}: cannot decode: {exc}") from None
    if im.mode in ("I", "I;16", "I;16B", "I;16L"):  # 16-bit gray (PGM maxval > 255, 16-bit PNG)
        return np.asarray(im, dtype=float) / 65535.0, None
    if im.mode in ("1", "P", "PA"):
        im = im.convert("RGBA" if im.mode == "PA" or "transparency" in im.info else "RGB")
    if im.mode not in ("L", "LA", "RGB", "RGBA"):
        raise _error(path, "image", f"{image}: unsupported image mode {im.mode} (use 8- or 16-bit gray or RGB)")
    pixels = np.asarray(im, dtype=float) / 255.0
    if pixels.ndim == 2:
        return pixels, None
    has_alpha = im.mode.endswith("A")
    colour = pixels[..., :-1] if has_alpha else pixels
    return colour.mean(axis=-1), pixels[..., -1] if has_alpha else None


def _cells(shade: NDArray[np.float64], alpha: NDArray[np.float64] | None, mode: str, negate: bool, occ: float, free: float) -> NDArray[np.int8]:
    """Nav2's map_io conversion of gray levels (fractions of full scale) to cell values, image rows kept."""
    if mode == "raw":
        value = np.rint(shade * 255.0)
        return np.where(value <= OCCUPIED, value, UNKNOWN).astype(np.int8)
    p = shade if negate else 1.0 - shade
    between = np.full(p.shape, float(UNKNOWN)) if mode == "trinary" else np.rint((p - free) / (occ - free) * 100.0)
    cells = np.where(p > occ, OCCUPIED, np.where(p < free, FREE, between))
    if mode == "scale" and alpha is not None:
        cells[alpha < 1.0] = UNKNOWN  # a transparent pixel is unknown, whatever its shade
    return cells.astype(np.int8)


def load_map(path: str | Path) -> OccupancyMap:
    """Read a ROS map_server map: the YAML file, and its PGM or PNG image (relative to the YAML's folder)."""
    source = Path(path)
    data = _read_yaml(source)
    image = _required(source, data, "image")
    if not isinstance(image, str) or not image.strip():
        raise _error(source, "image", f"expected an image file name, got {image!r}")
    resolution = _number(source, "resolution", _required(source, data, "resolution"))
    if resolution <= 0:
        raise _error(source, "resolution", f"must be positive, got {resolution}")
    origin = _origin(source, _required(source, data, "origin"))
    negate = _negate(source, _required(source, data, "negate"))
    occ = _fraction(source, data, "occupied_thresh")
    free = _fraction(source, data, "free_thresh")
    if not free < occ:
        raise _error(source, "free_thresh", f"must be below occupied_thresh ({free} >= {occ})")
    mode = data.get("mode", "trinary")
    if mode not in _MODES:
        raise _error(source, "mode", f"expected one of {', '.join(_MODES)}, got {mode!r}")
    shade, alpha = _read_image(source, source.parent / image)
    cells = _cells(shade, alpha, mode, negate, occ, free)
    return OccupancyMap(cells[::-1], resolution, origin)  # the image's top row is the map's top (max y)


# --- Writing --------------------------------------------------------------------------------


def save_map(m: OccupancyMap, yaml_path: str | Path, image: str = "pgm") -> Path:
    """Write ``m`` as map_saver does: a trinary image (PGM or PNG) named after the YAML, and the YAML; returns the YAML's path.

    Intermediate costs (1..99, from a ``scale`` map) are neither free nor occupied and are written as unknown.
    """
    if image not in _IMAGE_FORMATS:
        raise ValueError(f"image must be one of {', '.join(_IMAGE_FORMATS)}, got {image!r}")
    out = Path(yaml_path)
    image_path = out.with_suffix(f".{image}")
    if image_path == out:
        raise ValueError(f"{out}: the YAML file would be overwritten by its image; give it a .yaml suffix")
    shades = np.full(m.shape, _SHADE[UNKNOWN], dtype=np.uint8)
    shades[m.free()] = _SHADE[FREE]
    shades[m.occupied()] = _SHADE[OCCUPIED]
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(shades[::-1]), mode="L").save(image_path, format="PPM" if image == "pgm" else "PNG")
    meta = {
        "image": image_path.name,
        "mode": "trinary",
        "resolution": m.resolution,
        "origin": list(m.origin),
        "negate": 0,
        "occupied_thresh": OCCUPIED_THRESH,
        "free_thresh": FREE_THRESH,
    }
    out.write_text(yaml.safe_dump(meta, sort_keys=False, default_flow_style=None), encoding="utf-8")
    return out
