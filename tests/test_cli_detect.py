"""`pfd detect` on every kind of capture: the output's structure (not the detector's figures), the priors, the
scores of a manifest, and one line with exit status 2 for every bad input."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from pfd.cli import main

PCD = Path(__file__).parent / "data" / "person.pcd"
SMALL_JSON = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5, "pixel_offset": 0.0, "depth_unit_m": 0.001}
FRAME_KEYS = {"file", "size", "valid_pixels", "prior", "floor", "people", "nearest_blob"}
FLOOR_KEYS = {"height_m", "tilt_deg", "roll_deg", "fitted", "inliers"}
SUMMARY_KEYS = {"frames", "people", "found", "found_fraction", "missed", "false_detections", "false_per_frame", "mean_error_m"}


def json_lines(capsys: pytest.CaptureFixture[str]) -> list[dict[str, Any]]:
    out = capsys.readouterr().out
    return [json.loads(line) for line in out.splitlines()]


def small_capture(folder: Path, depth_mm: np.ndarray | None = None) -> tuple[Path, Path]:
    """A 64 x 48 depth PNG and its intrinsics file."""
    png = folder / "small.png"
    Image.fromarray((np.full((48, 64), 2000) if depth_mm is None else depth_mm).astype(np.uint16)).save(png)
    intrinsics = folder / "intrinsics.json"
    intrinsics.write_text(json.dumps(SMALL_JSON))
    return png, intrinsics


def test_the_development_set_prints_a_line_per_frame_and_the_scores(capsys, real_frames: Path) -> None:
    assert main(["detect", str(real_frames), "--json"]) == 0
    lines = json_lines(capsys)
    frames, summary = lines[:-1], lines[-1]
    manifest = json.loads(real_frames.read_text())["frames"]
    assert len(frames) == 27 and [f["file"] for f in frames] == [m["name"] for m in manifest]
    for doc, entry in zip(frames, manifest):
        assert set(doc) == FRAME_KEYS | {"score"} and doc["size"] == [640, 480] and 0 < doc["valid_pixels"] < 640 * 480
        assert set(doc["floor"]) == FLOOR_KEYS and isinstance(doc["people"], list)
        assert doc["prior"] == {"height_m": entry["camera_height_m"], "tilt_deg": entry["tilt_down_deg"]}  # the manifest's
        assert all({"x", "y", "height", "partial"} <= set(p) for p in doc["people"])
        score = doc["score"]
        assert score["people"] == len(entry["people"]) and score["found"] + score["missed"] == score["people"]
        assert score["found"] + score["false_detections"] == len(doc["people"])
    s = summary["summary"]
    assert set(s) == SUMMARY_KEYS and s["frames"] == 27 and s["people"] == 28
    assert s["found"] == sum(f["score"]["found"] for f in frames) and s["found"] + s["missed"] == 28
    assert s["false_detections"] == sum(f["score"]["false_detections"] for f in frames)


def test_the_development_set_as_text_ends_with_the_scores(capsys, real_frames: Path) -> None:
    assert main(["detect", str(real_frames)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert sum(": 640x480, " in line and line.endswith(" valid depth pixels") for line in out) == 27
    assert sum(line.startswith("  floor: camera ") for line in out) == 27
    assert out[-1].startswith("scores over 27 frames: people found ") and "/28 (" in out[-1]
    assert "false detections" in out[-1] and "mean position error" in out[-1]


def test_the_command_line_prior_wins_over_the_manifest(capsys, real_frames: Path) -> None:
    """1.2 m is more than the fit's 0.5 m bound from the office and home frames' 0.53-0.58 m: their floor is refused,
    and each is named on stderr; exit status 2 says some heights were not measured on a floor."""
    assert main(["detect", str(real_frames), "--json", "--camera-height", "1.2", "--tilt-deg", "3"]) == 2
    captured = capsys.readouterr()
    frames = [json.loads(line) for line in captured.out.splitlines()][:-1]
    assert {json.dumps(f["prior"]) for f in frames} == {json.dumps({"height_m": 1.2, "tilt_deg": 3.0})}
    refused = [f["file"] for f in frames if not f["floor"]["fitted"]]
    errors = captured.err.splitlines()
    assert refused and all(name.startswith("breast_") or name == "david_arnaud1" for name in refused)
    assert len(errors) == len(refused) and all("no floor in view" in e for e in errors)


def test_without_a_manifest_the_prior_is_the_configs(capsys, tmp_path: Path) -> None:
    (tmp_path / "pfd.toml").write_text("[robot]\ncamera_height = 0.9\ncamera_tilt_deg = 4.0\n")
    assert main(["detect", str(PCD), "--json", "--config", str(tmp_path / "pfd.toml")]) == 2  # no floor in view
    (doc,) = json_lines(capsys)
    assert doc["prior"] == {"height_m": 0.9, "tilt_deg": 4.0} and "score" not in doc


def test_the_real_pcd_capture(capsys) -> None:
    """A head and shoulders 0.75 m away and no floor in view: reported, on the prior, with one error line."""
    assert main(["detect", str(PCD), "--json"]) == 2
    captured = capsys.readouterr()
    (doc,) = [json.loads(line) for line in captured.out.splitlines()]
    assert set(doc) == FRAME_KEYS and doc["file"] == str(PCD) and doc["size"] == [640, 480] and doc["valid_pixels"] == 242_749
    assert doc["floor"]["fitted"] is False  # no floor in view: the prior
    assert captured.err == f"pfd: error: {PCD}: no floor in view: heights were measured from the prior (camera 1.30 m up, tilt +0.0 deg), not from the frame\n"
    assert main(["detect", str(PCD)]) == 2
    out = capsys.readouterr().out
    assert out.startswith(f"{PCD}: 640x480, 242749 valid depth pixels\n") and "nearest blob: " in out and "scores" not in out


def test_several_paths_of_several_kinds(capsys, tmp_path: Path) -> None:
    png, intrinsics = small_capture(tmp_path)
    npy = tmp_path / "npy"
    npy.mkdir()
    for i in range(2):
        np.save(npy / f"{i}.npy", np.full((48, 64), 2.0, dtype=np.float32))
    (npy / "intrinsics.json").write_text(json.dumps(SMALL_JSON))
    assert main(["detect", str(png), str(npy), "--intrinsics", str(intrinsics), "--json"]) == 2  # flat walls: no floor
    docs = json_lines(capsys)
    assert [d["file"] for d in docs] == [str(png), str(npy / "0.npy"), str(npy / "1.npy")]
    assert all(d["size"] == [64, 48] and d["valid_pixels"] == 64 * 48 for d in docs)


@pytest.mark.parametrize("fill", [0, None])
def test_a_frame_without_depth_is_refused_in_one_line(capsys, tmp_path: Path, fill: int | None) -> None:
    """All zero (a PNG with no depth) or all NaN (a .npy): reported as empty, one error line, exit 2."""
    if fill == 0:
        path, intrinsics = small_capture(tmp_path, np.zeros((48, 64)))
        argv = [str(path), "--intrinsics", str(intrinsics)]
    else:
        np.save(tmp_path / "nan.npy", np.full((48, 64), np.nan, dtype=np.float32))
        (tmp_path / "intrinsics.json").write_text(json.dumps(SMALL_JSON))
        argv = [str(tmp_path)]
    assert main(["detect", *argv, "--json"]) == 2
    captured = capsys.readouterr()
    (doc,) = [json.loads(line) for line in captured.out.splitlines()]
    assert doc["valid_pixels"] == 0 and doc["people"] == [] and doc["nearest_blob"] is None and doc["floor"]["fitted"] is False
    (line,) = captured.err.splitlines()
    assert line.startswith("pfd: error: ") and "no valid depth in the frame" in line


def test_a_manifest_frame_with_nobody_counts_false_detections_only(capsys, tmp_path: Path) -> None:
    small_capture(tmp_path)
    entry = {"name": "empty", "depth": "small.png", "intrinsics": SMALL_JSON, "camera_height_m": 1.0, "tilt_down_deg": 0.0}
    (tmp_path / "frames.json").write_text(json.dumps({"frames": [{**entry, "people": []}, {**entry, "name": "no truth"}]}))
    assert main(["detect", str(tmp_path), "--json"]) == 2  # a flat wall 2 m away: no floor in view
    first, second, summary = json_lines(capsys)
    assert first["score"]["people"] == 0 and "score" not in second
    assert summary["summary"]["frames"] == 1 and summary["summary"]["people"] == 0 and summary["summary"]["found_fraction"] is None


# --- Bad input: one line on stderr, exit status 2 ---------------------------------------------------


def _eight_bit(tmp_path: Path) -> list[str]:
    path, intrinsics = small_capture(tmp_path)
    Image.fromarray(np.full((48, 64), 9, dtype=np.uint8)).save(path)
    return [str(path), "--intrinsics", str(intrinsics)]


def _wrong_size(tmp_path: Path) -> list[str]:
    path, intrinsics = small_capture(tmp_path, np.full((40, 64), 1500))
    return [str(path), "--intrinsics", str(intrinsics)]


def _bad_manifest(tmp_path: Path) -> list[str]:
    small_capture(tmp_path)
    (tmp_path / "frames.json").write_text(json.dumps({"frames": [{"name": "a", "depth": "small.png"}]}))
    return [str(tmp_path / "frames.json")]


def _manifest_missing_file(tmp_path: Path) -> list[str]:
    (tmp_path / "frames.json").write_text(json.dumps({"frames": [{"name": "a", "depth": "gone.png", "intrinsics": SMALL_JSON}]}))
    return [str(tmp_path / "frames.json")]


def _manifest_tilt(tmp_path: Path) -> list[str]:
    small_capture(tmp_path)
    entry = {"name": "a", "depth": "small.png", "intrinsics": SMALL_JSON, "tilt_down_deg": -90}
    (tmp_path / "frames.json").write_text(json.dumps({"frames": [entry]}))
    return [str(tmp_path / "frames.json")]


def _bad_intrinsics(tmp_path: Path) -> list[str]:
    path, intrinsics = small_capture(tmp_path)
    intrinsics.write_text(json.dumps(SMALL_JSON | {"fx": 0}))
    return [str(path), "--intrinsics", str(intrinsics)]


def _png_without_intrinsics(tmp_path: Path) -> list[str]:
    return [str(small_capture(tmp_path)[0])]


def _missing(tmp_path: Path) -> list[str]:
    return [str(PCD), str(tmp_path / "missing.pcd")]  # refused before the first file is used


def _unknown_extension(tmp_path: Path) -> list[str]:
    (tmp_path / "scan.tiff").write_bytes(b"II*\x00")
    return [str(tmp_path / "scan.tiff")]


@pytest.mark.parametrize(
    "make, names, reason",
    [
        (_eight_bit, "small.png", "8-bit"),
        (_wrong_size, "small.png", "64x40 but its intrinsics are for 64x48"),
        (_bad_manifest, "frames.json", "frame 0 (a): intrinsics: required key is missing"),
        (_manifest_missing_file, "frames.json", "frame 0 (a): depth: "),
        (_manifest_tilt, "frames.json", "tilt_down_deg: -90 deg is not a camera tilt"),
        (_bad_intrinsics, "intrinsics.json", "fx: must be positive"),
        (_png_without_intrinsics, "small.png", "no intrinsics"),
        (_missing, "missing.pcd", "no such file"),
        (_unknown_extension, "scan.tiff", "not a capture pfd reads"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path: Path, make, names: str, reason: str) -> None:  # type: ignore[no-untyped-def]
    assert main(["detect", *make(tmp_path), "--json"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("pfd: error: ") and names in lines[0] and reason in lines[0], captured.err
    assert "Traceback" not in captured.err


@pytest.mark.parametrize(
    "argv, reason",
    [
        (["--tilt-deg", "90"], "--tilt-deg: 90 deg is not a camera tilt"),
        (["--tilt-deg", "-91.5"], "--tilt-deg: -91.5 deg is not a camera tilt"),
        (["--tilt-deg", "nan"], "--tilt-deg: nan deg is not a camera tilt"),
        *((["--camera-height", h], f"--camera-height: must be from 0.1 to 5 m, got {h}") for h in ("0", "-5", "inf", "nan", "1e+09")),
    ],
)
def test_bad_priors_on_the_command_line_exit_2(capsys, argv: list[str], reason: str) -> None:
    assert main(["detect", str(PCD), *argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert captured.out == "" and len(lines) == 1 and lines[0].startswith(f"pfd: error: {reason}")


def test_the_prior_reaches_the_detector(capsys, tmp_path: Path, real_frames: Path) -> None:
    """The floor the detector reports starts from the prior: with floor fitting off it is the prior itself."""
    cfg = tmp_path / "pfd.toml"
    cfg.write_text("[detector]\nfloor_fit = false\n")
    assert main(["detect", str(real_frames), "--json", "--config", str(cfg), "--tilt-deg", "-5", "--camera-height", "0.7"]) == 0
    frames = json_lines(capsys)[:-1]
    assert len(frames) == 27
    assert all(f["floor"] == {"height_m": 0.7, "tilt_deg": -5.0, "roll_deg": 0.0, "fitted": False, "inliers": 0} for f in frames)
