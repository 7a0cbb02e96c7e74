"""libfreenect2 mirrors its images (OpenKinect/libfreenect2 issue #172; ROS's iai_kinect2 flips each one):
the fake binding does too, and the driver turns them back, so a person on the camera's left is on the left.

The oracle is the ground truth of real captures (tests/data/real: people placed by their own annotation),
seen through the fake binding and the real driver code path, not a scene this project drew for itself.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from pfd.config import PfdConfig, with_overrides
from pfd.diag.kinect import diagnose_kinect
from pfd.core.readings import KINECT_V2_DEPTH, CameraIntrinsics, DepthFrame
from pfd.drivers.kinect import KinectCamera
from pfd.formats.captures import Capture, read_manifest
from pfd.perception.detector import detect
from pfd.perception.floor import Floor
from pfd.formats.pcd import PointCloud
from pfd.sim_drivers.fake_pylibfreenect2 import FakeFreenect2, installed, v2_depth_from_cloud

REAL = Path(__file__).parent / "data" / "real" / "frames.json"
SHAPE = (424, 512)


def kinect_cfg(**values: object) -> PfdConfig:
    return with_overrides(PfdConfig(), kinect=values)


def corner_source(sequence: int, t: float) -> np.ndarray:
    """A wall at 2 m with a hole in the top-left corner as the camera sees it."""
    mm = np.full(SHAPE, 2000.0, dtype=np.float32)
    mm[:40, :50] = 0.0
    return mm


def optical_points(frame: DepthFrame) -> PointCloud:
    """A capture's pixels as an organised cloud in the optical frame (x right, y down, z forward)."""
    k = frame.intrinsics
    v, u = np.indices(frame.depth_m.shape, dtype=np.float64)
    z = frame.depth_m.astype(np.float64)
    x = (u + k.pixel_offset - k.cx) * z / k.fx
    y = (v + k.pixel_offset - k.cy) * z / k.fy
    return PointCloud({"x": x, "y": y, "z": z}, k.width, k.height)


def capture(name: str) -> Capture:
    return next(c for c in read_manifest(REAL) if c.name == name)


def seen_through_the_driver(c: Capture, cfg: PfdConfig) -> DepthFrame:
    """The capture's scene in front of a (fake) Kinect v2, read by the real kinect2 backend."""
    mm = v2_depth_from_cloud(optical_points(c.frame()))
    with installed(FakeFreenect2(step=True, source=lambda sequence, t: mm)), KinectCamera(cfg) as camera:
        return camera.read(1.0)


def test_the_fake_delivers_mirrored_images_with_mirrored_parameters() -> None:
    fake = FakeFreenect2(step=True, source=corner_source)
    device = fake.module.Freenect2().openDevice(0)
    listener = fake.module.SyncMultiFrameListener(fake.module.FrameType.Depth)
    device.setIrAndDepthFrameListener(listener)
    device.startStreams(rgb=False, depth=True)
    frames = listener.waitForNewFrame(milliseconds=100)
    raw = frames["depth"].asarray().copy()
    listener.release(frames)
    assert (raw[:40, -50:] == 0).all() and (raw[:40, :-50] == 2000).all()  # the hole on the other side
    assert device.getIrCameraParams().cx == pytest.approx(512 - KINECT_V2_DEPTH.cx)


def test_the_driver_turns_the_image_and_its_parameters_back() -> None:
    with installed(FakeFreenect2(step=True, source=corner_source)), KinectCamera(kinect_cfg()) as camera:
        frame = camera.read(1.0)
    assert np.isnan(frame.depth_m[:40, :50]).all() and not np.isnan(frame.depth_m[40:]).any()
    assert frame.intrinsics == KINECT_V2_DEPTH


@given(
    width=st.integers(8, 2000),
    cx_fraction=st.floats(0.2, 0.8),
    fx=st.floats(100, 2000),
    offset=st.sampled_from([0.0, 0.5]),
    column=st.floats(0, 1),
    z=st.floats(0.3, 10),
)
def test_mirrored_intrinsics_put_a_flipped_pixel_on_the_other_side(
    width: int, cx_fraction: float, fx: float, offset: float, column: float, z: float
) -> None:
    k = CameraIntrinsics(width, 10, fx, fx, cx_fraction * width, 5.0, offset)
    u = int(column * (width - 1))
    x_mirrored = (u + offset - k.cx) * z / fx
    m = k.mirrored()
    x_seen = (width - 1 - u + offset - m.cx) * z / fx
    assert x_seen == pytest.approx(-x_mirrored, abs=1e-9)
    assert m.mirrored().cx == pytest.approx(k.cx) and (m.width, m.fx, m.cy) == (k.width, k.fx, k.cy)


@pytest.mark.parametrize("name", ["breast_2013-10-05_15-46-03-286", "david_arnaud1"])
def test_people_come_out_on_their_own_side_through_the_driver(name: str) -> None:
    c = capture(name)
    assert c.people and c.camera_height is not None and c.tilt is not None
    prior = Floor.from_mount(c.camera_height, c.tilt)
    cfg = kinect_cfg()
    found = detect(seen_through_the_driver(c, cfg), prior, cfg.detector).people
    for truth in c.people:
        nearest = min(found, key=lambda p: np.hypot(p.x - truth.x, p.y - truth.y))
        assert np.hypot(nearest.x - truth.x, nearest.y - truth.y) < 0.25, (truth, nearest)
        assert np.sign(nearest.y) == np.sign(truth.y)


def test_without_the_flip_a_person_on_the_left_comes_out_on_the_right() -> None:
    """What the switch is for: left unflipped, libfreenect2's frames put people on the wrong side."""
    c = capture("breast_2013-10-05_15-46-03-286")
    (truth,) = c.people or ()
    assert truth.y > 1.0
    cfg = kinect_cfg(mirrored=False)
    prior = Floor.from_mount(c.camera_height or 0.0, c.tilt or 0.0)
    found = detect(seen_through_the_driver(c, cfg), prior, cfg.detector).people
    assert found and all(p.y < -0.8 for p in found)


def test_diag_says_on_which_side_the_nearest_blob_is() -> None:
    """`pfd diag kinect` lets a person check the mirroring by standing to one side, in its close range."""
    c = capture("david_arnaud1")
    truth = next(p for p in c.people or () if p.y > 0)
    frame = c.frame()
    mask = np.asarray(Image.open(c.path.with_name(c.path.name.replace("_depth", "_mask"))))
    alone = np.where(mask == truth.mask_label, frame.depth_m, np.nan)  # the person on the left, nothing else
    points = optical_points(replace(frame, depth_m=alone))
    points.fields["z"] = points.fields["z"] - 0.6  # stepped 0.6 m toward the camera, into its close range
    mm = v2_depth_from_cloud(points)
    cfg = with_overrides(kinect_cfg(), robot={"camera_height": c.camera_height, "camera_tilt_deg": -6.9})
    with installed(FakeFreenect2(step=True, source=lambda sequence, t: mm)):
        report = diagnose_kinect(cfg, frames=2)
    assert report["mirrored"] is True
    blob = report["nearest_blob"]
    assert blob is not None and blob["bearing_deg"] > 0 and report["nearest_blob_side"].startswith("left")
    with installed(FakeFreenect2(step=True, source=lambda sequence, t: mm)):
        unflipped = diagnose_kinect(with_overrides(cfg, kinect={"mirrored": False}), frames=2)
    assert unflipped["nearest_blob"]["bearing_deg"] < 0 and unflipped["nearest_blob_side"].startswith("right")
