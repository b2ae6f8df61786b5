"""Landmarks/targets for the SITL world from mission files.

Formats (chosen by suffix):

- ``.plan`` — QGroundControl's JSON plan (``fileType: "Plan"``). Every
  ``SimpleItem`` of ``mission.items`` that is a position command
  (NAV_WAYPOINT 16, NAV_LOITER_UNLIM 17, NAV_LOITER_TURNS 18,
  NAV_LOITER_TIME 19, NAV_LOITER_TO_ALT 31) becomes a landmark at
  ``params[4:7]`` = (lat, lon, alt); ``mission.plannedHomePosition`` (lat, lon,
  alt AMSL) becomes home. Takeoff/land/RTL and other non-position commands
  are skipped; ``ComplexItem`` s (surveys...) are an error. ``rallyPoints.points``
  are landmarks too.
- ``.waypoints`` — the ``QGC WPL 110`` text format (MAVProxy/Mission Planner):
  tab-separated ``index current frame command p1 p2 p3 p4 lat lon alt
  autocontinue``; line with index 0 is home (ArduPilot convention), the other
  position commands become landmarks.
- ``.toml`` — the project's own scenario files, loaded with ``sim.mission``;
  their landmark positions (scenario units, x = east, y = north) are scaled by
  ``world_scale_m`` (landmarks at ``landmark_alt_m`` above home); the file's
  ``n_agents`` and ``[attack]`` are passed on (the CLI uses them unless
  ``--vehicles`` / ``--byzantine`` are given). A file without
  ``[world].landmarks`` gets the scenario's own landmarks as its batched env
  draws them at ``reset(seed)`` (cooperative navigation: uniform in
  [-1, 1]^2), ``seed`` = the ``seed`` argument, else the file's, else 0.

Every landmark must lie within ``max_distance_m`` (default 5 km) of home: a
waypoint at lat/lon 0,0 or a wrong home is an error naming the item/line.

Latitude/longitude are degrees in both formats, whatever the frame. Altitude frames: 0 (GLOBAL, AMSL), 3 (GLOBAL_RELATIVE_ALT) and 10
(GLOBAL_TERRAIN_ALT, flat terrain = relative), plus their ``_INT`` variants
5, 6, 11; frame 1 (LOCAL_NED, x north, y east, z down, from home). Any other
frame, a non-finite or out-of-range coordinate, a missing field or a
malformed line raises :class:`MissionError` naming the file and the place.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.sitl.geo import geodetic_to_ned

__all__ = ["MissionError", "SitlMission", "load_mission", "parse_plan", "parse_waypoints"]

POSITION_COMMANDS = {16: "NAV_WAYPOINT", 17: "NAV_LOITER_UNLIM", 18: "NAV_LOITER_TURNS", 19: "NAV_LOITER_TIME", 31: "NAV_LOITER_TO_ALT"}
"""MAV_CMD ids whose (lat, lon, alt) become landmarks."""
_AMSL_FRAMES = {0, 5}
_REL_FRAMES = {3, 6, 10, 11}
_LOCAL_FRAMES = {1}


DEFAULT_MAX_DISTANCE_M = 5000.0
"""Landmarks farther than this from home are an error (a typo'd coordinate, lat/lon 0,0...)."""


class MissionError(ValueError):
    """A mission file that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class SitlMission:
    """What the SITL takes from a mission file."""

    source: str
    """Path of the file it came from."""
    home: tuple[float, float, float] | None
    """(lat_deg, lon_deg, alt_amsl_m) of home, if the file has one."""
    landmarks_ned_m: tuple[tuple[float, float, float], ...]
    """Landmarks relative to home, NED metres."""
    n_agents: int | None = None
    """Number of vehicles the file asks for (``.toml`` scenarios), if any."""
    attack: Any = None
    """The file's ``sim.attacks.AttackConfig`` (``.toml`` scenarios), if any: liar indices i are sysids i + 1."""


def _num(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MissionError(f"{where}: expected a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise MissionError(f"{where}: must be finite, got {v!r}")
    return f


def _latlon(where: str, lat: float, lon: float) -> None:
    if not -90.0 <= lat <= 90.0:
        raise MissionError(f"{where}: latitude {lat} out of [-90, 90]")
    if not -180.0 <= lon <= 180.0:
        raise MissionError(f"{where}: longitude {lon} out of [-180, 180]")


def _near(where: str, ned: tuple[float, float, float], max_distance_m: float) -> tuple[float, float, float]:
    d = math.hypot(*ned)
    if not d <= max_distance_m:
        raise MissionError(f"{where}: landmark {d / 1000.0:.1f} km from home (limit {max_distance_m:g} m): wrong coordinates (lat/lon 0,0?) or wrong home")
    return ned


def _to_ned(where: str, frame: int, x: float, y: float, z: float, home: tuple[float, float, float], max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> tuple[float, float, float]:
    if frame in _LOCAL_FRAMES:
        return _near(where, (x, y, z), max_distance_m)
    if frame in _AMSL_FRAMES or frame in _REL_FRAMES:
        _latlon(where, x, y)
        alt_amsl = z if frame in _AMSL_FRAMES else home[2] + z
        return _near(where, geodetic_to_ned(x, y, alt_amsl, *home), max_distance_m)
    raise MissionError(f"{where}: unsupported frame {frame} (use 0/5 AMSL, 3/6 relative, 10/11 terrain, 1 local NED)")


def parse_plan(text: str, source: str = "<plan>", default_home: tuple[float, float, float] | None = None, max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> SitlMission:
    """Parse a QGC ``.plan`` (JSON) document."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionError(f"{source}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise MissionError(f"{source}: not a QGC plan (fileType must be \"Plan\")")
    mission = doc.get("mission")
    if not isinstance(mission, dict):
        raise MissionError(f"{source}: missing 'mission' object")
    home: tuple[float, float, float] | None = None
    hp = mission.get("plannedHomePosition")
    if hp is not None:
        if not isinstance(hp, list) or len(hp) != 3:
            raise MissionError(f"{source}: mission.plannedHomePosition must be [lat, lon, alt]")
        home = tuple(_num(f"{source}: mission.plannedHomePosition[{k}]", v) for k, v in enumerate(hp))  # type: ignore[assignment]
        _latlon(f"{source}: mission.plannedHomePosition", home[0], home[1])  # type: ignore[index]
    ref = home or default_home
    items = mission.get("items")
    if not isinstance(items, list):
        raise MissionError(f"{source}: mission.items must be a list")
    landmarks = []
    for k, it in enumerate(items):
        where = f"{source}: mission.items[{k}]"
        if not isinstance(it, dict):
            raise MissionError(f"{where}: must be an object")
        typ = it.get("type")
        if typ == "ComplexItem":
            raise MissionError(f"{where}: complex item ({it.get('complexItemType', '?')}) is not supported; use simple waypoints")
        if typ != "SimpleItem":
            raise MissionError(f"{where}: unknown item type {typ!r}")
        cmd = it.get("command")
        if isinstance(cmd, bool) or not isinstance(cmd, int):
            raise MissionError(f"{where}.command: expected an integer MAV_CMD, got {cmd!r}")
        if cmd not in POSITION_COMMANDS:
            continue
        params = it.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionError(f"{where}.params: expected 7 numbers")
        frame = it.get("frame")
        if isinstance(frame, bool) or not isinstance(frame, int):
            raise MissionError(f"{where}.frame: expected an integer MAV_FRAME, got {frame!r}")
        x, y, z = (_num(f"{where}.params[{j}]", params[j]) for j in (4, 5, 6))
        if ref is None and frame not in _LOCAL_FRAMES:
            raise MissionError(f"{source}: global waypoints need mission.plannedHomePosition")
        landmarks.append(_to_ned(where, frame, x, y, z, ref or (0.0, 0.0, 0.0), max_distance_m))
    rally = doc.get("rallyPoints")
    if isinstance(rally, dict):
        pts = rally.get("points", [])
        if not isinstance(pts, list):
            raise MissionError(f"{source}: rallyPoints.points must be a list")
        for k, p in enumerate(pts):
            where = f"{source}: rallyPoints.points[{k}]"
            if not isinstance(p, list) or len(p) != 3:
                raise MissionError(f"{where}: expected [lat, lon, alt]")
            if ref is None:
                raise MissionError(f"{source}: rally points need mission.plannedHomePosition")
            lat, lon, alt = (_num(where, v) for v in p)
            landmarks.append(_to_ned(where, 3, lat, lon, alt, ref, max_distance_m))
    return SitlMission(source, home, tuple(landmarks))


def parse_waypoints(text: str, source: str = "<waypoints>", default_home: tuple[float, float, float] | None = None, max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> SitlMission:
    """Parse a ``QGC WPL 110`` ``.waypoints`` document."""
    lines = text.splitlines()
    if not lines or not lines[0].strip().startswith("QGC WPL"):
        raise MissionError(f"{source}:1: missing 'QGC WPL 110' header")
    ver = lines[0].split()
    if len(ver) != 3 or ver[2] != "110":
        raise MissionError(f"{source}:1: unsupported header {lines[0].strip()!r} (expected 'QGC WPL 110')")
    rows = []
    for ln, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        f = line.split("\t") if "\t" in line else line.split()
        if len(f) != 12:
            raise MissionError(f"{source}:{ln}: expected 12 fields, got {len(f)}")
        try:
            idx, cur, frame, cmd = (int(v) for v in f[:4])
            vals = [float(v) for v in f[4:11]]
            int(f[11])
        except ValueError:
            raise MissionError(f"{source}:{ln}: malformed number in {line.strip()!r}") from None
        if not all(math.isfinite(v) for v in vals[4:7]):
            raise MissionError(f"{source}:{ln}: non-finite coordinate")
        rows.append((ln, idx, frame, cmd, vals))
    home: tuple[float, float, float] | None = None
    body = rows
    if rows and rows[0][1] == 0:
        ln, _, frame, _, vals = rows[0]
        if frame not in _AMSL_FRAMES:
            raise MissionError(f"{source}:{ln}: home (index 0) must be in frame 0 (AMSL), got {frame}")
        _latlon(f"{source}:{ln}", vals[4], vals[5])
        home = (vals[4], vals[5], vals[6])
        body = rows[1:]
    ref = home or default_home
    landmarks = []
    for ln, _, frame, cmd, vals in body:
        if cmd not in POSITION_COMMANDS:
            continue
        if ref is None and frame not in _LOCAL_FRAMES:
            raise MissionError(f"{source}:{ln}: global waypoints need a home line (index 0)")
        landmarks.append(_to_ned(f"{source}:{ln}", frame, vals[4], vals[5], vals[6], ref or (0.0, 0.0, 0.0), max_distance_m))
    return SitlMission(source, home, tuple(landmarks))


def _load_toml(path: Path, world_scale_m: float, landmark_alt_m: float, seed: int | None = None, max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> SitlMission:
    try:
        from sim import mission as sim_mission  # the project's scenario files (simulation core)
    except ImportError as exc:
        raise MissionError(f"{path}: .toml scenario files need sim.mission ({exc})") from None
    try:
        sc = sim_mission.load_mission(path)  # type: ignore[attr-defined]
    except (ValueError, OSError) as exc:
        raise MissionError(f"{path}: {exc}") from None
    return _from_scenario(sc, str(path), world_scale_m, landmark_alt_m, seed, max_distance_m)


def _drawn_landmarks(sc: Any, source: str, seed: int | None) -> list:
    """The scenario's landmarks as its batched env draws them at ``reset(seed)`` (scenario units)."""
    if seed is None:
        seed = sc.seed if isinstance(getattr(sc, "seed", None), int) else 0
    try:
        env = sc.make_env(n_envs=1)
        env.reset(seed=seed)
        return env.landmark_pos[0].tolist()
    except (ValueError, TypeError, AttributeError, RuntimeError) as exc:
        raise MissionError(f"{source}: no [world].landmarks and the scenario's own could not be drawn ({exc})") from None


def _from_scenario(sc: Any, source: str, world_scale_m: float, landmark_alt_m: float, seed: int | None = None, max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> SitlMission:
    """Landmarks from a ``sim.mission`` scenario object (``landmarks``: (x, y) scenario units; drawn with ``seed`` if absent)."""
    lms = getattr(sc, "landmarks", None)
    if lms is None:
        lms = getattr(sc, "landmark_positions", None)
    if lms is None and hasattr(sc, "make_env"):
        lms = _drawn_landmarks(sc, source, seed)
    pts = []
    for k, p in enumerate(lms or ()):
        try:
            x, y = float(p[0]), float(p[1])
        except (TypeError, ValueError, IndexError):
            raise MissionError(f"{source}: landmark {k} is not an (x, y) point") from None
        pts.append(_near(f"{source}: landmark {k}", (y * world_scale_m, x * world_scale_m, -landmark_alt_m), max_distance_m))
    n = getattr(sc, "n_agents", None)
    return SitlMission(source, None, tuple(pts), n if isinstance(n, int) else None, getattr(sc, "attack", None))


def scenario_landmarks(n_agents: int, *, world_scale_m: float = 10.0, landmark_alt_m: float = 2.5, seed: int = 0,
                       max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> tuple[tuple[float, float, float], ...]:
    """Cooperative navigation's ``n_agents`` landmarks as its batched env draws them at ``reset(seed)`` (the same
    draw as a ``.toml`` scenario without ``[world].landmarks``), NED metres: what ``swarmguard sitl`` flies to
    without ``--mission``."""
    import sim

    env = sim.make_env("cooperative_navigation", n_envs=1, n_agents=n_agents)
    env.reset(seed=seed)
    return tuple(_near(f"landmark {k}", (y * world_scale_m, x * world_scale_m, -landmark_alt_m), max_distance_m)
                 for k, (x, y) in enumerate(env.landmark_pos[0].tolist()))


def load_mission(path: str | Path, *, default_home: tuple[float, float, float] | None = None, world_scale_m: float = 10.0, landmark_alt_m: float = 2.5,
                 seed: int | None = None, max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> SitlMission:
    """Load a ``.plan``, ``.waypoints`` or ``.toml`` mission file (see the module docstring).

    ``seed``: draws a ``.toml`` scenario's landmarks when the file has none; ``max_distance_m``: landmarks
    farther than this from home are a :class:`MissionError`."""
    if isinstance(max_distance_m, bool) or not isinstance(max_distance_m, (int, float)) or not max_distance_m > 0:
        raise MissionError(f"{path}: max_distance_m must be > 0, got {max_distance_m!r}")
    p = Path(path)
    if not p.is_file():
        raise MissionError(f"{p}: no such mission file")
    suffix = p.suffix.lower()
    if suffix == ".toml":
        return _load_toml(p, world_scale_m, landmark_alt_m, seed, max_distance_m)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionError(f"{p}: cannot read ({exc})") from None
    if suffix == ".plan":
        return parse_plan(text, str(p), default_home, max_distance_m)
    if suffix == ".waypoints":
        return parse_waypoints(text, str(p), default_home, max_distance_m)
    raise MissionError(f"{p}: unknown mission format {suffix!r} (use .plan, .waypoints or .toml)")
