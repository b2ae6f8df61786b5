"""Output that pipes well (issue 15): no live frames or boxes when the output is not a terminal, one error prefix,
exit 2 for input errors, bind errors that name the port, a TCP client link that does not say "listening"."""

import socket
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from bridge.cli import app
from bridge_harness import ORIGIN

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
BOX = "┏┃━│└┗"


def test_gateway_on_a_tlog_piped_prints_plain_lines(tmp_path):
    from test_bridge_commands import _record_tlog

    tl = _record_tlog(tmp_path / "in.tlog")
    origin = ",".join(str(x) for x in ORIGIN)
    res = runner.invoke(app, ["gateway", str(tl), "--tlog-speed", "0", "--sysids", "1-4", "--origin", origin])  # --live is the default
    assert res.exit_code == 0, res.output
    assert not any(ch in res.output for ch in BOX), res.output  # no live frame into a pipe
    assert f"reading {tl}" in res.output and "listening" not in res.output
    assert "suspects [3]" in res.output
    assert all(len(ln) < 400 for ln in res.output.splitlines())


def test_gateway_bind_error_names_the_port_and_exits_2():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        res = runner.invoke(app, ["gateway", f"udpin://127.0.0.1:{port}", "--no-live", "--duration", "1"])
    assert res.exit_code == 2, res.output
    line = [ln for ln in res.output.splitlines() if ln.startswith("error: ")]
    assert len(line) == 1 and f"127.0.0.1:{port}" in line[0], res.output


def test_sitl_bind_error_names_the_port_and_exits_2():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "bridge.cli", "sitl", "-n", "1", "--udp-local-base", str(port), "--duration", "1"],
                           cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 2, r.stdout + r.stderr
    line = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert len(line) == 1 and f"cannot bind udp 127.0.0.1:{port} (sysid 1)" in line[0], r.stderr


def test_tcp_client_link_does_not_say_listening():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        port = srv.getsockname()[1]
        res = runner.invoke(app, ["gateway", f"tcp://127.0.0.1:{port}", "--no-live", "--duration", "1"])
    assert res.exit_code == 0, res.output
    assert f"connected to TCP 127.0.0.1:{port}" in res.output and "listening" not in res.output, res.output


def test_port_ranges_expand_to_one_link_per_port():
    from bridge.commands import expand_urls

    assert expand_urls(["udpin://127.0.0.1:14540-14542", "x.tlog"]) == [
        "udpin://127.0.0.1:14540", "udpin://127.0.0.1:14541", "udpin://127.0.0.1:14542", "x.tlog"]
    res = runner.invoke(app, ["gateway", "udpin://127.0.0.1:14545-14540", "--no-live"])
    assert res.exit_code == 2 and "port range" in res.output, res.output
