"""The virtual-time event loop of the tests (tests/virtual_loop.py) and the in-memory datagram network
(pfd.sim_drivers.loopback) that the driver tests run on."""

from __future__ import annotations

import asyncio
import errno
import time

import pytest
from virtual_loop import END_S, VirtualTimeError, run_virtual

from pfd.sim_drivers.loopback import EPHEMERAL_PORTS, DatagramNetwork


def test_a_timeout_fires_at_exactly_its_virtual_time_without_a_wall_wait() -> None:
    async def scenario() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(loop.create_future(), 0.5)
        fired = loop.time()
        await asyncio.sleep(500.0)  # minutes of wall time, were it waited
        return fired, loop.time()

    wall = time.monotonic()
    fired, later = run_virtual(scenario())
    assert fired == 0.5 and later == 500.5
    assert time.monotonic() - wall < 60.0


def test_timers_run_in_time_order_each_at_its_own_time() -> None:
    async def scenario() -> list[tuple[str, float]]:
        loop = asyncio.get_running_loop()
        ran: list[tuple[str, float]] = []

        def run(name: str) -> None:
            ran.append((name, loop.time()))

        for name, delay in (("c", 0.3), ("a", 0.1), ("b", 0.2), ("a2", 0.1)):
            loop.call_later(delay, run, name)
        await asyncio.sleep(1.0)
        return ran

    ran = run_virtual(scenario())
    assert [n for n, _ in ran] == ["a", "a2", "b", "c"]
    assert [t for _, t in ran] == pytest.approx([0.1, 0.1, 0.2, 0.3], abs=1e-12)


def test_a_deadlock_fails_at_once_and_a_scenario_that_never_ends_runs_out_of_time() -> None:
    async def deadlock() -> None:
        await asyncio.get_running_loop().create_future()  # nothing will ever set it

    async def forever() -> None:
        while True:
            await asyncio.sleep(1.0)

    with pytest.raises(VirtualTimeError, match="wait on each other"):
        run_virtual(deadlock())
    with pytest.raises(VirtualTimeError, match=f"passed {END_S}"):
        run_virtual(forever())


class Inbox(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.received: list[tuple[float, bytes, tuple[str, int]]] = []
        self.lost = False

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.received.append((asyncio.get_running_loop().time(), data, addr))

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost = True


def test_datagrams_arrive_in_the_order_sent_after_the_latency() -> None:
    network = DatagramNetwork(latency_s=0.002)

    async def scenario() -> tuple[list[tuple[float, bytes, tuple[str, int]]], tuple[str, int]]:
        server, inbox = await network.create_datagram_endpoint(Inbox, local_addr=("127.0.0.1", 7000))
        client, _ = await network.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=("127.0.0.1", 7000))
        for k in range(50):  # bursts at one instant, and some in between
            client.sendto(bytes([k]) * (1 + k % 7))
            if k % 10 == 9:
                await asyncio.sleep(0.001)
        await asyncio.sleep(0.01)
        return inbox.received, client.get_extra_info("sockname")

    received, client_address = run_virtual(scenario())
    assert [data for _, data, _ in received] == [bytes([k]) * (1 + k % 7) for k in range(50)]
    assert {addr for _, _, addr in received} == {client_address} == {("127.0.0.1", EPHEMERAL_PORTS)}
    assert [t for t, _, _ in received] == pytest.approx([0.002 + 0.001 * (k // 10) for k in range(50)], abs=1e-12)
    assert network.delivered == 50 and network.undeliverable == 0


def test_binding_answering_and_closing_as_udp_does() -> None:
    network = DatagramNetwork()

    async def scenario() -> None:
        server, inbox = await network.create_datagram_endpoint(Inbox, local_addr=("127.0.0.1", 7000))
        with pytest.raises(OSError) as taken:
            await network.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 7000))
        assert taken.value.errno == errno.EADDRINUSE
        client, replies = await network.create_datagram_endpoint(Inbox, remote_addr=("127.0.0.1", 7000))
        with pytest.raises(ValueError, match="invalid address"):
            client.sendto(b"x", ("127.0.0.1", 7001))  # a connected endpoint sends to its remote only
        with pytest.raises(ValueError, match="no address"):
            server.sendto(b"x")
        client.sendto(b"ping")
        await asyncio.sleep(0.001)
        (_, data, addr), = inbox.received
        server.sendto(b"pong", addr)  # a server answers whoever sent
        await asyncio.sleep(0.001)
        assert [d for _, d, _ in replies.received] == [b"pong"]
        server.close()
        assert server.is_closing()
        server.sendto(b"late", addr)  # dropped: the endpoint is closed
        client.sendto(b"nobody")  # dropped: nothing is bound at the server's address now
        await asyncio.sleep(0.001)
        assert inbox.lost and len(replies.received) == 1
        rebound, _ = await network.create_datagram_endpoint(Inbox, local_addr=("127.0.0.1", 7000))  # free again
        rebound.close()
        client.close()

    run_virtual(scenario())
    assert network.undeliverable == 1
