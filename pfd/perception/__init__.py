"""Perception: the floor, depth-only person detection and single-person tracking (pure, no clock)."""

from pfd.perception.close_range import Blob, BlobBox, nearest_blob
from pfd.perception.detector import Detections, PersonDetection, Rejection, detect, detect_people
from pfd.perception.floor import Floor, fit_floor
from pfd.perception.tracker import PersonTracker, TrackState

__all__ = [
    "Blob",
    "BlobBox",
    "Detections",
    "Floor",
    "PersonDetection",
    "PersonTracker",
    "Rejection",
    "TrackState",
    "detect",
    "detect_people",
    "fit_floor",
    "nearest_blob",
]
