"""Typed configuration of the SITL vehicle simulator.

Frames and units: the swarm frame is local NED (north, east, down) in metres
with its origin at the home position (``home_*``); every vehicle's own
``LOCAL_POSITION_NED`` frame has its origin at that vehicle's spawn point (as
in PX4/ArduPilot multi-vehicle SITL, where each EKF origin is its own home).
Scenario files (``.toml``) and attack parameters are in scenario units
(mpe2's world: x = east, y = north), scaled by ``world_scale_m``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from sim.checks import check_number
from sim.sitl.linkfault import LinkFault, check_faults, link_fault_from_dict
from sim.sitl.realism import Realism, realism_from_dict

__all__ = ["AUTOPILOTS", "SitlConfig", "config_from_dict"]

AUTOPILOTS = ("px4", "ardupilot")
"""Supported autopilot flavours."""

_PORT_MAX = 65535


def _finite(name: str, value: Any, **bounds: Any) -> None:
    check_number(f"SitlConfig.{name}", value, **bounds)


def _int(name: str, value: Any, *, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"SitlConfig.{name} must be an integer in [{low}, {high}], got {value!r}")


@dataclass(frozen=True)
class SitlConfig:
    """Everything the loopback SITL swarm needs. Unknown keys / bad values raise ``ValueError`` naming the field."""

    n_vehicles: int = 3
    """Number of vehicles; sysid 1..n_vehicles, compid 1."""
    autopilot: Literal["px4", "ardupilot"] = "px4"
    """Flavour: ``px4`` (UDP, custom modes as PX4, offboard) or ``ardupilot`` (TCP server, ArduCopter modes, GUIDED)."""
    speedup: float = 1.0
    """Simulated seconds per wall-clock second (like PX4_SIM_SPEED_FACTOR / ArduPilot --speedup)."""
    host: str = "127.0.0.1"
    """Address every endpoint binds to / sends to. Loopback by default."""
    udp_remote_base: int = 14540
    """PX4: vehicle i (0-based) sends to ``host:udp_remote_base + i * udp_remote_stride`` until a peer talks to it."""
    udp_remote_stride: int = 1
    """PX4: port step between vehicles' remote ports (0 = all vehicles send to one port, e.g. a GCS on 14550)."""
    udp_local_base: int = 14580
    """PX4: vehicle i binds ``host:udp_local_base + i`` (PX4 SITL's own port); 0 = ephemeral ports."""
    udp_gcs_local_base: int | None = None
    """PX4: a second MAVLink link per vehicle, as PX4 SITL's GCS link (vehicle i binds ``host:udp_gcs_local_base + i``,
    PX4: 18570, and sends to ``host:udp_gcs_remote_port``); None = off, 0 = ephemeral ports. A companion computer
    (``swarmguard companion``) reads the vehicles' telemetry there while ``fly`` holds the offboard link."""
    udp_gcs_remote_port: int = 14550
    """PX4: where every vehicle's GCS link sends (PX4 SITL: 14550, all instances to one port) until a peer talks to it."""
    tcp_base: int = 5760
    """ArduPilot: vehicle i listens on TCP ``host:tcp_base + tcp_stride * i``; 0 = ephemeral ports."""
    tcp_stride: int = 10
    """ArduPilot: port step between vehicles (ArduPilot SITL: 10)."""
    tick_rate_hz: float = 50.0
    """Wall-clock rate of the simulator's loop (physics, telemetry scheduling)."""
    physics_dt_s: float = 0.02
    """Physics step in simulated seconds; each tick runs as many steps as simulated time advanced."""
    telemetry_rate_hz: float | None = 20.0
    """Default rate of GLOBAL_POSITION_INT, LOCAL_POSITION_NED and ATTITUDE; None = the flavour's own
    (PX4 50 / 30 / 100 Hz, at most one per tick). SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM override per vehicle."""
    status_rate_hz: float | None = None
    """Default rate of SYS_STATUS and EXTENDED_SYS_STATE; None = the flavour's (PX4 5 Hz, ArduPilot 4 Hz)."""
    heartbeat_rate_hz: float = 1.0
    """HEARTBEAT rate."""
    home_rate_hz: float = 0.5
    """HOME_POSITION rate (it is also sent on request and on arming)."""
    peer_report_rate_hz: float = 10.0
    """Rate of SWARM_PEER_REPORT cycles (each vehicle reports every vehicle and landmark it senses)."""
    peer_noise_std_m: float = 0.0
    """Std-dev of the Gaussian noise on each sensed relative position, metres, per axis."""
    sensing_range_m: float = math.inf
    """Entities farther than this from a vehicle are not in its reports."""
    home_lat_deg: float = 47.397742
    """Home latitude (PX4 SITL's default, Zurich); a mission file's home overrides it."""
    home_lon_deg: float = 8.545594
    """Home longitude."""
    home_alt_m: float = 488.0
    """Home altitude AMSL, metres."""
    spawn_spacing_m: float = 3.0
    """Vehicles spawn on the ground on a square grid around home with this spacing."""
    world_scale_m: float = 10.0
    """Metres per scenario unit (``.toml`` scenario positions and attack parameters)."""
    takeoff_alt_m: float = 2.5
    """Default takeoff altitude above home (PX4 MIS_TAKEOFF_ALT; ArduPilot uses param7)."""
    max_speed_m_s: float = 12.0
    """Speed limit (integrate's max_speed)."""
    max_accel_m_s2: float = 8.0
    """Limit of the velocity controller's acceleration."""
    multirotor: Any = None
    """A ``sim.physics.MultirotorConfig``: armed vehicles' horizontal motion is ``sim.physics.velocity_loop`` with it (the
    batched sim's multirotor dynamics; e.g. the flown checkpoint's ``Policy.multirotor``); None = the dead-beat loop
    limited to ``max_accel_m_s2``."""
    position_gain_1_s: float = 1.0
    """Position controller gain: commanded velocity = gain * position error (+ feed-forward)."""
    land_speed_m_s: float | None = None
    """Final descent speed of a landing (PX4 MPC_LAND_SPEED 0.7, ArduCopter LAND_SPEED 0.5 m/s); None = the flavour's."""
    vehicle_radius_m: float = 0.3
    """Collision radius of each vehicle (contact_forces' size)."""
    damping: float = 0.25
    """mpe2 damping per 0.1 s; rescaled to physics_dt_s so the decay per second is mpe2's."""
    mass_kg: float = 1.0
    """Vehicle mass."""
    contact_force: float = 100.0
    """Soft-contact stiffness (mpe2's)."""
    contact_margin_m: float = 1e-3
    """Soft-contact softplus width (mpe2's)."""
    offboard_timeout_s: float | None = None
    """No setpoint for this long (simulated s) -> hold. None = flavour default (PX4 COM_OF_LOSS_T 1 s, ArduPilot GUID_TIMEOUT 3 s)."""
    byzantine: tuple[int, ...] = ()
    """Sysids of the vehicles that falsify their peer reports."""
    attack: Any = None
    """``sim.attacks`` AttackConfig or attack model for the Byzantine vehicles (None with byzantine set = BiasAttack default)."""
    seed: int = 0
    """Seed of the simulator's own torch.Generator (sensor noise, attacks)."""
    landmarks_ned_m: tuple[tuple[float, float, float], ...] = ()
    """Landmark/target positions in the swarm frame (NED metres from home); usually from a mission file."""
    spawn_ned_m: tuple[tuple[float, float, float], ...] | None = None
    """Explicit spawn points (one per vehicle, NED metres from home); None = grid."""
    truth_log: str | None = None
    """Path of the JSON-lines truth log (true positions, who lies, what they sent); None = off."""
    max_distance_m: float = 5000.0
    """Setpoint targets farther than this from home (3-D, metres) are dropped and counted (``rx_bad_setpoint``)."""
    udp_relearn_remote: bool = False
    """PX4: False = latch onto the first peer that sends a valid packet (as PX4's mavlink module does);
    True = re-target to every new valid sender."""
    params: Mapping[str, float] = dataclasses.field(default_factory=dict)
    """Initial values of autopilot parameters (``sim.sitl.params``: e.g. ``{"RTL_RETURN_ALT": 15}``); every vehicle."""
    realism: Realism = Realism()
    """Real-autopilot quirks to reproduce (``sim.sitl.realism``; all off by default)."""
    link_faults: tuple[LinkFault, ...] = ()
    """Link faults (``sim.sitl.linkfault``): loss, latency, jitter, duplication, reordering, outages, per vehicle."""

    def __post_init__(self) -> None:
        _int("n_vehicles", self.n_vehicles, low=1, high=250)
        if self.autopilot not in AUTOPILOTS:
            raise ValueError(f"SitlConfig.autopilot must be one of {AUTOPILOTS}, got {self.autopilot!r}")
        _finite("speedup", self.speedup, low=0.0, low_open=True, high=1000.0)
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"SitlConfig.host must be a non-empty address string, got {self.host!r}")
        n = self.n_vehicles
        _int("udp_remote_base", self.udp_remote_base, low=1, high=_PORT_MAX)
        _int("udp_remote_stride", self.udp_remote_stride, low=0, high=1000)
        if self.udp_remote_base + self.udp_remote_stride * (n - 1) > _PORT_MAX:
            raise ValueError("SitlConfig.udp_remote_base: the last vehicle's port exceeds 65535")
        _int("udp_local_base", self.udp_local_base, low=0, high=_PORT_MAX)
        if self.udp_local_base and self.udp_local_base + n - 1 > _PORT_MAX:
            raise ValueError("SitlConfig.udp_local_base: the last vehicle's port exceeds 65535")
        if self.udp_gcs_local_base is not None:
            _int("udp_gcs_local_base", self.udp_gcs_local_base, low=0, high=_PORT_MAX)
            if self.udp_gcs_local_base and self.udp_gcs_local_base + n - 1 > _PORT_MAX:
                raise ValueError("SitlConfig.udp_gcs_local_base: the last vehicle's port exceeds 65535")
        _int("udp_gcs_remote_port", self.udp_gcs_remote_port, low=1, high=_PORT_MAX)
        _int("tcp_base", self.tcp_base, low=0, high=_PORT_MAX)
        _int("tcp_stride", self.tcp_stride, low=1, high=1000)
        if self.tcp_base and self.tcp_base + self.tcp_stride * (n - 1) > _PORT_MAX:
            raise ValueError("SitlConfig.tcp_base: the last vehicle's port exceeds 65535")
        _finite("tick_rate_hz", self.tick_rate_hz, low=1.0, high=1000.0)
        _finite("physics_dt_s", self.physics_dt_s, low=1e-4, high=0.1)
        for name in ("telemetry_rate_hz", "status_rate_hz", "heartbeat_rate_hz", "home_rate_hz", "peer_report_rate_hz"):
            if getattr(self, name) is not None or name not in ("telemetry_rate_hz", "status_rate_hz"):
                _finite(name, getattr(self, name), low=0.0, high=1000.0)
        _finite("peer_noise_std_m", self.peer_noise_std_m, low=0.0)
        if not isinstance(self.sensing_range_m, (int, float)) or isinstance(self.sensing_range_m, bool) or not self.sensing_range_m > 0:
            raise ValueError(f"SitlConfig.sensing_range_m must be > 0 (inf allowed), got {self.sensing_range_m!r}")
        _finite("home_lat_deg", self.home_lat_deg, low=-89.0, high=89.0)
        _finite("home_lon_deg", self.home_lon_deg, low=-180.0, high=180.0)
        _finite("home_alt_m", self.home_alt_m, low=-1000.0, high=20000.0)
        _finite("spawn_spacing_m", self.spawn_spacing_m, low=0.0)
        _finite("world_scale_m", self.world_scale_m, low=0.0, low_open=True)
        _finite("takeoff_alt_m", self.takeoff_alt_m, low=0.1, high=1000.0)
        for name in ("max_speed_m_s", "max_accel_m_s2", "position_gain_1_s", "vehicle_radius_m", "mass_kg", "contact_margin_m"):
            _finite(name, getattr(self, name), low=0.0, low_open=True)
        if self.multirotor is not None:
            from sim.physics import MultirotorConfig

            if not isinstance(self.multirotor, MultirotorConfig):
                raise ValueError(f"SitlConfig.multirotor must be a sim.physics.MultirotorConfig or None, got {type(self.multirotor).__name__}")
        if self.land_speed_m_s is not None:
            _finite("land_speed_m_s", self.land_speed_m_s, low=0.05, high=20.0)
        _finite("damping", self.damping, low=0.0, high=0.999)
        _finite("contact_force", self.contact_force, low=0.0)
        if self.offboard_timeout_s is not None:
            _finite("offboard_timeout_s", self.offboard_timeout_s, low=0.0, low_open=True)
        byz = tuple(self.byzantine)
        for s in byz:
            if isinstance(s, bool) or not isinstance(s, int) or not 1 <= s <= n:
                raise ValueError(f"SitlConfig.byzantine: sysid {s!r} is not a vehicle (1..{n})")
        if len(set(byz)) != len(byz):
            raise ValueError(f"SitlConfig.byzantine has duplicate sysids: {byz!r}")
        object.__setattr__(self, "byzantine", byz)
        if self.attack is not None:
            from sim import attacks

            ok = isinstance(self.attack, (attacks.AttackConfig, *attacks.ATTACK_MODELS.values()))
            if not ok:
                raise ValueError(f"SitlConfig.attack must be a sim.attacks AttackConfig or attack model, got {type(self.attack).__name__}")
        _int("seed", self.seed, low=0, high=2**63 - 1)
        object.__setattr__(self, "landmarks_ned_m", _points("landmarks_ned_m", self.landmarks_ned_m))
        if self.spawn_ned_m is not None:
            sp = _points("spawn_ned_m", self.spawn_ned_m)
            if len(sp) != n:
                raise ValueError(f"SitlConfig.spawn_ned_m has {len(sp)} points for {n} vehicles")
            object.__setattr__(self, "spawn_ned_m", sp)
        _finite("max_distance_m", self.max_distance_m, low=0.0, low_open=True)
        if not isinstance(self.udp_relearn_remote, bool):
            raise ValueError(f"SitlConfig.udp_relearn_remote must be a bool, got {self.udp_relearn_remote!r}")
        if self.truth_log is not None and not isinstance(self.truth_log, str):
            object.__setattr__(self, "truth_log", str(self.truth_log))
        if not isinstance(self.realism, Realism):
            raise ValueError(f"SitlConfig.realism must be a sim.sitl.realism.Realism, got {type(self.realism).__name__}")
        faults = tuple(self.link_faults)
        if not all(isinstance(f, LinkFault) for f in faults):
            raise ValueError("SitlConfig.link_faults must hold sim.sitl.linkfault.LinkFault specs")
        check_faults(faults, n)
        object.__setattr__(self, "link_faults", faults)
        self._check_params()

    def _check_params(self) -> None:
        from sim.sitl.params import ParamTable

        if not isinstance(self.params, Mapping):
            raise ValueError(f"SitlConfig.params must be a mapping of parameter name -> value, got {self.params!r}")
        table = ParamTable(self.autopilot == "px4")
        for k, v in self.params.items():
            if k not in table:
                raise ValueError(f"SitlConfig.params: {k!r} is not a {self.autopilot} parameter of the SITL (known: {', '.join(table.names)})")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"SitlConfig.params[{k!r}] must be a finite number, got {v!r}")
            if table.specs[k].read_only:
                raise ValueError(f"SitlConfig.params[{k!r}]: read-only (set by the SITL)")
            why = table.set(k, float(v))
            if why is not None:
                raise ValueError(f"SitlConfig.params[{k!r}]: {why}")
        object.__setattr__(self, "params", dict(self.params))

    @property
    def offboard_timeout(self) -> float:
        """Effective offboard-loss timeout in simulated seconds."""
        if self.offboard_timeout_s is not None:
            return float(self.offboard_timeout_s)
        return 1.0 if self.autopilot == "px4" else 3.0

    def udp_remote_port(self, i: int) -> int:
        """PX4 remote port of vehicle index i (0-based)."""
        return self.udp_remote_base + self.udp_remote_stride * i

    def udp_local_port(self, i: int) -> int:
        """PX4 local (bound) port of vehicle index i; 0 = ephemeral."""
        return self.udp_local_base + i if self.udp_local_base else 0

    def udp_gcs_local_port(self, i: int) -> int | None:
        """PX4 GCS-link (bound) port of vehicle index i; 0 = ephemeral; None = no GCS link."""
        b = self.udp_gcs_local_base
        return None if b is None else (b + i if b else 0)

    def tcp_port(self, i: int) -> int:
        """ArduPilot TCP port of vehicle index i; 0 = ephemeral."""
        return self.tcp_base + self.tcp_stride * i if self.tcp_base else 0


def _points(name: str, pts: Any) -> tuple[tuple[float, float, float], ...]:
    out = []
    try:
        seq = list(pts)
    except TypeError:
        raise ValueError(f"SitlConfig.{name} must be a sequence of (north, east, down) points") from None
    for k, p in enumerate(seq):
        try:
            t = tuple(float(v) for v in p)
        except (TypeError, ValueError):
            raise ValueError(f"SitlConfig.{name}[{k}] must be 3 numbers, got {p!r}") from None
        if len(t) != 3 or not all(math.isfinite(v) for v in t):
            raise ValueError(f"SitlConfig.{name}[{k}] must be 3 finite numbers (north, east, down), got {p!r}")
        out.append(t)
    return tuple(out)


def config_from_dict(data: Mapping[str, Any], where: str = "sitl") -> SitlConfig:
    """Build a :class:`SitlConfig` from a mapping; unknown keys raise ``ValueError`` naming them."""
    names = {f.name for f in dataclasses.fields(SitlConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown field (known: {', '.join(sorted(names))})")
    d = dict(data)
    if "attack" in d and isinstance(d["attack"], Mapping):
        from sim.attacks import attack_from_dict

        d["attack"] = attack_from_dict(d["attack"], where=f"{where}.attack")
    for key in ("byzantine",):
        if key in d and isinstance(d[key], list):
            d[key] = tuple(d[key])
    if "realism" in d and isinstance(d["realism"], Mapping):
        d["realism"] = realism_from_dict(d["realism"], where=f"{where}.realism")
    if "link_faults" in d and isinstance(d["link_faults"], (list, tuple)):
        d["link_faults"] = tuple(link_fault_from_dict(f, where=f"{where}.link_faults[{k}]") if isinstance(f, Mapping) else f
                                 for k, f in enumerate(d["link_faults"]))
    return SitlConfig(**d)

