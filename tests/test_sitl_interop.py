"""The SITL with the standard MAVLink tools, for real: MAVProxy 1.8 driven through a terminal (pty),
MAVSDK's mission plugin, a QGroundControl-style GCS on the 14550 recipe, and the dialect for pymavlink
tools (mavlogdump.py, MAVProxy). Slow flows (whole missions in MAVProxy on both flavours, MAVSDK on
ArduPilot, MAVProxy decoding peer reports, pymavlink's MDEF route) are behind ``-m slow``."""

from __future__ import annotations

import math
import os
import pty
import re
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest

from sim.sitl import dialect
from sim.sitl.config import SitlConfig
from sim.sitl.net import SitlThread, free_port_block

sg = dialect.load()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MAVPROXY = shutil.which("mavproxy.py")
HOME = SitlConfig()
LAT0, LON0 = HOME.home_lat_deg, HOME.home_lon_deg
M_PER_DEG_LAT = 111_194.9  # flat-earth scale of sim.sitl.geo about home (6378137 m * pi / 180)


def _latlon(north: float, east: float) -> tuple[float, float]:
    return LAT0 + north / M_PER_DEG_LAT, LON0 + east / (M_PER_DEG_LAT * math.cos(math.radians(LAT0)))


def _poll(fn, pred, timeout: float, what: str):
    end = time.monotonic() + timeout
    while True:
        v = fn()
        if pred(v):
            return v
        if time.monotonic() > end:
            pytest.fail(f"timed out after {timeout} s waiting for {what}: {v!r}")
        time.sleep(0.1)


# ---- MAVProxy through a terminal -----------------------------------------------------------------


class MavProxy:
    """``mavproxy.py`` in a pseudo-terminal (it reads commands from a tty; ``--non-interactive`` reads none)."""

    MODULES = "link,cmdlong,mode,wp,param,arm,fence,rally"

    def __init__(self, master: str, *extra: str, cwd: str, prefix: list[str] | None = None) -> None:
        self.master_fd, slave = pty.openpty()
        cmd = [*(prefix or [sys.executable, MAVPROXY]), f"--master={master}", "--no-state", "--nowait", f"--default-modules={self.MODULES}", *extra]
        env = dict(os.environ, TERM="dumb", PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, cwd=cwd, env=env, close_fds=True, start_new_session=True)
        os.close(slave)
        self.out = ""
        self.mark = 0
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        while True:
            try:
                r, _, _ = select.select([self.master_fd], [], [], 0.2)
                if not r:
                    if self.proc.poll() is not None:
                        return
                    continue
                data = os.read(self.master_fd, 65536)
            except OSError:
                return
            if not data:
                return
            with self._lock:
                self.out += data.decode("utf-8", "replace").replace("\r", "")

    def send(self, line: str) -> None:
        with self._lock:
            self.mark = len(self.out)
        os.write(self.master_fd, (line + "\n").encode())

    def expect(self, pattern: str, timeout: float = 20.0, since_mark: bool = True) -> re.Match:
        end = time.monotonic() + timeout
        rx = re.compile(pattern)
        while True:
            with self._lock:
                text = self.out[self.mark:] if since_mark else self.out
            mt = rx.search(text)
            if mt:
                return mt
            if time.monotonic() > end or self.proc.poll() is not None:
                pytest.fail(f"MAVProxy: no {pattern!r} within {timeout} s; output:\n{self.out[-3000:]}")
            time.sleep(0.05)

    def cmd(self, line: str, pattern: str, timeout: float = 20.0) -> re.Match:
        self.send(line)
        return self.expect(pattern, timeout)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        try:
            os.close(self.master_fd)
        except OSError:
            pass


def _ap_sitl(speedup: float = 2.0, **kw):
    base = free_port_block(1, kind="tcp", stride=10)
    return SitlConfig(n_vehicles=1, autopilot="ardupilot", tcp_base=base, speedup=speedup, **kw), f"tcp:127.0.0.1:{base}"


def _px4_sitl(speedup: float = 2.0, **kw):
    base = free_port_block(1, kind="udp")
    return SitlConfig(n_vehicles=1, udp_remote_base=base, udp_local_base=0, speedup=speedup, **kw), f"udpin:127.0.0.1:{base}"


def _state(sitl: SitlThread):
    return sitl.call(lambda s: (s.swarm.vehicles[0].mode_name, s.swarm.vehicles[0].armed, s.swarm.pos[0].tolist(), s.swarm.vehicles[0].mission.current))


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (pip install mavproxy)")
def test_mavproxy_ardupilot_params_guided_takeoff_rtl(tmp_path):
    cfg, master = _ap_sitl()
    with SitlThread(cfg) as sitl:
        mp = MavProxy(master, cwd=str(tmp_path))
        try:
            mp.expect(r"Received \d+ parameters", 60, since_mark=False)
            mp.expect(r"STABILIZE>", 10, since_mark=False)
            mp.cmd("param show RTL_ALT", r"RTL_ALT\s+1500")
            mp.cmd("param set RTL_ALT 900", r"GUIDED>|STABILIZE>")
            _poll(lambda: sitl.call(lambda s: s.swarm.vehicles[0].params["RTL_ALT"]), lambda v: v == 900, 10, "RTL_ALT = 900 in the vehicle")
            mp.cmd("param show RTL_ALT", r"RTL_ALT\s+900")
            mp.cmd("mode guided", r"Mode GUIDED")
            mp.cmd("arm throttle", r"ARMED")
            mp.cmd("takeoff 3", r"NAV_TAKEOFF: ACCEPTED")
            _poll(lambda: _state(sitl)[2][2], lambda d: d < -2.8, 30, "3 m after MAVProxy's takeoff")
            mp.cmd("rtl", r"Mode RTL")
            _poll(lambda: _state(sitl), lambda st: not st[1], 60, "RTL landing and disarming")
            assert _state(sitl)[0] == "RTL"  # ArduCopter stays in RTL after landing
            # the autopilot's own texts, as MAVProxy shows them (read until they are in: MAVProxy may print them late)
            mp.expect(r"AP: Arming motors", 30, since_mark=False)
            mp.expect(r"AP: Disarming motors", 30, since_mark=False)
            out = mp.out
        finally:
            mp.close()
    assert "fence breach" not in out and "Arming checks disabled" not in out


def _square_waypoints(path, rtl_frame: int = 3) -> None:
    """A .waypoints square; MAVProxy-style files carry RTL in frame 3, which PX4 refuses (it takes RTL only in frame 2)."""
    (n1, e1), (n2, e2) = _latlon(20, 0), _latlon(20, 20)
    rows = ["QGC WPL 110", f"0\t1\t0\t16\t0\t0\t0\t0\t{LAT0:.7f}\t{LON0:.7f}\t{HOME.home_alt_m:.1f}\t1",
            "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t5\t1", f"2\t0\t3\t16\t0\t0\t0\t0\t{n1:.7f}\t{e1:.7f}\t5\t1",
            f"3\t0\t3\t16\t0\t0\t0\t0\t{n2:.7f}\t{e2:.7f}\t5\t1", f"4\t0\t{rtl_frame}\t20\t0\t0\t0\t0\t0\t0\t0\t1"]
    path.write_text("\n".join(rows) + "\n")


@pytest.mark.slow
@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed")
def test_mavproxy_ardupilot_wp_load_and_auto_flies_the_mission(tmp_path):
    wp = tmp_path / "square.waypoints"
    _square_waypoints(wp)
    cfg, master = _ap_sitl(speedup=3.0)
    with SitlThread(cfg) as sitl:
        mp = MavProxy(master, cwd=str(tmp_path))
        try:
            mp.expect(r"Received \d+ parameters", 60, since_mark=False)
            mp.cmd(f"wp load {wp}", r"MISSION_ACK: TYPE_MISSION: ACCEPTED")
            mp.cmd("wp list", r"20 0 0\.0+ 0\.0+")  # ArduPilot keeps no location for RTL: frame 0 (measured)
            mp.cmd("mode guided", r"Mode GUIDED")
            mp.cmd("arm throttle", r"ARMED")
            mp.cmd("takeoff 5", r"NAV_TAKEOFF: ACCEPTED")
            _poll(lambda: _state(sitl)[2][2], lambda d: d < -4.5, 30, "takeoff")
            mp.cmd("mode auto", r"Mode AUTO")
            mp.expect(r"Reached command #3", 60)
            mp.expect(r"Mission: 4 RTL", 20)
            _poll(lambda: _state(sitl), lambda st: not st[1], 120, "the RTL item's landing")
            mode, armed, pos, _ = _state(sitl)
        finally:
            mp.close()
    assert mode == "AUTO" and math.hypot(pos[0], pos[1]) < 1.0


@pytest.mark.slow
@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed")
def test_mavproxy_px4_wp_load_mission_reposition_rtl(tmp_path):
    """MAVProxy 1.8.75's ``mode NAME`` fails on PX4 (pymavlink's px4_map values are tuples), so the mode goes
    as ``long DO_SET_MODE``, as a user has to with a real PX4; PX4 refuses the RTL item in frame 3 (measured),
    so the file has it in frame 2; and PX4 reads ``guided``'s altitude as AMSL (measured)."""
    bad, wp = tmp_path / "rtl3.waypoints", tmp_path / "square.waypoints"
    _square_waypoints(bad)
    _square_waypoints(wp, rtl_frame=2)
    cfg, master = _px4_sitl(speedup=3.0, params={"RTL_RETURN_ALT": 10.0})
    with SitlThread(cfg) as sitl:
        mp = MavProxy(master, cwd=str(tmp_path))
        try:
            mp.expect(r"Received \d+ parameters", 60, since_mark=False)
            mp.cmd("param show MAV_SYS_ID", r"MAV_SYS_ID\s+1\b")  # INT32, bytewise: MAVProxy decodes it
            mp.cmd(f"wp load {bad}", r"MISSION_ACK: TYPE_MISSION: UNSUPPORTED")
            mp.cmd(f"wp load {wp}", r"MISSION_ACK: TYPE_MISSION: ACCEPTED")
            mp.cmd("arm throttle", r"ARMED")
            mp.cmd("long DO_SET_MODE 1 4 4", r"Mode MISSION")
            _poll(lambda: _state(sitl), lambda st: st[0] == "AUTO.RTL", 90, "the mission's RTL item")
            lat, lon = _latlon(-10, 8)
            mp.cmd(f"guided {lat:.7f} {lon:.7f} {HOME.home_alt_m + 6:.1f}", r"DO_REPOSITION: ACCEPTED")
            _poll(lambda: _state(sitl)[2], lambda p: math.hypot(p[0] + 10, p[1] - 8) < 0.5 and abs(p[2] + 6) < 0.5, 60, "the reposition target")
            mp.cmd("long NAV_RETURN_TO_LAUNCH", r"NAV_RETURN_TO_LAUNCH: ACCEPTED")
            _poll(lambda: _state(sitl), lambda st: not st[1], 120, "RTL landing and disarming")
            mode = _state(sitl)[0]
        finally:
            mp.close()
    assert mode == "AUTO.RTL"


# ---- MAVSDK mission plugin -------------------------------------------------------------------------

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402


def _wp(north: float, east: float, alt: float, speed: float = 5.0) -> MissionItem:
    lat, lon = _latlon(north, east)
    nan = math.nan
    return MissionItem(lat, lon, alt, speed, True, nan, nan, MissionItem.CameraAction.NONE, nan, nan, nan, nan, nan, MissionItem.VehicleAction.NONE)


def _mavsdk_mission(cfg: SitlConfig, url: str, items: list[MissionItem], takeoff_first: bool) -> tuple[bool, list]:
    with SitlThread(cfg) as sitl:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            assert int(sdk.add_any_connection(url)) == 0
            system = sdk.first_autopilot(10.0)
            assert system is not None
            mis, act, tel = Mission(system), Action(system), Telemetry(system)
            mis.upload_mission(MissionPlan(items))
            _poll(tel.health_all_ok, bool, 10, "health ok")
            act.arm()
            if takeoff_first:
                act.set_takeoff_altitude(5.0)
                act.takeoff()
                _poll(lambda: tel.position().relative_altitude_m, lambda a: a > 4.5, 20, "takeoff")
            mis.start_mission()
            _poll(mis.is_mission_finished, bool, 60, "MAVSDK's mission finished")
            items_on_vehicle = sitl.call(lambda s: [(it.seq, it.command) for it in s.swarm.vehicles[0].mission.items])
            pos = sitl.call(lambda s: s.swarm.pos[0].tolist())
        finally:
            sdk.destroy()
    return pos, items_on_vehicle


def test_mavsdk_mission_plugin_px4_upload_and_start():
    cfg, _ = _px4_sitl(speedup=4.0)
    url = f"udpin://127.0.0.1:{cfg.udp_remote_base}"
    pos, items = _mavsdk_mission(cfg, url, [_wp(20, 0, 5), _wp(20, 15, 5)], takeoff_first=False)
    assert [c for _, c in items] == [16, 178, 16, 178]  # MAVSDK adds a DO_CHANGE_SPEED after each waypoint
    assert math.hypot(pos[0] - 20, pos[1] - 15) < 3.5 and abs(pos[2] + 5) < 0.3  # within the items' 3 m acceptance


@pytest.mark.slow
def test_mavsdk_mission_plugin_ardupilot_after_takeoff():
    """On ArduPilot item 0 is home: MAVSDK 4.1 sends the plan from seq 0 and ArduPilot (AP_Mission::replace_cmd)
    ignores that item, so the plan starts with a throwaway item; and ArduCopter refuses AUTO on the ground without
    a takeoff item, so the copter takes off (GUIDED) first."""
    cfg, master = _ap_sitl(speedup=4.0)
    url = "tcpout://" + master.split(":", 1)[1]
    pos, items = _mavsdk_mission(cfg, url, [_wp(0, 0, 5), _wp(15, 0, 5), _wp(15, 15, 5)], takeoff_first=True)
    assert [c for _, c in items][1:] == [178, 16, 178, 16, 178]
    assert math.hypot(pos[0] - 15, pos[1] - 15) < 3.5


# ---- a QGroundControl-style GCS on the 14550 recipe ----------------------------------------------------


def test_qgc_style_gcs_on_the_one_port_recipe():
    """``swarmguard sitl -n 3 --udp-remote-base 14550 --udp-remote-stride 0`` (here an OS-assigned port stands for
    14550): every vehicle streams to the GCS, latches onto it once it hears its heartbeat, answers its commands
    and mission requests; the GCS heartbeats are handled, not counted as unknown."""
    qgc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    qgc.bind(("127.0.0.1", 0))
    qgc.settimeout(0.1)
    port = qgc.getsockname()[1]
    cmd = [sys.executable, "-m", "bridge.cli", "sitl", "-n", "3", "--udp-remote-base", str(port), "--udp-remote-stride", "0",
           "--udp-local-base", "0", "--peer-rate", "0"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    enc = sg.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = sg.MAVLink(None)
    parser.robust_parsing = True
    addrs: dict[int, tuple] = {}
    got: list = []
    try:
        end = time.monotonic() + 60
        next_hb = 0.0
        acked = set()
        counts_asked = set()
        while time.monotonic() < end and not (len(acked) == 3 and len(counts_asked) == 3):
            if time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 1.0
                for a in set(addrs.values()):
                    qgc.sendto(sg.MAVLink_heartbeat_message(sg.MAV_TYPE_GCS, sg.MAV_AUTOPILOT_INVALID, 0, 0, sg.MAV_STATE_ACTIVE, 3).pack(enc), a)
                for sid, a in addrs.items():  # what QGC does at connect: ask for the mission and the autopilot version
                    if sid not in counts_asked:
                        qgc.sendto(sg.MAVLink_mission_request_list_message(sid, 1, 0).pack(enc), a)
                    if sid not in acked:
                        qgc.sendto(sg.MAVLink_command_long_message(sid, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc), a)
            try:
                data, a = qgc.recvfrom(65536)
            except socket.timeout:
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                sid = msg.get_srcSystem()
                addrs[sid] = a
                got.append(msg)
                if msg.get_type() == "COMMAND_ACK" and msg.command == 520 and msg.result == 0 and msg.target_system == 255:
                    acked.add(sid)
                if msg.get_type() == "MISSION_COUNT" and msg.target_system == 255:
                    counts_asked.add(sid)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        qgc.close()
    assert sorted(addrs) == [1, 2, 3] and acked == {1, 2, 3} and counts_asked == {1, 2, 3}
    assert {m_.get_type() for m_ in got} >= {"HEARTBEAT", "GLOBAL_POSITION_INT", "SYS_STATUS", "VFR_HUD", "GPS_RAW_INT", "AUTOPILOT_VERSION"}
    assert len(set(addrs.values())) == 3  # one UDP endpoint per vehicle, as PX4 SITL instances
    assert proc.returncode == 130 and "counters:" in out and "interrupted: kept" in out  # SIGINT: exit 130 (issue 15)
    assert "vehicle_rx_unhandled" not in out  # GCS heartbeats are handled


# ---- the dialect for standard tools ----------------------------------------------------------------------


def _tlog_with_peer_reports(path) -> int:
    from sim.sitl.vehicle import Swarm, m

    sw = Swarm(SitlConfig(n_vehicles=3, landmarks_ned_m=((5.0, 0.0, -1.0),)))
    enc = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(3)]
    n = 0
    with open(path, "wb") as f:
        t = int(time.time() * 1e6)
        for i, msg in sw.tick(0.0):
            f.write(struct.pack(">Q", t) + msg.pack(enc[i]))
            enc[i].seq = (enc[i].seq + 1) % 256
            t += 1000
            n += msg.get_type() == "SWARM_PEER_REPORT"
    return n


def test_mavlogdump_decodes_peer_reports_through_swarmguard_dialect_run(tmp_path):
    log = tmp_path / "swarm.tlog"
    n = _tlog_with_peer_reports(log)
    r = subprocess.run([sys.executable, "-m", "bridge.cli", "dialect", "run", "mavlogdump.py", "--dialect", "swarmguard", "--types", "SWARM_PEER_REPORT", str(log)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if "SWARM_PEER_REPORT" in ln]
    assert len(lines) == n == 6 and "entity_kind : 1" in r.stdout and "UNKNOWN" not in r.stdout
    # without it the stock tool cannot (the finding), and nothing was written into site-packages
    import pymavlink

    assert not os.path.exists(os.path.join(os.path.dirname(pymavlink.__file__), "dialects", "v20", "swarmguard.py"))


def test_dialect_export_is_a_standalone_module_and_the_mdef_layout(tmp_path):
    out = tmp_path / "dialect"
    r = subprocess.run([sys.executable, "-m", "bridge.cli", "dialect", "export", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "MDEF=" in r.stdout
    assert sorted(p.name for p in (out / "v1.0").iterdir()) == ["common.xml", "minimal.xml", "standard.xml", "swarmguard.xml"]
    code = ("import swarmguard as sg; mav = sg.MAVLink(None, 1, 1); "
            "b = sg.MAVLink_swarm_peer_report_message(5, 0, 0, 1, 1, [1] + [0] * 15, [1.5] + [0.0] * 15, [0.0] * 16, [0.0] * 16).pack(mav); "
            "m = sg.MAVLink(None).parse_char(b); print(m.get_type(), m.north_m[0])")
    r = subprocess.run([sys.executable, "-c", code], cwd=str(tmp_path), env=dict(os.environ, PYTHONPATH=str(out)), capture_output=True, text=True, timeout=180)
    assert r.stdout.split() == ["SWARM_PEER_REPORT", "1.5"], r.stderr
    r = subprocess.run([sys.executable, "-m", "bridge.cli", "dialect", "run", "no-such-tool.py"], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 2 and "not found" in (r.stdout + r.stderr)


def test_generated_dialect_bytecode_is_cached_even_without_bytecode_writing(tmp_path):
    """Every process that decodes MAVLink loads the ~1.8 MB generated module: its __pycache__ entry is written once
    (~0.7 CPU-s of compile saved per process), also under PYTHONDONTWRITEBYTECODE."""
    src = dialect.module_path()
    cache = tmp_path / "cache"
    (cache / "mavlink").mkdir(parents=True)
    shutil.copy(src, cache / "mavlink" / src.name)
    env = dict(os.environ, PYTHONPATH=ROOT, SWARMGUARD_CACHE=str(cache), PYTHONDONTWRITEBYTECODE="1")
    code = "from sim.sitl import dialect; print(dialect.load().MAVLINK_MSG_ID_SWARM_PEER_REPORT)"
    for _ in range(2):  # the second process loads the cached code
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and r.stdout.strip().isdigit(), r.stderr
    assert [p.name for p in (cache / "mavlink" / "__pycache__").iterdir()] == [src.stem + f".{sys.implementation.cache_tag}.pyc"]


@pytest.mark.slow
def test_mdef_recipe_with_stock_mavlogdump_on_a_copy_of_pymavlink(tmp_path):
    """``MDEF=DIR`` makes pymavlink generate the dialect itself -- into its own dialects folder, so the test runs it
    against a copy of pymavlink (first on PYTHONPATH) and checks the real installation is untouched."""
    import pymavlink

    src = os.path.dirname(pymavlink.__file__)
    keep = {"all.py", "ardupilotmega.py", "common.py", "minimal.py", "standard.py", "__init__.py"}
    shutil.copytree(src, tmp_path / "pm" / "pymavlink",
                    ignore=lambda d, names: [n for n in names if (os.path.basename(d) in ("v10", "v20") and n not in keep) or n == "__pycache__"])
    out = tmp_path / "dialect"
    subprocess.run([sys.executable, "-m", "bridge.cli", "dialect", "export", str(out)], cwd=ROOT, check=True, capture_output=True, timeout=120)
    log = tmp_path / "swarm.tlog"
    n = _tlog_with_peer_reports(log)
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "pm"), MDEF=str(out), MAVLINK20="1")
    tool = shutil.which("mavlogdump.py")
    r = subprocess.run([sys.executable, tool, "--dialect", "swarmguard", "--types", "SWARM_PEER_REPORT", str(log)], cwd=str(tmp_path), env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sum("SWARM_PEER_REPORT" in ln for ln in r.stdout.splitlines()) == n
    assert (tmp_path / "pm" / "pymavlink" / "dialects" / "v20" / "swarmguard.py").exists()
    assert not os.path.exists(os.path.join(src, "dialects", "v20", "swarmguard.py"))


@pytest.mark.slow
@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed")
def test_mavproxy_with_the_dialect_decodes_peer_reports(tmp_path):
    cfg, master = _px4_sitl(speedup=1.0, landmarks_ned_m=((5.0, 0.0, -1.0),))
    with SitlThread(cfg):
        mp = MavProxy(master, "--dialect", "swarmguard", cwd=str(tmp_path), prefix=[sys.executable, "-m", "bridge.cli", "dialect", "run", MAVPROXY])
        try:
            mp.expect(r"Received \d+ parameters", 60, since_mark=False)
            m_ = mp.cmd("status SWARM_PEER_REPORT", r"SWARM_PEER_REPORT \{[^}]*count : \d+")
        finally:
            mp.close()
    assert "count : " in m_.group(0)
