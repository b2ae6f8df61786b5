"""Gateway at wire speed: fused cycles/s, per-cycle latency and CPU share, N in {9, 32, 100}.

The bytes are real: the project's SITL state machines (``sim.sitl.Swarm``, N vehicles, N
landmarks, 40 % liars under the paper's bias, 10 Hz peer reports, 20 Hz telemetry) tick
socket-free and every message is encoded per vehicle with pymavlink. The same bytes go
through :class:`bridge.links.Decoder` + :class:`bridge.gateway.Gateway` two ways, in
interleaved rounds of one run:

- ours: the default config (``GatewayConfig.kernels=True``: each cycle's fusion, baseline,
  verdict flags and residual scores in the compiled kernels, ``agents.consensus.kernels``);
- baseline: the same gateway with ``kernels=False`` (the torch fusion and scoring, the
  gateway before issue 11).

Figures per N (median over rounds, range [min, max]):

- ``cycles_per_s``: fused cycles per second of wall time for the whole stream (decode,
  reassembly, admission, fusion, scoring);
- ``fuse_ms_p50`` / ``fuse_ms_p99``: one cycle's fusion (``Gateway._fuse``: claims flushed
  into the layout, median, state update, baseline, verdict, scores, the CycleResult);
- ``packets_per_s_vs_raw_parse``: the whole gateway's packets/s against pymavlink's raw
  parse of the same bytes alone (issue 11's second baseline, same rounds);
- ``cpu_share``: the process CPU time the whole stream took divided by the stream's
  simulated duration (cycles / 10 Hz): the share of one core the gateway needs to keep up
  with N vehicles x 10 Hz (1.0 = a full core).

And ``latency_9x50Hz``: 9 vehicles x 50 Hz of the live SITL (another process, UDP) recorded by a
plain receiver, replayed at the recorded arrival times through both configs: p50 / p99 ms from
a report's arrival to the fused estimate that includes it (the recorded wait for the tick's other
reports + the wall time of the processing), issue 11's target p99 <= 1 ms.

    python bench/gateway_rate.py --quick      # ~2-4 min on a loaded 2-core machine
    python bench/gateway_rate.py --web --quick  # the live map's cost: cycles/s with and without a connected page
    python bench/gateway_rate.py --profile 100  # cProfile of the N = 100 stream: where the time goes
    python bench/gateway_rate.py --cold-compile --quick  # numba's first compile (empty cache): all kernels vs the gateway's
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

import numpy as np
import torch

RATE_HZ = 10.0


def make_bytes(n: int, cycles: int, seed: int = 0) -> tuple[list[tuple[float, bytes]], tuple[float, float, float]]:
    """``(t, packet)`` for ``cycles`` report cycles of an N-vehicle swarm, and the home."""
    from bridge.links import dialect
    from sim.attacks import AttackConfig, BiasAttack
    from sim.sitl import SitlConfig, Swarm

    m = dialect()
    g = torch.Generator().manual_seed(seed)
    lms = tuple(tuple(float(v) for v in row) for row in torch.cat([(torch.rand(n, 2, generator=g) * 2 - 1) * 10.0, torch.full((n, 1), -2.5)], 1))
    k = int(0.4 * n + 0.5)
    liars = tuple(range(2, 2 + k))
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=lms, byzantine=liars, attack=AttackConfig(BiasAttack(), malicious=tuple(s - 1 for s in liars)),
                     seed=seed, peer_report_rate_hz=RATE_HZ, telemetry_rate_hz=2 * RATE_HZ)
    sw = Swarm(cfg)
    encs = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(n)]
    out: list[tuple[float, bytes]] = []
    for step in range(2 * cycles):
        t = step * 0.5 / RATE_HZ
        for i, msg in sw.tick(t):
            out.append((t, bytes(msg.pack(encs[i]))))
            encs[i].seq = (encs[i].seq + 1) % 256
    return out, (cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)


def run_gateway(pkts: list[tuple[float, bytes]], origin, n: int, kernels: bool) -> dict:
    """One pass of the stream through a fresh decoder + gateway -> wall s, CPU s, cycles, per-cycle fuse s."""
    from bridge.gateway import Gateway, GatewayConfig
    from bridge.links import Decoder

    dec = Decoder()
    gw = Gateway(GatewayConfig(origin=origin, sysids=tuple(range(1, n + 1)), kernels=kernels))  # the roster
    fuse: list[float] = []
    orig = gw._fuse

    def timed(now: float):
        t = time.perf_counter()
        r = orig(now)
        if r:
            fuse.append(time.perf_counter() - t)
        return r

    gw._fuse = timed  # type: ignore[method-assign]  (measurement hook)
    c0, t0 = time.process_time(), time.perf_counter()
    for t, data in pkts:
        for msg in dec.feed(data, datagram=True):
            gw.handle(msg, t)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"wall_s": wall, "cpu_s": cpu, "cycles": len(fuse), "fuse_s": fuse}


def time_parse(pkts: list[tuple[float, bytes]]) -> float:
    """Seconds pymavlink's raw parser (robust parsing, one ``parse_buffer`` per packet) takes for the stream."""
    from bridge.links import dialect

    p = dialect().MAVLink(None, srcSystem=255, srcComponent=190)
    p.robust_parsing = True
    t0 = time.perf_counter()
    for _, data in pkts:
        p.parse_buffer(data)
    return time.perf_counter() - t0


def _figures(r: dict) -> dict:
    f = np.asarray(r["fuse_s"]) * 1e3
    return {"cycles_per_s": r["cycles"] / r["wall_s"], "fuse_ms_p50": float(np.percentile(f, 50)),
            "fuse_ms_p99": float(np.percentile(f, 99)), "cpu_share": r["cpu_s"] / (r["cycles"] / RATE_HZ)}


UNITS = {"cycles_per_s": "cycles/s", "fuse_ms_p50": "ms", "fuse_ms_p99": "ms", "cpu_share": "cores at 10 Hz"}
HIGHER_IS_BETTER = {"cycles_per_s": True, "fuse_ms_p50": False, "fuse_ms_p99": False, "cpu_share": False}


# ---- latency: a report's arrival -> the fused estimate that includes it (recorded arrival times) -------------------

_SITL_PROC = r"""
import json, sys, time
from sim.attacks import AttackConfig, BiasAttack
from sim.sitl import SitlConfig, SitlThread
kw = json.loads(sys.argv[1])
liars = tuple(kw.pop("liars"))
cfg = SitlConfig(**kw, byzantine=liars, attack=AttackConfig(BiasAttack(), malicious=tuple(s - 1 for s in liars)))
with SitlThread(cfg):
    sys.stdin.readline()  # run until the parent has its recording
"""


def _live_config(n: int, rate_hz: float, port: int) -> dict:
    g = torch.Generator().manual_seed(0)
    lms = [[float(v) for v in row] for row in torch.cat([(torch.rand(n, 2, generator=g) * 2 - 1) * 10.0, torch.full((n, 1), -2.5)], 1)]
    k = int(0.4 * n + 0.5)
    return {"n_vehicles": n, "landmarks_ned_m": lms, "liars": list(range(2, 2 + k)), "seed": 0, "peer_report_rate_hz": rate_hz,
            "telemetry_rate_hz": rate_hz, "tick_rate_hz": rate_hz, "udp_remote_base": port, "udp_remote_stride": 0,
            "udp_local_base": 0}


def _kernel_stamp(ancdata: list, level: int, so_ts: int | None) -> float | None:
    """The ``SO_TIMESTAMPNS`` receive time (s, CLOCK_REALTIME) in ``recvmsg``'s ancillary data, None if it has none."""
    import struct

    for lvl, typ, data in ancdata:
        if lvl == level and typ == so_ts and len(data) >= 16:
            sec, ns = struct.unpack("qq", data[:16])
            return sec + ns * 1e-9
    return None


def record_live(n: int, rate_hz: float, seconds: float, kernel_stamps: list | None = None) -> tuple[list[tuple[float, bytes]], tuple[float, float, float]]:
    """Record ``seconds`` of the project's SITL (N vehicles, peer reports and telemetry at ``rate_hz``, PX4 flavour, UDP)
    as a ground station on loopback receives it: ``(arrival s since the first datagram, datagram)``, and the home. The
    SITL runs in another process (its own interpreter and GIL), the receiver here does nothing but ``recv``.
    ``kernel_stamps`` (a list): filled with each datagram's kernel receive time (``SO_TIMESTAMPNS``: when it reached the
    socket, before this process read it; s since the first; None where the kernel gave none)."""
    import os
    import socket
    import subprocess
    import sys
    from pathlib import Path

    from sim.sitl import SitlConfig

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.5)
    so_ts = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)  # (Linux's value; not in Python's module)
    if kernel_stamps is not None and so_ts is not None:
        s.setsockopt(socket.SOL_SOCKET, so_ts, 1)
    kw = _live_config(n, rate_hz, s.getsockname()[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]))
    # the SITL on one CPU, this receiver on another (when the machine has two): as the vehicles and the ground station
    # of a real swarm run on separate hosts; sharing a CPU, the sender was measured pre-empted mid-tick by this
    # receiver's wake-ups (a tick's spread p50 0.33 ms instead of 0.10 ms)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    pin = len(cpus) >= 2
    code = (f"import os; os.sched_setaffinity(0, {{{cpus[1]}}})\n" if pin else "") + _SITL_PROC
    proc = subprocess.Popen([sys.executable, "-c", code, json.dumps(kw)], stdin=subprocess.PIPE, env=env)
    if pin:
        os.sched_setaffinity(0, {cpus[0]})
    out: list[tuple[float, bytes]] = []
    try:
        deadline = time.monotonic() + seconds + 60.0  # bounded: start-up (imports) + the recording
        t_first = k_first = None
        while time.monotonic() < deadline:
            try:
                data, anc, _, _ = s.recvmsg(65536, 64)
            except socket.timeout:
                if proc.poll() is not None:
                    raise RuntimeError(f"the SITL process exited ({proc.returncode})") from None
                continue
            t = time.perf_counter()
            if t_first is None:
                t_first = t
            out.append((t - t_first, data))
            if kernel_stamps is not None:
                tk = _kernel_stamp(anc, socket.SOL_SOCKET, so_ts)
                if tk is not None and k_first is None:
                    k_first = tk
                kernel_stamps.append(None if tk is None else tk - k_first)
            if t - t_first >= seconds:
                break
    finally:
        if pin:
            os.sched_setaffinity(0, set(cpus))
        try:
            proc.communicate(b"\n", timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        s.close()
    kw.pop("liars")
    cfg = SitlConfig(**{k: tuple(map(tuple, v)) if k == "landmarks_ned_m" else v for k, v in kw.items()})
    return out, (cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)


def run_latency(pkts: list[tuple[float, bytes]], origin, n: int, kernels: bool) -> tuple[np.ndarray, np.ndarray]:
    """Drive a fresh decoder + gateway with the recorded datagrams, each at its recorded arrival time on the gateway
    clock; returns (reports,) seconds from each fused report's arrival to the estimate that includes it: the recorded
    time between its arrival and the arrival of the datagram whose processing fused its cycle (waiting for the tick's
    other reports), plus the wall time from that datagram's arrival at the decoder to the fused cycle returned.
    -> (latency s, of which the recorded wait s), both (reports,)."""
    from bridge.gateway import Gateway, GatewayConfig
    from bridge.links import Decoder

    dec = Decoder()
    gw = Gateway(GatewayConfig(origin=origin, sysids=tuple(range(1, n + 1)), kernels=kernels))
    lat: list[np.ndarray] = []
    wait: list[np.ndarray] = []
    clock = time.perf_counter
    for t, data in pkts:
        w0 = clock()
        for msg in dec.feed(data, datagram=True):
            for cyc in gw.handle(msg, t):
                w = clock() - w0
                if cyc.report_t is not None:
                    wt = t - cyc.report_t[cyc.mask]
                    wait.append(wt)
                    lat.append(wt + w)
    return (np.concatenate(lat), np.concatenate(wait)) if lat else (np.zeros(0), np.zeros(0))


def _tick_spread(pkts: list[tuple[float, bytes]], kstamps: list) -> dict:
    """p50 / p99 (ms) over report ticks of the time from the first to the last vehicle's SWARM_PEER_REPORT (vehicles
    kind) of that tick: ``recv`` by this process's read times, ``kernel`` by the kernel's receive stamps."""
    from bridge.links import Decoder

    dec = Decoder()
    ticks: dict[int, list[tuple[float, float | None]]] = {}
    for k, (t, data) in enumerate(pkts):
        tk = kstamps[k] if k < len(kstamps) else None
        for m in dec.feed(data, datagram=True):
            if m.get_type() == "SWARM_PEER_REPORT" and m.entity_kind == 0 and m.chunk == 0:
                ticks.setdefault(m.time_boot_ms, []).append((t, tk))
    out: dict = {"unit": "ms", "ticks": len(ticks)}
    for name, j in (("recv", 0), ("kernel", 1)):
        sp = [max(x[j] for x in v) - min(x[j] for x in v) for v in ticks.values()
              if len(v) > 1 and all(x[j] is not None for x in v)]
        if sp:
            out[name] = {"p50": round(1e3 * float(np.percentile(sp, 50)), 3), "p99": round(1e3 * float(np.percentile(sp, 99)), 3)}
    return out


def latency_section(quick: bool, n: int = 9, rate_hz: float = 50.0) -> dict:
    """9 vehicles x 50 Hz: p50 / p99 of arrival -> fused estimate (ms), ours vs kernels=False, interleaved rounds over
    one recording of the live SITL."""
    seconds = 4.0 if quick else 12.0
    kstamps: list = []
    pkts, origin = record_live(n, rate_hz, seconds, kstamps)
    skip = next((k for k, (t, _) in enumerate(pkts) if t >= 1.0), 0)  # the first second: admission, the first cycles
    run_latency(pkts[:skip], origin, n, True)  # warm-up (the compiled kernels)
    runs: dict[bool, list[np.ndarray]] = {True: [], False: []}
    proc: list[np.ndarray] = []  # ours: the processing part (latency - the recorded wait)
    wait = np.zeros(0)
    for r in range(3 if quick else 5):
        for kern in ((True, False) if r % 2 == 0 else (False, True)):
            lat, wait = run_latency(pkts, origin, n, kern)
            runs[kern].append(lat)
            if kern:
                proc.append(lat - wait)
    row: dict = {"vehicles": n, "rate_hz": rate_hz, "recorded_s": seconds, "datagrams": len(pkts),
                 "reports_per_round": int(len(runs[True][0])),
                 "arrival_spread_note": "arrival times as a UDP receiver here saw the SITL (another process, pinned to "
                                        "another CPU when there are two)"}
    for q in (50, 99):
        o = [1e3 * float(np.percentile(x, q)) for x in runs[True]]
        b = [1e3 * float(np.percentile(x, q)) for x in runs[False]]
        mo, mb = statistics.median(o), statistics.median(b)
        row[f"latency_ms_p{q}"] = {"unit": "ms", "ours": round(mo, 3), "ours_range": [round(min(o), 3), round(max(o), 3)],
                                   "baseline": round(mb, 3), "baseline_range": [round(min(b), 3), round(max(b), 3)],
                                   "ratio": round(mb / mo, 3)}
    # the recorded part (the same in every round and for both): waiting for the tick's other reports to arrive
    row["recorded_wait_ms"] = {"unit": "ms", "p50": round(1e3 * float(np.percentile(wait, 50)), 3),
                               "p99": round(1e3 * float(np.percentile(wait, 99)), 3)}
    # where that wait comes from: each report tick's spread (first to last vehicle's peer report) as this process read
    # the datagrams and as the kernel stamped them on arrival at the socket (the sender's own spread)
    row["tick_spread_ms"] = _tick_spread(pkts, kstamps)
    # ours minus the wait: from the datagram that completed the tick entering the decoder to its fused cycle
    pp = [(1e3 * float(np.percentile(x, 50)), 1e3 * float(np.percentile(x, 99))) for x in proc]
    row["processing_ms"] = {"unit": "ms", "p50": round(statistics.median(a for a, _ in pp), 3),
                            "p99": round(statistics.median(b for _, b in pp), 3)}
    row["target_p99_ms"] = 1.0
    return row


def profile_section(n: int, cycles: int, top: int = 25) -> str:
    """cProfile of one pass of the N-vehicle stream through Decoder + Gateway (default config): the top functions by
    internal time, and the shares of decode / message handling / fusion in the whole pass."""
    import cProfile
    import io
    import pstats

    pkts, origin = make_bytes(n, cycles)
    run_gateway(pkts[: len(pkts) // 4], origin, n, True)  # warm-up
    pr = cProfile.Profile()
    pr.enable()
    run_gateway(pkts, origin, n, True)
    pr.disable()
    buf = io.StringIO()
    st = pstats.Stats(pr, stream=buf)
    total = st.total_tt
    cum = {f"{k[0].rsplit('/', 1)[-1]}:{k[2]}": v[3] for k, v in st.stats.items()}
    parts = {"decode (Decoder.feed)": "decode.py:feed", "message handling (Gateway.handle, incl. fusion)": "gateway.py:handle",
             "fusion (Gateway._fuse, incl. claims flush)": "gateway.py:_fuse",
             "compiled cycle (layout_cycle: fusion, verdict tests, scores)": "kernels.py:layout_cycle",
             "compiled claims flush (layout_claims)": "kernels.py:layout_claims"}
    lines = [f"profile: N={n}, {len(pkts)} packets, {total:.3f} s under cProfile (cumulative shares of the whole pass)"]
    for name, key in parts.items():
        lines.append(f"  {name:52s} {100 * cum.get(key, 0.0) / total:5.1f} %")
    st.sort_stats("tottime").print_stats(top)
    return "\n".join(lines) + "\n" + buf.getvalue()


# ---- --cold-compile: numba's first compile of the kernels (a fresh checkout) --------------------------------------

_COLD = r"""
import json, sys, time
w0, c0 = time.perf_counter(), time.process_time()
from agents.consensus import kernels as K
out = {}
if sys.argv[1] == "each":  # one after the other into one cache: each kernel's own share (shared helpers go to the first)
    for name in K.WARMABLE:
        c = time.process_time()
        K.compile_kernels((name,))
        out[name] = round(time.process_time() - c, 2)
else:
    K.compile_kernels(None if sys.argv[1] == "all" else K.GATEWAY_KERNELS)
out.update(wall_s=time.perf_counter() - w0, cpu_s=time.process_time() - c0,
           specialisations={n: len(getattr(K, n).signatures) for n in K._SOURCES if hasattr(getattr(K, n), "signatures")})
print(json.dumps(out))
"""


def cold_compile_section(rounds: int) -> dict:
    """CPU and wall seconds a fresh process takes to import and compile the kernels into an empty numba cache
    (``NUMBA_CACHE_DIR`` a new temporary folder each time): every kernel (``compile_kernels()``, what a gateway warmed
    before) vs the gateway's own (``compile_kernels(GATEWAY_KERNELS)``, what it warms now); interleaved rounds."""
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[1])
    got: dict[str, list[dict]] = {"all": [], "gateway": []}
    for r in range(rounds):
        for what in (("all", "gateway") if r % 2 == 0 else ("gateway", "all")):
            with tempfile.TemporaryDirectory(prefix="swarmguard-numba-cold-") as d:
                env = dict(os.environ, NUMBA_CACHE_DIR=d, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
                out = subprocess.run([sys.executable, "-c", _COLD, what], env=env, capture_output=True, text=True, timeout=1800,
                                     check=True)
                got[what].append(json.loads(out.stdout.strip().splitlines()[-1]))
    with tempfile.TemporaryDirectory(prefix="swarmguard-numba-cold-") as d:  # each kernel's share, in WARMABLE's order
        env = dict(os.environ, NUMBA_CACHE_DIR=d, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
        each = json.loads(subprocess.run([sys.executable, "-c", _COLD, "each"], env=env, capture_output=True, text=True,
                                         timeout=1800, check=True).stdout.strip().splitlines()[-1])
    row: dict = {"unit": "s", "note": "import + compile into an empty cache; CPU s is the figure for an idle core",
                 "per_kernel_cpu_s": {k: each[k] for k in each if k not in ("wall_s", "cpu_s", "specialisations")},
                 "max_specialisations_per_kernel": max(each["specialisations"].values())}
    for k in ("cpu_s", "wall_s"):
        o = [x[k] for x in got["gateway"]]
        b = [x[k] for x in got["all"]]
        row[k] = {"ours": round(statistics.median(o), 1), "ours_range": [round(min(o), 1), round(max(o), 1)],
                  "baseline": round(statistics.median(b), 1), "baseline_range": [round(min(b), 1), round(max(b), 1)],
                  "ratio": round(statistics.median(b) / statistics.median(o), 3)}
    return row


# ---- --web: the live map's cost (bridge/web.py) -------------------------------------------------------------------

_SSE_CLIENT = r"""
import json, signal, socket, sys
s = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
s.sendall(b"GET /events HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")  # HTTP/1.0: the stream as sent, no chunking
n, buf = 0, b""
signal.signal(signal.SIGTERM, lambda *a: (print(n, flush=True), sys.exit(0)))
while True:
    d = s.recv(1 << 16)
    if not d:
        break
    buf += d
    while b"\n\n" in buf:
        ev, buf = buf.split(b"\n\n", 1)
        if ev.startswith(b"event: frame"):
            json.loads(ev.split(b"data: ", 1)[1])  # what a page does with each frame
            n += 1
print(n, flush=True)
"""


def _web_round(pkts: list[tuple[float, bytes]], origin, n: int, server: Any = None) -> tuple[float, int, int]:
    """Feed the packets through Decoder + Gateway as the Edge does (and, with ``server``, the live map's feed as an
    Edge controller: ``handle`` per message, ``tick`` between datagrams); returns (wall s, cycles, frames made)."""
    from bridge.gateway import Gateway, GatewayConfig
    from bridge.links import Decoder

    dec = Decoder()
    gw = Gateway(GatewayConfig(origin=origin, sysids=tuple(range(1, n + 1))))
    feed = server.feed(gw) if server is not None else None
    f0 = feed.frames if feed is not None else 0
    cycles = 0
    t0 = time.perf_counter()
    for k, (t, data) in enumerate(pkts):
        for msg in dec.feed(data, datagram=True):
            cycles += len(gw.handle(msg, t))
            if feed is not None:
                feed.handle(msg, t)
        if feed is not None and k % 8 == 0:
            feed.tick(t)
    return time.perf_counter() - t0, cycles, (feed.frames - f0) if feed is not None else 0


def web_section(quick: bool, n: int = 5) -> dict:
    """``--web``: fused cycles/s of the gateway alone vs with the live map serving one connected page (a client in
    another process that reads the event stream and parses every frame, as a page does), interleaved rounds over the
    same bytes; median and range; ratio = with page / alone."""
    import statistics
    import subprocess
    import sys

    from bridge.web import MapServer, WebConfig

    pkts, origin = make_bytes(n, 60 if quick else 300)
    srv = MapServer(WebConfig(port=0, snapshot_hz=10.0))
    srv.start()
    client = subprocess.Popen([sys.executable, "-c", _SSE_CLIENT, str(srv.port)], stdout=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while srv.counters["events_clients"] < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        if srv.counters["events_clients"] < 1:
            raise RuntimeError("the page (event-stream client) did not connect")
        _web_round(pkts[: len(pkts) // 4], origin, n)  # warm-up (the compiled kernels)
        alone, page, frames = [], [], 0
        for r in range(3 if quick else 5):
            for mode in (("alone", "page") if r % 2 == 0 else ("page", "alone")):
                wall, cyc, fr = _web_round(pkts, origin, n, srv if mode == "page" else None)
                (page if mode == "page" else alone).append(cyc / wall)
                frames += fr
        feed = srv.feed()
    finally:
        client.terminate()
        out, _ = client.communicate(timeout=30)
        srv.close()
    got = int(out.split()[-1]) if out.split() else 0

    def stat(v: list[float]) -> dict:
        return {"median": round(statistics.median(v), 1), "min": round(min(v), 1), "max": round(max(v), 1)}

    return {"vehicles": n, "landmarks": n, "unit": "fused cycles/s", "baseline": "the same gateway loop without the live map",
            "alone": stat(alone), "with_page": stat(page), "ratio_with_page_to_alone": round(statistics.median(page) / statistics.median(alone), 4),
            "frames_made": frames, "frames_received_by_page": got, "frame_build_ms_mean": round(1e3 * feed.frame_s / max(feed.frames, 1), 4),
            "snapshot_hz": 10.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer cycles and rounds (fast)")
    ap.add_argument("--web", action="store_true", help="only the live map's section: cycles/s with and without a connected page")
    ap.add_argument("--sizes", default="9,32,100", help="comma-separated N")
    ap.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 3, --quick 2)")
    ap.add_argument("--cycles", type=int, default=None, help="report cycles per stream (default 60, --quick 20)")
    ap.add_argument("--profile", type=int, default=None, metavar="N", help="only a cProfile of the N-vehicle stream (to stderr)")
    ap.add_argument("--cold-compile", action="store_true", help="only numba's first compile of the kernels, all vs the gateway's")
    ap.add_argument("--no-latency", action="store_true", help="skip the latency row (it records 4 s / 12 s of a live SITL)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.cold_compile:
        print(json.dumps({"bench": "gateway_rate.cold_compile", "quick": args.quick,
                          "ours": "compile_kernels(GATEWAY_KERNELS): what a Gateway warms at start-up",
                          "baseline": "compile_kernels(): every kernel (what a Gateway warmed before)",
                          "ratio": "baseline / ours (ours better when > 1)", "results": cold_compile_section(1 if args.quick else 2)}))
        return
    if args.profile is not None:
        import sys

        print(profile_section(args.profile, args.cycles or 20), file=sys.stderr)
        return
    if args.web:
        print(json.dumps({"bench": "gateway_rate.web", "quick": args.quick, "torch_threads": torch.get_num_threads(),
                          "results": web_section(args.quick)}))
        return
    from agents.consensus import kernels
    from rich.progress import Progress

    compile_s = kernels.compile_kernels() if kernels.available() else float("nan")
    sizes = [int(s) for s in args.sizes.split(",")]
    cycles = args.cycles or (20 if args.quick else 60)
    rounds = args.rounds or (2 if args.quick else 3)
    results: dict = {}
    try:
        with Progress(transient=True) as prog:
            task = prog.add_task("gateway_rate", total=len(sizes) * rounds)
            for n in sizes:
                pkts, origin = make_bytes(n, cycles)
                runs: dict[bool, list[dict]] = {True: [], False: []}
                parse: list[float] = []  # the stream's packets/s through pymavlink's raw parse alone
                ours_pps: list[float] = []
                for k in range(rounds):  # interleaved, the order alternating
                    for kern in ((True, False) if k % 2 == 0 else (False, True)):
                        r = run_gateway(pkts, origin, n, kern)
                        runs[kern].append(_figures(r))
                        if kern:
                            ours_pps.append(len(pkts) / r["wall_s"])
                    parse.append(len(pkts) / time_parse(pkts))
                    prog.advance(task)
                row: dict = {"packets": len(pkts), "cycles_per_round": cycles}
                mo, mp = statistics.median(ours_pps), statistics.median(parse)
                row["packets_per_s_vs_raw_parse"] = {
                    "unit": "packets/s", "ours": round(mo, 1), "ours_range": [round(min(ours_pps), 1), round(max(ours_pps), 1)],
                    "baseline": round(mp, 1), "baseline_range": [round(min(parse), 1), round(max(parse), 1)],
                    "baseline_name": "pymavlink parse_buffer of the same bytes (no gateway)", "ratio": round(mo / mp, 3)}
                for name, unit in UNITS.items():
                    ours = [r[name] for r in runs[True]]
                    base = [r[name] for r in runs[False]]
                    mo, mb = statistics.median(ours), statistics.median(base)
                    row[name] = {"unit": unit, "ours": round(mo, 4), "ours_range": [round(min(ours), 4), round(max(ours), 4)],
                                 "baseline": round(mb, 4), "baseline_range": [round(min(base), 4), round(max(base), 4)],
                                 "ratio": round(mo / mb if HIGHER_IS_BETTER[name] else mb / mo, 3)}
                results[f"N{n}"] = row
        if not args.no_latency:
            results["latency_9x50Hz"] = latency_section(args.quick)
    except KeyboardInterrupt:
        pass  # Ctrl-C: report the sizes done
    print(json.dumps({"bench": "gateway_rate", "quick": args.quick, "rounds": rounds, "rate_hz": RATE_HZ,
                      "ours": "Gateway(GatewayConfig(kernels=True)): compiled fusion + scoring",
                      "baseline": "Gateway(GatewayConfig(kernels=False)): torch fusion + scoring, same bytes, interleaved rounds",
                      "ratio": "speed-up (ours better when > 1)", "kernel_compile_or_load_s": round(compile_s, 2),
                      "torch_threads": torch.get_num_threads(), "results": results}))


if __name__ == "__main__":
    main()
