"""``swarmguard demo`` end to end (embedded SITL, gateway, policy loop) and the bridge commands' flag errors."""

import csv
import json

import pytest
from typer.testing import CliRunner

from bridge.cli import app
from bridge.replay import read_tlog, replay
from bridge.gateway import GatewayConfig

runner = CliRunner()


def test_demo_short_run_writes_its_files(tmp_path):
    out = tmp_path / "run"
    res = runner.invoke(app, ["demo", "--vehicles", "4", "--byzantine", "3", "--duration", "6", "--speedup", "2",
                              "--no-live", "--out", str(out), "--seed", "1", "--max-claim-distance", "1e6",
                              "--summary-json", str(tmp_path / "s.json")])
    assert res.exit_code == 0, res.output
    for name in ("config.json", "traffic.tlog", "truth.jsonl", "consensus.csv", "demo.png", "summary.json", "gateway_summary.json"):
        assert (out / name).stat().st_size > 0, name
    s = json.loads((out / "summary.json").read_text())
    assert s["byzantine_sysids"] == [3] and s["suspects_named"] == [3]
    assert s["consensus_err_defense_median_m"] < 0.1 < 1000 < s["consensus_err_mean_median_m"]
    g = json.loads((tmp_path / "s.json").read_text())
    assert g == json.loads((out / "gateway_summary.json").read_text())
    assert g["schema"] == "swarmguard.summary/1" and g["verdict"]["trustworthy_majority"] is True
    assert [x["sysid"] for x in g["suspects"]] == [3] and g["demo"]["suspects_named"] == [3]
    assert {v["sysid"] for v in g["vehicles"] if v["admitted"]} == {1, 2, 3, 4} and g["origin"]["source"] == "config"
    assert set(g["fly"]["phases"]) == {"1", "2", "3", "4"} and g["fly"]["preflight_error"] is None
    assert "swarmguard demo summary" in res.output
    rows = list(csv.DictReader(open(out / "consensus.csv")))
    assert {"t_s", "sysid", "byzantine", "err_defense_m", "err_mean_m"} <= set(rows[0])
    assert {int(r["sysid"]) for r in rows} == {1, 2, 3, 4}
    assert (out / "demo.png").stat().st_size > 20_000
    # the run's tlog holds both directions and replays through the gateway
    recs = read_tlog(out / "traffic.tlog")
    assert len(recs) == s["tlog_records"]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["byzantine_sysids"] == [3]
    rep = replay(out / "traffic.tlog", GatewayConfig(origin=(47.397742, 8.545594, 488.0)))
    assert rep.counters["own_packets"] > 0 and rep.cycles and tuple(s for s, f in zip(rep.cycles[-1].sysids, rep.cycles[-1].suspects) if f) == (3,)


@pytest.mark.parametrize("args,word", [
    (["demo", "--vehicles", "1"], "--vehicles"),
    (["demo", "--defense", "nope"], "--defense"),
    (["demo", "--attack", "bias,mu=x"], "mu"),
    (["demo", "--byzantine", "9"], "--byzantine"),
    (["demo", "--duration", "0"], "--duration"),
    (["demo", "--checkpoint", "/nonexistent/policy.pt", "--duration", "1"], "no checkpoint"),
    (["gateway", "ftp://x:1"], "scheme"),
    (["gateway", "udpin://127.0.0.1:0", "--origin", "1,2"], "--origin"),
    (["gateway", "udpin://127.0.0.1:0", "--defense", "nope"], "defense"),
    (["fly", "x.tlog"], "live links"),
    (["gateway", "/nonexistent/x.tlog", "--duration", "1"], "no such file"),
    (["fly", "udpin://127.0.0.1:0", "--max-speed", "-1"], "max-speed"),
    (["fly", "udpin://127.0.0.1:0", "--checkpoint", "/nonexistent.pt"], "no checkpoint"),
    (["replay", "/nonexistent.tlog"], "no such file"),
])
def test_bad_flags_fail_cleanly(args, word):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert word.replace("_", "-").lower() in res.output.replace("_", "-").lower().replace("\n", ""), res.output


def test_gateway_and_replay_commands_run(tmp_path):
    tl = tmp_path / "g.tlog"
    res = runner.invoke(app, ["gateway", "udpin://127.0.0.1:0", "--duration", "0.5", "--tlog", str(tl), "--csv", str(tmp_path / "g.csv")])
    assert res.exit_code == 0, res.output
    assert tl.exists() and (tmp_path / "g.csv").read_text().startswith("cycle,")
    res = runner.invoke(app, ["replay", str(tl), "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "r" / "replay.csv").exists()
