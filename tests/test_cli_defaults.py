"""Defaults and help (issue 15): one definition of the paper's attack for demo and sitl, option help without typer's
``<int>``/``<str>``/``<bool>`` labels and with the defaults shown, replay into a run folder by default."""

import re

import typer
from typer.testing import CliRunner

from bridge.cli import app

runner = CliRunner()
COMMANDS = ["train", "eval", "experiment", "policies", "export", "sitl", "gateway", "fly", "replay", "demo"]


def _params(cmd):
    return {p.name: p for p in typer.main.get_command(app).commands[cmd].params}


def test_demo_and_sitl_attack_defaults_are_the_papers_bias_from_one_place():
    import dataclasses

    from bridge.demo import DemoConfig, _resolved_attack_params
    from sim.attacks import BiasAttack, attack_from_dict
    from sim.sitl.cli import parse_attack

    paper = dataclasses.asdict(BiasAttack())
    assert paper == {"mu": 500.0, "sigma": 1000.0}
    for cmd in ("sitl", "demo"):
        d = parse_attack(_params(cmd)["attack"].default)
        assert dataclasses.asdict(attack_from_dict({**d, "malicious": (0,)}).model) == paper, cmd
    assert _resolved_attack_params(DemoConfig()) == paper


def test_option_help_has_no_type_noise_and_shows_defaults():
    for cmd in COMMANDS:
        res = runner.invoke(app, [cmd, "--help"], env={"COLUMNS": "200"})
        assert res.exit_code == 0, (cmd, res.output)
        assert not re.search(r"<(int|str|bool|float|list\[str\]|path)>", res.output), (cmd, res.output)
    res = runner.invoke(app, ["sitl", "--help"], env={"COLUMNS": "200"})
    flat = " ".join(res.output.split())
    assert "default: the .toml mission's n_agents, else 3" in flat and "[default: 14540]" in flat, res.output
    res = runner.invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    assert "rounded up to a multiple of --n-envs" in " ".join(res.output.split())


def test_replay_writes_into_a_run_folder_by_default(tmp_path, monkeypatch):
    from test_bridge_commands import _record_tlog

    tl = _record_tlog(tmp_path / "in.tlog")
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["replay", str(tl)])
    assert res.exit_code == 0, res.output
    (folder,) = (tmp_path / "runs").glob("replay__in__*")
    assert (folder / "consensus.csv").is_file() and (folder / "report.json").is_file()
    assert not (tmp_path / "replay_out").exists()
