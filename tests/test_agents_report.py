"""The report's statistics and doc splicing, and the scripted reference policies."""

from __future__ import annotations

import math

import pytest
import torch
from scipy import stats

import sim
from agents.policies import HoverPolicy, RandomPolicy, ScriptedNavigation
from agents.report import ci95, claim, findings, fmt_ci, fmt_diff, headline_table, paired, splice


def test_ci95_is_the_student_t_interval():
    xs = [1.0, 2.0, 4.0, 7.0, 11.0]
    m, lo, hi = ci95(xs)
    want = stats.t.interval(0.95, len(xs) - 1, loc=sum(xs) / 5, scale=stats.sem(xs))
    assert m == pytest.approx(5.0) and (lo, hi) == pytest.approx(want)
    assert ci95([3.0])[0] == 3.0 and math.isnan(ci95([3.0])[1])
    assert math.isnan(ci95([])[0]) and ci95([None, 2.0, float("nan")])[0] == 2.0
    assert fmt_ci(*ci95(xs)) == f"5.0 [{want[0]:.1f}, {want[1]:.1f}]"


def test_paired_comparison_matches_scipy_and_uses_common_seeds():
    a = {0: 1.0, 1: 2.5, 2: 2.0, 3: 4.0, 4: 9.9}
    b = {0: 0.5, 1: 2.0, 2: 2.2, 3: 3.0, 5: 0.0}  # seed 4 and 5 unpaired
    d = paired(a, b)
    assert d["n"] == 4
    ref = stats.ttest_rel([1.0, 2.5, 2.0, 4.0], [0.5, 2.0, 2.2, 3.0])
    assert d["p"] == pytest.approx(ref.pvalue) and d["mean"] == pytest.approx(0.45)
    assert fmt_diff(d) == "+0.4 [-0.3, +1.2] (p=0.17)"  # 0.45 rounds to 0.4 (binary float)
    assert paired({0: 1.0}, {1: 1.0})["n"] == 0 and fmt_diff(paired({0: 1.0}, {1: 1.0})) == "–"


def _res(kinds_values: dict[str, list[float]], group: str = "") -> dict:
    return {"experiment": "ablation", "title": "t", "settings": [
        {"label": k, "kind": k, "group": group, "runs": [{"seed": i, "eval": {"reward": v}, "train": {}} for i, v in enumerate(vs)]}
        for k, vs in kinds_values.items()]}


def test_claims_and_headline_are_computed_from_the_runs():
    res = _res({"clean": [-30, -31, -29], "mean": [-60, -55, -58], "geomed_su": [-30.5, -31.5, -29.0], "own": [-35, -36, -34]})
    assert claim(res, "geomed_su", "mean").startswith("+27.")
    assert claim(res, "geomed_su", "excl") == "–"
    text = findings({"ablation": res})
    assert "resilient − undefended +27." in text and "[" in text
    head = headline_table({"ablation": res})
    assert "| undefended (mean) | -57.7 [" in head
    assert "full sensing: 3 seeds (below 5: preliminary)" in head  # the caption counts, never assumes


def test_partial_sensing_quorum_experiments_in_findings_and_headline():
    res = _res({"clean": [-33, -34, -33.5], "own": [-43, -44, -43.2], "mean": [-70, -75, -73],
                "geomed_su": [-74, -76, -77], "excl": [-47, -48, -47.5], "geomed_su_qf": [-43.1, -44.2, -43.0],
                "excl_q": [-36, -35.5, -36.2]})
    res["experiment"] = "sensing_honest"
    next(s for s in res["settings"] if s["kind"] == "mean")["config"] = {"agents": 5, "malicious": 1, "sensing_radius": 0.8}
    n9 = {**res, "experiment": "sensing_n9", "settings": [
        {**s, "config": {"agents": 9, "malicious": 3, "sensing_radius": 0.8}} if s["kind"] == "mean" else s
        for s in res["settings"] if s["kind"] != "excl_q"]}
    text = findings({"sensing_honest": res, "sensing_n9": n9})
    assert "**Partial sensing, radius 0.8, 1 liar of 5:**" in text and "**Partial sensing, radius 0.8, 3 liars of 9:**" in text
    assert "Exclusion + quorum − own-only +7." in text  # paired: (-36 - -43), (-35.5 - -44), (-36.2 - -43.2)
    assert text.count("With a quorum") == 1  # the N = 9 results have no exclusion + quorum line: no quorum claims
    assert "flag-β quorum" not in text  # no 2β+1 line in these results
    head = headline_table({"sensing_honest": res, "sensing_n9": n9})
    assert "| sensing radius 0.8, 1 of 5 lie | N=9, sensing radius 0.8, 3 of 9 lie |" in head
    assert "| residual exclusion + quorum 2f+1 (partial sensing) | -35.9 [" in head and head.count("–") >= 1


def test_findings_say_when_lines_coincide_or_an_estimate_is_blind():
    same = [-28.0, -29.0, -28.5]
    res = _res({"clean": [-28, -29, -28.4], "geomed_su": [-28.1, -29.2, -28.3], "own": [-28.2, -29.0, -28.6],
                "coord_median": same, "trimmed_mean": same})
    for s in res["settings"]:
        for r in s["runs"]:
            r["train"] = {"reward_mean": r["eval"]["reward"] - 8}
    text = findings({"ablation": res})
    assert "identical run for run" in text and "ignoring every report does as well" in text
    res["settings"][-1]["runs"][0]["eval"]["reward"] = -27.0  # no longer the same line
    assert "identical run for run" not in findings({"ablation": res})
    rows = [{"scenario": "cooperative_navigation", "attack": "a", "liars": k, "flags": [float(k)] * 3,
             "reward_mean_fusion": [0.5, 0.1, 0.9], "reward_defended": [0.5, 0.1, 0.9], "tpr": [1.0] * 3, "fpr": [0.0] * 3}
            for k in range(3)]
    text = findings({"beta": {"rows": rows}})
    assert "flag β 0.00 [0.00, 0.00], 1.00 [1.00, 1.00], 2.00" in text
    assert "reads the episodes, not the liars" in text and "same for every seed's policy" in text
    rows[1]["reward_mean_fusion"] = [1.0, 1.2, 0.8]
    assert "reads the episodes" not in findings({"beta": {"rows": rows}})


def test_splice_replaces_only_named_blocks():
    text = "a\n<!-- BEGIN generated:x -->\nold x\n<!-- END generated:x -->\nb\n<!-- BEGIN generated:y -->\nold y\n<!-- END generated:y -->\n"
    new, done = splice(text, {"x": "new x\n"})
    assert done == ["x"] and "new x\n<!-- END generated:x -->" in new and "old y" in new and "old x" not in new
    assert splice(new, {"x": "new x\n"})[0] == new  # idempotent


def test_scripted_references_order_and_react_to_what_they_see():
    """On the same episodes: Hungarian >= by-index and nearest > hover > random (mpe2 reward, N=5);
    the scripts act on the observation, so under the paper's bias with mean fusion they collapse."""
    def score(pol, attack=None, n=5):
        env = sim.make_env("cooperative_navigation", n_envs=128, n_agents=n, attack=attack,
                           generator=torch.Generator().manual_seed(0))
        obs = env.reset(seed=7)
        ret = torch.zeros(128, n)
        for _ in range(25):
            obs, r, _, _ = env.step(pol(obs))
            ret += r
        return float(ret.mean())

    s = {k: score(ScriptedNavigation(k, 5)) for k in ("nearest", "by_index", "hungarian")}
    hover = score(HoverPolicy(5))
    rand = score(RandomPolicy(5, generator=torch.Generator().manual_seed(0)))
    assert s["hungarian"] > s["by_index"] and s["hungarian"] > s["nearest"]
    assert min(s.values()) > hover > rand
    from sim.attacks import AttackConfig, BiasAttack

    attacked = score(ScriptedNavigation("hungarian", 5), AttackConfig(model=BiasAttack(), fraction=0.4))
    assert attacked < hover
    with pytest.raises(ValueError, match="kind"):
        ScriptedNavigation("nope", 5)
