"""The live map: a read-only web page served by the gateway's own process (floor 5).

``swarmguard gateway | fly | demo ... --web`` and ``swarmguard replay LOG --web`` open a
small page (``bridge/web_assets/``: plain SVG + JavaScript, no tiles or scripts from
the internet) that shows, from the gateway's cycles: every vehicle's own telemetry
position and heading, every reporter's claim for the selected entity, the fused
estimate per receiver (defense and plain mean), landmarks and waypoints, suspects and
their scores, identity conflicts, link health and the majority verdict, with a time
slider over the last minutes (a replay: the whole log, play / pause / seek). Metres in
the swarm frame (north up) with a scale bar; latitude / longitude from the gateway's
origin. The choice of this design over a dashboard package is measured in docs/bridge.md.

Parts:

- :class:`MapFeed` turns the gateway's state into **frames** (JSON objects, schema
  :data:`FRAME_SCHEMA`) at a bounded rate, on the gateway's own thread (so what it reads
  is consistent): live, from ``tick(now)`` at most ``snapshot_hz`` per wall second (an
  :class:`~bridge.gateway.Edge` controller: ``feed.attach(edge)``; its ``handle`` only keeps
  each vehicle's GLOBAL_POSITION_INT heading); a replay, from ``on_cycle`` at most
  ``snapshot_hz`` per second of the log's clock. A frame is encoded once, whatever the
  number of pages watching.
- :class:`FrameBuffer` keeps the frames for the time slider, bounded: live, the last
  ``history_s`` seconds, at most ``max_frames`` frames and ``max_bytes`` bytes (oldest
  dropped); a replay keeps the whole log and, when full, drops every other frame
  (halving the rate of what follows) so the slider still spans all of it.
- :class:`MapServer` (aiohttp, on its own thread with its own event loop, so a slow
  page never delays the gateway's loop) serves, to GET/HEAD only: ``/`` (the page),
  ``/app.js``, ``/app.css``, ``/state.json`` (the latest frame + ``meta``, for scripts),
  ``/timeline.json`` (seq and time of every frame kept), ``/frames.json?start=SEQ&count=K``
  (frames by seq, K <= 200) and ``/events`` (server-sent events: each new frame live; a
  replay's progress). Other methods get 405, other paths 404 (nothing is served from the
  file system by path), a Host header that is not a loopback name gets 421 when bound to
  loopback (DNS rebinding), more than ``max_clients`` event streams 503. It binds to
  loopback unless ``allow_remote`` (:func:`check_bind`).

Nothing on the page can send anything to the process but these GETs: it is read-only.
"""

from __future__ import annotations

import asyncio
import bisect
import ipaddress
import json
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.gateway import CycleResult, Gateway, entity_name

__all__ = ["FRAME_SCHEMA", "WebConfig", "WebError", "parse_web_addr", "check_bind", "FrameBuffer", "MapFeed", "MapServer",
           "open_map", "identity_view", "origin_view", "serve_until_interrupted"]

FRAME_SCHEMA = "swarmguard.map/1"
"""Schema of a frame (``/state.json``'s ``frame``, ``/frames.json``, the event stream); docs/bridge.md."""

ASSETS = Path(__file__).with_name("web_assets")
"""The page's files (package data)."""

_GPI_ID = 33  # GLOBAL_POSITION_INT
_HDG_UNKNOWN = 65535


class WebError(ValueError):
    """A bad ``--web*`` setting or a server that cannot start (the message names the flag)."""


@dataclass(frozen=True)
class WebConfig:
    """Settings of the live map. Bad values raise :class:`WebError` naming the field."""

    host: str = "127.0.0.1"
    """Address to bind (loopback unless ``allow_remote``)."""
    port: int = 8765
    """TCP port (0 = any free port; the bound one is in ``MapServer.url``)."""
    allow_remote: bool = False
    """Allow a non-loopback address (the page is then readable by anyone who reaches it)."""
    snapshot_hz: float = 10.0
    """At most this many frames per second (wall clock live, the log's clock in a replay)."""
    history_s: float = 300.0
    """Live: the time slider spans the last this many seconds."""
    max_frames: int = 20_000
    """At most this many frames kept."""
    max_bytes: int = 64 << 20
    """At most this many bytes of encoded frames kept."""
    max_clients: int = 16
    """At most this many open event streams (pages); more get 503."""
    title: str = "swarmguard"
    """Shown in the page's header."""

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise WebError(f"WebConfig.host must be a non-empty string, got {self.host!r}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise WebError(f"WebConfig.port must be an int in 0..65535, got {self.port!r}")
        for name, lo, hi in (("snapshot_hz", 0.1, 50.0), ("history_s", 1.0, 24 * 3600.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= v <= hi):
                raise WebError(f"WebConfig.{name} must be a number in [{lo:g}, {hi:g}], got {v!r}")
        for name, lo in (("max_frames", 2), ("max_bytes", 1 << 16), ("max_clients", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise WebError(f"WebConfig.{name} must be an int >= {lo}, got {v!r}")


def parse_web_addr(text: str) -> tuple[str, int]:
    """``"127.0.0.1:8765"`` / ``"localhost:0"`` / ``"[::1]:8765"`` / ``":8765"`` (= 127.0.0.1) -> ``(host, port)``."""
    t = (text or "").strip()
    host, sep, port = t.rpartition(":")
    if not sep:
        raise WebError(f"--web-addr: {text!r} is not HOST:PORT (e.g. 127.0.0.1:8765)")
    host = host.strip() or "127.0.0.1"
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        p = int(port)
    except ValueError:
        raise WebError(f"--web-addr: port {port!r} in {text!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise WebError(f"--web-addr: port {p} is not in 0..65535")
    return host, p


def _is_loopback_name(host: str) -> bool:
    h = host.strip().lower()
    if h.startswith("[") and h.endswith("]"):
        h = h[1:-1]
    if h in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def check_bind(host: str, allow_remote: bool) -> str | None:
    """Refuse a non-loopback ``host`` without ``allow_remote`` (:class:`WebError` naming ``--web-allow-remote``);
    with it, return the warning to print (None for loopback)."""
    if _is_loopback_name(host):
        return None
    if not allow_remote:
        raise WebError(f"--web-addr {host}: not a loopback address; the map is readable by anyone who reaches it: "
                       "pass --web-allow-remote to bind there")
    return (f"the live map is bound to {host}, not loopback: anyone who reaches this address can read the swarm's "
            "positions, suspects and link state (the page is read-only)")


# ==== frames ================================================================================


class FrameBuffer:
    """Encoded frames for the time slider, bounded (module docstring); thread-safe.

    ``append(t_s, data) -> seq``; ``latest() -> (seq, t_s, data) | None``; ``get(start_seq, count)`` (frames with
    seq >= start_seq, oldest first); ``timeline() -> (seqs, times)``. ``window=False`` (a replay) keeps the whole
    span by thinning instead of dropping the oldest; ``thinned`` counts how often.
    """

    def __init__(self, *, history_s: float = 300.0, max_frames: int = 20_000, max_bytes: int = 64 << 20, window: bool = True) -> None:
        self.history_s, self.max_frames, self.max_bytes, self.window = float(history_s), int(max_frames), int(max_bytes), bool(window)
        self._lock = threading.Lock()
        self._seq: list[int] = []
        self._t: list[float] = []
        self._data: list[bytes] = []
        self._bytes = 0
        self._next = 0
        self.dropped = 0
        self.thinned = 0

    def __len__(self) -> int:
        return len(self._seq)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def append(self, t_s: float, data: bytes | Callable[[int], bytes]) -> int:
        """Keep one frame; ``data`` may be a function of the frame's seq (called under the lock). Returns its seq."""
        with self._lock:
            seq = self._next
            self._next += 1
            if callable(data):
                data = data(seq)
            self._seq.append(seq)
            self._t.append(float(t_s))
            self._data.append(data)
            self._bytes += len(data)
            n = len(self._seq)
            if self.window:
                cut = drop_b = 0
                while cut < n - 1 and (self._t[-1] - self._t[cut] > self.history_s or n - cut > self.max_frames
                                       or self._bytes - drop_b > self.max_bytes):
                    drop_b += len(self._data[cut])
                    cut += 1
                if cut:
                    self._bytes -= drop_b
                    del self._seq[:cut], self._t[:cut], self._data[:cut]
                    self.dropped += cut
            elif n > self.max_frames or self._bytes > self.max_bytes:
                keep = list(range(n - 1, -1, -2))[::-1]  # the last frame and every other one before it
                self.dropped += n - len(keep)
                self._seq = [self._seq[i] for i in keep]
                self._t = [self._t[i] for i in keep]
                self._data = [self._data[i] for i in keep]
                self._bytes = sum(len(d) for d in self._data)
                self.thinned += 1
            return seq

    def latest(self) -> tuple[int, float, bytes] | None:
        with self._lock:
            if not self._seq:
                return None
            return self._seq[-1], self._t[-1], self._data[-1]

    def last_seq(self) -> int:
        with self._lock:
            return self._seq[-1] if self._seq else -1

    def get(self, start_seq: int, count: int) -> list[bytes]:
        with self._lock:
            i = bisect.bisect_left(self._seq, start_seq)
            return self._data[i:i + max(0, count)]

    def timeline(self) -> tuple[list[int], list[float]]:
        with self._lock:
            return list(self._seq), list(self._t)


def _dumps(x: Any) -> str:
    return json.dumps(x, separators=(",", ":"), allow_nan=False)


def _r(x: float, nd: int = 3) -> float | None:
    return round(float(x), nd) if math.isfinite(x) else None


def _pts(a: np.ndarray | None, nd: int = 2) -> list | None:
    """(..., 3) NED -> nested lists of [north, east, down] rounded to ``nd`` (None where not finite)."""
    if a is None:
        return None
    ok = np.isfinite(a).all(-1)
    if ok.all():  # the usual case: no per-point walk
        return np.round(a, nd).tolist()
    vals = np.round(np.where(ok[..., None], a, 0.0), nd).tolist()
    oks = ok.tolist()

    def walk(v: Any, o: Any) -> Any:
        if isinstance(o, bool):
            return v if o else None
        return [walk(vi, oi) for vi, oi in zip(v, o)]

    return walk(vals, oks)


def _cycle_json(c: CycleResult) -> str:
    """The part of a frame that comes from one fused cycle (encoded once per cycle)."""
    d = {
        "tick": int(c.tick), "t_s": _r(c.t, 6), "time_boot_ms": int(c.time_boot_ms),
        "trusted": bool(c.trusted), "verdict": str(c.verdict), "disputed": [int(s) for s in c.disputed],
        "sysids": [int(s) for s in c.sysids], "entities": [entity_name(e) for e in c.entities],
        "mask": [bool(m) for m in c.mask], "suspects": [bool(s) for s in c.suspects],
        "scores": [_r(s, 3) for s in np.asarray(c.scores, dtype=float)], "flags": [int(f) for f in np.asarray(c.flags)],
        "claims": _pts(c.reports), "fused": _pts(c.fused), "baseline": _pts(c.baseline),
        "reference": _pts(c.reference), "own_pos": _pts(c.own_pos), "own_vel": _pts(c.own_vel),
        "compute_ms": _r(1e3 * c.compute_s, 3),
    }
    return _dumps(d)


def _heading_deg(vel: Sequence[float] | np.ndarray | None) -> float | None:
    """Course over ground (deg from north, clockwise) when moving faster than 0.2 m/s."""
    if vel is None:
        return None
    n, e = float(vel[0]), float(vel[1])
    if not (math.isfinite(n) and math.isfinite(e)) or math.hypot(n, e) < 0.2:
        return None
    return round(math.degrees(math.atan2(e, n)) % 360.0, 1)


class MapFeed:
    """Frames of the gateway's state for the map (module docstring).

    ``MapFeed(buffer, gateway=None, *, mode="live" | "replay", snapshot_hz=10, on_frame=None, clock=time.monotonic)``.
    Live: ``attach(edge)`` adds it as a controller of the :class:`~bridge.gateway.Edge` (frames from ``tick``, the
    edge's identity registry and link counters in each frame); a replay: pass ``on_cycle`` to
    :func:`bridge.replay.replay`. ``on_frame(seq)`` is called after each frame is kept (the server's wake-up).
    ``frames`` counts frames made, ``frame_s`` the seconds spent making them (on the gateway's thread).
    """

    def __init__(self, buffer: FrameBuffer, gateway: Gateway | None = None, *, mode: str = "live", snapshot_hz: float = 10.0,
                 on_frame: Callable[[int], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        if mode not in ("live", "replay"):
            raise WebError(f"MapFeed.mode must be 'live' or 'replay', got {mode!r}")
        self.buffer = buffer
        self.gateway = gateway
        self.mode = mode
        self.period_s = 1.0 / float(snapshot_hz)
        self.on_frame = on_frame
        self.clock = clock
        self.edge: Any = None
        self.heading: dict[int, float | None] = {}
        """sysid -> GLOBAL_POSITION_INT ``hdg`` (deg), live only."""
        self.frames = 0
        self.frame_s = 0.0
        self.errors = 0
        self._next = -math.inf
        self._cyc_key: Any = None
        self._cyc_json = "null"
        self._thin_seen = 0

    # ---- live: an Edge controller ------------------------------------------------------------
    def attach(self, edge: Any) -> MapFeed:
        """Feed from a live :class:`~bridge.gateway.Edge`: becomes one of its controllers (``handle``/``tick``)."""
        self.edge = edge
        if self.gateway is None:
            self.gateway = edge.gateway
        edge.controllers.append(self)
        return self

    def handle(self, msg: Any, now: float) -> list:
        """Keep each vehicle's heading (GLOBAL_POSITION_INT ``hdg`` from its autopilot); never sends anything."""
        if msg.get_msgId() == _GPI_ID and msg.get_srcComponent() == 1:
            h = getattr(msg, "hdg", _HDG_UNKNOWN)
            self.heading[msg.get_srcSystem()] = None if h == _HDG_UNKNOWN or not isinstance(h, int) else (h % 36000) / 100.0
        return []

    def tick(self, now: float) -> list:
        """Make a frame if one is due (at most ``snapshot_hz`` per wall second); never sends anything."""
        t = self.clock()
        if t >= self._next:
            self._next = max(self._next + self.period_s, t)
            self._make(self._live_frame)
        return []

    # ---- replay: on_cycle ------------------------------------------------------------------
    def on_cycle(self, c: CycleResult) -> None:
        """A replay's cycle: a frame when ``1 / snapshot_hz`` of the log's clock has passed since the last one."""
        if self.mode == "live":
            return
        if c.t >= self._next:
            self._next = max(self._next + self.period_s, c.t) if math.isfinite(self._next) else c.t + self.period_s
            self._make(lambda: self._replay_frame(c))

    def _make(self, build: Callable[[], tuple[float, str]]) -> None:
        t0 = time.perf_counter()
        try:
            t_s, head = build()
        except Exception:  # the map never takes the gateway down
            self.errors += 1
            return
        prefix = '{"schema":"%s","seq":' % FRAME_SCHEMA
        body = "," + head[1:]
        got = self.buffer.append(t_s, lambda seq: (prefix + str(seq) + body).encode())
        if self.buffer.thinned > self._thin_seen:  # a full replay buffer: half the rate from here on
            self._thin_seen = self.buffer.thinned
            self.period_s *= 2
        self.frames += 1
        self.frame_s += time.perf_counter() - t0
        if self.on_frame is not None:
            self.on_frame(got)

    def _cycle_part(self, c: CycleResult | None) -> str:
        if c is None:
            return "null"
        key = (id(c), c.tick)
        if key != self._cyc_key:
            self._cyc_key, self._cyc_json = key, _cycle_json(c)
        return self._cyc_json

    def _live_frame(self) -> tuple[float, str]:
        gw = self.gateway
        c = gw.last
        row = {s: i for i, s in enumerate(c.sysids)} if c is not None else {}
        t_gw = c.t if c is not None else -math.inf
        for v in gw.vehicles.values():
            if v.last_heard > t_gw:
                t_gw = v.last_heard
        if not math.isfinite(t_gw):
            t_gw = time.time()
        vehicles = []
        for s in sorted(gw.vehicles):
            v = gw.vehicles[s]
            r = row.get(s)
            hdg = self.heading.get(s)
            vehicles.append({
                "sysid": s, "state": v.state, "pos_ned_m": None if v.pos_ned_m is None else [_r(x, 3) for x in v.pos_ned_m],
                "vel_ned_m_s": [_r(x, 3) for x in v.vel_ned_m_s],
                "geo": None if v.geo is None else [round(v.geo[0], 7), round(v.geo[1], 7), round(v.geo[2], 2)],
                "heading_deg": hdg, "course_deg": _heading_deg(v.vel_ned_m_s),
                "rate_hz": round(v.rate_hz, 2), "report_rate_hz": round(1.0 / v.report_period_s, 2) if v.reports else 0.0,
                "age_s": _r(t_gw - v.last_heard, 3), "position_age_s": _r(t_gw - v.pos_t, 3),
                "reporter": r is not None, "suspect": bool(c.suspects[r]) if r is not None else False,
                "score": _r(float(c.scores[r])) if r is not None else None, "autopilot": v.autopilot, "mav_type": v.mav_type,
            })
        links: list = []
        ident: dict[str, Any] = {"available": False}
        edge = self.edge
        if edge is not None:
            for link in getattr(edge, "links", ()):
                cnt = link.counters
                links.append({"name": str(link.name), "rx_ok": int(cnt.get("rx_ok", 0)), "tx_packets": int(cnt.get("tx_packets", 0)),
                              "tx_errors": int(cnt.get("tx_errors", 0)),
                              "drops": {k: int(n) for k, n in cnt.items() if k.startswith("drop_") and n}})
            ident = identity_view(getattr(edge, "identity", None))
        head = _dumps({
            "t_s": _r(t_gw, 6), "mode": "live", "origin": origin_view(gw),
            "vehicles": vehicles, "links": links, "identity": ident,
            "counters": {k: int(n) for k, n in gw.counters.items()},
        })
        return t_gw, head[:-1] + ',"cycle":' + self._cycle_part(c) + "}"

    def _replay_frame(self, c: CycleResult) -> tuple[float, str]:
        vehicles = []
        for r, s in enumerate(c.sysids):
            p, vel = c.own_pos[r], c.own_vel[r]
            vehicles.append({
                "sysid": int(s), "state": None, "pos_ned_m": [_r(x, 3) for x in p] if np.isfinite(p).all() else None,
                "vel_ned_m_s": [_r(x, 3) for x in vel], "geo": None, "heading_deg": None, "course_deg": _heading_deg(vel),
                "reporter": True, "suspect": bool(c.suspects[r]), "score": _r(float(c.scores[r])),
            })
        head = _dumps({"t_s": _r(c.t, 6), "mode": "replay", "origin": None, "vehicles": vehicles, "links": [],
                       "identity": {"available": False}, "counters": None})
        return c.t, head[:-1] + ',"cycle":' + self._cycle_part(c) + "}"


# ==== the server ==============================================================================


_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8"}
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


class MapServer:
    """The map's HTTP server on its own thread (module docstring).

    ``MapServer(cfg, *, mode="live" | "replay", waypoints=None)``; ``start() -> url`` (raises :class:`WebError`
    when it cannot bind); ``feed(gateway=None) -> MapFeed`` (the producer; one per server); ``set_meta(**kw)``
    (static facts shown on the page: ``waypoints``, ``origin``, ``identity``, ``done``...); ``close()``.
    ``counters``: requests, events_clients (open now), events_opened, events_closed, frames_sent, rejected_method,
    rejected_host, rejected_busy, not_found.
    """

    def __init__(self, cfg: WebConfig | None = None, *, mode: str = "live", waypoints: Iterable[Sequence[float]] | None = None) -> None:
        self.cfg = cfg or WebConfig()
        if mode not in ("live", "replay"):
            raise WebError(f"MapServer.mode must be 'live' or 'replay', got {mode!r}")
        self.warning = check_bind(self.cfg.host, self.cfg.allow_remote)
        self.mode = mode
        self.buffer = FrameBuffer(history_s=self.cfg.history_s, max_frames=self.cfg.max_frames, max_bytes=self.cfg.max_bytes,
                                  window=mode == "live")
        self._meta: dict[str, Any] = {"schema": FRAME_SCHEMA, "mode": mode, "title": self.cfg.title, "snapshot_hz": self.cfg.snapshot_hz,
                                      "history_s": self.cfg.history_s if mode == "live" else None, "done": False,
                                      "waypoints": [[float(x) for x in w] for w in (waypoints or ())], "started_wall_s": time.time()}
        self._meta_lock = threading.Lock()
        self._meta_ver = 0
        self._assets = {name: (ASSETS / name).read_bytes() for name in ("index.html", "app.js", "app.css")}
        self.counters = dict.fromkeys(("requests", "events_clients", "events_opened", "events_closed", "frames_sent", "rejected_method",
                                       "rejected_host", "rejected_busy", "not_found"), 0)
        self._feed: MapFeed | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._changed: asyncio.Event | None = None
        self._wake_pending = False
        self.url: str | None = None
        self.port: int | None = None

    # ---- producer side (the gateway's thread) ---------------------------------------------------
    def feed(self, gateway: Gateway | None = None, **kw: Any) -> MapFeed:
        if self._feed is None:
            self._feed = MapFeed(self.buffer, gateway, mode=self.mode, snapshot_hz=self.cfg.snapshot_hz, on_frame=self._on_frame, **kw)
        elif gateway is not None:
            self._feed.gateway = gateway
        return self._feed

    def set_meta(self, **kw: Any) -> None:
        with self._meta_lock:
            self._meta.update(kw)
            self._meta_ver += 1

    def meta(self) -> dict[str, Any]:
        with self._meta_lock:
            m = dict(self._meta)
        seqs, ts = self.buffer.timeline()
        m.update(frames=len(seqs), first_seq=seqs[0] if seqs else None, last_seq=seqs[-1] if seqs else None,
                 first_t_s=ts[0] if ts else None, last_t_s=ts[-1] if ts else None, thinned=self.buffer.thinned)
        return m

    def _on_frame(self, seq: int) -> None:
        loop = self._loop
        if loop is None or self.mode != "live" or self._wake_pending:
            return
        self._wake_pending = True
        try:
            loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # the loop is closing
            self._wake_pending = False

    def _wake(self) -> None:
        self._wake_pending = False
        ev = self._changed
        self._changed = asyncio.Event()
        if ev is not None:
            ev.set()

    # ---- lifecycle ----------------------------------------------------------------------------
    def start(self, timeout_s: float = 20.0) -> str:
        """Bind and serve on a thread; returns the page's URL."""
        if self._thread is not None:
            return self.url or ""
        ready = threading.Event()
        err: list[BaseException] = []
        self._thread = threading.Thread(target=self._main, args=(ready, err), name="swarmguard-web", daemon=True)
        self._thread.start()
        if not ready.wait(timeout_s):
            raise WebError(f"--web-addr {self.cfg.host}:{self.cfg.port}: the map server did not start within {timeout_s:g} s")
        if err:
            self._thread.join(5.0)
            self._thread = None
            e = err[0]
            raise WebError(f"--web-addr {self.cfg.host}:{self.cfg.port}: cannot serve the map: {e}") from None
        return self.url or ""

    def _main(self, ready: threading.Event, err: list) -> None:
        try:
            asyncio.run(self._amain(ready, err))
        except BaseException as exc:  # noqa: BLE001 - reported to start()
            if not ready.is_set():
                err.append(exc)
                ready.set()

    async def _amain(self, ready: threading.Event, err: list) -> None:
        from aiohttp import web

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._changed = asyncio.Event()
        app = web.Application(middlewares=[self._guard], client_max_size=1024)
        r = app.router
        r.add_get("/", self._page)
        r.add_get("/index.html", self._page)
        r.add_get("/app.js", self._asset)
        r.add_get("/app.css", self._asset)
        r.add_get("/state.json", self._state)
        r.add_get("/timeline.json", self._timeline)
        r.add_get("/frames.json", self._frames)
        r.add_get("/events", self._events)
        r.add_get("/favicon.ico", self._no_content)
        runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.cfg.host, self.cfg.port, reuse_address=True)
            await site.start()
        except BaseException as exc:
            await runner.cleanup()
            err.append(exc)
            ready.set()
            return
        addr = runner.addresses[0]
        self.port = int(addr[1])
        host = self.cfg.host
        show = f"[{host}]" if ":" in host else host
        self.url = f"http://{show}:{self.port}/"
        ready.set()
        try:
            await self._stop.wait()
        finally:
            self._wake()  # let open streams see the stop
            await runner.cleanup()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop serving (open pages see the stream end) and join the thread."""
        loop, th = self._loop, self._thread
        if loop is not None and self._stop is not None and th is not None and th.is_alive():
            try:
                loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass
        if th is not None:
            th.join(timeout_s)
        self._thread = None

    def __enter__(self) -> MapServer:
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- HTTP -----------------------------------------------------------------------------------
    def _headers(self, ctype: str) -> dict[str, str]:
        return {"Content-Type": ctype, "Cache-Control": "no-store", "X-Content-Type-Options": "nosniff",
                "Content-Security-Policy": _CSP, "Referrer-Policy": "no-referrer", "X-Frame-Options": "DENY"}

    def _text(self, status: int, text: str, **headers: str) -> Any:
        from aiohttp import web

        h = self._headers("text/plain; charset=utf-8")
        h.update(headers)
        return web.Response(status=status, body=(text + "\n").encode(), headers=h)

    async def _guard_impl(self, request: Any, handler: Any) -> Any:
        from aiohttp import web

        self.counters["requests"] += 1
        if request.method not in ("GET", "HEAD"):
            self.counters["rejected_method"] += 1
            return self._text(405, "read-only: GET and HEAD only", Allow="GET, HEAD")
        if not self.cfg.allow_remote:
            host = request.headers.get("Host", "")
            name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
            if not _is_loopback_name(name):
                self.counters["rejected_host"] += 1
                return self._text(421, "this map answers loopback host names only")
        try:
            return await handler(request)
        except web.HTTPNotFound:
            self.counters["not_found"] += 1
            return self._text(404, "not found")
        except web.HTTPMethodNotAllowed:
            self.counters["rejected_method"] += 1
            return self._text(405, "read-only: GET and HEAD only", Allow="GET, HEAD")

    @property
    def _guard(self) -> Any:
        from aiohttp import web

        @web.middleware
        async def guard(request: Any, handler: Any) -> Any:
            return await self._guard_impl(request, handler)

        return guard

    def _json(self, body: bytes) -> Any:
        from aiohttp import web

        return web.Response(body=body, headers=self._headers("application/json"))

    async def _page(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(body=self._assets["index.html"], headers=self._headers(_CONTENT_TYPES[".html"]))

    async def _asset(self, request: Any) -> Any:
        from aiohttp import web

        name = request.path.lstrip("/")
        return web.Response(body=self._assets[name], headers=self._headers(_CONTENT_TYPES[Path(name).suffix]))

    async def _no_content(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(status=204, headers=self._headers("text/plain"))

    def _state_bytes(self) -> bytes:
        last = self.buffer.latest()
        frame = last[2] if last is not None else b"null"
        return b'{"schema":"' + FRAME_SCHEMA.encode() + b'","meta":' + _dumps(self.meta()).encode() + b',"frame":' + frame + b"}"

    async def _state(self, request: Any) -> Any:
        return self._json(self._state_bytes())

    async def _timeline(self, request: Any) -> Any:
        seqs, ts = self.buffer.timeline()
        return self._json(_dumps({"meta": self.meta(), "seq": seqs, "t_s": ts}).encode())

    async def _frames(self, request: Any) -> Any:
        q = request.query
        try:
            start = int(q.get("start", "0"))
            count = int(q.get("count", "1"))
        except ValueError:
            return self._text(400, "start and count must be integers")
        count = max(0, min(count, 200))
        return self._json(b"[" + b",".join(self.buffer.get(start, count)) + b"]")

    async def _events(self, request: Any) -> Any:
        from aiohttp import web

        c = self.counters
        if c["events_clients"] >= self.cfg.max_clients:
            c["rejected_busy"] += 1
            return self._text(503, f"at most {self.cfg.max_clients} pages at once")
        resp = web.StreamResponse(headers={**self._headers("text/event-stream"), "X-Accel-Buffering": "no"})
        c["events_clients"] += 1
        c["events_opened"] += 1
        try:
            await resp.prepare(request)
            await resp.write(b"retry: 2000\nevent: meta\ndata: " + _dumps(self.meta()).encode() + b"\n\n")
            sent, meta_sent = -1, (self.buffer.last_seq() if self.mode == "replay" else -1, self._meta_ver)
            last_write = time.monotonic()
            while not self._stop.is_set():
                ev = self._changed
                now = time.monotonic()
                if self.mode == "live":
                    top = self.buffer.latest()
                    if top is not None and top[0] != sent:
                        await asyncio.wait_for(resp.write(b"event: frame\ndata: " + top[2] + b"\n\n"), 10.0)
                        sent, last_write = top[0], now
                        c["frames_sent"] += 1
                        continue
                key = (self.buffer.last_seq() if self.mode == "replay" else -1, self._meta_ver)
                if key != meta_sent:  # a replay's progress, or new static facts
                    await asyncio.wait_for(resp.write(b"event: meta\ndata: " + _dumps(self.meta()).encode() + b"\n\n"), 10.0)
                    meta_sent, last_write = key, now
                elif now - last_write > 10.0:  # finds pages that went away
                    await asyncio.wait_for(resp.write(b": keepalive\n\n"), 10.0)
                    last_write = now
                try:
                    await asyncio.wait_for(ev.wait(), 0.5 if self.mode == "replay" else 5.0)
                except asyncio.TimeoutError:
                    pass
        except (ConnectionError, asyncio.TimeoutError, asyncio.CancelledError, RuntimeError):
            pass  # the page went away (or is too slow to keep): its stream ends, nothing else changes
        finally:
            c["events_clients"] -= 1
            c["events_closed"] += 1
        return resp


def identity_view(reg: Any, last: int = 20) -> dict[str, Any]:
    """The links' identity registry (``edge.identity``) as the page shows it: counters and the last ``last`` events."""
    if reg is None:
        return {"available": False}
    ev = list(reg.events)
    return {"available": True, "counters": dict(reg.counters), "events": len(ev), "conflicts": [e.to_dict() for e in ev[-last:]]}


def origin_view(gw: Gateway | None) -> dict[str, Any] | None:
    """The gateway's origin (lat, lon, alt AMSL and who set it), or None."""
    o = None if gw is None else gw.origin
    if o is None:
        return None
    return {"lat_deg": float(o[0]), "lon_deg": float(o[1]), "alt_amsl_m": float(o[2]), "source": gw.origin_source}


def open_map(addr: str, *, allow_remote: bool = False, mode: str = "live", waypoints: Iterable[Sequence[float]] | None = None,
             title: str = "swarmguard", **cfg_fields: Any) -> MapServer:
    """``--web-addr HOST:PORT`` (+ ``--web-allow-remote``) -> a started :class:`MapServer` (``.url``, ``.warning``).
    Raises :class:`WebError` naming the flag."""
    host, port = parse_web_addr(addr)
    srv = MapServer(WebConfig(host=host, port=port, allow_remote=allow_remote, title=title, **cfg_fields), mode=mode, waypoints=waypoints)
    srv.start()
    return srv


def plain_waypoints(points: Iterable[Sequence[float]] | None) -> list[list[float]]:
    """NED metre triples as plain lists (for ``waypoints``)."""
    return [[float(x) for x in p][:3] for p in (points or ())]


def summary_of(server: MapServer) -> Mapping[str, Any]:
    """What the server did (for a run's summary): its counters and the frames made and kept."""
    f = server._feed
    return {"url": server.url, "counters": dict(server.counters), "frames_made": 0 if f is None else f.frames,
            "frame_ms_mean": None if f is None or not f.frames else round(1e3 * f.frame_s / f.frames, 4),
            "frames_kept": len(server.buffer), "bytes_kept": server.buffer.nbytes, "config": asdict(server.cfg)}


def serve_until_interrupted(server: MapServer, poll_s: float = 0.5) -> str:
    """Block (main thread) until SIGINT or SIGTERM, then close the server; returns the signal's name."""
    import signal

    stop = threading.Event()
    got: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        got.append(signal.Signals(signum).name)
        stop.set()

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, on_signal)
        except (ValueError, OSError):  # not the main thread
            pass
    try:
        while not stop.wait(poll_s):
            pass
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        server.close()
    return got[0] if got else ""
