"""The forensic report on the committed real-autopilot logs (tests/fixtures/real/README.md): MAVProxy's
2-vehicle ArduCopter tlog (pre-fix zeros, NaN-q HOME_POSITION, cut windows), a pymavlink PX4 SIH tlog (random low
bits, home moves), a signed ArduCopter session, the DataFlash .bin and the ULog of those flights. Every expected
figure below is from the fixtures' README (what the recorder saw), not from this code."""

import hashlib
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bridge.cli import app
from bridge.logs import read_logs
from bridge.replay import forensic_report, replay
from bridge.signing import SigningPolicy

runner = CliRunner()
REAL = Path(__file__).parent / "fixtures" / "real"
AP2, PX4, SIGNED = REAL / "ap_copter_2veh_mavproxy.tlog", REAL / "px4_sih_pymavlink.tlog", REAL / "ap_copter_signed_mavproxy.tlog"
BIN, HEAD, ULG = REAL / "ap_copter_flight_filtered.bin", REAL / "ap_copter_head.bin", REAL / "px4_sih_short_flight.ulg"


def rel(flight, t):
    return None if t is None else t - flight.t0_s


def test_mavproxy_two_arducopters(tmp_path):
    res = forensic_report([AP2], tmp_path / "r")
    f, rep = res.flight, res.report
    v1, v2 = f.vehicles["sysid 1"], f.vehicles["sysid 2"]
    assert (v1.role, v1.flavour, v1.mav_type, v2.flavour) == ("vehicle", "ArduPilot", 2, "ArduPilot")
    assert v1.version == "ArduCopter V4.7.0-dev (90700977)"
    assert f.vehicles["sysid 255"].role == "ground station"
    # boot: 22 pre-fix zero positions, first non-zero at 7.9 s, fix type 0 then 6
    assert v1.positions_zero == 22 and rel(f, v1.track_t[0]) == pytest.approx(7.9, abs=0.05)
    assert [ft for _, ft in v1.fix] == [0, 6]
    # GUIDED at 16.1 s; armed at 43.8-43.9 s; HOME_POSITION at 20.2 s with q = NaN
    assert [(round(rel(f, t), 1), n) for t, n in v1.modes] == [(0.0, "STABILIZE"), (16.1, "GUIDED")]
    assert 43.7 <= rel(f, v1.armed[0][0]) <= 44.0 and 43.7 <= rel(f, v2.armed[0][0]) <= 44.0
    assert rel(f, v1.homes[0][0]) == pytest.approx(20.2, abs=0.05) and v1.home_nan_q >= 1
    # vehicle 2's telemetry starts at 16.0 s (MAVProxy asked it late), after its fix: no zeros
    assert rel(f, v2.track_t[0]) == pytest.approx(16.0, abs=0.05) and v2.positions_zero == 0
    # the cut between the windows 0-20.6 s and 43.6-56.5 s is a log gap
    assert [(round(rel(f, a), 1), round(rel(f, b), 1)) for a, b in f.gaps] == [(20.6, 43.6)]
    assert "Arm: AHRS: waiting for home" in [x for _, _, x in v1.texts] and v1.acks["COMPONENT_ARM_DISARM"]["FAILED"] >= 2
    # MAVProxy's link numbers: 1/1 on link 0, 2/1 on link 1
    assert f.inputs[0].link_bits is True and f.identity.identities()[1][0][1] == 0 and f.identity.identities()[2][0][1] == 1
    # the frame: the first real home, never the pre-fix zeros -> tracks within metres, not thousands of km
    o = rep["frame"]["origin"]
    assert o["source"].startswith("first home of sysid") and abs(o["lat_deg"] + 35.3632) < 1e-3
    for v in rep["vehicles"][:2]:
        ext = v["track"]["extent_ned_m"]
        assert max(map(abs, ext["north"] + ext["east"])) < 30 and 9.5 < v["track"]["max_height_m"] < 10.5
    assert set(res.files) == {"map", "json", "markdown"} and rep["consensus"] is None


def test_pymavlink_px4_random_low_bits_home_moves(tmp_path):
    f = read_logs([PX4])
    v = f.vehicles["sysid 1"]
    assert f.inputs[0].link_bits is False and f.identity.counters["conflicts"] == 0  # random bits: one source
    assert (v.flavour, v.mav_type) == ("PX4", 2)
    assert [ft for _, ft in v.fix] == [3] and rel(f, v.fix[0][0]) == pytest.approx(0.4, abs=0.05)
    assert rel(f, v.homes[0][0]) == pytest.approx(2.3, abs=0.05) and len(v.homes) >= 2  # home moves at arming
    assert rel(f, v.track_t[0]) == pytest.approx(2.4, abs=0.05)
    assert rel(f, v.armed[0][0]) == pytest.approx(4.3, abs=0.05) and rel(f, v.armed[0][1]) == pytest.approx(28.6, abs=0.1)
    names = [n for _, n in v.modes]
    assert names[:3] == ["LOITER", "TAKEOFF", "OFFBOARD"] and rel(f, v.modes[1][0]) == pytest.approx(5.3, abs=0.05)
    assert rel(f, v.modes[2][0]) == pytest.approx(13.4, abs=0.05)
    texts = [x for _, _, x in v.texts]
    assert "Arming denied: Resolve system health failures first" in texts and "Disarmed by landing" in texts  # chunks joined
    assert sum(n for name, n in v.census[1].items() if name.startswith("UNKNOWN_")) > 0  # ids 8, 380, ... counted, not dropped
    # a replay through the gateway binds it once: no conflicts, nothing to fuse
    r = replay(PX4, None)
    assert r.identity.counters["conflict_packets"] == 0 and r.cycles == []


def test_signed_session_verifies_with_the_passphrase_key():
    key = hashlib.sha256(b"swarmguard-interop").digest()
    ok = read_logs([SIGNED], signing=SigningPolicy(key, allow_unsigned=True, timeline="log"))
    assert ok.signed_frames == 3293 and ok.decoder["rx_unsigned"] == 3
    assert ok.decoder["rx_signed"] + ok.decoder["drop_unknown_msg"] == 3293  # unknown ids are signed too
    bad = read_logs([SIGNED], signing=SigningPolicy(bytes(32), allow_unsigned=True, timeline="log"))
    assert bad.decoder["drop_bad_signature"] + bad.decoder.get("drop_unknown_msg", 0) == 3293 and bad.decoder["rx_ok"] == 3


def test_dataflash_bin_of_the_flight(tmp_path):
    rep = forensic_report([BIN], tmp_path / "r").report
    (v,) = rep["vehicles"]
    assert (v["flavour"], v["vehicle_type"], v["version"]) == ("ArduPilot", "QUADROTOR", "ArduCopter V4.7.0-dev (90700977)")
    assert rep["inputs"][0]["clock"].startswith("GPS time") and rep["inputs"][0]["problems"] == []
    # 119.3 s, GUIDED at the start, armed at 25.6 s, RTL at 65.8 s, disarmed at 109.1 s
    assert v["last_s"] == pytest.approx(119.2, abs=0.2)
    assert [(round(mm["t_s"], 1), mm["mode"]) for mm in v["modes"]] == [(0.0, "GUIDED"), (65.8, "RTL")]
    assert [(round(a["from_s"], 1), round(a["to_s"], 1)) for a in v["armed"]] == [(25.6, 109.1)]
    assert v["track"]["points"] == 1192 and v["track"]["max_from_home_m"] < 40 and 14 < v["track"]["max_height_m"] < 16
    assert v["census"]["1"]["PARM"] > 1000 and v["home"][0]["alt_amsl_m"] == pytest.approx(584.09)


def test_dataflash_head_and_ulog(tmp_path):
    head = read_logs([HEAD])
    assert head.inputs[0].records == 2384 and head.inputs[0].problems == []
    rep = forensic_report([ULG], tmp_path / "u").report
    (v,) = rep["vehicles"]
    assert (v["flavour"], v["version"]) == ("PX4", "PX4 1.16.0 RC")
    assert rep["inputs"][0]["mergeable"] is False and "boot time" in rep["inputs"][0]["clock"]  # SIH GPS has no UTC
    # times from the log start (0.556 s after boot): "Armed by external command" 4.148 s, "Disarmed by landing" 28.292 s after boot
    assert v["armed"] == [{"from_s": pytest.approx(4.148 - 0.556, abs=1e-3), "to_s": pytest.approx(28.292 - 0.556, abs=1e-3)}]
    assert [mm["mode"] for mm in v["modes"]][:4] == ["LOITER", "TAKEOFF", "LOITER", "OFFBOARD"]
    texts = [t["text"] for t in v["statustext"]]
    assert "[commander] Armed by external command" in texts and "[commander] Disarmed by landing" in texts
    assert v["census"]["1"]["vehicle_global_position"] > 100 and len(v["home"]) > 1


def test_tlog_and_dataflash_of_one_flight_merged(tmp_path):
    f = read_logs([AP2, BIN])
    assert set(f.vehicles) == {"sysid 255", "sysid 1", "sysid 2", f"sysid 1 ({BIN.name})"}
    tl, df = f.vehicles["sysid 1"], f.vehicles[f"sysid 1 ({BIN.name})"]
    # both on an epoch clock; the SITL's GPS time lags the recorder's wall clock by seconds (simulated time under load)
    lag = tl.armed[0][0] - df.armed[0][0]
    assert 0 < lag < 10


def test_cli_as_documented(tmp_path):
    out = tmp_path / "rep"
    res = runner.invoke(app, ["replay", str(AP2), "--report", str(out)])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "2 vehicle(s): sysid 1 ArduPilot QUADROTOR, sysid 2 ArduPilot QUADROTOR" in text
    for name in ("report.png", "report.json", "report.md"):
        assert f"wrote {out / name}" in text.replace(" ", "").replace("wrote", "wrote ") or (out / name).is_file()
        assert (out / name).is_file()
    rep = json.loads((out / "report.json").read_text())
    assert [v["label"] for v in rep["vehicles"]] == ["sysid 1", "sysid 2", "sysid 255"]
    md = (out / "report.md").read_text()
    assert "GUIDED" in md and "22 positions with lat = lon = 0" in md and "## Identity" in md
    res = runner.invoke(app, ["replay", str(BIN), str(ULG), "--report", str(tmp_path / "two")])
    assert res.exit_code == 0 and "boot time" in " ".join(res.output.split())
