"""Every input format pfd reads, fed damaged and arbitrary bytes: the result is a valid object or a PfdError
of one line naming the file, never another exception, and never more memory than a cap allows.

Each format starts from a valid file of its kind (the damage a disk, a copy or a hostile hand does to a
real file finds more than random bytes do): bytes overwritten, cut short, inserted; and bytes from
nothing at all.
"""

from __future__ import annotations

import contextlib
import functools
import os
import resource
from collections.abc import Callable, Iterator
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pfd.config import load_config, render_toml
from pfd.formats.mcap_recording import read_recording
from pfd.errors import PfdError
from pfd.formats.map_server import load_map, save_map
from pfd.navigation.site_map import render_course
from pfd.formats.captures import Calibration, calibration_from_json, read_depth_png
from pfd.formats.pcd import depth_frame_from_pcd, read_pcd
from pfd.sim_drivers.course import load_course

DATA = Path(__file__).parent / "data"
MEMORY_CAP = 1 << 30
"""Address space a single read may add (bytes): a few frames' worth, far below what a lying header asks."""


@contextlib.contextmanager
def memory_cap(extra: int = MEMORY_CAP) -> Iterator[None]:
    """At most ``extra`` more bytes of address space while the block runs (an allocation beyond fails)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    with open("/proc/self/statm") as f:
        used = int(f.read().split()[0]) * resource.getpagesize()
    limit = used + extra if hard == resource.RLIM_INFINITY else min(hard, used + extra)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def damaged(valid: bytes) -> st.SearchStrategy[bytes]:
    """``valid`` overwritten in a few places, cut short, with bytes inserted; or bytes from nothing."""
    n = len(valid)
    edits = st.lists(st.tuples(st.integers(0, max(n - 1, 0)), st.integers(0, 255)), min_size=1, max_size=8)

    def overwrite(changes: list[tuple[int, int]]) -> bytes:
        b = bytearray(valid)
        for i, v in changes:
            b[i] = v
        return bytes(b)

    return st.one_of(
        edits.map(overwrite),
        st.integers(0, n).map(lambda k: valid[:k]),
        st.tuples(st.integers(0, n), st.binary(min_size=1, max_size=64)).map(lambda t: valid[: t[0]] + t[1] + valid[t[0] :]),
        st.binary(max_size=512),
    )


def assert_read_or_refused(read: Callable[[Path], object], path: Path) -> None:
    with memory_cap():
        try:
            read(path)
        except PfdError as exc:
            message = str(exc)
            assert "\n" not in message and str(path) in message, message
        except MemoryError:  # pragma: no cover - the defect this test exists to find
            pytest.fail(f"{path.name}: the reader asked for more than {MEMORY_CAP >> 20} MiB")


FUZZ = settings(max_examples=int(os.environ.get("PFD_FUZZ_EXAMPLES", "40")), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# --- configuration and course ----------------------------------------------------------------------

CONFIG = render_toml(load_config(None)).encode()
COURSE = (resources.files("pfd.sim_drivers") / "courses" / "slalom.toml").read_bytes()


@pytest.mark.parametrize(("name", "seed", "read"), [("pfd.toml", CONFIG, load_config), ("course.toml", COURSE, load_course)])
@FUZZ
@given(data=st.data())
def test_configuration_and_course_files(tmp_path_factory: pytest.TempPathFactory, name: str, seed: bytes, read: Callable[[Path], object], data: st.DataObject) -> None:
    path = tmp_path_factory.mktemp("toml") / name
    path.write_bytes(data.draw(damaged(seed)))
    assert_read_or_refused(read, path)


# --- map YAML and PGM ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def map_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, bytes]:
    out = save_map(render_course(load_course("short"), resolution=0.1), tmp_path_factory.mktemp("map") / "room.yaml")
    return out.read_bytes(), out.with_suffix(".pgm").read_bytes()


@FUZZ
@given(st.data())
def test_map_yaml_and_image(tmp_path_factory: pytest.TempPathFactory, map_files: tuple[bytes, bytes], data: st.DataObject) -> None:
    yaml_bytes, pgm = map_files
    folder = tmp_path_factory.mktemp("map")
    which = data.draw(st.sampled_from(["yaml", "pgm"]))
    (folder / "room.yaml").write_bytes(data.draw(damaged(yaml_bytes)) if which == "yaml" else yaml_bytes)
    (folder / "room.pgm").write_bytes(data.draw(damaged(pgm)) if which == "pgm" else pgm)
    assert_read_or_refused(load_map, folder / "room.yaml")


# --- depth captures: PCD and 16-bit PNG ------------------------------------------------------------


def _small_pcd() -> bytes:
    """A valid binary_compressed 64 x 48 PCD of a depth ramp, in the layout PCL writes."""
    import lzf

    z = np.linspace(0.5, 4.0, 64 * 48, dtype="<f4")
    xyz = np.concatenate([z * 0.1, z * -0.1, z]).tobytes()
    packed = lzf.compress(xyz, 2 * len(xyz))
    head = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        "WIDTH 64\nHEIGHT 48\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3072\nDATA binary_compressed\n"
    ).encode()
    return head + len(packed).to_bytes(4, "little") + len(xyz).to_bytes(4, "little") + packed


PCD = _small_pcd()


@FUZZ
@given(damaged(PCD))
def test_pcd_captures(tmp_path_factory: pytest.TempPathFactory, data: bytes) -> None:
    path = tmp_path_factory.mktemp("pcd") / "frame.pcd"
    path.write_bytes(data)
    assert_read_or_refused(lambda p: depth_frame_from_pcd(read_pcd(p)), path)


def _calibration(width: int, height: int) -> Calibration:
    return calibration_from_json({"width": width, "height": height, "fx": 365.0, "fy": 365.0, "cx": width / 2, "cy": height / 2}, "test")


@FUZZ
@given(damaged((DATA / "real" / "alberto1_depth.png").read_bytes()[:4096]) | damaged((DATA / "real" / "alberto1_depth.png").read_bytes()))
def test_depth_pngs(tmp_path_factory: pytest.TempPathFactory, data: bytes) -> None:
    path = tmp_path_factory.mktemp("png") / "frame.png"
    path.write_bytes(data)
    assert_read_or_refused(lambda p: read_depth_png(p, _calibration(640, 480)), path)


@pytest.mark.parametrize(("side", "says"), [(12000, "the image is 12000x12000 but its intrinsics are for 640x480"), (40000, "decompression bomb")])
def test_a_png_claiming_a_huge_image_is_refused_before_it_is_decoded(tmp_path: Path, side: int, says: str) -> None:
    """The size in a PNG's header is compared with the intrinsics before a pixel is decoded (and Pillow
    refuses past its own limit at once)."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", side, side, 16, 0, 0, 0, 0)  # 16-bit greyscale: 288 MB and 3.2 GB
    rows = zlib.compress(b"\0" * (1 + 2 * side) * 64)  # some rows; the header is the lie
    path = tmp_path / "huge.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", rows) + chunk(b"IEND", b""))
    with memory_cap(256 << 20), pytest.raises(PfdError, match=rf"huge\.png: .*{says}"):
        read_depth_png(path, _calibration(640, 480))


# --- recordings ------------------------------------------------------------------------------------


@functools.cache
def _recording() -> bytes:
    """A short recorded run on the simulated bench (a module-level value, kept out of Hypothesis' reports)."""
    import tempfile

    from pfd.config import PfdConfig, with_overrides
    from pfd.daemon.loop import ControlLoop
    from pfd.daemon.telemetry import TelemetryWriter
    from pfd.evaluation.trials import build_bench
    from pfd.pipeline_setup import build_pipeline

    cfg = with_overrides(PfdConfig(), telemetry={"depth_rate_hz": 2.0, "depth_stride": 8})
    course = load_course("short")
    bench, devices = build_bench(course, cfg, 0)
    pipeline = build_pipeline(course, cfg, 0)
    loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))
    devices.pan.home()
    with tempfile.TemporaryDirectory() as folder:
        with TelemetryWriter(cfg, folder, meta={"mode": "sim", "course": "short", "seed": "0"}) as telemetry:
            for k in range(45):
                out = loop.tick(k / cfg.loop.rate_hz)
                telemetry.write_tick(loop.last_inputs, out)
                telemetry.write_truth(out.t, bench.world.robot_pose, bench.world.person_position)
        (path,) = telemetry.files
        return path.read_bytes()


def _replayable(path: Path) -> None:
    rec = read_recording(path)
    rec.config()
    for _ in rec.ticks():
        pass
    rec.truth()
    rec.events()


@FUZZ
@given(st.data())
def test_recordings(tmp_path_factory: pytest.TempPathFactory, data: st.DataObject) -> None:
    path = tmp_path_factory.mktemp("rec") / "pfd-run.mcap"
    path.write_bytes(data.draw(damaged(_recording())))
    assert_read_or_refused(_replayable, path)


def test_the_seeds_are_valid_files(tmp_path: Path, map_files: tuple[bytes, bytes]) -> None:
    """Each damaged file starts from a valid one: a test of refusals that only ever sees garbage proves little."""
    (tmp_path / "pfd.toml").write_bytes(CONFIG)
    assert load_config(tmp_path / "pfd.toml") == load_config(None)
    (tmp_path / "course.toml").write_bytes(COURSE)
    assert load_course(tmp_path / "course.toml").name == "slalom"
    (tmp_path / "frame.pcd").write_bytes(PCD)
    assert depth_frame_from_pcd(read_pcd(tmp_path / "frame.pcd"), _calibration(64, 48).intrinsics).depth_m.shape == (48, 64)
    (tmp_path / "room.yaml").write_bytes(map_files[0])
    (tmp_path / "room.pgm").write_bytes(map_files[1])
    assert load_map(tmp_path / "room.yaml").resolution == 0.1
    assert read_depth_png(DATA / "real" / "alberto1_depth.png", _calibration(640, 480)).depth_m.shape == (480, 640)
    (tmp_path / "run.mcap").write_bytes(_recording())
    assert read_recording(tmp_path / "run.mcap").tick_count == 45


def test_a_png_chunk_longer_than_the_file_is_refused_before_pillow_reads_it(tmp_path: Path) -> None:
    """Found by test_depth_pngs: one byte of the real capture's IDAT length set to 0x41 made Pillow read
    (and allocate) a gigabyte for a 120 kB file."""
    data = bytearray((DATA / "real" / "alberto1_depth.png").read_bytes())
    assert data[37:41] == b"IDAT"
    data[33] = 0x41
    path = tmp_path / "frame.png"
    path.write_bytes(bytes(data))
    with memory_cap(), pytest.raises(PfdError, match=r"frame\.png: cannot read it as a PNG image \(its b'IDAT' chunk claims 1090\d+ bytes"):
        read_depth_png(path, _calibration(640, 480))
