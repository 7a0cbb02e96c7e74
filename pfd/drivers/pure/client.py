"""A PURE client over UDP: requests matched to their responses, retries, and notifications into slots.

:class:`PureClient` owns one asyncio UDP socket (or the endpoint it is handed: tests run it against the
emulator on an in-memory network). Requests carry ids cycling over 1..253 and are matched
to responses on (id, action, target); a lost datagram is retried (idempotent actions only) and a request
unanswered after every try raises :class:`~pfd.errors.DeviceTimeoutError`. Status notifications land in
per-instance latest-value slots stamped with the host receive time. A bad datagram is counted and dropped,
never raised: PURE has no checksum, so a length check is all that tells garbage from data.
:func:`discover` reads the Directory, since instance numbers differ between Robosoft robots.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from pfd.config import RobulabConfig
from pfd.drivers.pure import codec as pc
from pfd.errors import DeviceConnectionError, DeviceError, DeviceInitError, DeviceStatusError, DeviceTimeoutError
from pfd.log import get_logger

log = get_logger("robulab")

IDEMPOTENT_ACTIONS = frozenset({pc.Action.GET, pc.Action.QUERY, pc.Action.REPLACE})
"""Actions that may be repeated with the same id when the response is lost (subscriptions opt in too)."""
RATE_WINDOW_S = 2.0
"""Notification rates (:meth:`Slot.rate`, in the base's health report) are measured over this much recent time."""

Trace = Callable[[str, bytes, float], None]
"""``trace(direction, datagram, t)``: direction is "in" or "out", ``t`` the client clock."""
Decoder = Callable[[bytes], Any]
Listener = Callable[[Any, float], None]


_P = TypeVar("_P", bound=asyncio.DatagramProtocol)


class DatagramEndpoint(Protocol):
    """Where the client's socket comes from, called as :meth:`asyncio.loop.create_datagram_endpoint` is (the
    default): tests hand in an in-memory network instead, to run the client against its emulator in-process."""

    def __call__(
        self,
        protocol_factory: Callable[[], _P],
        local_addr: tuple[str, int] | None = ...,
        remote_addr: tuple[str, int] | None = ...,
    ) -> Awaitable[tuple[asyncio.DatagramTransport, _P]]: ...


class Slot:
    """The newest decoded status of one service instance, with its host receive time."""

    __slots__ = ("arrivals", "count", "decoder", "listener", "received", "value")

    def __init__(self, decoder: Decoder, listener: Listener | None) -> None:
        self.decoder = decoder
        self.listener = listener
        self.value: Any = None
        self.received = -math.inf
        self.count = 0
        self.arrivals: deque[float] = deque(maxlen=1024)

    def rate(self, now: float) -> float:
        """Notifications per second over the last RATE_WINDOW_S."""
        recent = [t for t in self.arrivals if now - t <= RATE_WINDOW_S]
        return (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 and recent[-1] > recent[0] else 0.0


@dataclass
class ClientCounters:
    sent: int = 0
    received: int = 0
    requests: int = 0
    responses: int = 0
    notifications: int = 0
    retries: int = 0
    timeouts: int = 0
    truncated: int = 0
    oversized: int = 0
    invalid: int = 0
    """Right length, impossible content (an unknown status code, a non-finite value)."""
    unknown: int = 0
    """Datagrams of no known kind (the undocumented 0x00 "error telegram")."""
    unmatched: int = 0
    """Responses to no pending request (late answers to a retried one, duplicates)."""
    unknown_service: int = 0
    send_errors: int = 0
    socket_errors: int = 0
    """Errors the OS reported on the socket (e.g. ICMP port unreachable while the server is down)."""

    @property
    def bad_datagrams(self) -> int:
        return self.truncated + self.oversized + self.invalid + self.unknown


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, client: PureClient) -> None:
        self._client = client

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._client._received(data)

    def error_received(self, exc: Exception) -> None:
        self._client._socket_error(exc)


class PureClient:
    """One UDP socket to a PURE server: requests with retries, notifications into latest-value slots."""

    def __init__(
        self,
        cfg: RobulabConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        trace: Trace | None = None,
        endpoint: DatagramEndpoint | None = None,
    ) -> None:
        self.cfg = cfg
        self.counters = ClientCounters()
        self.trace = trace
        self._clock = clock
        self._endpoint = endpoint
        self._transport: asyncio.DatagramTransport | None = None
        self._pending: dict[tuple[int, int, int], asyncio.Future[pc.Response]] = {}
        self._next_id = pc.MIN_REQUEST_ID
        self._slots: dict[int, Slot] = {}
        self._unknown_logged: set[int] = set()
        self._logged: set[str] = set()
        self.remote: tuple[Any, ...] | None = None

    @property
    def where(self) -> str:
        return f"{self.cfg.host}:{self.cfg.port}"

    async def open(self) -> None:
        """Bind cfg.local_host:local_port and aim at cfg.host:port; raises DeviceConnectionError if it cannot."""
        if self._transport is not None:
            return
        c = self.cfg
        endpoint = self._endpoint or asyncio.get_running_loop().create_datagram_endpoint
        try:
            transport, _ = await endpoint(
                lambda: _Protocol(self), local_addr=(c.local_host, c.local_port), remote_addr=(c.host, c.port)
            )
        except OSError as exc:
            raise DeviceConnectionError(
                f"cannot open UDP from {c.local_host}:{c.local_port} to the robuLAB10 at {self.where}: {exc}; "
                "is robulab.host right and this computer on the base's network? Is another program bound to "
                "robulab.local_port (0 picks any free port)?"
            ) from None
        self._transport = transport
        self.remote = transport.get_extra_info("peername")

    def close(self) -> None:
        transport, self._transport = self._transport, None
        if transport is not None:
            transport.close()
        for fut in self._pending.values():
            if not fut.done():
                fut.cancel()
        self._pending.clear()

    def route(self, instance: int, decoder: Decoder, listener: Listener | None = None) -> Slot:
        """Decode ``instance``'s notifications with ``decoder`` into a slot (and call ``listener(value, t)``)."""
        slot = Slot(decoder, listener)
        self._slots[instance] = slot
        return slot

    def send(self, datagram: bytes) -> bool:
        """Send without waiting for anything (notifications); a failure is counted, logged once, and False."""
        transport = self._transport
        if transport is None:
            return False
        try:
            transport.sendto(datagram)
        except OSError as exc:
            self.counters.send_errors += 1
            self._log_once("send", "robuLAB10 send failed; is the base's network up? (robulab.host)", error=str(exc))
            return False
        self.counters.sent += 1
        if self.trace is not None:
            self.trace("out", datagram, self._clock())
        return True

    async def request(
        self,
        action: int,
        target: int,
        payload: bytes = b"",
        *,
        idempotent: bool | None = None,
    ) -> pc.Response:
        """Send a request and return its OK response; a non-zero result raises DeviceStatusError.

        Only idempotent requests are repeated when no response comes within cfg.request_timeout_s;
        after cfg.attempts tries a DeviceTimeoutError says what to check.
        """
        if self._transport is None:
            raise DeviceConnectionError(f"the PURE client for {self.where} is closed; start the base first")
        repeat = action in IDEMPOTENT_ACTIONS if idempotent is None else idempotent
        tries = self.cfg.attempts if repeat else 1
        key = self._allocate(action, target)
        datagram = pc.build_request(key[0], action, target, payload)
        fut: asyncio.Future[pc.Response] = asyncio.get_running_loop().create_future()
        self._pending[key] = fut
        self.counters.requests += 1
        try:
            for attempt in range(tries):
                if attempt:
                    self.counters.retries += 1
                self.send(datagram)
                try:
                    response = await asyncio.wait_for(asyncio.shield(fut), self.cfg.request_timeout_s)
                    break
                except asyncio.TimeoutError:
                    continue
            else:
                self.counters.timeouts += 1
                raise DeviceTimeoutError(
                    f"no reply from the robuLAB10 at {self.where} to {_action_name(action)} on instance {target} "
                    f"after {tries} {'try' if tries == 1 else 'tries'}; is the base powered and this computer on its "
                    "network? (robulab.host, robulab.port)"
                )
        finally:
            self._pending.pop(key, None)
        if response.result != pc.Result.OK:
            name = pc.result_name(response.result)
            raise DeviceStatusError(
                f"the robuLAB10 at {self.where} refused {_action_name(action)} on instance {target}: {name} "
                f"(result 0x{response.result:02X})",
                response.result,
                name,
            )
        return response

    def _allocate(self, action: int, target: int) -> tuple[int, int, int]:
        for _ in range(pc.MAX_REQUEST_ID):
            request_id = self._next_id
            self._next_id = request_id % pc.MAX_REQUEST_ID + 1
            key = (request_id, int(action), target)
            if key not in self._pending:
                return key
        raise DeviceError(f"{pc.MAX_REQUEST_ID} requests to {self.where} are already waiting for a response")

    # -- receiving (called by the protocol) --------------------------------------------------------

    def _received(self, data: bytes) -> None:
        now = self._clock()
        c = self.counters
        c.received += 1
        if self.trace is not None:
            self.trace("in", data, now)
        if not data:
            c.truncated += 1
            return
        head = data[0]
        if head == pc.NOTIFICATION_ID:
            self._notification(data, now)
        elif head == pc.ERROR_TELEGRAM_ID:
            c.unknown += 1
            self._log_once(
                "error_telegram", "robuLAB10 sent an error telegram (first byte 0x00)", hex=data[:32].hex(" ")
            )
        elif len(data) < pc.RESPONSE_HEADER:
            c.truncated += 1
        else:
            try:
                response = pc.parse_response(data)
            except pc.PureDecodeError:
                c.invalid += 1
                return
            fut = self._pending.get((response.id, response.action, response.target))
            if fut is None or fut.done():
                c.unmatched += 1
                return
            c.responses += 1
            fut.set_result(response)

    def _notification(self, data: bytes, now: float) -> None:
        c = self.counters
        if len(data) < pc.NOTIFICATION_HEADER:
            c.truncated += 1
            return
        target = data[1] | data[2] << 8
        slot = self._slots.get(target)
        if slot is None:
            c.unknown_service += 1
            if target not in self._unknown_logged:
                self._unknown_logged.add(target)
                log.info("robulab_unrouted_status", instance=target, length=len(data))
            return
        try:
            value = slot.decoder(data[pc.NOTIFICATION_HEADER :])
        except pc.PureDecodeError as exc:
            setattr(c, exc.kind, getattr(c, exc.kind) + 1)
            self._log_once(
                f"bad{target}", "robuLAB10 status dropped", instance=target, length=len(data), error=str(exc)
            )
            return
        c.notifications += 1
        slot.value = value
        slot.received = now
        slot.count += 1
        slot.arrivals.append(now)
        if slot.listener is not None:
            slot.listener(value, now)

    def _socket_error(self, exc: Exception) -> None:
        self.counters.socket_errors += 1
        self._log_once("socket", "robuLAB10 socket error; is the base's PURE server running?", error=str(exc))

    def _log_once(self, kind: str, message: str, **fields: Any) -> None:
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning(message, where=self.where, **fields)


def _action_name(action: int) -> str:
    try:
        return pc.Action(action).name
    except ValueError:
        return f"action 0x{action:02X}"


async def discover(client: PureClient) -> pc.ServiceMap:
    """Read the Directory (pairs, then every name) and match the services the base needs."""
    try:
        entries = pc.parse_directory((await client.request(pc.Action.GET, pc.DIRECTORY_INSTANCE)).payload)
    except DeviceStatusError as exc:
        log.warning("robulab_directory_refused", error=str(exc), note="falling back to the known robuLAB10 instances")
        entries = ()
    except pc.PureDecodeError as exc:
        raise DeviceInitError(
            f"the PURE server at {client.where} sent a malformed Directory ({exc}); is it a robuLAB10?"
        ) from None
    replies = await asyncio.gather(
        *(client.request(pc.Action.QUERY, pc.DIRECTORY_INSTANCE, pc.query_payload(i)) for i in range(len(entries))),
        return_exceptions=True,
    )
    names: dict[int, str] = {}
    for entry, reply in zip(entries, replies):
        if isinstance(reply, pc.Response):
            names[entry.instance] = pc.parse_name(reply.payload)
        elif isinstance(reply, DeviceError):
            log.info("robulab_name_unknown", instance=entry.instance, error=str(reply))
        else:
            raise reply
    services = pc.resolve_services(entries, names)
    log.info(
        "robulab_directory",
        services=[f"{e.instance}: 0x{e.type:04X} {names.get(e.instance, '?')}" for e in entries],
        using=dict(services.instances),
    )
    for service, how in services.found_by.items():
        if how == "fallback":
            log.warning(
                "robulab_service_assumed",
                service=service,
                instance=services.instances[service],
                note="neither its type code nor its name is in the Directory; using the known robuLAB10 instance",
            )
    return services
