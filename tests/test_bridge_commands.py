"""The ``gateway`` and ``fly`` commands: ``--summary-json`` on .tlog input, usage errors (exit 2) before anything
starts, and a real ``swarmguard fly`` process against the SITL stopped by SIGINT / SIGTERM (exit 130, vehicles
left in a hold mode or landing, the summary written)."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from agents.checkpoint import save_checkpoint
from agents.networks import AgentMLP
from bridge.cli import app
from bridge.gateway import GatewayConfig
from bridge.replay import replay
from bridge_harness import ORIGIN, encoder, record_tlog
from sim.sitl import SitlConfig, SitlThread

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


_record_tlog = record_tlog  # (the name the CLI tests import from here)


def test_gateway_summary_json_on_a_tlog(tmp_path):
    tl = _record_tlog(tmp_path / "in.tlog")
    out = tmp_path / "s.json"
    origin = ",".join(str(x) for x in ORIGIN)
    res = runner.invoke(app, ["gateway", str(tl), "--tlog-speed", "0", "--sysids", "1-4", "--origin", origin, "--no-live",
                              "--summary-json", str(out)])
    assert res.exit_code == 0, res.output
    s = json.loads(out.read_text())
    assert s["schema"] == "swarmguard.summary/1" and s["origin"]["source"] == "config"
    assert s["verdict"]["trustworthy_majority"] is True and [x["sysid"] for x in s["suspects"]] == [3]
    assert s["members"] == [1, 2, 3, 4] and all(v["admitted"] and v["reporter"] and v["position_ned_m"] for v in s["vehicles"])
    assert s["identity"] == {"available": False} or "counters" in s["identity"]
    rep = replay(tl, GatewayConfig(sysids=(1, 2, 3, 4), origin=ORIGIN))
    assert s["cycles"] == len(rep.cycles) == rep.gateway.counters["cycles"] and s["counters"] == rep.gateway.counters
    assert s["landmarks"] and all(len(lm["reference_ned_m"]) == 3 for lm in s["landmarks"])
    assert "suspects [3]" in res.output


@pytest.mark.parametrize("extra,word", [
    (["--sysids", "1-3"], "trained for 2 agents, the swarm has 3"),
    (["--mission", "mission_files/coop_nav_n3.toml"], "trained for 2 agents, the swarm has 3"),
    (["--telemetry-timeout", "0"], "--telemetry-timeout"),
    (["--sysids", "0"], "sysids"),
    (["--max-claim-distance", "-1"], "--max-claim-distance"),
    (["--mission", "/nonexistent.plan"], "--mission"),
])
def test_fly_usage_errors_exit_2_before_anything_starts(tmp_path, extra, word):
    ck = str(save_checkpoint(tmp_path / "ck.pt", AgentMLP(2, 12, 5), {"scenario": "cooperative_navigation"}))
    res = runner.invoke(app, ["fly", "udpin://127.0.0.1:0", "--checkpoint", ck, "--no-live", "--duration", "1", *extra], catch_exceptions=False)
    assert res.exit_code == 2, res.output
    assert word.lower() in " ".join(res.output.lower().split()), res.output
    assert "listening" not in res.output


def test_fly_checkpoint_observation_size_mismatch_exits_2(tmp_path):
    ck = str(save_checkpoint(tmp_path / "ck.pt", AgentMLP(2, 10, 5), {"scenario": "cooperative_navigation"}))
    res = runner.invoke(app, ["fly", "udpin://127.0.0.1:0", "--checkpoint", ck, "--no-live"])
    assert res.exit_code == 2 and "observation size" in " ".join(res.output.split()), res.output


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout_s: float, what: str):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.parametrize("sig,land", [(signal.SIGINT, False), (signal.SIGTERM, True)])
def test_fly_process_interrupted_leaves_the_vehicles_safe(tmp_path, sig, land):
    """A real ``swarmguard fly`` process flying 3 SITL vehicles (PX4 flavour, UDP): SIGINT -> every vehicle brakes
    and holds (AUTO_LOITER); SIGTERM with ``--land-on-exit`` -> every vehicle lands; exit status 130 and the
    summary JSON written with what the exit did."""
    port = _free_udp_port()
    summ = tmp_path / "s.json"
    args = [sys.executable, "-m", "bridge.cli", "fly", f"udpin://127.0.0.1:{port}", "--sysids", "1-3", "--no-live",
            "--time-scale", "2", "--summary-json", str(summ), "--tlog", str(tmp_path / "f.tlog")] + (["--land-on-exit"] if land else [])
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        cfg = SitlConfig(n_vehicles=3, speedup=2.0, udp_remote_base=port, udp_remote_stride=0, udp_local_base=0,
                         landmarks_ned_m=((8.0, 0.0, -2.5), (0.0, 8.0, -2.5), (-8.0, 0.0, -2.5)))
        with SitlThread(cfg) as sitl:
            modes = lambda: sitl.call(lambda srv: [(v.main_mode, v.sub_mode, bool(v.armed)) for v in srv.swarm.vehicles])  # noqa: E731
            _wait(lambda: all(m_ == 6 and a for m_, _, a in modes()), 120.0, "all three vehicles flying in OFFBOARD")
            proc.send_signal(sig)
            out, _ = proc.communicate(timeout=180)
            final = modes()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, out
    want = (4, 6) if land else (4, 3)  # PX4 AUTO_LAND / AUTO_LOITER
    assert [(m_, s_) for m_, s_, _ in final] == [want] * 3, (final, out)
    s = json.loads(summ.read_text())
    ex = s["fly"]["exit"]
    assert ex["reason"].startswith("interrupted") and set(ex["vehicles"]) == {"1", "2", "3"}
    assert all("acknowledged" in d and ("LAND" in d) == land for d in ex["vehicles"].values()), ex
    assert "exit, sysid 1:" in out and out.count("interrupted: kept") == 1 and str(summ) in out
