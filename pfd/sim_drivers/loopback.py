"""An in-memory datagram network on the event loop, to run a UDP driver against its emulator in-process.

:meth:`DatagramNetwork.create_datagram_endpoint` is called as :meth:`asyncio.loop.create_datagram_endpoint`
is, so the driver opens its endpoint here with the code it uses on a real socket. A datagram reaches the
endpoint bound at its destination :attr:`DatagramNetwork.latency_s` of loop time after it was sent, in the
order it was sent; one sent where nothing is bound is dropped, as UDP drops it. No socket, thread or wall
clock is involved, so on a virtual-time loop a run is the same every time.
"""

from __future__ import annotations

import asyncio
import errno
import itertools
from collections import deque
from collections.abc import Callable
from typing import Any, TypeVar

Address = tuple[str, int]
P = TypeVar("P", bound=asyncio.BaseProtocol)

EPHEMERAL_PORTS = 49152
"""Port 0 binds the next free port from here, as the kernel picks one from its ephemeral range."""


class DatagramNetwork:
    """Endpoints bound to (host, port) addresses, and the datagrams in flight between them."""

    def __init__(self, latency_s: float = 0.0) -> None:
        if latency_s < 0:
            raise ValueError(f"latency_s must not be negative, got {latency_s}")
        self.latency_s = latency_s
        self.delivered = 0
        self.undeliverable = 0
        """Datagrams sent to an address nothing was bound to when they arrived."""
        self._bound: dict[Address, LoopbackTransport] = {}
        self._ports = itertools.count(EPHEMERAL_PORTS)
        self._in_flight: deque[tuple[float, bytes, Address, Address]] = deque()  # due, data, from, to
        self._timer: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def create_datagram_endpoint(
        self,
        protocol_factory: Callable[[], P],
        local_addr: Address | None = None,
        remote_addr: Address | None = None,
    ) -> tuple[LoopbackTransport, P]:
        """Bind ``local_addr`` (port 0, or none, picks a free port) and aim at ``remote_addr`` if given.

        Binding a taken address raises OSError(EADDRINUSE), as the socket would.
        """
        host, port = local_addr if local_addr is not None else ("127.0.0.1", 0)
        if port == 0:
            port = next(p for p in self._ports if (host, p) not in self._bound)
        address = (host, port)
        if address in self._bound:
            raise OSError(errno.EADDRINUSE, f"address {host}:{port} already in use")
        loop = asyncio.get_running_loop()
        if self._loop not in (None, loop):
            raise RuntimeError("a DatagramNetwork lives on one event loop")
        self._loop = loop
        protocol = protocol_factory()
        transport = LoopbackTransport(self, protocol, address, remote_addr)
        self._bound[address] = transport
        protocol.connection_made(transport)
        return transport, protocol

    def _send(self, data: bytes, source: Address, destination: Address) -> None:
        loop = self._loop
        assert loop is not None  # set by the first endpoint, the only way to a sender
        self._in_flight.append((loop.time() + self.latency_s, data, source, destination))
        if self._timer is None:
            self._timer = loop.call_at(self._in_flight[0][0], self._arrive)

    def _arrive(self) -> None:
        """Hand every datagram due by now to its endpoint, one callback each, in the order they were sent."""
        loop = self._loop
        assert loop is not None
        now = loop.time()
        while self._in_flight and self._in_flight[0][0] <= now:
            _, data, source, destination = self._in_flight.popleft()
            transport = self._bound.get(destination)
            if transport is None:
                self.undeliverable += 1
                continue
            self.delivered += 1
            loop.call_soon(transport.protocol.datagram_received, data, source)
        self._timer = loop.call_at(self._in_flight[0][0], self._arrive) if self._in_flight else None

    def _later(self, callback: Callable[..., object], *args: object) -> None:
        assert self._loop is not None
        self._loop.call_soon(callback, *args)

    def _unbind(self, transport: LoopbackTransport) -> None:
        if self._bound.get(transport.address) is transport:
            del self._bound[transport.address]


class LoopbackTransport(asyncio.DatagramTransport):
    """One endpoint of a :class:`DatagramNetwork`."""

    def __init__(
        self, network: DatagramNetwork, protocol: asyncio.BaseProtocol, address: Address, remote: Address | None
    ) -> None:
        super().__init__({"sockname": address, "peername": remote})
        self.protocol: Any = protocol
        self.address = address
        self._network = network
        self._remote = remote
        self._closing = False

    def sendto(self, data: Any, addr: Any = None) -> None:
        """Send to ``addr``, or to the remote address the endpoint was opened with."""
        if addr is not None and self._remote is not None and tuple(addr) != self._remote:
            raise ValueError(f"invalid address: must be None or {self._remote}")
        destination = addr if addr is not None else self._remote
        if destination is None:
            raise ValueError("no address to send to: give one, or open the endpoint with remote_addr")
        if not self._closing:
            self._network._send(bytes(data), self.address, (destination[0], destination[1]))

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        self._network._unbind(self)
        self._network._later(self.protocol.connection_lost, None)

    def abort(self) -> None:
        self.close()

    def is_closing(self) -> bool:
        return self._closing
