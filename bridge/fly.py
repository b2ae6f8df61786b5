"""Policy in the loop: fly the swarm from the gateway's fused estimates.

:class:`FlightController` is socket-free (``handle(msg, now)`` / ``tick(now)``,
each returning ``[(sysid, msg), ...]`` to send; :class:`bridge.gateway.Edge`
runs it on live links). Per vehicle it

1. waits for a HEARTBEAT and reads the autopilot flavour from it;
2. ArduPilot: sets GUIDED (custom mode 4); then arms and takes off
   (COMMAND_LONG, each retried until a COMMAND_ACK accepts it, bounded by
   ``command_timeout_s`` x ``command_retries``), and waits for the altitude;
3. PX4: streams zero-velocity setpoints for ``prestream_s`` and switches to
   OFFBOARD (DO_SET_MODE, custom main mode 6);
4. streams SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED, velocity-only
   type_mask 0x0DC7 = 3527) at ``setpoint_rate_hz`` with the policy's
   velocity, re-computed at ``policy_rate_hz`` (mpe2's step is 0.1 s);
5. switches OFFBOARD / GUIDED back on when a heartbeat shows the vehicle left it
   for ``mode_grace_s`` (e.g. PX4's offboard-loss failsafe), unless its setpoint
   stream was stopped on purpose (below).

Fail-safes (docs/reliability.md), all timed on the ``now`` the controller is given
(the Edge's clock live; simulated seconds in tests):

- per vehicle: own telemetry older than ``telemetry_timeout_s``, or no fused cycle
  holding it for ``fusion_timeout_s``, or a cycle without a trustworthy majority ->
  that vehicle is commanded to **hold** (zero velocity); its data still stale after
  ``stream_stop_s`` more -> the setpoint stream to it **stops**, so the autopilot's own
  failsafe takes over (PX4: offboard loss after COM_OF_LOSS_T; ArduPilot GUIDED: the
  velocity target times out after GUID_TIMEOUT); each step is an event (``events``,
  logged as a warning); the others carry on. Fresh data for ``resume_s`` ends a hold;
  a stopped stream stays stopped (the autopilot has the vehicle);
- :meth:`FlightController.begin_exit` (Ctrl-C, SIGTERM, the end of ``--duration``):
  every flying vehicle brakes (zero velocity for ``exit_brake_s``), then is switched to
  a hold mode (PX4 AUTO_LOITER, ArduPilot BRAKE) or, with ``land_on_exit``, to LAND,
  retried until acknowledged (at most ``exit_timeout_s``); vehicles still on the ground
  (arming, or not yet 20 cm up) are disarmed; :meth:`exit_report` says what was done to each;
- a checkpoint is flown only on a swarm that matches it (agent count, landmarks):
  until then nobody is armed, and ``preflight_error`` is set after
  ``preflight_timeout_s`` (the ``fly`` command then exits with status 2).

Readiness and arming (real autopilots): a vehicle is armed only once it is *ready* -- the gateway
has its position after a GPS fix (ArduPilot is asked for GPS_RAW_INT, which it streams only on
request, so the gateway can gate on ``fix_type``, and, when none has come by the second request 5 s later, for
GLOBAL_POSITION_INT) and its HOME_POSITION is known; then arming is
retried every ``arm_retry_s`` while the autopilot refuses (its EKF is not ready: ArduCopter arms
~43 s after launch, ~20 s after its home), within ``arm_timeout_s`` of its first HEARTBEAT. The autopilot's STATUSTEXT warnings ("PreArm: Need Position
Estimate", "Arming denied: ...") are kept per vehicle, shown as events, and a vehicle that is never
armed fails with them as its reason (``fly`` then exits 1).

Policies map the latest :class:`bridge.gateway.CycleResult` + telemetry to a
horizontal velocity per vehicle (north, east m/s). The policy steps once per new fused cycle
(``policy_on_cycle``; else on a ``policy_rate_hz`` timer) and its setpoints are sent at once:

- :class:`CheckpointPolicy` loads ``agents.checkpoint.load_policy`` (a file, a run folder or a
  shipped name); the observation of every vehicle is built by the policy's own
  ``observation(pos_ned_m, vel_ned_m_s, est_ned_m)`` -- **exactly as the batched env builds it**
  (own position/velocity from telemetry, the fused estimates of every vehicle and landmark, in the
  swarm frame) -- and its ``velocity_setpoints`` give the (north, east) m/s to command, whatever the
  checkpoint's dynamics (multirotor: the trained setpoint, capped at the trained ``max_speed_m_s`` as
  the trained velocity loop caps it; mpe: the velocity of one mpe2 step);
- :class:`ScriptedPolicy`: go to the assigned landmark, the assignment greedy
  (nearest vehicle-landmark pair first, ``agents.policies.greedy_assignment``) on each vehicle's
  fused view.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from bridge.gateway import CycleResult, Gateway
from bridge.links import dialect
from sim.checks import check_number

__all__ = ["CheckpointPolicy", "FlightController", "FlyConfig", "ScriptedPolicy", "VELOCITY_TYPE_MASK", "policy_for_swarm", "resolve_policy"]

_m = dialect()
log = logging.getLogger("swarmguard.fly")
VELOCITY_TYPE_MASK = 0x0DC7
"""SET_POSITION_TARGET_*: ignore position, acceleration, yaw and yaw rate (3527)."""
PX4_OFFBOARD = 6
PX4_AUTO, PX4_AUTO_LOITER, PX4_AUTO_LAND = 4, 3, 6
AP_GUIDED = 4
AP_LAND, AP_BRAKE = 9, 17
WARNING_SEVERITY = 4
"""STATUSTEXT severities up to MAV_SEVERITY_WARNING are kept as a vehicle's reasons."""

# vehicle phases
WAIT, SET_GUIDED, ARM, TAKEOFF, CLIMB, PRESTREAM, OFFBOARD, FLY, FAILED = range(9)
PHASE_NAMES = ("wait", "set_guided", "arm", "takeoff", "climb", "prestream", "offboard", "fly", "failed")


@dataclass(frozen=True)
class FlyConfig:
    """Settings of the policy loop. Bad values raise ``ValueError`` naming the field."""

    world_scale_m: float | None = None
    """Metres per scenario unit; None = the checkpoint's trained scale (multirotor), else 10 m (the SITL's)."""
    takeoff_alt_m: float = 2.5
    """Takeoff and cruise altitude above home, metres."""
    policy_rate_hz: float = 10.0
    """Policy evaluations per second of vehicle time (a multirotor checkpoint's ``1 / control_dt_s``; mpe2's step is 0.1 s)."""
    policy_on_cycle: bool = True
    """Step the policy once per new fused cycle (at most ``2 x policy_rate_hz``), not on a timer: the setpoint then acts
    on the freshest estimates, and a lock-step run steps it exactly once per report tick."""
    setpoint_rate_hz: float = 20.0
    """Setpoint stream rate (PX4 needs > 2 Hz, ArduPilot re-sends within 3 s); a new policy output is also sent at once."""
    time_scale: float = 1.0
    """Vehicle seconds per wall second (the SITL's speedup); rates are in vehicle time."""
    max_speed_m_s: float = 5.0
    """Horizontal speed limit of the commanded velocity (a checkpoint's trained limit must not exceed it)."""
    alt_gain_1_s: float = 1.0
    """Vertical velocity = gain x altitude error."""
    scripted_gain_1_s: float = 1.0
    """ScriptedPolicy: velocity = gain x distance to the target (then speed-limited)."""
    suspects_on_consensus: bool = True
    """Fly a named suspect on the cycle's median instead of its own state update (:func:`flown_estimates`), and do not
    count on it to cover a landmark; False flies every vehicle on its own fused view (an undefended comparison)."""
    command_timeout_s: float = 0.5
    """Resend a COMMAND_LONG when no COMMAND_ACK came within this (wall s)."""
    command_retries: int = 40
    """Give a vehicle up (phase failed) after this many sends of one command (arming: ``arm_timeout_s`` instead)."""
    retry_delay_s: float = 0.5
    """Wait this long after a rejected command before retrying it."""
    arm_retry_s: float = 1.0
    """Wait this long after a refused arming before the next try (vehicle s)."""
    arm_timeout_s: float = 120.0
    """A vehicle not armed this long after its first HEARTBEAT (vehicle s: readiness wait + refused tries) fails, with the
    autopilot's reasons (real ArduCopter arms ~43 s after launch, PX4 ~5 s)."""
    wait_ready: bool = True
    """Arm only a ready vehicle: a position after a GPS fix (the gateway's) and its HOME_POSITION."""
    climb_timeout_s: float = 30.0
    """Give up when the takeoff altitude is not reached in this long (vehicle s)."""
    prestream_s: float = 0.3
    """PX4: stream setpoints this long before switching to OFFBOARD (vehicle s)."""
    gcs_heartbeat_hz: float = 1.0
    """Rate of the bridge's own HEARTBEAT."""
    mode_grace_s: float = 1.5
    """Flying, a heartbeat outside OFFBOARD/GUIDED for this long (wall s) makes the loop switch it back."""
    telemetry_timeout_s: float = 0.5
    """Fail-safe: a flying vehicle whose own position is older than this (controller clock, s) is held."""
    fusion_timeout_s: float = 0.5
    """Fail-safe: a flying vehicle in no fused cycle for this long (s) is held."""
    stream_stop_s: float = 2.0
    """Fail-safe: held this long (s) with the data still stale -> its setpoint stream stops (the autopilot's own
    offboard/GUIDED failsafe takes over: PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT)."""
    resume_s: float = 1.0
    """A hold ends after the vehicle's data has been fresh (and the majority trustworthy) this long (s)."""
    exit_brake_s: float = 1.0
    """On exit: stream zero velocity this long (s) before switching to the hold (or land) mode."""
    exit_timeout_s: float = 5.0
    """On exit: give up waiting for the mode commands' acknowledgements after this long (s)."""
    land_on_exit: bool = False
    """On exit: LAND instead of a hold mode (PX4 AUTO_LOITER / ArduPilot BRAKE)."""
    preflight_timeout_s: float = 30.0
    """A checkpoint policy: arm nobody until the swarm matches it; after this long without a match it is an error."""

    def __post_init__(self) -> None:
        if self.world_scale_m is not None:
            check_number("FlyConfig.world_scale_m", self.world_scale_m, 0.0, low_open=True)
        for name in ("takeoff_alt_m", "policy_rate_hz", "setpoint_rate_hz", "time_scale", "max_speed_m_s",
                     "alt_gain_1_s", "scripted_gain_1_s", "command_timeout_s", "climb_timeout_s", "gcs_heartbeat_hz", "mode_grace_s",
                     "telemetry_timeout_s", "fusion_timeout_s", "stream_stop_s", "resume_s", "exit_timeout_s", "preflight_timeout_s",
                     "arm_timeout_s"):
            check_number(f"FlyConfig.{name}", getattr(self, name), 0.0, low_open=True)
        check_number("FlyConfig.retry_delay_s", self.retry_delay_s, 0.0)
        check_number("FlyConfig.arm_retry_s", self.arm_retry_s, 0.0)
        check_number("FlyConfig.prestream_s", self.prestream_s, 0.0)
        check_number("FlyConfig.exit_brake_s", self.exit_brake_s, 0.0)
        for name in ("land_on_exit", "policy_on_cycle", "wait_ready", "suspects_on_consensus"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"FlyConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if isinstance(self.command_retries, bool) or not isinstance(self.command_retries, int) or self.command_retries < 1:
            raise ValueError(f"FlyConfig.command_retries must be an int >= 1, got {self.command_retries!r}")

    @property
    def scale_m(self) -> float:
        """The world scale in use when no checkpoint sets it (10 m, the SITL's default)."""
        return 10.0 if self.world_scale_m is None else float(self.world_scale_m)


# ==== policies ================================================================================


class FlyPolicy(Protocol):
    def velocities(self, cycle: CycleResult, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """cycle: the latest fusion; pos/vel ``(R, 3)`` NED telemetry of ``cycle.sysids``
        -> ``(R, 2)`` commanded (north, east) m/s (NaN = hover)."""
        ...


def flown_estimates(cycle: CycleResult, suspects_on_consensus: bool = True) -> np.ndarray:
    """``(R, E, 3)`` the estimates the policies fly on: each receiver's fused estimate, except a suspect's row, which is
    the consensus (the median, where there is one). A suspect's own claims are what it lies with: the state update would
    blend its lies into its own view and fly it away (in training a liar perceives the truth and lies only to others),
    and the honest vehicles would then see a swarm they were never trained for."""
    sus = np.asarray(cycle.suspects, dtype=bool)
    if not suspects_on_consensus or not sus.any():
        return cycle.fused
    est = cycle.fused.copy()
    ref = cycle.reference
    est[sus] = np.where(np.isfinite(ref)[None], ref[None], est[sus])
    return est


def _entity_views(cycle: CycleResult, pos: np.ndarray, suspects_on_consensus: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Each receiver's view: vehicles ``(R, R, 3)`` (own row = telemetry) and landmarks ``(R, L, 3)``."""
    ei = cycle.entity_index()
    R = len(cycle.sysids)
    vcols = [ei.get((0, s), -1) for s in cycle.sysids]
    lcols = [i for i, e in enumerate(cycle.entities) if e[0] == 1]
    fused = flown_estimates(cycle, suspects_on_consensus)
    veh = np.full((R, R, 3), np.nan)
    ok = [k for k, c in enumerate(vcols) if c >= 0]
    if ok:
        veh[:, ok] = fused[:, [vcols[k] for k in ok]]
    idx = np.arange(R)
    veh[idx, idx] = pos
    lms = fused[:, lcols] if lcols else np.zeros((R, 0, 3))
    return veh, lms


class ScriptedPolicy:
    """Go to the assigned landmark (greedy assignment on each vehicle's view, :func:`flown_estimates`; the honest
    vehicles first, not counting on a named suspect to cover a landmark, then the suspects on the landmarks left)."""

    def __init__(self, cfg: FlyConfig | None = None) -> None:
        self.cfg = cfg or FlyConfig()
        self.assigned: dict[int, int] = {}
        """sysid -> landmark id it is flying to (last evaluation)."""

    def velocities(self, cycle: CycleResult, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        from agents.policies import greedy_assignment

        veh, lms = _entity_views(cycle, pos, self.cfg.suspects_on_consensus)  # (R, R, 3), (R, L, 3)
        R, L = veh.shape[0], lms.shape[1]
        out = np.full((R, 2), np.nan)
        if L == 0:
            return out
        d = np.linalg.norm(veh[:, :, None, :2] - lms[:, None, :, :2], axis=-1)  # (R, R, L)
        sus = np.asarray(cycle.suspects, dtype=bool) & self.cfg.suspects_on_consensus
        if sus.any():
            # the honest vehicles are assigned first, without counting on a named suspect; the suspects then take the
            # landmarks left (the same two stages in every view, so the views agree)
            d1 = d.copy()
            d1[:, sus] = np.inf
            assign = greedy_assignment(torch.as_tensor(d1)).numpy()  # (R, R): the honest ones'
            d2 = d.copy()
            d2[:, ~sus] = np.inf
            for r in range(R):
                taken = assign[r][assign[r] >= 0]
                d2[r][:, taken] = np.inf
            a2 = greedy_assignment(torch.as_tensor(d2)).numpy()
            assign[:, sus] = a2[:, sus]
        else:
            assign = greedy_assignment(torch.as_tensor(d)).numpy()  # (R, R)
        mine = assign[np.arange(R), np.arange(R)]  # (R,)
        lm_ids = [e[1] for e in cycle.entities if e[0] == 1]
        has = mine >= 0
        tgt = lms[np.arange(R), np.clip(mine, 0, None), :2]
        err = tgt - pos[:, :2]
        v = self.cfg.scripted_gain_1_s * err
        sp = np.linalg.norm(v, axis=-1, keepdims=True)
        v = v * np.minimum(1.0, self.cfg.max_speed_m_s / np.maximum(sp, 1e-9))
        ok = has & np.isfinite(v).all(-1)
        out[ok] = v[ok]
        self.assigned = {s: lm_ids[int(mine[k])] for k, s in enumerate(cycle.sysids) if has[k]}
        return out


class CheckpointPolicy:
    """A trained checkpoint (``agents.checkpoint``: a file, a run folder or a shipped name) flying cooperative navigation.

    Agent i is the i-th vehicle by sysid, landmark l the l-th by id; the checkpoint's ``n_agents`` must equal
    the number of vehicles and of landmarks in the cycle: :class:`FlightController` arms nobody until
    :meth:`check_swarm` agrees; a cycle that does not match later (a vehicle lost) gives NaN velocities (hold)
    and ``mismatches`` counts it. Raises ``ValueError`` (before anything flies) when the checkpoint is not
    cooperative navigation with ``6 N`` observations, or its dynamics do not match ``cfg``
    (:meth:`dynamics_mismatch`: world scale, policy rate, speed limit).
    """

    def __init__(self, path: str, cfg: FlyConfig | None = None, device: str = "cpu") -> None:
        from agents.checkpoint import load_policy

        self.cfg = cfg or FlyConfig()
        self.source = str(path)
        self.policy = load_policy(path, device=device)
        n = self.policy.n_agents
        scen = self.policy.meta.get("scenario", "cooperative_navigation")
        if scen != "cooperative_navigation":
            raise ValueError(f"{path}: checkpoint was trained on {scen!r}; the bridge flies cooperative_navigation")
        if n < 2:
            raise ValueError(f"{path}: checkpoint has {n} agents; cooperative navigation needs >= 2")
        self.n_agents = n
        if self.policy.obs_dim != 6 * n:
            raise ValueError(f"{path}: checkpoint observations have {self.policy.obs_dim} values; cooperative navigation with "
                             f"{n} agents has {6 * n} (observation size mismatch)")
        why = self.dynamics_mismatch(self.cfg)
        if why:
            raise ValueError(f"{path}: {why}")
        mr = self.policy.multirotor
        self.world_scale_m = mr.world_scale_m if mr is not None else self.cfg.scale_m
        """Metres per scenario unit the observations use (the trained one for multirotor checkpoints)."""
        self.max_speed_m_s = min(mr.max_speed_m_s, self.cfg.max_speed_m_s) if mr is not None else self.cfg.max_speed_m_s
        """The commanded horizontal speed is capped here (multirotor: the trained velocity loop's cap)."""
        self.mismatches = 0
        """Evaluations skipped because the cycle's swarm did not match the checkpoint (e.g. the first, partial cycles)."""
        self.steps = 0
        """Evaluations that produced setpoints."""
        self.last_obs: torch.Tensor | None = None
        self.last_setpoints: np.ndarray | None = None
        """(N, 2) the last commanded (north, east) m/s."""

    def dynamics_mismatch(self, cfg: FlyConfig) -> str | None:
        """Why the checkpoint's dynamics do not match ``cfg`` (None: they do). A multirotor checkpoint flies at its trained
        world scale and policy rate, and no slower than its trained speed limit; an mpe checkpoint at 10 Hz."""
        mr = self.policy.multirotor
        out = []
        if mr is not None:
            if cfg.world_scale_m is not None and not math.isclose(cfg.world_scale_m, mr.world_scale_m):
                out.append(f"world scale {cfg.world_scale_m:g} m per unit, trained at {mr.world_scale_m:g}")
            if not math.isclose(cfg.policy_rate_hz, 1.0 / mr.control_dt_s, rel_tol=1e-6):
                out.append(f"policy rate {cfg.policy_rate_hz:g} Hz, trained at {1.0 / mr.control_dt_s:g} Hz (control_dt_s {mr.control_dt_s:g})")
            if cfg.max_speed_m_s < mr.max_speed_m_s - 1e-9:
                out.append(f"speed limit {cfg.max_speed_m_s:g} m/s, below the trained {mr.max_speed_m_s:g} m/s")
        elif not math.isclose(cfg.policy_rate_hz, 10.0):
            out.append(f"policy rate {cfg.policy_rate_hz:g} Hz; an mpe checkpoint steps at mpe2's 10 Hz")
        return ("dynamics mismatch: " + "; ".join(out)) if out else None

    def check_swarm(self, cycle: CycleResult | None) -> str | None:
        """None when ``cycle``'s swarm matches the checkpoint (agents = vehicles = landmarks), else why not."""
        if cycle is None:
            return "no fused cycle yet"
        n_veh = sum(1 for e in cycle.entities if e[0] == 0)
        n_lm = sum(1 for e in cycle.entities if e[0] == 1)
        if len(cycle.sysids) != self.n_agents or n_veh != self.n_agents or n_lm != self.n_agents:
            return (f"the checkpoint was trained for {self.n_agents} agents and {self.n_agents} landmarks; the swarm has "
                    f"{len(cycle.sysids)} reporting vehicles, {n_veh} vehicles and {n_lm} landmarks")
        return None

    def estimates(self, cycle: CycleResult) -> tuple[list[int], np.ndarray] | None:
        """``(rows, est_ned_m (N, 2N, 3))``: the cycle's rows of the N vehicles in sysid order and each one's fused
        estimate of every vehicle (sysid order) then every landmark (id order) (:func:`flown_estimates`: a suspect's
        row is the consensus); None if the swarm does not match."""
        n = self.n_agents
        if len(cycle.sysids) != n:
            return None
        ei = cycle.entity_index()
        order = sorted(range(n), key=lambda k: cycle.sysids[k])
        sys_sorted = [cycle.sysids[k] for k in order]
        vcols = [ei.get((0, sid), -1) for sid in sys_sorted]
        lms = sorted((e[1], i) for i, e in enumerate(cycle.entities) if e[0] == 1)
        if min(vcols) < 0 or len(lms) != n:
            return None
        cols = vcols + [i for _, i in lms]
        return order, flown_estimates(cycle, self.cfg.suspects_on_consensus)[order][:, cols]

    def observation(self, cycle: CycleResult, pos: np.ndarray, vel: np.ndarray) -> torch.Tensor | None:
        """``(1, N, obs_dim)`` float32 observations (agents in sysid order), or None if the swarm does not match."""
        got = self.estimates(cycle)
        if got is None:
            return None
        order, est = got
        scale = None if self.policy.multirotor is not None else self.world_scale_m
        return self.policy.observation(pos[order], vel[order], est, world_scale_m=scale)

    def velocities(self, cycle: CycleResult, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        R = len(cycle.sysids)
        got = self.estimates(cycle)
        if got is None:
            self.mismatches += 1
            return np.full((R, 2), np.nan)
        order, est = got
        scale = None if self.policy.multirotor is not None else self.world_scale_m
        obs = self.policy.observation(pos[order], vel[order], est, world_scale_m=scale)
        sp = self.policy.velocity_setpoints(obs, world_scale_m=scale)[0].double().numpy()  # (N, 2) north, east, sysid order
        norm = np.linalg.norm(sp, axis=-1, keepdims=True)
        sp = sp * np.minimum(1.0, self.max_speed_m_s / np.maximum(norm, 1e-12))
        out = np.empty((R, 2))
        out[order] = sp
        self.steps += 1
        self.last_obs, self.last_setpoints = obs, out
        return out


AUTO = "auto"
"""``--policy auto`` (the default): the shipped defended policy for the swarm's size (``coop_nav_n<N>``)."""
SCRIPTED = "scripted"
"""``--policy scripted``: the scripted go-to-landmark reference."""


NAVIGATES_COVERAGE_RATIO = 0.5
"""A shipped policy navigates when its sidecar's evaluation under its training attack ends with a final coverage (mean
distance from each landmark to its nearest agent) at most this share of the hover reference's on the same episodes."""


def navigates(name: str) -> tuple[bool, str]:
    """Whether the shipped policy ``name`` reaches its landmarks by its own recorded evaluation (``agents/shipped/NAME.json``,
    :data:`NAVIGATES_COVERAGE_RATIO`), and the figures that say so."""
    from agents.checkpoint import shipped_policies

    side = next((p["sidecar"] for p in shipped_policies() if p["name"] == name), None)
    ev = (side or {}).get("evaluation", {}).get("settings", {}).get("attack", {})
    cov, hover = ev.get("final_coverage_m"), ev.get("hover_final_coverage_m")
    if not isinstance(cov, (int, float)) or not isinstance(hover, (int, float)) or not hover > 0:
        return False, "its sidecar has no evaluation"
    ok = cov <= NAVIGATES_COVERAGE_RATIO * hover
    return ok, f"final coverage {cov:.2f} m vs hover's {hover:.2f} m in its evaluation"


def resolve_policy(spec: str | None, n_vehicles: int | None) -> tuple[str | None, str]:
    """``(checkpoint or None for the scripted policy, why)`` for a ``--policy`` value: ``auto`` (or None) = the shipped
    ``coop_nav_n<N>`` for ``n_vehicles`` (the scripted reference when the size is unknown or nothing ships for it, said
    in ``why``), ``scripted``, or a checkpoint file / run folder / shipped name (returned as is)."""
    from agents.checkpoint import shipped_names

    if spec is None or spec == AUTO:
        if n_vehicles is None:
            return None, "scripted: the swarm's size is unknown (give --sysids or --mission to fly the shipped policy)"
        name = f"coop_nav_n{n_vehicles}"
        if name in shipped_names():
            ok, figures = navigates(name)
            if ok:
                return name, f"shipped {name} (defended, the swarm's size {n_vehicles})"
            return None, (f"scripted: the shipped {name} does not reach its landmarks yet ({figures}), so auto flies the "
                          f"scripted reference; --policy {name} flies it anyway")
        return None, f"scripted: no shipped policy for {n_vehicles} vehicles (shipped: {', '.join(shipped_names())})"
    if spec == SCRIPTED:
        return None, "scripted (--policy scripted)"
    return spec, f"checkpoint {spec}"


def policy_for_swarm(spec: str | None, n_vehicles: int | None, cfg: FlyConfig | None = None) -> tuple[CheckpointPolicy | ScriptedPolicy, str]:
    """The fly loop's policy for ``--policy spec`` (see :func:`resolve_policy`) and a line saying which it is.
    ``n_vehicles`` (a roster's size, when known) must match a checkpoint's agents (``ValueError`` otherwise)."""
    checkpoint, why = resolve_policy(spec, n_vehicles)
    if checkpoint is None:
        return ScriptedPolicy(cfg), why
    pol = CheckpointPolicy(checkpoint, cfg)
    if n_vehicles is not None and n_vehicles != pol.n_agents:
        raise ValueError(f"{checkpoint}: trained for {pol.n_agents} agents, the swarm has {n_vehicles} vehicles")
    return pol, why


# ==== the controller ==========================================================================


@dataclass
class _Veh:
    sysid: int
    phase: int = WAIT
    autopilot: int | None = None
    custom_mode: int = 0
    base_mode: int = 0
    rel_alt_m: float = math.nan
    home_alt_amsl_m: float | None = None
    cmd: tuple | None = None  # (command, params, next_send_t, sends)
    phase_t: float = 0.0
    vel_cmd: tuple[float, float, float] = (0.0, 0.0, 0.0)
    setpoints: int = 0
    failure: str = ""
    mode_lost_t: float | None = None
    hold: str | None = None
    """Why it is held (zero velocity), or None."""
    hold_t: float = 0.0
    stale_t: float | None = None
    """Since when its data is stale (the stream stops ``stream_stop_s`` later)."""
    fresh_t: float | None = None
    stopped: bool = False
    """Its setpoint stream was stopped (fail-safe): the autopilot's own failsafe has it."""
    exit_step: str | None = None
    """On exit: brake | mode | disarm | done."""
    exit_did: str = ""
    armed_seen: bool = False
    first_hb_t: float = 0.0
    """Controller time of its first HEARTBEAT (the arming budget runs from it)."""
    waiting_for: str = ""
    """What readiness it waits for before arming ("" = ready or not waiting)."""
    texts: deque = field(default_factory=lambda: deque(maxlen=8))
    """Its autopilot's last STATUSTEXT warnings (severity <= WARNING), oldest first."""
    text_parts: dict = field(default_factory=dict)
    """STATUSTEXT chunks in progress: id -> {chunk_seq: text}."""
    arm_refusals: int = 0
    flown: bool = False
    """It reached the fly phase at least once."""
    requested_t: float | None = None
    """When the loop asked an ArduPilot vehicle for GPS_RAW_INT."""


def _autopilot_said(v: _Veh) -> str:
    """``"; the autopilot said: ..."`` with its last 3 warnings ("" when it sent none), for failure reasons."""
    return "; the autopilot said: " + "; ".join(repr(t) for _, t in list(v.texts)[-3:]) if v.texts else ""


class FlightController:
    """Arms, takes off and flies every admitted vehicle the gateway knows with ``policy`` (see module docstring).

    ``sysids``: the vehicles to fly (None = every vehicle the gateway admitted that sends a HEARTBEAT).
    Counters in ``counters``; per-vehicle phase in ``phase(sysid)``; fail-safe and exit events in
    ``events`` (dicts ``t_s, sysid, event, detail``; also logged as warnings on ``swarmguard.fly`` and
    passed to ``on_event``).
    """

    def __init__(self, gateway: Gateway, policy: FlyPolicy | None = None, cfg: FlyConfig | None = None,
                 sysids: tuple[int, ...] | None = None, on_event: Callable[[dict], None] | None = None) -> None:
        self.gateway = gateway
        self.cfg = cfg or FlyConfig()
        self.policy = policy if policy is not None else ScriptedPolicy(self.cfg)
        self.sysids = None if sysids is None else frozenset(sysids)
        self.vehicles: dict[int, _Veh] = {}
        self.counters = {"commands_sent": 0, "commands_acked": 0, "acked_by_heartbeat": 0, "commands_rejected": 0, "setpoints_sent": 0,
                         "policy_steps": 0, "vehicles_failed": 0, "reengaged": 0, "holds": 0, "streams_stopped": 0,
                         "resumed": 0, "untrusted_steps": 0, "arm_refusals": 0, "statustexts": 0}
        self.events: deque[dict] = deque(maxlen=1000)
        self.on_event = on_event
        self._next_policy = 0.0
        self._next_setpoint = 0.0
        self._next_hb = 0.0
        self._last_policy_t = -math.inf
        self._policy_cycle: Any = None
        self._pending_requests: list[tuple[float, int]] = []
        self.t0: float | None = None
        self._seen_cycle: Any = None
        self._cycle_t: dict[int, float] = {}
        self._trusted_t: float | None = None
        self.ready = not hasattr(self.policy, "check_swarm")
        """Vehicles are started (armed) only once the swarm matches the policy (checkpoints)."""
        self.preflight_error: str | None = None
        """Set when the swarm has not matched the checkpoint within ``preflight_timeout_s``: an input error."""
        self.exiting = False
        self.exit_t: float | None = None
        self.exit_reason = ""

    def phase(self, sysid: int) -> str:
        v = self.vehicles.get(sysid)
        if v is None:
            return "unknown"
        if v.stopped:
            return "stream_stopped"
        if v.hold is not None and v.phase == FLY:
            return "hold"
        return PHASE_NAMES[v.phase]

    def _event(self, now: float, sysid: int | None, event: str, detail: str = "") -> None:
        rec = {"t_s": round(now, 6), "sysid": sysid, "event": event, "detail": detail}
        self.events.append(rec)
        log.warning("sysid %s: %s%s", sysid if sysid is not None else "-", event, f" ({detail})" if detail else "")
        if self.on_event is not None:
            try:
                self.on_event(rec)
            except Exception:  # a display error never stops the loop
                pass

    # ---- inbound ---------------------------------------------------------------------------
    def handle(self, msg: Any, now: float) -> list[tuple[int, Any]]:
        sysid = msg.get_srcSystem()
        if sysid == 255 or (self.sysids is not None and sysid not in self.sysids):
            return []
        mid = msg.get_msgId()
        if mid == _m.MAVLINK_MSG_ID_HEARTBEAT:
            if msg.type in (_m.MAV_TYPE_GCS,) or msg.get_srcComponent() != 1:
                return []
            v = self.vehicles.get(sysid)
            if v is None:
                gv = self.gateway.vehicles.get(sysid)
                if gv is None or not gv.admitted:
                    return []  # only vehicles the gateway admitted are flown
                v = self.vehicles[sysid] = _Veh(sysid, phase_t=now, first_hb_t=now)
            v.autopilot, v.custom_mode, v.base_mode = msg.autopilot, msg.custom_mode, msg.base_mode
            if msg.base_mode & _m.MAV_MODE_FLAG_SAFETY_ARMED:
                v.armed_seen = True
            out: list[tuple[int, Any]] = []
            if v.requested_t is None:
                out = self._request_readiness(v, now)
            if v.cmd is not None and self._done_by_heartbeat(v):
                self.counters["acked_by_heartbeat"] += 1  # its COMMAND_ACK was lost: the heartbeat shows it done
                self._accepted(v, now)
            if v.phase == WAIT:
                self._maybe_start(v, now)
            elif v.phase == ARM and not self._px4(v) and v.custom_mode != AP_GUIDED and v.exit_step is None:
                # ArduCopter reverts a mode set in its first seconds: arming outside GUIDED would take off in no mode we command
                if (now - v.phase_t) * self.cfg.time_scale >= self.cfg.mode_grace_s:
                    self._set_phase(v, SET_GUIDED, now)
            elif v.phase == FLY and not v.stopped and not self.exiting:
                self._check_mode(v, now)
            return out
        v = self.vehicles.get(sysid)
        if v is None:
            return []
        if mid == _m.MAVLINK_MSG_ID_STATUSTEXT:
            self._on_text(v, msg, now)
        elif mid == _m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            if msg.get_srcComponent() == 1 and not (msg.lat == 0 and msg.lon == 0):
                v.rel_alt_m = msg.relative_alt * 1e-3
        elif mid == _m.MAVLINK_MSG_ID_HOME_POSITION:
            if msg.get_srcComponent() == 1 and not (msg.latitude == 0 and msg.longitude == 0):
                v.home_alt_amsl_m = msg.altitude * 1e-3
        elif mid == _m.MAVLINK_MSG_ID_COMMAND_ACK and v.cmd is not None and msg.command == v.cmd[0]:
            if msg.result == _m.MAV_RESULT_ACCEPTED:
                self.counters["commands_acked"] += 1
                self._accepted(v, now)
            elif msg.result != _m.MAV_RESULT_IN_PROGRESS:
                self.counters["commands_rejected"] += 1
                cmd, params, _, sends = v.cmd
                delay = self.cfg.retry_delay_s
                if cmd == _m.MAV_CMD_COMPONENT_ARM_DISARM and params[0] == 1.0:
                    v.arm_refusals += 1
                    self.counters["arm_refusals"] += 1
                    delay = self.cfg.arm_retry_s / self.cfg.time_scale
                    if v.arm_refusals == 1 or v.arm_refusals % 10 == 0:
                        last = f": {v.texts[-1][1]!r}" if v.texts else ""
                        self._event(now, v.sysid, "arm_refused", f"refused {v.arm_refusals} time(s) (result {msg.result}){last}; retrying")
                v.cmd = (cmd, params, now + delay, sends)
        return []

    def _request_readiness(self, v: _Veh, now: float) -> list[tuple[int, Any]]:
        """Ask for what readiness needs, twice, 5 s apart (unacknowledged): HOME_POSITION now (MAV_CMD_REQUEST_MESSAGE;
        else it comes every few seconds), and from ArduPilot GPS_RAW_INT (the fix the gateway gates positions on), which
        it streams only when asked."""
        v.requested_t = now
        self._pending_requests.append((now + 5.0 / self.cfg.time_scale, v.sysid))
        return self._readiness_requests(v, first=True)

    def _readiness_requests(self, v: _Veh, first: bool = False) -> list[tuple[int, Any]]:
        out = []
        if v.home_alt_amsl_m is None:
            out.append((v.sysid, _m.MAVLink_command_long_message(v.sysid, 1, _m.MAV_CMD_REQUEST_MESSAGE, 0,
                                                                 float(_m.MAVLINK_MSG_ID_HOME_POSITION), 0, 0, 0, 0, 0, 0)))
        if not self._px4(v):
            out.append((v.sysid, _m.MAVLink_command_long_message(v.sysid, 1, _m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                                 float(_m.MAVLINK_MSG_ID_GPS_RAW_INT), 5e5, 0, 0, 0, 0, 0)))
            gv = self.gateway.vehicles.get(v.sysid)
            if not first and (gv is None or gv.gpi_t == -math.inf):
                # still no GLOBAL_POSITION_INT at the second request: ask for that stream too. The commands pair fly with
                # a StreamRequester, which asks until the stream flows; a FlightController on its own (the API) has
                # only this request, and real ArduCopter (SRn_* = 0) streams no positions unasked
                out.append((v.sysid, _m.MAVLink_command_long_message(v.sysid, 1, _m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                                     float(_m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT), 5e4, 0, 0, 0, 0, 0)))
        return out

    def _on_text(self, v: _Veh, msg: Any, now: float) -> None:
        """Keep the autopilot's warnings (PX4 splits long ones in 50-character chunks with one ``id``)."""
        if msg.get_srcComponent() != 1:
            return
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        text = text.split("\x00", 1)[0]
        tid, seq = int(getattr(msg, "id", 0) or 0), int(getattr(msg, "chunk_seq", 0) or 0)
        if tid:
            parts = v.text_parts.setdefault(tid, {})
            parts[seq] = text
            if len(text) >= 50:
                if len(v.text_parts) > 16:
                    v.text_parts.pop(next(iter(v.text_parts)))
                return
            text = "".join(parts[k] for k in sorted(parts))
            v.text_parts.pop(tid, None)
        text = text.strip()
        if not text or msg.severity > WARNING_SEVERITY:
            return
        self.counters["statustexts"] += 1
        repeat = v.texts and v.texts[-1][1] == text and now - v.texts[-1][0] < 10.0
        if not repeat:
            v.texts.append((now, text))
            if v.phase != FLY and v.exit_step is None:
                self._event(now, v.sysid, "autopilot", text)

    def _readiness(self, v: _Veh) -> str:
        """What ``v`` still lacks before arming ("" = ready)."""
        gv = self.gateway.vehicles.get(v.sysid)
        missing = []
        if gv is None or gv.pos_ned_m is None:
            missing.append("a position (GPS fix)")
        if v.home_alt_amsl_m is None:
            missing.append("HOME_POSITION")
        return ", ".join(missing)

    def _arm_overdue(self, v: _Veh, now: float) -> bool:
        return (now - v.first_hb_t) * self.cfg.time_scale > self.cfg.arm_timeout_s

    def _never_armed(self, v: _Veh, now: float) -> None:
        why = f"not armed within {self.cfg.arm_timeout_s:g} s of its first heartbeat"
        if v.waiting_for:
            why += f" (still waiting for {v.waiting_for})"
        if v.arm_refusals:
            why += f"; arming refused {v.arm_refusals} time(s)"
        why += _autopilot_said(v)
        v.failure = why
        self._event(now, v.sysid, "arm_failed", why)
        self._set_phase(v, FAILED, now)

    def _maybe_start(self, v: _Veh, now: float) -> None:
        """Start a waiting vehicle once the swarm matches the policy and the vehicle is ready (or give it up)."""
        if not self.ready or self.exiting:
            return
        if self.cfg.wait_ready:
            missing = self._readiness(v)
            if missing != v.waiting_for:
                v.waiting_for = missing
                if missing:
                    self._event(now, v.sysid, "waiting", f"not arming before {missing}")
            if missing:
                if self._arm_overdue(v, now):
                    self._never_armed(v, now)
                return
        self._start(v, now)

    def _accepted(self, v: _Veh, now: float) -> None:
        v.cmd = None
        if v.exit_step in ("mode", "disarm"):
            v.exit_did += ", acknowledged"
            v.exit_step = "done"
        else:
            self._advance(v, now)

    def _done_by_heartbeat(self, v: _Veh) -> bool:
        """A pending mode change, arming / disarming or takeoff that the vehicle's HEARTBEAT (and altitude) shows
        done: UDP loses COMMAND_ACKs under load, and a mode is the vehicle's own word for what it is doing."""
        cmd, params = v.cmd[0], v.cmd[1]
        if cmd == _m.MAV_CMD_DO_SET_MODE:
            main, sub = int(params[1]), int(params[2])
            if self._px4(v):
                return (v.custom_mode >> 16) & 0xFF == main and (sub == 0 or (v.custom_mode >> 24) & 0xFF == sub)
            return v.custom_mode == main
        if cmd == _m.MAV_CMD_COMPONENT_ARM_DISARM:
            armed = bool(v.base_mode & _m.MAV_MODE_FLAG_SAFETY_ARMED)
            return armed == (params[0] == 1.0)
        if cmd == _m.MAV_CMD_NAV_TAKEOFF:  # climbing (PX4: in AUTO_TAKEOFF)
            return (math.isfinite(v.rel_alt_m) and v.rel_alt_m > 0.3) or (
                self._px4(v) and (v.custom_mode >> 16) & 0xFF == PX4_AUTO and (v.custom_mode >> 24) & 0xFF == 2)
        return False

    def _in_setpoint_mode(self, v: _Veh) -> bool:
        if self._px4(v):
            return (v.custom_mode >> 16) & 0xFF == PX4_OFFBOARD
        return v.custom_mode == AP_GUIDED

    def _check_mode(self, v: _Veh, now: float) -> None:
        """Re-engage OFFBOARD / GUIDED when the vehicle's heartbeat shows it left it (failsafe, pilot)
        for ``mode_grace_s``; the setpoint stream goes on meanwhile."""
        if self._in_setpoint_mode(v):
            v.mode_lost_t = None
            return
        if v.mode_lost_t is None:
            v.mode_lost_t = now
        elif now - v.mode_lost_t >= self.cfg.mode_grace_s:
            v.mode_lost_t = None
            self.counters["reengaged"] += 1
            self._set_phase(v, OFFBOARD, now)

    def _px4(self, v: _Veh) -> bool:
        return v.autopilot != _m.MAV_AUTOPILOT_ARDUPILOTMEGA

    def _start(self, v: _Veh, now: float) -> None:
        if self._px4(v):
            self._set_phase(v, ARM, now)
        else:
            self._set_phase(v, SET_GUIDED, now)

    def _set_phase(self, v: _Veh, phase: int, now: float) -> None:
        v.phase, v.phase_t = phase, now
        if phase == FLY:
            v.flown = True
        mf = float(_m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if phase == SET_GUIDED:
            v.cmd = (_m.MAV_CMD_DO_SET_MODE, (mf, float(AP_GUIDED), 0, 0, 0, 0, 0), now, 0)
        elif phase == ARM:
            v.cmd = (_m.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0), now, 0)
        elif phase == TAKEOFF:
            alt = self.cfg.takeoff_alt_m
            if self._px4(v):  # PX4: param7 AMSL (NaN = MIS_TAKEOFF_ALT)
                p7 = (v.home_alt_amsl_m + alt) if v.home_alt_amsl_m is not None else math.nan
            else:  # ArduPilot: param7 above home
                p7 = alt
            v.cmd = (_m.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, p7), now, 0)
        elif phase == OFFBOARD:  # PX4 OFFBOARD, or ArduPilot GUIDED when re-engaging
            mode = PX4_OFFBOARD if self._px4(v) else AP_GUIDED
            v.cmd = (_m.MAV_CMD_DO_SET_MODE, (mf, float(mode), 0, 0, 0, 0, 0), now, 0)
        elif phase == FAILED:
            v.cmd = None
            self.counters["vehicles_failed"] += 1

    def _advance(self, v: _Veh, now: float) -> None:
        nxt = {SET_GUIDED: ARM, ARM: TAKEOFF, TAKEOFF: CLIMB, OFFBOARD: FLY}.get(v.phase)
        if nxt is not None:
            self._set_phase(v, nxt, now)

    # ---- fail-safes ---------------------------------------------------------------------------
    def _note_cycle(self, now: float) -> None:
        cyc = self.gateway.last
        if cyc is None or cyc is self._seen_cycle:
            return
        self._seen_cycle = cyc
        for s in cyc.sysids:
            self._cycle_t[s] = cyc.t
        if cyc.trusted:
            if self._trusted_t is None:
                self._trusted_t = now
        else:
            self._trusted_t = None

    def _stale(self, v: _Veh, now: float) -> tuple[str | None, bool]:
        """Why ``v`` must hold now (None: its data is fresh and the majority trustworthy), and whether its data is
        stale (then the stream stops after ``stream_stop_s``; an untrustworthy majority only holds)."""
        c = self.cfg
        gv = self.gateway.vehicles.get(v.sysid)
        if gv is None or gv.pos_ned_m is None or now - gv.pos_t > c.telemetry_timeout_s:
            age = math.inf if gv is None else now - gv.pos_t
            return f"telemetry {age:.1f} s old (limit {c.telemetry_timeout_s:g} s)", True
        t = self._cycle_t.get(v.sysid, -math.inf)
        if now - t > c.fusion_timeout_s:
            return f"no fused cycle for {now - t:.1f} s (limit {c.fusion_timeout_s:g} s)", True
        last = self.gateway.last
        if last is not None and not last.trusted:
            return last.verdict, False
        return None, False

    def _failsafe(self, v: _Veh, now: float) -> None:
        c = self.cfg
        why, stale = self._stale(v, now)
        if why is not None:
            v.fresh_t = None
            if v.hold is None or (stale and v.stale_t is None):
                if v.hold is None:
                    self.counters["holds"] += 1
                    self._event(now, v.sysid, "hold", why)
                v.hold, v.hold_t = why, now
            if not stale:
                v.stale_t = None
            elif v.stale_t is None:
                v.stale_t = now
            elif now - v.stale_t >= c.stream_stop_s:
                v.stopped = True
                self.counters["streams_stopped"] += 1
                self._event(now, v.sysid, "stream_stopped",
                            f"held {now - v.stale_t:.1f} s, still {why}; the autopilot's own failsafe takes over")
            return
        v.stale_t = None
        if v.hold is not None:
            if v.fresh_t is None:
                v.fresh_t = now
            elif now - v.fresh_t >= c.resume_s:
                self.counters["resumed"] += 1
                self._event(now, v.sysid, "resumed", f"data fresh for {now - v.fresh_t:.1f} s after: {v.hold}")
                v.hold, v.fresh_t = None, None

    def _preflight(self, now: float) -> None:
        """A checkpoint is armed only on a swarm that matches it."""
        if self.ready or self.preflight_error is not None:
            return
        why = self.policy.check_swarm(self.gateway.last)  # type: ignore[attr-defined]
        if why is None:
            self.ready = True
            for v in self.vehicles.values():
                if v.phase == WAIT:
                    self._maybe_start(v, now)
        elif now - (self.t0 if self.t0 is not None else now) >= self.cfg.preflight_timeout_s:
            self.preflight_error = why
            self._event(now, None, "preflight_failed", why)

    # ---- exit -----------------------------------------------------------------------------
    def begin_exit(self, now: float, reason: str = "exit", land: bool | None = None) -> None:
        """Bring every vehicle to a safe state: flying ones brake then hold (or land); arming ones disarm."""
        if self.exiting:
            return
        self.exiting, self.exit_t, self.exit_reason = True, now, reason
        land = self.cfg.land_on_exit if land is None else land
        self._exit_land = land
        for v in self.vehicles.values():
            if v.phase in (PRESTREAM, OFFBOARD, FLY) and not v.stopped:
                v.exit_step, v.exit_did = "brake", "braked"
                v.cmd = None
                v.vel_cmd = (0.0, 0.0, 0.0)
            elif (v.phase in (TAKEOFF, CLIMB) or v.stopped or (v.phase == FAILED and v.armed_seen)) and not self._on_ground(v):
                self._exit_mode(v, now)
            elif v.phase in (SET_GUIDED, ARM, TAKEOFF, CLIMB) or v.armed_seen:
                v.exit_step, v.exit_did = "disarm", "disarm commanded (was arming)"
                v.cmd = (_m.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 0, 0, 0, 0, 0, 0), now, 0)
            else:
                v.exit_step, v.exit_did = "done", "not armed: nothing to do"
        self._event(now, None, "exit", f"{reason}: {'land' if land else 'brake and hold'} on exit")

    @staticmethod
    def _on_ground(v: _Veh) -> bool:
        """Not yet 20 cm above home (or no altitude heard): a vehicle still arming or starting its takeoff."""
        return not (math.isfinite(v.rel_alt_m) and v.rel_alt_m > 0.2)

    def _exit_mode(self, v: _Veh, now: float) -> None:
        mf = float(_m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        px4 = self._px4(v)
        if self._exit_land:
            params = (mf, float(PX4_AUTO), float(PX4_AUTO_LAND), 0, 0, 0, 0) if px4 else (mf, float(AP_LAND), 0, 0, 0, 0, 0)
            what = "LAND (AUTO_LAND)" if px4 else "LAND"
        else:
            params = (mf, float(PX4_AUTO), float(PX4_AUTO_LOITER), 0, 0, 0, 0) if px4 else (mf, float(AP_BRAKE), 0, 0, 0, 0, 0)
            what = "hold (AUTO_LOITER)" if px4 else "hold (BRAKE)"
        v.exit_step = "mode"
        v.exit_did = (v.exit_did + ", " if v.exit_did else "") + f"{what} commanded"
        v.cmd = (_m.MAV_CMD_DO_SET_MODE, params, now, 0)

    def exit_done(self, now: float) -> bool:
        """True once every vehicle is safe (acknowledged) or ``exit_timeout_s`` passed since :meth:`begin_exit`."""
        if not self.exiting:
            return False
        if all(v.exit_step == "done" for v in self.vehicles.values()):
            return True
        return now - self.exit_t >= self.cfg.exit_timeout_s

    def exit_report(self) -> dict[int, str]:
        """sysid -> what the exit did to it."""
        out = {}
        for s, v in sorted(self.vehicles.items()):
            did = v.exit_did or "nothing"
            if v.exit_step not in (None, "done"):
                did += ", NOT acknowledged"
            out[s] = did
        return out

    # ---- outbound ----------------------------------------------------------------------------
    def _command(self, v: _Veh, now: float) -> list[tuple[int, Any]]:
        cmd, params, due, sends = v.cmd
        if now < due:
            return []
        arming = cmd == _m.MAV_CMD_COMPONENT_ARM_DISARM and params[0] == 1.0 and v.exit_step is None
        if arming:
            if self._arm_overdue(v, now):
                self._never_armed(v, now)
                return []
        elif sends >= self.cfg.command_retries:
            v.failure = f"command {cmd} not accepted after {sends} tries"
            if v.exit_step is not None:
                v.cmd = None
                return []
            self._set_phase(v, FAILED, now)
            return []
        v.cmd = (cmd, params, now + self.cfg.command_timeout_s, sends + 1)
        self.counters["commands_sent"] += 1
        msg = _m.MAVLink_command_long_message(v.sysid, 1, cmd, min(sends, 255), *params)
        return [(v.sysid, msg)]

    def _setpoint(self, v: _Veh, now: float) -> tuple[int, Any]:
        vn, ve, vd = (0.0, 0.0, 0.0) if (v.hold is not None or v.exit_step is not None) else v.vel_cmd
        self.counters["setpoints_sent"] += 1
        v.setpoints += 1
        tb = int((now - (self.t0 or now)) * 1000) & 0xFFFFFFFF
        return (v.sysid, _m.MAVLink_set_position_target_local_ned_message(
            tb, v.sysid, 1, _m.MAV_FRAME_LOCAL_NED, VELOCITY_TYPE_MASK, 0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, 0.0, 0.0))

    def _policy_step(self, now: float) -> bool:
        """One policy evaluation on the latest cycle; True when it produced commands."""
        cyc = self.gateway.last
        if cyc is None:
            return False
        if not cyc.trusted:
            self.counters["untrusted_steps"] += 1
            return False  # every vehicle holds (see _stale)
        gvs = self.gateway.vehicles
        if any(gvs.get(s) is None or gvs[s].pos_ned_m is None for s in cyc.sysids):
            return False
        pos = np.stack([gvs[s].pos_ned_m for s in cyc.sysids])
        vel = np.stack([gvs[s].vel_ned_m_s for s in cyc.sysids])
        vne = self.policy.velocities(cyc, pos, vel)  # (R, 2)
        self.counters["policy_steps"] += 1
        for k, s in enumerate(cyc.sysids):
            v = self.vehicles.get(s)
            if v is None:
                continue
            alt_err = v.rel_alt_m - self.cfg.takeoff_alt_m if math.isfinite(v.rel_alt_m) else 0.0
            vd = float(np.clip(self.cfg.alt_gain_1_s * alt_err, -2.0, 2.0))
            n_, e_ = vne[k]
            if not (math.isfinite(n_) and math.isfinite(e_)):
                n_, e_ = 0.0, 0.0
            v.vel_cmd = (float(n_), float(e_), vd)
        return True

    def tick(self, now: float) -> list[tuple[int, Any]]:
        """Commands, setpoints and the GCS heartbeat due at time ``now``."""
        c = self.cfg
        if self.t0 is None:
            self.t0 = now
        out: list[tuple[int, Any]] = []
        if now >= self._next_hb:
            self._next_hb = now + 1.0 / c.gcs_heartbeat_hz
            out.append((0, _m.MAVLink_heartbeat_message(_m.MAV_TYPE_GCS, _m.MAV_AUTOPILOT_INVALID, 0, 0, _m.MAV_STATE_ACTIVE, 3)))
        self._note_cycle(now)
        if self.exiting:
            return out + self._exit_tick(now)
        self._preflight(now)
        while self._pending_requests and now >= self._pending_requests[0][0]:
            _, sid = self._pending_requests.pop(0)
            if sid in self.vehicles and self.vehicles[sid].phase == WAIT:
                out.extend(self._readiness_requests(self.vehicles[sid]))
        stepped = False
        if c.policy_on_cycle:
            cyc = self.gateway.last
            if cyc is not None and cyc is not self._policy_cycle and (now - self._last_policy_t) * c.policy_rate_hz * c.time_scale >= 0.5:
                self._policy_cycle, self._last_policy_t = cyc, now
                stepped = self._policy_step(now)
        elif now >= self._next_policy:
            self._next_policy = now + 1.0 / (c.policy_rate_hz * c.time_scale)
            stepped = self._policy_step(now)
        send_sp = stepped or now >= self._next_setpoint
        if send_sp:
            self._next_setpoint = now + 1.0 / (c.setpoint_rate_hz * c.time_scale)
        for v in self.vehicles.values():
            if v.phase == WAIT:
                self._maybe_start(v, now)
            if v.cmd is not None and v.phase not in (FLY, FAILED):
                out.extend(self._command(v, now))
            if v.phase == CLIMB:
                if math.isfinite(v.rel_alt_m) and v.rel_alt_m >= 0.9 * c.takeoff_alt_m:
                    if self._px4(v):
                        self._set_phase(v, PRESTREAM, now)
                        v.vel_cmd = (0.0, 0.0, 0.0)
                    else:
                        self._set_phase(v, FLY, now)
                elif (now - v.phase_t) * c.time_scale > c.climb_timeout_s:
                    v.failure = "takeoff altitude not reached"
                    self._set_phase(v, FAILED, now)
            if v.phase == PRESTREAM and (now - v.phase_t) * c.time_scale >= c.prestream_s:
                self._set_phase(v, OFFBOARD, now)
            if v.phase == FLY and not v.stopped:
                self._failsafe(v, now)
            if send_sp and v.phase in (PRESTREAM, OFFBOARD, FLY) and not v.stopped:
                if v.phase != FLY:
                    v.vel_cmd = (0.0, 0.0, 0.0) if v.phase == PRESTREAM else v.vel_cmd
                out.append(self._setpoint(v, now))
        return out

    def _exit_tick(self, now: float) -> list[tuple[int, Any]]:
        c = self.cfg
        out: list[tuple[int, Any]] = []
        send_sp = now >= self._next_setpoint
        if send_sp:
            self._next_setpoint = now + 1.0 / (c.setpoint_rate_hz * c.time_scale)
        for v in self.vehicles.values():
            if v.exit_step == "brake":
                if now - self.exit_t >= c.exit_brake_s:
                    v.exit_did += f" {now - self.exit_t:.1f} s"
                    self._exit_mode(v, now)
                elif send_sp:
                    out.append(self._setpoint(v, now))
            if v.exit_step in ("mode", "disarm") and v.cmd is not None:
                out.extend(self._command(v, now))
        return out

    def flying(self) -> list[int]:
        """Sysids in the FLY phase."""
        return sorted(s for s, v in self.vehicles.items() if v.phase == FLY)

    def not_airborne(self) -> dict[int, str]:
        """sysid -> why it never reached the fly phase (vehicles that did are left out)."""
        out = {}
        for s, v in sorted(self.vehicles.items()):
            if v.flown:
                continue
            why = v.failure or f"phase {self.phase(s)}"
            if not v.failure:
                if v.waiting_for:
                    why += f", waiting for {v.waiting_for}"
                if v.arm_refusals:
                    why += f", arming refused {v.arm_refusals} time(s)"
                why += _autopilot_said(v)
            out[s] = why
        return out

    def report(self) -> dict[str, Any]:
        """The ``fly`` section of ``--summary-json``: phases, counters, fail-safe events, exit outcome, per-vehicle
        readiness and the autopilot's warnings."""
        return {
            "vehicles": {s: {"phase": self.phase(s), "flown": v.flown, "arm_refusals": v.arm_refusals, "waiting_for": v.waiting_for,
                             "failure": v.failure, "statustexts": [t for _, t in v.texts]} for s, v in sorted(self.vehicles.items())},
            "not_airborne": self.not_airborne(),
            "phases": {s: self.phase(s) for s in sorted(self.vehicles)},
            "counters": dict(self.counters),
            "events": list(self.events),
            "preflight_error": self.preflight_error,
            "exit": {"reason": self.exit_reason, "vehicles": self.exit_report()} if self.exiting else None,
        }
