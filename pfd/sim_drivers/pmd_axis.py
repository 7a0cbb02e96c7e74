"""What the emulated PMD chip's axes do between commands: profiles, servo following, mechanics, events.

The Biclops emulator core owns the wire protocol; this module owns the passing of time. It works in closed
form (constant-acceleration trajectory segments, an exact first-order lag) and finds the instants at which
something discrete happens (a home-sensor edge, a position error beyond the limit, a breakpoint) by
bisection, so a simulated second costs a handful of evaluations instead of 5000 chip cycles. Positions are
encoder counts held as floats and time is seconds; the 16.16 fixed-point profile words are converted once,
when an Update loads them.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial

from pfd.drivers.pmd.tables import (
    Activity,
    BreakpointAction,
    BreakpointTrigger,
    Event,
    ProfileMode,
    Signal,
)

FIXED_ONE = 65536.0
"""Scale of the 16.16 fixed-point velocity and acceleration words."""
_EPS = 1e-9
"""Counts: a trajectory closer than this to its target is there."""
_SETTLED = 0x0080
_POSITION_CAPTURE = 0x0200
_TRIGGER_TIME = 7

BUFFERED = (
    "position", "velocity", "acceleration", "deceleration", "jerk", "start_velocity", "gear_ratio",
    "profile_mode", "stop_mode", "kp", "ki", "kd", "kvff", "kaff", "kout", "integration_limit",
    "error_limit", "motor_limit", "motor_bias", "derivative_time",
)  # fmt: skip
"""Registers written to a buffer and made active by Update / MultiUpdate."""
IMMEDIATE = (
    "motor_mode", "axis_mode", "signal_sense", "auto_stop", "capture_source", "limit_switch_mode",
    "output_mode", "motion_complete_mode", "axis_out_source", "interrupt_mask", "encoder_modulus",
    "motor_command",
)  # fmt: skip
"""Registers that take effect when written."""

PINS: dict[str, int] = {
    "encoder_a": 0x0001, "encoder_b": 0x0002, "index": 0x0004, "home": 0x0008, "positive_limit": 0x0010,
    "negative_limit": 0x0020, "axis_in": 0x0040, "hall_a": 0x0080, "hall_b": 0x0100, "hall_c": 0x0200,
}  # fmt: skip
"""Raw input pins and their signal-status bits; the status reports pin level XOR signal sense."""
_INPUT_BITS = 0x03FF
_IDLE_RAW = PINS["positive_limit"] | PINS["negative_limit"]
"""Levels of unconnected inputs: the limit inputs read high (the host treats 0 as asserted)."""

# Plain ints: IntFlag arithmetic costs microseconds, and these run on every command.
_MOTION_COMPLETE, _CAPTURE, _MOTION_ERROR = int(Event.MOTION_COMPLETE), int(Event.CAPTURE), int(Event.MOTION_ERROR)
_BREAKPOINTS = (int(Event.BREAKPOINT_1), int(Event.BREAKPOINT_2))
_HOME, _INDEX, _AXIS_OUT = int(Signal.HOME), int(Signal.INDEX), int(Signal.AXIS_OUT)
_MOTOR_ON, _IN_MOTION, _AT_MAX = int(Activity.MOTOR_ON), int(Activity.IN_MOTION), int(Activity.AT_MAX_VELOCITY)


def count(x: float) -> int:
    """The integer count a position reads as."""
    return math.floor(x + 0.5)


Pieces = list[tuple[float, float]]
"""Trajectory pieces: (duration s, acceleration counts/s^2)."""


def trapezoid(p: float, v: float, target: float, vmax: float, acc: float, dec: float) -> Pieces | None:
    """Pieces taking (p, v) to rest at target within vmax, acc and dec; None if the limits allow no motion.

    A move that cannot stop in time (or runs away from the target) first stops, overshooting, then comes
    back, which is what the chip does when a new target lands behind the stopping distance.
    """
    if vmax <= 0 or acc <= 0:
        return None
    pieces: Pieces = []
    e = target - p
    if v and (v * e < 0 or v * v / (2 * dec) > abs(e) + _EPS):
        dur = abs(v) / dec
        pieces.append((dur, -math.copysign(dec, v)))
        e -= v * dur / 2
        v = 0.0
    if abs(e) <= _EPS and not v:
        return pieces
    d = math.copysign(1.0, e)
    dist, u = abs(e), abs(v)
    if u > vmax:
        pieces.append(((u - vmax) / dec, -d * dec))
        dist -= (u * u - vmax * vmax) / (2 * dec)
        u = vmax
    peak = min(vmax, math.sqrt(max(u * u, (dist + u * u / (2 * acc)) / (1 / (2 * acc) + 1 / (2 * dec)))))
    pieces.append(((peak - u) / acc, d * acc))
    cruise = dist - (peak * peak - u * u) / (2 * acc) - peak * peak / (2 * dec)
    if cruise > _EPS:
        pieces.append((cruise / peak, 0.0))
    pieces.append((peak / dec, -d * dec))
    return pieces


def ramp(v: float, target_v: float, acc: float, dec: float) -> Pieces:
    """Velocity-contouring pieces: slow down with dec (through zero if the sign changes), speed up with acc."""
    pieces: Pieces = []
    if v and (v * target_v < 0 or abs(target_v) < abs(v)) and dec > 0:
        end = 0.0 if v * target_v < 0 else target_v
        pieces.append((abs(v - end) / dec, -math.copysign(dec, v)))
        v = end
    if abs(target_v) > abs(v) and acc > 0:
        pieces.append((abs(target_v - v) / acc, math.copysign(acc, target_v)))
        v = target_v
    if v:
        pieces.append((math.inf, 0.0))
    return pieces


def braking(v: float, dec: float) -> Pieces:
    """Pieces of a smooth stop (an abrupt one when there is no deceleration)."""
    return [(abs(v) / dec, -math.copysign(dec, v))] if v and dec > 0 else []


class Plan:
    """A commanded trajectory: constant-acceleration segments from (t0, p0, v0), then rest at ``end_p``.

    An endless last segment is a velocity-mode cruise. ``completes`` says whether reaching the end is a
    motion-complete event; a hold (no segments, not completing) is what a stopped or idle axis follows.
    """

    __slots__ = ("segments", "end_t", "end_p", "completes")

    def __init__(self, t0: float, p0: float, v0: float, pieces: Pieces, completes: bool, snap: float | None = None):
        segments: list[tuple[float, float, float, float, float]] = []
        t, p, v = t0, p0, v0
        for dur, a in pieces:
            if not dur > 0:
                continue
            segments.append((t, p, v, a, t + dur))
            if math.isinf(dur):
                break
            p += (v + a * dur / 2) * dur
            v += a * dur
            t += dur
        self.segments = segments
        self.end_t = segments[-1][4] if segments else t0
        self.end_p = p if snap is None else snap
        self.completes = completes

    @classmethod
    def hold(cls, t: float, p: float) -> Plan:
        return cls(t, p, 0.0, [], completes=False)

    @property
    def moving(self) -> bool:
        """False for a hold."""
        return bool(self.segments) or self.completes

    def finished(self, t: float) -> bool:
        return self.moving and t >= self.end_t

    def at(self, t: float) -> tuple[float, float, float]:
        """Commanded (position, velocity, acceleration) at t."""
        for ts, ps, vs, a, te in self.segments:
            if t < te:
                s = t - ts
                return ps + (vs + a * s / 2) * s, vs + a * s, a
        return self.end_p, 0.0, 0.0

    def next_boundary(self, t: float) -> float:
        return min((seg[4] for seg in self.segments if seg[4] > t), default=math.inf)

    def shifted(self, delta: float) -> Plan:
        """The same trajectory with every position moved by delta (the encoder frame was redefined)."""
        plan = Plan.hold(0.0, self.end_p + delta)
        plan.segments = [(ts, ps + delta, vs, a, te) for ts, ps, vs, a, te in self.segments]
        plan.end_t, plan.completes = self.end_t, self.completes
        return plan


@dataclass(frozen=True)
class Mechanics:
    """What the chip cannot see: encoder resolution, home sensor, hard stops and how the servo follows."""

    counts_per_rev: int
    home_width: int
    home_active_low: bool
    hard_stop: float | None
    """Mechanical counts either side of zero; None = the axis turns freely (the sensor repeats every turn)."""
    lag_s: float = 0.0
    """First-order time constant of actual following commanded; 0 = exactly."""


@dataclass
class Breakpoint:
    """One of an axis's two breakpoints; its value survives when it fires and disables itself."""

    value: int = 0
    """s32: a position, a cycle count, or (status triggers) mask << 16 | state."""
    source: int = 0
    action: int = 0
    trigger: int = 0
    armed_above: bool = False
    """Side of the value at arming, for the "crossed" triggers."""

    @property
    def word(self) -> int:
        return self.source | self.action << 4 | self.trigger << 8


def _side(m: float, edge: float, upper: bool) -> bool:
    """Which side of a home-window edge m is on; the window includes both edges."""
    return m > edge if upper else m >= edge


def _first_true(pred: Callable[[float], bool], lo: float, hi: float) -> float:
    """The first instant in (lo, hi] where pred turns true, given pred(lo) false and pred(hi) true."""
    for _ in range(64):
        mid = (lo + hi) / 2
        if not lo < mid < hi or hi - lo < 1e-10:
            break
        if pred(mid):
            hi = mid
        else:
            lo = mid
    return hi


class PmdAxis:
    """One axis: buffered and active registers, the trajectory, the actual position and the latched events."""

    def __init__(self, mech: Mechanics, mechanical: float, counters: Counter[str]) -> None:
        self.mech = mech
        self.counters = counters
        self.stalled = False
        self.estopped = False
        self.home_fault: str | None = None
        self.pins: dict[str, bool] = {}
        self.amp = False
        self.watch_home = False
        self.reset(0.0, mechanical)

    def reset(self, t: float, mechanical: float) -> None:
        """Power-on state of the chip's side; the encoder reads 0 at the current mechanical position."""
        self.buffered: dict[str, int] = dict.fromkeys(BUFFERED, 0)
        self.active: dict[str, int] = dict(self.buffered)
        self.regs: dict[str, int] = dict.fromkeys(IMMEDIATE, 0)
        self.event = 0
        self.t = t
        self.x = 0.0
        self.offset = mechanical
        self.plan = Plan.hold(t, 0.0)
        self.vmax = 0.0
        self.capture = 0
        self.armed = True
        self.breakpoints = [Breakpoint(), Breakpoint()]
        self.err_above = False
        self.last_signal = self.signal_status()

    # --- state as the chip reports it -------------------------------------------------------------

    @property
    def motor_on(self) -> bool:
        return self.regs["motor_mode"] == 1

    @property
    def running(self) -> bool:
        """The trajectory generator runs: servo on, amplifier enabled, axis enabled."""
        return self.motor_on and self.amp and self.regs["axis_mode"] == 1

    @property
    def driving(self) -> bool:
        """The motor actually moves the axis (no stall, no E-stop cutting amplifier power)."""
        return self.running and not self.stalled and not self.estopped

    @property
    def mechanical(self) -> float:
        return self.x + self.offset

    def commanded(self) -> tuple[float, float, float]:
        return self.plan.at(self.t)

    def error(self) -> float:
        return self.plan.at(self.t)[0] - self.x

    def rate(self) -> float:
        """Actual velocity, counts/s."""
        if not self.driving:
            return 0.0
        p, v, _ = self.plan.at(self.t)
        r = (p - self.x) / self.mech.lag_s if self.mech.lag_s > 0 else v
        stop = self.mech.hard_stop
        if stop is not None and (self.x >= stop - self.offset and r > 0 or self.x <= -stop - self.offset and r < 0):
            return 0.0  # against a hard stop
        return r

    def sensor_active(self, m: float) -> bool:
        """Whether the home sensor sees its flag at mechanical position m."""
        if self.home_fault is not None:
            return self.home_fault == "stuck"
        cpr = self.mech.counts_per_rev
        if self.mech.hard_stop is None:
            m = (m + cpr / 2) % cpr - cpr / 2
        return -self.mech.home_width / 2 <= m <= self.mech.home_width / 2

    def signal_status(self) -> int:
        raw = _IDLE_RAW | (0, 1, 3, 2)[count(self.x) & 3]  # quadrature A, B
        if self.sensor_active(self.mechanical) != self.mech.home_active_low:
            raw |= _HOME
        for name, level in self.pins.items():
            raw = raw | PINS[name] if level else raw & ~PINS[name]
        status = (raw ^ self.regs["signal_sense"]) & _INPUT_BITS
        return status | _AXIS_OUT if self.amp else status

    def activity_status(self) -> int:
        act = (self.active["profile_mode"] & 7) << 3
        if self.motor_on:
            act |= _MOTOR_ON
        if self.running and self.plan.moving:
            act |= _IN_MOTION
            if self.vmax and abs(self.plan.at(self.t)[1]) >= self.vmax * (1 - 1e-9):
                act |= _AT_MAX
        else:
            act |= _SETTLED
        if not self.armed:
            act |= _POSITION_CAPTURE
        return act

    # --- commands with an effect on the motion ----------------------------------------------------

    def _profile(self, sample_s: float) -> tuple[float, float, float]:
        """Active (velocity counts/s, acceleration, deceleration counts/s^2); deceleration 0 means acceleration."""
        acc = self.active["acceleration"] / FIXED_ONE / sample_s**2
        dec = (self.active["deceleration"] or self.active["acceleration"]) / FIXED_ONE / sample_s**2
        return self.active["velocity"] / FIXED_ONE / sample_s, acc, dec

    def update(self, sample_s: float) -> None:
        """Make the buffered registers active and re-plan from the current commanded state."""
        self.active.update(self.buffered)
        stop_mode = self.active["stop_mode"]
        self.buffered["stop_mode"] = self.active["stop_mode"] = 0
        velocity, acc, dec = self._profile(sample_s)
        self.vmax = abs(velocity)
        if not self.running:
            return
        if stop_mode:
            self.stop(stop_mode == 2, sample_s)
            return
        p, v, _ = self.plan.at(self.t)
        if self.active["profile_mode"] == ProfileMode.VELOCITY:
            self.plan = Plan(self.t, p, v, ramp(v, velocity, acc, dec), completes=True)
            return
        target = float(self.active["position"])
        pieces = trapezoid(p, v, target, abs(velocity), acc, dec)
        if pieces is None:
            self.plan = Plan(self.t, p, v, braking(v, dec), completes=False)
        else:
            self.plan = Plan(self.t, p, v, pieces, completes=True, snap=target)

    def stop(self, smooth: bool, sample_s: float) -> None:
        """End the profile: decelerate to rest (smooth) or halt at once; either ends in motion complete."""
        p, v, _ = self.plan.at(self.t)
        pieces = braking(v, self._profile(sample_s)[2]) if smooth else []
        self.plan = Plan(self.t, p, v, pieces, completes=True)

    def set_motor_mode(self, mode: int) -> None:
        """Servo on or off; either way the commanded position becomes the actual one, at rest."""
        self.regs["motor_mode"] = mode
        self.plan = Plan.hold(self.t, self.x)
        self.err_above = False

    def clear_error(self) -> None:
        self.plan = Plan.hold(self.t, self.x)
        self.err_above = False

    def shift(self, delta: float) -> None:
        """Redefine the encoder frame: actual and commanded move together, the mechanics stay put."""
        self.x += delta
        self.offset -= delta
        self.plan = self.plan.shifted(delta)

    def set_mechanical(self, m: float) -> None:
        """Carry the axis to mechanical position m: the encoder and the commanded position follow."""
        delta = m - self.mechanical
        self.x += delta
        self.plan = self.plan.shifted(delta)

    # --- the passing of time ----------------------------------------------------------------------

    def _clamp(self, x: float) -> float:
        stop = self.mech.hard_stop
        if stop is None:
            return x
        return min(max(x, -stop - self.offset), stop - self.offset)

    def _cmd(self, t: float) -> float:
        return self.plan.at(t)[0]

    def x_at(self, t: float) -> float:
        """Actual position at t >= self.t, from the state at self.t (valid within one plan segment)."""
        if not self.driving or t <= self.t:
            return self.x
        p, v, a = self.plan.at(t)
        lag = self.mech.lag_s
        if lag > 0:
            p0, v0, _ = self.plan.at(self.t)
            p += -lag * v + lag * lag * a + (self.x - p0 + lag * v0 - lag * lag * a) * math.exp(-(t - self.t) / lag)
        return self._clamp(p)

    def _lagging(self) -> bool:
        return self.mech.lag_s > 0 and self.driving and (self.plan.moving or self.x != self._clamp(self.plan.end_p))

    def next_boundary(self, t: float) -> float:
        """The next instant at which this axis's closed form changes (a segment end, a lag sub-step)."""
        if not self.running:
            return math.inf
        b = self.plan.next_boundary(t)
        return min(b, t + self.mech.lag_s / 8) if self._lagging() else b

    def crossings(self, tb: float) -> list[Callable[[float], bool]]:
        """Predicates, false now, whose first true instant in (now, tb] is a discrete event of this axis."""
        preds: list[Callable[[float], bool]] = []
        if not self.running:
            return preds
        if self.motor_on and not self.err_above:
            limit = self.active["error_limit"]
            preds.append(lambda t: abs(self._cmd(t) - self.x_at(t)) > limit)
        if self.watch_home and self.driving and self.home_fault is None and "home" not in self.pins:
            ma, mb = self.mechanical, self.x_at(tb) + self.offset
            for edge, upper in self._home_edges(min(ma, mb), max(ma, mb)):
                preds.append(partial(self._passed, edge, upper, _side(ma, edge, upper)))
        return preds

    def _passed(self, edge: float, upper: bool, side: bool, t: float) -> bool:
        """Whether the axis is on the other side of a home-window edge at t than it is now."""
        return _side(self.x_at(t) + self.offset, edge, upper) != side

    def _home_edges(self, lo: float, hi: float) -> list[tuple[float, bool]]:
        half, cpr = self.mech.home_width / 2, self.mech.counts_per_rev
        free = self.mech.hard_stop is None
        turns = range(math.floor((lo - half) / cpr), math.ceil((hi + half) / cpr) + 1) if free else (0,)
        return [(k * cpr + s * half, s > 0) for k in turns for s in (-1, 1) if lo <= k * cpr + s * half <= hi]

    def move_to(self, t: float) -> None:
        if t <= self.t:
            return
        self.x = self.x_at(t)
        self.t = t
        if self.mech.lag_s > 0 and not self.plan.moving and abs(self.x - self._clamp(self.plan.end_p)) < 1e-6:
            self.x = self._clamp(self.plan.end_p)

    def settle(self) -> bool:
        """Apply what the current state implies (profile end, motion error, capture); True if anything changed."""
        event, plan = self.event, self.plan
        if not self.running and self.plan.moving:
            self.plan = Plan.hold(self.t, self._cmd(self.t) if self.motor_on else self.x)
        if self.running and self.plan.finished(self.t):
            if self.plan.completes:
                self.event |= _MOTION_COMPLETE
            self.plan = Plan.hold(self.t, self.plan.end_p)
        above = self.motor_on and abs(self.error()) > self.active["error_limit"]
        if above and not self.err_above:
            self.event |= _MOTION_ERROR
            self.counters["motion_errors"] += 1
            if self.regs["auto_stop"]:
                self.set_motor_mode(0)
                above = False
        self.err_above = above
        signal = self.signal_status()
        rising = signal & ~self.last_signal
        self.last_signal = signal
        if self.armed and rising & (_HOME if self.regs["capture_source"] == 1 else _INDEX):
            self.capture = count(self.x)
            self.armed = False
            self.event |= _CAPTURE
            self.counters["captures"] += 1
        return self.event != event or self.plan is not plan

    def dump(self) -> dict:
        p, v, a = self.plan.at(self.t)
        return {
            "buffered": dict(self.buffered),
            "active": dict(self.active),
            "registers": dict(self.regs),
            "event_status": self.event,
            "signal_status": self.signal_status(),
            "activity_status": self.activity_status(),
            "commanded": {"position": p, "velocity": v, "acceleration": a},
            "actual_position": self.x,
            "mechanical_counts": self.mechanical,
            "encoder_offset": self.offset,
            "capture": {"value": self.capture, "armed": self.armed},
            "breakpoints": [asdict(bp) for bp in self.breakpoints],
            "amp_enabled": self.amp,
            "stalled": self.stalled,
            "home_fault": self.home_fault,
            "pins": dict(self.pins),
            "plan": [list(seg) for seg in self.plan.segments],
        }


class PmdChip:
    """Both axes and what couples them: simulated time, breakpoints, amplifier outputs and the E-stop."""

    def __init__(self, mechanics: tuple[Mechanics, ...], mechanical: tuple[float, ...], sample_time_us: int) -> None:
        self.counters: Counter[str] = Counter()
        self.axes = [PmdAxis(m, start, self.counters) for m, start in zip(mechanics, mechanical)]
        self.t = 0.0
        self.cycles = 0.0
        self.sample_time_us = sample_time_us
        self.estopped = False

    @property
    def sample_s(self) -> float:
        """The chip cycle T, in seconds."""
        return self.sample_time_us * 1e-6

    def reset(self, sample_time_us: int) -> None:
        """Chip reset: every axis back to power-on, its encoder zero lost; the mechanics stay where they are."""
        self.sample_time_us = sample_time_us
        self.cycles = 0.0
        for ax in self.axes:
            ax.reset(self.t, ax.mechanical)
        self.settle()

    def set_estop(self, on: bool) -> None:
        self.estopped = on
        for ax in self.axes:
            ax.estopped = on
        self.settle()

    def advance(self, dt: float) -> None:
        """Let dt seconds pass, stopping at each discrete event to apply it."""
        goal = self.t + dt
        while self.t < goal:
            tb = min([goal, self._time_breakpoint()] + [ax.next_boundary(self.t) for ax in self.axes])
            preds = [p for ax in self.axes for p in ax.crossings(tb)] + self._position_breakpoints()
            te = tb
            for pred in preds:
                if pred(te):
                    te = _first_true(pred, self.t, te)
            for ax in self.axes:
                ax.move_to(te)
            self.cycles += (te - self.t) / self.sample_s
            self.t = te
            self.settle()

    def settle(self) -> None:
        """Apply the consequences of the current state until nothing changes (a stop may fire a breakpoint)."""
        for _ in range(8):
            self._refresh_amps()
            changed = [ax.settle() for ax in self.axes]
            if not (self._fire_breakpoints() or any(changed)):
                break
        self._refresh_amps()
        watched = {bp.source for ax in self.axes for bp in ax.breakpoints if bp.trigger == 10}
        for i, ax in enumerate(self.axes):
            ax.watch_home = i in watched or (ax.armed and ax.regs["capture_source"] == 1)

    def _refresh_amps(self) -> None:
        """AxisOut drives the amplifier enable: the selected register bit (none: 0) XOR sense bit 10."""
        for ax in self.axes:
            word = ax.regs["axis_out_source"]
            register, bit, source = word >> 8 & 0xF, word >> 4 & 0xF, word & 0xF
            level = False
            if 1 <= register <= 3 and source < len(self.axes):
                src = self.axes[source]
                value = (src.event, src.activity_status(), src.signal_status() & ~_AXIS_OUT)[register - 1]
                level = bool(value >> bit & 1)
            ax.amp = level != bool(ax.regs["signal_sense"] & _AXIS_OUT)

    def arm_breakpoint(self, axis: int, index: int, source: int, action: int, trigger: int) -> None:
        bp = self.axes[axis].breakpoints[index]
        bp.source, bp.action, bp.trigger = source, action, trigger
        if trigger in (5, 6):
            src = self.axes[source]
            bp.armed_above = count(src.commanded()[0] if trigger == 5 else src.x) >= bp.value
        self.settle()

    def _condition(self, bp: Breakpoint, t: float) -> bool:
        src = self.axes[bp.source]
        trigger, value = bp.trigger, bp.value
        if trigger <= 6:
            pos = count(src.plan.at(t)[0] if trigger in (1, 2, 5) else src.x_at(t))
            if trigger in (1, 3):
                return pos >= value
            if trigger in (2, 4):
                return pos <= value
            return (pos >= value) != bp.armed_above
        if trigger == _TRIGGER_TIME:
            return self.cycles + (t - self.t) / self.sample_s >= (value & 0xFFFFFFFF) - 1e-6
        register = (src.event, src.activity_status(), src.signal_status())[trigger - BreakpointTrigger.EVENT_STATUS]
        return register & (value >> 16 & 0xFFFF) == value & 0xFFFF

    def _fire_breakpoints(self) -> bool:
        fired = False
        for ax in self.axes:
            for i, bp in enumerate(ax.breakpoints):
                if bp.trigger and self._condition(bp, self.t):
                    ax.breakpoints[i] = Breakpoint(value=bp.value)
                    ax.event |= _BREAKPOINTS[i]
                    self._act(ax, bp.action)
                    fired = True
        return fired

    def _act(self, ax: PmdAxis, action: int) -> None:
        if action == BreakpointAction.UPDATE:
            ax.update(self.sample_s)
        elif action in (BreakpointAction.ABRUPT_STOP, BreakpointAction.SMOOTH_STOP):
            ax.stop(action == BreakpointAction.SMOOTH_STOP, self.sample_s)
        elif action == BreakpointAction.MOTOR_OFF:
            ax.set_motor_mode(0)

    def _position_breakpoints(self) -> list[Callable[[float], bool]]:
        return [
            partial(self._condition, bp)
            for ax in self.axes
            for bp in ax.breakpoints
            if 1 <= bp.trigger <= 6 and self.axes[bp.source].running
        ]

    def _time_breakpoint(self) -> float:
        due = [
            self.t + ((bp.value & 0xFFFFFFFF) - self.cycles) * self.sample_s
            for ax in self.axes
            for bp in ax.breakpoints
            if bp.trigger == _TRIGGER_TIME
        ]
        return max(min(due, default=math.inf), math.nextafter(self.t, math.inf))
