"""`pfd diag kinect`: the Kinects on the USB bus, then frame rate, drops, depth and people from the configured camera."""

from __future__ import annotations

import errno
import math
from typing import Any

import numpy as np

from pfd.config import PfdConfig
from pfd.drivers.kinect import KinectCamera, KinectFrame
from pfd.errors import DeviceTimeoutError, MissingExtraError
from pfd.extras import require
from pfd.log import get_logger
from pfd.perception.close_range import nearest_blob
from pfd.perception.detector import detect
from pfd.perception.floor import Floor

log = get_logger("diag.kinect")

MICROSOFT = 0x045E
KINECT_PARTS: dict[int, tuple[str, str]] = {
    0x02AE: ("Kinect v1", "camera"),
    0x02B0: ("Kinect v1", "motor"),
    0x02AD: ("Kinect v1", "audio"),
    0x02C4: ("Kinect v2", "sensor"),
    0x02D8: ("Kinect v2", "sensor"),
    0x02D9: ("Kinect v2", "hub"),
}
"""USB product ids of Microsoft's Kinects (vendor 045e), as libfreenect's and libfreenect2's udev rules list them."""
V2_SENSORS = (0x02C4, 0x02D8)
SPEEDS = {1: "low", 2: "full", 3: "high", 4: "super", 5: "super+"}
"""libusb's speed codes; the Kinect v2 sensor needs "super" (USB 3)."""
FIRST_FRAME_TIMEOUT_S = 5.0
"""A Kinect v2 takes a second or two from opening to its first depth frame."""

_UDEV_HINT = {
    "Kinect v1": "install libfreenect's platform/linux/udev/51-kinect.rules into /etc/udev/rules.d/",
    "Kinect v2": "install libfreenect2's platform/linux/udev/90-kinect2.rules into /etc/udev/rules.d/",
}


def list_usb_kinects() -> list[dict[str, Any]]:
    """The Kinect parts on the USB bus (bus, address, speed, whether this user can open them, a hint if not).

    Without a usable libusb backend the list is empty and a note is logged; this never raises.
    """
    devices, note = scan_usb()
    if note:
        log.warning("usb_scan_unavailable", note=note)
    return devices


def scan_usb() -> tuple[list[dict[str, Any]], str]:
    """:func:`list_usb_kinects` and the note explaining an empty list that says nothing about the bus."""
    try:
        usb = require("usb.core", "listing the USB bus")
    except MissingExtraError as exc:
        return [], f"{exc}, so the USB bus was not listed"
    try:
        found = list(usb.find(find_all=True, idVendor=MICROSOFT) or [])
    except usb.NoBackendError:
        return [], "no libusb backend for pyusb (apt install libusb-1.0-0), so the USB bus was not listed"
    except (usb.USBError, OSError) as exc:
        return [], f"listing the USB bus failed ({exc})"
    devices = [_describe(dev) for dev in found if int(dev.idProduct) in KINECT_PARTS]
    return sorted(devices, key=lambda d: (d["bus"], d["address"])), ""


def _describe(dev: Any) -> dict[str, Any]:
    product = int(dev.idProduct)
    model, part = KINECT_PARTS[product]
    speed = SPEEDS.get(int(getattr(dev, "speed", 0) or 0), "unknown")
    openable, hint = _can_open(dev, model)
    if product in V2_SENSORS and speed in ("low", "full", "high"):
        usb3 = "the Kinect v2 needs a USB 3 port (Intel or NEC controller, not ASMedia); it is on a USB 2 link"
        hint = f"{hint}; {usb3}" if hint else usb3
    if model == "Kinect v1" and part == "camera":
        note = "pfd reads a Kinect v2 only: this Kinect v1 cannot be used by the kinect2 backend"
        hint = f"{hint}; {note}" if hint else note
    return {
        "model": model,
        "part": part,
        "vendor_id": f"{int(dev.idVendor):04x}",
        "product_id": f"{product:04x}",
        "bus": int(dev.bus),
        "address": int(dev.address),
        "speed": speed,
        "openable": openable,
        "hint": hint,
    }


def _can_open(dev: Any, model: str) -> tuple[bool | None, str]:
    """Read a string descriptor, which needs the device opened: (True, ""), (False, udev hint), (None, why unknown)."""
    usb = require("usb.core", "opening a USB device")  # listed by scan_usb, so there
    try:
        dev.serial_number  # noqa: B018 - the read is the test
    except usb.USBError as exc:
        if exc.errno in (errno.EACCES, errno.EPERM):
            return False, _permission_hint(model)
        return None, f"could not open it ({exc})"
    except ValueError:  # pyusb's "The device has no langid": string reads denied, in practice permissions
        return False, _permission_hint(model)
    except NotImplementedError as exc:  # pyusb on a libusb backend that cannot read string descriptors
        return None, f"this platform cannot tell ({exc})"
    return True, ""


def _permission_hint(model: str) -> str:
    return (
        f"this user may not open it: {_UDEV_HINT[model]}, run `sudo udevadm control --reload-rules && "
        "sudo udevadm trigger`, then replug the Kinect"
    )


def diagnose_kinect(cfg: PfdConfig, *, frames: int = 30) -> dict[str, Any]:
    """Read ``frames`` frames from the camera ``cfg.kinect`` describes and report on them (JSON-ready).

    Raises a DeviceError (or a ConfigError for a bad replay path) with one line saying what to check.
    """
    k = cfg.kinect
    usb, note = scan_usb() if k.backend == "kinect2" else ([], "")
    report: dict[str, Any] = {"ok": False, "backend": k.backend, "usb": usb}
    if note:
        report["usb_note"] = note
    with KinectCamera(cfg) as camera:
        try:
            got = [camera.read(max(FIRST_FRAME_TIMEOUT_S, k.timeout_s))]
        except DeviceTimeoutError as exc:
            raise DeviceTimeoutError(f"{exc} (no frame in {max(FIRST_FRAME_TIMEOUT_S, k.timeout_s):.1f} s after opening)") from None
        got += [camera.read(max(1.0, k.timeout_s)) for _ in range(max(0, frames - 1))]
        health = camera.health()
        intrinsics = camera.intrinsics
    last = got[-1]
    elapsed = got[-1].t - got[0].t
    report.update(
        serial=health.serial,
        pipeline=health.pipeline,
        replay_path=k.replay_path if k.backend == "replay" else None,
        mirrored=k.mirrored if k.backend == "kinect2" else None,
        frames=len(got),
        fps=round((len(got) - 1) / elapsed, 2) if elapsed > 0 else 0.0,
        dropped_frames=health.dropped_frames,
        repeated_frames=health.repeated_frames,
        timeouts=health.timeouts,
        frame_interval_ms=None if health.frame_interval_ms is None else round(health.frame_interval_ms, 2),
        latency_ms=None if health.latency_ms is None else round(health.latency_ms, 1),
        arrival_jitter_ms=None if health.arrival_jitter_ms is None else round(health.arrival_jitter_ms, 2),
        intrinsics=None if intrinsics is None else {
            "width": intrinsics.width, "height": intrinsics.height, "fx": round(intrinsics.fx, 3), "fy": round(intrinsics.fy, 3),
            "cx": round(intrinsics.cx, 3), "cy": round(intrinsics.cy, 3), "pixel_offset": intrinsics.pixel_offset,
        },
        **_depth_stats(last),
        **_people(last, cfg),
    )
    report["ok"] = report["valid_fraction"] > 0
    return report


def _depth_stats(frame: KinectFrame) -> dict[str, Any]:
    depth = frame.depth_m
    valid = depth[np.isfinite(depth)]
    if not valid.size:
        return {"valid_fraction": 0.0, "depth_m": {"min": None, "max": None, "median": None}}
    return {
        "valid_fraction": round(valid.size / depth.size, 4),
        "depth_m": {"min": round(float(valid.min()), 3), "max": round(float(valid.max()), 3), "median": round(float(np.median(valid)), 3)},
    }


def _people(frame: KinectFrame, cfg: PfdConfig) -> dict[str, Any]:
    """What the detector sees in the frame, the floor it fitted from the configured mount (camera height and
    tilt), and the nearest blob for close range: a fitted floor far from the mount's says the mount is off."""
    found = detect(frame, Floor.from_mount(cfg.robot.camera_height, cfg.robot.camera_tilt), cfg.detector)
    people = found.people
    blob = nearest_blob(frame, cfg.detector, tilt=found.floor.tilt)
    return {
        "floor": found.floor.as_json(),
        "floor_fit": found.floor.describe(),
        "people": [
            {
                "x": round(p.x, 3),
                "y": round(p.y, 3),
                "range": round(p.range, 3),
                "bearing_deg": round(math.degrees(p.bearing), 2),
                "height": round(p.height, 3),
                "points": p.n_points,
                "score": round(p.score, 3),
            }
            for p in people
        ],
        "nearest_blob": None if blob is None else blob.as_json(),
        "nearest_blob_side": None if blob is None else _side(blob.bearing),
    }


def _side(bearing: float) -> str:
    """Where the nearest blob is, said so that a person standing to one side can check the image's mirroring."""
    side = "left" if bearing > 0 else "right"
    return (
        f"{side} of the camera's axis (bearing {math.degrees(bearing):+.1f} deg): standing to the camera's left must "
        "read left; if it reads right, the images are mirrored (check kinect.mirrored)"
    )
