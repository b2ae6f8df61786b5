"""Launching the real ArduCopter / PX4 (SIH) SITL builds for tests (skipped unless the environment names them).

- ``SWARMGUARD_ARDUPILOT_SITL``: the ``arducopter`` binary (``--board sitl`` build), with
  ``SWARMGUARD_ARDUPILOT_DEFAULTS``: its ``copter.parm``;
- ``SWARMGUARD_PX4_SITL``: the ``build/px4_sitl_default`` folder (SIH quadrotor, no Gazebo).

Instances are picked among numbers whose fixed ports are free now (another run may hold instance 0); every
process runs in its own session in a test's temporary folder and is stopped by its process group.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

AP_BIN = os.environ.get("SWARMGUARD_ARDUPILOT_SITL", "")
AP_DEF = os.environ.get("SWARMGUARD_ARDUPILOT_DEFAULTS", "")
PX4_DIR = os.environ.get("SWARMGUARD_PX4_SITL", "")
AP_HOME = (-35.363261, 149.165230, 584.0)
"""ArduPilot's CMAC home (its SITL default)."""
PX4_HOME = (47.397742, 8.545594, 489.4)
"""PX4 SITL's default home (Zurich)."""
M_PER_DEG_LAT = 111319.5

HAVE_AP = bool(AP_BIN and os.access(AP_BIN, os.X_OK) and os.path.isfile(AP_DEF))
HAVE_PX4 = bool(PX4_DIR and os.access(os.path.join(PX4_DIR, "bin", "px4"), os.X_OK))
needs_ardupilot = pytest.mark.skipif(not HAVE_AP, reason="no real ArduCopter SITL (set SWARMGUARD_ARDUPILOT_SITL and SWARMGUARD_ARDUPILOT_DEFAULTS)")
needs_px4 = pytest.mark.skipif(not HAVE_PX4, reason="no real PX4 SITL (set SWARMGUARD_PX4_SITL to its build/px4_sitl_default)")

TCP, UDP = socket.SOCK_STREAM, socket.SOCK_DGRAM


def free(port: int, kind: int = TCP) -> bool:
    with socket.socket(socket.AF_INET, kind) as so:
        try:
            so.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def instances(ports_of: Callable[[int], Sequence[int]], n: int, kinds: Sequence[int], first: int = 5, last: int = 59) -> list[int]:
    """``n`` instance numbers in ``first..last`` whose fixed ports are all free now (PX4: at most 9, its rcS gives
    instances above 9 one shared offboard port, 14549)."""
    out = []
    for i in range(first, last + 1):
        if all(free(p, k) for p, k in zip(ports_of(i), kinds)):
            out.append(i)
            if len(out) == n:
                return out
    pytest.skip("no free instance ports for the real SITL")


def ap_ports(i: int) -> tuple[int, ...]:
    """ArduCopter instance i: SERIAL0..2 TCP, RC-in UDP."""
    return 5760 + 10 * i, 5762 + 10 * i, 5763 + 10 * i, 5501 + 10 * i


AP_KINDS = (TCP, TCP, TCP, UDP)


def px4_ports(i: int) -> tuple[int, ...]:
    """PX4 instance i: offboard remote/local, GCS local, payload, gimbal, SIH display (all UDP)."""
    return 14540 + i, 14580 + i, 18570 + i, 14280 + i, 13030 + i, 19450 + i


PX4_KINDS = (UDP,) * 6


def start(args: Sequence[str], cwd: Path, env: dict | None = None, log: Path | None = None) -> subprocess.Popen:
    out = open(log, "wb") if log is not None else subprocess.DEVNULL
    return subprocess.Popen(list(args), cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT if log is not None else subprocess.DEVNULL,
                            start_new_session=True)


def stop(procs: Sequence[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


def home_shifted(home: tuple[float, float, float], north_m: float, east_m: float = 0.0) -> tuple[float, float, float]:
    """``home`` moved by (north, east) metres (flat earth, the SITLs' few-metre offsets)."""
    import math

    lat = home[0] + north_m / M_PER_DEG_LAT
    lon = home[1] + east_m / (M_PER_DEG_LAT * math.cos(math.radians(home[0])))
    return lat, lon, home[2]


def start_ardupilot(i: int, sysid: int, run: Path, home: tuple[float, float, float], *, speedup: float = 1.0,
                    log: Path | None = None) -> subprocess.Popen:
    """ArduCopter instance ``i`` (SERIAL0 on TCP 5760 + 10 i, no wait) with ``sysid`` at ``home``, working dir ``run``."""
    run.mkdir(parents=True, exist_ok=True)
    return start([AP_BIN, "--model", "+", "--speedup", f"{speedup:g}", "--slave", "0", "--defaults", AP_DEF, "--sim-address=127.0.0.1",
                  f"-I{i}", "--home", f"{home[0]:.7f},{home[1]:.7f},{home[2]:g},0", "--serial0", "tcp:0", "--sysid", str(sysid), "-w"],
                 run, log=log)


def start_px4(i: int, run: Path, home: tuple[float, float, float], log: Path | None = None) -> subprocess.Popen:
    """PX4 SIH instance ``i`` (sysid i + 1; offboard link 14580 + i -> 14540 + i) at ``home``, working dir ``run``."""
    run.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim", PX4_HOME_LAT=f"{home[0]:.7f}",
               PX4_HOME_LON=f"{home[1]:.7f}", PX4_HOME_ALT=f"{home[2]:g}")
    return start([os.path.join(PX4_DIR, "bin", "px4"), "-i", str(i), "-d", "-w", str(run), os.path.join(PX4_DIR, "etc")], run, env, log=log)
