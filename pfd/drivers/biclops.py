"""TRACLabs Biclops pan-tilt unit: the device API over :mod:`pfd.drivers.pmd.link`.

:class:`Biclops` connects (baud search and switch), configures, homes, runs pseudo-velocity and
point-to-point moves and reads the axes back. Radians at the API; every unit conversion sits in
:class:`AxisUnits`. It sends nothing outside calls, so the caller owns the bandwidth. The daemon uses it
through :class:`pfd.drivers.biclops_pan_unit.BiclopsPanUnit`.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeVar

from pfd.config import BiclopsConfig, PanConfig
from pfd.drivers.biclops_axes import (
    AXIS_NAMES,
    HALT_SPEED_WORD,
    PAN,
    TILT,
    Axis,
    AxisStatus,
    PanTiltSample,
    UserIO,
    check_config,
    clamp,
    configured_axes,
    read_home_file,
    write_home_file,
)
from pfd.drivers.pmd.codec import (
    Version,
    decode_serial_mode,
    decode_version,
    encode_serial_mode,
    join_s32,
    split32,
)
from pfd.drivers.pmd.link import RESYNC_TRIES, BiclopsTransport, TraceFn
from pfd.drivers.sleeper import WALL, Sleeper
from pfd.drivers.pmd.tables import (
    MOVE_DONE_EVENTS,
    NAVIGATOR_FAMILY,
    USER_IO_ADDRESS,
    USER_IO_BRUSHLESS,
    USER_IO_ESTOP_CLEAR,
    Activity,
    BreakpointAction,
    BreakpointTrigger,
    Event,
    Op,
    ProfileMode,
    Signal,
    Status,
)
from pfd.errors import (
    ConfigError,
    DeviceConnectionError,
    DeviceError,
    DeviceInitError,
    DeviceStatusError,
    DeviceTimeoutError,
    EStopError,
    MotionError,
    NotHomedError,
)
from pfd.log import get_logger

log = get_logger("biclops")

BOTH_AXES = 0x0003
"""MultiUpdate mask of pan and tilt."""

BAUD_SWITCH_SETTLE_S = 0.01
"""Wait after SetSerialPortMode before the host changes its own rate."""
POLL_S = 0.01
"""Polling period of the event status while waiting for a move."""
STOP_MODE_SMOOTH = 2
CAPTURE_INDEX, CAPTURE_HOME = 0, 1
"""Capture sources; on a unit without buffer memory, source 1 doubles as the "homed" flag."""
HOME_PASSES = 3
KOUT_FULL = 0xFFFF

RECENT_READ_S = 0.05
"""A pan-rate move aims from the position read this recently instead of reading it again (one cycle of
the streaming worker at 20 Hz or more)."""


# --- the device ----------------------------------------------------------------------------------------------

_F = TypeVar("_F", bound=Callable[..., Any])


def _device_call(method: _F) -> _F:
    """Run a public method under the device lock and record its duration (for the loop's budget)."""

    @functools.wraps(method)
    def wrapper(self: Biclops, *args: Any, **kwargs: Any) -> Any:
        with self._lock:
            start = self._clock()
            try:
                return method(self, *args, **kwargs)
            finally:
                self.call_times[method.__name__] = self._clock() - start

    return wrapper  # type: ignore[return-value]


class Biclops:
    """One Biclops unit: axis 0 is pan, axis 1 tilt. Synchronous and thread-safe; radians at the API."""

    def __init__(
        self,
        cfg: BiclopsConfig,
        pan: PanConfig,
        *,
        port: str | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleeper: Sleeper = WALL,
        trace: TraceFn | None = None,
    ) -> None:
        self.cfg = cfg
        self._pan_cfg = pan
        self._clock = clock
        self._sleeper = sleeper
        self.link = BiclopsTransport(
            port or cfg.port, timeout=cfg.reply_timeout_s, attempts=cfg.attempts, trace=trace, clock=clock, sleeper=sleeper
        )
        self.version: Version | None = None
        self.sample_time_s: float | None = None
        self.call_times: dict[str, float] = {}
        self._lock = threading.RLock()
        self._axes: tuple[Axis, Axis] | None = None
        self._homed = [False, False]
        self._sent: dict[tuple[int, int], tuple[int, ...]] = {}
        self._read: dict[int, tuple[int, float]] = {}  # each axis' last actual position read, and when

    # Lifecycle.

    @property
    def is_open(self) -> bool:
        return self.link.is_open

    @property
    def homed(self) -> tuple[bool, bool]:
        """The driver's view of (pan, tilt) homing; cleared as soon as the unit reports a reset."""
        return self._homed[PAN], self._homed[TILT]

    def __enter__(self) -> Biclops:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @_device_call
    def open(self) -> None:
        """Connect: sync, baud search and switch, version check, sample time, homed flags."""
        cfg = self.cfg
        check_config(cfg)
        self.link.open(cfg.power_on_baud)
        try:
            self._connect()
            chip, software = self._tx(0, Op.GET_VERSION)
            self.version = decode_version(chip, software)
            if self.version.family != NAVIGATOR_FAMILY or self.version.axes != 2:
                raise DeviceInitError(
                    f"the unit on {self.link.port} is not a Biclops controller pfd can drive: GetVersion "
                    f"0x{chip:04X} 0x{software:04X} ({self.version}); pfd needs a PMD Navigator (family 2) "
                    "with 2 axes. Is biclops.port the right device?"
                )
            (cycle_us,) = self._tx(0, Op.GET_SAMPLE_TIME)
            if cycle_us == 0:
                raise DeviceInitError(f"the Biclops on {self.link.port} reports a sample time of 0")
            self.sample_time_s = cycle_us / 1e6
            (host_io_error,) = self._tx(0, Op.GET_HOST_IO_ERROR)
            self._axes = configured_axes(cfg, self._pan_cfg, self.sample_time_s)
            self._sent.clear()
            self._homed = [self._tx(i, Op.GET_CAPTURE_SOURCE)[0] == CAPTURE_HOME for i in (PAN, TILT)]
        except BaseException:
            self.link.close()
            raise
        log.info(
            "biclops_connected",
            port=self.link.port,
            baud=self.link.baud,
            version=str(self.version),
            sample_time_us=cycle_us,
            host_io_error=host_io_error,
            homed=self.homed,
        )

    def _search_order(self) -> list[int]:
        """The power-on rate, then the target rate (a unit not power-cycled since pfd last ran is there),
        then the rest of the search list onward from the power-on rate, cyclically."""
        rates = list(self.cfg.baud_search)
        start = self.cfg.power_on_baud
        k = rates.index(start) if start in rates else 0
        return list(dict.fromkeys([start, self.cfg.target_baud, *rates[k:], *rates[:k]]))

    def _connect(self) -> None:
        link, target = self.link, self.cfg.target_baud
        for baud in self._search_order():
            if baud != link.baud:
                link.set_baud(baud)
            try:
                link.sync()
                break
            except DeviceTimeoutError:
                continue
        else:
            rates = ", ".join(str(b) for b in self._search_order())
            raise DeviceConnectionError(
                f"no reply from Biclops on {link.port} at any of {rates} baud after {RESYNC_TRIES} sync bytes "
                "each; is it powered and the cable plugged in? try `pfd diag biclops --scan-baud`"
            )
        if baud != target:
            (word,) = self._tx(0, Op.GET_SERIAL_PORT_MODE)
            try:
                mode = encode_serial_mode(replace(decode_serial_mode(word), baud=target))
            except ValueError as exc:
                raise DeviceInitError(f"the Biclops on {link.port} reports serial mode 0x{word:04X}: {exc}") from None
            link.send(0, Op.SET_SERIAL_PORT_MODE, (mode,))
            self._sleeper.sleep(BAUD_SWITCH_SETTLE_S)
            link.set_baud(target)
        try:
            link.sync()
        except DeviceTimeoutError:
            if baud == target:
                raise
            raise DeviceConnectionError(
                f"the Biclops on {link.port} was told to switch from {baud} to {target} baud but does not answer "
                f"at {target}; the USB adapter may not support that rate: set biclops.target_baud to 115200 "
                "(or to power_on_baud) and power-cycle the unit"
            ) from None

    @_device_call
    def close(self) -> None:
        """Release the port (sends nothing: halting is the caller's decision)."""
        self.link.close()

    # Transactions.

    def _require_axes(self) -> tuple[Axis, Axis]:
        if self._axes is None or not self.link.is_open:
            raise DeviceConnectionError(f"the Biclops on {self.link.port} is not connected; open() it first")
        return self._axes

    def _tx(self, axis: int, op: Op, words: Sequence[int] = ()) -> tuple[int, ...]:
        try:
            return self.link.transact(axis, op, words)
        except DeviceStatusError as exc:
            if exc.code != Status.CHIPSET_RESET:
                raise
            raise self._lost_zero() from exc

    def _set(self, axis: int, op: Op, words: Sequence[int]) -> None:
        """Send a profile or filter value unless the unit already holds it (only pfd changes these)."""
        key, value = (axis, int(op)), tuple(words)
        if self._sent.get(key) != value:
            self._tx(axis, op, value)
            self._sent[key] = value

    def _forget_motion(self, axis: int) -> None:
        """The unit re-planned on its own (motor mode change): make the next motion command go out whole."""
        for op in (Op.SET_POSITION, Op.SET_VELOCITY):
            self._sent.pop((axis, int(op)), None)

    def _actual(self, axis: int) -> int:
        counts = join_s32(*self._tx(axis, Op.GET_ACTUAL_POSITION))
        self._read[axis] = (counts, self._clock())
        return counts

    def _recent_actual(self, axis: int, max_age_s: float) -> int:
        """The axis' position as last read, if no older than ``max_age_s`` (a streaming loop reads it every
        cycle); else read now."""
        last = self._read.get(axis)
        return last[0] if last is not None and self._clock() - last[1] <= max_age_s else self._actual(axis)

    def _events(self, axis: int) -> Event:
        return Event(self._tx(axis, Op.GET_EVENT_STATUS)[0])

    @_device_call
    def transact(
        self, axis: int, opcode: int, words: Sequence[int] = (), rx_words: int | None = None
    ) -> tuple[int, ...]:
        """A raw command for diagnostics; forgets what the driver believes the unit holds."""
        self._sent.clear()
        return self.link.transact(axis, opcode, words, rx_words)

    # Configuration and homing.

    @_device_call
    def configure(self) -> None:
        """Per-axis initialisation after a reset; leaves both motors off and the amplifiers disabled."""
        axes = self._require_axes()
        (io,) = self._tx(0, Op.READ_IO, (USER_IO_ADDRESS,))
        self._tx(0, Op.WRITE_IO, (USER_IO_ADDRESS, io & ~USER_IO_BRUSHLESS))
        for ax in axes:
            i = ax.index
            # Detach AxisOut from every register: the amplifier enable is then driven by its sense bit.
            self._set(i, Op.SET_AXIS_OUT_SOURCE, (i,))
            self._tx(i, Op.SET_MOTOR_MODE, (0,))
            (sense,) = self._tx(i, Op.GET_SIGNAL_SENSE)
            sense &= ~(
                Signal.AXIS_OUT | Signal.MOTOR_DIRECTION | Signal.POSITIVE_LIMIT | Signal.NEGATIVE_LIMIT | Signal.HOME
            )
            if ax.home_active_low:
                sense |= Signal.HOME
            self._tx(i, Op.SET_SIGNAL_SENSE, (sense,))
            self._set(i, Op.SET_LIMIT_SWITCH_MODE, (0,))
            self._tx(i, Op.RESET_EVENT_STATUS, (0,))
            self._set(i, Op.SET_OUTPUT_MODE, (1,))  # PWM sign/magnitude
            self._set(i, Op.SET_PROFILE_MODE, (ProfileMode.TRAPEZOIDAL,))
            self._set(i, Op.SET_DECELERATION, split32(0))  # 0: decelerate at the acceleration
            self._set(i, Op.SET_AXIS_MODE, (1,))

    def _set_amp(self, axis: int, on: bool) -> None:
        (sense,) = self._tx(axis, Op.GET_SIGNAL_SENSE)
        sense = sense | Signal.AXIS_OUT if on else sense & ~Signal.AXIS_OUT
        self._tx(axis, Op.SET_SIGNAL_SENSE, (sense,))

    def _load_filter(self, ax: Axis, gains: tuple[int, ...], error_limit: int) -> None:
        """Servo gains (kp, kd, ki, integration limit, motor limit) and the error limit, active at the next Update."""
        kp, kd, ki, il, ol = gains
        i = ax.index
        for op, words in (
            (Op.SET_KP, (kp,)),
            (Op.SET_KD, (kd,)),
            (Op.SET_KI, (ki,)),
            (Op.SET_KVFF, (0,)),
            (Op.SET_KAFF, (0,)),
            (Op.SET_KOUT, (KOUT_FULL,)),
            (Op.SET_INTEGRATION_LIMIT, split32(il)),
            (Op.SET_MOTOR_LIMIT, (ol,)),
            (Op.SET_MOTOR_BIAS, (0,)),
            (Op.SET_POSITION_ERROR_LIMIT, split32(error_limit)),
        ):
            self._set(i, op, words)

    def _set_profile(self, ax: Axis, target: int, speed: float, accel: float) -> None:
        i = ax.index
        self._set(i, Op.SET_VELOCITY, split32(ax.units.velocity_word(speed)))
        self._set(i, Op.SET_ACCELERATION, split32(ax.units.acceleration_word(accel)))
        self._set(i, Op.SET_POSITION, split32(target))

    def _estop_error(self) -> EStopError:
        return EStopError(
            f"the Biclops on {self.link.port} reports its E-stop engaged; release it, then enable the unit"
        )

    def _pre_move(self, ax: Axis, reenable: bool) -> None:
        """Clear latched events before a move; after an auto-stop re-enable only if the caller allows it."""
        i = ax.index
        events = self._events(i)
        if not events:
            return
        if events & Event.MOTION_ERROR:
            if self._read_user_io().estop:
                raise self._estop_error()
            if not reenable:
                raise MotionError(
                    f"Biclops {ax.name} axis stopped on a position error (stall, obstruction or hard stop); "
                    "clear it, then enable the axis again",
                    ax.name,
                )
            self._tx(i, Op.RESET_EVENT_STATUS, (0,))
            self._tx(i, Op.SET_MOTOR_MODE, (1,))
            self._forget_motion(i)
        else:
            self._tx(i, Op.RESET_EVENT_STATUS, (0,))

    def _wait_move(self, ax: Axis, deadline: float, what: str) -> Event:
        """Poll the event status until the move ends (complete, motion error or limit)."""
        while True:
            events = self._events(ax.index)
            if events & MOVE_DONE_EVENTS:
                return events
            if self._clock() > deadline:
                raise DeviceTimeoutError(f"Biclops {ax.name} {what} did not finish in time; is the axis free to move?")
            self._sleeper.sleep(POLL_S)

    def _move_and_wait(self, ax: Axis, target: int, speed: float, accel: float, deadline: float, what: str) -> Event:
        self._pre_move(ax, reenable=True)
        self._set_profile(ax, target, speed, accel)
        self._tx(ax.index, Op.UPDATE)
        return self._wait_move(ax, deadline, what)

    def _home_asserted(self, axis: int) -> bool:
        return bool(self._tx(axis, Op.GET_SIGNAL_STATUS)[0] & Signal.HOME)

    @_device_call
    def home(self, axes: Sequence[str] = ("tilt", "pan")) -> None:
        """Find each axis' zero on its home sensor, then hold it at 0 with the run filter and auto-stop on."""
        all_axes = self._require_axes()
        self._check_estop()
        for name in axes:
            ax = all_axes[AXIS_NAMES.index(name)]
            try:
                self._home_axis(ax, self._clock() + self.cfg.home_timeout_s)
            except BaseException:
                self._abandon_homing(ax)
                raise
        self._save_home()

    def _abandon_homing(self, ax: Axis) -> None:
        """After a failed homing: the axis is not homed (capture source 0) and comes to rest."""
        self._homed[ax.index] = False
        try:
            self._tx(ax.index, Op.SET_CAPTURE_SOURCE, (CAPTURE_INDEX,))
            self._smooth_stop((ax,))
        except DeviceError:
            pass

    def _home_axis(self, ax: Axis, deadline: float) -> None:
        i = ax.index
        self._homed[i] = False
        self._tx(i, Op.SET_CAPTURE_SOURCE, (CAPTURE_INDEX,))
        self._tx(i, Op.SET_AUTO_STOP_MODE, (0,))  # hard stops end search moves with a motion error
        self._load_filter(ax, ax.home_filter, ax.home_error_limit)
        if self._actual(i) != 0:
            self._tx(i, Op.SET_ACTUAL_POSITION, split32(0))
        self._set_profile(ax, 0, ax.home_speed, ax.home_accel)
        self._set_amp(i, on=True)
        self._set(i, Op.SET_PROFILE_MODE, (ProfileMode.TRAPEZOIDAL,))
        self._tx(i, Op.SET_MOTOR_MODE, (1,))
        self._forget_motion(i)
        self._tx(i, Op.UPDATE)
        centre = self._find_home_centre(ax, deadline)
        self._tx(i, Op.ADJUST_ACTUAL_POSITION, split32(-(centre + ax.home_offset)))
        self._tx(i, Op.SET_CAPTURE_SOURCE, (CAPTURE_HOME,))
        self._homed[i] = True
        self._tx(i, Op.SET_AUTO_STOP_MODE, (1,))
        self._load_filter(ax, ax.run_filter, ax.run_error_limit)
        events = self._move_and_wait(ax, 0, ax.run_speed, ax.run_accel, deadline, "move to zero after homing")
        if events & Event.MOTION_ERROR:
            raise MotionError(
                f"Biclops {ax.name} axis stalled on its way to zero after homing; is it free to move?", ax.name
            )
        log.info("biclops_homed", axis=ax.name, centre_counts=centre)

    def _find_home_centre(self, ax: Axis, deadline: float) -> int:
        """Capture both edges of the home sensor (the first search goes negative) and return their mean."""
        self._tx(ax.index, Op.SET_CAPTURE_SOURCE, (CAPTURE_HOME,))
        start = self._actual(ax.index)
        reach = ax.home_width if self._home_asserted(ax.index) else ax.travel
        for _ in range(HOME_PASSES):
            window = (start - reach, start + reach)
            edges: list[int] = []
            direction = -1
            for _ in range(2):
                edge, direction = self._find_edge(ax, direction, window, deadline)
                edges.append(edge)
                direction = -direction
            if abs(edges[0] - edges[1]) > ax.home_width / 2:
                return round((edges[0] + edges[1]) / 2)
            reach += ax.home_width
        raise DeviceInitError(
            f"Biclops {ax.name} homing failed: the home sensor edges lie closer than half its width "
            f"(biclops.{ax.name}_home_width_counts = {ax.home_width}); check that value and the sensor"
        )

    def _find_edge(self, ax: Axis, direction: int, window: tuple[int, int], deadline: float) -> tuple[int, int]:
        """The captured position of one sensor edge, searching ``direction`` first, then the other way."""
        for d in (direction, -direction):
            edge = self._capture_toward(ax, d, window, deadline)
            if edge is not None:
                return edge, d
        raise DeviceInitError(
            f"Biclops {ax.name} homing failed: the home sensor never triggered between {window[0]} and "
            f"{window[1]} counts; check the sensor and its cable, and biclops.{ax.name}_home_active_low"
        )

    def _capture_toward(self, ax: Axis, d: int, window: tuple[int, int], deadline: float) -> int | None:
        """Move toward one end of the window, stopping smoothly where the home sensor becomes active."""
        i = ax.index
        end, other_end = (window[0], window[1]) if d < 0 else (window[1], window[0])
        if self._home_asserted(i):
            self._move_off_sensor(ax, other_end, deadline)
        self._pre_move(ax, reenable=True)
        self._tx(i, Op.GET_CAPTURE_VALUE)  # reading the capture re-arms it
        self._tx(i, Op.SET_BREAKPOINT_VALUE, (0, *split32(Event.CAPTURE << 16 | Event.CAPTURE)))
        trigger = i | BreakpointAction.SMOOTH_STOP << 4 | BreakpointTrigger.EVENT_STATUS << 8
        self._tx(i, Op.SET_BREAKPOINT, (0, trigger))
        self._set_profile(ax, end, ax.home_speed, ax.home_accel)
        self._tx(i, Op.UPDATE)
        try:
            events = self._wait_move(ax, deadline, "homing")
        finally:
            self._tx(i, Op.SET_BREAKPOINT, (0, i))
        if events & Event.CAPTURE:
            return join_s32(*self._tx(i, Op.GET_CAPTURE_VALUE))
        return None

    def _move_off_sensor(self, ax: Axis, end: int, deadline: float) -> None:
        """Leave the active sensor toward ``end``, and settle half a sensor width clear of its edge."""
        i = ax.index
        step = (ax.home_width // 2 + 1) * (1 if end > self._actual(i) else -1)
        self._pre_move(ax, reenable=True)
        self._set_profile(ax, end, ax.home_speed, ax.home_accel)
        self._tx(i, Op.UPDATE)
        while self._home_asserted(i):
            if self._events(i) & MOVE_DONE_EVENTS:
                raise DeviceInitError(
                    f"Biclops {ax.name} homing failed: the home sensor stays active over the whole window (stuck?); "
                    f"check the sensor and biclops.{ax.name}_home_active_low"
                )
            if self._clock() > deadline:
                raise DeviceTimeoutError(f"Biclops {ax.name} homing did not finish in time; is the axis free to move?")
            self._sleeper.sleep(POLL_S)
        self._move_and_wait(ax, self._actual(i) + step, ax.home_speed, ax.home_accel, deadline, "homing")

    @_device_call
    def restore_home(self) -> None:
        """Take the zero from the home file, for a unit whose axes have not moved since it was written."""
        axes = self._require_axes()
        stored = read_home_file(Path(self.cfg.home_file))
        for ax in axes:
            counts, cpr = stored[ax.name]
            if cpr != ax.units.counts_per_rev:
                raise ConfigError(
                    "biclops",
                    "home_file",
                    f"{self.cfg.home_file} was written for {cpr} counts/rev on {ax.name}, "
                    f"the config says {ax.units.counts_per_rev}; home on the sensors",
                )
        for ax in axes:
            i = ax.index
            counts, _ = stored[ax.name]
            self._tx(i, Op.SET_ACTUAL_POSITION, split32(counts))
            self._tx(i, Op.SET_CAPTURE_SOURCE, (CAPTURE_HOME,))
            self._tx(i, Op.SET_AUTO_STOP_MODE, (1,))
            self._load_filter(ax, ax.run_filter, ax.run_error_limit)
            self._set_profile(ax, counts, ax.run_speed, ax.run_accel)
            self._homed[i] = True
        log.info("biclops_home_restored", file=self.cfg.home_file)

    def _save_home(self) -> None:
        axes = self._require_axes()
        positions = {ax.name: (self._actual(ax.index), ax.units.counts_per_rev) for ax in axes}
        try:
            write_home_file(Path(self.cfg.home_file), positions)
        except OSError as exc:
            log.warning("biclops_home_file_not_written", file=self.cfg.home_file, error=str(exc))

    @_device_call
    def save_home(self) -> None:
        """Store the axes' positions, so a later start with homing = "stored" can take them over."""
        self._save_home()

    @_device_call
    def is_homed(self, axis: str) -> bool:
        """Ask the unit: capture source 1 means homed since its last reset."""
        i = AXIS_NAMES.index(axis)
        self._require_axes()
        self._homed[i] = self._tx(i, Op.GET_CAPTURE_SOURCE)[0] == CAPTURE_HOME
        return self._homed[i]

    @_device_call
    def prepare(self, *, stored: bool | None = None) -> bool:
        """Make the unit ready for motion: connect, home it if it lost its zero, enable both axes.

        ``stored`` (default: biclops.homing == "stored") takes the zero from the home file instead of the
        sensors; that is only right for a unit whose axes have not moved since the file was written.
        Returns True if it had to home or restore.
        """
        if not self.is_open:
            self.open()
        self._check_estop()
        homed_now = not all(self._homed)
        if homed_now:
            self.configure()
            if self.cfg.homing == "stored" if stored is None else stored:
                try:
                    self.restore_home()
                except ConfigError as exc:
                    log.warning("biclops_stored_home_unusable", error=str(exc), action="homing on the sensors")
                    self.home()
            else:
                self.home()
        self.enable()
        return homed_now

    # Motion.

    @_device_call
    def enable(self, axes: Sequence[str] = AXIS_NAMES) -> None:
        """Clear latched events, enable the amplifier and close the servo loop; each axis holds where it is."""
        all_axes = self._require_axes()
        self._check_estop()
        for name in axes:
            i = all_axes[AXIS_NAMES.index(name)].index
            self._tx(i, Op.RESET_EVENT_STATUS, (0,))
            self._set_amp(i, on=True)
            self._tx(i, Op.SET_MOTOR_MODE, (1,))
            self._forget_motion(i)

    @_device_call
    def disable(self, axes: Sequence[str] = AXIS_NAMES) -> None:
        """Open the servo loop and disable the amplifier."""
        all_axes = self._require_axes()
        for name in axes:
            i = all_axes[AXIS_NAMES.index(name)].index
            self._tx(i, Op.SET_MOTOR_MODE, (0,))
            self._set_amp(i, on=False)
            self._forget_motion(i)

    def _require_homed(self) -> tuple[Axis, Axis]:
        axes = self._require_axes()
        for ax in axes:
            if not self._homed[ax.index]:
                raise NotHomedError(
                    f"Biclops {ax.name} axis is not homed (never homed, or the unit was reset); "
                    "home it first (`pfd diag biclops --home`)"
                )
        return axes

    def _lost_zero(self) -> NotHomedError:
        self._homed = [False, False]
        self._sent.clear()
        return NotHomedError(
            f"the Biclops on {self.link.port} was reset (power glitch?) and lost its zero; "
            "it must be homed again (`pfd diag biclops --home`)"
        )

    def _check_zero(self) -> None:
        """A chip reset clears the capture source (pfd's homed flag) and leaves the motors off: catch it."""
        if self._tx(PAN, Op.GET_CAPTURE_SOURCE)[0] != CAPTURE_HOME:
            raise self._lost_zero()

    def _clamp_counts(self, ax: Axis, counts: int) -> int:
        return max(-ax.soft_limit, min(ax.soft_limit, counts))

    @_device_call
    def set_velocity(self, pan_rate: float, tilt_rate: float = 0.0, *, reenable: bool = False, checked: bool = False) -> None:
        """Pseudo-velocity: move at |rate| toward the soft limit ahead (or a bounded horizon), or hold at rate 0.

        Rates are clamped to the run limits. Only changed values are sent, then one MultiUpdate. After an
        auto-stop the axis is re-enabled only with ``reenable``; otherwise MotionError is raised.
        ``checked`` says the caller runs :meth:`check_faults` often enough itself (a streaming loop): the
        per-command checks for a lost zero and latched events are then skipped, which halves the
        transactions per command. A unit that was reset has its motors off, so nothing moves meanwhile.
        """
        axes = self._require_homed()
        horizon = self.cfg.command_horizon_s
        commands: list[tuple[Axis, tuple[int, int], tuple[int, int]]] = []
        for ax, rate in zip(axes, (pan_rate, tilt_rate), strict=True):
            i = ax.index
            rate = clamp(rate, ax.run_speed) if math.isfinite(rate) else 0.0
            speed = ax.units.velocity_word(rate)
            if rate == 0.0 or speed == HALT_SPEED_WORD:
                if self._sent.get((i, int(Op.SET_VELOCITY))) == split32(HALT_SPEED_WORD):
                    continue  # already holding
                speed, target = HALT_SPEED_WORD, self._actual(i)
            elif horizon > 0:  # the lead is the horizon less the read's age: a few ms of 0.5 s
                target = self._clamp_counts(ax, self._recent_actual(i, RECENT_READ_S) + ax.units.counts(rate * horizon))
            else:
                target = ax.units.direction(rate) * ax.soft_limit
            words = split32(speed), split32(target)
            if (self._sent.get((i, int(Op.SET_VELOCITY))), self._sent.get((i, int(Op.SET_POSITION)))) != words:
                commands.append((ax, *words))
        if not commands:
            return
        if not checked:
            self._check_zero()
        for ax, speed_words, target_words in commands:
            if not checked:
                self._pre_move(ax, reenable)
            self._set(ax.index, Op.SET_VELOCITY, speed_words)
            self._set(ax.index, Op.SET_ACCELERATION, split32(ax.units.acceleration_word(ax.run_accel)))
            self._set(ax.index, Op.SET_POSITION, target_words)
        self._tx(0, Op.MULTI_UPDATE, (BOTH_AXES,))

    @_device_call
    def move_to(
        self, pan: float, tilt: float, *, speed: float | None = None, wait: bool = False, timeout: float | None = None
    ) -> None:
        """A point-to-point move of both axes (rad, clamped to the soft limits) at ``speed`` or the run speed."""
        axes = self._require_homed()
        self._check_estop()
        self._check_zero()
        for ax, angle in zip(axes, (pan, tilt), strict=True):
            self._pre_move(ax, reenable=False)
            v = ax.run_speed if speed is None else min(abs(speed), ax.run_speed)
            self._set_profile(ax, self._clamp_counts(ax, ax.units.counts(angle)), v, ax.run_accel)
        self._tx(0, Op.MULTI_UPDATE, (BOTH_AXES,))
        if wait:
            deadline = self._clock() + (self.cfg.home_timeout_s if timeout is None else timeout)
            for ax in axes:
                if self._wait_move(ax, deadline, "move") & Event.MOTION_ERROR:
                    raise MotionError(f"Biclops {ax.name} axis stopped on a position error during a move", ax.name)

    def _smooth_stop(self, axes: Sequence[Axis]) -> None:
        """Decelerate to rest at the run deceleration; needs no read-back, so it works while reads fail."""
        mask = 0
        for ax in axes:
            self._tx(ax.index, Op.SET_STOP_MODE, (STOP_MODE_SMOOTH,))
            self._forget_motion(ax.index)  # the old target stays buffered: the next command must replace it
            mask |= 1 << ax.index
        self._tx(0, Op.MULTI_UPDATE, (mask,))

    @_device_call
    def halt(self) -> None:
        """Bring both axes to rest (a smooth stop); allowed in any state."""
        self._smooth_stop(self._require_axes())

    @_device_call
    def wait_stopped(self, timeout: float = 2.0, period: float = 0.02) -> bool:
        """Poll positions until two readings in a row agree within a count on both axes; False on timeout."""
        deadline = self._clock() + timeout
        before = self.read_position()
        while self._clock() < deadline:
            self._sleeper.sleep(period)
            now = self.read_position()
            if abs(now.pan_counts - before.pan_counts) <= 1 and abs(now.tilt_counts - before.tilt_counts) <= 1:
                return True
            before = now
        return False

    # Read-back.

    @_device_call
    def read_position(self) -> PanTiltSample:
        """Measured positions (GetActualPosition); ``t`` is the midpoint of the two transactions."""
        pan, tilt = self._require_axes()
        start = self._clock()
        p, q = self._actual(PAN), self._actual(TILT)
        return PanTiltSample(pan.units.angle(p), tilt.units.angle(q), p, q, (start + self._clock()) / 2)

    @_device_call
    def read_pan(self) -> tuple[float, float]:
        """The pan axis alone (tilt is held): measured angle (rad) and the transaction's midpoint time."""
        pan = self._require_axes()[PAN]
        start = self._clock()
        counts = self._actual(PAN)
        return pan.units.angle(counts), (start + self._clock()) / 2

    @_device_call
    def read_status(self) -> dict[str, AxisStatus]:
        """Each axis' events, motor, amplifier and homing state."""
        out = {}
        for ax in self._require_axes():
            i = ax.index
            events = self._events(i)
            (activity,) = self._tx(i, Op.GET_ACTIVITY_STATUS)
            (sense,) = self._tx(i, Op.GET_SIGNAL_SENSE)
            self._homed[i] = self._tx(i, Op.GET_CAPTURE_SOURCE)[0] == CAPTURE_HOME
            out[ax.name] = AxisStatus(
                events=events,
                motion_error=bool(events & Event.MOTION_ERROR),
                at_limit=bool(events & (Event.POSITIVE_LIMIT | Event.NEGATIVE_LIMIT)),
                motion_complete=bool(events & Event.MOTION_COMPLETE),
                motor_on=bool(activity & Activity.MOTOR_ON),
                amp_enabled=bool(sense & Signal.AXIS_OUT),
                homed=self._homed[i],
            )
        return out

    @_device_call
    def clear_events(self) -> None:
        for ax in self._require_axes():
            self._tx(ax.index, Op.RESET_EVENT_STATUS, (0,))

    def _read_user_io(self) -> UserIO:
        (raw,) = self._tx(0, Op.READ_IO, (USER_IO_ADDRESS,))
        return UserIO(raw, estop=not raw & USER_IO_ESTOP_CLEAR)

    def _check_estop(self) -> None:
        if self._read_user_io().estop:
            raise self._estop_error()

    @_device_call
    def read_user_io(self) -> UserIO:
        """The user-I/O register and its E-stop flag."""
        self._require_axes()
        return self._read_user_io()

    @_device_call
    def check_faults(self) -> None:
        """Raise what keeps the unit from following commands: E-stop, an auto-stopped axis, a lost zero."""
        axes = self._require_axes()
        self._check_estop()
        for ax in axes:
            if self._events(ax.index) & Event.MOTION_ERROR:
                raise MotionError(f"Biclops {ax.name} axis stopped on a position error (stall or obstruction)", ax.name)
            if self._homed[ax.index] and self._tx(ax.index, Op.GET_CAPTURE_SOURCE)[0] != CAPTURE_HOME:
                raise self._lost_zero()

