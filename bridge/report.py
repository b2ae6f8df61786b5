"""The forensic report of a flight log: JSON, markdown and a map PNG (floor 4: logs, plots; no sockets).

:func:`build_report` turns a :class:`bridge.logs.FlightLog` (+ optionally the consensus analysis
and the synthesized-liars evaluation that :mod:`bridge.replay` computes) into a JSON-able dict
(schema ``swarmguard.replay_report/1``); :func:`report_markdown` renders it for people;
:func:`plot_report` draws the map (tracks, homes and their moves, waypoints, landmarks; the
shared frame of :mod:`bridge.plots`) beside the heights over time with armed intervals shaded
and the mode changes marked.

**Frame and origin.** Everything positional is in the swarm frame: local NED metres from an
origin (lat, lon, alt AMSL), flat earth about it (``sim.sitl.geo.geodetic_to_ned``). The origin
is, in this order: the caller's (``--origin`` / a mission file's home); the gateway's, when the
consensus analysis ran (so tracks and fused estimates share one frame); the first valid home
(HOME_POSITION, DataFlash ORGN home, ULog home_position; lat = lon = 0 is never a home) of any
vehicle; the first valid position of any vehicle. Times are seconds from the earliest record
of all inputs (``t0_utc`` says when that was, where the clock is UTC).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.logs import FlightLog, VehicleLog
from bridge.plots import FRAME_DOC, MapTrack, finish_map, map_axes, plot_tracks

__all__ = ["SCHEMA", "build_report", "choose_origin", "plot_report", "report_markdown", "track_ned"]

SCHEMA = "swarmguard.replay_report/1"


def choose_origin(flight: FlightLog, given: tuple[float, float, float] | None = None, source: str = "") -> tuple[tuple[float, float, float] | None, str]:
    """The frame's origin by the rule of the module docstring: ``((lat, lon, alt) | None, where it came from)``."""
    if given is not None:
        return tuple(float(x) for x in given), source or "given"  # type: ignore[return-value]
    homes = [(v.homes[0][0], v.homes[0][1:], v.label) for v in flight.vehicles.values() if v.role == "vehicle" and v.homes]
    if homes:
        t, geo, label = min(homes, key=lambda h: h[0])
        return geo, f"first home of {label}"
    firsts = [(v.track_t[0], (v.track_lat[0], v.track_lon[0], v.track_alt[0]), v.label) for v in flight.vehicles.values() if v.track_t]
    if firsts:
        t, geo, label = min(firsts, key=lambda h: h[0])
        return geo, f"first valid position of {label} (no home in the log)"
    return None, "none: no valid home or position in the log"


def track_ned(lat: Sequence[float], lon: Sequence[float], alt: Sequence[float], origin: tuple[float, float, float]) -> np.ndarray:
    """``(T, 3)`` NED metres from ``origin``: ``sim.sitl.geo.geodetic_to_ned``'s flat-earth formula batched over
    the points (tests pin the two equal)."""
    from sim.sitl.geo import EARTH_RADIUS_M

    if not len(lat):
        return np.zeros((0, 3))
    la, lo, al = (np.asarray(x, dtype=np.float64) for x in (lat, lon, alt))
    north = np.radians(la - origin[0]) * EARTH_RADIUS_M
    east = np.radians(lo - origin[1]) * EARTH_RADIUS_M * np.cos(np.radians(origin[0]))
    return np.stack([north, east, origin[2] - al], axis=-1)


def _enum_name(enum: str, value: int | None, prefix: str) -> str | None:
    if value is None:
        return None
    from bridge.decode import dialect

    e = dialect().enums.get(enum, {}).get(int(value))
    return e.name.replace(prefix, "") if e is not None else str(value)


def _rel(t: float | None, t0: float | None) -> float | None:
    return None if t is None or t0 is None else round(float(t) - t0, 3)


def _vehicle_report(v: VehicleLog, t0: float | None, origin: tuple[float, float, float] | None) -> dict[str, Any]:
    def ned(lat: float, lon: float, alt: float) -> list[float] | None:
        return None if origin is None else [round(float(x), 3) for x in track_ned([lat], [lon], [alt], origin)[0]]

    homes = []
    for k, (t, lat, lon, alt) in enumerate(v.homes):
        moved = None
        if k:
            p = track_ned([lat], [lon], [alt], v.homes[k - 1][1:])[0]
            moved = round(float(np.linalg.norm(p)), 3)
        homes.append({"t_s": _rel(t, t0), "lat_deg": lat, "lon_deg": lon, "alt_amsl_m": round(alt, 3), "ned_m": ned(lat, lon, alt), "moved_m": moved})
    trk: dict[str, Any] = {"source": v.track_source, "points": len(v.track_t), "positions_zero": v.positions_zero, "positions_bad": v.positions_bad}
    if v.track_t and origin is not None:
        P = track_ned(v.track_lat, v.track_lon, v.track_alt, origin)
        step = np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1) if len(P) > 1 else np.zeros(0)
        h0 = np.array(homes[0]["ned_m"]) if homes and homes[0]["ned_m"] else P[0]
        trk.update({
            "first_s": _rel(v.track_t[0], t0), "last_s": _rel(v.track_t[-1], t0),
            "distance_m": round(float(step.sum()), 2),
            "max_height_m": round(float(np.max(-P[:, 2])), 2), "min_height_m": round(float(np.min(-P[:, 2])), 2),
            "extent_ned_m": {"north": [round(float(P[:, 0].min()), 2), round(float(P[:, 0].max()), 2)],
                             "east": [round(float(P[:, 1].min()), 2), round(float(P[:, 1].max()), 2)]},
            "max_from_home_m": round(float(np.max(np.linalg.norm(P[:, :2] - h0[:2], axis=1))), 2),
            "start_ned_m": [round(float(x), 3) for x in P[0]], "end_ned_m": [round(float(x), 3) for x in P[-1]],
        })
    armed = [{"from_s": _rel(a, t0), "to_s": _rel(b, t0)} for a, b in v.armed]
    armed_s = sum(((b if b is not None else (v.last_s or a)) - a) for a, b in v.armed)
    census = {str(c): dict(sorted(cnt.items(), key=lambda kv: (-kv[1], kv[0]))) for c, cnt in sorted(v.census.items())}
    return {
        "label": v.label, "sysid": v.sysid, "role": v.role, "inputs": list(v.inputs),
        "autopilot": _enum_name("MAV_AUTOPILOT", v.autopilot, "MAV_AUTOPILOT_"), "flavour": v.flavour or None,
        "vehicle_type": _enum_name("MAV_TYPE", v.mav_type, "MAV_TYPE_"), "version": v.version or None,
        "messages": v.messages, "first_s": _rel(v.first_s, t0), "last_s": _rel(v.last_s, t0),
        "compids": sorted(int(c) for c in v.census), "census": census,
        "modes": [{"t_s": _rel(t, t0), "mode": name} for t, name in v.modes],
        "armed": armed, "armed_s": round(float(armed_s), 3),
        "gps": {"first_fix_s": _rel(v.first_fix_s(), t0), "fix_changes": [{"t_s": _rel(t, t0), "fix_type": f} for t, f in v.fix]},
        "home": homes, "home_nan_q": v.home_nan_q,
        "ekf_origin": [{"t_s": _rel(t, t0), "lat_deg": a, "lon_deg": b, "alt_amsl_m": round(c, 3)} for t, a, b, c in v.origins],
        "track": trk,
        "waypoints": [{"seq": s, "lat_deg": w[0], "lon_deg": w[1], "alt_m": w[2], "command": _enum_name("MAV_CMD", w[3], "MAV_CMD_"),
                       "ned_m": ned(w[0], w[1], 0.0 if origin is None else origin[2])} for s, w in sorted(v.waypoints.items())],
        "statustext": [{"t_s": _rel(t, t0), "severity": sev, "text": txt} for t, sev, txt in v.texts], "statustext_dropped": v.texts_dropped,
        "command_acks": {k: dict(c) for k, c in sorted(v.acks.items())},
        "gaps": [{"from_s": _rel(a, t0), "to_s": _rel(b, t0), "s": round(b - a, 3)} for a, b in v.gaps],
    }


def build_report(flight: FlightLog, *, origin: tuple[float, float, float] | None = None, origin_source: str = "",
                 consensus: dict[str, Any] | None = None, synthesized: dict[str, Any] | None = None,
                 landmarks_ned_m: Sequence[Sequence[float]] | None = None, files: dict[str, str] | None = None) -> dict[str, Any]:
    """The report dict (schema :data:`SCHEMA`); see the module docstring for the frame."""
    o, src = choose_origin(flight, origin, origin_source)
    t0 = flight.t0_s
    utc = t0 is not None and t0 > 1e9  # an epoch clock, not boot time
    ident = None
    if flight.identity is not None:
        s = flight.identity.summary()
        ident = {"rule": [{"path": i.path, "link_bits": i.link_bits, "why": i.link_bits_reason} for i in flight.inputs if i.format == "tlog"],
                 "counters": s["counters"], "bindings": s["bindings"],
                 "events": [{**e, "first_s": _rel(e["first_s"], t0), "last_s": _rel(e["last_s"], t0)} for e in s["events"]]}
    vehicles = [_vehicle_report(v, t0, o) for v in flight.vehicles.values()]
    order = {"vehicle": 0, "component": 1, "ground station": 2, "unknown": 3}
    vehicles.sort(key=lambda r: (order.get(r["role"], 9), r["sysid"], r["label"]))
    return {
        "schema": SCHEMA,
        "generated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "inputs": [i.to_dict() | {"first_s": _rel(i.first_s, t0), "last_s": _rel(i.last_s, t0)} for i in flight.inputs],
        "usable": flight.usable,
        "t0_utc": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t0)) + f".{int((t0 % 1) * 1e6):06d}Z" if utc else None,
        "t0_s": t0,
        "duration_s": round(max((v["last_s"] or 0) for v in vehicles), 3) if vehicles else 0.0,
        "frame": {"description": FRAME_DOC, "origin": None if o is None else {"lat_deg": o[0], "lon_deg": o[1], "alt_amsl_m": o[2], "source": src}},
        "vehicles": vehicles,
        "log_gaps": [{"from_s": _rel(a, t0), "to_s": _rel(b, t0), "s": round(b - a, 3)} for a, b in flight.gaps],
        "gap_threshold_s": flight.gap_s,
        "clock_backwards": flight.clock_backwards,
        "signed_frames": flight.signed_frames,
        "decoder": {k: v for k, v in flight.decoder.items() if v},
        "identity": ident,
        "peer_reports": flight.peer_reports,
        "landmarks_ned_m": None if landmarks_ned_m is None else [list(map(float, x)) for x in landmarks_ned_m],
        "consensus": consensus,
        "synthesized": synthesized,
        "files": dict(files or {}),
    }


# ---- markdown --------------------------------------------------------------------------------------


def _f(x: Any, nd: int = 1) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def report_markdown(rep: dict[str, Any]) -> str:
    """The report for people (one page per log; the JSON beside it has everything)."""
    L: list[str] = []
    names = ", ".join(Path(i["path"]).name for i in rep["inputs"])
    L.append(f"# Flight log report: {names}\n")
    if rep["t0_utc"]:
        L.append(f"Log starts {rep['t0_utc']} (t = 0 s below), {_f(rep['duration_s'])} s of data.\n")
    L.append("## Inputs\n")
    L.append("| file | format | bytes | records | clock | identity | problems |")
    L.append("|---|---|---:|---:|---|---|---|")
    for i in rep["inputs"]:
        idn = "" if i["link_bits"] is None else ("link numbers in the timestamps" if i["link_bits"] else "one source per file")
        L.append(f"| {Path(i['path']).name} | {i['format'] or 'not a log'} | {i['bytes']} | {i['records']} | {i['clock'] or '–'} | {idn} | "
                 f"{'; '.join(i['problems']) or 'none'} |")
    if not rep["usable"]:
        L.append("\n**Nothing could be read from the input.**\n")
        return "\n".join(L) + "\n"
    fr = rep["frame"]
    o = fr["origin"]
    L.append(f"\n## Frame\n\n{fr['description']}. Origin: " + (f"{o['lat_deg']:.7f}, {o['lon_deg']:.7f}, {o['alt_amsl_m']:.2f} m AMSL ({o['source']})." if o else "none (no valid home or position)."))
    L.append("\n## Vehicles and other senders\n")
    L.append("| sender | role | autopilot | type | version | compids | messages | first–last (s) | armed (s) | first GPS fix (s) | home set (s) |")
    L.append("|---|---|---|---|---|---|---:|---|---|---|---|")
    for v in rep["vehicles"]:
        arm = ", ".join(f"{_f(a['from_s'])}–{_f(a['to_s']) if a['to_s'] is not None else 'end'}" for a in v["armed"]) or "–"
        home = _f(v["home"][0]["t_s"]) if v["home"] else "–"
        L.append(f"| {v['label']} | {v['role']} | {v['autopilot'] or '–'} | {v['vehicle_type'] or '–'} | {v['version'] or '–'} | "
                 f"{','.join(map(str, v['compids']))} | {v['messages']} | {_f(v['first_s'])}–{_f(v['last_s'])} | {arm} | {_f(v['gps']['first_fix_s'])} | {home} |")
    for v in rep["vehicles"]:
        if v["role"] != "vehicle":
            continue
        L.append(f"\n### {v['label']} ({v['flavour'] or 'unknown autopilot'})\n")
        if v["modes"]:
            L.append("Modes: " + " → ".join(f"{m['mode']} ({_f(m['t_s'])} s)" for m in v["modes"]))
        tr = v["track"]
        if tr.get("distance_m") is not None:
            ext = tr["extent_ned_m"]
            L.append(f"\nTrack ({tr['source']}, {tr['points']} positions): {tr['distance_m']} m flown, height {tr['min_height_m']}–{tr['max_height_m']} m "
                     f"above the origin, north {ext['north'][0]}–{ext['north'][1]} m, east {ext['east'][0]}–{ext['east'][1]} m, "
                     f"at most {tr['max_from_home_m']} m from home.")
        else:
            L.append(f"\nTrack: {tr['points']} valid positions.")
        if tr["positions_zero"]:
            L.append(f" {tr['positions_zero']} positions with lat = lon = 0 (before the GPS fix) are not positions and are left out.")
        if v["home"]:
            h = v["home"][0]
            moves = [f"{_f(m['t_s'])} s: {m['moved_m']:.2f} m" for m in v["home"][1:]]
            L.append(f"\nHome set at {_f(h['t_s'])} s: {h['lat_deg']:.7f}, {h['lon_deg']:.7f}, {h['alt_amsl_m']:.2f} m" +
                     (f"; moved {len(moves)}x ({', '.join(moves[:8])}{', ...' if len(moves) > 8 else ''})" if moves else "; never moved") + "." +
                     (f" {v['home_nan_q']} HOME_POSITION(s) with a NaN quaternion (lat/lon/alt valid)." if v["home_nan_q"] else ""))
        if v["gps"]["fix_changes"]:
            L.append("\nGPS fix type: " + ", ".join(f"{c['fix_type']} at {_f(c['t_s'])} s" for c in v["gps"]["fix_changes"][:8]))
        if v["waypoints"]:
            L.append(f"\nMission in the log: {len(v['waypoints'])} items (" + ", ".join(f"{w['seq']}: {w['command']}" for w in v["waypoints"][:10]) + ").")
        if v["command_acks"]:
            L.append("\nCommand results: " + "; ".join(f"{k} " + ", ".join(f"{r} x{n}" for r, n in c.items()) for k, c in v["command_acks"].items()))
        if v["gaps"]:
            L.append(f"\nLink gaps (> {rep['gap_threshold_s']} s silent): " + ", ".join(f"{_f(g['from_s'])}–{_f(g['to_s'])} s ({_f(g['s'])} s)" for g in v["gaps"][:10]))
        warn = [t for t in v["statustext"] if t["severity"] <= 4]
        if warn:
            L.append("\nWarnings and errors the vehicle sent (severity ≤ 4):\n")
            for t in warn[:15]:
                L.append(f"- {_f(t['t_s'])} s: {t['text']}")
            if len(warn) > 15:
                L.append(f"- ... {len(warn) - 15} more in report.json")
        top = sorted(((n, k, c) for c, cnt in v["census"].items() for k, n in cnt.items()), reverse=True)
        L.append(f"\nMessages: {v['messages']} in {sum(len(c) for c in v['census'].values())} types; most: " +
                 ", ".join(f"{k} {n}" + (f" (compid {c})" if len(v['census']) > 1 else "") for n, k, c in top[:8]) + ".")
    if rep["log_gaps"]:
        L.append(f"\n## Log gaps\n\nNo record for more than {rep['gap_threshold_s']} s: " + ", ".join(f"{_f(g['from_s'])}–{_f(g['to_s'])} s" for g in rep["log_gaps"][:20]) + ".")
    if rep["clock_backwards"]:
        L.append(f"\n{rep['clock_backwards']} records have an earlier timestamp than the record before them.")
    idn = rep["identity"]
    if idn is not None:
        L.append("\n## Identity\n")
        for r in idn["rule"]:
            L.append(f"- {Path(r['path']).name}: {r['why']}")
        conf = [e for e in idn["events"] if e["kind"] == "conflict"]
        if conf:
            L.append(f"\n{len(conf)} identity conflict(s) (a sysid heard from a second source; the live gateway would drop those packets):\n")
            for e in conf[:12]:
                L.append(f"- sysid {e['sysid']} compid {e['compid']}: bound to {e['bound']}, {e['packets']} packet(s) from {e['claimant']} ({_f(e['first_s'])}–{_f(e['last_s'])} s)")
        else:
            L.append("\nNo identity conflicts.")
    if rep["signed_frames"]:
        dec = rep["decoder"]
        L.append(f"\n{rep['signed_frames']} signed frames" + (f"; {dec.get('rx_signed', 0)} verified, {dec.get('drop_bad_signature', 0)} with a bad signature." if dec.get("rx_signed") or dec.get("drop_bad_signature") else " (not verified: no key given)."))
    drops = {k: v for k, v in rep["decoder"].items() if k.startswith("drop_") and k != "drop_unknown_msg"}
    if drops:
        L.append("\nDropped frames: " + ", ".join(f"{k} {v}" for k, v in drops.items()))
    c = rep["consensus"]
    L.append("\n## Consensus\n")
    if c is None:
        L.append(f"No SWARM_PEER_REPORT in the log ({rep['peer_reports']}): nothing to fuse" +
                 (" (see the synthesized evaluation below)." if rep["synthesized"] else " (`--synthesize-reports` builds them from the recorded positions)."))
    else:
        L.append(_consensus_md(c))
    s = rep["synthesized"]
    if s is not None:
        L.append("\n## Synthesized peer reports (liars on the recorded trajectories)\n")
        L.append(_synth_md(s))
    if rep["files"]:
        L.append("\n## Files\n")
        for k, p in rep["files"].items():
            L.append(f"- {k}: `{Path(p).name}`")
    return "\n".join(L) + "\n"


def _consensus_md(c: dict[str, Any]) -> str:
    L = [f"{c['cycles']} fused cycles ({c['defense']} vs {c['baseline']}); verdict: {c['verdict']}; suspects named in the last cycle: {c['suspects'] or 'none'}."]
    if c.get("scores"):
        L.append("\n| sysid | reports | suspect in % of its cycles | final score |" + (" err defense (m, median) | err baseline (m, median) |" if c.get("errors") else ""))
        L.append("|---:|---:|---:|---:|" + ("---:|---:|" if c.get("errors") else ""))
        for s, row in c["scores"].items():
            e = (c.get("errors") or {}).get(s)
            L.append(f"| {s} | {row['cycles']} | {100 * row['suspect_fraction']:.0f} | {row['final_score']:.2f} |" +
                     (f" {_f(e['median_err_defense_m'], 3)} | {_f(e['median_err_baseline_m'], 3)} |" if e else (" – | – |" if c.get("errors") else "")))
    if c.get("errors_summary"):
        es = c["errors_summary"]
        L.append(f"\nHonest vehicles' consensus error vs the truth log (median over cycles): **{_f(es['honest_defense_m'], 3)} m** with the defense, "
                 f"**{_f(es['honest_baseline_m'], 3)} m** with the baseline.")
    return "\n".join(L)


def _synth_md(s: dict[str, Any]) -> str:
    L = [f"Reports built from the recorded positions of {len(s['vehicles'])} vehicles at {s['report_rate_hz']} Hz "
         f"({s['cycles']} report ticks, noise σ {s['peer_noise_std_m']} m, sensing range {s['sensing_range_m']} m); liars {s['byzantine']} "
         f"with `{s['attack']}`; fused by the gateway ({s['defense']} vs {s['baseline']})."]
    h = s["honest"]
    L.append(f"\nHonest vehicles' consensus error (median over cycles, then vehicles): **{_f(h['defense_m'], 3)} m** with the defense vs "
             f"**{_f(h['baseline_m'], 3)} m** with the plain mean (95th percentile {_f(h['defense_p95_m'], 3)} m vs {_f(h['baseline_p95_m'], 3)} m).")
    L.append("\n| sysid | liar | cycles | flagged as suspect | TPR | FPR |")
    L.append("|---:|---|---:|---:|---:|---:|")
    for r in s["per_reporter"]:
        L.append(f"| {r['sysid']} | {'yes' if r['liar'] else 'no'} | {r['cycles']} | {r['suspect_cycles']} | {_f(r['tpr'], 2)} | {_f(r['fpr'], 2)} |")
    L.append(f"\nOverall: TPR {_f(s['tpr'], 3)}, FPR {_f(s['fpr'], 3)} (per reporter-cycle), untrusted cycles {s['cycles_untrusted']}.")
    return "\n".join(L)


# ---- the map ------------------------------------------------------------------------------------------


def plot_report(flight: FlightLog, rep: dict[str, Any], path: str | Path, *, extra_tracks: Sequence[MapTrack] = ()) -> Path | None:
    """The map (left) and heights over time (right) as a PNG; None (nothing written) when no vehicle has a position."""
    o = rep["frame"]["origin"]
    vs = [v for v in flight.vehicles.values() if v.track_t]
    if o is None or not vs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    origin = (o["lat_deg"], o["lon_deg"], o["alt_amsl_m"])
    t0 = flight.t0_s or 0.0
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw={"width_ratios": [1.15, 1]})
    tracks, homes, wps = [], [], []
    Ps = []
    for v in vs:
        P = track_ned(v.track_lat, v.track_lon, v.track_alt, origin)
        Ps.append(P)
        tracks.append(MapTrack(v.label, P[:, 0], P[:, 1]))
        if v.homes:
            H = track_ned([h[1] for h in v.homes], [h[2] for h in v.homes], [h[3] for h in v.homes], origin)
            homes.append((v.label, H[:, :2]))
        if v.waypoints:
            W = track_ned([w[0] for _, w in sorted(v.waypoints.items())], [w[1] for _, w in sorted(v.waypoints.items())],
                          [origin[2]] * len(v.waypoints), origin)
            wps.append((v.label, W[:, :2]))
    lms = np.asarray(rep["landmarks_ned_m"], float)[:, :2] if rep.get("landmarks_ned_m") else None
    plot_tracks(ax, [*tracks, *extra_tracks], homes=homes, waypoints=wps, landmarks=lms)
    map_axes(ax, f"tracks (origin {origin[0]:.6f}, {origin[1]:.6f}; start o, end ■)")
    finish_map(ax)
    for v, P in zip(vs, Ps):
        tt = np.asarray(v.track_t) - t0
        (line,) = ax2.plot(tt, -P[:, 2], lw=1.2, label=v.label)
        for a, b in v.armed:
            ax2.axvspan(a - t0, (b if b is not None else v.last_s or a) - t0, color=line.get_color(), alpha=0.08)
        for t, name in v.modes:
            ax2.axvline(t - t0, color=line.get_color(), lw=0.5, ls=":")
            ax2.annotate(name, (t - t0, 0.99), xycoords=ax2.get_xaxis_transform(), fontsize=6, rotation=90,
                         color=line.get_color(), xytext=(2, 0), textcoords="offset points", va="top")
    ax2.set_xlabel("t (s from the log's start)")
    ax2.set_ylabel("height above the origin (m)")
    ax2.set_title("heights (armed shaded, mode changes dotted)")
    ax2.grid(True, lw=0.4, alpha=0.5)
    ax2.legend(fontsize=7)
    fig.suptitle(", ".join(Path(i["path"]).name for i in rep["inputs"] if i["usable"]))
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p if p.is_file() and p.stat().st_size > 0 else None
