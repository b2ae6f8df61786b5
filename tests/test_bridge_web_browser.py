"""The live map in a real browser: Debian's headless Chromium (driven by selenium through Debian's chromedriver) loads
the page of a running ``swarmguard demo --web`` (embedded SITL, a liar) and of ``swarmguard replay LOG --web``, and
the DOM and /state.json show the right vehicles, the named suspect and moving positions. Skipped, with the reason,
without Chromium. A screenshot of each page is written under the test's tmp dir (``SWARMGUARD_WEB_SHOT=PATH`` also
copies the demo's there: how docs/web_map.png was made)."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest



def _find(names, debian_paths):
    """On PATH, else where Debian's packages put it (chromium: /usr/bin/chromium; chromium-driver:
    /usr/bin/chromedriver -> /usr/lib/chromium/chromedriver)."""
    for n in names:
        if shutil.which(n):
            return shutil.which(n)
    return next((p for p in debian_paths if os.access(p, os.X_OK)), None)


CHROMIUM = _find(("chromium", "chromium-browser"), ("/usr/bin/chromium", "/usr/lib/chromium/chromium"))
DRIVER = _find(("chromedriver",), ("/usr/bin/chromedriver", "/usr/lib/chromium/chromedriver"))
try:
    import selenium  # noqa: F401

    HAVE_SELENIUM = True
except ImportError:
    HAVE_SELENIUM = False

_MISSING = [what for what, ok in (("chromium (apt-get install chromium)", CHROMIUM), ("chromedriver (apt-get install chromium-driver)", DRIVER),
                                  ("selenium (pip install -e '.[test]')", HAVE_SELENIUM)) if not ok]
_WHY = "the live map's browser test needs Debian's headless Chromium: missing " + ", ".join(_MISSING)
# CI (.ci/run) installs them and sets SWARMGUARD_REQUIRE_BROWSER=1: there a missing part fails the test instead of skipping it
REQUIRED = os.environ.get("SWARMGUARD_REQUIRE_BROWSER", "") not in ("", "0")
pytestmark = pytest.mark.skipif(bool(_MISSING) and not REQUIRED, reason=_WHY)
ROOT = Path(__file__).resolve().parents[1]
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--window-size=1500,900")


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _start(args, tmp_path, name):
    log = open(tmp_path / f"{name}.log", "w+b")
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", *args], cwd=tmp_path, env=_env(), stdout=log, stderr=subprocess.STDOUT)
    end = time.monotonic() + 120
    while time.monotonic() < end:
        log.seek(0)
        text = log.read().decode(errors="replace")
        m = re.search(r"live map: (http://127\.0\.0\.1:\d+/)", text)
        if m:
            return proc, log, m.group(1)
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    proc.kill()
    raise AssertionError(f"no live map URL from {args}:\n{text}")


def _stop(proc, log, sig=None, timeout_s=120):
    if sig is not None and proc.poll() is None:
        proc.send_signal(sig)
    try:
        rc = proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = proc.wait(10)
    log.seek(0)
    return rc, log.read().decode(errors="replace")


@pytest.fixture
def browser(tmp_path):
    if _MISSING:
        pytest.fail(_WHY + " (SWARMGUARD_REQUIRE_BROWSER is set)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in FLAGS:
        opts.add_argument(a)
    opts.add_argument(f"--user-data-dir={tempfile.mkdtemp(dir=tmp_path, prefix='chromium-')}")
    drv = webdriver.Chrome(service=Service(DRIVER), options=opts)
    drv.set_page_load_timeout(60)
    drv.set_script_timeout(30)
    try:
        yield drv
    finally:
        drv.quit()


def _until(drv, script, timeout_s=90.0, what=""):
    """Poll a JS expression until it is truthy (bounded); returns its value."""
    end = time.monotonic() + timeout_s
    val = None
    while time.monotonic() < end:
        val = drv.execute_script("return (" + script + ")")
        if val:
            return val
        time.sleep(0.25)
    raise AssertionError(f"timed out waiting for {what or script} (last {val!r})")


VEHICLES = "Array.from(document.querySelectorAll('#map .vehicle')).map(g => [+g.dataset.sysid, +g.dataset.n, +g.dataset.e, +g.dataset.suspect])"
SUSPECTS = "Array.from(document.querySelectorAll('#suspects li[data-sysid]')).map(li => +li.dataset.sysid)"


def test_demo_map_in_headless_chromium(tmp_path, browser):
    # a long --duration, ended by Ctrl-C once the checks are done: nothing here races the demo's wall clock
    proc, log, url = _start(["demo", "--vehicles", "4", "--byzantine", "3", "--duration", "900", "--no-live", "--seed", "1",
                             "--max-claim-distance", "1e6", "--out", str(tmp_path / "run"), "--web", "--web-addr", "127.0.0.1:0"],
                            tmp_path, "demo")
    try:
        browser.get(url)
        _until(browser, VEHICLES + ".length === 4", what="the 4 vehicles on the map")
        ids = sorted(v[0] for v in browser.execute_script("return " + VEHICLES))
        assert ids == [1, 2, 3, 4]
        assert _until(browser, SUSPECTS + ".join() === '3'", what="sysid 3 named suspect")
        assert browser.execute_script("return " + VEHICLES + ".filter(v => v[3]).map(v => v[0])") == [3]
        assert "majority ok" in browser.find_element("id", "verdict").text
        assert browser.find_element("id", "status").text == "connected"
        first = {v[0]: v[1:3] for v in browser.execute_script("return " + VEHICLES)}
        moved = _until(browser, f"(() => {{ const a = {json.dumps(first)}; return {VEHICLES}.some(v => Math.hypot(v[1] - a[v[0]][0], v[2] - a[v[0]][1]) > 0.3); }})()",
                       what="a vehicle to move on the map")
        assert moved
        # the selected entity's claims: the liar's claim of veh1 is far off, the defense stays on the vehicle
        browser.execute_script("const s = document.getElementById('entity'); s.value = 'veh1'; s.dispatchEvent(new Event('change'));")
        _until(browser, "document.getElementById('err-mean') && document.getElementById('err-defense')", what="the fused-vs-telemetry figures")
        text = browser.find_element("id", "entityinfo").text
        assert "defense" in text and "plain mean" in text
        assert browser.find_element("id", "origin").text.startswith("lat 47.39")
        assert browser.execute_script("return +document.getElementById('scalebar').dataset.metres") > 0
        shot = tmp_path / "web_map_demo.png"
        assert browser.save_screenshot(str(shot)) and shot.stat().st_size > 20_000
        if os.environ.get("SWARMGUARD_WEB_SHOT"):
            shutil.copy(shot, os.environ["SWARMGUARD_WEB_SHOT"])
        # the same state as JSON, for scripts
        with urllib.request.urlopen(url + "state.json", timeout=10) as r:
            st = json.loads(r.read())
        fr = st["frame"]
        assert {v["sysid"] for v in fr["vehicles"]} == {1, 2, 3, 4} and [v["sysid"] for v in fr["vehicles"] if v["suspect"]] == [3]
        assert fr["origin"]["source"] == "config" and fr["cycle"]["trusted"] is True and len(st["meta"]["waypoints"]) == 4
        # a second page opens and closes while the first stays live
        browser.execute_script("window.open(arguments[0], 'second')", url)
        browser.switch_to.window(browser.window_handles[-1])
        _until(browser, VEHICLES + ".length === 4", what="the second page")
        browser.close()
        browser.switch_to.window(browser.window_handles[0])
        seq0 = browser.execute_script("return S.frame.seq")
        _until(browser, f"S.frame.seq > {seq0}", what="the first page to keep updating")
    finally:
        rc, out = _stop(proc, log, signal.SIGINT)
    assert rc == 130, out  # the documented exit code of an interrupted command (sim.interrupt)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["signal"] == "SIGINT" and summary["cycles"] > 0  # Ctrl-C kept what was done


def _record(path, n=4, liars=(3,), ticks=120):
    sys.path.insert(0, str(ROOT / "tests"))
    from bridge_harness import record_tlog

    record_tlog(path, n=n, liars=liars, ticks=ticks)


def test_replay_map_plays_pauses_and_seeks(tmp_path, browser):
    log_path = tmp_path / "in.tlog"
    _record(log_path)
    proc, log, url = _start(["replay", str(log_path), "--out", str(tmp_path / "r"), "--sysids", "1-4",
                             "--origin", "47.397742,8.545594,488", "--web", "--web-addr", "127.0.0.1:0"], tmp_path, "replay")
    try:
        browser.get(url)
        _until(browser, "S.meta && S.meta.done && S.seqs.length > 20", what="the whole replay on the timeline")
        assert browser.find_element("id", "mode").text == "replay"
        _until(browser, VEHICLES + ".length === 4", what="the vehicles")
        assert _until(browser, SUSPECTS + ".join() === '3'", what="the liar named")
        # it started playing by itself (it may have reached the end already: the log plays in ~12 s)
        assert browser.execute_script("return S.playing || S.index > 0") is True
        # paused and seeked to the start, play goes on; pause holds the frame
        browser.execute_script("if (S.playing) document.getElementById('play').click()")
        assert browser.execute_script("return S.playing") is False
        browser.execute_script("const s = document.getElementById('slider'); s.value = 0; s.dispatchEvent(new Event('input'));")
        _until(browser, "S.index === 0 && S.frame && S.frame.seq === S.seqs[0]", what="the seek to the start")
        browser.find_element("id", "play").click()
        _until(browser, "S.index > 0", what="playback to advance")
        browser.execute_script("if (S.playing) document.getElementById('play').click()")
        assert browser.execute_script("return S.playing") is False
        held = browser.execute_script("return S.index")
        time.sleep(1.0)
        assert browser.execute_script("return S.index") == held
        # seek: the slider to the start and to the end
        browser.execute_script("const s = document.getElementById('slider'); s.value = 0; s.dispatchEvent(new Event('input'));")
        _until(browser, "S.index === 0 && S.frame && S.frame.seq === S.seqs[0]", what="the seek to the start")
        browser.execute_script("const s = document.getElementById('slider'); s.value = s.max; s.dispatchEvent(new Event('input'));")
        _until(browser, "S.index === S.seqs.length - 1 && S.frame.seq === S.seqs[S.seqs.length - 1]", what="the seek to the end")
        assert browser.save_screenshot(str(tmp_path / "web_map_replay.png"))
        with urllib.request.urlopen(url + "state.json", timeout=10) as r:
            st = json.loads(r.read())
        assert st["meta"]["mode"] == "replay" and st["meta"]["done"] is True and st["meta"]["origin"]["source"] == "config"
    finally:
        rc, out = _stop(proc, log, signal.SIGINT, timeout_s=30)
    assert rc == 0, out
    assert (tmp_path / "r" / "consensus.csv").exists() and (tmp_path / "r" / "report.json").exists()
