"""The live map's design choice, measured: our page (bridge/web.py: aiohttp + server-sent events + plain SVG) vs a
Bokeh server (streaming ColumnDataSources, BokehJS served by the server itself: offline).

Figures per option: install size (the wheels' files it adds to this project's environment), start time (a fresh
process: import + server up + the page answered), CPU per update in the serving process (the gateway's process)
with one headless Chromium page connected (process CPU over 50 updates at 10 Hz minus the same window without
updates), and page weight (bytes Chromium loaded for the page, by its resource timing; the event stream excluded).
The update is the same for both: one fused cycle of a 5-vehicle swarm (real SITL bytes through the gateway) ->
vehicles, every claim of every entity, fused (defense and mean) per receiver, landmarks.

Bokeh is not a dependency: install it beside the project to compare, e.g.
``pip install --target /tmp/bokeh_eval bokeh`` (keep only what the venv lacks: bokeh, tornado, narwhals, xyzservices,
pyyaml), then ``PYTHONPATH=/tmp/bokeh_eval python bench/web_compare.py``; without it the Bokeh column is skipped.
Chromium + chromedriver (Debian) and selenium are needed for the CPU and page-weight figures.

    python bench/web_compare.py --quick
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OURS_DISTS = ("aiohttp", "aiohappyeyeballs", "aiosignal", "attrs", "frozenlist", "multidict", "propcache", "yarl", "idna")
BOKEH_DISTS = ("bokeh", "tornado", "narwhals", "xyzservices", "pyyaml")

# a server process: builds the updates, serves, waits for "go", measures CPU; prints JSON lines
SERVER = r'''
import json, sys, threading, time
sys.path[:0] = [sys.argv[2], sys.argv[5]]  # bench/ (gateway_rate) and the repository (bridge)
import torch; torch.set_num_threads(1)
from gateway_rate import make_bytes
from bridge.gateway import Gateway, GatewayConfig
from bridge.links import Decoder
which = sys.argv[1]
pkts, _, origin = make_bytes(5, 60)
gw = Gateway(GatewayConfig(origin=origin, sysids=(1, 2, 3, 4, 5)))
dec = Decoder()
cycles = []
for t, data in pkts:
    for msg in dec.feed(data, datagram=True):
        cycles.extend(gw.handle(msg, t))
cycles = cycles[5:]
if which == "ours":
    from bridge.web import MapServer, WebConfig
    fake = [0.0]
    srv = MapServer(WebConfig(port=0)); srv.start()
    feed = srv.feed(gw, clock=lambda: fake[0])
    def update(k):
        gw.last = cycles[k % len(cycles)]
        fake[0] += 1.0
        feed.tick(0.0)
    url = srv.url
else:
    import numpy as np
    from bokeh.models import ColumnDataSource
    from bokeh.plotting import figure
    from bokeh.server.server import Server
    from tornado.ioloop import IOLoop
    docs, srcs = [], []
    def data_of(c):
        R, E = c.reports.shape[:2]
        rep = c.reports.reshape(-1, 3); fu = c.fused.reshape(-1, 3); ba = c.baseline.reshape(-1, 3)
        return {
            "veh": {"x": c.own_pos[:, 1].tolist(), "y": c.own_pos[:, 0].tolist(), "sysid": list(c.sysids), "suspect": [bool(s) for s in c.suspects],
                    "score": [float(s) for s in c.scores]},
            "claims": {"x": rep[:, 1].tolist(), "y": rep[:, 0].tolist(), "reporter": np.repeat(c.sysids, E).tolist()},
            "fused": {"x": fu[:, 1].tolist(), "y": fu[:, 0].tolist()},
            "mean": {"x": ba[:, 1].tolist(), "y": ba[:, 0].tolist()},
            "ref": {"x": c.reference[:, 1].tolist(), "y": c.reference[:, 0].tolist()},
        }
    def app(doc):
        d = data_of(cycles[0])
        s = {k: ColumnDataSource(v) for k, v in d.items()}
        p = figure(match_aspect=True, sizing_mode="stretch_both", x_axis_label="east (m)", y_axis_label="north (m)")
        p.scatter("x", "y", source=s["claims"], size=4, color="gray")
        p.scatter("x", "y", source=s["fused"], size=6, color="green", marker="diamond")
        p.scatter("x", "y", source=s["mean"], size=6, color="orange", marker="x")
        p.scatter("x", "y", source=s["ref"], size=8, color="black", marker="cross")
        p.scatter("x", "y", source=s["veh"], size=12, color="navy")
        doc.add_root(p)
        docs.append(doc); srcs.append(s)
    loop_box = {}
    def serve():
        import asyncio
        asyncio.set_event_loop(asyncio.new_event_loop())
        loop = IOLoop.current()
        import socket
        with socket.socket() as probe:  # a free port first: Bokeh's websocket origin check needs the port itself
            probe.bind(("127.0.0.1", 0)); port = probe.getsockname()[1]
        server = Server({"/": app}, io_loop=loop, port=port, address="127.0.0.1", allow_websocket_origin=[f"127.0.0.1:{port}", f"localhost:{port}"])
        server.start()
        loop_box["port"] = server.port
        loop_box["loop"] = loop
        loop.start()
    th = threading.Thread(target=serve, daemon=True); th.start()
    t_end = time.monotonic() + 60
    while "port" not in loop_box:
        if not th.is_alive() or time.monotonic() > t_end: sys.exit("the Bokeh server did not start")
        time.sleep(0.01)
    url = f"http://127.0.0.1:{loop_box['port']}/"
    def update(k):
        d = data_of(cycles[k % len(cycles)])
        for doc, s in zip(list(docs), list(srcs)):
            def apply(s=s, d=d):
                for key, v in d.items():
                    s[key].data = v
            doc.add_next_tick_callback(apply)
print(json.dumps({"url": url}), flush=True)
sys.stdin.readline()  # the page is up
def window(n, with_updates):
    c0 = time.process_time(); t0 = time.monotonic()
    for k in range(n):
        if with_updates: update(k)
        time.sleep(max(0.0, t0 + (k + 1) * 0.1 - time.monotonic()))
    time.sleep(0.3)
    return time.process_time() - c0
n = int(sys.argv[3])
res = []
for r in range(int(sys.argv[4])):
    idle = window(n, False); busy = window(n, True)
    res.append(1e3 * (busy - idle) / n)
print(json.dumps({"cpu_ms_per_update": res}), flush=True)
sys.stdin.readline()
'''


def install_size(dists) -> dict:
    total, missing = 0, []
    for d in dists:
        try:
            dist = md.distribution(d)
        except md.PackageNotFoundError:
            missing.append(d)
            continue
        for f in dist.files or ():
            p = Path(dist.locate_file(f))
            if p.is_file():
                total += p.stat().st_size
    return {"bytes": total, "mib": round(total / 2**20, 1), "missing": missing}


START = {
    "ours": "import time, urllib.request; t=time.perf_counter(); from bridge.web import MapServer, WebConfig; s=MapServer(WebConfig(port=0)); s.start(); "
            "urllib.request.urlopen(s.url).read(); print(time.perf_counter()-t); s.close()",
    "bokeh": "import time, threading, asyncio, urllib.request; t=time.perf_counter(); from bokeh.plotting import figure; from bokeh.server.server import Server; "
             "from tornado.ioloop import IOLoop; box={}\n"
             "def serve():\n asyncio.set_event_loop(asyncio.new_event_loop()); l=IOLoop.current(); "
             "s=Server({'/': lambda d: d.add_root(figure())}, io_loop=l, port=0, address='127.0.0.1'); s.start(); box['p']=s.port; l.start()\n"
             "threading.Thread(target=serve, daemon=True).start()\nwhile 'p' not in box: time.sleep(0.005)\n"
             "urllib.request.urlopen(f'http://127.0.0.1:{box[\"p\"]}/').read(); print(time.perf_counter()-t)",
}


def start_time(which: str, rounds: int) -> list[float]:
    out = []
    for _ in range(rounds):
        r = subprocess.run([sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1])\n" + START[which], str(ROOT)],
                           capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            raise RuntimeError(f"{which}: the start-time probe failed:\n{r.stderr}")
        out.append(float(r.stdout.split()[-1]))
    return out


def with_page(which: str, n: int, rounds: int) -> dict:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    srv = subprocess.Popen([sys.executable, "-c", SERVER, which, str(HERE), str(n), str(rounds), str(ROOT)], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True)
    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for a in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--window-size=1400,900", f"--user-data-dir={tempfile.mkdtemp()}"):
        opts.add_argument(a)
    drv = None
    try:
        line = srv.stdout.readline()
        if not line:
            raise RuntimeError(f"{which}: the server process ended before serving (see its stderr)")
        url = json.loads(line)["url"]
        drv = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
        drv.get(url)
        ready = "window.S && S.frame" if which == "ours" else "window.Bokeh && Bokeh.documents.length && document.querySelector('.bk-Figure, .bk-root, canvas')"
        end = time.monotonic() + 60
        while not drv.execute_script(f"return !!({ready})") and time.monotonic() < end:
            time.sleep(0.2)
        time.sleep(1.0)
        weight = drv.execute_script(
            "const n = performance.getEntriesByType('navigation')[0]; let b = n ? n.decodedBodySize : 0, k = 1;"
            "for (const e of performance.getEntriesByType('resource')) { if (e.name.includes('/events') || e.name.startsWith('ws')) continue; b += e.decodedBodySize; k++; }"
            "return [b, k];")
        srv.stdin.write("go\n")
        srv.stdin.flush()
        cpu = json.loads(srv.stdout.readline())["cpu_ms_per_update"]
        srv.stdin.write("done\n")
        srv.stdin.flush()
    finally:
        if drv is not None:
            drv.quit()
        srv.kill()
        srv.wait(10)
    return {"page_bytes": int(weight[0]), "page_requests": int(weight[1]), "cpu_ms_per_update": [round(x, 3) for x in cpu],
            "cpu_ms_per_update_median": round(statistics.median(cpu), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds")
    args = ap.parse_args()
    try:
        import bokeh  # noqa: F401

        options = ["ours", "bokeh"]
    except ImportError:
        options = ["ours"]
    have_browser = bool(shutil.which("chromium") and shutil.which("chromedriver"))
    rounds = 2 if args.quick else 3
    res: dict = {}
    for which in options:
        res[which] = {"install": install_size(OURS_DISTS if which == "ours" else BOKEH_DISTS)}
    for r in range(rounds):  # interleaved
        for which in options if r % 2 == 0 else options[::-1]:
            res[which].setdefault("start_s", []).extend(start_time(which, 1))
    for which in options:
        res[which]["start_s_median"] = round(statistics.median(res[which]["start_s"]), 3)
        res[which]["start_s"] = [round(x, 3) for x in res[which]["start_s"]]
        if have_browser:
            res[which].update(with_page(which, 30 if args.quick else 50, rounds))
    if "bokeh" in res:
        o, b = res["ours"], res["bokeh"]
        res["ratios_bokeh_to_ours"] = {"install": round(b["install"]["bytes"] / o["install"]["bytes"], 2),
                                       "start": round(b["start_s_median"] / o["start_s_median"], 2)}
        if have_browser:
            res["ratios_bokeh_to_ours"].update(page=round(b["page_bytes"] / o["page_bytes"], 2),
                                               cpu_per_update=round(b["cpu_ms_per_update_median"] / max(o["cpu_ms_per_update_median"], 1e-6), 2))
    print(json.dumps({"bench": "web_compare", "quick": args.quick, "baseline": "ours (bridge/web.py)",
                      "units": {"install": "bytes", "start_s": "s", "page_bytes": "bytes", "cpu_ms_per_update": "ms of process CPU"}, "results": res}))


if __name__ == "__main__":
    main()
