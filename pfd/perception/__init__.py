"""Perception: PCD capture reading, depth-only person detection and single-person tracking (pure, no clock)."""

from pfd.perception.detector import (
    Blob,
    BlobBox,
    PersonDetection,
    detect_people,
    nearest_blob,
)
from pfd.perception.pcd import PointCloud, depth_frame_from_pcd, parse_pcd, read_pcd
from pfd.perception.tracker import PersonTracker, TrackState

__all__ = [
    "Blob",
    "BlobBox",
    "PersonDetection",
    "PersonTracker",
    "PointCloud",
    "TrackState",
    "depth_frame_from_pcd",
    "detect_people",
    "nearest_blob",
    "parse_pcd",
    "read_pcd",
]
