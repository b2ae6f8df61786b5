"""Every named experiment at its ``--quick`` size (128 episodes x 2 seeds), end to end.

This is the CI size of the paper's figures: the numbers are a smoke test, not
results, but every setting of every grid must train, be evaluated into the
table and the plot, and come out finite.
"""

from __future__ import annotations

import json
import math

import pytest

from agents.experiments import EXPERIMENTS, REFERENCES, run_experiment


@pytest.mark.timeout(600)
@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_experiment_runs_at_quick_size(tmp_path, name):
    exp = EXPERIMENTS[name]
    folder = run_experiment(name, quick=True, workers=2, out_dir=tmp_path, progress=False)
    assert folder.name == f"{name}-quick"
    data = json.loads((folder / "results.json").read_text())
    res = data["results"]
    assert set(res) == {s.label for s in exp.settings}
    for label, r in res.items():
        assert r["seeds"] == 2 and r["episodes"] >= exp.quick_episodes, label
        assert math.isfinite(r["reward_mean"]) and math.isfinite(r["reward_final"]), label
    for kind in REFERENCES:
        assert data[f"{kind}_policy"] and all(math.isfinite(v) for v in data[f"{kind}_policy"].values())
    table = (folder / "table.md").read_text()
    assert "not run" not in table
    for s in exp.settings:
        row = next(line for line in table.splitlines() if line.startswith(f"| {s.label} |"))
        if s.paper is not None:
            assert f"| {s.paper} |" in row, row  # the paper's number beside ours
        if s.clean_ref is not None:
            assert "%" in row, row  # the gap against the attack-free line
    assert (folder / "curves.png").stat().st_size > 1000
    # 2 seeds x every setting, each a finished run folder with its own checkpoint
    runs = [p for p in (folder / "runs").iterdir() if (p / "summary.json").is_file()]
    assert len(runs) == 2 * len(exp.settings)
    assert all((p / "checkpoints" / "policy.pt").is_file() for p in runs)
