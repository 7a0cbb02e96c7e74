"""Biclops driver: unit conversions, then the real driver against the emulator.

The driver opens the emulator's in-process ``emu://`` port and every wait (read timeouts, polls, the pan
worker's ticks) runs on a virtual clock: the tests are deterministic and take no real time to speak of.
The few marked ``realtime`` run the same driver over a real pseudo-terminal on the wall clock.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from structlog.testing import capture_logs

from pfd.config import PfdConfig, with_overrides
from pfd.drivers.biclops import Biclops
from pfd.drivers.biclops_axes import AxisUnits, read_home_file, write_home_file
from pfd.drivers.biclops_pan_unit import BiclopsPanUnit
from pfd.drivers.pmd.codec import encode_command
from pfd.drivers.pmd.tables import Op
from pfd.errors import (
    ChecksumError,
    ConfigError,
    DeviceConnectionError,
    DeviceInitError,
    DeviceStatusError,
    DeviceTimeoutError,
    EStopError,
    MotionError,
    NotHomedError,
)
from pfd.sim_drivers.biclops_emulator import (
    BiclopsEmulatorCore,
    BiclopsEmulatorOptions,
    InProcessBiclopsEmulator,
    PtyBiclopsEmulator,
)
from pfd.sim_drivers.virtual_clock import VirtualClock

DEG = math.pi / 180


# --- units (pure) ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cpr", "deg_s", "deg_s2", "vel_word", "acc_word"),
    [
        (12000, 150, 300, 67108, 27),
        (12000, 170, 3000, 76056, 274),
        (20000, 150, 300, 111848, 45),
        (20000, 170, 3000, 126761, 458),
    ],
)
def test_worked_unit_examples(cpr: int, deg_s: float, deg_s2: float, vel_word: int, acc_word: int) -> None:
    units = AxisUnits(cpr, 204.8e-6)
    assert units.velocity_word(deg_s * DEG) == vel_word
    assert units.acceleration_word(deg_s2 * DEG) == acc_word


def test_units_floor_at_what_the_navigator_accepts() -> None:
    units = AxisUnits(12000, 205e-6)
    assert units.velocity_word(0.0) == 1
    assert units.acceleration_word(0.0) == 2
    assert units.velocity_word(-150 * DEG) == units.velocity_word(150 * DEG)


def test_counts_truncate_toward_zero_and_follow_the_sign() -> None:
    units = AxisUnits(12000, 205e-6)
    assert units.counts(90 * DEG) == 3000
    assert units.counts(-90 * DEG) == -3000
    assert units.counts(0.0299 * DEG) == 0  # 0.997 counts
    assert units.counts(-0.0299 * DEG) == 0
    assert units.angle(3000) == pytest.approx(math.pi / 2)
    flipped = AxisUnits(12000, 205e-6, sign=-1)
    assert flipped.counts(90 * DEG) == -3000
    assert flipped.angle(-3000) == pytest.approx(math.pi / 2)


def test_home_file_round_trip_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "biclops.home"
    write_home_file(path, {"pan": (-172, 12000), "tilt": (3, 12000)})
    assert read_home_file(path) == {"pan": (-172, 12000), "tilt": (3, 12000)}
    path.write_text("pan 1 12000\n")
    with pytest.raises(ConfigError, match="home_file"):
        read_home_file(path)
    path.write_text("pan x 12000\ntilt 0 12000\n")
    with pytest.raises(ConfigError, match="malformed"):
        read_home_file(path)
    with pytest.raises(ConfigError, match="cannot read"):
        read_home_file(tmp_path / "missing.home")


# --- configuration and ports with no unit -----------------------------------------------------------------


COUNT = 2 * math.pi / 12000
"""One encoder count of the emulated unit, in radians."""


def _cfg(tmp_path: Path, pan: dict[str, object] | None = None, **biclops: object) -> PfdConfig:
    """Short timeouts and brisk homing profiles, so the whole file stays fast."""
    base = {
        "pan_counts_per_rev": 12000,
        "reply_timeout_s": 0.03,
        "attempts": 3,
        "home_file": str(tmp_path / "biclops.home"),
        "pan_home_speed_deg": 360.0,
        "pan_home_accel_deg": 5000.0,
        "tilt_home_speed_deg": 240.0,
        "tilt_home_accel_deg": 5000.0,
        "tilt_run_accel_deg": 5000.0,
    }
    base.update(biclops)
    return with_overrides(PfdConfig(), biclops=base, pan=pan or {})


def test_counts_per_rev_must_be_set(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, pan_counts_per_rev=0)
    with pytest.raises(ConfigError, match="pan_counts_per_rev.*12000 or 20000"):
        Biclops(cfg.biclops, cfg.pan, port=str(tmp_path / "nothing")).open()


def test_missing_port_is_a_connection_error(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    with pytest.raises(DeviceConnectionError, match="cannot open the Biclops pan-tilt unit on .*nothing"):
        Biclops(cfg.biclops, cfg.pan, port=str(tmp_path / "nothing")).open()


def test_silent_port_fails_the_baud_search_with_a_clear_message(tmp_path: Path) -> None:
    """The target rate is tried right after the power-on rate: a unit that was not power-cycled is there."""
    cfg = _cfg(tmp_path, baud_search=[9600, 19200, 57600], target_baud=57600, reply_timeout_s=0.01)
    clock = VirtualClock()
    with InProcessBiclopsEmulator(clock=clock) as emu:
        emu.core.silence(math.inf)
        dev = Biclops(cfg.biclops, cfg.pan, port=emu.port, clock=clock, sleeper=clock)
        with pytest.raises(DeviceConnectionError, match="no reply from Biclops .* 9600, 57600, 19200 baud .*powered"):
            dev.open()
        assert not dev.is_open
        assert dev.link.stats.resyncs == 3
        assert clock() == pytest.approx(3 * 4 * 0.01)  # four sync bytes a rate, each waited for its timeout


# --- against the emulator -----------------------------------------------------------------------------------


Emulator = InProcessBiclopsEmulator | PtyBiclopsEmulator


class Timeline:
    """Where a test's time comes from: a virtual clock behind in-process ports, or the wall clock behind
    pseudo-terminals (``realtime``). Drivers and emulators made here share it."""

    def __init__(self, virtual: bool) -> None:
        self.clock = VirtualClock() if virtual else None
        self._emulators: list[Emulator] = []

    def now(self) -> float:
        return time.monotonic() if self.clock is None else self.clock()

    def timing(self) -> dict[str, object]:
        """The clock and sleeper keywords of a driver on this timeline."""
        return {} if self.clock is None else {"clock": self.clock, "sleeper": self.clock}

    def emulator(self, **options: object) -> Emulator:
        core = BiclopsEmulatorCore(BiclopsEmulatorOptions(**options))  # type: ignore[arg-type]
        emu: Emulator
        if self.clock is None:
            emu = PtyBiclopsEmulator(core)
            emu.start()
        else:
            emu = InProcessBiclopsEmulator(core, clock=self.clock)
        self._emulators.append(emu)
        return emu

    def pause(self, seconds: float) -> None:
        """Let ``seconds`` pass: the wall clock's, or the virtual clock's (moved by the driver's threads if it
        is held for them, else at once)."""
        if self.clock is None:
            time.sleep(seconds)
        elif math.isinf(self.clock.limit):
            self.clock.sleep(seconds)
        else:
            self.clock.advance(seconds)

    def until(self, predicate: Callable[[], bool], timeout: float = 2.0, step: float = 0.01) -> bool:
        """Whether ``predicate`` comes true within ``timeout``, looked at every ``step``."""
        deadline = self.now() + timeout
        while not predicate():
            if self.now() >= deadline:
                return False
            self.pause(step)
        return True

    async def run(self, step: Awaitable[None], *, last: bool = False) -> None:
        """Await a pan unit's start or stop (see :meth:`VirtualClock.pace`)."""
        await (step if self.clock is None else self.clock.pace(step, last=last))

    def close(self) -> None:
        if self.clock is not None:
            self.clock.release()
        for emu in self._emulators:
            emu.stop()


VIRTUAL = "virtual"
PTY = pytest.param("pty", marks=pytest.mark.realtime)
"""Parametrise ``timeline`` (indirectly) with both to run a test in-process and over a real pty."""


@pytest.fixture
def timeline(request: pytest.FixtureRequest) -> Iterator[Timeline]:
    line = Timeline(virtual=getattr(request, "param", VIRTUAL) == VIRTUAL)
    yield line
    line.close()


@pytest.fixture
def emulator(timeline: Timeline) -> Callable[..., Emulator]:
    """Make emulators with the given options on the test's timeline; all are stopped at the end."""
    return timeline.emulator


@pytest.fixture
def device(timeline: Timeline) -> Iterator[Callable[..., Biclops]]:
    """Build Biclops drivers for a config and port on the test's timeline; all are closed at the end."""
    made: list[Biclops] = []

    def make(cfg: PfdConfig, port: str, **kwargs: object) -> Biclops:
        dev = Biclops(cfg.biclops, cfg.pan, port=port, **timeline.timing(), **kwargs)  # type: ignore[arg-type]
        made.append(dev)
        return dev

    yield make
    for dev in made:
        dev.close()


def _ready(dev: Biclops, cfg: PfdConfig) -> Biclops:
    """Open and make ready from a stored zero at the power-on position (no homing run)."""
    write_home_file(Path(cfg.biclops.home_file), {"pan": (0, 12000), "tilt": (0, 12000)})
    assert dev.prepare(stored=True)
    return dev


def _grouped(trace: list[tuple[float, str, bytes]]) -> list[tuple[str, bytes]]:
    """The trace with consecutive writes (and reads) joined."""
    out: list[tuple[str, bytes]] = []
    for _, direction, data in trace:
        if out and out[-1][0] == direction:
            out[-1] = (direction, out[-1][1] + data)
        else:
            out.append((direction, data))
    return out


def _angle(emu: Emulator, axis: int) -> float:
    with emu.lock:
        return emu.core.axis_angle(axis)


def _rate(emu: Emulator, axis: int) -> float:
    with emu.lock:
        return emu.core.axis_rate(axis)


def _log(emu: Emulator) -> list[str]:
    """The opcode names the emulated unit has received, in order."""
    with emu.lock:
        return [name for *_, name in emu.core.log]


def test_clean_connect_shows_the_reference_wire_pattern(tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    trace: list[tuple[float, str, bytes]] = []
    dev = device(_cfg(tmp_path, target_baud=9600), emu.port, trace=lambda *e: trace.append(e))
    dev.open()
    zeros, noop, ok = b"\x00" * 4, encode_command(0, Op.NO_OPERATION), b"\x00\x00"
    assert _grouped(trace)[:9] == [
        ("tx", zeros), ("rx", ok), ("tx", noop), ("rx", ok),
        ("tx", zeros), ("rx", ok), ("tx", noop), ("rx", ok),
        ("tx", encode_command(0, Op.GET_VERSION)),
    ]  # fmt: skip
    assert [t for t, _, _ in trace] == sorted(t for t, _, _ in trace)
    assert (dev.version.family, dev.version.axes) == (2, 2)
    assert dev.sample_time_s == pytest.approx(205e-6)
    assert dev.link.baud == 9600


def test_baud_search_finds_a_unit_at_57600_and_switches_it(tmp_path: Path, emulator, device) -> None:
    emu = emulator(power_on_baud=57600)
    dev = device(_cfg(tmp_path, target_baud=115200), emu.port)
    dev.open()
    assert dev.link.baud == 115200 and emu.core.baud == 115200
    assert emu.core.stop_bits == 2
    assert dev.read_position().pan_counts == 0


@pytest.mark.parametrize("timeline", [VIRTUAL, PTY], indirect=True)
def test_switch_to_416667(timeline: Timeline, tmp_path: Path, emulator, device) -> None:
    """Over a real pty too: the non-standard rate goes through termios2 on both ends."""
    emu = emulator()
    trace: list[tuple[float, str, bytes]] = []
    dev = device(_cfg(tmp_path), emu.port, trace=lambda *e: trace.append(e))
    dev.open()
    assert dev.link.baud == 416667 and emu.core.baud == 416667
    sent = [data for _, direction, data in trace if direction == "tx"]
    assert encode_command(0, Op.GET_SERIAL_PORT_MODE) in sent
    assert encode_command(0, Op.SET_SERIAL_PORT_MODE, (0x0007,)) in sent
    assert dev.transact(0, Op.GET_SAMPLE_TIME) == (205,)


def test_adapter_without_nonstandard_rates_gets_a_clear_message(tmp_path: Path, emulator, device) -> None:
    emu = emulator(refuse_nonstandard_baud=True)
    with pytest.raises(DeviceConnectionError, match="does not answer at 416667.*target_baud"):
        device(_cfg(tmp_path), emu.port).open()


@pytest.mark.parametrize(("chip", "what"), [(0x5120, "family 5"), (0x2140, "4 axes")])
def test_wrong_chip_is_refused(tmp_path: Path, emulator, device, chip: int, what: str) -> None:
    emu = emulator(chip_version=chip)
    dev = device(_cfg(tmp_path, target_baud=9600), emu.port)
    with pytest.raises(DeviceInitError, match=f"0x{chip:04X}.*{what}.*Navigator"):
        dev.open()
    assert not dev.is_open


@pytest.mark.parametrize("start", [(40.0, 5.0), (-0.3, -45.0)])
def test_configure_and_home_end_within_one_count_of_zero(
    tmp_path: Path, emulator, device, start: tuple[float, float]
) -> None:
    """From on the sensors (tilt at 5 deg, pan at -0.3 deg) and off them, tilt first missing toward its stop."""
    emu = emulator(start_angle_deg=start)
    cfg = _cfg(tmp_path)
    dev = device(cfg, emu.port)
    dev.open()
    assert dev.homed == (False, False)
    dev.configure()
    dev.home()
    pan, tilt = _angle(emu, 0), _angle(emu, 1)
    rates = _rate(emu, 0), _rate(emu, 1)
    assert abs(pan) <= COUNT and abs(tilt) <= COUNT
    assert rates == (0.0, 0.0)
    assert dev.homed == (True, True) and dev.is_homed("pan")
    sample = dev.read_position()
    assert abs(sample.pan_counts) <= 1 and abs(sample.tilt_counts) <= 1
    assert read_home_file(Path(cfg.biclops.home_file)) == {
        "pan": (sample.pan_counts, 12000),
        "tilt": (sample.tilt_counts, 12000),
    }


def test_homing_with_a_dead_sensor_fails_cleanly(timeline: Timeline, tmp_path: Path, emulator, device) -> None:
    emu = emulator(hard_stop_deg=(180.0, 20.0))
    with emu.lock:
        emu.core.home_sensor_fault(1, "missing")
    dev = device(_cfg(tmp_path, tilt_hard_limit_deg=20.0), emu.port)
    dev.open()
    dev.configure()
    with pytest.raises(DeviceInitError, match="tilt homing failed.*never triggered"):
        dev.home(axes=("tilt",))
    assert not dev.is_homed("tilt")
    assert timeline.until(lambda: _rate(emu, 1) == 0.0)


def test_pseudo_velocity_stops_at_the_soft_limit_and_sends_only_changes(timeline: Timeline, tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, pan={"limit_deg": 20.0}, command_horizon_s=0.0)  # aim at the soft limit
    dev = _ready(device(cfg, emu.port), cfg)
    dev.set_velocity(math.radians(170), 0.0)
    before = dev.link.stats.transactions
    dev.set_velocity(math.radians(170), 0.0)
    assert dev.link.stats.transactions == before  # nothing changed, nothing sent
    assert timeline.until(lambda: _rate(emu, 0) == 0.0 and _angle(emu, 0) > 0.3)
    assert _angle(emu, 0) == pytest.approx(math.radians(20.0), abs=COUNT)
    dev.set_velocity(math.radians(-500), 0.0)  # clamped to pan.max_rate_deg
    assert timeline.until(lambda: abs(_rate(emu, 0)) > 0.0)
    assert abs(_rate(emu, 0)) <= math.radians(170) * 1.001
    assert timeline.until(lambda: _rate(emu, 0) == 0.0 and _angle(emu, 0) < -0.3)
    assert _angle(emu, 0) == pytest.approx(math.radians(-20.0), abs=COUNT)
    assert _angle(emu, 1) == 0.0


def test_pan_sign_maps_positive_rates_to_negative_counts(timeline: Timeline, tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, pan_sign=-1, command_horizon_s=0.2)
    dev = _ready(device(cfg, emu.port), cfg)
    dev.set_velocity(math.radians(30), 0.0)
    assert timeline.until(lambda: _angle(emu, 0) < -math.radians(2))
    assert dev.read_position().pan > math.radians(2)
    dev.halt()
    assert timeline.until(lambda: _rate(emu, 0) == 0.0)


LINE_FAULTS: dict[str, Callable[[BiclopsEmulatorCore], None]] = {
    "dropped": lambda c: c.drop_replies(1),
    "bad-checksum": lambda c: c.corrupt_replies(1, "checksum"),
    "bad-data": lambda c: c.corrupt_replies(1, "data"),
    "truncated": lambda c: c.truncate_replies(1),
    "corrupt-command": lambda c: c.flip_command_bits(1),
    "stray-byte": lambda c: c.stray_bytes(b"\x55"),
    "late": lambda c: c.delay_replies(0.06),
    "late-beyond-a-probe": lambda c: c.delay_replies(0.1),
}


def test_line_faults_are_recovered_by_resync(tmp_path: Path, emulator, device) -> None:
    """Each fault hits one reply (or command) of a read-back; the read still returns the right value."""
    emu = emulator()
    cfg = _cfg(tmp_path, target_baud=115200)
    dev = _ready(device(cfg, emu.port), cfg)
    stats = dev.link.stats
    for k, (name, fault) in enumerate(LINE_FAULTS.items(), start=1):
        with emu.lock:
            emu.core.set_mechanical(0, math.radians(k))
            fault(emu.core)
        retries = stats.retries
        assert dev.read_position().pan_counts == round(k * 12000 / 360), name
        assert stats.retries > retries, name
        assert dev.transact(0, Op.GET_SAMPLE_TIME) == (205,), name  # and the link is in step afterwards
    assert stats.timeouts >= 3 and stats.checksum_errors >= 3 and stats.device_errors == 0


def test_corrupt_replies_for_good_raise_checksum_error(tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, target_baud=9600)
    dev = _ready(device(cfg, emu.port), cfg)
    with emu.lock:
        emu.core.corrupt_replies(100)
    with pytest.raises(ChecksumError, match="corrupt replies.*3 attempts"):
        dev.read_position()


def test_replies_lost_for_good_time_out_and_the_axis_stops_within_the_horizon(timeline: Timeline, tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, target_baud=115200, command_horizon_s=0.3)
    dev = _ready(device(cfg, emu.port), cfg)
    dev.set_velocity(math.radians(60), 0.0)
    assert timeline.until(lambda: _rate(emu, 0) > 0.0)
    with emu.lock:
        emu.core.silence(30.0)
        logged = len(emu.core.log)
    with pytest.raises(DeviceTimeoutError, match="no reply from Biclops .* after 3 attempts"):
        dev.read_position()
    assert dev.link.stats.timeouts >= 1
    assert len(_log(emu)) == logged  # the unit heard nothing
    assert timeline.until(lambda: _rate(emu, 0) == 0.0, timeout=1.0)
    assert _angle(emu, 0) < math.radians(60) * 0.3 + math.radians(10)


def test_side_effect_commands_are_not_replayed(tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, target_baud=9600)
    dev = _ready(device(cfg, emu.port), cfg)
    with emu.lock:
        emu.core.drop_replies(1, opcode=Op.ADJUST_ACTUAL_POSITION)
    with pytest.raises(DeviceTimeoutError, match="not retried"):
        dev.transact(0, Op.ADJUST_ACTUAL_POSITION, (0, 100))
    assert _log(emu).count("ADJUST_ACTUAL_POSITION") == 1
    assert dev.read_position().pan_counts == 100


def test_device_status_is_raised_with_its_code_and_not_retried(tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, target_baud=9600)
    dev = _ready(device(cfg, emu.port), cfg)
    with emu.lock:
        emu.core.answer_with(0x0E, opcode=Op.SET_POSITION)
        logged = len(emu.core.log)
    with pytest.raises(DeviceStatusError, match="0x0E INVALID_MOVE_INTO_LIMIT") as info:
        dev.move_to(math.radians(10), 0.0)
    assert (info.value.code, info.value.name) == (0x0E, "INVALID_MOVE_INTO_LIMIT")
    assert dev.link.stats.device_errors == 1 and dev.link.stats.retries == 0
    assert _log(emu)[logged:].count("SET_POSITION") == 1
    dev.move_to(math.radians(10), 0.0, wait=True, timeout=2.0)
    assert _angle(emu, 0) == pytest.approx(math.radians(10), abs=COUNT)


def test_power_glitch_makes_the_next_motion_command_raise_not_homed(tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, target_baud=9600)
    dev = _ready(device(cfg, emu.port), cfg)
    dev.set_velocity(math.radians(20), 0.0)
    with emu.lock:
        emu.core.power_glitch()
    with pytest.raises(NotHomedError, match="lost its zero"):
        dev.set_velocity(math.radians(-20), 0.0)
    assert dev.homed == (False, False)
    with pytest.raises(NotHomedError):
        dev.move_to(0.0, 0.0)


def test_power_glitch_after_a_baud_switch_needs_a_reconnect_then_homing(tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, target_baud=115200)
    dev = _ready(device(cfg, emu.port), cfg)
    with emu.lock:
        emu.core.power_glitch()
    with pytest.raises(DeviceTimeoutError):
        dev.read_position()
    dev.open()
    assert dev.link.baud == 115200 and dev.homed == (False, False)
    with pytest.raises(NotHomedError):
        dev.set_velocity(0.1, 0.0)


def test_estop_and_stall_are_reported(timeline: Timeline, tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, target_baud=115200)
    dev = _ready(device(cfg, emu.port), cfg)
    assert not dev.read_user_io().estop
    dev.check_faults()
    with emu.lock:
        emu.core.estop(True)
    assert dev.read_user_io().estop
    with pytest.raises(EStopError, match="E-stop"):
        dev.check_faults()
    with pytest.raises(EStopError):
        dev.enable()
    with emu.lock:
        emu.core.estop(False)
    dev.enable()
    dev.set_velocity(math.radians(60), 0.0)
    with emu.lock:
        emu.core.stall(0)
    assert timeline.until(lambda: not dev.read_status()["pan"].motor_on)
    status = dev.read_status()["pan"]
    assert status.motion_error and status.homed
    with pytest.raises(MotionError) as info:
        dev.check_faults()
    assert info.value.axis == "pan"
    with pytest.raises(MotionError):
        dev.set_velocity(math.radians(-60), 0.0)
    with emu.lock:
        emu.core.stall(0, False)
    dev.set_velocity(math.radians(-60), 0.0, reenable=True)
    assert timeline.until(lambda: _rate(emu, 0) < 0.0)
    dev.halt()


def test_unplugged_adapter_is_a_connection_error(tmp_path: Path, emulator, device) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, target_baud=9600)
    dev = _ready(device(cfg, emu.port), cfg)
    emu.unplug()
    with pytest.raises(DeviceConnectionError, match="unplugged"):
        dev.read_position()


# --- the pan unit ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("timeline", [VIRTUAL, PTY], indirect=True)
def test_pan_unit_streams_state_follows_rate_and_stops_at_rest(timeline: Timeline, tmp_path: Path, emulator) -> None:
    emu = emulator()
    cfg = _cfg(tmp_path, poll_hz=50.0, homing="stored")
    write_home_file(Path(cfg.biclops.home_file), {"pan": (0, 12000), "tilt": (0, 12000)})
    unit = BiclopsPanUnit(cfg, port=emu.port, **timeline.timing())  # type: ignore[arg-type]

    async def scenario() -> tuple[list, object, object]:
        await timeline.run(unit.start())
        first = unit.state()  # a reading as soon as start() returns: the daemon need not home it again
        assert first is not None and first.homed and abs(first.angle) < COUNT
        seen = []
        unit.command_rate(math.radians(40))
        t_end = timeline.now() + 0.6
        while timeline.now() < t_end:
            state = unit.state()
            if state is not None and (not seen or state.t != seen[-1].t):
                seen.append(state)
            timeline.pause(0.002)
        unit.park()
        assert timeline.until(lambda: abs(_angle(emu, 0)) < COUNT and _rate(emu, 0) == 0.0)
        timeline.pause(0.05)
        parked = unit.state()
        await timeline.run(unit.stop(), last=True)
        return seen, parked, unit.health()

    seen, parked, health = asyncio.run(scenario())
    if timeline.clock is not None:  # a reading every 20 ms of virtual time, over 0.6 s and at both ends
        assert len(seen) == 31  # the fault check every 0.2 s moves a reading's stamp by its transactions
        assert np.all(np.abs(np.diff([s.t for s in seen]) - 0.02) <= 0.006)
    else:
        assert 18 <= len(seen) <= 33  # about poll_hz readings a second
    last = seen[-1]
    assert last.homed and last.rate == pytest.approx(math.radians(40), rel=0.05)
    assert last.angle == pytest.approx(math.radians(40) * 0.6, abs=math.radians(4))
    assert abs(parked.angle) < COUNT and parked.rate == 0.0
    assert _rate(emu, 0) == 0.0 and _rate(emu, 1) == 0.0
    assert not unit.device.is_open
    assert health["errors"] == {} and health["transactions"] > 50
    assert read_home_file(Path(cfg.biclops.home_file)) == {"pan": (0, 12000), "tilt": (0, 12000)}


def _stored_unit(tmp_path: Path, timeline: Timeline, emu: Emulator, **biclops: object) -> BiclopsPanUnit:
    """A pan unit on the emulator, its zero loaded from a home file (no homing run)."""
    cfg = _cfg(tmp_path, homing="stored", **biclops)
    write_home_file(Path(cfg.biclops.home_file), {"pan": (0, 12000), "tilt": (0, 12000)})
    return BiclopsPanUnit(cfg, port=emu.port, **timeline.timing())  # type: ignore[arg-type]


async def _slew_out(unit: BiclopsPanUnit, timeline: Timeline, emu: Emulator) -> None:
    """Start the unit and pan it at 120 deg/s until it is past 59 deg, still moving."""
    await timeline.run(unit.start())
    unit.command_rate(math.radians(120))
    assert timeline.until(lambda: _angle(emu, 0) > math.radians(59), 3.0)


def test_stop_after_park_waits_for_the_park_on_the_unit(timeline: Timeline, tmp_path: Path, emulator) -> None:
    """SIGTERM's sequence (rate 0, park, stop) at once, the pan far out: the unit ends at the park angle."""
    emu = emulator()
    unit = _stored_unit(tmp_path, timeline, emu)

    async def scenario() -> None:
        await _slew_out(unit, timeline, emu)
        unit.command_rate(0.0)
        unit.park()
        await timeline.run(unit.stop(), last=True)

    with capture_logs() as logs:
        asyncio.run(scenario())
    assert abs(_angle(emu, 0)) < math.radians(1.0) and _rate(emu, 0) == 0.0
    assert [e["event"] for e in logs if e["event"].startswith("biclops_park")] == ["biclops_parked"]


def test_a_park_that_cannot_finish_is_logged_and_halted(timeline: Timeline, tmp_path: Path, emulator) -> None:
    emu = emulator()
    unit = _stored_unit(tmp_path, timeline, emu, park_timeout_s=0.1)

    async def scenario() -> None:
        await _slew_out(unit, timeline, emu)
        unit.park()
        await timeline.run(unit.stop(), last=True)

    with capture_logs() as logs:
        asyncio.run(scenario())
    (warning,) = [e for e in logs if e["event"] == "biclops_park_incomplete"]
    assert warning["timeout_s"] == 0.1 and "did not finish in time" in warning["error"]
    assert timeline.until(lambda: _rate(emu, 0) == 0.0) and _angle(emu, 0) > math.radians(30)  # halted on the way


def test_a_frozen_host_leaves_the_pan_stopped_within_the_command_horizon(timeline: Timeline, tmp_path: Path, emulator) -> None:
    """The default horizon (0.5 s): the unit hears nothing more (a host stopped with SIGSTOP, a dead
    adapter) and the axis stops where the last command aimed, half a second of travel on."""
    assert PfdConfig().biclops.command_horizon_s == 0.5
    emu = emulator()
    unit = _stored_unit(tmp_path, timeline, emu)
    rate = math.radians(100)

    async def scenario() -> float:
        await timeline.run(unit.start())
        unit.command_rate(rate)
        assert timeline.until(lambda: _angle(emu, 0) > math.radians(20), 3.0)
        with emu.lock:
            emu.core.silence(60.0)
            frozen_at = emu.core.axis_angle(0)
        assert timeline.until(lambda: _rate(emu, 0) == 0.0, 3.0)
        await timeline.run(unit.stop(), last=True)
        return frozen_at

    frozen_at = asyncio.run(scenario())
    # Travel after the last command heard: at most 0.5 s at the rate (plus the slack of one poll cycle).
    assert _angle(emu, 0) - frozen_at <= rate * (0.5 + 1.0 / PfdConfig().biclops.poll_hz) + math.radians(0.5)


def test_pan_unit_recovers_from_lost_replies_and_rehomes_after_a_power_glitch(timeline: Timeline, tmp_path: Path, emulator) -> None:
    emu = emulator(start_angle_deg=(30.0, 0.0))
    cfg = _cfg(tmp_path, poll_hz=40.0, target_baud=115200, homing="stored", attempts=2)
    write_home_file(Path(cfg.biclops.home_file), {"pan": (0, 12000), "tilt": (0, 12000)})  # pan 0 = mechanical 30 deg
    unit = BiclopsPanUnit(cfg, port=emu.port, **timeline.timing())  # type: ignore[arg-type]

    async def scenario() -> dict:
        await timeline.run(unit.start())
        unit.command_rate(math.radians(30))
        assert timeline.until(lambda: _rate(emu, 0) > 0.0)
        with emu.lock:
            emu.core.drop_replies(cfg.biclops.attempts, opcode=Op.GET_ACTUAL_POSITION)  # one read fails for good
            logged = len(emu.core.log)
        assert timeline.until(lambda: unit.health()["recoveries"] == 1)
        assert unit.health()["errors"] == {"DeviceTimeoutError": 1} and unit.health()["rehomes"] == 0
        after = _log(emu)[logged:]
        assert "SET_STOP_MODE" in after[: after.index("GET_HOST_IO_ERROR")]  # halted before reconnecting
        stale = unit.state()
        with emu.lock:
            emu.core.power_glitch()
        assert timeline.until(lambda: unit.health()["rehomes"] >= 1, 8.0, step=0.05)
        timeline.pause(0.2)
        fresh = unit.state()
        assert fresh is not None and stale is not None and fresh.t > stale.t and fresh.homed
        await timeline.run(unit.stop(), last=True)
        return unit.health()

    health = asyncio.run(scenario())
    assert health["rehomes"] == 1 and health["recoveries"] >= 2
    assert set(health["errors"]) == {"DeviceTimeoutError"}
    assert abs(_angle(emu, 0)) < math.radians(15)  # re-homed on the sensor, not from the stale file
    assert _rate(emu, 0) == 0.0
