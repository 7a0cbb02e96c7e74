"""What the daemon is doing, as one state an operator (and systemd's STATUS=) can read.

STARTING -> HOMING -> WAITING_FOR_PERSON -> FOLLOWING <-> SEARCHING (-> LOST after tracking.search_s;
back to FOLLOWING when the target is found again; -> WAITING_FOR_PERSON on release), and
SAFE_STOP from any state while the base is held at zero for safety (a stale scan or odometry, a base error or e-stop, a lost localization,
a loop that overran badly, shutdown). SAFE_STOP ends by itself when the reason clears: the state is
derived afresh at every tick from that tick's outputs, so it can never stick in a state the inputs no
longer justify. Pure: time is an argument.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from pfd.pipeline import TickOutputs

WAITING_HOW = "stand still in front of the robot for a moment, or send `pfd follow`"


class DaemonState(str, Enum):
    STARTING = "starting"
    HOMING = "homing"
    WAITING_FOR_PERSON = "waiting_for_person"
    FOLLOWING = "following"
    STALLED = "stalled"
    SEARCHING = "searching"
    LOST = "lost"
    SAFE_STOP = "safe_stop"


@dataclass(frozen=True)
class StateChange:
    """A transition: when, from what, to what, and why (the stop reason, the device being waited for...)."""

    t: float
    state: DaemonState
    previous: DaemonState
    reason: str

    def describe(self) -> str:
        """One line for systemd's STATUS= and the log."""
        return f"{self.state.value}: {self.reason}" if self.reason else self.state.value


class StateMachine:
    """Tracks the daemon's state; each method returns the change it made, or None."""

    def __init__(self, t: float = 0.0) -> None:
        self.state = DaemonState.STARTING
        self.reason = "connecting the devices"
        self.since = t

    def _go(self, t: float, state: DaemonState, reason: str = "") -> StateChange | None:
        if state == self.state and reason == self.reason:
            return None
        change = StateChange(t, state, self.state, reason)
        if state != self.state:
            self.since = t
        self.state, self.reason = state, reason
        return change

    def waiting_for(self, t: float, what: str) -> StateChange | None:
        """Still starting: ``what`` is the device (and the error) the start waits on."""
        return self._go(t, DaemonState.STARTING, what)

    def shutting_down(self, t: float, why: str) -> StateChange | None:
        return self._go(t, DaemonState.SAFE_STOP, why)

    def tick(self, t: float, out: TickOutputs, pan_homed: bool) -> StateChange | None:
        """The state after a control tick with outputs ``out``."""
        if out.stop_reason:
            return self._go(t, DaemonState.SAFE_STOP, out.stop_reason)
        if not pan_homed:
            return self._go(t, DaemonState.HOMING, "finding the pan axis's zero")
        if out.engagement == "idle":
            return self._go(t, DaemonState.WAITING_FOR_PERSON, WAITING_HOW)
        if out.engagement == "searching":
            return self._go(t, DaemonState.SEARCHING, "target out of sight: driving on along their path to look for them; only they are taken up again")
        if out.engagement == "lost":
            return self._go(t, DaemonState.LOST, "target not found: stopped, waiting for them to come back into view (or `pfd release`)")
        if out.mode == "stalled":
            return self._go(t, DaemonState.STALLED, "held up: the laser keeps the robot under 5 cm/s and no arc leads past the obstacle")
        return self._go(t, DaemonState.FOLLOWING)
