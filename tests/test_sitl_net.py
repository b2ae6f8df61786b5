"""The SITL on real loopback sockets with a real pymavlink peer (mavutil), bad bytes, and the CLI."""

from __future__ import annotations

import os
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest
from pymavlink import mavutil

from sim.attacks import BiasAttack
from sim.sitl import dialect
from sim.sitl.config import SitlConfig
from sim.sitl.net import SitlThread, _ephemeral_low, free_port_block

sg = dialect.load()
TIMEOUT = 5.0


def _recv(conn, mtype, timeout=TIMEOUT, cond=None, src=None):
    """First message of type mtype (from sysid src) satisfying cond within timeout, else fail."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = conn.recv_match(type=mtype, blocking=True, timeout=max(0.05, end - time.monotonic()))
        if msg is None:
            continue
        if src is not None and msg.get_srcSystem() != src:
            continue
        if cond is None or cond(msg):
            return msg
    pytest.fail(f"no {mtype} (src {src}) within {timeout} s")


def _command(conn, sysid, cmd, *params):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(sysid, 1, cmd, 0, *p)
    return _recv(conn, "COMMAND_ACK", cond=lambda a: a.command == cmd, src=sysid)


def _px4_sitl(n=2, **kw):
    base = free_port_block(n, kind="udp")
    cfg = SitlConfig(n_vehicles=n, udp_remote_base=base, udp_local_base=0, telemetry_rate_hz=20.0, **kw)
    return cfg, base


def _udpin_any():
    """A mavutil udpin connection on an OS-assigned port (no race with other tests); returns (conn, port)."""
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190, dialect="swarmguard")
    return conn, conn.port.getsockname()[1]


def _poll(fn, pred, timeout=TIMEOUT, what="condition"):
    """Call fn() until pred(value) holds (bounded); returns the value."""
    end = time.monotonic() + timeout
    while True:
        v = fn()
        if pred(v):
            return v
        if time.monotonic() > end:
            pytest.fail(f"timed out after {timeout} s waiting for {what}: {v!r}")
        time.sleep(0.02)


class _Lines:
    """A subprocess's stdout lines through a reader thread, so every read has a deadline."""

    def __init__(self, stream):
        self.q: queue.Queue = queue.Queue()
        self.t = threading.Thread(target=self._pump, args=(stream,), daemon=True)
        self.t.start()

    def _pump(self, stream):
        for line in iter(stream.readline, ""):
            self.q.put(line)
        self.q.put(None)

    def until(self, marker: str, timeout: float) -> str:
        """Lines up to the first containing ``marker`` (or EOF / the deadline)."""
        out, end = [], time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.q.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            out.append(line)
            if marker in line:
                break
        return "".join(out)

    def rest(self, timeout: float) -> str:
        return self.until("\0never\0", timeout)


def test_px4_udp_with_mavutil_peer():
    cfg, base = _px4_sitl(2, speedup=2.0)
    with SitlThread(cfg) as sitl:
        # vehicle 2 sends to base+1, PX4 SITL's per-instance offboard port convention
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{base + 1}", source_system=255, source_component=190, dialect="swarmguard")
        try:
            hb = _recv(conn, "HEARTBEAT", src=2)
            assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
            types = set()
            want = {"HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "SWARM_PEER_REPORT",
                    "HOME_POSITION", "VFR_HUD", "GPS_RAW_INT", "BATTERY_STATUS", "SYSTEM_TIME", "MISSION_CURRENT"}
            end = time.monotonic() + 5.0
            while time.monotonic() < end and not want <= types:
                msg = conn.recv_match(blocking=True, timeout=0.5)
                if msg is not None:
                    assert msg.get_srcSystem() == 2  # only vehicle 2 talks on this port
                    types.add(msg.get_type())
            assert want <= types
            assert _command(conn, 2, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
            _recv(conn, "HEARTBEAT", src=2, cond=lambda h: h.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            assert _command(conn, 2, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7).result == 0
            gpi = _recv(conn, "GLOBAL_POSITION_INT", src=2, timeout=10.0, cond=lambda g: g.relative_alt > 2000)
            assert gpi.alt == pytest.approx(cfg.home_alt_m * 1000 + gpi.relative_alt, abs=2)
            # AUTOPILOT_VERSION on request
            ack = _command(conn, 2, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, mavutil.mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            assert ack.result == 0
            _recv(conn, "AUTOPILOT_VERSION", src=2)
            # land: descends, disarms
            assert _command(conn, 2, mavutil.mavlink.MAV_CMD_NAV_LAND).result == 0
            _recv(conn, "HEARTBEAT", src=2, timeout=15.0, cond=lambda h: not h.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            peer = _recv(conn, "SWARM_PEER_REPORT", src=2, cond=lambda r: r.entity_kind == 0)
            assert sorted(peer.ids[: peer.count]) == [1, 2]
        finally:
            conn.close()
        counters = sitl.call(lambda s: s.all_counters())
    assert counters["vehicle_commands"] >= 4 and counters["rx_bad_crc"] == 0


def test_ardupilot_tcp_with_mavutil_peer_guided_velocity():
    base = free_port_block(2, kind="tcp", stride=10)
    cfg = SitlConfig(n_vehicles=2, autopilot="ardupilot", tcp_base=base, telemetry_rate_hz=20.0, speedup=2.0)
    with SitlThread(cfg) as sitl:
        assert sitl.ports == [base, base + 10]
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{base + 10}", source_system=255, source_component=190, dialect="swarmguard")
        try:
            hb = _recv(conn, "HEARTBEAT", src=2)
            assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            conn.mav.command_long_send(2, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)  # GUIDED
            _recv(conn, "HEARTBEAT", src=2, cond=lambda h: h.custom_mode == 4)
            assert _command(conn, 2, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
            assert _command(conn, 2, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0).result == 0
            _recv(conn, "GLOBAL_POSITION_INT", src=2, timeout=10.0, cond=lambda g: g.relative_alt > 2850)
            # ArduPilot's velocity-only type_mask 3527, east 2 m/s, re-sent faster than GUID_TIMEOUT
            samples = []
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                conn.mav.set_position_target_local_ned_send(0, 2, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0)
                nxt = time.monotonic() + 0.1
                while time.monotonic() < nxt:  # keep the stream drained: newest samples only
                    msg = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.02)
                    if msg is not None and msg.get_srcSystem() == 2:
                        samples.append(msg)
            # skip the first second (acceleration), then displacement over simulated time
            t_first = samples[0].time_boot_ms
            late = [s for s in samples if s.time_boot_ms - t_first >= 1000]
            assert len(late) >= 10
            start, end = late[0], late[-1]
            dt = (end.time_boot_ms - start.time_boot_ms) / 1000.0
            assert end.vy == pytest.approx(2.0, abs=0.05)
            assert (end.y - start.y) / dt == pytest.approx(2.0, rel=0.2)
            assert abs(end.x - start.x) < 0.1
        finally:
            conn.close()


def _garbage_packets():
    """Bytes a broken or hostile peer might send."""
    good = sg.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(sg.MAVLink(None, 255, 190))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    unknown_id = bytearray(good)
    unknown_id[7:10] = (60123).to_bytes(3, "little")  # id nobody defines (CRC can't be checked: dropped)
    nan_sp = sg.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 3527, 0, 0, 0, float("nan"), 0, 0, 0, 0, 0, 0, 0).pack(sg.MAVLink(None, 255, 190))
    wrong_target = sg.MAVLink_command_long_message(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(sg.MAVLink(None, 255, 190))
    return [b"\x00\x01garbage" * 20, bytes(bad_crc), good[:9], bytes(unknown_id), os.urandom(300), b"\xfd", nan_sp, wrong_target, struct.pack("<B", 0xFE) * 600]


def test_malformed_bytes_are_dropped_and_counted_never_crash():
    rx, base = _udpin_any()
    cfg = SitlConfig(n_vehicles=1, udp_remote_base=base, udp_local_base=0)
    with SitlThread(cfg) as sitl:
        port = sitl.ports[0]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            _recv(rx, "HEARTBEAT", src=1)
            for _ in range(3):
                for pkt in _garbage_packets():
                    tx.sendto(pkt, ("127.0.0.1", port))
            c = _poll(lambda: sitl.call(lambda s: s.all_counters()), lambda c: c["rx_datagrams"] >= 27, what="27 datagrams counted")
            assert c["rx_bad_crc"] >= 3 and c["rx_malformed"] >= 3 and c["vehicle_rx_nan"] == 3 and c["vehicle_rx_unknown_target"] == 3
            assert c["rx_datagrams"] == 27
            # still alive and answering properly -- to the sender of the last valid packet (PX4 behaviour)
            ok = sg.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(sg.MAVLink(None, 255, 190))
            tx.sendto(ok, ("127.0.0.1", port))
            tx.settimeout(0.5)
            parser = sg.MAVLink(None)
            got = []
            end = time.monotonic() + TIMEOUT
            while time.monotonic() < end and not any(x.get_type() == "COMMAND_ACK" for x in got):
                try:
                    got += parser.parse_buffer(tx.recv(65536)) or []
                except socket.timeout:
                    pass
            ack = [x for x in got if x.get_type() == "COMMAND_ACK"]
            assert ack and ack[0].result == 0 and ack[0].command == 400
        finally:
            tx.close()
            rx.close()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cli_prints_endpoints_and_stops_cleanly_on_signal(tmp_path, sig):
    base = free_port_block(2, kind="udp")
    truth = tmp_path / "truth.jsonl"
    cmd = [sys.executable, "-m", "bridge.cli", "sitl", "-n", "2", "--udp-remote-base", str(base), "--udp-local-base", "0",
           "--byzantine", "2", "--attack", "bias,mu=1.0,sigma=0.1", "--mission", "mission_files/sitl_square.plan", "--truth-log", str(truth)]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen(cmd, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = _Lines(proc.stdout)
        text = lines.until("Ctrl-C", timeout=180)  # every read bounded (reader thread)
        assert f"-> 127.0.0.1:{base}" in text and f"-> 127.0.0.1:{base + 1}" in text and "3 landmarks" in text
        time.sleep(0.5)
        proc.send_signal(sig)
        proc.wait(timeout=20)
        out = lines.rest(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 130, out  # issue 15: every long command exits 130 on SIGINT / SIGTERM
    assert "counters:" in out and out.count("interrupted: kept") == 1 and f"interrupted: kept truth log {truth}" in out
    recs = truth.read_text().splitlines()
    assert len(recs) >= 2 and '"malicious_sysids":[2]' in recs[0]


def test_cli_bad_mission_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.waypoints"
    bad.write_text("QGC WPL 110\n0\t1\t0\t16\n")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-m", "bridge.cli", "sitl", "--mission", str(bad)], cwd=root, capture_output=True, text=True, timeout=180)
    assert r.returncode == 2 and "bad.waypoints:2: expected 12 fields" in (r.stderr + r.stdout)


def test_byzantine_reports_on_the_wire_differ_from_truth_honest_ones_match():
    conn, base = _udpin_any()
    cfg = SitlConfig(n_vehicles=3, udp_remote_base=base, udp_remote_stride=0, udp_local_base=0, byzantine=(3,),
                     attack=BiasAttack(mu=1.0, sigma=0.1),
                     landmarks_ned_m=((8.0, 0.0, -2.0),))
    with SitlThread(cfg) as sitl:
        try:
            reports: dict[int, object] = {}
            end = time.monotonic() + TIMEOUT
            while time.monotonic() < end and len(reports) < 3:
                r = conn.recv_match(type="SWARM_PEER_REPORT", blocking=True, timeout=0.5)
                if r is not None and r.entity_kind == 1:
                    reports[r.get_srcSystem()] = r
            assert sorted(reports) == [1, 2, 3]
            pos = sitl.call(lambda s: s.swarm.pos.numpy().copy())  # vehicles are still on the ground: static truth
        finally:
            conn.close()
    for sid, r in reports.items():
        assert r.count == 1 and r.ids[0] == 0
        true = (8.0 - pos[sid - 1, 0], 0.0 - pos[sid - 1, 1], -2.0 - pos[sid - 1, 2])
        err = max(abs(a - b) for a, b in zip((r.north_m[0], r.east_m[0], r.down_m[0]), true))
        assert (err > 5.0) if sid == 3 else (err < 1e-4), (sid, err)  # bias 1 unit = 10 m


def test_port_in_use_is_an_oserror_at_start():
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 0))
    try:
        port = blocker.getsockname()[1]
        with pytest.raises(OSError):
            SitlThread(SitlConfig(n_vehicles=1, udp_local_base=port, udp_remote_base=port + 1)).start()
    finally:
        blocker.close()


def _acks(sock: socket.socket, seconds: float) -> list:
    """COMMAND_ACKs that arrive on ``sock`` within ``seconds``."""
    parser, got, end = sg.MAVLink(None), [], time.monotonic() + seconds
    sock.settimeout(0.05)
    while time.monotonic() < end:
        try:
            got += parser.parse_buffer(sock.recv(65536)) or []
        except socket.timeout:
            pass
    return [x for x in got if x.get_type() == "COMMAND_ACK"]


@pytest.mark.parametrize("relearn", [False, True])
def test_px4_udp_latches_onto_the_first_valid_peer(relearn):
    """Review #8: PX4 keeps its first partner address; a second sender's commands are answered to the first."""
    rx, base = _udpin_any()
    cfg = SitlConfig(n_vehicles=1, udp_remote_base=base, udp_local_base=0, udp_relearn_remote=relearn)
    cmd = sg.MAVLink_command_long_message(1, 1, 520, 0, 0, 0, 0, 0, 0, 0, 0).pack(sg.MAVLink(None, 255, 190))  # REQUEST_AUTOPILOT_CAPABILITIES
    first, second = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        for s_ in (first, second):
            s_.bind(("127.0.0.1", 0))
        with SitlThread(cfg) as sitl:
            port = sitl.ports[0]
            _recv(rx, "HEARTBEAT", src=1)
            first.sendto(b"\x00garbage" * 10, ("127.0.0.1", port))  # invalid bytes do not count as a partner
            first.sendto(cmd, ("127.0.0.1", port))
            assert [a.command for a in _acks(first, 1.0)] == [520]
            second.sendto(cmd, ("127.0.0.1", port))
            _poll(lambda: sitl.call(lambda s: s.all_counters()["vehicle_commands"]), lambda n: n >= 2, what="second command handled")
            to_first, to_second = _acks(first, 0.5), _acks(second, 0.5)
            if relearn:
                assert to_second and not to_first
            else:
                assert to_first and not to_second  # latched: PX4 answers its partner only
            assert sitl.call(lambda s: s.links[0].remote) == (second if relearn else first).getsockname()
    finally:
        first.close()
        second.close()
        rx.close()


def test_free_port_block_stays_below_the_ephemeral_range():
    """Review #10: blocks drawn in 20000-60000 overlapped ports the OS hands out (bind(0), outgoing sockets)."""
    low = min(_ephemeral_low(), 32768)
    for seed in range(40):
        base = free_port_block(4, kind="udp", stride=10, seed=seed)
        assert 20000 <= base and base + 30 < low


def test_cli_ctrl_c_during_startup_is_clean(tmp_path):
    """Review #9: a Ctrl-C before serve() installed its handlers. The driver sends a real SIGINT to the CLI
    process at a fixed point of its startup (right before the mission file loads), so the test is not timing-bound."""
    drv = (
        "import os, signal, sys\n"
        "import bridge.cli, sim.sitl.missions as M\n"
        "real = M.load_mission\n"
        "def load(*a, **k):\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    return real(*a, **k)\n"
        "M.load_mission = load\n"
        "sys.argv = ['swarmguard', 'sitl', '-n', '1', '--udp-local-base', '0', '--mission', 'mission_files/sitl_square.plan']\n"
        "bridge.cli.main()\n"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    here = signal.getsignal(signal.SIGINT)
    # the child gets SIGINT's default disposition: an ignored SIGINT (inherited through exec from whatever started
    # this process) would make Python install no KeyboardInterrupt handler, and the driver's signal would do nothing
    proc = subprocess.Popen([sys.executable, "-c", drv], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        out, _ = proc.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=30)
        pytest.fail(f"the CLI did not stop on its SIGINT (this process's SIGINT handler: {here!r}); its output:\n{out}")
    r = subprocess.CompletedProcess(proc.args, proc.returncode)
    assert r.returncode == 130, out
    assert "Traceback" not in out and "KeyboardInterrupt" not in out
    assert out.count("interrupted: kept nothing") == 1
