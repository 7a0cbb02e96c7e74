"""Reader for Point Cloud Data (PCD v0.7) files, and their conversion to depth frames.

Recorded clouds (PCL's ``person.pcd`` among them) drive the replay camera and the detector tests, so the
reader covers the three encodings PCL writes: ``ascii``, ``binary`` (point-major records) and
``binary_compressed`` (LZF, field-major). Every decoding failure is a :class:`~pfd.errors.DataFormatError`
naming the file and what is wrong with it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pfd.core.readings import KINECT_V1_REGISTERED, CameraIntrinsics, DepthFrame
from pfd.errors import DataFormatError
from pfd.extras import require
from pfd.formats.files import read_file_bytes

_TYPES: dict[tuple[str, int], str] = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("I", 1): "<i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
    ("U", 1): "<u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
}
_ENCODINGS = ("ascii", "binary", "binary_compressed")
_PADDING = "_"  # PCL's name for padding fields; they carry no data and are dropped
_MAX_HEADER_LINES = 64
MAX_PCD_BYTES = 256 << 20
"""The largest PCD file read, and the most a compressed one may decode to (bytes): a depth camera's frame
with every field PCL records is a few MiB. A header's sizes are checked against it before anything is
allocated, so a small file claiming gigabytes is refused, not decompressed."""
LZF_MAX_RATIO = 104
"""LZF emits at most 264 bytes for each 3 of a back-reference (and a literal for each literal): no stream
decodes to more than about 88 times its size. A header that says more is lying."""


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A decoded cloud: one array per field, shaped (height, width) when organised, else (points,).

    A field with COUNT > 1 gets a trailing axis of that length.
    """

    fields: dict[str, NDArray[np.generic]]
    width: int
    height: int
    viewpoint: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    source: str = "<pcd>"  # the file it came from, named in errors

    @property
    def organised(self) -> bool:
        """Whether the points form an image (PCL: height > 1)."""
        return self.height > 1

    @property
    def points(self) -> int:
        return self.width * self.height


@dataclass(frozen=True)
class _Header:
    names: list[str]
    dtypes: list[np.dtype]
    counts: list[int]
    width: int
    height: int
    points: int
    viewpoint: tuple[float, ...]
    encoding: str
    data_offset: int


def read_pcd(path: str | Path) -> PointCloud:
    """Read a PCD file (ascii, binary or binary_compressed)."""
    p = Path(path)
    data = read_file_bytes(p, MAX_PCD_BYTES, "a PCD capture")
    return parse_pcd(data, str(p))


def parse_pcd(data: bytes, source: str = "<pcd>") -> PointCloud:
    """Decode the bytes of a PCD file; ``source`` names it in error messages."""
    header = _parse_header(data, source)
    payload = memoryview(data)[header.data_offset :]
    if header.encoding == "ascii":
        columns = _decode_ascii(bytes(payload), header, source)
    elif header.encoding == "binary":
        columns = _decode_binary(payload, header, source)
    else:
        columns = _decode_compressed(payload, header, source)
    shape = (header.height, header.width) if header.height > 1 else (header.points,)
    fields: dict[str, NDArray[np.generic]] = {}
    for name, count, column in zip(header.names, header.counts, columns):
        if name != _PADDING:
            fields[name] = column.reshape(shape + ((count,) if count > 1 else ()))
    return PointCloud(fields, header.width, header.height, header.viewpoint, source)


def depth_frame_from_pcd(
    cloud: PointCloud, intrinsics: CameraIntrinsics = KINECT_V1_REGISTERED, t: float = 0.0
) -> DepthFrame:
    """The organised cloud's z field as a depth image (NaN where invalid), for the given intrinsics.

    The OpenNI clouds PCL records are back-projected from a depth image, so z *is* that image.
    """
    src = cloud.source
    if not cloud.organised:
        raise DataFormatError(f"{src}: the point cloud is not organised (height 1), so it is not a depth image")
    if "z" not in cloud.fields:
        raise DataFormatError(f"{src}: the point cloud has no z field (fields: {', '.join(cloud.fields)})")
    z = cloud.fields["z"]
    if z.ndim != 2:
        raise DataFormatError(f"{src}: the z field has COUNT > 1; expected one depth value per point")
    if (cloud.width, cloud.height) != (intrinsics.width, intrinsics.height):
        raise DataFormatError(
            f"{src}: the cloud is {cloud.width}x{cloud.height} but the intrinsics are for "
            f"{intrinsics.width}x{intrinsics.height}"
        )
    depth = z.astype(np.float32)
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return DepthFrame(t=t, depth_m=depth, intrinsics=intrinsics, source="pcd")


def _parse_header(data: bytes, source: str) -> _Header:
    entries: dict[str, list[str]] = {}
    offset = 0
    for _ in range(_MAX_HEADER_LINES):
        end = data.find(b"\n", offset)
        if end < 0:
            raise DataFormatError(f"{source}: bad header: no DATA line (is this a PCD file?)")
        try:
            line = data[offset:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise DataFormatError(f"{source}: bad header: non-ASCII bytes before the DATA line") from None
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        entries[key.upper()] = values
        if key.upper() == "DATA":
            break
    else:
        raise DataFormatError(f"{source}: bad header: no DATA line within {_MAX_HEADER_LINES} lines")

    def need(key: str) -> list[str]:
        if key not in entries:
            raise DataFormatError(f"{source}: bad header: missing {key}")
        return entries[key]

    def integers(key: str, values: list[str]) -> list[int]:
        try:
            result = [int(v) for v in values]
        except ValueError:
            raise DataFormatError(f"{source}: bad header: {key} must be integers, got {' '.join(values)!r}") from None
        if any(v < 0 for v in result):
            raise DataFormatError(f"{source}: bad header: {key} must not be negative")
        return result

    names = need("FIELDS")
    n = len(names)
    sizes = integers("SIZE", need("SIZE"))
    types = [v.upper() for v in need("TYPE")]
    counts = integers("COUNT", entries.get("COUNT", ["1"] * n))
    for key, listed in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(listed) != n:
            raise DataFormatError(f"{source}: bad header: {n} FIELDS but {len(listed)} {key} entries")
    if n == 0:
        raise DataFormatError(f"{source}: bad header: FIELDS is empty")
    if any(c < 1 for c in counts):
        raise DataFormatError(f"{source}: bad header: every COUNT must be at least 1, got {' '.join(map(str, counts))!r}")
    named = [name for name in names if name != _PADDING]
    if len(set(named)) != len(named):
        raise DataFormatError(f"{source}: bad header: duplicate field names in {' '.join(names)!r}")
    dtypes = []
    for name, kind, size in zip(names, types, sizes):
        if (kind, size) not in _TYPES:
            raise DataFormatError(f"{source}: unsupported field type for {name!r}: TYPE {kind} SIZE {size}")
        dtypes.append(np.dtype(_TYPES[(kind, size)]))
    (width,) = _single(source, "WIDTH", integers("WIDTH", need("WIDTH")))
    (height,) = _single(source, "HEIGHT", integers("HEIGHT", need("HEIGHT")))
    points = _single(source, "POINTS", integers("POINTS", entries.get("POINTS", [str(width * height)])))[0]
    if points != width * height:
        raise DataFormatError(f"{source}: bad header: POINTS {points} is not WIDTH x HEIGHT = {width * height}")
    point_bytes = sum(dt.itemsize * c for dt, c in zip(dtypes, counts))
    if points * point_bytes > MAX_PCD_BYTES:
        raise DataFormatError(f"{source}: bad header: {points} points of {point_bytes} bytes, more than a PCD capture's {MAX_PCD_BYTES >> 20} MiB")
    try:
        viewpoint = tuple(float(v) for v in entries.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"]))
    except ValueError:
        raise DataFormatError(f"{source}: bad header: VIEWPOINT must be 7 numbers") from None
    if len(viewpoint) != 7:
        raise DataFormatError(f"{source}: bad header: VIEWPOINT must be 7 numbers")
    encoding = _single(source, "DATA", need("DATA"))[0].lower()
    if encoding not in _ENCODINGS:
        raise DataFormatError(f"{source}: unsupported DATA encoding {encoding!r} (expected one of {', '.join(_ENCODINGS)})")
    return _Header(names, dtypes, counts, width, height, points, viewpoint, encoding, offset)


def _single(source: str, key: str, values: list[Any]) -> list[Any]:
    if len(values) != 1:
        raise DataFormatError(f"{source}: bad header: {key} takes one value")
    return values


def _decode_ascii(payload: bytes, header: _Header, source: str) -> list[NDArray[np.generic]]:
    per_point = sum(header.counts)
    tokens = payload.split()
    if len(tokens) < header.points * per_point:
        raise DataFormatError(
            f"{source}: truncated file: {len(tokens)} ascii values for {header.points} points "
            f"of {per_point} values each"
        )
    table = np.array(tokens[: header.points * per_point]).reshape(header.points, per_point)
    columns = []
    start = 0
    for name, dtype, count in zip(header.names, header.dtypes, header.counts):
        cells = table[:, start : start + count]
        start += count
        try:
            column = cells.astype(dtype) if dtype.kind == "f" else _ascii_integers(cells, dtype)
        except (ValueError, OverflowError):
            raise DataFormatError(f"{source}: field {name!r} holds a value that is not a {dtype.name}") from None
        columns.append(column)
    return columns


def _ascii_integers(cells: NDArray[np.bytes_], dtype: np.dtype) -> NDArray[np.generic]:
    """Integers parse exactly from digits; values written as "3.0" go through float. Out of range raises."""
    try:
        wide = cells.astype(np.int64 if dtype.kind == "i" else np.uint64)
    except ValueError:
        wide = cells.astype(np.float64)
        if not np.all(np.isfinite(wide) & (wide == np.round(wide))):
            raise
    info = np.iinfo(dtype)
    if wide.size and (wide.min() < info.min or wide.max() > info.max):
        raise OverflowError
    return wide.astype(dtype)


def _decode_binary(payload: memoryview, header: _Header, source: str) -> list[NDArray[np.generic]]:
    record = np.dtype([(f"f{i}", dt, (c,)) for i, (dt, c) in enumerate(zip(header.dtypes, header.counts))])
    needed = header.points * record.itemsize
    if len(payload) < needed:
        raise DataFormatError(
            f"{source}: truncated file: {len(payload)} data bytes, {needed} needed for {header.points} points"
        )
    table = np.frombuffer(payload, dtype=record, count=header.points)
    return [np.ascontiguousarray(table[f"f{i}"]) for i in range(len(header.names))]


def _decode_compressed(payload: memoryview, header: _Header, source: str) -> list[NDArray[np.generic]]:
    if len(payload) < 8:
        raise DataFormatError(f"{source}: truncated file: the compressed-size words are missing")
    compressed_size, uncompressed_size = struct.unpack("<II", payload[:8])
    expected = header.points * sum(dt.itemsize * c for dt, c in zip(header.dtypes, header.counts))
    if uncompressed_size != expected:
        raise DataFormatError(
            f"{source}: the file says {uncompressed_size} uncompressed bytes but its header implies {expected}"
        )
    if expected > min(MAX_PCD_BYTES, LZF_MAX_RATIO * compressed_size + 1):
        raise DataFormatError(
            f"{source}: {compressed_size} compressed bytes cannot decode to the {expected} its header announces"
            f" (at most {LZF_MAX_RATIO} times as many, and {MAX_PCD_BYTES >> 20} MiB)"
        )
    if len(payload) - 8 < compressed_size:
        raise DataFormatError(
            f"{source}: truncated file: {len(payload) - 8} compressed bytes, {compressed_size} announced"
        )
    # Only the announced bytes are LZF data: PCL may leave padding after them.
    chunk = bytes(payload[8 : 8 + compressed_size])
    raw: bytes | None  # None: LZF found the output longer than announced
    if expected == 0:
        raw = b""
    else:
        try:
            raw = require("lzf", f"{source}: a binary_compressed PCD").decompress(chunk, expected)
        except ValueError:
            raw = None
        if raw is None or len(raw) != expected:
            raise DataFormatError(f"{source}: corrupt compressed data (LZF does not decode to {expected} bytes)")
    columns = []
    start = 0
    for dtype, count in zip(header.dtypes, header.counts):
        size = header.points * count * dtype.itemsize
        block = np.frombuffer(raw, dtype=dtype, count=header.points * count, offset=start)
        columns.append(block.reshape(header.points, count).copy())
        start += size
    return columns
