"""The live map's server and frames (bridge/web.py) without a browser: frames from real SITL bytes through the gateway,
bounded buffers, the read-only HTTP surface (methods, paths, Host, loopback binding) over real loopback sockets, and
pages connecting and disconnecting (abruptly, slowly, too many) while frames keep coming."""

import json
import math
import re
import socket
import threading
import time
import urllib.request

import pytest

from bridge.gateway import Gateway, GatewayConfig
from bridge.links import Decoder
from bridge.replay import TlogWriter, replay
from bridge.web import FRAME_SCHEMA, FrameBuffer, MapFeed, MapServer, WebConfig, WebError, check_bind, parse_web_addr
from bridge_harness import ORIGIN, encoder
from sim.attacks import AttackConfig, BiasAttack
from sim.sitl import SitlConfig, Swarm

LIARS = (3,)


def _swarm_bytes(n=4, ticks=30):
    """(t_s, packet) of the SITL swarm's real bytes, socket-free, liar sysid 3 under a 50 m bias."""
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=((6.0, 1.0, -2.5), (-5.0, 4.0, -2.5)), byzantine=LIARS,
                     attack=AttackConfig(BiasAttack(5.0, 1.0), malicious=tuple(s - 1 for s in LIARS)))
    sw = Swarm(cfg)
    encs = [encoder(i + 1) for i in range(n)]
    out = []
    for k in range(2 * ticks):
        t = k * 0.05 + 1e-9
        for i, msg in sw.tick(t):
            out.append((t, bytes(msg.pack(encs[i]))))
            encs[i].seq = (encs[i].seq + 1) % 256
    return out


def _get(url, method="GET", headers=None):
    req = urllib.request.Request(url, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.headers, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers, e.read()


def _raw(port, request: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(request)
        data = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return data


def _wait(cond, timeout_s=20.0, what="condition"):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_addresses_and_loopback_rule():
    assert parse_web_addr("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_web_addr(":0") == ("127.0.0.1", 0)
    assert parse_web_addr("[::1]:9") == ("::1", 9)
    for bad in ("8765", "host:x", "127.0.0.1:70000", ""):
        with pytest.raises(WebError, match="--web-addr"):
            parse_web_addr(bad)
    assert check_bind("127.0.0.1", False) is None and check_bind("localhost", False) is None and check_bind("::1", False) is None
    for host in ("0.0.0.0", "192.168.1.5", "example.org", "::"):
        with pytest.raises(WebError, match="--web-allow-remote"):
            check_bind(host, False)
        assert "anyone" in check_bind(host, True)
    with pytest.raises(WebError, match="--web-allow-remote"):
        MapServer(WebConfig(host="0.0.0.0", port=0))
    with pytest.raises(WebError, match="snapshot_hz"):
        WebConfig(snapshot_hz=0)


def test_frame_buffer_is_bounded():
    live = FrameBuffer(history_s=2.0, max_frames=50, max_bytes=1 << 16, window=True)
    for k in range(200):
        live.append(k * 0.1, b"x" * 100)
    seqs, ts = live.timeline()
    assert len(seqs) <= 21 and ts[-1] - ts[0] <= 2.0 and seqs[-1] == 199 and live.dropped == 200 - len(seqs)
    by_bytes = FrameBuffer(history_s=1e6, max_frames=10_000, max_bytes=1 << 16, window=True)
    for k in range(100):
        by_bytes.append(k, b"y" * 2000)
    assert by_bytes.nbytes <= 1 << 16 and by_bytes.last_seq() == 99
    rep = FrameBuffer(max_frames=64, max_bytes=1 << 20, window=False)  # a replay: thinned, the whole span kept
    for k in range(1000):
        rep.append(float(k), b"%d" % k)
    seqs, ts = rep.timeline()
    assert len(seqs) <= 64 and ts[0] == 0.0 and ts[-1] == 999.0 and rep.thinned > 0
    assert json.loads(b"[" + b",".join(rep.get(seqs[3], 2)) + b"]") == seqs[3:5] and rep.get(seqs[-1] + 1, 5) == []


def test_replay_frames_show_the_liar_and_the_claims(tmp_path):
    path = tmp_path / "s.tlog"
    t0 = 1_700_000_000_000_000
    with TlogWriter(path) as w:
        for t, pkt in _swarm_bytes():
            w.write(t0 + int(t * 1e6), pkt)
    buf = FrameBuffer(window=False)
    feed = MapFeed(buf, mode="replay", snapshot_hz=5.0)
    res = replay(path, GatewayConfig(sysids=(1, 2, 3, 4), origin=ORIGIN), on_cycle=feed.on_cycle)
    assert len(res.cycles) >= 25
    seqs, ts = buf.timeline()
    # at most 5 frames per second of the log's clock, at least one per 0.2 s + a cycle
    span = ts[-1] - ts[0]
    assert 2 <= len(seqs) <= 5 * span + 2 and all(b - a >= 0.2 - 1e-6 for a, b in zip(ts, ts[1:]))
    fr = json.loads(buf.latest()[2])
    assert fr["schema"] == FRAME_SCHEMA and fr["mode"] == "replay" and fr["seq"] == seqs[-1]
    c = fr["cycle"]
    assert c["sysids"] == [1, 2, 3, 4] and c["entities"][:4] == ["veh1", "veh2", "veh3", "veh4"]
    assert [s for s, f in zip(c["sysids"], c["suspects"]) if f] == [3]
    assert [v["sysid"] for v in fr["vehicles"] if v["suspect"]] == [3]
    E = len(c["entities"])
    assert len(c["claims"]) == 4 and all(len(row) == E for row in c["claims"])
    # the liar's claims are off by the bias (tens of metres), the honest ones on the median; the defense stays put
    ref = c["reference"][0]
    off = [((p[0] - ref[0]) ** 2 + (p[1] - ref[1]) ** 2) ** 0.5 for p in (row[0] for row in c["claims"]) if p]
    assert max(off) > 10 and sorted(off)[1] < 0.5
    assert all(v["pos_ned_m"] is not None for v in fr["vehicles"])


def _live_gateway_feeder(srv, stop, n_ticks=None):
    """Drive a Gateway socket-free from the SITL's bytes (repeating them with shifted times) and the feed's tick on
    this thread, as the Edge would; returns the thread."""
    pkts = _swarm_bytes(ticks=40)
    gw = Gateway(GatewayConfig(sysids=(1, 2, 3, 4), origin=ORIGIN))
    feed = srv.feed(gw)

    def run():
        dec = Decoder()
        base = 0.0
        while not stop.is_set():
            for t, pkt in pkts:
                for msg in dec.feed(pkt, datagram=True):
                    gw.handle(msg, base + t)
                    feed.handle(msg, base + t)
                feed.tick(base + t)
                if stop.is_set():
                    return
                time.sleep(0.0005)
            base += pkts[-1][0] + 0.05
            dec = Decoder()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, gw, feed


def test_server_is_read_only_and_serves_no_files(tmp_path):
    stop = threading.Event()
    with MapServer(WebConfig(port=0, snapshot_hz=20.0)) as srv:
        th, gw, feed = _live_gateway_feeder(srv, stop)
        try:
            base = srv.url
            assert base.startswith("http://127.0.0.1:")
            st, h, body = _get(base)
            assert st == 200 and b"/app.js" in body and "text/html" in h["Content-Type"]
            assert "default-src 'none'" in h["Content-Security-Policy"]
            for asset in ("app.js", "app.css"):
                assert _get(base + asset)[0] == 200
            assert b"http://" not in _get(base + "app.js")[2] and b"https://" not in _get(base)[2]  # nothing from elsewhere
            _wait(lambda: json.loads(_get(base + "state.json")[2])["frame"] is not None, what="a frame")
            _wait(lambda: json.loads(_get(base + "state.json")[2])["frame"]["cycle"] is not None, what="a fused cycle")
            state = json.loads(_get(base + "state.json")[2])
            assert state["schema"] == FRAME_SCHEMA and state["meta"]["mode"] == "live"
            assert {v["sysid"] for v in state["frame"]["vehicles"]} == {1, 2, 3, 4}
            tl = json.loads(_get(base + "timeline.json")[2])
            assert len(tl["seq"]) == len(tl["t_s"]) >= 1
            frames = json.loads(_get(base + f"frames.json?start={tl['seq'][0]}&count=500")[2])
            assert 1 <= len(frames) <= 200 and frames[0]["seq"] == tl["seq"][0]
            assert _get(base + "frames.json?start=x")[0] == 400
            for method in ("POST", "PUT", "DELETE", "PATCH", "OPTIONS"):
                st, h, _ = _get(base + "state.json", method=method)
                assert st == 405 and h["Allow"] == "GET, HEAD", method
            port = srv.port
            for path in (b"/../../etc/passwd", b"/%2e%2e/%2e%2e/etc/passwd", b"/app.js/../../../etc/passwd", b"/web_assets/app.js",
                         b"//etc/passwd", b"/bridge/web.py", b"/..%2fweb.py"):
                resp = _raw(port, b"GET " + path + b" HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
                status = int(resp.split(b" ", 2)[1])
                assert status in (400, 404) and b"root:" not in resp and b"import" not in resp, (path, resp[:200])
            resp = _raw(port, b"GET /state.json HTTP/1.1\r\nHost: attacker.example:80\r\nConnection: close\r\n\r\n")
            assert resp.startswith(b"HTTP/1.1 421")  # DNS rebinding: a loopback-bound map answers loopback names only
            resp = _raw(port, b"POST /events HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 4\r\nConnection: close\r\n\r\nstop")
            assert resp.startswith(b"HTTP/1.1 405")
            assert srv.counters["rejected_method"] >= 6 and srv.counters["rejected_host"] == 1
        finally:
            stop.set()
            th.join(10)
    assert feed.errors == 0


def _open_stream(port):
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n")
    return s


def _read_events(s, n_frames, timeout_s=20.0):
    data = b""
    end = time.monotonic() + timeout_s
    while data.count(b"event: frame") < n_frames and time.monotonic() < end:
        data += s.recv(65536)
    return data


def test_pages_connect_and_disconnect_while_the_gateway_runs():
    stop = threading.Event()
    with MapServer(WebConfig(port=0, snapshot_hz=20.0, max_clients=6)) as srv:
        th, gw, feed = _live_gateway_feeder(srv, stop)
        try:
            port = srv.port
            for round_ in range(3):
                socks = [_open_stream(port) for _ in range(5)]
                for s in socks[:3]:  # these read a few frames, then vanish mid-stream
                    data = _read_events(s, 2)
                    assert b"text/event-stream" in data and data.count(b"event: frame") >= 2
                    frame = json.loads(data.split(b"event: frame\ndata: ")[1].split(b"\n\n")[0])
                    assert frame["schema"] == FRAME_SCHEMA
                for s in socks[:2]:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")  # RST
                    s.close()
                _wait(lambda: srv.counters["events_clients"] <= 4, what="the reset pages to be dropped")
                extra = [_open_stream(port) for _ in range(4)]  # 3 + 4 open: one over the limit (6)
                busy = [s for s in extra if b"503" in s.recv(200)[:20]]
                assert len(busy) >= 1
                for s in socks[2:] + extra:  # the rest close normally (two never read a byte)
                    s.close()
                _wait(lambda: srv.counters["events_clients"] == 0, what="every page to be gone")
            n0 = feed.frames
            _wait(lambda: feed.frames > n0 + 3, what="frames after the pages left")
            st, _, body = _get(srv.url + "state.json")
            assert st == 200 and json.loads(body)["frame"]["seq"] >= n0
            assert srv.counters["events_opened"] == srv.counters["events_closed"] >= 15 and srv.counters["rejected_busy"] >= 3
        finally:
            stop.set()
            th.join(10)
    assert feed.errors == 0 and th.is_alive() is False


def test_server_stops_cleanly_with_a_page_open():
    srv = MapServer(WebConfig(port=0))
    srv.start()
    s = _open_stream(srv.port)
    assert b"200 OK" in s.recv(200)
    srv.close(timeout_s=10)
    assert srv._thread is None
    s.settimeout(10)
    rest = b""
    try:
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            rest += chunk
    except (ConnectionError, socket.timeout):
        pass
    s.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", srv.port), timeout=2).close()


def test_port_in_use_is_a_clear_error():
    with MapServer(WebConfig(port=0)) as a:
        b = MapServer(WebConfig(port=a.port))
        with pytest.raises(WebError, match="--web-addr"):
            b.start()


def test_web_flags_refuse_a_remote_or_bad_address_before_anything_starts(tmp_path):
    """The CLI's --web-addr: a non-loopback address without --web-allow-remote, or not HOST:PORT, is a usage error
    (exit 2, the flag named); nothing binds."""
    from typer.testing import CliRunner

    from bridge.cli import app

    log = tmp_path / "s.tlog"
    with TlogWriter(log) as w:
        for t, pkt in _swarm_bytes(ticks=5):
            w.write(1_700_000_000_000_000 + int(t * 1e6), pkt)
    runner = CliRunner()
    for cmd in (["gateway", str(log), "--no-live"], ["replay", str(log), "--out", str(tmp_path / "r")]):
        r = runner.invoke(app, [*cmd, "--web", "--web-addr", "0.0.0.0:0"])
        assert r.exit_code == 2 and "--web-allow-remote" in r.output, r.output
        r = runner.invoke(app, [*cmd, "--web", "--web-addr", "nowhere"])
        assert r.exit_code == 2 and "--web-addr" in r.output, r.output


def _map_url(proc, logf) -> str:
    """The live map's URL as the CLI process prints it (waits up to 120 s; fails if the process exits first)."""
    url = None

    def started():
        nonlocal url
        logf.seek(0)
        m = re.search(rb"live map: (http://127\.0\.0\.1:\d+/)", logf.read())
        url = m.group(1).decode() if m else None
        return url is not None or proc.poll() is not None

    _wait(started, 120, "the live map's URL")
    assert url, "no live map URL"
    return url


def _cli_process(args, tmp_path, name):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1",
               PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    logf = open(tmp_path / f"{name}.log", "w+b")
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", *args], cwd=tmp_path, env=env, stdout=logf, stderr=subprocess.STDOUT)
    return proc, logf


def test_gateway_web_serves_the_live_state_of_its_links(tmp_path):
    """``swarmguard gateway LOG --web``: the gateway's own process serves /state.json with its links' vehicles, the named
    liar and link health, while the .tlog link plays (slowed 20 x, so the run outlasts the checks; stopped by Ctrl-C)."""
    import signal

    log = tmp_path / "s.tlog"
    with TlogWriter(log) as w:
        for t, pkt in _swarm_bytes():
            w.write(1_700_000_000_000_000 + int(t * 1e6), pkt)
    proc, logf = _cli_process(["gateway", str(log), "--tlog-speed", "0.05", "--no-live", "--sysids", "1-4",
                               "--origin", "47.397742,8.545594,488", "--web", "--web-addr", "127.0.0.1:0"], tmp_path, "gateway")
    try:
        url = _map_url(proc, logf)
        got = {}

        def named():
            st, _, body = _get(url + "state.json")
            fr = json.loads(body)["frame"] if st == 200 else None
            if fr and fr["cycle"] and [v["sysid"] for v in fr["vehicles"] if v["suspect"]] == [3]:
                got.update(fr)
                return True
            return proc.poll() is not None

        _wait(named, 120, "a frame naming sysid 3")
        assert got, "the gateway ended before a frame named the liar"
        assert {v["sysid"] for v in got["vehicles"]} == {1, 2, 3, 4} and got["mode"] == "live"
        assert got["origin"]["source"] == "config" and len(got["links"]) == 1 and got["links"][0]["rx_ok"] > 0
        assert got["identity"]["available"] is True
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(60)
        except Exception:
            proc.kill()
            rc = proc.wait(10)
        logf.seek(0)
        out = logf.read().decode(errors="replace")
    assert rc == 130 and "interrupted: kept" in out, out  # the gateway's exit status after Ctrl-C


def test_fly_web_serves_the_flight_it_commands(tmp_path):
    """``swarmguard fly ... --web``: the fly process (a real child process) flies the project's SITL (ArduPilot flavour,
    two vehicles on real loopback TCP, in this test's process) with the scripted policy and serves /state.json from its
    own gateway while it flies: the page's title is fly's, both vehicles are there with positions from their own
    telemetry, and those positions climb to the takeoff altitude and move (fly commands them). Every wait is bounded by
    an outcome (generous: a loaded machine only makes it slower); stopped by Ctrl-C, which fly answers with its exit
    sequence (brake and hold) and status 130."""
    import signal

    from sim.sitl import SitlThread

    scfg = SitlConfig(n_vehicles=2, autopilot="ardupilot", tcp_base=0, landmarks_ned_m=((6.0, 2.0, -2.5), (-5.0, 4.0, -2.5)))
    with SitlThread(scfg) as sitl:
        urls = [f"tcp://127.0.0.1:{p}" for p in sitl.ports]
        proc, logf = _cli_process(["fly", *urls, "--policy", "scripted", "--sysids", "1-2", "--no-live",
                                   "--web", "--web-addr", "127.0.0.1:0"], tmp_path, "fly")
        try:
            url = _map_url(proc, logf)
            frames = []

            def flying():
                st, _, body = _get(url + "state.json")
                if st != 200:
                    return proc.poll() is not None
                doc = json.loads(body)
                fr = doc["frame"]
                if fr and all(v["pos_ned_m"] is not None for v in fr["vehicles"]) and len(fr["vehicles"]) == 2:
                    frames.append((doc["meta"], fr))
                    up = [-v["pos_ned_m"][2] for v in fr["vehicles"]]
                    first = {v["sysid"]: v["pos_ned_m"] for v in frames[0][1]["vehicles"]}
                    moved = [math.dist(v["pos_ned_m"][:2], first[v["sysid"]][:2]) for v in fr["vehicles"]]
                    if min(up) > 1.5 and min(moved) > 0.5:
                        return True
                return proc.poll() is not None

            _wait(flying, 240, "both vehicles airborne and moving on /state.json")
            assert frames and proc.poll() is None, "fly ended before /state.json showed the swarm flying"
            meta, fr = frames[-1]
            assert meta["mode"] == "live" and meta["title"] == "swarmguard fly", meta
            assert {v["sysid"] for v in fr["vehicles"]} == {1, 2} and fr["mode"] == "live"
            assert min(-v["pos_ned_m"][2] for v in fr["vehicles"]) > 1.5, fr["vehicles"]
            assert len(fr["links"]) == 2 and all(lk["rx_ok"] > 0 and lk["tx_packets"] > 0 for lk in fr["links"]), fr["links"]
            o = fr["origin"]  # no --origin given: fly's gateway took a vehicle's home (never 0,0)
            assert o is not None and abs(o["lat_deg"] - scfg.home_lat_deg) < 1e-3 and abs(o["lon_deg"] - scfg.home_lon_deg) < 1e-3, o
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
            try:
                rc = proc.wait(90)
            except Exception:
                proc.kill()
                rc = proc.wait(10)
            logf.seek(0)
            out = logf.read().decode(errors="replace")
    assert rc == 130 and "interrupted" in out, out  # fly's exit status after Ctrl-C
    assert "exit, sysid 1:" in out and "exit, sysid 2:" in out, out  # fly's exit sequence ran
