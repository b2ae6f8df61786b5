"""MAVLink endpoints by URL, on pymavlink with the swarmguard dialect.

URLs (MAVSDK-style; one link can carry one vehicle or a whole swarm):

==========================  ===================================================
``udpin://HOST:PORT``       bind and listen (PX4 SITL sends to 14540+i); replies
                            go to the address each sysid was last heard from
``udpout://HOST:PORT``      send to a fixed address (and read its replies)
``tcp://HOST:PORT``         connect as a client (ArduPilot SITL: 5760+10 i)
``tcpin://HOST:PORT``       listen for TCP clients
``file.tlog``               a telemetry log played back as a read-only link, each
                            message delivered with its *recorded* timestamp, paced
                            at ``tlog_speed`` (1 = as recorded, 0 = at once)
==========================  ===================================================

Port 0 in ``udpin``/``tcpin`` binds an ephemeral port (:attr:`Link.local_port`).

``?companion`` after a live URL (``udpin://127.0.0.1:14600?companion``) declares a *companion link*: the
vehicles' companion computers (``swarmguard companion``) send their peer reports there while the autopilots are
on other links; the identity registry lets a companion compid on it speak for a vehicle bound elsewhere
(:meth:`bridge.identity.IdentityRegistry.allow_companions`; docs/reliability.md). Commands are never routed to
a vehicle through a companion link.

:class:`~bridge.decode.Decoder` (re-exported here) is the robust parser every link uses;
malformed, unsigned / forged / replayed (per the ``signing`` policy), off-roster and
identity-conflicting packets are dropped and counted per reason in :attr:`Link.counters`
(:data:`~bridge.decode.COUNTER_NAMES`) -- never raised.

Who is speaking: every link of an edge shares one
:class:`~bridge.identity.IdentityRegistry` (``identity=``); a packet's *source* is
``(link.name, address)`` -- the UDP peer address, the TCP connection's peer, or the
.tlog record's link number -- and a sysid stays bound to the source it was first
heard from. ``link.identities`` lists what was learned on this link.

Signing: with a keyed :class:`~bridge.signing.SigningPolicy` (``signing=``) a link
signs everything it sends (its own ``link_id``) and verifies what it receives.

Links are asyncio objects (``await link.open()``; ``link.close()``); each
decoded message is handed to ``on_message(msg, t_us, link)`` with its arrival
time in microseconds since the Unix epoch (the tlog timestamp), and can be
recorded with a :class:`bridge.tlog.TlogWriter` (``link.recorder``), which logs
what was *admitted* (after every check) and what was sent, with the link's
``link_id`` in the timestamp's low 2 bits (MAVProxy's convention; the same
timestamp goes to ``on_message``, so a replay reproduces the live estimates).
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from bridge.decode import COUNTER_NAMES, GCS_COMPID, GCS_SYSID, Decoder, dialect
from bridge.identity import COMPANION_COMPIDS, IdentityRegistry
from bridge.signing import SigningPolicy
from bridge.tlog import LINK_BITS, iter_tlog

__all__ = [
    "COUNTER_NAMES",
    "GCS_COMPID",
    "GCS_SYSID",
    "Decoder",
    "Endpoint",
    "Link",
    "LinkError",
    "dialect",
    "now_us",
    "open_link",
    "parse_url",
]


class LinkError(ValueError):
    """A bad link URL or an endpoint that cannot be opened; the message names it."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed link URL."""

    kind: str
    """``udpin``, ``udpout``, ``tcp``, ``tcpin`` or ``tlog``."""
    host: str = ""
    """Address (empty for ``tlog``)."""
    port: int = 0
    """Port (0 = ephemeral for the listening kinds)."""
    path: str = ""
    """File path for ``tlog``."""
    companion: bool = False
    """``?companion``: a companion link (see the module docstring)."""

    @property
    def url(self) -> str:
        return self.path if self.kind == "tlog" else f"{self.kind}://{self.host}:{self.port}"


_KINDS = ("udpin", "udpout", "tcp", "tcpin")


def parse_url(url: str) -> Endpoint:
    """``"udpin://127.0.0.1:14540"`` -> :class:`Endpoint`; raises :class:`LinkError` naming the problem.

    ``udp://`` is accepted as ``udpin://`` (MAVSDK's meaning); a path ending in
    ``.tlog`` is a log file.
    """
    if not isinstance(url, str) or not url.strip():
        raise LinkError(f"link URL must be a non-empty string, got {url!r}")
    url = url.strip()
    if "://" not in url:
        if url.endswith(".tlog"):
            return Endpoint("tlog", path=url)
        raise LinkError(f"link {url!r}: expected udpin://HOST:PORT, udpout://, tcp://, tcpin:// or a .tlog file")
    parts = urlsplit(url)
    companion = False
    if parts.query or url.endswith("?"):
        if parts.query != "companion":
            raise LinkError(f"link {url!r}: unknown option {parts.query!r} (the one option is ?companion)")
        companion = True
    kind = parts.scheme.lower()
    if kind == "udp":
        kind = "udpin"
    if kind == "file":
        if companion:
            raise LinkError(f"link {url!r}: ?companion needs a live link, not a log file")
        return Endpoint("tlog", path=parts.path)
    if kind not in _KINDS:
        raise LinkError(f"link {url!r}: unknown scheme {parts.scheme!r}; use one of {', '.join(_KINDS)} or a .tlog path")
    try:
        port = parts.port
    except ValueError:
        raise LinkError(f"link {url!r}: port is not a number in 0..65535") from None
    host = parts.hostname or ""
    if not host:
        host = "0.0.0.0" if kind in ("udpin", "tcpin") else ""
    if not host:
        raise LinkError(f"link {url!r}: {kind} needs a host")
    if port is None:
        raise LinkError(f"link {url!r}: missing :PORT")
    if port == 0 and kind in ("udpout", "tcp"):
        raise LinkError(f"link {url!r}: {kind} needs a non-zero port to reach")
    return Endpoint(kind, host, port, companion=companion)


def now_us() -> int:
    """Microseconds since the Unix epoch (the tlog clock)."""
    return time.time_ns() // 1000


OnMessage = Callable[[Any, int, "Link"], None]


class Link:
    """One MAVLink endpoint (see module docstring). Create with :func:`open_link`.

    Attributes: ``endpoint``, ``name`` (its URL, with the bound port once open; the first item of its
    sources), ``counters`` (see
    :data:`COUNTER_NAMES`), ``recorder`` (a :class:`bridge.tlog.TlogWriter` or None), ``routes``
    (sysid -> peer address, admitted senders only), ``local_port`` (after ``open``), ``identity``
    (the shared registry), ``signing`` (the policy), ``signer`` (None when not signing), ``link_id``.
    """

    def __init__(self, endpoint: Endpoint, on_message: OnMessage | None = None, *, allowed_sysids: Iterable[int] | None = None,
                 own_sysid: int = GCS_SYSID, recorder: Any = None, rcvbuf_bytes: int = 4 << 20, tlog_speed: float = 1.0,
                 signing: SigningPolicy | None = None, identity: IdentityRegistry | None = None, link_id: int = 0,
                 tlog_link_bits: bool = True) -> None:
        if not isinstance(tlog_speed, (int, float)) or isinstance(tlog_speed, bool) or not (0 <= tlog_speed < math.inf):
            raise LinkError(f"tlog_speed must be a finite number >= 0, got {tlog_speed!r}")
        if not (isinstance(link_id, int) and 0 <= link_id <= 255):
            raise LinkError(f"link_id must be 0..255, got {link_id!r}")
        self.endpoint = endpoint
        self.name = endpoint.url
        self.on_message = on_message
        self.allowed_sysids = None if allowed_sysids is None else tuple(allowed_sysids)
        self.own_sysid = own_sysid
        self.recorder = recorder
        self.rcvbuf_bytes = rcvbuf_bytes
        self.tlog_speed = float(tlog_speed)
        self.signing = signing if signing is not None else SigningPolicy()
        self.identity = identity if identity is not None else IdentityRegistry(self.allowed_sysids)
        self.link_id = link_id
        self.tlog_link_bits = bool(tlog_link_bits)
        """.tlog links: a record's link number (low 2 timestamp bits) is its source; False = the whole file is one."""
        self.signer = self.signing.signer(link_id)
        self.finished = False
        """True once a .tlog link has delivered its last record (live links: never)."""
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)
        m = dialect()
        self.encoder = m.MAVLink(None, srcSystem=own_sysid, srcComponent=GCS_COMPID)
        self.routes: dict[int, Any] = {}
        self.local_port = 0
        self._udp: asyncio.DatagramTransport | None = None
        self._udp_decoders: dict[Any, Decoder] = {}
        self._writers: dict[asyncio.StreamWriter, Decoder] = {}
        self._route_writer: dict[int, asyncio.StreamWriter] = {}
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Task] = set()
        self._closed = False

    @property
    def identities(self) -> dict[int, tuple[Any, tuple[int, ...]]]:
        """``{sysid: (source, compids)}`` bound on this link (from the shared registry)."""
        return self.identity.identities(self.name)

    def _decoder(self) -> Decoder:
        return Decoder(self.allowed_sysids, self.own_sysid, self.counters, signing=self.signing, identity=self.identity)

    def _stamp(self) -> int:
        """Arrival time (µs since the epoch) with this link's id in the low 2 bits (the tlog record's link number)."""
        return (now_us() & ~LINK_BITS) | (self.link_id & LINK_BITS)

    # ---- receive -----------------------------------------------------------------
    def _deliver(self, dec: Decoder, data: bytes, datagram: bool, peer: Any, route: Any = None) -> None:
        t_us = self._stamp()
        companion = self.endpoint.companion
        for msg in dec.feed(data, datagram=datagram, source=(self.name, peer), now_s=t_us / 1e6):
            sysid = msg._header.srcSystem
            if companion and msg._header.srcComponent in COMPANION_COMPIDS:
                pass  # a companion speaking for its vehicle: never a route for commands to that vehicle
            elif route is None:
                self.routes[sysid] = peer
            else:
                self._route_writer[sysid] = route
                self.routes[sysid] = peer
            if self.recorder is not None:
                self.recorder.write(t_us, msg.get_msgbuf())
            if self.on_message is not None:
                self.on_message(msg, t_us, self)

    # ---- open / close ---------------------------------------------------------------
    async def open(self, timeout_s: float = 5.0) -> "Link":
        """Bind / connect (bounded by ``timeout_s``); raises :class:`LinkError` on failure."""
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        link = self

        class _Udp(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: Any) -> None:
                dec = link._udp_decoders.get(addr)
                if dec is None:
                    if len(link._udp_decoders) > 1024:  # bound memory against address floods (datagrams carry no state)
                        link._udp_decoders.clear()
                    dec = link._udp_decoders[addr] = link._decoder()
                link._deliver(dec, data, True, addr)

            def error_received(self, exc: Exception) -> None:  # ICMP unreachable: peer not up yet
                pass

        try:
            if ep.kind == "udpin":
                tr, _ = await asyncio.wait_for(loop.create_datagram_endpoint(_Udp, local_addr=(ep.host, ep.port)), timeout_s)
                self._udp = tr  # type: ignore[assignment]
                self.local_port = tr.get_extra_info("sockname")[1]
                self._grow_rcvbuf(tr)
            elif ep.kind == "udpout":
                tr, _ = await asyncio.wait_for(loop.create_datagram_endpoint(_Udp, remote_addr=(ep.host, ep.port)), timeout_s)
                self._udp = tr  # type: ignore[assignment]
                self.local_port = tr.get_extra_info("sockname")[1]
                self._grow_rcvbuf(tr)
            elif ep.kind == "tcp":
                reader, writer = await asyncio.wait_for(asyncio.open_connection(ep.host, ep.port), timeout_s)
                self._start_reader(reader, writer)
                self.local_port = writer.get_extra_info("sockname")[1]
            elif ep.kind == "tlog":
                if not os.path.isfile(ep.path):
                    raise OSError(f"no such file: {ep.path}")
                records = iter_tlog(ep.path, strict=False, with_link=True)
                task = loop.create_task(self._play(records))
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)
            elif ep.kind == "tcpin":
                self._server = await asyncio.wait_for(asyncio.start_server(self._start_reader, ep.host, ep.port), timeout_s)
                self.local_port = self._server.sockets[0].getsockname()[1]
        except (OSError, asyncio.TimeoutError) as exc:
            raise LinkError(f"cannot open {ep.url}: {type(exc).__name__}: {exc}") from None
        if ep.kind in ("udpin", "tcpin") and ep.port == 0:  # the bound port names the link (two port-0 links differ)
            self.name = f"{ep.kind}://{ep.host}:{self.local_port}"
        if ep.companion:
            self.identity.allow_companions(self.name)
        return self

    async def _play(self, records: Any) -> None:
        """Deliver a log's records with their recorded timestamps, paced at ``tlog_speed``.

        A record's source is ``(path, link number)`` (the timestamp's low 2 bits)."""
        dec = self._decoder()
        t0_log = None
        t0 = time.monotonic()
        try:
            for k, (t_us, pkt, link_no) in enumerate(records):
                if self._closed:
                    break
                if self.tlog_speed > 0:
                    t0_log = t_us if t0_log is None else t0_log
                    lag = (t_us - t0_log) / 1e6 / self.tlog_speed - (time.monotonic() - t0)
                    if lag > 0:
                        await asyncio.sleep(min(lag, 5.0))
                elif k % 256 == 0:
                    await asyncio.sleep(0)
                src = (self.name, link_no if self.tlog_link_bits else 0)
                for msg in dec.feed(pkt, datagram=True, source=src, now_s=t_us / 1e6):
                    self.routes.setdefault(msg._header.srcSystem, None)
                    if self.recorder is not None:
                        self.recorder.write(t_us, msg.get_msgbuf())
                    if self.on_message is not None:
                        self.on_message(msg, t_us, self)
        finally:
            self.finished = True

    def _grow_rcvbuf(self, tr: Any) -> None:
        """Ask for a large UDP receive buffer (capped by the kernel's rmem_max): a swarm's bursts
        must not overflow it while the loop is busy fusing."""
        sock = tr.get_extra_info("socket")
        if sock is None or not self.rcvbuf_bytes:
            return
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf_bytes)
        except OSError:
            pass

    def _start_reader(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        dec = self._decoder()
        self._writers[writer] = dec
        peer = writer.get_extra_info("peername")
        peer = tuple(peer[:2]) if isinstance(peer, tuple) else peer

        async def pump() -> None:
            try:
                while True:
                    data = await reader.read(65536)
                    if not data:
                        break
                    self._deliver(dec, data, False, peer, route=writer)
            except (ConnectionError, OSError):
                pass
            finally:
                self._writers.pop(writer, None)
                self.identity.release((self.name, peer))
                writer.close()

        task = asyncio.get_running_loop().create_task(pump())
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def close(self) -> None:
        """Close sockets (idempotent)."""
        self._closed = True
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        for w in list(self._writers):
            w.close()
        self._writers.clear()
        if self._server is not None:
            self._server.close()
            self._server = None
        for t in list(self._tasks):
            t.cancel()

    # ---- send ------------------------------------------------------------------------
    def pack(self, msg: Any) -> bytes:
        """Encode ``msg`` with this link's sysid/compid and sequence number (signed when a key is set)."""
        data = bytes(msg.pack(self.encoder))
        self.encoder.seq = (self.encoder.seq + 1) % 256
        if self.signer is not None:
            data = self.signer.sign(data, msg.crc_extra)
        return data

    def send(self, msg: Any, sysid: int | None = None) -> bool:
        """Send ``msg`` toward vehicle ``sysid`` (None/0 = every known peer); False if there is no route.

        Never raises: encoding errors and socket errors are counted.
        """
        c = self.counters
        try:
            data = self.pack(msg)
        except Exception:
            c["tx_errors"] += 1
            return False
        return self.send_bytes(data, sysid)

    def send_bytes(self, data: bytes, sysid: int | None = None) -> bool:
        """Send already encoded bytes (sent as they are: sign them first where needed)."""
        c = self.counters
        sent = False
        if self.endpoint.kind == "tlog":
            c["tx_no_route"] += 1  # a log is read-only
            return False
        try:
            if self._udp is not None:
                if self.endpoint.kind == "udpout":
                    self._udp.sendto(data)
                    sent = True
                else:
                    if sysid:
                        addr = self.routes.get(sysid)
                        addrs = [addr] if addr is not None else []
                    else:
                        addrs = list(dict.fromkeys(self.routes.values()))
                    for a in addrs:
                        self._udp.sendto(data, a)
                    sent = bool(addrs)
            elif self._writers:
                if sysid and sysid in self._route_writer and self._route_writer[sysid] in self._writers:
                    writers = [self._route_writer[sysid]]
                else:
                    writers = list(self._writers)
                for w in writers:
                    if not w.transport.is_closing():
                        w.write(data)
                        sent = True
        except OSError:
            c["tx_errors"] += 1
            return False
        if not sent:
            c["tx_no_route"] += 1
            return False
        c["tx_packets"] += 1
        c["tx_bytes"] += len(data)
        if len(data) > 25 and data[0] == 0xFD and data[2] & 0x01:
            c["tx_signed"] += 1
        if self.recorder is not None:
            self.recorder.write(self._stamp(), data)
        return True


async def tick_loop(tick: Callable[[], bool | None], period_s: float, stop: asyncio.Event | None = None, *,
                    duration_s: float | None = None, tick_first: bool = False) -> None:
    """Call ``tick()`` every ``period_s`` (after each wait, or before it with ``tick_first``) until ``stop`` is set,
    ``duration_s`` (wall s) has passed, or ``tick()`` returns False: the run loop of an edge."""
    stop = stop or asyncio.Event()
    t_end = None if duration_s is None else time.monotonic() + duration_s
    while not stop.is_set():
        if t_end is not None and time.monotonic() >= t_end:
            break
        if tick_first and tick() is False:
            break
        try:
            await asyncio.wait_for(stop.wait(), timeout=period_s)
            break
        except asyncio.TimeoutError:
            pass
        if not tick_first and tick() is False:
            break


async def open_link(url: str, on_message: OnMessage | None = None, *, allowed_sysids: Iterable[int] | None = None,
                    recorder: Any = None, timeout_s: float = 5.0, tlog_speed: float = 1.0, signing: SigningPolicy | None = None,
                    identity: IdentityRegistry | None = None, link_id: int = 0, tlog_link_bits: bool = True) -> Link:
    """Parse ``url`` and open it (see :class:`Link`)."""
    link = Link(parse_url(url), on_message, allowed_sysids=allowed_sysids, recorder=recorder, tlog_speed=tlog_speed,
                signing=signing, identity=identity, link_id=link_id, tlog_link_bits=tlog_link_bits)
    return await link.open(timeout_s)
