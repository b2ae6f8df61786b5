"""The gateway's traffic probes on a real ArduCopter / PX4 SITL (skipped unless a build is named by the environment).

- ``SWARMGUARD_ARDUPILOT_SITL``: the ``arducopter`` binary (``--board sitl`` build), with
  ``SWARMGUARD_ARDUPILOT_DEFAULTS``: its ``copter.parm``;
- ``SWARMGUARD_PX4_SITL``: the ``build/px4_sitl_default`` folder (SIH quadrotor, no Gazebo).

What must hold on their live traffic (docs/reliability.md): ArduPilot's GLOBAL_POSITION_INT zeros before the GPS fix
are never a position nor the origin; its HOME_POSITION (``q`` = NaN) is not dropped; the swarm-frame origin is the first
valid home of a roster vehicle, within metres of the home the SITL was started with, and stays put when PX4 moves its
home at arming; no message makes the gateway raise (``messages_bad`` = 0). Binds loopback only; bounded waits.
"""

import asyncio
import math
import os
import signal
import socket
import subprocess

import pytest

from bridge.gateway import Edge, Gateway, GatewayConfig, StreamRequester
from bridge.links import dialect
from sim.sitl.geo import geodetic_to_ned

m = dialect()
AP_BIN = os.environ.get("SWARMGUARD_ARDUPILOT_SITL", "")
AP_DEF = os.environ.get("SWARMGUARD_ARDUPILOT_DEFAULTS", "")
PX4_DIR = os.environ.get("SWARMGUARD_PX4_SITL", "")
AP_HOME = (-35.363261, 149.165230, 584.0)
PX4_HOME = (47.397742, 8.545594, 489.4)


def _free(port: int, kind=socket.SOCK_STREAM) -> bool:
    with socket.socket(socket.AF_INET, kind) as so:
        try:
            so.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def _instances(ports_of, n: int, kinds) -> list[int]:
    """``n`` instance numbers whose fixed ports are all free now (another run may hold instance 0)."""
    out = []
    for i in range(5, 60):
        if all(_free(p, k) for p, k in zip(ports_of(i), kinds)):
            out.append(i)
            if len(out) == n:
                return out
    pytest.skip("no free instance ports for the real SITL")


def _start(args, cwd, env=None):
    return subprocess.Popen(args, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def _stop(procs):
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


async def _watch(urls, gw, seconds, until=None, controllers=()):
    edge = Edge(urls, gw, controllers=[StreamRequester(sysids=gw.cfg.sysids), *controllers])
    for _ in range(100):  # TCP: until the SITL listens
        try:
            await edge.start()
            break
        except Exception:
            edge.links.clear()
            await asyncio.sleep(0.2)
    else:
        raise AssertionError(f"could not connect to {urls}")
    stop = asyncio.Event()
    run = asyncio.ensure_future(edge.run(stop))
    loop = asyncio.get_running_loop()
    t_end = loop.time() + seconds
    while loop.time() < t_end and not run.done():
        if until is not None and until():
            break
        await asyncio.sleep(0.2)
    stop.set()
    await run
    return edge


@pytest.mark.skipif(not (AP_BIN and os.access(AP_BIN, os.X_OK) and os.path.isfile(AP_DEF)),
                    reason="no real ArduCopter SITL (set SWARMGUARD_ARDUPILOT_SITL and SWARMGUARD_ARDUPILOT_DEFAULTS)")
def test_real_ardupilot_traffic_pre_fix_zeros_nan_q_and_the_origin(tmp_path):
    procs = []
    tcp = socket.SOCK_STREAM
    inst = _instances(lambda i: (5760 + 10 * i, 5762 + 10 * i, 5763 + 10 * i, 5501 + 10 * i), 2, (tcp, tcp, tcp, socket.SOCK_DGRAM))
    try:
        for k, i in enumerate(inst):
            run = tmp_path / f"ap{i}"
            run.mkdir()
            lat = AP_HOME[0] + k * 10 / 111319.5
            procs.append(_start([AP_BIN, "--model", "+", "--speedup", "1", "--slave", "0", "--defaults", AP_DEF, "--sim-address=127.0.0.1",
                                 f"-I{i}", "--home", f"{lat:.7f},{AP_HOME[1]},{AP_HOME[2]},353", "--serial0", "tcp:0", "--sysid", str(k + 1), "-w"],
                                run))
        gw = Gateway(GatewayConfig(sysids=(1, 2)))
        edge = asyncio.run(_watch([f"tcp://127.0.0.1:{5760 + 10 * i}" for i in inst], gw, 90.0,
                                  until=lambda: gw.origin is not None and gw.counters["homes"] >= 2 and all(
                                      v.pos_ned_m is not None for v in gw.vehicles.values())))
    finally:
        _stop(procs)
    c = gw.counters
    assert c["messages_bad"] == 0 and edge.errors == 0 and gw.members() == (1, 2)
    assert c["positions_no_fix"] > 0  # it did send zeros before the fix; none became a position
    assert c["homes"] >= 1 and gw.origin_source is not None and "sysid" in gw.origin_source
    assert math.hypot(*geodetic_to_ned(*gw.origin, *AP_HOME)[:2]) < 20.0
    for s, v in gw.vehicles.items():
        assert v.pos_ned_m is not None and math.hypot(*v.pos_ned_m[:2]) < 50.0, (s, v.pos_ned_m)
    print(f"ArduCopter x2: {c['messages']} messages, positions_no_fix {c['positions_no_fix']}, homes {c['homes']}, fields_nan "
          f"{c['fields_nan']}, origin {gw.origin_source} ({math.hypot(*geodetic_to_ned(*gw.origin, *AP_HOME)[:2]):.2f} m from the SITL home)")


@pytest.mark.skipif(not (PX4_DIR and os.access(os.path.join(PX4_DIR, "bin", "px4"), os.X_OK)),
                    reason="no real PX4 SITL (set SWARMGUARD_PX4_SITL to its build/px4_sitl_default)")
def test_real_px4_traffic_nan_fields_home_moves_and_the_origin_stays(tmp_path):
    run = tmp_path / "px4"
    run.mkdir()
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim", PX4_HOME_LAT=str(PX4_HOME[0]),
               PX4_HOME_LON=str(PX4_HOME[1]), PX4_HOME_ALT=str(PX4_HOME[2]))
    udp = socket.SOCK_DGRAM
    (i,) = _instances(lambda i: (14540 + i, 14580 + i, 18570 + i, 14280 + i, 13030 + i, 19450 + i), 1, (udp,) * 6)
    proc = _start([os.path.join(PX4_DIR, "bin", "px4"), "-i", str(i), "-d", "-w", str(run), os.path.join(PX4_DIR, "etc")], run, env)

    class Arm:
        """Arms once the vehicle is heard (PX4 moves its home at arming), disarms 3 s later."""

        def __init__(self):
            self.t_arm = None
            self.sent = 0
            self.origin_at_arm = self.home_at_arm = None

        def handle(self, msg, now):
            return []

        def tick(self, now):
            v = gw.vehicles.get(i + 1)
            if v is None or v.pos_ned_m is None or gw.origin is None:
                return []
            if self.t_arm is None:
                self.t_arm, self.origin_at_arm, self.home_at_arm = now, gw.origin, v.home_geo
            arm = now - self.t_arm < 3.0
            if self.sent < 40 and int(now * 2) != int((now - 0.05) * 2):
                self.sent += 1
                return [(i + 1, m.MAVLink_command_long_message(i + 1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0 if arm else 0.0, 0, 0, 0, 0, 0, 0))]
            return []

    try:
        gw = Gateway(GatewayConfig(sysids=(i + 1,)))
        arm = Arm()
        edge = asyncio.run(_watch([f"udpin://127.0.0.1:{14540 + i}"], gw, 60.0, controllers=[arm],
                                  until=lambda: arm.t_arm is not None and arm.sent >= 12))
    finally:
        _stop([proc])
    c = gw.counters
    assert c["messages_bad"] == 0 and edge.errors == 0 and gw.members() == (i + 1,)
    assert gw.origin_source in (f"HOME_POSITION of sysid {i + 1}", f"GLOBAL_POSITION_INT of sysid {i + 1} after GPS fix")
    assert math.hypot(*geodetic_to_ned(*gw.origin, *PX4_HOME)[:2]) < 20.0
    assert arm.origin_at_arm is not None and gw.origin == arm.origin_at_arm  # set once, whatever its home did since
    moved = geodetic_to_ned(*gw.vehicles[i + 1].home_geo, *arm.home_at_arm)
    print(f"PX4: {c['messages']} messages, homes {c['homes']}, fields_nan {c['fields_nan']}, origin {gw.origin_source}, home moved "
          f"{math.hypot(*moved):.2f} m after arming, origin unchanged")
    assert math.hypot(*gw.vehicles[i + 1].pos_ned_m[:2]) < 20.0
