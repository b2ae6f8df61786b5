"""The SITL's network edge: one asyncio loop, real MAVLink 2 bytes on loopback sockets.

- PX4 flavour: vehicle i (0-based) binds UDP ``host:udp_local_base + i`` and
  sends to ``host:udp_remote_base + i * udp_remote_stride`` (PX4 SITL's
  offboard link, 14580+i -> 14540+i); once anything arrives it answers where
  the traffic came from (as PX4 does). With ``udp_gcs_local_base`` set, each vehicle has a
  second link like PX4 SITL's GCS link (binds ``udp_gcs_local_base + i``, sends to
  ``udp_gcs_remote_port``): the same stream, its own encoder, partner latch and parser.
- ArduPilot flavour: vehicle i is a TCP server on ``host:tcp_base + 10 i``
  (any number of clients; every client gets the vehicle's stream).

One loop drives everything: a fixed-rate tick (``tick_rate_hz``) advances the
batched :class:`~sim.sitl.vehicle.Swarm` and sends the telemetry due;
datagrams/stream bytes are parsed as they arrive. Malformed bytes, bad CRCs,
truncated packets, unknown message ids, wrong target sysids and NaN
setpoints are dropped and counted (:attr:`SitlServer.counters`), never raised.

Bytes are parsed by the bridge's :class:`bridge.decode.Decoder` (floor 2). With a
keyed :class:`bridge.signing.SigningPolicy` (``signing=``) every vehicle signs what
it sends (MAVLink 2 signing, link id 0) and verifies what it receives: unsigned
input is dropped (``require``) or accepted and counted (``accept_unsigned``);
frames with a bad signature, replayed or stale timestamps are always dropped
(``rx_unsigned``, ``rx_bad_signature``, ``rx_replayed``, ``rx_stale_stream``). Only
admitted packets can latch a PX4 vehicle's remote address.

:class:`SitlServer` is the asyncio API; :class:`SitlThread` runs one in a
background thread for synchronous callers (tests, MAVSDK's blocking API).
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any, TextIO

from bridge.decode import COUNTER_NAMES as _DECODE_COUNTER_NAMES
from bridge.decode import Decoder
from bridge.signing import SigningPolicy
from sim.sitl.config import SitlConfig
from sim.sitl.linkfault import FAULT_COUNTER_NAMES, FaultChannel, fault_for
from sim.sitl.vehicle import Swarm, m

__all__ = ["EDGE_COUNTER_NAMES", "SitlServer", "SitlThread"]

EDGE_COUNTER_NAMES = (
    "rx_datagrams",
    "rx_bytes",
    "rx_packets",
    "rx_bad_crc",
    "rx_malformed",
    "rx_unknown_msg",
    "rx_unsigned",
    "rx_bad_signature",
    "rx_replayed",
    "rx_stale_stream",
    "rx_errors",
    "tx_packets",
    "tx_datagrams",
    "tx_bytes",
    "tx_errors",
    "tx_dropped_slow_client",
    "ticks",
    "late_ticks",
    "skipped_ticks",
)
"""Counters of the network edge (summed over vehicles)."""

_MAX_CLIENT_BUFFER = 1 << 20
MAX_DATAGRAM = 1400
"""Largest UDP datagram the SITL sends (several MAVLink packets each, below a 1500-byte MTU)."""


_RX_FROM_DECODER = (("rx_bad_crc", ("drop_bad_crc",)), ("rx_malformed", ("drop_malformed", "drop_truncated")),
                    ("rx_unknown_msg", ("drop_unknown_msg",)), ("rx_unsigned", ("drop_unsigned",)),
                    ("rx_bad_signature", ("drop_bad_signature",)), ("rx_replayed", ("drop_replayed",)),
                    ("rx_stale_stream", ("drop_stale_stream",)))


def _new_parser(server: "SitlServer") -> Decoder:
    """A decoder for one byte stream (own_sysid -1: a vehicle drops nobody's sysid as an echo)."""
    return Decoder(own_sysid=-1, counters=server.rx_counters, signing=server.signing)


class _Link:
    """One vehicle's endpoint: encoder, transports, where to send."""

    def __init__(self, server: "SitlServer", index: int) -> None:
        self.server = server
        self.index = index
        self.sysid = index + 1
        self.encoder = m.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        self.signer = server.signing.signer(0)
        self.udp: asyncio.DatagramTransport | None = None
        self.udp_parser = _new_parser(server)
        self.remote: tuple[str, int] | None = None
        self.latched = False
        """PX4 UDP: True once a valid packet fixed the remote (then kept unless ``udp_relearn_remote``)."""
        self.tcp_server: asyncio.base_events.Server | None = None
        self.out: list[bytes] = []
        self.clients: set[asyncio.StreamWriter] = set()
        self.endpoint = ""
        self.faults = _LinkFaults(self)
        """Link faults of this vehicle (no-op unless ``SitlConfig.link_faults`` names it)."""

    def queue(self, msg: Any) -> None:
        """Encode ``msg`` into the outgoing buffer (sent by :meth:`flush`)."""
        try:
            data = msg.pack(self.encoder)
            if self.signer is not None:
                data = self.signer.sign(data, msg.crc_extra)
        except Exception:  # a value out of its field's range: drop, count, go on
            self.server.counters["tx_errors"] += 1
            return
        self.encoder.seq = (self.encoder.seq + 1) % 256  # pack() does not advance it (MAVLink.send() would)
        self.out.append(data)

    def flush(self) -> None:
        """Send the buffered packets: UDP coalesced into datagrams of at most ``MAX_DATAGRAM`` bytes
        (as PX4's mavlink module does), TCP as one write."""
        if not self.out:
            return
        pkts, self.out = self.out, []
        if self.faults.tx is not None:
            self.faults.transmit_later(pkts)
            return
        self._transmit(pkts)

    def _transmit(self, pkts: list[bytes]) -> None:
        c = self.server.counters
        c["tx_packets"] += len(pkts)
        if self.udp is not None and self.remote is not None:
            batch: list[bytes] = []
            size = 0
            for p in pkts:
                if batch and size + len(p) > MAX_DATAGRAM:
                    self._sendto(b"".join(batch))
                    batch, size = [], 0
                batch.append(p)
                size += len(p)
            if batch:
                self._sendto(b"".join(batch))
        if self.clients:
            data = b"".join(pkts)
            for w in list(self.clients):
                tr = w.transport
                if tr.is_closing():
                    self.clients.discard(w)
                    continue
                if tr.get_write_buffer_size() > _MAX_CLIENT_BUFFER:
                    c["tx_dropped_slow_client"] += 1
                    continue
                w.write(data)
                c["tx_bytes"] += len(data)

    def _sendto(self, data: bytes) -> None:
        c = self.server.counters
        try:
            self.udp.sendto(data, self.remote)  # type: ignore[union-attr]
        except OSError:
            c["tx_errors"] += 1
            return
        c["tx_datagrams"] += 1
        c["tx_bytes"] += len(data)

    def send(self, msg: Any) -> None:
        """Encode and send one message now."""
        self.queue(msg)
        self.flush()

    def feed(self, parser: Any, data: bytes, datagram: bool, addr: tuple[str, int] | None = None) -> None:
        """Parse received bytes and let the vehicle handle each message.

        ``addr`` (UDP): the sender; it becomes the vehicle's remote once a valid packet came from it.
        """
        srv = self.server
        c = srv.counters
        c["rx_bytes"] += len(data)
        try:
            msgs = parser.feed(data, datagram=datagram)
        except Exception:  # the decoder never raises; belt and braces for the simulator
            c["rx_errors"] += 1
            parser.reset()
            msgs = []
        srv.sync_rx_counters()
        now = srv.sim_now()
        if self.faults.rx is not None:
            msgs = self.faults.receive_later(msgs, parser, datagram, addr)
        self._deliver(msgs, now, addr)

    def _deliver(self, msgs: list[Any], now: float, addr: tuple[str, int] | None) -> None:
        """Handle parsed messages (partner latch, counters, the vehicle's replies)."""
        srv = self.server
        c = srv.counters
        if addr is not None and (not self.latched or (addr != self.remote and srv.cfg.udp_relearn_remote)) and any(
            x.get_type() != "BAD_DATA" and not x.get_type().startswith("UNKNOWN") for x in msgs
        ):
            # answer the first peer that sent a valid packet and keep it (PX4's mavlink module latches
            # its partner address); udp_relearn_remote: follow every new valid sender instead
            self.remote = addr
            self.latched = True
        for msg in msgs:
            c["rx_packets"] += 1
            try:
                replies = srv.swarm.handle(self.index, msg, now)
            except Exception:  # never let one message kill the simulator
                c["rx_errors"] += 1
                continue
            for r in replies:
                self.queue(r)
        self.flush()


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: _Link) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:  # noqa: D401
        self.link.server.counters["rx_datagrams"] += 1
        self.link.feed(self.link.udp_parser, data, datagram=True, addr=(addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        # ICMP "port unreachable" while nobody listens on the remote port yet: harmless, not counted
        pass


class SitlServer:
    """The SITL swarm on loopback sockets, driven by one asyncio loop.

    Usage::

        srv = SitlServer(cfg)
        await srv.start()            # binds every endpoint; srv.endpoints lists them
        await srv.run(stop_event)    # ticks until stop_event is set, then closes
    """

    def __init__(self, cfg: SitlConfig, *, swarm: Swarm | None = None, truth_log: TextIO | None = None,
                 signing: SigningPolicy | None = None) -> None:
        self.cfg = cfg
        self.signing = signing if signing is not None else SigningPolicy()
        """MAVLink 2 signing of every vehicle (off by default; see the module docstring)."""
        self.rx_counters = dict.fromkeys(_DECODE_COUNTER_NAMES, 0)
        """The decoders' own counters (summed into ``counters``' ``rx_*``)."""
        self._truth_file: TextIO | None = None
        if truth_log is None and cfg.truth_log:
            self._truth_file = open(cfg.truth_log, "w", encoding="utf-8", buffering=1)  # line-buffered: tail -f works
            truth_log = self._truth_file
        self.swarm = swarm if swarm is not None else Swarm(cfg, truth_log=truth_log)
        self.counters = dict.fromkeys(EDGE_COUNTER_NAMES, 0)
        self.links = [_Link(self, i) for i in range(cfg.n_vehicles)]
        self.gcs_links: list[_Link] = [_Link(self, i) for i in range(cfg.n_vehicles)] \
            if cfg.autopilot == "px4" and cfg.udp_gcs_local_base is not None else []
        """PX4: the vehicles' second (GCS) links, when ``udp_gcs_local_base`` is set."""
        self.endpoints: list[str] = []
        self._t0: float | None = None
        self._started = False
        self.tick_lag_s: list[float] = []
        """Per-tick start lag behind schedule (s), kept when ``record_lag`` is True."""
        self.record_lag = False
        self.busy_s = 0.0
        """Seconds spent inside ticks (stepping + encoding + sending)."""

    def sync_rx_counters(self) -> None:
        """Copy the decoders' drop counters into ``counters``' ``rx_*`` names."""
        r, c = self.rx_counters, self.counters
        for name, parts in _RX_FROM_DECODER:
            c[name] = sum(r[p] for p in parts)

    def sim_now(self) -> float:
        """Simulated seconds since start (wall time x speedup)."""
        if self._t0 is None:
            return 0.0
        return (time.monotonic() - self._t0) * self.cfg.speedup

    async def start(self) -> list[str]:
        """Bind all endpoints; returns their descriptions (``udp 127.0.0.1:14580 -> 127.0.0.1:14540 sysid 1``)."""
        loop = asyncio.get_running_loop()
        cfg = self.cfg
        try:
            for link in self.links:
                i = link.index
                if cfg.autopilot == "px4":
                    tr, _ = await loop.create_datagram_endpoint(lambda lk=link: _UdpProtocol(lk), local_addr=(cfg.host, cfg.udp_local_port(i)))
                    link.udp = tr  # type: ignore[assignment]
                    link.remote = (cfg.host, cfg.udp_remote_port(i))
                    lp = tr.get_extra_info("sockname")[1]
                    link.endpoint = f"sysid {link.sysid}: udp {cfg.host}:{lp} -> {cfg.host}:{cfg.udp_remote_port(i)}"
                    if self.gcs_links:
                        g = self.gcs_links[i]
                        tr, _ = await loop.create_datagram_endpoint(lambda lk=g: _UdpProtocol(lk), local_addr=(cfg.host, cfg.udp_gcs_local_port(i)))
                        g.udp = tr  # type: ignore[assignment]
                        g.remote = (cfg.host, cfg.udp_gcs_remote_port)
                        gp = tr.get_extra_info("sockname")[1]
                        g.endpoint = f"sysid {g.sysid}: udp {cfg.host}:{gp} -> {cfg.host}:{cfg.udp_gcs_remote_port} (GCS link)"
                        link.endpoint += f"; GCS link udp {cfg.host}:{gp} -> {cfg.host}:{cfg.udp_gcs_remote_port}"
                else:
                    srv = await asyncio.start_server(lambda r, w, lk=link: self._client(lk, r, w), cfg.host, cfg.tcp_port(i))
                    link.tcp_server = srv
                    port = srv.sockets[0].getsockname()[1]
                    link.endpoint = f"sysid {link.sysid}: tcp {cfg.host}:{port} (server)"
                self.endpoints.append(link.endpoint)
        except OSError as exc:
            await self.close()
            where = f"udp {cfg.host}:{cfg.udp_local_port(i)}" if cfg.autopilot == "px4" else f"tcp {cfg.host}:{cfg.tcp_port(i)}"
            raise OSError(exc.errno, f"cannot bind {where} (sysid {i + 1}): {exc.strerror or exc}") from exc
        self._t0 = time.monotonic()
        self._started = True
        return self.endpoints

    def local_ports(self) -> list[int]:
        """Bound port of every vehicle (UDP local port or TCP server port)."""
        out = []
        for link in self.links:
            if link.udp is not None:
                out.append(link.udp.get_extra_info("sockname")[1])
            elif link.tcp_server is not None:
                out.append(link.tcp_server.sockets[0].getsockname()[1])
        return out

    def gcs_ports(self) -> list[int]:
        """PX4: bound port of every vehicle's GCS link ([] without them)."""
        return [g.udp.get_extra_info("sockname")[1] for g in self.gcs_links if g.udp is not None]

    async def _client(self, link: _Link, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        link.clients.add(writer)
        parser = _new_parser(self)
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                link.feed(parser, data, datagram=False)
        except (ConnectionError, OSError):
            pass
        finally:
            link.clients.discard(writer)
            writer.close()

    def tick_once(self) -> None:
        """One simulator tick at the current simulated time: physics + telemetry due."""
        t = time.perf_counter()
        out = self.swarm.tick(self.sim_now())
        links = self.links
        gcs = self.gcs_links
        for i, msg in out:
            links[i].queue(msg)
            if gcs:
                gcs[i].queue(msg)
        for link in links:
            link.flush()
        for link in gcs:
            link.flush()
        self.counters["ticks"] += 1
        self.busy_s += time.perf_counter() - t

    async def run(self, stop: asyncio.Event, *, duration_s: float | None = None) -> None:
        """Tick at ``tick_rate_hz`` until ``stop`` is set (or ``duration_s`` wall seconds pass), then close.

        A tick is *late* when it starts more than half a period after its
        scheduled time; more than 5 periods behind, the schedule jumps ahead
        (those ticks are counted as skipped; simulated time stays wall-clock).
        """
        if not self._started:
            await self.start()
        period = 1.0 / self.cfg.tick_rate_hz
        start = time.monotonic()
        k = 0
        try:
            while not stop.is_set():
                if duration_s is not None and time.monotonic() - start >= duration_s:
                    break
                sched = start + k * period
                delay = sched - time.monotonic()
                if delay > 0:
                    try:
                        await asyncio.wait_for(stop.wait(), timeout=delay)
                        break
                    except asyncio.TimeoutError:
                        pass
                lag = time.monotonic() - sched
                if self.record_lag:
                    self.tick_lag_s.append(lag)
                if lag > 0.5 * period:
                    self.counters["late_ticks"] += 1
                self.tick_once()
                k += 1
                if lag > 5 * period:
                    jump = int(lag / period)
                    self.counters["skipped_ticks"] += jump
                    k += jump
                await asyncio.sleep(0)  # let pending datagrams in
        finally:
            await self.close()

    async def close(self) -> None:
        """Close every socket and the truth log. Idempotent."""
        for link in (*self.links, *self.gcs_links):
            if link.udp is not None:
                link.udp.close()
                link.udp = None
            for w in list(link.clients):
                w.close()
            link.clients.clear()
            if link.tcp_server is not None:
                link.tcp_server.close()
                try:
                    await asyncio.wait_for(link.tcp_server.wait_closed(), timeout=1.0)
                except (asyncio.TimeoutError, Exception):
                    pass
                link.tcp_server = None
        if self._truth_file is not None:
            try:
                self._truth_file.close()
            except OSError:
                pass
            self._truth_file = None

    def all_counters(self) -> dict[str, int]:
        """Edge counters plus the link-fault and the vehicles' state-machine counters."""
        d = dict(self.counters)
        d.update(_LinkFaults.totals(self.links))
        for k, v in self.swarm.counters().items():
            d[f"vehicle_{k}"] = v
        return d


class SitlThread:
    """A :class:`SitlServer` on its own event loop in a background thread.

    ``with SitlThread(cfg) as sitl: ...`` starts it (binding errors are raised in
    the caller), ``sitl.ports`` are the bound ports; leaving stops it (bounded
    wait). ``sitl.call(fn)`` runs ``fn(server)`` on the loop thread and returns its result.
    """

    def __init__(self, cfg: SitlConfig, *, start_timeout_s: float = 10.0, truth_log: TextIO | None = None,
                 signing: SigningPolicy | None = None) -> None:
        self.cfg = cfg
        self.signing = signing
        self.start_timeout_s = start_timeout_s
        self._truth_log = truth_log
        self.server: SitlServer | None = None
        self.ports: list[int] = []
        self.endpoints: list[str] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="swarmguard-sitl", daemon=True)

    def _main(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._amain())
        except BaseException as exc:  # surfaced to the starter
            self._error = exc
            self._ready.set()
        finally:
            loop.close()

    async def _amain(self) -> None:
        self._stop = asyncio.Event()
        self.server = SitlServer(self.cfg, truth_log=self._truth_log, signing=self.signing)
        try:
            self.endpoints = await self.server.start()
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            return
        self.ports = self.server.local_ports()
        self._ready.set()
        await self.server.run(self._stop)

    def start(self) -> "SitlThread":
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s):
            raise TimeoutError("SITL did not start in time")
        if self._error is not None:
            raise self._error
        return self

    def call(self, fn: Any, timeout_s: float = 5.0) -> Any:
        """Run ``fn(server)`` on the SITL's loop thread; returns its result."""
        assert self._loop is not None and self.server is not None
        fut = asyncio.run_coroutine_threadsafe(_acall(fn, self.server), self._loop)
        return fut.result(timeout_s)

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass
        self._thread.join(timeout_s)

    def __enter__(self) -> "SitlThread":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


async def _acall(fn: Any, server: SitlServer) -> Any:
    return fn(server)


class _LinkFaults:
    """One vehicle's link faults (:mod:`sim.sitl.linkfault`): outbound packets and inbound messages go
    through a seeded :class:`FaultChannel` per direction and are sent / handled when it says
    (``loop.call_later``, simulated delays / speedup)."""

    def __init__(self, link: _Link) -> None:
        self.link = link
        faults = link.server.cfg.link_faults
        ft, fr = fault_for(faults, link.sysid, "tx"), fault_for(faults, link.sysid, "rx")
        self.tx = FaultChannel(ft, link.sysid, "tx") if ft is not None else None
        self.rx = FaultChannel(fr, link.sysid, "rx") if fr is not None else None

    def _later(self, delay_sim_s: float, fn: Any, *args: Any) -> None:
        if delay_sim_s <= 0:
            fn(*args)
            return
        asyncio.get_running_loop().call_later(delay_sim_s / self.link.server.cfg.speedup, fn, *args)

    def transmit_later(self, pkts: list[bytes]) -> None:
        for delay, group in self.tx.plan(pkts, self.link.server.sim_now()):  # type: ignore[union-attr]
            self._later(delay, self._send, group)

    def _send(self, group: list[bytes]) -> None:
        if self.link.server._started:
            self.link._transmit(group)

    def receive_later(self, msgs: list[Any], parser: Any, datagram: bool, addr: tuple[str, int] | None) -> list[Any]:
        """Messages to handle now; the delayed ones are handled later, the lost ones never (bad bytes pass through
        at once so that they are counted as always)."""
        now_msgs = [x for x in msgs if x.get_type() == "BAD_DATA" or x.get_type().startswith("UNKNOWN")]
        good = [x for x in msgs if x.get_type() != "BAD_DATA" and not x.get_type().startswith("UNKNOWN")]
        srv = self.link.server
        for delay, group in self.rx.plan(good, srv.sim_now()):  # type: ignore[union-attr]
            if delay <= 0:
                now_msgs.extend(group)
            else:
                self._later(delay, self._handle, group, addr)
        return now_msgs

    def _handle(self, group: list[Any], addr: tuple[str, int] | None) -> None:
        link = self.link
        if not link.server._started:
            return
        link._deliver(group, link.server.sim_now(), addr)

    @staticmethod
    def totals(links: list[_Link]) -> dict[str, int]:
        tot = dict.fromkeys(FAULT_COUNTER_NAMES, 0)
        for lk in links:
            for ch in (lk.faults.tx, lk.faults.rx):
                if ch is not None:
                    for k, v in ch.counters.items():
                        tot[k] += v
        return tot



def serve(cfg: SitlConfig, *, duration_s: float | None = None, on_ready: Any = None, signing: SigningPolicy | None = None,
          on_signal: Any = None) -> dict[str, int]:
    """Run the SITL in this thread until Ctrl-C / SIGTERM (or ``duration_s``); returns the counters.

    ``on_ready(endpoints)`` is called once every endpoint is bound; ``on_signal(name)`` when SIGINT / SIGTERM
    stopped it (:func:`sim.interrupt.stop_signals`).
    """
    from sim.interrupt import stop_signals

    async def _main() -> dict[str, int]:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()

        def stopped(name: str) -> None:
            if not stop.is_set() and on_signal is not None:
                on_signal(name)
            stop.set()

        with stop_signals(loop, stopped):
            srv = SitlServer(cfg, signing=signing)
            try:
                eps = await srv.start()
                if on_ready is not None:
                    on_ready(eps)
                await srv.run(stop, duration_s=duration_s)
            finally:
                await srv.close()
        return srv.all_counters()

    return asyncio.run(_main())


def _ephemeral_low() -> int:
    """Lowest port of the OS's ephemeral range (Linux ``ip_local_port_range``; 32768 if unknown)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range", encoding="ascii") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port_block(n: int, *, kind: str = "udp", host: str = "127.0.0.1", stride: int = 1, tries: int = 200, seed: int | None = None) -> int:
    """A base port such that ``base + k * stride`` (k < n) are all free right now (for tests, benches).

    Draws from 20000 up to below the OS's ephemeral range, so ports the OS hands out to other
    sockets (``bind(0)``, outgoing connections) never collide with the block; all n ports are
    bound at once to check them. Another process may still take a port afterwards, so callers
    that can should bind port 0 instead.
    """
    import random
    import socket

    rng = random.Random(seed)
    st = socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM
    low, top = 20000, min(_ephemeral_low(), 32768) - stride * (n - 1)
    if top <= low:
        low, top = 10000, 65536 - stride * (n - 1)
    for _ in range(tries):
        base = rng.randrange(low, top)
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, st)
                socks.append(s)
                s.bind((host, base + k * stride))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no block of {n} free {kind} ports found")
