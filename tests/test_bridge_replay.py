"""Replay of the project's own logs written with several writers' conventions (link bits, random low bits,
QGroundControl's millisecond clock, trailing garbage, MAVLink 1 frames, signed frames), several logs merged on
one clock, the forensic report and its files, every unreadable-input case, the ``replay`` command as the docs
write it, and the re-broadcast to the project's gateway over a real socket."""

import asyncio
import json
import os
import random
import socket
import threading
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from bridge.cli import app
from bridge.decode import GCS_COMPID, GCS_SYSID, dialect
from bridge.gateway import Edge, Gateway, GatewayConfig
from bridge.logs import decide_link_bits, read_logs, scan_tlog
from bridge.replay import forensic_report, parse_target, rebroadcast, replay, run_folder
from bridge.signing import Signer, SigningPolicy
from bridge.tlog import TlogWriter, iter_tlog
from bridge_harness import ORIGIN, encoder
from sim.attacks import AttackConfig, BiasAttack
from sim.sitl import SitlConfig, Swarm

runner = CliRunner()
m = dialect()
T0_US = 1_797_000_000_000_000
KEY = bytes(range(7, 39))


def record(path, *, convention="swarmguard", n=4, liars=(3,), ticks=30, truth=None, sign=False, gcs=True, seed=0):
    """SITL swarm bytes (socket-free) in a tlog as a given writer would stamp them:

    ``swarmguard``: TlogWriter, link 0 (one shared udpin link); ``mavproxy``: vehicle i on link i % 3, its own
    packets on link 3; ``random``: raw µs clock (a pymavlink/MAVSDK-style recorder: random low bits);
    ``qgc``: milliseconds x 1000 (low bits 0). A GCS HEARTBEAT (255/190) every second when ``gcs``."""
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=((6.0, 1.0, -2.5), (-5.0, 4.0, -2.5)), byzantine=liars,
                     attack=AttackConfig(BiasAttack(5.0, 1.0), malicious=tuple(s - 1 for s in liars)) if liars else None)
    f = open(truth, "w") if truth else None
    sw = Swarm(cfg, truth_log=f)
    encs = [encoder(i + 1) for i in range(n)]
    genc = encoder(GCS_SYSID, GCS_COMPID)
    signer = Signer(KEY, 0, clock=lambda: 1.7e9) if sign else None
    rng = random.Random(seed)
    with TlogWriter(path) as w:
        def put(t, data, link):
            us = T0_US + int(t * 1e6)
            if convention == "swarmguard":
                w.write(us, data, link=0)
            elif convention == "mavproxy":
                w.write(us, data, link=link)
            elif convention == "random":
                w.write((us & ~3) | rng.randrange(4), data)
            else:  # qgc
                w.write(us // 1000 * 1000, data)

        for k in range(2 * ticks):
            t = k * 0.05 + 1e-9
            for i, msg in sw.tick(t):
                data = bytes(msg.pack(encs[i]))
                encs[i].seq = (encs[i].seq + 1) % 256
                if signer is not None:
                    data = signer.sign(data, msg.crc_extra)
                put(t, data, i % 3)
            if gcs and k % 20 == 0:
                hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
                put(t, bytes(hb.pack(genc)), 3)
                genc.seq = (genc.seq + 1) % 256
    if f:
        f.close()
    return Path(path)


def cfg4():
    return GatewayConfig(sysids=(1, 2, 3, 4), origin=ORIGIN)


# ---- the identity rule per writer ---------------------------------------------------------------------


@pytest.mark.parametrize("convention,bits", [("swarmguard", True), ("mavproxy", True), ("random", False), ("qgc", True)])
def test_link_bits_rule_per_writer(tmp_path, convention, bits):
    tl = record(tmp_path / f"{convention}.tlog", convention=convention)
    used, why = decide_link_bits(scan_tlog(tl))
    assert used is bits, why
    flight = read_logs([tl])
    assert flight.inputs[0].link_bits is bits
    assert flight.identity.counters["conflicts"] == 0  # no false conflicts with any writer
    res = replay(tl, cfg4())
    assert res.identity.counters["conflict_packets"] == 0 and res.link_bits[str(tl)][0] is bits
    assert len(res.cycles) > 20 and sorted(res.gateway.suspects()) == [3]


def test_random_low_bits_read_as_links_would_raise_false_conflicts(tmp_path):
    """Why the rule exists: a writer's random low bits forced to be link numbers split each vehicle over 4 sources."""
    tl = record(tmp_path / "r.tlog", convention="random")
    auto = replay(tl, cfg4())
    forced = replay(tl, cfg4(), link_bits=True)
    assert forced.identity.counters["conflict_packets"] > 100 and forced.counters["drop_identity_conflict"] > 100
    assert auto.counters["drop_identity_conflict"] == 0 and len(auto.cycles) > len(forced.cycles)
    assert replay(tl, cfg4(), link_bits=False).counters == auto.counters


def test_own_mavproxy_style_log_binds_each_vehicle_to_its_link(tmp_path):
    tl = record(tmp_path / "mp.tlog", convention="mavproxy")
    res = replay(tl, cfg4())
    ids = res.identity.identities()
    assert {s: src[1] for s, (src, _) in ids.items()} == {1: 0, 2: 1, 3: 2, 4: 0}


# ---- several logs merged on one clock --------------------------------------------------------------------


def _split(src, out_dir):
    """One file per vehicle sysid (GCS packets in every file), as per-vehicle recorders write them."""
    recs = list(iter_tlog(src))
    files = []
    for s in (1, 2, 3, 4):
        p = out_dir / f"v{s}.tlog"
        with TlogWriter(p) as w:
            for t, pkt in recs:
                sid = pkt[5] if pkt[0] == 0xFD else pkt[3]
                if sid == s:
                    w.write(t, pkt)
        files.append(p)
    return files


def test_several_single_vehicle_logs_merge_on_their_clock(tmp_path):
    tl = record(tmp_path / "all.tlog", gcs=False)
    files = _split(tl, tmp_path)
    whole, parts = replay(tl, cfg4()), replay(files, cfg4())
    assert len(parts.cycles) == len(whole.cycles) > 20
    for a, b in zip(whole.cycles, parts.cycles):
        assert a.sysids == b.sysids and np.allclose(a.fused, b.fused, equal_nan=True)
    flight = read_logs(files)
    assert sorted(v.sysid for v in flight.vehicles.values() if v.role == "vehicle") == [1, 2, 3, 4]
    assert all(len(v.inputs) == 1 for v in flight.vehicles.values())
    assert flight.identity.counters["conflicts"] == 0 and len(flight.identity.bindings) == 4


# ---- trailing garbage, MAVLink 1, signed frames --------------------------------------------------------------


def test_trailing_garbage_is_stated_and_the_records_before_it_are_read(tmp_path):
    tl = record(tmp_path / "g.tlog")
    n = len(list(iter_tlog(tl)))
    size = tl.stat().st_size
    with open(tl, "ab") as f:
        f.write(b"\x00\x11garbage that is not a record" * 3)
    flight = read_logs([tl])
    info = flight.inputs[0]
    assert info.records == n and info.bytes_read == size
    assert info.problems == [f"no MAVLink packet at byte {size + 8} (record at byte {size}): stopped there, {tl.stat().st_size - size} bytes not read"]
    with pytest.raises(Exception, match=f"byte {size + 8}"):
        replay(tl, cfg4())
    assert len(replay(tl, cfg4(), strict=False).cycles) > 20


def test_mavlink1_frames_are_read(tmp_path):
    """A MAVLink 1 writer (v1 frames: HEARTBEAT, GPS_RAW_INT, GLOBAL_POSITION_INT, HOME_POSITION-less)."""
    import pymavlink.dialects.v10.common as v1

    enc = v1.MAVLink(None, srcSystem=7, srcComponent=1)
    p = tmp_path / "v1.tlog"
    with TlogWriter(p) as w:
        for k in range(40):
            t = T0_US + k * 250_000
            hb = v1.MAVLink_heartbeat_message(v1.MAV_TYPE_QUADROTOR, v1.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                               v1.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (128 if k >= 20 else 0), 4 if k < 30 else 9, 4, 3)
            gps = v1.MAVLink_gps_raw_int_message(k * 250_000, 3 if k > 4 else 0, 473977420, 85455940, 488000, 100, 100, 0, 0, 10)
            gpi = v1.MAVLink_global_position_int_message(k * 250, 473977420 + k * 90, 85455940, 488000 + k * 100, k * 100, 0, 0, 0, 0)
            for msg in (hb, gps, gpi):
                data = bytes(msg.pack(enc))
                assert data[0] == 0xFE
                w.write(t, data, link=0)
    flight = read_logs([p])
    v = flight.vehicles["sysid 7"]
    assert v.role == "vehicle" and v.autopilot == 3 and v.mav_type == 2
    assert [name for _, name in v.modes] == ["GUIDED", "LAND"]  # ArduCopter's names for 4 and 9
    assert len(v.armed) == 1 and v.armed[0][0] == pytest.approx((T0_US + 20 * 250_000) / 1e6)
    assert v.first_fix_s() == pytest.approx((T0_US + 5 * 250_000) / 1e6) and len(v.track_t) == 40
    rep = forensic_report([p], tmp_path / "r").report
    assert rep["vehicles"][0]["track"]["distance_m"] == pytest.approx(39 * 90e-7 * np.pi / 180 * 6378137.0, rel=1e-3)


def test_signed_log_verifies_with_its_key_and_not_with_another(tmp_path):
    tl = record(tmp_path / "s.tlog", sign=True, gcs=False)
    n = len(list(iter_tlog(tl)))
    ok = read_logs([tl], signing=SigningPolicy(KEY, allow_unsigned=True, timeline="log"))
    assert ok.signed_frames == n and ok.decoder["rx_signed"] == n and ok.decoder.get("drop_bad_signature", 0) == 0
    bad = read_logs([tl], signing=SigningPolicy(bytes(32), allow_unsigned=True, timeline="log"))
    assert bad.decoder["drop_bad_signature"] == n and not any(v.messages for v in bad.vehicles.values())
    plain = read_logs([tl])
    assert plain.decoder["rx_ok"] == n and plain.decoder.get("rx_signed", 0) == 0
    md = (forensic_report([tl], tmp_path / "r").out_dir / "report.md").read_text()
    assert f"{n} signed frames (not verified: no key given)" in md
    res = replay(tl, cfg4(), signing=SigningPolicy(KEY, timeline="log"))
    assert len(res.cycles) > 20 and res.counters["rx_signed"] == n


# ---- the report ----------------------------------------------------------------------------------------------


def test_report_of_an_own_log_with_peer_reports_and_a_truth_log(tmp_path):
    from bridge.demo import consensus_errors, read_truth

    tl = record(tmp_path / "own.tlog", truth=tmp_path / "truth.jsonl")
    header, t_s, pos = read_truth(tmp_path / "truth.jsonl")
    res = forensic_report([tl], tmp_path / "rep", cfg4(), truth_rows=lambda cyc: consensus_errors(cyc, header, t_s, pos))
    rep = res.report
    assert set(res.files) == {"map", "consensus_csv", "consensus_png", "json", "markdown"}
    assert all(Path(p).is_file() for p in res.files.values())
    assert json.loads((tmp_path / "rep" / "report.json").read_text())["schema"] == "swarmguard.replay_report/1"
    c = rep["consensus"]
    assert c["cycles"] == len(res.replay.cycles) > 20 and c["suspects"] == [3] and c["trustworthy_majority"] is True
    assert c["scores"]["3"]["suspect_fraction"] > 0.5 and c["scores"]["1"]["suspect_fraction"] == 0
    assert c["errors_summary"]["honest_defense_m"] < 0.05 < c["errors_summary"]["honest_baseline_m"]
    veh = [v for v in rep["vehicles"] if v["role"] == "vehicle"]
    assert [v["sysid"] for v in veh] == [1, 2, 3, 4] and all(v["autopilot"] == "PX4" for v in veh)
    assert rep["frame"]["origin"]["source"].startswith("--origin") and rep["peer_reports"] > 0
    # the SITL spawns on a 2 x 2 grid 5 m apart about home: the tracks are where it put them
    starts = sorted(tuple(round(x) for x in v["track"]["start_ned_m"][:2]) for v in veh)
    assert starts == [(-2, -2), (-2, 2), (2, -2), (2, 2)] or max(abs(a) for s in starts for a in s) < 10
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "## Consensus" in md and "Honest vehicles' consensus error" in md


def test_report_files_are_only_claimed_when_written(tmp_path):
    """A log with telemetry but no valid position: no map, and the report does not list one."""
    enc = encoder(9)
    p = tmp_path / "nopos.tlog"
    with TlogWriter(p) as w:
        for k in range(5):
            hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)
            gpi = m.MAVLink_global_position_int_message(k, 0, 0, 0, 0, 0, 0, 0, 0)  # pre-fix zeros
            for msg in (hb, gpi):
                w.write(T0_US + k * 1_000_000, bytes(msg.pack(enc)), link=0)
                enc.seq += 1
    res = forensic_report([p], tmp_path / "r")
    assert "map" not in res.files and not (tmp_path / "r" / "report.png").exists()
    assert res.report["files"].keys() == {"json", "markdown"}
    assert res.report["vehicles"][0]["track"]["positions_zero"] == 5
    out = runner.invoke(app, ["replay", str(p), "--report", str(tmp_path / "c")])
    assert out.exit_code == 0 and "report.png" not in out.output and "report.json" in out.output


def test_run_folder_default(tmp_path, monkeypatch):
    tl = record(tmp_path / "flight one.tlog", ticks=5)
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["replay", str(tl)])
    assert res.exit_code == 0, res.output
    (folder,) = (tmp_path / "runs").iterdir()
    assert folder.name.startswith("replay__flight_one__") and (folder / "report.json").is_file()
    assert not (tmp_path / "replay_out").exists()
    assert run_folder(["a/b.tlog", "c.bin"]).name.startswith("replay__b+1__")


# ---- unreadable input --------------------------------------------------------------------------------------


def _bad_inputs(tmp_path):
    rnd = os.urandom(3000)
    good = record(tmp_path / "good.tlog", ticks=5).read_bytes()
    cut = len(good) - 5
    cases = {
        "random.tlog": (rnd, "no MAVLink packets found"),
        "random.bin": (rnd, "not an ArduPilot DataFlash log"),
        "random.ulg": (rnd, "not a PX4 ULog"),
        "empty.tlog": (b"", "empty file (0 bytes): no MAVLink packets found"),
        "text.ulg": (b"ULog\x01\x12\x35" + b"\x00" * 3, "cannot be read"),
    }
    for name, (data, _) in cases.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "cut.tlog").write_bytes(good[:cut])
    return cases, cut


def test_unreadable_inputs_are_stated_and_exit_2_without_files(tmp_path):
    cases, _ = _bad_inputs(tmp_path)
    for name, (_, words) in cases.items():
        flight = read_logs([tmp_path / name])
        assert not flight.usable, name
        assert any(words in p for p in flight.inputs[0].problems), (name, flight.inputs[0].problems)
        out = tmp_path / f"out_{name}"
        res = runner.invoke(app, ["replay", str(tmp_path / name), "--report", str(out)])
        assert res.exit_code == 2, (name, res.output)
        assert words.split(":")[0].lower() in " ".join(res.output.lower().split()), (name, res.output)
        assert "wrote" not in res.output and not out.exists()


def test_truncated_tlog_says_where_it_ends_and_reads_the_rest(tmp_path):
    _, cut = _bad_inputs(tmp_path)
    p = tmp_path / "cut.tlog"
    recs = list(iter_tlog(tmp_path / "good.tlog"))
    last_start = sum(8 + len(pk) for _, pk in recs[:-1])
    flight = read_logs([p])
    assert flight.inputs[0].records == len(recs) - 1
    assert flight.inputs[0].problems == [f"log ends mid-packet at byte {last_start} ({cut - last_start} bytes of an incomplete record)"]
    res = runner.invoke(app, ["replay", str(p), "--report", str(tmp_path / "r")])
    assert res.exit_code == 0 and f"log ends mid-packet at byte {last_start}" in " ".join(res.output.split())
    assert (tmp_path / "r" / "report.json").is_file()


def test_a_mix_of_good_and_unreadable_inputs_reports_the_good_one(tmp_path):
    _bad_inputs(tmp_path)
    res = runner.invoke(app, ["replay", str(tmp_path / "good.tlog"), str(tmp_path / "random.bin"), "--report", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    assert [i["usable"] for i in rep["inputs"]] == [True, False]


@pytest.mark.parametrize("args,word", [
    (["--link-bits", "maybe"], "--link-bits"),
    (["--gap", "0"], "--gap"),
    (["--speed", "-1"], "--speed"),
    (["--to", "ftp://x:1"], "--to"),
    (["--to", "udpin://127.0.0.1:0"], "--to"),
    (["--truth", "/nonexistent.jsonl"], "--truth"),
])
def test_replay_bad_flags_exit_2(tmp_path, args, word):
    tl = record(tmp_path / "x.tlog", ticks=2)
    res = runner.invoke(app, ["replay", str(tl), *args])
    assert res.exit_code == 2, res.output
    assert word in res.output


# ---- re-broadcast --------------------------------------------------------------------------------------------


def test_parse_target():
    assert parse_target("14550") == "udpout://127.0.0.1:14550"
    assert parse_target("udp://127.0.0.1:14550") == "udpout://127.0.0.1:14550"
    assert parse_target("127.0.0.2:9000") == "udpout://127.0.0.2:9000"
    assert parse_target("tcp://127.0.0.1:5760") == "tcp://127.0.0.1:5760"
    with pytest.raises(ValueError, match="--to"):
        parse_target("udpin://0.0.0.0:14550")


class _GatewayThread:
    """The project's gateway on a real udpin socket (its own event loop on a thread)."""

    def __init__(self, cfg, recorder=None):
        self.gw = Gateway(cfg)
        self.edge = Edge(["udpin://127.0.0.1:0"], self.gw, recorder=recorder)
        self.edge.keep_cycles = True
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.stop = None
        self.t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        asyncio.set_event_loop(self.loop)
        self.stop = asyncio.Event()
        self.loop.run_until_complete(self._main())

    async def _main(self):
        await self.edge.start()
        self.port = self.edge.links[0].local_port
        self.ready.set()
        await self.stop.wait()
        self.edge.close()

    def __enter__(self):
        self.t.start()
        assert self.ready.wait(10)
        return self

    def __exit__(self, *exc):
        self.loop.call_soon_threadsafe(self.stop.set)
        self.t.join(10)


def test_rebroadcast_to_the_gateway_over_a_real_socket(tmp_path):
    tl = record(tmp_path / "own.tlog", ticks=20)
    recs = list(iter_tlog(tl))
    vehicle = [pkt for _, pkt in recs if pkt[5] != GCS_SYSID]
    with TlogWriter(tmp_path / "rx.tlog") as rec, _GatewayThread(GatewayConfig(sysids=(1, 2, 3, 4), origin=ORIGIN), rec) as g:
        c = rebroadcast(tl, f"udpout://127.0.0.1:{g.port}", speed=0)
        link = g.edge.links[0]
        for _ in range(200):  # bounded wait for the last datagrams
            if link.counters["rx_ok"] >= len(vehicle):
                break
            threading.Event().wait(0.05)
        assert c["sent"] == len(vehicle) and c["skipped_gcs"] == len(recs) - len(vehicle) and c["errors"] == 0
        assert link.counters["rx_ok"] + link.counters["drop_bad_crc"] + link.counters["drop_malformed"] >= len(vehicle) * 0.9
        assert g.gw.members() == (1, 2, 3, 4) and len(g.edge.cycles) > 5
    got = [pkt for _, pkt in iter_tlog(tmp_path / "rx.tlog")]
    assert got and set(got) <= set(vehicle)  # byte for byte as recorded: original sysids, sequence numbers


def test_rebroadcast_cli_paces_with_the_recorded_timing(tmp_path):
    tl = record(tmp_path / "own.tlog", ticks=4)
    with _GatewayThread(GatewayConfig(sysids=(1, 2, 3, 4), origin=ORIGIN)) as g:
        res = runner.invoke(app, ["replay", str(tl), "--to", str(g.port), "--speed", "4", "--include-gcs"])
    assert res.exit_code == 0, res.output
    assert f"re-broadcast to udpout://127.0.0.1:{g.port}: {len(list(iter_tlog(tl)))} of" in " ".join(res.output.split())
    assert "(0 ground-station packets left out, 0 errors)" in " ".join(res.output.split())


def test_track_ned_is_the_sitl_geo_formula_batched():
    from bridge.report import track_ned
    from sim.sitl.geo import geodetic_to_ned

    rng = np.random.default_rng(0)
    o = (-35.363261, 149.16523, 584.0)
    lat, lon, alt = o[0] + rng.normal(0, 1e-3, 50), o[1] + rng.normal(0, 1e-3, 50), o[2] + rng.normal(0, 10, 50)
    ref = np.array([geodetic_to_ned(a, b, c, *o) for a, b, c in zip(lat, lon, alt)])
    assert np.allclose(track_ned(lat, lon, alt, o), ref, rtol=0, atol=1e-9)


# ---- real trajectories, synthetic liars ---------------------------------------------------------------------


def test_synthesized_reports_are_the_sitls_own_sensing():
    """_sense drives the SITL's own peer_reports: the same bytes as a simulated swarm at the same state and seed."""
    import torch

    from bridge.replay import SynthConfig, _sense, _sensing_swarm

    lms = np.array([[6.0, 1.0, -2.5], [-5.0, 4.0, -2.5]])
    scfg = SynthConfig(byzantine=(2,), attack=(("model", "bias"), ("mu", 1.0), ("sigma", 0.5)), peer_noise_std_m=0.3, seed=5)
    a, b = _sensing_swarm(3, lms, (2,), scfg), _sensing_swarm(3, lms, (2,), scfg)
    pos = torch.tensor([[1.0, 2.0, -3.0], [-4.0, 0.5, -2.0], [0.0, -6.0, -2.5]], dtype=torch.float64)
    for k in range(3):
        a.pos = pos + k
        a.sim_time = 0.1 * k
        ref = a.peer_reports(0.1 * k)
        got = _sense(b, (pos + k).numpy(), 0.1 * k)
        assert [(i, msg.to_dict()) for i, msg in got] == [(i, msg.to_dict()) for i, msg in ref]


def test_synthesize_on_an_honest_own_log(tmp_path):
    from bridge.demo import consensus_errors
    from bridge.replay import SynthConfig, synthesize_reports

    tl = record(tmp_path / "honest.tlog", liars=(), ticks=60)
    flight = read_logs([tl])
    scfg = SynthConfig(byzantine=(3,), attack=(("model", "bias"), ("mu", 2.0), ("sigma", 1.0)), peer_noise_std_m=0.05)
    res = synthesize_reports(flight, scfg, GatewayConfig(), landmarks_ned_m=[(6.0, 1.0, -2.5), (-5.0, 4.0, -2.5)], errors_fn=consensus_errors)
    s = res.summary
    assert s["vehicles"] == {"sysid 1": 1, "sysid 2": 2, "sysid 3": 3, "sysid 4": 4} and s["byzantine"] == [3] and s["landmarks"] == 2
    assert s["cycles"] >= s["ticks"] - 2 > 40
    # 20 m bias per coordinate (inside the claim bound): the plain mean is dragged, the defense is not
    assert s["honest"]["defense_m"] < 0.2 < 2.0 < s["honest"]["baseline_m"]
    assert s["tpr"] > 0.9 and s["fpr"] < 0.05 and s["suspects_last"] == [3]


def test_synthesize_cli_on_the_real_arducopter_pair(tmp_path):
    res = runner.invoke(app, ["replay", str(Path(__file__).parent / "fixtures" / "real" / "ap_copter_2veh_mavproxy.tlog"),
                              "--synthesize-reports", "--byzantine", "2", "--attack", "bias,mu=2,sigma=1", "--report", str(tmp_path / "s")])
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "s" / "report.json").read_text())
    s = rep["synthesized"]
    assert s["byzantine"] == [2] and s["ticks"] > 100 and 16 <= s["window_s"][0] < 17  # from vehicle 2's first position
    assert s["per_reporter"][1]["tpr"] > 0.9 and s["per_reporter"][0]["fpr"] < 0.05
    assert (tmp_path / "s" / "synthesized.csv").is_file() and "## Synthesized peer reports" in (tmp_path / "s" / "report.md").read_text()
    bad = runner.invoke(app, ["replay", str(Path(__file__).parent / "fixtures" / "real" / "ap_copter_2veh_mavproxy.tlog"),
                              "--synthesize-reports", "--byzantine", "7"])
    assert bad.exit_code == 2 and "--byzantine" in bad.output


@pytest.mark.parametrize("flags, says", [
    (["--attack", "nosuch"], "--attack"), (["--attack", "bias,mu=x"], "--attack"), (["--byzantine", "abc"], "--byzantine"),
    (["--report-rate", "0"], "--report-rate"), (["--peer-noise", "nan"], "--peer-noise"), (["--sensing-range", "-1"], "--sensing-range"),
    (["--world-scale", "0"], "--world-scale"), (["--malicious", "-1"], "--malicious"),
])
def test_synthesize_bad_flags_exit_2_naming_the_flag(tmp_path, flags, says):
    log = Path(__file__).parent / "fixtures" / "real" / "ap_copter_2veh_mavproxy.tlog"
    res = runner.invoke(app, ["replay", str(log), "--synthesize-reports", *flags, "--report", str(tmp_path / "r")])
    assert res.exit_code == 2 and says in res.output and "Traceback" not in res.output, res.output
    assert not (tmp_path / "r").exists()


def test_synthesize_needs_two_vehicles_with_positions(tmp_path):
    log = Path(__file__).parent / "fixtures" / "real" / "px4_sih_short_flight.ulg"
    res = runner.invoke(app, ["replay", str(log), "--synthesize-reports", "--report", str(tmp_path / "r")])
    assert res.exit_code == 2 and "at least 2 vehicles" in res.output, res.output


def test_synthesize_cli_no_liars_and_all_liars_say_n_a(tmp_path):
    """No liars: no TPR; every vehicle a liar: no honest error, no FPR, no plot -- stated, not a crash."""
    tl = record(tmp_path / "honest.tlog", liars=(), ticks=20)
    none = runner.invoke(app, ["replay", str(tl), "--synthesize-reports", "--malicious", "0", "--report", str(tmp_path / "a")])
    assert none.exit_code == 0 and "liars []" in none.output and "TPR n/a" in none.output, none.output
    s = json.loads((tmp_path / "a" / "report.json").read_text())["synthesized"]
    assert s["byzantine"] == [] and s["tpr"] is None and s["fpr"] == 0.0
    every = runner.invoke(app, ["replay", str(tl), "--synthesize-reports", "--byzantine", "1-4", "--attack", "bias,mu=2,sigma=1",
                                "--report", str(tmp_path / "b")])
    assert every.exit_code == 0 and "FPR n/a" in every.output and "error n/a" in every.output, every.output
    assert not (tmp_path / "b" / "synthesized.png").exists() and (tmp_path / "b" / "synthesized.csv").is_file()


def test_rebroadcast_into_a_pymavlink_peer(tmp_path):
    """A standard tool on the receiving end (pymavlink's udpin, as MAVProxy listens): the packets arrive byte for
    byte as recorded (original sysids, sequence numbers; SWARM_PEER_REPORT too, which its dialect does not name)."""
    from pymavlink import mavutil

    tl = record(tmp_path / "own.tlog", ticks=10)
    vehicle = [pkt for _, pkt in iter_tlog(tl) if pkt[5] != GCS_SYSID]
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0")  # pymavlink's default dialect: no SWARM_PEER_REPORT
    conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # a loaded machine may stall the reader
    port = conn.port.getsockname()[1]
    got: list[bytes] = []
    done = threading.Event()

    def rx():
        for _ in range(len(vehicle) * 4):  # bounded
            msg = conn.recv_match(blocking=True, timeout=0.5)
            if msg is None and done.is_set():
                break
            if msg is not None and msg.get_type() != "BAD_DATA":
                got.append(bytes(msg.get_msgbuf()))

    t = threading.Thread(target=rx, daemon=True)
    t.start()
    try:
        c = rebroadcast(tl, f"udpout://127.0.0.1:{port}", speed=1)  # the recorded timing (1 s): a Python reader keeps up
    finally:
        done.set()
        t.join(20)
        conn.close()
    assert c["sent"] == len(vehicle) > 100 and c["errors"] == 0
    assert len(got) >= 0.9 * len(vehicle) and set(got) <= set(vehicle)
    assert {p[5] for p in got} == {1, 2, 3, 4}
