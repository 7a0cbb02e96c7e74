"""PCD reader tests: the real person.pcd capture (known facts) and files written here in every encoding."""

from __future__ import annotations

import struct
from pathlib import Path

import lzf
import numpy as np
import pytest

from pfd.core.readings import KINECT_V1_REGISTERED, KINECT_V2_DEPTH, CameraIntrinsics
from pfd.errors import DataFormatError
from pfd.formats.pcd import PointCloud, depth_frame_from_pcd, parse_pcd, read_pcd

PERSON_PCD = Path(__file__).parent / "data" / "person.pcd"


@pytest.fixture(scope="module")
def cloud() -> PointCloud:
    return read_pcd(PERSON_PCD)


# --- person.pcd -------------------------------------------------------------------------------------


def test_person_pcd_shape(cloud: PointCloud) -> None:
    assert (cloud.width, cloud.height, cloud.organised, cloud.points) == (640, 480, True, 307200)
    assert set(cloud.fields) == {"x", "y", "z"}
    assert all(a.shape == (480, 640) and a.dtype == np.float32 for a in cloud.fields.values())
    assert cloud.viewpoint == (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def test_person_pcd_valid_points_and_ranges(cloud: PointCloud) -> None:
    x, y, z = cloud.fields["x"], cloud.fields["y"], cloud.fields["z"]
    valid = np.isfinite(z)
    assert int(valid.sum()) == 242_749
    assert np.array_equal(valid, np.isfinite(x)) and np.array_equal(valid, np.isfinite(y))
    assert float(z[valid].min()) == pytest.approx(0.607, abs=5e-4)
    assert float(z[valid].max()) == pytest.approx(3.779, abs=5e-4)


def test_person_pcd_is_a_back_projected_depth_image(cloud: PointCloud) -> None:
    """Field-major decoding puts every value at its pixel: x = (u - 319.5) z / 525 and y = (v - 239.5) z / 525."""
    x, y, z = cloud.fields["x"], cloud.fields["y"], cloud.fields["z"]
    v, u = np.mgrid[0:480, 0:640]
    valid = np.isfinite(z)
    assert np.max(np.abs(x[valid] - (u[valid] - 319.5) * z[valid] / 525.0)) < 1e-6
    assert np.max(np.abs(y[valid] - (v[valid] - 239.5) * z[valid] / 525.0)) < 1e-6


def test_person_pcd_person_region(cloud: PointCloud) -> None:
    x, y, z = cloud.fields["x"], cloud.fields["y"], cloud.fields["z"]
    near = np.isfinite(z) & (z < 1.1)
    assert int(near.sum()) == 46_700
    rows, cols = np.nonzero(near)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (163, 477, 116, 366)
    cx, cy, cz = float(x[near].mean()), float(y[near].mean()), float(z[near].mean())
    assert (cx, cy, cz) == pytest.approx((-0.091, 0.153, 0.754), abs=1e-3)
    assert np.degrees(np.arctan2(cx, cz)) == pytest.approx(-6.9, abs=0.05)


def test_person_pcd_has_trailing_padding_that_is_ignored() -> None:
    """The announced compressed size ends 3,913 bytes before the end of the file."""
    data = PERSON_PCD.read_bytes()
    header_end = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    compressed, uncompressed = struct.unpack("<II", data[header_end : header_end + 8])
    assert (header_end, compressed, uncompressed) == (184, 1_041_667, 3_686_400)
    assert len(data) - (header_end + 8 + compressed) == 3_913
    # Feeding LZF everything to the end of the file would not decode; the reader must stop at the size.
    assert lzf.decompress(data[header_end + 8 : header_end + 8 + compressed], uncompressed) is not None


def test_depth_frame_from_person_pcd(cloud: PointCloud) -> None:
    frame = depth_frame_from_pcd(cloud, t=12.5)
    assert frame.depth_m.shape == (480, 640) and frame.depth_m.dtype == np.float32
    assert frame.intrinsics == KINECT_V1_REGISTERED and frame.t == 12.5
    assert int(np.isfinite(frame.depth_m).sum()) == 242_749
    z = cloud.fields["z"]
    assert np.array_equal(frame.depth_m[np.isfinite(z)], z[np.isfinite(z)])


def test_depth_frame_needs_matching_intrinsics_and_an_organised_cloud(cloud: PointCloud, tmp_path: Path) -> None:
    # Every message names the file.
    with pytest.raises(DataFormatError, match=r"person\.pcd: .*intrinsics"):
        depth_frame_from_pcd(cloud, KINECT_V2_DEPTH)
    flat = _write(tmp_path / "flat.pcd", {"x": np.zeros(4, "f4"), "z": np.ones(4, "f4")}, 4, 1, "binary")
    with pytest.raises(DataFormatError, match=r"flat\.pcd: .*organised"):
        depth_frame_from_pcd(read_pcd(flat))
    noz = _write(tmp_path / "noz.pcd", {"x": np.zeros(6, "f4")}, 3, 2, "binary")
    with pytest.raises(DataFormatError, match=r"noz\.pcd: .*no z field"):
        depth_frame_from_pcd(read_pcd(noz))
    wide = _write(tmp_path / "wide.pcd", {"z": np.ones((6, 2), "f4")}, 3, 2, "binary")
    with pytest.raises(DataFormatError, match=r"wide\.pcd: .*COUNT > 1"):
        depth_frame_from_pcd(read_pcd(wide))


def test_depth_frame_marks_zero_and_negative_depth_invalid(tmp_path: Path) -> None:
    z = np.array([0.0, -1.0, np.inf, 1.5, np.nan, 2.0], dtype="f4")
    path = _write(tmp_path / "d.pcd", {"z": z}, 3, 2, "binary")
    frame = depth_frame_from_pcd(read_pcd(path), CameraIntrinsics(3, 2, 2.0, 2.0, 1.0, 0.5))
    expected = np.array([[np.nan, np.nan, np.nan], [1.5, np.nan, 2.0]], dtype="f4")
    np.testing.assert_array_equal(frame.depth_m, expected)


# --- Files written here -------------------------------------------------------------------------------

_CODES = {"f": "F", "i": "I", "u": "U"}


def _header(fields: dict[str, np.ndarray], width: int, height: int, encoding: str) -> bytes:
    names, sizes, types, counts = [], [], [], []
    for name, a in fields.items():
        names.append(name)
        sizes.append(str(a.dtype.itemsize))
        types.append(_CODES[a.dtype.kind])
        counts.append(str(a.shape[1] if a.ndim == 2 else 1))
    lines = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(sizes),
        "TYPE " + " ".join(types),
        "COUNT " + " ".join(counts),
        f"WIDTH {width}",
        f"HEIGHT {height}",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {width * height}",
        f"DATA {encoding}",
    ]
    return ("\n".join(lines) + "\n").encode()


def _encode(fields: dict[str, np.ndarray], width: int, height: int, encoding: str, padding: bytes = b"") -> bytes:
    """A PCD file of per-point arrays (N,) or (N, count), as PCL writes them."""
    n = width * height
    cols = [a.reshape(n, -1).astype(a.dtype.newbyteorder("<")) for a in fields.values()]
    head = _header(fields, width, height, encoding)
    if encoding == "ascii":
        rows = [" ".join(" ".join(repr(v.item()) for v in c[i]) for c in cols) for i in range(n)]
        return head + ("\n".join(rows) + "\n").encode()
    if encoding == "binary":
        return head + b"".join(b"".join(c[i].tobytes() for c in cols) for i in range(n)) + padding
    raw = b"".join(c.tobytes() for c in cols)  # field-major
    packed = lzf.compress(raw)
    assert packed is not None, "test data must be compressible"
    return head + struct.pack("<II", len(packed), len(raw)) + packed + padding


def _write(path: Path, fields: dict[str, np.ndarray], width: int, height: int, encoding: str, padding: bytes = b"") -> Path:
    path.write_bytes(_encode(fields, width, height, encoding, padding))
    return path


def _sample(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    x = rng.normal(size=n).astype("f4")
    x[::5] = np.nan
    return {
        "x": x,
        "y": np.linspace(-2.0, 2.0, n),  # float64
        "label": (np.arange(n) % 200).astype("u1"),
        "ring": (np.arange(n) - n // 2).astype("i2"),
        "normal": np.repeat(np.arange(n, dtype="f4")[:, None] / 7.0, 3, axis=1),  # COUNT 3
        "id": np.arange(n, dtype="u4") * 1000,
    }


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
@pytest.mark.parametrize("shape", [(12, 1), (4, 3)])
def test_round_trip(tmp_path: Path, encoding: str, shape: tuple[int, int]) -> None:
    width, height = shape
    fields = _sample(width * height)
    cloud = read_pcd(_write(tmp_path / "c.pcd", fields, width, height, encoding))
    assert (cloud.width, cloud.height, cloud.organised) == (width, height, height > 1)
    grid = (height, width) if height > 1 else (width * height,)
    for name, a in fields.items():
        got = cloud.fields[name]
        assert got.dtype == a.dtype, name
        assert got.shape == grid + a.shape[1:], name
        np.testing.assert_array_equal(got.reshape(a.shape), a, err_msg=name)


def test_binary_compressed_with_trailing_bytes(tmp_path: Path) -> None:
    fields = _sample(12)
    path = _write(tmp_path / "p.pcd", fields, 4, 3, "binary_compressed", padding=b"\x07garbage\xff" * 50)
    np.testing.assert_array_equal(read_pcd(path).fields["id"].ravel(), fields["id"])


def test_padding_fields_are_dropped() -> None:
    data = _header({"x": np.zeros(1, "f4"), "_": np.zeros(1, "f4"), "z": np.zeros(1, "f4")}, 2, 1, "binary")
    data += np.array([1, 99, 2, 3, 99, 4], dtype="<f4").tobytes()
    cloud = parse_pcd(data)
    assert set(cloud.fields) == {"x", "z"}
    np.testing.assert_array_equal(cloud.fields["z"], [2.0, 4.0])


def test_ascii_accepts_comments_and_integer_values_written_as_floats() -> None:
    data = b"# comment\nVERSION .7\nFIELDS a b\nSIZE 1 4\nTYPE U F\nWIDTH 2\nHEIGHT 1\nDATA ascii\n3.0 nan\n255 1e3\n"
    cloud = parse_pcd(data)
    np.testing.assert_array_equal(cloud.fields["a"], np.array([3, 255], "u1"))
    np.testing.assert_array_equal(cloud.fields["b"], np.array([np.nan, 1000.0], "f4"))


# --- Errors -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("keep", [100, 184, 190, 500_000])
def test_truncated_person_pcd(tmp_path: Path, keep: int) -> None:
    path = tmp_path / "cut.pcd"
    path.write_bytes(PERSON_PCD.read_bytes()[:keep])
    with pytest.raises(DataFormatError):
        read_pcd(path)


def test_truncation_messages(tmp_path: Path) -> None:
    fields = _sample(12)
    for encoding in ("ascii", "binary", "binary_compressed"):
        data = _encode(fields, 12, 1, encoding)
        with pytest.raises(DataFormatError, match="truncated"):
            parse_pcd(data[:-30], "cut.pcd")
    with pytest.raises(DataFormatError, match="truncated"):
        parse_pcd(PERSON_PCD.read_bytes()[:600_000])


_GOOD = "VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2\n"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("FIELDS x y\n", ""), "missing FIELDS"),
        (("SIZE 4 4", "SIZE 4"), "SIZE entries"),
        (("TYPE F F", "TYPE F Q"), "unsupported field type"),
        (("SIZE 4 4", "SIZE 4 2"), "unsupported field type"),
        (("WIDTH 1", "WIDTH one"), "WIDTH must be integers"),
        (("POINTS 1", "POINTS 2"), "POINTS 2 is not"),
        (("DATA ascii", "DATA zip"), "unsupported DATA encoding"),
        (("DATA ascii\n", ""), "no DATA line"),
        (("FIELDS x y", "FIELDS x x"), "duplicate field"),
        (("COUNT 1 1", "COUNT 1 -1"), "must not be negative"),
        (("COUNT 1 1", "COUNT 1 0"), "COUNT must be at least 1"),
        # 4 GB of points announced: refused from the header, before anything is allocated.
        (("WIDTH 1\nHEIGHT 1\nPOINTS 1", "WIDTH 100000\nHEIGHT 5400\nPOINTS 540000000"), "more than a PCD capture"),
        (("1 2\n", "1 two\n"), "not a float32"),
    ],
)
def test_bad_headers(change: tuple[str, str], message: str) -> None:
    data = _GOOD.replace(*change).encode()
    with pytest.raises(DataFormatError, match=message):
        parse_pcd(data, "bad.pcd")


def test_not_a_pcd_file(tmp_path: Path) -> None:
    path = tmp_path / "noise.pcd"
    path.write_bytes(bytes(range(256)) * 20)
    with pytest.raises(DataFormatError, match="bad header"):
        read_pcd(path)
    with pytest.raises(DataFormatError, match="missing.pcd: no such file"):
        read_pcd(tmp_path / "missing.pcd")


def test_corrupt_compressed_payload() -> None:
    head = _header({"x": np.zeros(1, "f4")}, 100, 1, "binary_compressed")
    junk = b"\xff" * 40
    with pytest.raises(DataFormatError, match="corrupt"):
        parse_pcd(head + struct.pack("<II", len(junk), 400) + junk)
    with pytest.raises(DataFormatError, match="uncompressed bytes"):
        parse_pcd(head + struct.pack("<II", len(junk), 404) + junk)


def test_a_compressed_file_claiming_more_than_lzf_can_decode_is_refused_before_decompressing(monkeypatch) -> None:
    """160 bytes whose header announced 4 GB crashed the decompressor under an address-space limit."""
    head = _header({"x": np.zeros(1, "f4"), "y": np.zeros(1, "f4"), "z": np.zeros(1, "f4")}, 640, 480, "binary_compressed")
    junk = b"\x1f" * 100
    size = 640 * 480 * 12
    monkeypatch.setattr(lzf, "decompress", lambda *a: pytest.fail("decompressed a lie"))
    with pytest.raises(DataFormatError, match=f"100 compressed bytes cannot decode to the {size}"):
        parse_pcd(head + struct.pack("<II", len(junk), size) + junk, "lie.pcd")


def test_only_a_regular_file_of_a_sane_size_is_read(tmp_path: Path, monkeypatch) -> None:
    with pytest.raises(DataFormatError, match="/dev/zero: not a regular file"):
        read_pcd("/dev/zero")  # once read until MemoryError
    big = tmp_path / "big.pcd"
    with open(big, "wb") as f:
        f.truncate(300 << 20)  # sparse: no disk used
    with pytest.raises(DataFormatError, match="more than the 256 MiB"):
        read_pcd(big)
