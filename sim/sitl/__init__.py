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
- :func:`dialect.load` — the pymavlink module with ``SWARM_PEER_REPORT`` (``export``, ``run_tool``
  for standard tools);
- :class:`Realism` — real-autopilot quirks (``--realism``); :class:`LinkFault` — per-vehicle link
  faults (``--link-fault``);
- modules: ``vehicle`` (state machines), ``dynamics`` (the physics step), ``mission_protocol``,
  ``params``, ``streams``, ``flavours`` (modes, denial wording), ``linkfault``, ``realism``, ``net``.
"""

from __future__ import annotations

import importlib
from typing import Any

# Lazy: ``import sim.sitl.cli`` (done by ``swarmguard --help``) must not load the
# 3 MB generated dialect module or torch-heavy code.
_EXPORTS = {
    "LinkFault": "sim.sitl.linkfault",
    "MissionError": "sim.sitl.missions",
    "Realism": "sim.sitl.realism",
    "parse_link_fault": "sim.sitl.linkfault",
    "parse_realism": "sim.sitl.realism",
    "SitlConfig": "sim.sitl.config",
    "SitlMission": "sim.sitl.missions",
    "SitlServer": "sim.sitl.net",
    "SitlThread": "sim.sitl.net",
    "Swarm": "sim.sitl.vehicle",
    "Vehicle": "sim.sitl.vehicle",
    "config_from_dict": "sim.sitl.config",
    "load_mission": "sim.sitl.missions",
    "serve": "sim.sitl.net",
}

__all__ = sorted([*_EXPORTS, "dialect"])


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in ("dialect", "config", "missions", "net", "vehicle", "geo", "cli", "dynamics", "flavours", "linkfault", "mission_protocol",
                "params", "realism", "streams"):
        return importlib.import_module(f"sim.sitl.{name}")
    raise AttributeError(f"module 'sim.sitl' has no attribute {name!r}")
