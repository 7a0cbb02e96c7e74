"""The robuLAB10 base driver against the PURE emulator: in-process on a virtual clock (deterministic, and
faster than real time), and, in the tests marked realtime, over UDP on 127.0.0.1 on the wall clock."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import struct
from collections.abc import AsyncIterator, Callable, Coroutine
from typing import Any, TypeVar

import pytest
from virtual_loop import run_virtual

from pfd.config import PfdConfig, with_overrides
from pfd.diag.robulab import diagnose, diagnose_robulab
from pfd.drivers.pure.codec import BatteryState
from pfd.drivers.pure.client import DatagramEndpoint, Trace
from pfd.drivers.robulab import RobulabBase
from pfd.errors import DeviceTimeoutError
from pfd.sim_drivers.loopback import DatagramNetwork
from pfd.sim_drivers.robulab_emulator import (
    ROBUROC4_INSTANCE_MAP,
    AsyncPureEmulator,
    DriveProperties,
    PureEmulatorCore,
    PureEmulatorOptions,
    PureServer,
    UdpPureEmulator,
)

T = TypeVar("T")
DRIVE12 = struct.Struct("<BHBff")
LATENCY_S = 0.0002
"""One way across the in-memory network, a wired link's: round trips take time, as on the robot."""
Emulator = AsyncPureEmulator | UdpPureEmulator


class Bench:
    """Where the driver meets its emulator: in-process through an in-memory network on a virtual-time loop,
    or (``udp``) through UDP on 127.0.0.1 to the emulator's thread, on the wall clock."""

    def __init__(self, udp: bool = False) -> None:
        self.network = None if udp else DatagramNetwork(LATENCY_S)

    def run(self, scenario: Coroutine[Any, Any, T]) -> T:
        return asyncio.run(scenario) if self.network is None else run_virtual(scenario)

    def endpoint(self) -> DatagramEndpoint:
        if self.network is None:
            return asyncio.get_running_loop().create_datagram_endpoint
        return self.network.create_datagram_endpoint

    @contextlib.asynccontextmanager
    async def emulator(
        self, options: PureEmulatorOptions | None = None, props: DriveProperties | None = None
    ) -> AsyncIterator[Emulator]:
        core = PureEmulatorCore(options, props)
        if self.network is None:
            with UdpPureEmulator(core) as udp:
                yield udp
            return
        emu = AsyncPureEmulator(core)
        await emu.start(self.network.create_datagram_endpoint)
        try:
            yield emu
        finally:
            emu.stop()

    def base(self, cfg: PfdConfig, trace: Trace | None = None) -> RobulabBase:
        """A base to use as ``async with bench.base(cfg) as base``: started, and stopped however the block ends."""
        return RobulabBase(cfg, clock=asyncio.get_running_loop().time, trace=trace, endpoint=self.endpoint())


@pytest.fixture
def bench(request: pytest.FixtureRequest) -> Bench:
    """The virtual bench; a test parametrized with BOTH_BENCHES runs on the UDP one too, as a realtime test."""
    return Bench(udp=getattr(request, "param", "virtual") == "udp")


BOTH_BENCHES = pytest.mark.parametrize(
    "bench", ["virtual", pytest.param("udp", marks=pytest.mark.realtime)], indirect=True
)


def config(address: tuple[str, int] | None, robot: dict[str, Any] | None = None, **robulab: Any) -> PfdConfig:
    assert address is not None, "the emulator is not serving"
    host, port = address
    settings = {"host": host, "port": port, "local_host": "127.0.0.1", "local_port": 0, "battery_period": 10, **robulab}
    return with_overrides(PfdConfig(), robulab=settings, robot=robot or {})


async def drive_for(base: RobulabBase, seconds: float, v: float, omega: float = 0.0, rate_hz: float = 30.0) -> None:
    """What the daemon's loop does: command at its own rate."""
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        base.command(v, omega)
        await asyncio.sleep(1.0 / rate_hz)


async def wait_for(predicate: Callable[[], bool], timeout: float, step: float = 0.02) -> bool:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while loop.time() < end:
        if predicate():
            return True
        await asyncio.sleep(step)
    return predicate()


def drive_commands_in(emu: PureServer, since_tick: int = 0) -> list[tuple[int, int, float, float]]:
    """(tick, enable, v, omega) of every 12-byte drive command the emulator received."""
    with emu.lock:
        log = list(emu.core.log)
    return [
        (e.tick, *DRIVE12.unpack(e.data)[2:])
        for e in log
        if e.direction == "in" and e.tick >= since_tick and len(e.data) == 12 and e.data[0] == 0xFF
    ]


def ticks(emu: PureServer) -> int:
    with emu.lock:
        return emu.core.ticks


# -- discovery, limits ------------------------------------------------------------------------------------


def test_discovery_limits_and_pose_reset_on_the_robulab10_map(bench: Bench) -> None:
    props = DriveProperties(
        max_v=0.8, min_v=-0.5, max_omega=1.5, min_omega=-1.5, accel=0.4, decel=0.6, alpha=3.0, width=0.42
    )

    async def scenario() -> None:
        async with bench.emulator(props=props) as emu:
            cfg = config(emu.address, robot={"max_v": 1.0, "max_omega": 1.2, "max_accel": 1.0, "max_alpha": 2.5})
            async with bench.base(cfg) as base:
                assert dict(base.services.instances) == {"differential": 3, "localization": 5, "battery": 10}
                assert base.services.found_by["differential"] == "type"
                assert base.services.found_by["battery"] == "name"
                lim = base.limits()
                assert lim.max_v == pytest.approx(0.8) and lim.max_omega == pytest.approx(1.2)
                assert lim.max_accel == pytest.approx(0.4) and lim.max_alpha == pytest.approx(2.0)
                assert lim.track_width == pytest.approx(0.42, abs=1e-6)
                assert base.odometry() is not None  # from the start-up GET
                base.command(5.0, -9.0)
                await asyncio.sleep(0.15)
                sent = drive_commands_in(emu)[-1]
                assert sent[1] == 1 and sent[2] == pytest.approx(0.8) and sent[3] == pytest.approx(-1.2)
                base.command(-5.0, math.nan)
                await asyncio.sleep(0.15)
                assert drive_commands_in(emu)[-1][1:] == (1, 0.0, 0.0)  # a non-finite command is a stop
                base.command(-5.0, 0.0)
                await asyncio.sleep(0.15)
                assert drive_commands_in(emu)[-1][2] == pytest.approx(-0.5)
                await base.reset_pose(1.0, 2.0, 0.5)
                with emu.lock:
                    assert emu.core.model.pose() == pytest.approx((1.0, 2.0, 0.5), abs=0.01)  # still rolling
                assert await wait_for(lambda: base.battery() == (BatteryState.OK, 80), 0.5)
                with emu.lock:
                    emu.core.battery(3, 9)
                assert await wait_for(lambda: base.battery() == (BatteryState.CRITICAL, 9), 0.5)

    bench.run(scenario())


def test_discovery_on_a_permuted_roburoc4_map_and_layouts(bench: Bench) -> None:
    options = PureEmulatorOptions(variant="roburoc4", instance_map=dict(ROBUROC4_INSTANCE_MAP))

    async def scenario() -> tuple[float, dict[str, Any], Emulator]:
        async with bench.emulator(options) as emu:
            async with bench.base(config(emu.address, variant="roburoc4")) as base:
                assert dict(base.services.instances) == {"differential": 6, "localization": 5, "battery": 4}
                assert base.properties is not None and base.properties.speeds is not None  # 52-byte properties
                await drive_for(base, 1.0, 0.2)
                assert base.status().enabled and base.status().error == ""  # 27-byte status, no status byte
                odom = base.odometry()
                return odom.pose.x, base.health(), emu

    x, health, emu = bench.run(scenario())
    assert 0.1 < x < 0.25
    assert health["bad_datagrams"] == 0
    with emu.lock:
        assert emu.core.counters["bad_length"] == 0 and emu.core.counters["commands"] > 10


def test_omega_sign_mirrors_commands_and_odometry(bench: Bench) -> None:
    """A base whose positive turn rate is clockwise: pfd still sees REP-103 (counter-clockwise) angles."""

    async def scenario() -> tuple[float, float, Emulator]:
        async with bench.emulator() as emu:
            async with bench.base(config(emu.address, omega_sign=-1)) as base:
                await drive_for(base, 0.6, 0.0, 0.5)
                odom = base.odometry()
                return odom.pose.theta, odom.omega, emu

    theta, omega, emu = bench.run(scenario())
    with emu.lock:
        base_theta = emu.core.model.pose()[2]
    assert all(c[3] == pytest.approx(-0.5) for c in drive_commands_in(emu) if c[1] == 1)
    assert base_theta < -0.1 and theta == pytest.approx(-base_theta, abs=0.03)
    assert omega == pytest.approx(0.5, abs=0.02)


def test_a_refused_directory_falls_back_to_the_known_map(bench: Bench) -> None:
    async def scenario() -> dict[str, str]:
        async with bench.emulator() as emu:
            with emu.lock:
                emu.core.inject_result(0x00, 0x02)  # the first GET is the Directory's
            async with bench.base(config(emu.address)) as base:
                return dict(base.services.found_by)

    assert bench.run(scenario()) == {"differential": "fallback", "localization": "fallback", "battery": "fallback"}


def check_diagnostic(report: dict[str, Any], emu: Emulator) -> None:
    """The report of a still base with the emulator's defaults, and the base never moved."""
    with emu.lock:
        pose = emu.core.model.pose()
    assert emu.address is not None
    assert report["ok"] and report["host"] == "127.0.0.1" and report["port"] == emu.address[1]
    assert {"instance": 3, "type": "0x4005", "type_name": "DIFFERENTIAL", "name": "Differential"} in report["services"]
    assert report["properties"]["width"] == pytest.approx(0.35) and report["limits"]["max_v"] == pytest.approx(1.0)
    assert 0 < report["rtt_ms"] < 50 and report["pose"] == {"x": 0.0, "y": 0.0, "theta": 0.0}
    assert report["rates_hz"]["drive"] == pytest.approx(20, abs=3) and report["rates_hz"]["pose"] == pytest.approx(
        20, abs=3
    )
    assert report["zero_test"]["ok"] and report["zero_test"]["drive_statuses"] >= 15
    assert report["drive_status"]["state"] == "ENABLED" and report["battery"] == {"state": "OK", "percent": 80}
    assert pose == (0.0, 0.0, 0.0) and all(c[2:] == (0.0, 0.0) for c in drive_commands_in(emu))


def test_diagnostic_reports_without_moving_the_base(bench: Bench) -> None:
    async def scenario() -> tuple[dict[str, Any], Emulator]:
        async with bench.emulator() as emu:
            return await diagnose(bench.base(config(emu.address))), emu

    report, emu = bench.run(scenario())
    check_diagnostic(report, emu)
    assert report["rtt_ms"] == pytest.approx(2e3 * LATENCY_S)  # the in-memory network's, exactly


@pytest.mark.realtime
def test_diagnostic_over_udp_reports_without_moving_the_base() -> None:
    """``pfd diag robulab``'s own entry point, on its own event loop, against the emulator's UDP thread."""
    with UdpPureEmulator() as emu:
        report = diagnose_robulab(config(emu.address))
    check_diagnostic(report, emu)


def test_a_silent_base_fails_with_what_to_check(bench: Bench) -> None:
    async def scenario() -> None:
        async with bench.emulator() as emu:
            emu.silence(5.0)
            cfg = config(emu.address, request_timeout_s=0.05, attempts=2)
            with pytest.raises(
                DeviceTimeoutError, match=r"no reply from the robuLAB10 at 127\.0\.0\.1:\d+ .*robulab\.host"
            ):
                await diagnose(bench.base(cfg))

    bench.run(scenario())


# -- motion, keep-alive, command timeout, packet loss ---------------------------------------------------


def test_constant_command_moves_the_pose_even_with_20_percent_loss(bench: Bench) -> None:
    """Lossless and lossy runs side by side: the lossy base follows as well, its requests retried."""

    async def one(emu: Emulator, attempts: int) -> tuple[float, float, dict[str, Any]]:
        async with bench.base(config(emu.address, attempts=attempts)) as base:
            x0 = base.odometry().pose.x
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            await drive_for(base, 2.5, 0.2)
            elapsed = loop.time() - t0
            await asyncio.sleep(0.1)
            return base.odometry().pose.x - x0, elapsed, base.health()

    async def both() -> list[tuple[float, float, dict[str, Any]]]:
        async with bench.emulator() as clean, bench.emulator(PureEmulatorOptions(seed=7)) as lossy:
            with lossy.lock:
                lossy.core.drop_in = lossy.core.drop_out = 0.2
            return list(await asyncio.gather(one(clean, 3), one(lossy, 8)))

    (x_clean, t_clean, h_clean), (x_lossy, t_lossy, h_lossy) = bench.run(both())
    ramp_loss = 0.2**2 / (2 * 0.5)  # the emulator's 0.5 m/s^2 ramp up
    assert x_clean == pytest.approx(0.2 * t_clean - ramp_loss, abs=0.06)
    assert x_lossy == pytest.approx(0.2 * t_lossy - ramp_loss, abs=0.06)
    assert x_lossy == pytest.approx(x_clean, abs=0.06)
    assert h_clean["retries"] == 0 and h_clean["link_losses"] == 0
    assert h_lossy["retries"] > 0 and h_lossy["link_losses"] == 0 and h_lossy["timeouts"] == 0
    assert h_lossy["streams"]["drive"]["count"] < h_clean["streams"]["drive"]["count"]


def test_a_run_is_the_same_every_time_loss_included_and_the_loss_follows_its_seed() -> None:
    """In-process on virtual time nothing but the scenario decides what happens: every datagram, both ways,
    at the same virtual time on every run."""

    def traced(seed: int) -> list[tuple[str, bytes, float]]:
        bench, trace = Bench(), []

        async def scenario() -> None:
            async with bench.emulator(PureEmulatorOptions(seed=seed)) as emu:
                with emu.lock:
                    emu.core.drop_in = emu.core.drop_out = 0.2
                cfg = config(emu.address, attempts=8)
                async with bench.base(cfg, trace=lambda *entry: trace.append(entry)) as base:
                    await drive_for(base, 1.0, 0.2, 0.1)

        bench.run(scenario())
        return trace

    first = traced(7)
    assert len(first) > 100 and first == traced(7)
    assert first != traced(8)


@BOTH_BENCHES
def test_keepalive_feeds_the_watchdog_and_the_driver_zeroes_a_stale_command(bench: Bench) -> None:
    async def scenario() -> tuple[dict[str, Any], float, float, float, int, Emulator]:
        async with bench.emulator() as emu:
            async with bench.base(config(emu.address, command_timeout_s=1.5)) as base:
                start = ticks(emu)
                base.command(0.3, 0.0)  # once, and never again
                await asyncio.sleep(1.3)  # past the emulator's 1 s watchdog
                moving = base.odometry().v
                await asyncio.sleep(0.9)  # past command_timeout_s
                stopped = base.odometry().v
                rate = len(drive_commands_in(emu, start)) / ((ticks(emu) - start) * 0.01)
                return base.health(), moving, stopped, rate, start, emu

    health, moving, stopped, rate, start, emu = bench.run(scenario())
    commands = drive_commands_in(emu, start)
    assert 17 < rate < 23
    assert moving == pytest.approx(0.3, abs=0.01) and abs(stopped) < 0.05
    early = [c for c in commands if c[0] - start < 140]
    late = [c for c in commands if 160 < c[0] - start < 210]  # before stop()'s stop frames
    assert early and all(c[1:] == (1, pytest.approx(0.3), 0.0) for c in early)
    assert late and all(c[1:] == (1, 0.0, 0.0) for c in late)  # held at zero, still enabled
    assert health["command_timeouts"] == 1
    with emu.lock:
        assert emu.core.counters["watchdog_trips"] == 0


# -- link loss, restart ---------------------------------------------------------------------------------


def test_a_silent_base_shows_link_lost_and_recovers_by_itself(bench: Bench) -> None:
    async def scenario() -> tuple[list[str], dict[str, Any]]:
        async with bench.emulator() as emu:
            async with bench.base(config(emu.address)) as base:
                await drive_for(base, 0.3, 0.0)
                assert base.status().enabled
                emu.silence(1.0)
                errors = []
                loop = asyncio.get_running_loop()
                end = loop.time() + 2.0
                while loop.time() < end and not ("link lost" in errors and base.status().enabled):
                    base.command(0.0, 0.0)
                    errors.append(base.status().error)
                    await asyncio.sleep(1 / 30)
                assert loop.time() > end - 1.0  # not back before the server is
                assert base.status().enabled
                return errors, base.health()

    errors, health = bench.run(scenario())
    assert "link lost" in errors and errors[-1] == ""
    assert errors[:10] == [""] * 10  # not before link_loss_s
    assert health["link_losses"] == 1 and health["connected"]
    assert health["resubscribe_failures"] >= 1 and health["timeouts"] >= 1


def test_a_restarted_server_gets_its_subscriptions_back(bench: Bench) -> None:
    async def scenario() -> tuple[bool, dict[str, Any], Emulator]:
        async with bench.emulator() as emu:
            async with bench.base(config(emu.address)) as base:
                await drive_for(base, 0.9, 0.0)  # the controller's clock must be ahead of where it restarts
                with emu.lock:
                    emu.core.restart()
                loop_task = asyncio.create_task(drive_for(base, 2.0, 0.0))
                lost = await wait_for(lambda: base.status().error == "link lost", 1.0)
                back = await wait_for(lambda: base.status().error == "" and base.status().enabled, 1.5)
                loop_task.cancel()
                return lost and back, base.health(), emu

    recovered, health, emu = bench.run(scenario())
    with emu.lock:
        subscribed = {s["service"] for s in emu.core.dump_state()["subscriptions"]}
    assert recovered
    assert health["resubscriptions"] >= 3 and health["restarts_seen"] == 1 and health["link_losses"] == 1
    assert subscribed == set()  # stop() unsubscribed


# -- base faults ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fault", "expected"),
    [
        ("error", "base error"),
        ("estop", "disabled while commanded"),
        ("bumper", "disabled while commanded"),
    ],
)
def test_base_faults_show_in_status_and_clear(bench: Bench, fault: str, expected: str) -> None:
    async def scenario() -> None:
        async with bench.emulator() as emu:
            async with bench.base(config(emu.address, link_loss_s=0.3)) as base:
                await drive_for(base, 0.3, 0.0)
                assert base.status().enabled
                with emu.lock:
                    getattr(emu.core, fault)(on=True)
                task = asyncio.create_task(drive_for(base, 2.0, 0.0))
                assert await wait_for(lambda: expected in base.status().error and not base.status().enabled, 1.0)
                with emu.lock:
                    getattr(emu.core, fault)(on=False)
                assert await wait_for(lambda: base.status().enabled and base.status().error == "", 0.6)
                task.cancel()

    bench.run(scenario())


# -- bad datagrams --------------------------------------------------------------------------------------


class Relay(asyncio.DatagramProtocol):
    """A UDP hop between the driver and the emulator that can slip extra datagrams to the driver."""

    def __init__(self, server: tuple[str, int]) -> None:
        self.server = server
        self.client: tuple[str, int] | None = None
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        assert self.transport is not None
        if addr == self.server:
            if self.client is not None:
                self.transport.sendto(data, self.client)
        else:
            self.client = addr
            self.transport.sendto(data, self.server)

    def inject(self, data: bytes) -> None:
        assert self.transport is not None and self.client is not None
        self.transport.sendto(data, self.client)


def test_bad_datagrams_are_counted_and_ignored(bench: Bench) -> None:
    async def scenario() -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        async with bench.emulator() as emu:
            assert emu.address is not None
            server = emu.address
            transport, relay = await bench.endpoint()(lambda: Relay(server), local_addr=("127.0.0.1", 0))
            try:
                async with bench.base(config(transport.get_extra_info("sockname"))) as base:
                    await drive_for(base, 0.2, 0.1)
                    good = bytes.fromhex(
                        "FF 03 00 39 30 00 00 00 00 00 00 01 CD CC 4C 3E 5C 8F 42 3E 00 00 00 3F 8F C2 F5 3E"
                    )
                    for bad in (
                        good[:20],  # truncated drive status
                        good + b"\x00\x00",  # oversized drive status
                        b"\xff\x63\x00" + bytes(30),  # an instance nobody subscribed to
                        b"\x00\x01\x02",  # an "error telegram"
                        b"\x07\x00\x03\x00\x00",  # a response to no request
                        b"\xff\x03",  # shorter than any header
                        b"",
                    ):
                        relay.inject(bad)
                    with emu.lock:
                        emu.core.truncate_next(2)  # the next two notifications cut in half
                    await drive_for(base, 0.3, 0.1)
                    assert base.status().enabled and base.status().error == ""
                    assert base.odometry().t > loop.time() - 0.2
                    return base.health()
            finally:
                transport.close()

    health = bench.run(scenario())
    assert health["truncated"] >= 4 and health["oversized"] == 1
    assert health["unknown_service"] == 1 and health["unknown"] == 1 and health["unmatched"] == 1
    assert health["link_losses"] == 0


# -- shutdown -------------------------------------------------------------------------------------------


def test_stop_sends_the_stop_frame_three_times_and_unsubscribes(bench: Bench) -> None:
    traced: list[tuple[str, bytes, float]] = []

    async def scenario() -> Emulator:
        async with bench.emulator() as emu:
            base = bench.base(config(emu.address), trace=lambda *entry: traced.append(entry))
            await base.start()
            await drive_for(base, 0.3, 0.25)
            await base.stop()
            await base.stop()  # a second stop does nothing
            base.command(0.5, 0.0)  # and a command after stop sends nothing
            return emu

    emu = bench.run(scenario())
    with emu.lock:
        state = emu.core.dump_state()
        log = list(emu.core.log)
    inbound = [e.data for e in log if e.direction == "in"]
    drive = [d for d in inbound if len(d) == 12 and d[0] == 0xFF]
    assert drive[-3:] == [bytes.fromhex("FF 03 00 00 00 00 00 00 00 00 00 00")] * 3
    last_motion = max(i for i, d in enumerate(inbound) if d in drive and d[3] == 1)
    deletes = [d for d in inbound[last_motion:] if d[0] != 0xFF and d[1] == 0x05]
    assert sorted(struct.unpack_from("<H", d, 4)[0] for d in deletes) == [3, 5, 10]
    assert state["subscriptions"] == [] and state["command"]["enable"] is False
    assert traced[0][:2] == ("out", bytes.fromhex("01 00 00 00"))  # the Directory GET comes first
    assert {d for d, _, _ in traced} == {"in", "out"} and all(b[2] >= a[2] for a, b in itertools.pairwise(traced))
