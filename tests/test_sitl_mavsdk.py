"""The SITL against the real MAVSDK 4.x (ctypes over libcmavsdk): discovery, telemetry, arm, takeoff, offboard."""

from __future__ import annotations

import math
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402

from sim.sitl.config import SitlConfig  # noqa: E402
from sim.sitl.net import SitlThread, free_port_block  # noqa: E402


def _wait(pred, timeout_s: float, what: str, step: float = 0.05):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


def _sample_ned(tel: Telemetry, seconds: float):
    """(wall time, north, east, down) samples of position_velocity_ned."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        p = tel.position_velocity_ned().position
        out.append((time.monotonic(), p.north_m, p.east_m, p.down_m))
        time.sleep(0.05)
    return out


def _fly_offboard(system, v_n: float, v_e: float, takeoff_alt: float, before_stop=None):
    tel, act, off = Telemetry(system), Action(system), Offboard(system)
    _wait(lambda: math.isfinite(tel.position().latitude_deg), 5.0, "a GLOBAL_POSITION_INT fix")
    act.arm()
    _wait(lambda: tel.armed(), 5.0, "armed telemetry")
    act.takeoff()
    _wait(lambda: -tel.position_velocity_ned().position.down_m > takeoff_alt - 0.2, 15.0, "takeoff altitude")
    off.set_velocity_ned(VelocityNedYaw(v_n, v_e, 0.0, 0.0))
    off.start()
    assert off.is_active()
    time.sleep(1.0)  # accelerate
    samples = _sample_ned(tel, 2.5)
    pv = tel.position_velocity_ned()
    if before_stop is not None:
        before_stop()
    off.stop()
    return samples, pv


def _mean_velocity(samples):
    (t0, n0, e0, d0), (t1, n1, e1, d1) = samples[0], samples[-1]
    dt = t1 - t0
    return (n1 - n0) / dt, (e1 - e0) / dt, (d1 - d0) / dt


def test_mavsdk_px4_discovers_every_vehicle_and_flies_offboard_velocity():
    n = 3
    base = free_port_block(n, kind="udp")
    cfg = SitlConfig(n_vehicles=n, udp_remote_base=base, udp_local_base=0, telemetry_rate_hz=20.0)
    with SitlThread(cfg):
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            for i in range(n):  # PX4 SITL convention: vehicle i on udp 14540+i (here: base+i)
                assert int(sdk.add_any_connection(f"udpin://127.0.0.1:{base + i}")) == 0  # ConnectionResult.SUCCESS
            _wait(lambda: sdk.system_count() == n, 10.0, f"{n} systems")
            systems = {s.get_system_id(): s for s in sdk.get_systems()}
            assert sorted(systems) == [1, 2, 3]
            _wait(lambda: all(s.is_connected() and s.has_autopilot() for s in systems.values()), 5.0, "connected autopilots")
            tels = {}
            for sid, s in systems.items():
                tel = tels[sid] = Telemetry(s)
                pos = _wait(lambda: (p := tel.position()) and math.isfinite(p.latitude_deg) and p, 5.0, f"position of {sid}")
                assert pos.latitude_deg == pytest.approx(cfg.home_lat_deg, abs=1e-3)
                assert pos.absolute_altitude_m == pytest.approx(cfg.home_alt_m, abs=0.1) and abs(pos.relative_altitude_m) < 0.1
                pv = tel.position_velocity_ned()
                assert abs(pv.position.north_m) < 0.01 and abs(pv.velocity.north_m_s) < 0.01  # on its own origin, at rest
            samples, pv = _fly_offboard(systems[2], 1.5, -1.0, takeoff_alt=cfg.takeoff_alt_m)
            vn, ve, vd = _mean_velocity(samples)
            # the right way at the right speed (wall-clock sampling on a loaded machine: 15 %)
            assert vn == pytest.approx(1.5, rel=0.15) and ve == pytest.approx(-1.0, rel=0.15) and abs(vd) < 0.1
            assert pv.velocity.north_m_s == pytest.approx(1.5, abs=0.05) and pv.velocity.east_m_s == pytest.approx(-1.0, abs=0.05)
            # the others stayed on the ground
            for sid in (1, 3):
                assert abs(tels[sid].position_velocity_ned().position.down_m) < 0.01
        finally:
            sdk.destroy()


def test_mavsdk_ardupilot_tcp_guided_offboard():
    base = free_port_block(1, kind="tcp", stride=10)
    cfg = SitlConfig(n_vehicles=1, autopilot="ardupilot", tcp_base=base, telemetry_rate_hz=20.0)
    with SitlThread(cfg) as sitl:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            assert int(sdk.add_any_connection(f"tcpout://127.0.0.1:{base}")) == 0
            system = sdk.first_autopilot(10.0)
            assert system is not None and system.get_system_id() == 1
            modes = []
            samples, pv = _fly_offboard(system, 0.0, 2.0, takeoff_alt=1.5, before_stop=lambda: modes.append(sitl.call(lambda s: s.swarm.vehicles[0].custom_mode)))
            vn, ve, _ = _mean_velocity(samples)
            assert ve == pytest.approx(2.0, rel=0.15) and abs(vn) < 0.2
            assert modes == [4]  # MAVSDK's offboard on ArduPilot = GUIDED (its stop() then switches to BRAKE)
        finally:
            sdk.destroy()
