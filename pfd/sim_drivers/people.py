"""Simulated people built of parts: legs, torso, arms, neck and head as vertical elliptic cylinders.

A person is given by where they stand, which way they face (their walking direction), their stature H, a
gait phase, how far into a walking swing they are and a pose (arms down or out). Their parts are vertical
2.5-D primitives (:class:`~pfd.sim_drivers.raycast.Ellipses`) that both renderers ray-cast: two legs from
the floor to the hip that swing fore and aft with the gait (so the laser at 0.24 m sees two legs, not one
disc, and a standing person's two legs side by side), a torso wider than it is deep across the heading, two
arms beside it swinging opposite to the legs (or held out sideways at shoulder height), a neck and a head.

The proportions are fractions of H from the standard anthropometric segment ratios (Drillis and Contini's,
as tabulated in Winter, *Biomechanics and Motor Control of Human Movement*: hip 0.530 H, shoulder 0.818 H,
chin 0.870 H, wrist 0.485 H, fingertip 0.377 H, shoulder width 0.259 H, hip width 0.191 H), with an arm span
equal to the stature and body depths and limb radii from adult anthropometric surveys expressed in H.

Everything is computed for all people in one vectorised call; :class:`Crowd` holds what does not move.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pfd.geometry import FloatArray
from pfd.sim_drivers.raycast import MATERIAL_DARK, MATERIAL_HAIR, MATERIAL_PLAIN, Ellipses

DEFAULT_HEIGHT = 1.75
"""Stature of a person whose height is not given or drawn (m)."""
RANDOM_HEIGHTS = (1.50, 1.95)
"""Statures drawn for people whose course does not give them are uniform in this range (m)."""
HEIGHT_LIMITS = (1.0, 2.2)
"""A course may give statures in this range (m)."""

HIP_HEIGHT = 0.530
"""Top of the legs (greater trochanter), fraction of H."""
SHOULDER_HEIGHT = 0.818
"""Top of the torso and of the arms (acromion), fraction of H."""
CHIN_HEIGHT = 0.870
"""Top of the neck, bottom of the head, fraction of H."""
HAND_HEIGHT = 0.450
"""A hanging arm ends at the middle of the hand, between the wrist (0.485 H) and the fingertips (0.377 H)."""
SHOULDER_WIDTH = 0.259
"""Width across the shoulders, upper arms included, fraction of H."""
HIP_WIDTH = 0.191
"""Width across the hips, fraction of H: the legs stand side by side within it."""
CHEST_DEPTH = 0.13
"""Front-to-back depth of the torso, fraction of H (about 0.23 m for 1.75 m)."""
ARM_SPAN = 1.0
"""Fingertip to fingertip with the arms held out, fraction of H (the span about equals the stature)."""
LEG_RADIUS = 0.037
"""Radius of a leg, fraction of H (0.065 m for 1.75 m: a calf at the laser's plane, a thigh's core above)."""
ARM_RADIUS = 0.023
"""Radius of an arm, fraction of H (0.04 m)."""
NECK_RADIUS = 0.029
"""Radius of the neck, fraction of H (0.05 m)."""
HEAD_RADIUS = 0.054
"""Radius of the head, fraction of H (0.095 m: between half the head's breadth and half its length)."""
LEG_SWING = 0.10
"""A leg's largest fore-aft offset while walking, fraction of H (0.175 m: the shins of 0.6 m steps at the laser's plane)."""
ARM_SWING = 0.05
"""A hanging arm's largest fore-aft offset while walking, fraction of H, opposite to the leg on its side."""
ARM_OUT_THICKNESS = 2 * ARM_RADIUS
"""An arm held out is a horizontal ellipse this thick (fraction of H) just below the shoulder's top."""

PART_NAMES = ("left leg", "right leg", "torso", "left arm", "right arm", "neck", "head")
"""The parts of every person, in the order :meth:`Crowd.parts` gives them."""
PARTS = len(PART_NAMES)
_LEGS, _TORSO, _ARMS, _NECK, _HEAD = [0, 1], 2, [3, 4], 5, 6

_ARM_LATERAL = SHOULDER_WIDTH / 2 - ARM_RADIUS
"""Hanging arms' centres, either side of the centre line (fraction of H): their outer sides at the shoulder width."""
_ARM_OUT_ROOT = _ARM_LATERAL
"""An arm held out starts at the shoulder joint ..."""
_ARM_OUT_HALF = (ARM_SPAN / 2 - _ARM_OUT_ROOT) / 2
"""... and is an ellipse this long (semi-axis, fraction of H) reaching the fingertips at half the span."""

# Per part, in H: lateral offset (left +), fore-aft swing per unit of swing * cos(phase), semi-axis across the
# heading, semi-axis along it, bottom and top.
_LATERAL = np.array([HIP_WIDTH / 2 - LEG_RADIUS, -(HIP_WIDTH / 2 - LEG_RADIUS), 0.0, _ARM_LATERAL, -_ARM_LATERAL, 0.0, 0.0])
_SWING = np.array([LEG_SWING, -LEG_SWING, 0.0, -ARM_SWING, ARM_SWING, 0.0, 0.0])
_ACROSS = np.array([LEG_RADIUS, LEG_RADIUS, _ARM_LATERAL, ARM_RADIUS, ARM_RADIUS, NECK_RADIUS, HEAD_RADIUS])
_ALONG = np.array([LEG_RADIUS, LEG_RADIUS, CHEST_DEPTH / 2, ARM_RADIUS, ARM_RADIUS, NECK_RADIUS, HEAD_RADIUS])
_BOTTOM = np.array([0.0, 0.0, HIP_HEIGHT, HAND_HEIGHT, HAND_HEIGHT, SHOULDER_HEIGHT, CHIN_HEIGHT])
_TOP = np.array([HIP_HEIGHT, HIP_HEIGHT, SHOULDER_HEIGHT, SHOULDER_HEIGHT, SHOULDER_HEIGHT, CHIN_HEIGHT, 1.0])
_FOOTPRINT = np.array([True, True, True, True, True, False, False])
"""The parts a robot's base can touch: legs, torso and hanging arms (the neck and head are within the torso's
footprint, and arms held out are above the robot)."""


def random_height(seed: int, key: tuple[int, ...]) -> float:
    """A stature uniform in RANDOM_HEIGHTS from its own stream of ``seed``, named by ``key`` (so that adding
    one person to a course does not change anyone else's)."""
    return float(np.random.default_rng([seed, *key]).uniform(*RANDOM_HEIGHTS))


def footprint_radius(height: float, walking: bool = True) -> float:
    """How far (m) the parts a robot can touch reach from a person's position (legs swinging if ``walking``)."""
    swing = _SWING if walking else 0.0
    return float(height * np.max(np.hypot(_LATERAL, swing) + np.maximum(_ACROSS, _ALONG), where=_FOOTPRINT, initial=0.0))


def extent_radius(height: float, arms_out: bool = False, walking: bool = True) -> float:
    """How far (m) any part of a person reaches from their position."""
    reach = footprint_radius(height, walking) / height
    if arms_out:
        reach = max(reach, ARM_SPAN / 2)
    return float(height * reach)


def shoulder_width(height: float, arms_out: bool = False) -> float:
    """A person's full width across the heading (m): the shoulders, or the arm span with the arms out."""
    return height * (ARM_SPAN if arms_out else SHOULDER_WIDTH)


@dataclass(frozen=True, eq=False)
class Crowd:
    """The people of a world: their statures, poses and materials, and the parts' shapes that follow from them.

    ``arms_out`` holds a person's arms out sideways at shoulder height (they do not swing); ``dark_hair`` makes
    the head MATERIAL_HAIR, ``dark_clothes`` the legs, torso and arms MATERIAL_DARK (both lose returns in the
    depth camera).
    """

    heights: FloatArray  # (N,)
    lateral: FloatArray  # (N, PARTS) m
    swing: FloatArray  # (N, PARTS) m
    across: FloatArray  # (N * PARTS,) m
    along: FloatArray
    bottom: FloatArray
    top: FloatArray
    material: NDArray[np.int8]
    footprint: NDArray[np.bool_]  # (N * PARTS,)

    @classmethod
    def of(cls, heights: ArrayLike, arms_out: ArrayLike = False, dark_hair: ArrayLike = True, dark_clothes: ArrayLike = False) -> Crowd:
        h = np.asarray(heights, dtype=float).reshape(-1)
        n = len(h)
        out, hair, dark = (np.broadcast_to(np.asarray(x, dtype=bool), (n,)) for x in (arms_out, dark_hair, dark_clothes))
        col = h[:, None]
        lateral, swing = _LATERAL * col, _SWING * col
        across, along = _ACROSS * col, _ALONG * col
        bottom, top = _BOTTOM * col, _TOP * col
        for side, arm in zip((1.0, -1.0), _ARMS):
            lateral[out, arm] = side * (_ARM_OUT_ROOT + _ARM_OUT_HALF) * h[out]
            swing[out, arm] = 0.0
            across[out, arm] = _ARM_OUT_HALF * h[out]
            bottom[out, arm] = (SHOULDER_HEIGHT - ARM_OUT_THICKNESS) * h[out]
        material = np.full((n, PARTS), MATERIAL_PLAIN, dtype=np.int8)
        material[dark, :_NECK] = MATERIAL_DARK
        material[hair, _HEAD] = MATERIAL_HAIR
        footprint = np.broadcast_to(_FOOTPRINT, (n, PARTS)).copy()
        footprint[np.ix_(out, np.array(_ARMS))] = False
        return cls(  # type: ignore[call-arg]  # mypy cannot count the fields the generators fill
            *(_frozen(x) for x in (h, lateral, swing)),
            *(_frozen(x.reshape(-1)) for x in (across, along, bottom, top)),
            _frozen(material.reshape(-1), np.int8),
            _frozen(footprint.reshape(-1), np.bool_),
        )

    def __len__(self) -> int:
        return len(self.heights)

    def parts(self, x: ArrayLike, y: ArrayLike, heading: ArrayLike, phase: ArrayLike = 0.0, swing: ArrayLike = 0.0) -> Ellipses:
        """Everyone's parts (N * PARTS, person after person) with person i at (x[i], y[i]) facing ``heading[i]``
        (rad), ``swing[i]`` of the way into a walking swing (0 standing still, 1 walking) at gait ``phase[i]``
        (rad): 0 when the left leg (and the right arm) is furthest forward."""
        n = len(self)
        x, y, heading, phase, swing = (np.asarray(v) if getattr(v, "shape", None) == (n,) else np.broadcast_to(np.asarray(v, dtype=float), (n,)) for v in (x, y, heading, phase, swing))
        c, s = np.cos(heading), np.sin(heading)
        fore = self.swing * (swing * np.cos(phase))[:, None]
        cx = x[:, None] + (fore * c[:, None] - self.lateral * s[:, None])
        cy = y[:, None] + (fore * s[:, None] + self.lateral * c[:, None])
        return Ellipses(cx.reshape(-1), cy.reshape(-1), np.repeat(-s, PARTS), np.repeat(c, PARTS), self.across, self.along, self.bottom, self.top, self.material)


def _frozen(a: ArrayLike, dtype: type = float) -> NDArray[Any]:
    out: NDArray[Any] = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


def standing_people(positions: ArrayLike, headings: ArrayLike = 0.0, heights: ArrayLike | None = None) -> Ellipses:
    """The parts of people standing still at ``positions`` (N, 2), facing ``headings``, of ``heights``
    (DEFAULT_HEIGHT if not given), arms down, dark-haired."""
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    h = np.full(len(p), DEFAULT_HEIGHT) if heights is None else np.broadcast_to(np.asarray(heights, dtype=float), (len(p),))
    return Crowd.of(h).parts(p[:, 0], p[:, 1], headings)


def group_positions(position: ArrayLike, heading: float, count: int, spacing: float) -> FloatArray:
    """Where ``count`` people standing shoulder to shoulder stand: in a row across ``heading``, ``spacing``
    apart centre to centre, centred on ``position`` (from their right to their left)."""
    offsets = (np.arange(count) - (count - 1) / 2) * spacing
    left = np.array([-math.sin(heading), math.cos(heading)])
    return np.asarray(position, dtype=float).reshape(2) + offsets[:, None] * left
