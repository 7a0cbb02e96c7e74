"""Single-target person tracker on the floor of the global frame F0.

A constant-velocity Kalman filter (state x, y, vx, vy) with gated nearest-neighbour association. The
gate is centred on the prediction and widens with the time since the last associated detection, at most
as fast as a person can walk, so a bystander passing close by does not take over and the tracker never
jumps to a detection the target could not have reached. After ``loss_timeout_s`` without an associated
detection the track is lost (one event per loss); it keeps coasting with decaying velocity and is taken
up again by a detection in the gate, which goes on growing at walking speed while the track is lost.
Whom to follow is not the tracker's choice: :meth:`PersonTracker.start` begins a track where the caller
says (:mod:`pfd.perception.engagement` decides), and :meth:`PersonTracker.release` ends it. Time is always
an argument: the tracker never reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from pfd.config import TrackingConfig
from pfd.geometry import FloatArray

MAX_WALKING_SPEED = 1.5
"""The gate grows by this much per second without an associated detection (m/s)."""

MAX_GATE = 3.0
"""While tracked, the gate never grows beyond this radius (m)."""

LOST_MAX_GATE = 8.0
"""While lost, the gate grows up to this radius (m): a person walking on is found again some seconds later
(the caller narrows the candidates to those who match the target)."""

LOST_VELOCITY_DECAY_S = 1.0
"""Once lost, the estimated velocity decays with this time constant (s): a lost person is assumed to stop."""

INITIAL_SPEED_STD = 1.0
"""Standard deviation of each velocity component of a new track (m/s): it may start walking any way."""

_H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


@dataclass(frozen=True, eq=False)
class TrackState:
    """The tracker's output after one depth frame.

    ``position`` is the estimate at ``t`` (a prediction when ``measured`` is False), None without a track.
    ``time_since_update`` is the time since the last associated detection (inf without a track).
    ``track_id`` is 0 before the first track and grows by one on every new one. ``detection`` is the index
    of the detection the track took in this update (None when it took none).
    """

    t: float
    position: FloatArray | None
    velocity: FloatArray
    time_since_update: float
    lost: bool
    track_id: int
    loss_events: int
    measured: bool
    detection: int | None = None


def _transition(dt: float, lost: bool) -> FloatArray:
    """State transition over dt: constant velocity, or velocity decaying towards 0 while lost."""
    if lost:
        decay = math.exp(-dt / LOST_VELOCITY_DECAY_S)
        gain = LOST_VELOCITY_DECAY_S * (1.0 - decay)
    else:
        decay, gain = 1.0, dt
    return np.array([[1.0, 0.0, gain, 0.0], [0.0, 1.0, 0.0, gain], [0.0, 0.0, decay, 0.0], [0.0, 0.0, 0.0, decay]])


def _process_noise(dt: float, sigma_a: float) -> FloatArray:
    """White acceleration of standard deviation sigma_a (m/s^2) held over dt: the position gains it * dt^2 / 2
    and the velocity it * dt (the discrete white-noise-acceleration model)."""
    a, b, c = dt**4 / 4.0, dt**3 / 2.0, dt**2
    return sigma_a * sigma_a * np.array([[a, 0.0, b, 0.0], [0.0, a, 0.0, b], [b, 0.0, c, 0.0], [0.0, b, 0.0, c]])


class PersonTracker:
    """Follows one person through F0 detections; one :meth:`update` per depth frame."""

    def __init__(self, cfg: TrackingConfig) -> None:
        self._cfg = cfg
        self._x: FloatArray | None = None  # state at self._t
        self._p = np.zeros((4, 4))
        self._t = 0.0
        self._t_measured = 0.0
        self._lost = False
        self._track_id = 0
        self._loss_events = 0

    @property
    def loss_events(self) -> int:
        """Loss-of-track events so far."""
        return self._loss_events

    @property
    def tracking(self) -> bool:
        """Whether there is a track (held or lost) to update."""
        return self._x is not None

    def gate(self, t: float) -> float:
        """Association radius around the prediction at time t (m)."""
        elapsed = max(0.0, t - self._t_measured) if self._x is not None else 0.0
        return min(self._cfg.gate_m + MAX_WALKING_SPEED * elapsed, LOST_MAX_GATE if self._lost else MAX_GATE)

    def predict(self, t: float) -> FloatArray | None:
        """Predicted position at time t (for pan control between frames), None without a track."""
        if self._x is None:
            return None
        x, _ = self._propagate(t)
        return x[:2].copy()

    def start(self, t: float, position_f0: ArrayLike) -> TrackState:
        """Begin a new track (a new identity) on a person at ``position_f0``, standing still for all we know."""
        m = self._cfg.measurement_noise
        x, y = (float(v) for v in np.asarray(position_f0, dtype=float).reshape(2))
        self._x = np.array([x, y, 0.0, 0.0])
        self._p = np.diag([m * m, m * m, INITIAL_SPEED_STD**2, INITIAL_SPEED_STD**2])
        self._t = self._t_measured = float(t)
        self._lost = False
        self._track_id += 1
        return self._state(float(t), True)

    def release(self) -> None:
        """End the track: nobody is followed until :meth:`start` (the loss events are kept)."""
        self._x = None
        self._lost = False

    def update(self, t: float, detections_f0: ArrayLike) -> TrackState:
        """Take in the detections of the frame taken at ``t`` (an (N, 2) array in F0, N may be 0)."""
        t = float(t)
        dets = np.asarray(detections_f0, dtype=float).reshape(-1, 2)
        if self._x is None:
            return self._state(t, False)
        self._x, self._p = self._propagate(t)
        self._t = max(t, self._t)
        chosen = self._associate(t, dets)
        if chosen is not None:
            self._correct(dets[chosen])
            self._t_measured = self._t
            self._lost = False
        elif not self._lost and t - self._t_measured >= self._cfg.loss_timeout_s - 1e-9:
            self._lost = True
            self._loss_events += 1
        return self._state(t, chosen is not None, chosen)

    # --- internals -----------------------------------------------------------------------------

    def _propagate(self, t: float) -> tuple[FloatArray, FloatArray]:
        """State and covariance moved to time t (never backwards: a late frame is taken as current)."""
        assert self._x is not None
        dt = max(0.0, t - self._t)
        f = _transition(dt, self._lost)
        return f @ self._x, f @ self._p @ f.T + _process_noise(dt, self._cfg.process_noise)

    def _associate(self, t: float, dets: FloatArray) -> int | None:
        """The index of the (finite) detection nearest to the prediction, if it lies inside the gate."""
        assert self._x is not None
        with np.errstate(invalid="ignore"):
            dist = np.hypot(*(dets - self._x[:2]).T)
        dist = np.where(np.isfinite(dist), dist, np.inf)  # NaN rows: people the caller hides
        if not np.isfinite(dist).any():
            return None
        best = int(np.argmin(dist))
        return best if dist[best] <= self.gate(t) else None

    def _correct(self, z: FloatArray) -> None:
        assert self._x is not None
        r = self._cfg.measurement_noise**2 * np.eye(2)
        s = _H @ self._p @ _H.T + r
        k = self._p @ _H.T @ np.linalg.inv(s)
        self._x = self._x + k @ (z - _H @ self._x)
        i_kh = np.eye(4) - k @ _H
        self._p = i_kh @ self._p @ i_kh.T + k @ r @ k.T  # Joseph form: stays symmetric positive definite

    def _state(self, t: float, measured: bool, detection: int | None = None) -> TrackState:
        if self._x is None:
            return TrackState(t, None, np.zeros(2), math.inf, False, self._track_id, self._loss_events, False)
        return TrackState(
            t=t,
            position=self._x[:2].copy(),
            velocity=self._x[2:].copy(),
            time_since_update=max(0.0, t - self._t_measured),
            lost=self._lost,
            track_id=self._track_id,
            loss_events=self._loss_events,
            measured=measured,
            detection=detection,
        )
