"""Shared helpers for the bridge's reliability tests: the SITL's real MAVLink bytes, socket-free and lock-step.

``sitl_traffic`` runs :class:`sim.sitl.Swarm` on simulated time and hands back what the gateway would
receive (each vehicle's messages encoded with pymavlink, decoded by :class:`bridge.links.Decoder`);
``LockStep`` closes the loop (gateway + controllers <-> swarm) on simulated time, with a switch that
cuts the vehicles' telemetry off (silent input) or one vehicle's position messages (stale telemetry).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from bridge.links import Decoder, dialect
from sim.sitl import SitlConfig, Swarm

m = dialect()
PEER = m.MAVLINK_MSG_ID_SWARM_PEER_REPORT
GPI = m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
HOME = SitlConfig()
ORIGIN = (HOME.home_lat_deg, HOME.home_lon_deg, HOME.home_alt_m)


def encoder(sysid: int, compid: int = 1) -> Any:
    return m.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def wire(msg: Any, sysid: int, compid: int = 1, enc: Any = None) -> Any:
    """``msg`` as the gateway gets it from ``sysid``: encoded with pymavlink and decoded by the project's Decoder."""
    e = enc or encoder(sysid, compid)
    data = bytes(msg.pack(e))
    e.seq = (e.seq + 1) % 256
    out = Decoder().feed(data, datagram=True)
    assert len(out) == 1, out
    return out[0]


def raw_decode(data: bytes) -> list[Any]:
    """pymavlink's own parse of ``data`` (no drop rules at all): what a consumer without the Decoder would get."""
    p = m.MAVLink(None)
    p.robust_parsing = True
    return [x for x in (p.parse_buffer(data) or []) if x.get_type() != "BAD_DATA"]


def sitl_traffic(cfg: SitlConfig, ticks: int, *, drop: Callable[[float, int, Any], bool] = lambda t, i, msg: False,
                 steps_per_tick: int = 2) -> tuple[list[tuple[float, Any]], dict[int, np.ndarray], Swarm]:
    """Run the swarm socket-free for ``ticks`` report ticks -> ``[(t, decoded msg)]``, truth by time_boot_ms
    (``(N + L, 3)`` vehicles then landmarks, NED m), and the swarm. ``drop(t, i, msg)`` drops a message."""
    sw = Swarm(cfg)
    encs = [encoder(i + 1) for i in range(cfg.n_vehicles)]
    dec = Decoder()
    out, truth = [], {}
    dt = 1.0 / cfg.peer_report_rate_hz / steps_per_tick
    for k in range(steps_per_tick * ticks):
        t = k * dt + 1e-9  # (the swarm's report schedule adds up floats: keep its phase steady)
        for i, msg in sw.tick(t):
            if drop(t, i, msg):
                continue
            data = bytes(msg.pack(encs[i]))
            encs[i].seq = (encs[i].seq + 1) % 256
            out.extend((t, d) for d in dec.feed(data, datagram=True))
        truth[sw.boot_ms()] = torch.cat([sw.pos, sw.landmarks]).numpy().copy()
    return out, truth, sw


def run(gw: Any, msgs: list[tuple[float, Any]]) -> list[Any]:
    cycles = []
    for t, msg in msgs:
        cycles.extend(gw.handle(msg, t))
    return cycles


def honest_rows(cycle: Any, liars: tuple[int, ...]) -> list[int]:
    return [i for i, s in enumerate(cycle.sysids) if s not in liars]


def truth_at(truth: dict[int, np.ndarray], tb: int) -> np.ndarray:
    keys = np.fromiter(truth, dtype=np.int64)
    return truth[int(keys[np.abs(keys - tb).argmin()])]


def record_tlog(path: Any, n: int = 4, liars: tuple[int, ...] = (3,), ticks: int = 40) -> Any:
    """A .tlog of the SITL swarm's real bytes (socket-free; 2 landmarks, the liars' bias N(5, 1)), time-stamped as the
    links would. Returns ``path``."""
    from bridge.tlog import TlogWriter
    from sim.attacks import AttackConfig, BiasAttack

    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=((6.0, 1.0, -2.5), (-5.0, 4.0, -2.5)), byzantine=liars,
                     attack=AttackConfig(BiasAttack(5.0, 1.0), malicious=tuple(s - 1 for s in liars)))
    sw = Swarm(cfg)
    encs = [encoder(i + 1) for i in range(n)]
    t0 = 1_700_000_000_000_000
    with TlogWriter(path) as w:
        for k in range(2 * ticks):
            t = k * 0.05 + 1e-9
            for i, msg in sw.tick(t):
                w.write(t0 + int(t * 1e6), bytes(msg.pack(encs[i])))
                encs[i].seq = (encs[i].seq + 1) % 256
    return path


class LockStep:
    """Gateway + controllers and the SITL swarm in one loop on simulated time (real MAVLink bytes both ways).

    ``step(dt)`` advances the swarm, delivers its telemetry to the gateway and controllers (unless cut off),
    ticks the controllers and delivers what they send to the addressed vehicles. ``silent`` cuts every
    vehicle's telemetry off; ``mute`` holds sysids whose position messages are dropped (stale telemetry).
    """

    def __init__(self, cfg: SitlConfig, gateway: Any, controllers: list[Any]) -> None:
        self.sw = Swarm(cfg)
        self.gw = gateway
        self.ctls = controllers
        self.encs = [encoder(i + 1) for i in range(cfg.n_vehicles)]
        self.gcs = encoder(255, 190)
        self.dec = Decoder()
        self.vdec = Decoder(own_sysid=0)
        self.t = 0.0
        self.silent = False
        self.mute: set[int] = set()
        self.drop_types: set[str] = set()
        """Message types from the vehicles that never reach the gateway (e.g. lost COMMAND_ACKs)."""
        self.sent: list[tuple[float, int, Any]] = []
        """(t, target sysid, msg) of everything the controllers sent."""
        self.cycles: list[Any] = []

    def _to_gateway(self, i: int, msg: Any) -> None:
        sysid = i + 1
        if self.silent:
            return
        if sysid in self.mute and msg.get_msgId() in (GPI, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            return
        if msg.get_type() in self.drop_types:
            return
        data = bytes(msg.pack(self.encs[i]))
        self.encs[i].seq = (self.encs[i].seq + 1) % 256
        for d in self.dec.feed(data, datagram=True):
            self.cycles.extend(self.gw.handle(d, self.t))
            for c in self.ctls:
                self._send(c.handle(d, self.t))

    def _send(self, out: list[tuple[int, Any]] | None) -> None:
        for sysid, msg in out or ():
            self.sent.append((self.t, sysid, msg))
            data = bytes(msg.pack(self.gcs))
            self.gcs.seq = (self.gcs.seq + 1) % 256
            targets = range(self.sw.n) if not sysid else [sysid - 1]
            for d in self.vdec.feed(data, datagram=True):
                for i in targets:
                    if 0 <= i < self.sw.n:
                        for r in self.sw.handle(i, d, self.t):
                            self._to_gateway(i, r)

    def step(self, dt: float = 0.025) -> None:
        self.t = round(self.t + dt, 9)
        for i, msg in self.sw.tick(self.t):
            self._to_gateway(i, msg)
        for c in self.ctls:
            self._send(c.tick(self.t))

    def run_until(self, t_end: float, dt: float = 0.025, until: Callable[[], bool] | None = None) -> bool:
        while self.t < t_end - 1e-9:
            self.step(dt)
            if until is not None and until():
                return True
        return until() if until is not None else True

    def setpoints(self, sysid: int, t0: float = -math.inf, t1: float = math.inf) -> list[tuple[float, Any]]:
        """(t, SET_POSITION_TARGET_LOCAL_NED) sent to ``sysid`` in [t0, t1)."""
        return [(t, msg) for t, s, msg in self.sent if s == sysid and t0 <= t < t1 and msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
