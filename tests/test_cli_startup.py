"""First output fast (issue 15): ``swarmguard --help`` and every command's file / flag errors come before any heavy
import. Checked on ``sys.modules`` in a fresh interpreter (not on wall time, so the test holds on a loaded machine)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "numba", "pymavlink", "matplotlib", "scipy")

_CODE = """
import json, sys
from typer.testing import CliRunner
from bridge.cli import app
r = CliRunner().invoke(app, json.loads(sys.argv[1]))
print(json.dumps({"rc": r.exit_code, "out": r.output, "heavy": [m for m in json.loads(sys.argv[2]) if m in sys.modules]}))
"""


def _invoke(args):
    p = subprocess.run([sys.executable, "-c", _CODE, json.dumps(args), json.dumps(HEAVY)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_help_imports_nothing_heavy():
    r = _invoke(["--help"])
    assert r["rc"] == 0 and "swarmguard" in r["out"] and r["heavy"] == [], r


@pytest.mark.parametrize("args,names", [
    (["replay", "/nonexistent.tlog"], "/nonexistent.tlog"),
    (["gateway", "/nonexistent.tlog", "--no-live"], "/nonexistent.tlog"),
    (["gateway", "udpin://127.0.0.1:0", "--mission", "/nonexistent.plan"], "--mission /nonexistent.plan"),
    (["fly", "udpin://127.0.0.1:0", "--checkpoint", "/nonexistent.pt"], "--checkpoint /nonexistent.pt"),
    (["demo", "--checkpoint", "/nonexistent.pt"], "--checkpoint /nonexistent.pt"),
    (["sitl", "--mission", "/nonexistent.plan"], "--mission /nonexistent.plan"),
    (["train", "--mission", "/nonexistent.toml"], "--mission /nonexistent.toml"),
    (["eval", "/nonexistent_run"], "/nonexistent_run"),
    (["export", "/nonexistent_run"], "/nonexistent_run"),
])
def test_bad_file_is_an_error_before_any_heavy_import(args, names):
    r = _invoke(args)
    assert r["rc"] == 2, r
    assert r["heavy"] == [], r
    lines = [ln for ln in r["out"].splitlines() if ln.strip()]
    err = [ln for ln in lines if ln.startswith("error: ")]
    assert len(err) == 1 and names in err[0] and "no such file" in err[0], r
    assert not any(ln.lower().startswith("error:") and not ln.startswith("error: ") for ln in lines), r


def test_train_mission_takes_the_setting_from_the_scenario_file_and_refuses_clashing_flags(tmp_path):
    from typer.testing import CliRunner

    from bridge.cli import app

    toml = str(ROOT / "mission_files" / "coop_nav_n9_bias_paper.toml")
    r = CliRunner().invoke(app, ["train", "--mission", toml, "--agents", "3"])
    assert r.exit_code == 2 and "sets --agents: leave it out" in " ".join(r.output.split()), r.output
    r = CliRunner().invoke(app, ["train", "--mission", toml, "--episodes", "8", "--n-envs", "4", "--no-progress", "--no-tensorboard",
                                 "--out", str(tmp_path), "--name", "m"])
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())["train"]
    assert (cfg["scenario"], cfg["agents"], cfg["attack"], cfg["malicious"], cfg["max_cycles"]) == ("cooperative_navigation", 9, "bias", 3, 25)
    assert cfg["attack_params"] == {"mu": 500.0, "sigma": 1000.0}
    assert json.loads((tmp_path / "m" / "summary.json").read_text())["episodes_planned"] == 8
