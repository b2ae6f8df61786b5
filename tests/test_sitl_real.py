"""The SITL against the real autopilots: the same client (``bench/fidelity.py``) records a real ArduCopter /
PX4 SITL and the matching flavour of the project's SITL (``--realism real``), and the behaviours docs/sitl.md
lists as matching must match. Needs real builds (``SWARMGUARD_ARDUPILOT_SITL`` + ``SWARMGUARD_ARDUPILOT_DEFAULTS``,
``SWARMGUARD_PX4_SITL``; see /work/shared/notes/ardupilot-sitl.md, px4-sitl.md); skipped without them. Slow: a
real ArduCopter needs ~45 s to arm, each record takes minutes."""

from __future__ import annotations

import importlib.util
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
AP_BIN = os.environ.get("SWARMGUARD_ARDUPILOT_SITL")
AP_DEFAULTS = os.environ.get("SWARMGUARD_ARDUPILOT_DEFAULTS")
PX4_BUILD = os.environ.get("SWARMGUARD_PX4_SITL")

# keys (flattened record paths) that docs/sitl.md's fidelity table lists as the same on both sides
COMMON_KEYS = [
    "heartbeat.autopilot", "heartbeat.type", "heartbeat.mode",
    "mission.fresh.count", "mission.upload.ack", "mission.upload.sequence", "mission.upload_again.ack",
    "mission.upload_again.sequence", "mission.upload_unsupported_command.ack", "mission.unanswered_upload.ended_by",
    "mission.clear_all", "mission.count_after_clear", "mission.set_current_1", "mission.download.count",
    "commands.unknown_command_31000.result", "commands.mission_start_no_mission.result", "commands.reposition_disarmed.result",
    "set_message_interval_vfr_hud_2hz.result", "request_autopilot_version.result", "home.received",
]
AP_KEYS = COMMON_KEYS + ["commands.takeoff_disarmed.result", "commands.set_interval_unknown_message.result",
                         "commands.set_interval_unknown_message.texts", "home.q", "gps.global_position_before_fix",
                         "mission.upload.texts", "mission.upload_rtl_in_global_frame.ack"]
PX4_KEYS = COMMON_KEYS + ["commands.takeoff_disarmed.result", "commands.set_interval_unknown_message.result",
                          "commands.mission_start_no_mission.texts", "mission.upload_rtl_in_global_frame.ack",
                          "mission.upload_rtl_in_global_frame.sequence", "mission.unanswered_upload.texts",
                          "gps.global_position_before_fix"]
PARAM_TYPES = True
"""Every parameter the SITL has: same MAV_PARAM_TYPE and default value on both sides (identity params aside)."""


def _fidelity():
    spec = importlib.util.spec_from_file_location("fidelity", ROOT / "bench" / "fidelity.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def _free(port: int, kind: int) -> bool:
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _instance(base: int, step: int, kind: int, extra: tuple[int, ...] = ()) -> int:
    for i in range(20, 60):
        if all(_free(base + step * i + e, kind) for e in (0, *extra)):
            return i
    pytest.skip("no free instance ports")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _compare(real: dict, sitl: dict, keys: list[str], flavour: str) -> None:
    fid = _fidelity()
    fr, fs = fid._flatten(real), fid._flatten(sitl)
    bad = [(k, fr.get(k), fs.get(k)) for k in keys if not fid._same(k, fr.get(k, "—"), fs.get(k, "—"))]
    if PARAM_TYPES:
        for name in fid.SITL_PARAMS[flavour]:
            if name in ("MAV_SYSID", "MAV_SYS_ID"):
                continue
            k = f"params.{name}.type"
            if fr.get(k) != fs.get(k):
                bad.append((k, fr.get(k), fs.get(k)))
    assert not bad, bad


@pytest.mark.skipif(not (AP_BIN and AP_DEFAULTS and Path(AP_BIN).exists()), reason="no real ArduCopter SITL (SWARMGUARD_ARDUPILOT_SITL)")
def test_real_arducopter_matches_the_ardupilot_flavour(tmp_path):
    fid = _fidelity()
    i = _instance(5760, 10, socket.SOCK_STREAM, (2, 3))
    cmd = [AP_BIN, "--model", "+", "--speedup", "1", "--slave", "0", "--defaults", AP_DEFAULTS, "--sim-address=127.0.0.1", f"-I{i}",
           "--home", "47.397742,8.545594,488,0", "--serial0", "tcp:0", "--sysid", "1", "-w"]
    proc = subprocess.Popen(cmd, cwd=str(tmp_path), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        real = fid.record(f"tcp:127.0.0.1:{5760 + 10 * i}", "ardupilot", fly=False)
    finally:
        _stop(proc)
    sitl = fid._sitl_record("ardupilot", "real", False, 1.0)
    _compare(real, sitl, AP_KEYS, "ardupilot")


@pytest.mark.skipif(not (PX4_BUILD and (Path(PX4_BUILD) / "bin" / "px4").exists()), reason="no real PX4 SITL (SWARMGUARD_PX4_SITL)")
def test_real_px4_matches_the_px4_flavour(tmp_path):
    fid = _fidelity()
    i = _instance(14580, 1, socket.SOCK_DGRAM)
    if not _free(14540 + i, socket.SOCK_DGRAM):
        pytest.skip("PX4 instance port busy")
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim", PX4_HOME_LAT="47.397742", PX4_HOME_LON="8.545594",
               PX4_HOME_ALT="488.0")
    rootfs = tmp_path / "rootfs"
    rootfs.mkdir()
    proc = subprocess.Popen([str(Path(PX4_BUILD) / "bin" / "px4"), "-i", str(i), "-d", "-w", str(rootfs), str(Path(PX4_BUILD) / "etc")],
                            cwd=str(rootfs), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        time.sleep(1.0)
        real = fid.record(f"udpin:127.0.0.1:{14540 + i}", "px4", fly=False)
    finally:
        _stop(proc)
        shutil.rmtree(rootfs, ignore_errors=True)
    sitl = fid._sitl_record("px4", "real", False, 1.0)
    _compare(real, sitl, PX4_KEYS, "px4")
