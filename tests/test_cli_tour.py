"""The README's quick tour works as written (issue 15): each line of its ``bash`` block is parsed from README.md (so
this test breaks when the README changes) and run as a real ``swarmguard`` process, with only what a test must
change: short durations / episode counts, and free ports in place of PX4's fixed 14540+i (the suite runs beside
other agents' tests)."""

import contextlib
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sim.sitl.net import free_port_block

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def tour_lines() -> list[list[str]]:
    """The ``swarmguard ...`` lines of the README's quick-tour code block, as argv lists (comments dropped)."""
    text = (ROOT / "README.md").read_text()
    sec = text[text.index("## A quick tour"):]
    block = re.search(r"```bash\n(.*?)```", sec, re.S).group(1)
    lines = [shlex.split(ln, comments=True) for ln in block.splitlines() if ln.strip()]
    assert lines and all(ln[0] == "swarmguard" for ln in lines), lines
    return lines


def _tour(cmd: str) -> list[str]:
    found = [ln for ln in tour_lines() if ln[1] == cmd]
    assert len(found) == 1, (cmd, tour_lines())
    return found[0]


def _ports(argv: list[str], base: int) -> list[str]:
    """14540+i -> base+i (single ports and ranges)."""
    return [re.sub(r":(1454\d)(?:-(1454\d))?$", lambda m: f":{base + int(m.group(1)) - 14540}"
                   + (f"-{base + int(m.group(2)) - 14540}" if m.group(2) else ""), a) for a in argv]


def _run(argv, cwd, timeout=300):
    r = subprocess.run([sys.executable, "-m", "bridge.cli", *argv[1:]], cwd=cwd, env=ENV, capture_output=True, text=True,
                       timeout=timeout)
    return r.returncode, r.stdout + r.stderr


@contextlib.contextmanager
def _tour_sitl(tmp_path):
    """The tour's ``sitl`` line as written (free ports, 2x speed) until the block ends, then Ctrl-C: yields (base port,
    its liars, its number of vehicles); checks its start-up lines and its exit code 130."""
    sitl = _tour("sitl")
    n = int(sitl[sitl.index("--vehicles") + 1])
    liars = [int(v) for v in sitl[sitl.index("--byzantine") + 1].split(",")]
    base = free_port_block(n, kind="udp")
    argv = [sys.executable, "-m", "bridge.cli", *sitl[1:], "--udp-remote-base", str(base), "--udp-local-base", "0", "--speedup", "2"]
    proc = subprocess.Popen(argv, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    head: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            head.append(line)

    threading.Thread(target=read, daemon=True).start()
    try:
        t_end = time.monotonic() + 180
        while not any("Ctrl-C" in ln for ln in head) and time.monotonic() < t_end and proc.poll() is None:
            time.sleep(0.2)
        start = "".join(head)
        assert "Ctrl-C" in start, start
        assert f" {n} landmarks" in start, start  # the scenario's landmarks without --mission
        yield base, liars, n
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130


# One SITL for the tour's three terminal-2 lines (each of them starts its own process, as a user would): the SITL is
# the costliest part to start and run, so the lines share one, in the tour's order.
@pytest.mark.timeout(900)  # four processes in a row; beside two CPU hogs each start takes several times its idle time
def test_tour_sitl_gateway_fly_replay_as_written(tmp_path):
    gateway, fly, replay = _tour("gateway"), _tour("fly"), _tour("replay")
    with _tour_sitl(tmp_path) as (base, liars, n):
        # the tour's old pitfall: one gateway port for a swarm that sends each vehicle to its own port -> a warning
        rc, out = _run(["swarmguard", "gateway", f"udpin://127.0.0.1:{base}", "--duration", "10", "--no-live"], tmp_path)
        assert rc == 0, out
        flat = " ".join(out.split())
        mentioned = ", ".join(str(i) for i in range(2, n + 1))
        assert f"warning: peer reports mention sysids [{mentioned}] that this gateway does not hear (it hears [1]" in flat, out
        # the gateway line as written hears every vehicle and names the liars
        rc, out = _run(_ports(gateway, base) + ["--duration", "15", "--no-live"], tmp_path)  # admission without a roster: 10 s was too short beside two CPU hogs
        assert rc == 0, out
        flat = " ".join(out.split())
        assert f"suspects {liars}" in flat, out
        assert "does not hear" not in flat, out
        # fly as written: arms, takes off and flies on the fused estimates until --duration
        rc, out = _run(_ports(fly, base) + ["--duration", "20", "--no-live"], tmp_path)
        assert rc == 0, out
        assert "phases:" in out and "vehicles_failed=0" in out, out
    # replay of the gateway's recorded log, into a run folder
    rc, out = _run(replay, tmp_path)
    assert rc == 0, out
    folders = list((tmp_path / "runs").glob("replay__gw__*"))
    assert len(folders) == 1 and (folders[0] / "consensus.csv").is_file() and (folders[0] / "report.json").is_file(), out


@pytest.mark.slow
def test_tour_train_eval_experiment_as_written(tmp_path):
    train, ev, exp = _tour("train"), _tour("eval"), _tour("experiment")
    i = train.index("--episodes")
    rc, out = _run(train[:i + 1] + ["64"] + train[i + 2:] + ["--no-progress"], tmp_path)
    assert rc == 0, out
    rc, out = _run(ev + ["--episodes", "2"], tmp_path)
    assert rc == 0, out
    rc, out = _run(exp + ["--episodes", "32", "--seeds", "1", "--workers", "1", "--out", str(tmp_path / "exp")], tmp_path, timeout=1200)
    assert rc == 0, out
    assert (tmp_path / "exp" / "fig4a-quick" / "table.md").is_file()
