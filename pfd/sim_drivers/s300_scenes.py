"""What the emulated SICK S300 sees: scenes that turn (scan number, time) into measured-value words.

A scene returns one scan's words exactly as the telegram carries them (distance in cm in bits 0-12, the
reflector bit 13, the protective-field bit 14), so a test can also hand the emulator words no geometry would
produce. The geometric scenes ray-cast with the world simulation's caster along the S300's beams: beam i at
-135 deg + 0.5 deg * i (REP-103, counter-clockwise positive), so beam 270 looks straight ahead along +x.
A scene with n < 541 values covers the first n beams, a configured sub-sector starting at -135 deg.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pfd.sim_drivers import raycast
from pfd.sim_drivers.world import S300_ANGLES

Scene = Callable[[int, float], NDArray[np.uint16]]
"""(scan_number, t) -> the telegram's measured-value words; t is seconds since the stream's first scan."""

SCAN_PERIOD_S = 0.04
"""The S300 scans (and counts its scan number up) every 40 ms."""
DISTANCE_MASK = 0x1FFF
"""Bits 0-12 of a measured value: the distance in cm."""
REFLECTOR_BIT = 0x2000
"""Bit 13 of a measured value: a reflector was seen on this beam."""
STANDBY_WORD = 0x4004
"""Every value of a scan taken in standby (4 cm, protective-field bit set)."""
RANGE_CAP_CM = 2996
"""Longest distance the scanner is known to report (29.96 m); beams with no echo are given this."""

_WALL_M = 0.2
"""Thickness of a room's walls; only their inner faces are ever hit."""
_PLANE_M = 0.5
"""Height of the scan plane; every scene object stands from the floor to twice this."""


def as_words(values: ArrayLike) -> NDArray[np.uint16]:
    """A 1-D array of measured-value words, refusing values outside 16 bits instead of wrapping them."""
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"measured values must be a 1-D array, got shape {a.shape}")
    if a.dtype != np.uint16:
        if a.size and (not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() > 0xFFFF):
            raise ValueError("measured values must be integers in 0..0xFFFF")
        a = a.astype(np.uint16)
    return a


def words_from_ranges(ranges_m: np.ndarray, reflector: np.ndarray | None = None, cap_cm: int = RANGE_CAP_CM) -> np.ndarray:
    """Ranges in metres as measured-value words, rounded to the cm.

    A beam with no echo (inf or NaN) or beyond the cap reads ``cap_cm``, the scanner's longest report, since
    the S300's own encoding of "no echo" is not documented. ``reflector`` (booleans) sets bit 13 per beam.
    """
    if not 0 <= cap_cm <= DISTANCE_MASK:
        raise ValueError(f"cap_cm must be within 0..{DISTANCE_MASK}, got {cap_cm}")
    r = np.asarray(ranges_m, dtype=float)
    with np.errstate(invalid="ignore"):
        if np.any(r < 0):
            raise ValueError("ranges must not be negative")
        cm = np.rint(r * 100.0)
        cm[~(cm <= cap_cm)] = cap_cm  # NaN fails the comparison too
    words = cm.astype(np.uint16)
    if reflector is not None:
        words[np.broadcast_to(np.asarray(reflector, dtype=bool), words.shape)] |= REFLECTOR_BIT
    return words


def _frozen(words: NDArray[Any]) -> NDArray[np.uint16]:
    words = as_words(words).copy()
    words.setflags(write=False)
    return words


def _beams(n: int) -> NDArray[np.float64]:
    if not 1 <= n <= len(S300_ANGLES):
        raise ValueError(f"a ray-cast scene has 1..{len(S300_ANGLES)} beams, got {n}")
    return S300_ANGLES[:n]


def _room_prisms(width_m: float, length_m: float) -> raycast.Prisms:
    """Walls enclosing [-length/2, length/2] x [-width/2, width/2]; the room's length runs along +x."""
    if width_m <= 0 or length_m <= 0:
        raise ValueError(f"a room needs a positive width and length, got {width_m} x {length_m} m")
    hx, hy, d = length_m / 2, width_m / 2, _WALL_M
    walls = [
        [(hx, -hy - d), (hx + d, -hy - d), (hx + d, hy + d), (hx, hy + d)],  # ahead
        [(-hx - d, -hy - d), (-hx, -hy - d), (-hx, hy + d), (-hx - d, hy + d)],  # behind
        [(-hx, hy), (hx, hy), (hx, hy + d), (-hx, hy + d)],  # left
        [(-hx, -hy - d), (hx, -hy - d), (hx, -hy), (-hx, -hy)],  # right
    ]
    return raycast.Prisms.from_polygons(walls, 0.0, 2 * _PLANE_M)


def _cast(objects: raycast.Scene, origin: tuple[float, float], beams: NDArray[np.float64]) -> NDArray[np.float64]:
    return raycast.cast_scan(origin, 0.0, beams, _PLANE_M, objects, np.inf)


def constant_scene(distance_cm: int, n: int = 541) -> Scene:
    """Every beam at the same distance: the simplest stream, and the one of the reference byte vectors."""
    if not 0 <= distance_cm <= DISTANCE_MASK:
        raise ValueError(f"distance_cm must be within 0..{DISTANCE_MASK}, got {distance_cm}")
    words = _frozen(np.full(n, distance_cm, dtype=np.uint16))
    return lambda scan_number, t: words


def room_scene(width_m: float, length_m: float, x: float = 0.0, y: float = 0.0, n: int = 541) -> Scene:
    """The scanner at (x, y) in an empty rectangular room centred on the origin, facing along its length (+x)."""
    if not (abs(x) < length_m / 2 and abs(y) < width_m / 2):
        raise ValueError(f"the scanner at ({x}, {y}) is outside the {width_m} x {length_m} m room")
    objects = raycast.Scene(_room_prisms(width_m, length_m))
    words = _frozen(words_from_ranges(_cast(objects, (x, y), _beams(n))))
    return lambda scan_number, t: words


def person_scene(
    path: Callable[[float], tuple[float, float]], radius_m: float = 0.2, room: tuple[float, float] | None = None
) -> Scene:
    """A person (a vertical cylinder) at ``path(t)`` in the scanner's frame, optionally in a room
    ``(width, length)`` centred on the scanner; the person hides whatever is behind them."""
    if radius_m <= 0:
        raise ValueError(f"radius_m must be positive, got {radius_m}")
    prisms = _room_prisms(*room) if room is not None else raycast.Prisms.from_polygons([], 0.0, 0.0)
    radii, bottom, top = np.array([radius_m]), np.zeros(1), np.full(1, 2 * _PLANE_M)
    beams = _beams(len(S300_ANGLES))

    def scene(scan_number: int, t: float) -> NDArray[np.uint16]:
        person = raycast.Ellipses.circles(np.array([path(t)], dtype=float), radii, bottom, top)
        return words_from_ranges(_cast(raycast.Scene(prisms, person), (0.0, 0.0), beams))

    return scene


def replay_scene(words: Sequence[np.ndarray]) -> Scene:
    """Recorded scans played back at 25 Hz (by time, so scans the line had no room for are skipped), looping."""
    frames = [_frozen(w) for w in words]
    if not frames:
        raise ValueError("replay_scene needs at least one recorded scan")
    return lambda scan_number, t: frames[round(t / SCAN_PERIOD_S) % len(frames)]
