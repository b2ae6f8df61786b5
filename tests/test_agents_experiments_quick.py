"""Experiments end to end at small size: training, the greedy evaluation on fixed episodes, the
scripted references, the results file and what the report makes of it.

The default suite runs a few lines of two grids (full and partial sensing, the reward-beta line with
its calibration from the clean run) and the synthetic detection study; every named experiment at
its ``--quick`` size (64 episodes x 2 seeds) is behind ``-m slow``. The numbers are a smoke test,
not results.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from agents.experiments import EXPERIMENTS, REFERENCES, STUDIES, _reusable, plan, run_experiment, run_name
from agents.train import TrainConfig
from agents.report import experiment_tables, report_all


def _check(folder, name, labels):
    data = json.loads((folder / "results.json").read_text())
    assert data["experiment"] == name and data["quick"] is True
    got = {s["label"] for s in data["settings"]}
    assert got == set(labels)
    for s in data["settings"]:
        assert len(s["runs"]) == 2, s["label"]
        for r in s["runs"]:
            for v in (r["train"]["reward_mean"], r["train"]["reward_last10pct"], r["eval"]["reward"]):
                assert math.isfinite(v), s["label"]
        assert s["curve"]["seeds"] and len(s["curve"]["seeds"][0]) == len(s["curve"]["episode"])
    for refs in data["references"].values():  # partial sensing adds "coverage (<policy>)" rows
        assert {k for k in refs if not k.startswith("coverage (")} == set(REFERENCES)
    table = (folder / "table.md").read_text()
    for label in labels:
        assert f"| {label} |" in table
    assert (folder / "curves.png").stat().st_size > 1000
    return data


@pytest.mark.slow  # ~45 s of CPU (3 lines x 2 seeds of training); the reward beta itself: tests/test_consensus_beta.py
@pytest.mark.timeout(900)
def test_ablation_lines_with_the_reward_beta_calibrated_from_the_clean_run(tmp_path):
    name = "ablation"
    only = ("paper's reward", "residual exclusion")
    folder = run_experiment(name, quick=True, workers=2, out_dir=tmp_path, progress=False, only=only,
                            results_dir=tmp_path / "results", eval_episodes=16)
    labels = [s.label for s in EXPERIMENTS[name].settings if any(o in s.label for o in only) or s.kind == "clean"]
    data = _check(folder, name, labels)
    by = {s["label"]: s for s in data["settings"]}
    reward = next(s for s in data["settings"] if s["kind"] == "geomed_su_reward")
    clean = next(s for s in data["settings"] if s["kind"] == "clean")
    for r in reward["runs"]:  # calibrated from the same seed's clean run, stored with the run
        run = tmp_path / "runs-quick" / r["run"]
        cal = json.loads((run / "beta_calibration.json").read_text())
        assert cal["source"]["clean_run"].endswith(clean["runs"][r["seed"]]["run"])
        assert len(cal["rho"]) == 3 and len(cal["rho"][0]) == 25
        assert r["train"]["beta"] is not None and r["eval"]["beta"] is not None
    excl = by["residual exclusion (geomed_su_excl)"]
    assert all(r["eval"]["tpr"] is not None for r in excl["runs"])  # detection rates come from the env
    assert (tmp_path / "results" / "ablation.json").is_file()
    # the same config is the same run folder: a second call trains nothing and gives the same numbers
    again = run_experiment(name, quick=True, workers=1, out_dir=tmp_path, progress=False, only=only, eval_episodes=16)
    assert json.loads((again / "results.json").read_text())["settings"] == data["settings"]
    # the report regenerates tables, plots and doc blocks from the results file alone
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n<!-- BEGIN generated:ablation -->\nold\n<!-- END generated:ablation -->\nend\n")
    done = report_all(tmp_path / "results", tmp_path / "figs", docs=(doc,))
    assert done == {str(doc): ["ablation"]}
    text = doc.read_text()
    assert "old" not in text and "| residual exclusion (geomed_su_excl) |" in text and text.endswith("end\n")
    assert (tmp_path / "figs" / "ablation.png").stat().st_size > 1000
    assert (tmp_path / "results" / "ablation.md").read_text() == experiment_tables(data)


@pytest.mark.timeout(900)
def test_partial_sensing_lines(tmp_path):
    only = ("r=0.8: residual exclusion",)
    folder = run_experiment("sensing", quick=True, workers=1, out_dir=tmp_path, progress=False, only=only,  # no pool: the suite fills the cores
                            eval_episodes=16)
    labels = [s.label for s in EXPERIMENTS["sensing"].settings
              if any(o in s.label for o in only) or s.label == "r=0.8: clean (MADDPG, no liars)"]
    data = _check(folder, "sensing", labels)
    for s in data["settings"]:
        assert s["config"]["sensing_radius"] == 0.8
    assert "N=5, r=0.8" in data["references"]
    for policy in ("random", "hover"):  # who could have told a member what: its own view, its peers' reports, and
        cov = data["references"]["N=5, r=0.8"][f"coverage ({policy})"]  # how often those hold no honest majority
        assert cov["liars"] == 2
        assert 0.0 < cov["no honest majority"] < cov["only peers see it"] <= 1.0 - cov["own view of a landmark"]
    assert "no honest majority among the peers' reports" in (folder / "table.md").read_text()


def test_no_honest_majority_is_the_enumerated_probability():
    """agents.experiments.no_honest_majority against every liar set and every set of reporters."""
    import itertools

    from agents.experiments import no_honest_majority

    for n, k in ((5, 2), (9, 4), (4, 1), (3, 0)):
        p = no_honest_majority(n, k)
        assert len(p) == n and float(p[0]) == 0.0
        peers = range(1, n)  # member 0 is honest; liars among its peers
        for m in range(1, n):
            hits = total = 0
            for lie in itertools.combinations(peers, k):
                for rep in itertools.combinations(peers, m):
                    total += 1
                    hits += 2 * len(set(lie) & set(rep)) >= m
            assert float(p[m]) == pytest.approx(hits / total), (n, k, m)


@pytest.mark.timeout(300)
def test_detection_study(tmp_path):
    folder = run_experiment("detection", out_dir=tmp_path, progress=False, results_dir=tmp_path)
    data = json.loads((folder / "results.json").read_text())
    rows = {r["attack"]: r for r in data["rows"]}
    for label, r in rows.items():
        if label == "no attack":
            assert r["fpr"] == 0.0
            continue
        assert r["tpr"] >= 0.95 and r["fpr"] <= 0.01, label
        # the fixed state update is never worse than the paper's beta = #excluded weights
        assert r["err_defense"] <= r["err_defense_old"] + 1e-4, label
    alie = rows["StealthyAttack() (ALIE z_max)"]
    assert alie["err_defense"] <= 1.1 * alie["err_mean"]  # the ALIE weakness: fixed (was 1.27x the mean's error)


def test_plans_are_valid_and_runs_shared():
    for name in EXPERIMENTS:
        _, jobs = plan(name, out_dir="/nonexistent")
        assert all(cfg.run_name == run_name(cfg) for _, _, cfg in jobs)
        assert len({(label, seed) for label, seed, _ in jobs}) == len(jobs)
    a = {c.run_name for _, _, c in plan("ablation", out_dir="x")[1] if c.attack == "none"}
    s = {c.run_name for _, _, c in plan("attacks", out_dir="x")[1] if c.attack == "none"}
    assert a == s and len(a) == EXPERIMENTS["ablation"].seeds  # the clean N=5 line is one set of runs
    assert set(STUDIES) == {"attacks_eval", "beta", "detection"}
    with pytest.raises(ValueError, match="unknown experiment"):
        plan("nope")
    with pytest.raises(ValueError, match="match none"):  # --only picks the beta study's scenarios
        run_experiment("beta", out_dir="/nonexistent", only=("cooperative",), progress=False)
    with pytest.raises(ValueError, match="takes none"):
        run_experiment("detection", out_dir="/nonexistent", only=("x",), progress=False)


def test_runs_trained_before_later_fields_keep_their_name_and_are_reused(tmp_path):
    # the committed results files name these runs; fields added to TrainConfig later (dynamics,
    # actions, dynamics_params) at the values those runs computed with change neither name nor reuse
    _, jobs = plan("ablation", out_dir=tmp_path)
    clean = next(cfg for label, seed, cfg in jobs if seed == 0 and cfg.attack == "none")
    assert clean.run_name == "cn5_maddpg_none_clean_e2000_d5df51d3d7__s0"
    run = Path(clean.out_dir) / clean.run_name
    run.mkdir(parents=True)
    old = {k: v for k, v in clean.to_dict().items() if k not in ("dynamics", "actions", "dynamics_params")}
    (run / "config.json").write_text(json.dumps({"train": old}, default=str))
    (run / "summary.json").write_text("{}")
    assert _reusable(clean)
    other = TrainConfig.from_dict({**clean.to_dict(), "sensor_noise": 0.1})
    assert _reusable(other) is False and not run.exists()  # a different config: kept aside, trained again
    assert [p.name.split(".stale-")[0] for p in run.parent.iterdir()] == [clean.run_name]


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_every_experiment_at_quick_size(tmp_path, name):
    folder = run_experiment(name, quick=True, workers=2, out_dir=tmp_path, progress=False, eval_episodes=16)
    _check(folder, name, [s.label for s in EXPERIMENTS[name].settings])


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_beta_study_at_quick_size(tmp_path):
    folder = run_experiment("beta", quick=True, workers=2, out_dir=tmp_path, progress=False)
    data = json.loads((folder / "results.json").read_text())
    assert {r["scenario"] for r in data["rows"]} == {"cooperative_navigation", "predator_prey"}
    clean = [r for r in data["rows"] if r["liars"] == 0]
    assert all(max(r["flags"]) < 0.05 for r in clean)
