"""Mission files for the SITL (QGC .plan, QGC WPL 110 .waypoints) and the generated MAVLink dialect."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

from sim.sitl import dialect
from sim.sitl.missions import MissionError, load_mission, parse_plan, parse_waypoints

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "mission_files"


@pytest.mark.parametrize("name", ["sitl_square.plan", "sitl_square.waypoints"])
def test_example_missions_load(name):
    ms = load_mission(MISSIONS / name)
    assert ms.home is not None and len(ms.landmarks_ned_m) == 3  # takeoff and RTL items are not landmarks
    n, e, d = ms.landmarks_ned_m[0]
    assert n > 9.0 and abs(e) < 0.01 and d == pytest.approx(-5.0)


def _plan(items, home=(47.0, 8.0, 400.0), **extra):
    doc = {"fileType": "Plan", "version": 1, "mission": {"items": items, "plannedHomePosition": list(home) if home else None}, **extra}
    if home is None:
        del doc["mission"]["plannedHomePosition"]
    return json.dumps(doc)


def _wp(cmd=16, frame=3, lat=47.0001, lon=8.0, alt=10.0):
    return {"type": "SimpleItem", "command": cmd, "frame": frame, "params": [0, 0, 0, None, lat, lon, alt], "autoContinue": True}


def test_plan_frames_and_distances():
    ms = parse_plan(_plan([_wp(frame=3), _wp(frame=0, alt=410.0), _wp(frame=1, lat=3.0, lon=4.0, alt=-2.0)]), "x.plan")
    (n1, e1, d1), (n2, _, d2), local = ms.landmarks_ned_m
    assert n1 == pytest.approx(0.0001 * math.pi / 180 * 6378137.0, rel=1e-6)  # ~11.1 m north
    assert d1 == pytest.approx(-10.0) and d2 == pytest.approx(-10.0)  # 410 m AMSL = 10 m above a 400 m home
    assert local == (3.0, 4.0, -2.0)
    ms = parse_plan(_plan([_wp()], rallyPoints={"points": [[47.0, 8.0001, 5.0]]}), "r.plan")
    assert len(ms.landmarks_ned_m) == 2


@pytest.mark.parametrize(
    "text, match",
    [
        ("{not json", "not valid JSON"),
        (json.dumps({"fileType": "Mission"}), "fileType"),
        (json.dumps({"fileType": "Plan"}), "missing 'mission'"),
        (_plan([{"type": "ComplexItem", "complexItemType": "survey"}]), r"items\[0\].*complex item \(survey\)"),
        (_plan([_wp(lat=95.0)]), r"items\[0\].*latitude 95"),
        (_plan([_wp(frame=2)]), r"items\[0\].*unsupported frame 2"),
        (_plan([_wp(), {"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, 0, "a", 8, 5]}]), r"items\[1\].params\[4\]"),
        (_plan([{"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0]}]), r"items\[0\].params: expected 7"),
        (_plan([_wp()], home=None), "plannedHomePosition"),
    ],
)
def test_bad_plan_is_a_clear_error(text, match):
    with pytest.raises(MissionError, match=match):
        parse_plan(text, "bad.plan")


def test_waypoints_and_bad_waypoints():
    good = "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.0\t8.0\t400\t1\n1\t0\t3\t16\t0\t0\t0\t0\t47.0\t8.0001\t7\t1\n"
    ms = parse_waypoints(good, "g.waypoints")
    assert ms.home == (47.0, 8.0, 400.0)
    (n, e, d), = ms.landmarks_ned_m
    assert abs(n) < 1e-9 and e == pytest.approx(math.radians(1e-4) * 6378137.0 * math.cos(math.radians(47.0)), rel=1e-6) and d == pytest.approx(-7.0)
    cases = [
        ("QGC WPL 100\n", "unsupported header"),
        ("hello\n", "QGC WPL 110"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\n", r":2: expected 12 fields"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.0\tx\t400\t1\n", r":2: malformed number"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.0\t8.0\t400\t1\n1\t0\t3\t16\t0\t0\t0\t0\tnan\t8.0\t5\t1\n", r":3: non-finite"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.0\t8.0\t400\t1\n1\t0\t3\t16\t0\t0\t0\t0\t47.0\t200.0\t5\t1\n", r":3: longitude 200"),
    ]
    for text, match in cases:
        with pytest.raises(MissionError, match=match):
            parse_waypoints(text, "bad.waypoints")


def test_load_mission_file_errors(tmp_path):
    with pytest.raises(MissionError, match="no such mission file"):
        load_mission(tmp_path / "missing.plan")
    p = tmp_path / "m.kml"
    p.write_text("<kml/>")
    with pytest.raises(MissionError, match="unknown mission format '.kml'"):
        load_mission(p)


def test_dialect_generates_from_xml_and_round_trips(tmp_path):
    """mavgen turns the dialect XML into a module (no network, into a fresh folder), and its bytes round-trip."""
    target = tmp_path / "swarmguard_fresh.py"
    dialect._generate(target)
    spec = importlib.util.spec_from_file_location("swarmguard_fresh", target)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.MAVLINK_MSG_ID_SWARM_PEER_REPORT == dialect.SWARM_PEER_REPORT_ID
    assert mod.MAVLINK_MSG_ID_COMMAND_LONG == 76  # common.xml is included
    tx = mod.MAVLink(None, srcSystem=7, srcComponent=1)
    ids = [2, 3] + [0] * 14
    msg = mod.MAVLink_swarm_peer_report_message(1234, mod.SWARM_ENTITY_VEHICLE, 0, 1, 2, ids, [1.5] * 16, [-2.0] * 16, [0.25] * 16)
    data = msg.pack(tx)
    assert data[0] == 0xFD  # MAVLink 2
    rx = dialect.load().MAVLink(None)
    (back,) = rx.parse_buffer(data)
    assert back.get_type() == "SWARM_PEER_REPORT" and back.get_srcSystem() == 7
    assert list(back.ids[:2]) == [2, 3] and back.north_m[0] == 1.5 and back.count == 2
    # the cached module is registered where mavutil looks for dialects
    import sys

    assert "pymavlink.dialects.v20.swarmguard" in sys.modules


def test_toml_scenario_file_gives_landmarks_vehicles_and_liars():
    from sim.sitl.cli import mission_liars

    ms = load_mission(MISSIONS / "coop_nav_n3_fixed_landmarks_onoff.toml", world_scale_m=10.0, landmark_alt_m=2.5)
    # scenario (x=east, y=north) units x 10 m -> NED
    assert ms.landmarks_ned_m == ((5.0, 5.0, -2.5), (5.0, -5.0, -2.5), (-5.0, 0.0, -2.5))
    assert ms.n_agents == 3 and ms.attack is not None
    assert mission_liars(ms.attack, 3, seed=0) == (3,)  # liar index 2 = sysid 3
    frac = load_mission(MISSIONS / "coop_nav_n5_replacement_40pct.toml")
    liars = mission_liars(frac.attack, 5, seed=0)
    assert len(liars) == 2 and liars == mission_liars(frac.attack, 5, seed=0)
    bad = ROOT / "mission_files" / "coop_nav_n3.toml"
    with pytest.raises(ValueError, match="not one of the 1 vehicles"):
        mission_liars(ms.attack, 1, seed=0)
    assert load_mission(bad).n_agents == 3


def test_bad_toml_is_a_clear_error(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text('[mission]\nscenario = "cooperative_navigation"\nn_agents = "nine"\n')
    with pytest.raises(MissionError, match="n_agents"):
        load_mission(p)


def test_dialect_load_on_a_fresh_cache(tmp_path):
    """First use on a machine with an empty cache: load() generates, caches and registers the module."""
    import subprocess
    import sys

    code = (
        "from sim.sitl import dialect; mod = dialect.load(); "
        "from pymavlink import mavutil; c = mavutil.mavlink_connection('udpin:127.0.0.1:0', dialect='swarmguard'); "
        "print(mod.__file__, c.mav.__class__.__module__, hasattr(mavutil.mavlink, 'MAVLink_swarm_peer_report_message'))"
    )
    env = {**__import__("os").environ, "SWARMGUARD_CACHE": str(tmp_path)}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    path, module, has = r.stdout.split()
    assert path.startswith(str(tmp_path / "mavlink")) and module.endswith("swarmguard") and has == "True"
    assert len(list((tmp_path / "mavlink").glob("swarmguard_*.py"))) == 1
    assert not list((tmp_path / "mavlink").glob("*.part"))


def test_toml_without_landmarks_draws_the_scenarios_own_with_the_seed():
    """Review #5: a .toml without [world].landmarks (the docs' example) used to start with 0 landmarks."""
    import sim.mission

    path = MISSIONS / "coop_nav_n5_replacement_40pct.toml"
    assert sim.mission.load_mission(path).landmarks is None  # the file has none
    a, b, c = (load_mission(path, seed=s) for s in (7, 7, 8))
    assert len(a.landmarks_ned_m) == 5  # cooperative navigation: one landmark per agent
    assert a.landmarks_ned_m == b.landmarks_ned_m and a.landmarks_ned_m != c.landmarks_ned_m
    # exactly what the batched env draws at reset(seed), scaled: (x = east, y = north) x world_scale_m -> NED
    env = sim.mission.load_mission(path).make_env(n_envs=1)
    env.reset(seed=7)
    ref = [(y * 10.0, x * 10.0, -2.5) for x, y in env.landmark_pos[0].tolist()]
    assert [v for p in a.landmarks_ned_m for v in p] == pytest.approx([v for p in ref for v in p])
    assert all(abs(n) <= 10.0 and abs(e) <= 10.0 for n, e, _ in a.landmarks_ned_m)  # U[-1, 1]^2 units x 10 m


def test_landmarks_far_from_home_are_an_error_naming_the_line():
    """Review #5: waypoints at lat/lon 0,0 (or the antipode) became landmarks 5000-10000 km away."""
    home = "0\t1\t0\t16\t0\t0\t0\t0\t47.0\t8.0\t400\t1\n"
    zero = "QGC WPL 110\n" + home + "1\t0\t3\t16\t0\t0\t0\t0\t47.0001\t8.0\t5\t1\n2\t0\t3\t16\t0\t0\t0\t0\t0.0\t0.0\t5\t1\n"
    with pytest.raises(MissionError, match=r"z.waypoints:4: landmark .* km from home"):
        parse_waypoints(zero, "z.waypoints")
    anti = "QGC WPL 110\n" + home + "1\t0\t3\t16\t0\t0\t0\t0\t-47.0\t-172.0\t5\t1\n"
    with pytest.raises(MissionError, match=r"a.waypoints:3: landmark"):
        parse_waypoints(anti, "a.waypoints")
    with pytest.raises(MissionError, match=r"items\[1\]: landmark"):
        parse_plan(_plan([_wp(), _wp(lat=0.0, lon=0.0)]), "far.plan")
    with pytest.raises(MissionError, match=r"items\[0\]: landmark"):
        parse_plan(_plan([_wp(frame=1, lat=9000.0, lon=0.0, alt=-5.0)]), "local.plan")  # local NED, 9 km north
    # the limit is configurable; 11 m away is fine by default
    near = "QGC WPL 110\n" + home + "1\t0\t3\t16\t0\t0\t0\t0\t47.0001\t8.0\t5\t1\n"
    assert len(parse_waypoints(near, "n.waypoints").landmarks_ned_m) == 1
    with pytest.raises(MissionError, match="limit 5 m"):
        parse_waypoints(near, "n.waypoints", max_distance_m=5.0)
    for name in ("sitl_square.plan", "sitl_square.waypoints"):
        assert len(load_mission(MISSIONS / name).landmarks_ned_m) == 3  # the shipped examples are near home
