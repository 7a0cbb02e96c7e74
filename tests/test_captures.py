"""Reading real depth captures: the development set (known facts), each input kind written here, and every bad input."""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image

from pfd.core.readings import KINECT_V1_REGISTERED, KINECT_V2_DEPTH, CameraIntrinsics
from pfd.errors import DataFormatError
from pfd.formats.captures import (
    Calibration,
    Capture,
    TruePerson,
    calibration_from_json,
    list_captures,
    read_calibration,
    read_captures,
    read_depth_png,
    read_manifest,
    tilt_from_deg,
)

PERSON_PCD = Path(__file__).parent / "data" / "person.pcd"
SMALL = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
SMALL_JSON = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5, "pixel_offset": 0.0, "depth_unit_m": 0.001}


def write_png(path: Path, mm: np.ndarray) -> Path:
    Image.fromarray(mm.astype(np.uint16)).save(path)
    return path


def write_manifest(folder: Path, frames: list[dict[str, Any]]) -> Path:
    path = folder / "frames.json"
    path.write_text(json.dumps({"frames": frames}))
    return path


def small_frame(folder: Path, name: str = "a", **extra: Any) -> dict[str, Any]:
    """A manifest frame of a 64 x 48 PNG written next to it."""
    write_png(folder / f"{name}_depth.png", np.full((48, 64), 2000))
    return {"name": name, "depth": f"{name}_depth.png", "intrinsics": dict(SMALL_JSON), **extra}


# --- The development set ----------------------------------------------------------------------------


def test_the_development_set_loads_as_its_manifest_says(real_frames: Path) -> None:
    captures = read_manifest(real_frames)
    manifest = json.loads(real_frames.read_text())["frames"]
    assert len(captures) == 27 and sum(len(c.people or ()) for c in captures) == 28
    for capture, entry in zip(captures, manifest):
        assert capture.name == entry["name"] and capture.path == real_frames.parent / entry["depth"]
        assert capture.calibration == Calibration(KINECT_V1_REGISTERED, 0.001)  # fx = fy = 525, cx 319.5, cy 239.5, offset 0
        assert capture.camera_height == entry["camera_height_m"]
        assert capture.tilt == pytest.approx(math.radians(entry["tilt_down_deg"]))
        assert capture.people == tuple(TruePerson(p["x_m"], p["y_m"], p["top_m"], p["mask_label"]) for p in entry["people"])
    two = next(c for c in captures if c.name == "david_arnaud1")
    assert two.people is not None and len(two.people) == 2 and two.tilt is not None and two.tilt < 0  # looking up


def test_the_development_set_frames_decode(real_frames: Path) -> None:
    frames = list(read_captures(real_frames))
    assert len(frames) == 27 and [f.sequence for _, f in frames] == list(range(27))
    for capture, frame in frames:
        assert frame.depth_m.shape == (480, 640) and frame.depth_m.dtype == np.float32
        assert frame.intrinsics == KINECT_V1_REGISTERED and frame.source == "png"
        valid = frame.depth_m[np.isfinite(frame.depth_m)]
        assert 0.4 * frame.depth_m.size < valid.size < frame.depth_m.size, capture.name  # 0 = no depth, some of it
        assert 0.3 < float(valid.min()) and float(valid.max()) < 10.0, capture.name  # millimetres became metres


def test_a_folder_holding_a_manifest_is_that_manifest(real_frames: Path) -> None:
    assert [c.name for c in list_captures(real_frames.parent)] == [c.name for c in read_manifest(real_frames)]


def test_the_intrinsics_option_replaces_the_manifests(real_frames: Path) -> None:
    other = Calibration(CameraIntrinsics(640, 480, 580.0, 580.0, 320.0, 240.0), 0.001)
    assert all(c.calibration == other for c in list_captures(real_frames, other))


# --- Each input kind --------------------------------------------------------------------------------


def test_a_pcd_capture() -> None:
    (capture,) = list_captures(PERSON_PCD)
    assert capture.name == str(PERSON_PCD) and capture.people is None and capture.camera_height is None and capture.tilt is None
    frame = capture.frame()
    assert frame.intrinsics == KINECT_V1_REGISTERED and int(np.isfinite(frame.depth_m).sum()) == 242_749


def test_a_png_round_trip_through_pillow(tmp_path: Path) -> None:
    mm = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) * 20
    mm[0, :5] = 0
    path = write_png(tmp_path / "d.png", mm)
    assert Image.open(path).mode.startswith("I")
    (capture,) = list_captures(path, Calibration(SMALL))
    frame = capture.frame()
    assert frame.intrinsics == SMALL and frame.depth_m.dtype == np.float32
    assert np.isnan(frame.depth_m[0, :5]).all() and int(np.isnan(frame.depth_m).sum()) == 5
    assert frame.depth_m[1, 0] == pytest.approx(64 * 20 / 1000) and float(np.nanmax(frame.depth_m)) == pytest.approx(float(mm.max()) / 1000)


def test_the_depth_unit_scales_png_values(tmp_path: Path) -> None:
    path = write_png(tmp_path / "d.png", np.full((48, 64), 250))
    frame = read_depth_png(path, Calibration(SMALL, depth_unit=0.004))
    assert np.allclose(frame.depth_m, 1.0)


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.uint16, (6, 8), elements=st.integers(0, 65535)))
def test_png_depth_is_millimetres_and_zero_is_no_depth(mm: np.ndarray) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = write_png(Path(folder) / "d.png", mm)
        depth = read_depth_png(path, Calibration(CameraIntrinsics(8, 6, 5.0, 5.0, 3.5, 2.5))).depth_m
    assert depth.dtype == np.float32 and depth.shape == mm.shape
    assert np.array_equal(np.isnan(depth), mm == 0)
    assert np.allclose(depth[mm > 0], mm[mm > 0].astype(np.float64) / 1000.0, rtol=1e-6, atol=0)


def test_a_folder_of_npy_frames_with_intrinsics(tmp_path: Path) -> None:
    for i in range(3):
        depth = np.full((48, 64), 1.5 + i, dtype=np.float32)
        depth[0, 0] = 0.0
        np.save(tmp_path / f"frame_{i:03d}.npy", depth)
    (tmp_path / "intrinsics.json").write_text(json.dumps(SMALL_JSON))
    captures = list_captures(tmp_path)
    assert [c.path.name for c in captures] == ["frame_000.npy", "frame_001.npy", "frame_002.npy"]
    frames = [c.frame() for c in captures]
    assert all(f.intrinsics == SMALL and f.source == "npy" and np.isnan(f.depth_m[0, 0]) for f in frames)
    assert [float(f.depth_m[5, 5]) for f in frames] == [1.5, 2.5, 3.5] and [f.sequence for f in frames] == [0, 1, 2]
    (one,) = list_captures(tmp_path / "frame_001.npy")  # one frame of the folder: the folder's intrinsics
    assert one.frame().intrinsics == SMALL


def test_npy_frames_without_intrinsics_are_kinect_v2_depth(tmp_path: Path) -> None:
    np.save(tmp_path / "f.npy", np.ones((424, 512), dtype=np.float32))
    assert list_captures(tmp_path)[0].frame().intrinsics == KINECT_V2_DEPTH == list_captures(tmp_path / "f.npy")[0].frame().intrinsics


def test_an_intrinsics_file_has_a_manifest_frames_keys(tmp_path: Path) -> None:
    path = tmp_path / "intrinsics.json"
    path.write_text(json.dumps(SMALL_JSON | {"pixel_offset": 0.5, "depth_unit_m": 0.0001}))
    assert read_calibration(path) == Calibration(CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5, 0.5), 0.0001)
    assert calibration_from_json({k: v for k, v in SMALL_JSON.items() if k not in ("pixel_offset", "depth_unit_m")}, "x") == Calibration(SMALL)


def test_a_manifest_without_priors_or_people(tmp_path: Path) -> None:
    path = write_manifest(tmp_path, [small_frame(tmp_path, "a"), small_frame(tmp_path, "b", people=[])])
    a, b = read_manifest(path)
    assert (a.camera_height, a.tilt, a.people) == (None, None, None)
    assert b.people == () and a.frame().depth_m.shape == (48, 64)


def test_a_manifest_frame_without_a_name_is_named_by_its_file(tmp_path: Path) -> None:
    entry = small_frame(tmp_path, "a")
    del entry["name"]
    (capture,) = read_manifest(write_manifest(tmp_path, [entry]))
    assert capture.name == "a_depth"


def test_an_all_zero_png_is_a_frame_without_depth(tmp_path: Path) -> None:
    path = write_png(tmp_path / "d.png", np.zeros((48, 64)))
    assert np.isnan(read_depth_png(path, Calibration(SMALL)).depth_m).all()


# --- Bad input: one DataFormatError naming the file -------------------------------------------------


def bad_png_8bit(tmp_path: Path) -> tuple[Path, Calibration | None]:
    path = tmp_path / "eight.png"
    Image.fromarray(np.full((48, 64), 200, dtype=np.uint8)).save(path)
    return path, Calibration(SMALL)


def bad_png_rgb(tmp_path: Path) -> tuple[Path, Calibration | None]:
    path = tmp_path / "colour.png"
    Image.fromarray(np.zeros((48, 64, 3), dtype=np.uint8)).save(path)
    return path, Calibration(SMALL)


def bad_png_size(tmp_path: Path) -> tuple[Path, Calibration | None]:
    return write_png(tmp_path / "wide.png", np.ones((48, 80))), Calibration(SMALL)


def bad_png_not_png(tmp_path: Path) -> tuple[Path, Calibration | None]:
    path = tmp_path / "fake.png"
    path.write_bytes(b"not an image at all")
    return path, Calibration(SMALL)


def bad_png_jpeg(tmp_path: Path) -> tuple[Path, Calibration | None]:
    path = tmp_path / "photo.png"
    Image.fromarray(np.zeros((48, 64), dtype=np.uint8)).save(path, format="JPEG")
    return path, Calibration(SMALL)


def bad_pcd_size(tmp_path: Path) -> tuple[Path, Calibration | None]:
    return PERSON_PCD, Calibration(SMALL)


def bad_npy_shape(tmp_path: Path) -> tuple[Path, Calibration | None]:
    np.save(tmp_path / "f.npy", np.ones((10, 10), dtype=np.float32))
    (tmp_path / "intrinsics.json").write_text(json.dumps(SMALL_JSON))
    return tmp_path / "f.npy", Calibration(SMALL)


@pytest.mark.parametrize(
    "make, reason",
    [
        (bad_png_8bit, "8-bit"),
        (bad_png_rgb, "colour"),
        (bad_png_size, "80x48"),
        (bad_png_not_png, "cannot read"),
        (bad_png_jpeg, "JPEG"),
        (bad_pcd_size, "640x480"),
        (bad_npy_shape, "shape"),
    ],
)
def test_a_bad_frame_is_refused_naming_its_file(tmp_path: Path, make, reason: str) -> None:  # type: ignore[no-untyped-def]
    path, calibration = make(tmp_path)
    with pytest.raises(DataFormatError, match=reason) as err:
        for capture in list_captures(path, calibration):
            capture.frame()
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_bad_paths_are_refused_naming_them(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "empty").mkdir()
    write_png(tmp_path / "d.png", np.ones((48, 64)))
    for path, reason in (
        (tmp_path / "missing.png", "no such file"),
        (tmp_path / "notes.txt", "not a capture"),
        (tmp_path / "empty", "no .pcd or .npy frames"),
        (tmp_path / "d.png", "no intrinsics"),  # a bare PNG without --intrinsics
    ):
        with pytest.raises(DataFormatError, match=reason) as err:
            list_captures(path)
        assert str(path) in str(err.value)
        assert not str(err.value).startswith("<config>")


@pytest.mark.parametrize(
    "change, reason",
    [
        ({"width": 0}, "width: must be a whole number"),
        ({"height": 12.5}, "height: must be a whole number"),
        ({"fx": -1.0}, "fx: must be positive"),
        ({"fy": 0}, "fy: must be positive"),
        ({"cx": "319.5"}, "cx: must be a finite number"),
        ({"cy": None}, "cy: must be a finite number"),
        ({"fx": float("inf")}, "fx: must be a finite number"),
        ({"pixel_offset": float("nan")}, "pixel_offset: must be a finite number"),
        ({"depth_unit_m": 0}, "depth_unit_m: must be positive"),
        ({"fx": True}, "fx: must be a finite number"),
    ],
)
def test_bad_intrinsics_values_are_refused(tmp_path: Path, change: dict[str, Any], reason: str) -> None:
    path = tmp_path / "intrinsics.json"
    path.write_text(json.dumps(SMALL_JSON | change))  # json writes inf and nan as Infinity and NaN, which it reads back
    with pytest.raises(DataFormatError, match=reason) as err:
        read_calibration(path)
    assert str(path) in str(err.value)


def test_unreadable_intrinsics_files_are_refused(tmp_path: Path) -> None:
    (tmp_path / "broken.json").write_text("{width: 64")
    (tmp_path / "list.json").write_text("[64, 48]")
    for name, reason in (("missing.json", "no such file"), ("broken.json", "cannot read it as JSON"), ("list.json", "one object")):
        with pytest.raises(DataFormatError, match=reason) as err:
            read_calibration(tmp_path / name)
        assert name in str(err.value)
    without = {k: v for k, v in SMALL_JSON.items() if k != "fy"}
    with pytest.raises(DataFormatError, match="fy: required key is missing"):
        calibration_from_json(without, "intrinsics.json")


def _drop(key: str) -> Any:
    def edit(entry: dict[str, Any]) -> None:
        del entry[key]

    return edit


def _set(key: str, value: Any) -> Any:
    def edit(entry: dict[str, Any]) -> None:
        entry[key] = value

    return edit


def _drop_intrinsics_key(entry: dict[str, Any]) -> None:
    del entry["intrinsics"]["cx"]


@pytest.mark.parametrize(
    "edit, reason",
    [
        (_drop("depth"), "frame 1 \\(b\\): depth: required key is missing"),
        (_set("depth", "gone.png"), "frame 1 \\(b\\): depth: .*gone.png does not exist"),
        (_set("depth", 7), "frame 1 \\(b\\): depth: must be a file name"),
        (_set("depth", "notes.txt"), "frame 1 \\(b\\): depth: .*not a capture"),
        (_drop("intrinsics"), "frame 1 \\(b\\): intrinsics: required key is missing"),
        (_drop_intrinsics_key, "frame 1 \\(b\\): intrinsics: cx: required key is missing"),
        (_set("intrinsics", [640, 480]), "frame 1 \\(b\\): intrinsics: must hold one object"),
        (_set("camera_height_m", -0.5), "frame 1 \\(b\\): camera_height_m: must be positive"),
        (_set("camera_height_m", "1 m"), "frame 1 \\(b\\): camera_height_m: must be a finite number"),
        (_set("tilt_down_deg", 90), "frame 1 \\(b\\): tilt_down_deg: 90 deg is not a camera tilt"),
        (_set("tilt_down_deg", -120.0), "frame 1 \\(b\\): tilt_down_deg: -120 deg is not a camera tilt"),
        (_set("people", {"x_m": 1}), "frame 1 \\(b\\): people: must be a list"),
        (_set("people", [{"x_m": 2.0}]), "frame 1 \\(b\\): people\\[0\\]: y_m: required key is missing"),
        (_set("people", [{"x_m": 2.0, "y_m": 0.1, "height": 1.7}]), "frame 1 \\(b\\): people\\[0\\]: unknown keys height"),
        (_set("people", [{"x_m": 2.0, "y_m": 0.1, "mask_label": 1.5}]), "people\\[0\\]: mask_label: must be a whole number"),
        (_set("name", ""), "frame 1: name: must be a non-empty string"),
    ],
)
def test_a_bad_manifest_names_the_frame_and_key(tmp_path: Path, edit, reason: str) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "notes.txt").write_text("hello")
    frames = [small_frame(tmp_path, "a"), small_frame(tmp_path, "b", camera_height_m=1.0, tilt_down_deg=2.0)]
    edit(frames[1])
    path = write_manifest(tmp_path, frames)
    with pytest.raises(DataFormatError, match=reason) as err:
        list_captures(path)
    assert str(err.value).startswith(f"{path}: ")


@pytest.mark.parametrize(
    "content, reason",
    [("{\"frames\": []}", "the list is empty"), ("{\"frame\": []}", "frames: a manifest is one object"), ("[1, 2]", "frames: a manifest"), ("{oops", "cannot read it as JSON")],
)
def test_a_manifest_that_is_not_one_is_refused(tmp_path: Path, content: str, reason: str) -> None:
    path = tmp_path / "frames.json"
    path.write_text(content)
    with pytest.raises(DataFormatError, match=reason) as err:
        list_captures(path)
    assert str(path) in str(err.value)


def test_unknown_frame_keys_are_logged_not_refused(tmp_path: Path) -> None:
    from structlog.testing import capture_logs

    path = write_manifest(tmp_path, [small_frame(tmp_path, "a", tilt_deg=3.0)])
    with capture_logs() as logs:
        (capture,) = read_manifest(path)
    assert capture.tilt is None and any(e.get("keys") == ["tilt_deg"] for e in logs)


def test_a_copied_development_frame_with_a_wrong_size_is_refused(tmp_path: Path, real_frames: Path) -> None:
    entry = json.loads(real_frames.read_text())["frames"][0]
    shutil.copy(real_frames.parent / entry["depth"], tmp_path / entry["depth"])
    entry["intrinsics"]["width"] = 512
    (capture,) = read_manifest(write_manifest(tmp_path, [entry]))
    with pytest.raises(DataFormatError, match="640x480 but its intrinsics are for 512x480") as err:
        capture.frame()
    assert entry["depth"] in str(err.value)


@pytest.mark.parametrize("deg", [90.0, -90.0, 91.0, float("inf"), float("nan")])
def test_a_tilt_of_90_deg_or_more_is_refused(deg: float) -> None:
    with pytest.raises(DataFormatError, match="--tilt-deg: .* is not a camera tilt"):
        tilt_from_deg(deg, "--tilt-deg")


def test_tilts_short_of_90_deg_are_radians() -> None:
    assert tilt_from_deg(89.9, "x") == pytest.approx(math.radians(89.9)) and tilt_from_deg(-7.5, "x") == pytest.approx(math.radians(-7.5))


def test_a_capture_built_by_hand_needs_intrinsics_for_a_png(tmp_path: Path) -> None:
    path = write_png(tmp_path / "d.png", np.ones((48, 64)))
    with pytest.raises(DataFormatError, match="no intrinsics"):
        Capture("d", path).frame()


def test_an_intrinsics_or_manifest_file_that_is_a_device_or_nested_too_deep_is_one_line(tmp_path: Path) -> None:
    """`--intrinsics /dev/zero` read for ever; JSON nested 100,000 deep raised a RecursionError."""
    import os

    from pfd.formats.pcd import read_pcd

    with pytest.raises(DataFormatError, match="/dev/zero: not a regular file"):
        read_calibration("/dev/zero")
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(DataFormatError, match=r"deep\.json: cannot read it as JSON \(nested too deeply\)"):
        read_calibration(deep)
    os.mkfifo(tmp_path / "pipe.pcd")
    with pytest.raises(DataFormatError, match=r"pipe\.pcd: not a regular file"):
        read_pcd(tmp_path / "pipe.pcd")
