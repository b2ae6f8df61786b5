"""Ctrl-C / SIGTERM the same way in every long command (issue 15): a real signal to a real ``swarmguard`` process
-> exit status 130, ONE ``interrupted: kept ...`` line, and the outputs written from what was done.

Signals are sent either when the process shows it is running (a bounded wait on its files / output) or, where a
run could finish before the signal lands, by a driver that has the process signal itself at a fixed point of its
work (``os.kill(os.getpid(), ...)``), so no assertion depends on how fast the machine is."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bridge.cli import app

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def _start(args, cwd):
    return subprocess.Popen([sys.executable, "-m", "bridge.cli", *args], cwd=cwd, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(pred, timeout_s, what, proc=None):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the process ended (rc {proc.returncode}) before {what}: {proc.communicate()}")
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _stop(proc, sig, timeout_s=240):
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"no exit {timeout_s} s after {sig!r}: {out}\n{err}")
    return out, err


def _lines(path):
    try:
        with open(path) as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def _one_interrupted_line(out, err):
    lines = [ln for ln in (out + err).splitlines() if ln.startswith("interrupted:")]
    assert len(lines) == 1 and lines[0].startswith("interrupted: kept"), (out, err)
    assert "Traceback" not in err and "Aborted" not in err, err
    return lines[0]


@pytest.mark.parametrize("sig", [pytest.param(signal.SIGINT, marks=pytest.mark.slow), signal.SIGTERM])
def test_train_interrupted_keeps_a_final_checkpoint_that_eval_accepts(tmp_path, sig):
    proc = _start(["train", "--episodes", "1000000", "--n-envs", "4", "--out", str(tmp_path), "--name", "r", "--no-progress",
                   "--no-tensorboard", "--checkpoint-every", "0"], tmp_path)
    try:
        _wait_for(lambda: _lines(tmp_path / "r" / "metrics.csv") >= 3, 180, "two metrics rows", proc)
        out, err = _stop(proc, sig)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, (out, err)
    line = _one_interrupted_line(out, err)
    run = tmp_path / "r"
    assert str(run) in line and "policy.pt" in line
    summ = json.loads((run / "summary.json").read_text())
    assert summ["interrupted"] is True and 8 <= summ["episodes"] < summ["episodes_planned"] == 1000000
    assert (run / "checkpoints" / "policy.pt").is_file() and (run / "learning_curve.png").is_file()
    res = CliRunner().invoke(app, ["eval", str(run), "--episodes", "2"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout.strip().splitlines()[-1])["episodes"] == 2


def test_demo_interrupted_writes_its_run_folder(tmp_path):
    out_dir = tmp_path / "demo"
    proc = _start(["demo", "--duration", "3600", "--no-live", "--speedup", "2", "--vehicles", "3", "--out", str(out_dir)], tmp_path)
    try:
        _wait_for(lambda: _lines(out_dir / "truth.jsonl") >= 40, 240, "the flight", proc)
        out, err = _stop(proc, signal.SIGINT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, (out, err)
    line = _one_interrupted_line(out, err)
    assert str(out_dir) in line
    for name in ("consensus.csv", "demo.png", "summary.json", "traffic.tlog", "truth.jsonl", "gateway_summary.json"):
        assert (out_dir / name).is_file(), name
    summ = json.loads((out_dir / "summary.json").read_text())
    assert summ["interrupted"] is True and summ["cycles"] >= 1
    assert "run folder:" in out and "consensus error" in out  # the plain summary is printed too
    assert not any(ch in out for ch in "┏┃━│")  # no table boxes or live frames into a pipe


@pytest.mark.parametrize("sig", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)])
def test_gateway_interrupted_writes_its_summary(tmp_path, sig):
    summ = tmp_path / "s.json"
    proc = _start(["gateway", "udpin://127.0.0.1:0", "--no-live", "--summary-json", str(summ), "--tlog", str(tmp_path / "g.tlog")], tmp_path)
    seen: list[str] = []

    def read() -> None:
        for line in proc.stderr:
            seen.append(line)

    reader = threading.Thread(target=read, daemon=True)
    try:
        reader.start()
        _wait_for(lambda: any("Ctrl-C to stop" in ln for ln in seen), 180, "the gateway's links line", proc)
        assert seen[0].startswith("swarmguard gateway: starting")
        assert any("listening on UDP 127.0.0.1:" in ln and "Ctrl-C to stop" in ln for ln in seen), seen
        proc.send_signal(sig)
        proc.wait(timeout=120)
        reader.join(30)  # the reader alone reads stderr, to its end
        out, err = proc.stdout.read(), "".join(seen)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, (out, err)
    line = _one_interrupted_line(out, err)
    assert str(summ) in line and str(tmp_path / "g.tlog") in line
    assert json.loads(summ.read_text())["schema"] == "swarmguard.summary/1"


def test_replay_interrupted_writes_the_cycles_so_far(tmp_path):
    from test_bridge_commands import _record_tlog

    tl = _record_tlog(tmp_path / "in.tlog", ticks=60)
    drv = (
        "import os, signal, sys\n"
        "import bridge.cli, bridge.replay as R\n"
        "real = R.replay\n"
        "def replay(*a, on_cycle=None, **k):\n"
        "    n = [0]\n"
        "    def seen(c):\n"
        "        on_cycle(c)\n"
        "        n[0] += 1\n"
        "        if n[0] == 5:\n"
        "            os.kill(os.getpid(), signal.SIGTERM)\n"
        "    return real(*a, on_cycle=seen, **k)\n"
        "R.replay = replay\n"
        f"sys.argv = ['swarmguard', 'replay', {str(tl)!r}, '--out', {str(tmp_path / 'o')!r}]\n"
        "bridge.cli.main()\n"
    )
    r = subprocess.run([sys.executable, "-c", drv], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=240)
    assert r.returncode == 130, (r.stdout, r.stderr)
    line = _one_interrupted_line(r.stdout, r.stderr)
    assert "consensus.csv" in line and "5 cycles" in line
    assert (tmp_path / "o" / "consensus.png").is_file()
    rows = (tmp_path / "o" / "consensus.csv").read_text().splitlines()
    assert len(rows) > 1


@pytest.mark.slow
def test_experiment_interrupted_keeps_finished_runs_and_trains_the_interrupted_one_again(tmp_path):
    from agents.experiments import _finished, _reusable, plan

    out = tmp_path / "exp"
    proc = _start(["experiment", "fig4a", "--quick", "--workers", "1", "--seeds", "1", "--episodes", "1000000", "--out", str(out)],
                  tmp_path)
    try:
        _wait_for(lambda: any(_lines(p) >= 2 for p in out.glob("*/runs/*/metrics.csv")), 240, "the first run's metrics", proc)
        o, e = _stop(proc, signal.SIGINT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, (o, e)
    line = _one_interrupted_line(o, e)
    _, jobs = plan("fig4a", quick=True, seeds=1, episodes=1000000, out_dir=out)
    assert f"0 of {len(jobs)} runs finished" in line, line
    cfgs = [cfg for _, _, cfg in jobs if (Path(cfg.out_dir) / str(cfg.run_name) / "summary.json").exists()]
    assert len(cfgs) == 1 and json.loads((Path(cfgs[0].out_dir) / str(cfgs[0].run_name) / "summary.json").read_text())["interrupted"]
    assert not _finished(cfgs[0]) and not _reusable(cfgs[0])  # the next run trains it again
