"""The SITL loopback MAVLink vehicle simulator (``swarmguard sitl``).

A swarm of simulated multirotors in one process, speaking real MAVLink 2 over
loopback sockets like PX4 (UDP 14540+i) or ArduPilot (TCP 5760+10 i) SITL,
stepped together with the batched physics of :mod:`sim.physics`. See
``docs/sitl.md``.

- :class:`SitlConfig` — every setting (frozen, validated);
- :class:`Swarm` / :class:`Vehicle` — the socket-free state machines
  (``swarm.handle(i, msg, now)``, ``swarm.tick(now)``);
- :class:`SitlServer` (asyncio), :class:`SitlThread` (background thread),
  :func:`serve` (blocking, Ctrl-C/SIGTERM) — the network edge;
- :func:`load_mission` — landmarks from ``.plan`` / ``.waypoints`` / ``.toml``;
- :func:`dialect.load` — the pymavlink module with ``SWARM_PEER_REPORT``.
"""

from sim.sitl import dialect
from sim.sitl.config import SitlConfig, config_from_dict
from sim.sitl.missions import MissionError, SitlMission, load_mission
from sim.sitl.net import SitlServer, SitlThread, serve
from sim.sitl.vehicle import Swarm, Vehicle

__all__ = [
    "MissionError",
    "SitlConfig",
    "SitlMission",
    "SitlServer",
    "SitlThread",
    "Swarm",
    "Vehicle",
    "config_from_dict",
    "dialect",
    "load_mission",
    "serve",
]
