"""Closed loop (bridge.evaluate): the same episode in the batched sim and through the SITL + gateway + fly, lock-step
on simulated time; and which policy ``--policy`` picks."""

import math

import pytest

from bridge.evaluate import episode, format_table
from bridge.fly import CheckpointPolicy, ScriptedPolicy, policy_for_swarm, resolve_policy


def test_the_shipped_policy_flies_the_sitl_as_it_flies_the_sim():
    """coop_nav_n3, seed 0, no liars: airborne, the episode's 60 policy steps flown, reward within 10 % of the sim's
    (the issue's target) and the final distance to the designated landmarks within 1 m of the sim's."""
    r = episode("coop_nav_n3", 0, liars=False)
    sim, sitl = r["sim"], r["sitl"]
    assert sitl["airborne"] and sitl["steps"] == 60, sitl
    assert abs(sitl["reward"] - sim["reward"]) <= 0.10 * abs(sim["reward"]), (sim, sitl)
    assert abs(sitl["final_dist_assigned_m"] - sim["final_dist_assigned_m"]) < 1.0, (sim, sitl)
    assert sitl["final_dist_assigned_m"] < 3.0  # the landmarks are reached
    assert sitl["takeoff_drift_m"] < 0.5


@pytest.mark.slow
def test_with_a_liar_the_defended_policy_still_flies_the_sitl_as_the_sim():
    r = episode("coop_nav_n3", 0, liars=True)
    assert r["liars"] and r["sitl"]["airborne"], r
    assert abs(r["sitl"]["reward"] - r["sim"]["reward"]) <= 0.10 * abs(r["sim"]["reward"]), r
    row = {"policy": "coop_nav_n3", "liars": True, "reward_gap_pct": 1.0}
    for where in ("sim", "sitl"):
        for k in ("reward", "collisions", "final_dist_assigned_m", "final_dist_nearest_m"):
            row[f"{where}_{k}"] = r[where][k]
            row[f"{where}_{k}_range"] = [r[where][k], r[where][k]]
    assert "| coop_nav_n3 | yes |" in format_table({"rows": [row]})


def test_policy_auto_picks_the_shipped_policy_for_the_swarm_size():
    from bridge.fly import navigates

    for n in (3, 5, 9):  # auto flies a shipped policy where its own evaluation shows it navigates, else says why not
        ok, figures = navigates(f"coop_nav_n{n}")
        ck, why = resolve_policy("auto" if n != 5 else None, n)
        if ok:
            assert ck == f"coop_nav_n{n}", why
        else:
            assert ck is None and f"coop_nav_n{n} does not reach its landmarks" in why and figures in why, why
    assert navigates("coop_nav_n3")[0] and navigates("coop_nav_n5")[0]
    assert resolve_policy("coop_nav_n9", 9)[0] == "coop_nav_n9"  # named: flown whatever its evaluation says
    ck, why = resolve_policy("auto", 4)
    assert ck is None and "no shipped policy for 4" in why
    ck, why = resolve_policy("auto", None)
    assert ck is None and "unknown" in why
    assert resolve_policy("scripted", 3)[0] is None
    assert resolve_policy("/x/policy.pt", 3)[0] == "/x/policy.pt"
    pol, _ = policy_for_swarm("auto", 3)
    assert isinstance(pol, CheckpointPolicy) and pol.n_agents == 3 and pol.policy.multirotor is not None
    assert isinstance(policy_for_swarm("scripted", 3)[0], ScriptedPolicy)
    with pytest.raises(ValueError, match="trained for 3 agents"):
        policy_for_swarm("coop_nav_n3", 5)
    assert math.isclose(pol.world_scale_m, 10.0)


def test_eval_sitl_flag_errors():
    from typer.testing import CliRunner

    from bridge.cli import app

    res = CliRunner().invoke(app, ["eval", "coop_nav_n3", "--sitl", "--seeds", "0"])
    assert res.exit_code == 2 and "--seeds" in res.output, res.output
    res = CliRunner().invoke(app, ["eval", "/nonexistent/policy.pt", "--sitl"])
    assert res.exit_code == 2, res.output
