"""Fail-safes of ``fly`` (issue 10), on simulated time: the controller and the gateway in lock-step with the SITL's
own vehicle state machines (real MAVLink bytes both ways, no sockets, no wall clock). Nothing here asserts on
wall-clock progress: every time is the simulated ``now`` the controller is given.
"""

import math

import numpy as np
import pytest

from agents.checkpoint import save_checkpoint
from agents.networks import AgentMLP
from bridge.fly import CheckpointPolicy, FlightController, FlyConfig, ScriptedPolicy
from bridge.gateway import Gateway, GatewayConfig
from bridge_harness import ORIGIN, LockStep
from sim.attacks import AttackConfig, CollusionAttack
from sim.sitl import SitlConfig

FAR = ((25.0, 0.0, -2.5), (0.0, 25.0, -2.5), (-25.0, 0.0, -2.5))


def _flying(autopilot="px4", n=3, lms=FAR, fcfg=None, **sitl):
    cfg = SitlConfig(n_vehicles=n, autopilot=autopilot, landmarks_ned_m=lms, **sitl)
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1))))
    ctl = FlightController(gw, ScriptedPolicy(fcfg or FlyConfig()), fcfg or FlyConfig())
    ls = LockStep(cfg, gw, [ctl])
    assert ls.run_until(40.0, until=lambda: len(ctl.flying()) == n), {s: ctl.phase(s) for s in ctl.vehicles}
    return ls, ctl


def _events(ctl, name):
    return {e["sysid"]: e["t_s"] for e in ctl.events if e["event"] == name}


def _speed(msg):
    return math.hypot(msg.vx, msg.vy) + abs(msg.vz)


def test_silent_input_holds_every_vehicle_then_stops_the_streams_and_the_autopilots_fail_safe():
    """Sends: nothing from the vehicles from t0 on (the controller's own messages still reach them). Holds: every
    vehicle is commanded to hold (zero velocity) ``telemetry_timeout_s`` after its last telemetry, its setpoint
    stream stops ``stream_stop_s`` later, and then each PX4 vehicle's own offboard-loss failsafe (COM_OF_LOSS_T)
    switches it to AUTO_LOITER."""
    ls, ctl = _flying()
    ls.run_until(ls.t + 1.0)
    t0 = ls.t
    ls.silent = True
    ls.run_until(t0 + 6.0)
    hold, stop = _events(ctl, "hold"), _events(ctl, "stream_stopped")
    fc = ctl.cfg
    for s in (1, 2, 3):
        assert 0 < hold[s] - t0 <= fc.telemetry_timeout_s + 0.05, (s, hold[s] - t0)
        assert stop[s] - hold[s] == pytest.approx(fc.stream_stop_s, abs=0.05)
        held = ls.setpoints(s, hold[s], stop[s])
        assert len(held) > 20 and all(_speed(x) == 0.0 for _, x in held)
        assert not ls.setpoints(s, stop[s] + 0.03)  # the stream stopped
        v = ls.sw.vehicles[s - 1]
        assert v.counters["offboard_failsafes"] == 1 and (v.main_mode, v.sub_mode) == (4, 3)  # AUTO_LOITER
        assert ctl.phase(s) == "stream_stopped"
    assert ctl.counters["holds"] == 3 and ctl.counters["streams_stopped"] == 3


def test_stale_telemetry_of_one_vehicle_holds_only_that_vehicle():
    """Sends: vehicle 2's positions stop at t0 (its heartbeats and everyone else's traffic go on). Holds: only
    vehicle 2 holds, then its stream stops and its own failsafe takes over; vehicles 1 and 3 fly on."""
    ls, ctl = _flying()
    t0 = ls.t + 0.5
    ls.run_until(t0)
    ls.mute.add(2)
    ls.run_until(t0 + 4.0)
    hold, stop = _events(ctl, "hold"), _events(ctl, "stream_stopped")
    assert set(hold) == {2} and set(stop) == {2} and hold[2] - t0 <= ctl.cfg.telemetry_timeout_s + 0.05
    assert ls.sw.vehicles[1].counters["offboard_failsafes"] == 1
    for s in (1, 3):
        late = ls.setpoints(s, t0 + 3.0)
        assert len(late) > 15 and max(_speed(x) for _, x in late) > 1.0 and ctl.phase(s) == "fly"
        assert ls.sw.vehicles[s - 1].counters["offboard_failsafes"] == 0


def test_no_trustworthy_majority_holds_every_vehicle():
    """Sends: 2 of 3 vehicles colluding (a 30 m shift). Holds: the gateway says there is no trustworthy majority,
    every vehicle holds (zero velocity) and nobody is named; the stream goes on (the data is fresh, just not
    trustworthy), so the vehicles hover in OFFBOARD."""
    atk = AttackConfig(CollusionAttack(magnitude=3.0), malicious=(1, 2))
    cfg = SitlConfig(n_vehicles=3, landmarks_ned_m=FAR, byzantine=(2, 3), attack=atk)
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2, 3)))
    ctl = FlightController(gw, ScriptedPolicy(), FlyConfig())
    ls = LockStep(cfg, gw, [ctl])
    ls.run_until(25.0)
    assert ctl.counters["holds"] == 3 and not ctl.counters["streams_stopped"]
    assert all("no trustworthy majority" in e["detail"] for e in ctl.events if e["event"] == "hold")
    for s in (1, 2, 3):
        sp = ls.setpoints(s, ls.t - 5.0)
        assert len(sp) > 50 and all(_speed(x) == 0.0 for _, x in sp) and ctl.phase(s) == "hold"
    assert not any(cy.trusted for cy in ls.cycles[-50:]) and not any(cy.suspects.any() for cy in ls.cycles)


@pytest.mark.parametrize("autopilot,land", [("px4", False), ("px4", True), ("ardupilot", False), ("ardupilot", True)])
def test_exit_brakes_then_holds_or_lands(autopilot, land):
    """Calls ``begin_exit`` while flying. Holds: zero-velocity setpoints for ``exit_brake_s``, then a hold mode
    (PX4 AUTO_LOITER, ArduPilot BRAKE) or LAND, acknowledged by every vehicle; ``exit_report`` says so; with LAND
    the vehicles come down and disarm."""
    ls, ctl = _flying(autopilot)
    ls.run_until(ls.t + 1.0)
    t0 = ls.t
    ctl.begin_exit(t0, reason="test", land=land)
    assert ls.run_until(t0 + 10.0, until=lambda: ctl.exit_done(ls.t))
    rep = ctl.exit_report()
    for s in (1, 2, 3):
        sp = ls.setpoints(s, t0)
        assert sp and all(_speed(x) == 0.0 for _, x in sp) and sp[-1][0] - t0 < ctl.cfg.exit_brake_s + 0.05
        assert "acknowledged" in rep[s] and ("LAND" in rep[s]) == land, rep[s]
        v = ls.sw.vehicles[s - 1]
        if autopilot == "px4":
            assert (v.main_mode, v.sub_mode) == (4, 6 if land else 3)
        else:
            assert v.main_mode == (9 if land else 17)
    if land:
        ls.run_until(ls.t + 15.0)
        assert not ls.sw.armed.any() and (ls.sw.pos[:, 2] > -0.05).all()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_lost_command_acks_are_covered_by_the_heartbeat(autopilot):
    """Every COMMAND_ACK lost (UDP under load): mode changes and arming are seen done in the vehicles' HEARTBEATs,
    so they still take off and fly (the takeoff itself is retried until the altitude shows), and the exit is done."""
    cfg = SitlConfig(n_vehicles=2, autopilot=autopilot, landmarks_ned_m=FAR[:2])
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2)))
    ctl = FlightController(gw, ScriptedPolicy(), FlyConfig())
    ls = LockStep(cfg, gw, [ctl])
    ls.drop_types.add("COMMAND_ACK")
    assert ls.run_until(60.0, until=lambda: len(ctl.flying()) == 2), {s: ctl.phase(s) for s in ctl.vehicles}
    assert ctl.counters["commands_acked"] == 0 and ctl.counters["acked_by_heartbeat"] >= 2
    ctl.begin_exit(ls.t)
    assert ls.run_until(ls.t + 10.0, until=lambda: ctl.exit_done(ls.t)) and all("acknowledged" in d for d in ctl.exit_report().values())


def test_exit_while_arming_disarms_and_on_the_ground_does_nothing():
    cfg = SitlConfig(n_vehicles=2, autopilot="px4", landmarks_ned_m=FAR[:2])
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2)))
    ctl = FlightController(gw, ScriptedPolicy(), FlyConfig())
    ls = LockStep(cfg, gw, [ctl])
    ls.run_until(0.05)
    ctl.begin_exit(ls.t)
    assert ls.run_until(5.0, until=lambda: ctl.exit_done(ls.t))
    assert not ls.sw.armed.any() and all("disarm" in d or "nothing" in d for d in ctl.exit_report().values())


def _checkpoint(tmp_path, n_agents, in_dim=None, scenario="cooperative_navigation"):
    actor = AgentMLP(n_agents, in_dim or 6 * n_agents, 5)
    return str(save_checkpoint(tmp_path / f"ck{n_agents}_{in_dim}.pt", actor, {"scenario": scenario}))


def test_a_checkpoint_that_does_not_match_the_swarm_arms_nobody(tmp_path):
    """A 2-agent checkpoint on a 3-vehicle swarm: nobody is armed, and after ``preflight_timeout_s`` the controller
    reports the mismatch (the ``fly`` command exits with status 2). The matching swarm flies."""
    fcfg = FlyConfig(preflight_timeout_s=3.0)
    cfg = SitlConfig(n_vehicles=3, landmarks_ned_m=FAR)
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2, 3)))
    ctl = FlightController(gw, CheckpointPolicy(_checkpoint(tmp_path, 2), fcfg), fcfg)
    ls = LockStep(cfg, gw, [ctl])
    ls.run_until(5.0)
    assert ctl.preflight_error and "2 agents" in ctl.preflight_error and "3 reporting vehicles" in ctl.preflight_error
    assert not [x for _, _, x in ls.sent if x.get_type() == "COMMAND_LONG"] and not ls.sw.armed.any()
    gw2 = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2)))
    ctl2 = FlightController(gw2, CheckpointPolicy(_checkpoint(tmp_path, 2), fcfg), fcfg)
    ls2 = LockStep(SitlConfig(n_vehicles=2, landmarks_ned_m=FAR[:2]), gw2, [ctl2])
    assert ls2.run_until(30.0, until=lambda: len(ctl2.flying()) == 2) and ctl2.preflight_error is None
    with pytest.raises(ValueError, match="observation size"):
        CheckpointPolicy(_checkpoint(tmp_path, 2, in_dim=10), fcfg)
    with pytest.raises(ValueError, match="predator_prey"):
        CheckpointPolicy(_checkpoint(tmp_path, 3, scenario="predator_prey"), fcfg)


def test_fail_safe_config_errors_name_the_field():
    for kw, word in [({"telemetry_timeout_s": 0}, "telemetry_timeout_s"), ({"stream_stop_s": -1}, "stream_stop_s"),
                     ({"exit_brake_s": math.nan}, "exit_brake_s"), ({"land_on_exit": 1}, "land_on_exit")]:
        with pytest.raises(ValueError, match=word):
            FlyConfig(**kw)
    assert np.isfinite(FlyConfig().resume_s)
