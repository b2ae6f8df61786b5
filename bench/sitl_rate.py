"""How many vehicles x telemetry rate the SITL sustains in real time on one core.

For each (vehicles, rate) the real :class:`sim.sitl.net.SitlServer` runs on
this process's event loop, pinned to one CPU, PX4 flavour, every vehicle
sending to one UDP sink in a separate process (pinned to another CPU when
there is one) that counts what arrives. Every vehicle is armed and takes off
to 5 m at the start (``--idle``: all stay disarmed on the ground, where the
physics step is skipped), so guidance, physics and the event checks run on
every tick. Tick rate = telemetry rate, so every tick sends (coalesced into
datagrams <= 1400 bytes, as PX4 does) GLOBAL_POSITION_INT + LOCAL_POSITION_NED
+ ATTITUDE per vehicle, plus the PX4 flavour's other streams at their default
rates (SYS_STATUS, EXTENDED_SYS_STATE 5 Hz, GPS_RAW_INT, VFR_HUD 10 Hz, ...) and
SWARM_PEER_REPORTs at 10 Hz (a vehicle reports every vehicle: ceil(N / 16)
messages per cycle).

Figures: late ticks (a tick is late when it starts more than half a period
after its scheduled time; ticks skipped to catch up count as late too), the share of one core spent in ticks, messages
sent and received per second; and the baseline: the cost per message of
encoding the very same messages with pymavlink alone (``msg.pack(mav)``),
beside the SITL's whole cost per message (physics, state machines,
scheduling, encoding, sendto). Targets: 32 vehicles at 50 Hz and 100 vehicles at
10 Hz (what a 100-vehicle gateway needs fed) with < 5 % late ticks.

Caveats (what this does *not* measure): "busy" is wall-clock time spent inside
ticks (time.perf_counter around each tick), not CPU time, so on a shared
machine it includes time the process was preempted; the vehicles sit idle on
the air holding position (no setpoints received, no commands to answer), so the
receive path is not exercised; the baseline is pymavlink encoding alone, not a
whole autopilot.

    python bench/sitl_rate.py [--quick]

Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import socket
import time

import torch


def _sink(port_q: "mp.Queue", stop: "mp.Event", out_q: "mp.Queue", cpu: int | None) -> None:
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (AttributeError, OSError):
            pass
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.2)
    port_q.put(s.getsockname()[1])
    n = nbytes = 0
    counting = False
    t0 = t1 = 0.0
    while not stop.is_set():
        try:
            data = s.recv(65536)
        except socket.timeout:
            continue
        if data == b"START":
            counting, n, nbytes, t0 = True, 0, 0, time.monotonic()
            continue
        if counting:
            n += _count_packets(data)
            nbytes += len(data)
            t1 = time.monotonic()
    out_q.put((n, nbytes, max(t1 - t0, 1e-9)))


def _count_packets(data: bytes) -> int:
    """MAVLink packets in one datagram (the SITL coalesces several per datagram), by walking headers."""
    i, n, size = 0, 0, len(data)
    while i + 1 < size:
        if data[i] == 0xFD:  # MAVLink 2: 10-byte header + payload + 2 CRC (+13 signature)
            step = 12 + data[i + 1] + (13 if i + 2 < size and data[i + 2] & 1 else 0)
        elif data[i] == 0xFE:  # MAVLink 1
            step = 8 + data[i + 1]
        else:
            break
        i += step
        n += 1
    return n


def run_case(n_vehicles: int, rate_hz: float, seconds: float, sink_port: int, idle: bool = False) -> dict:
    from sim.sitl.config import SitlConfig
    from sim.sitl.net import SitlServer

    cfg = SitlConfig(
        n_vehicles=n_vehicles, udp_remote_base=sink_port, udp_remote_stride=0, udp_local_base=0,
        tick_rate_hz=rate_hz, telemetry_rate_hz=rate_hz, physics_dt_s=min(0.02, 1.0 / rate_hz), peer_report_rate_hz=10.0,
    )

    async def main() -> SitlServer:
        srv = SitlServer(cfg)
        if not idle:
            for v in srv.swarm.vehicles:  # armed and climbing to 5 m, then holding: the flying state machines run
                v._arm(0.0)
                v._enter_takeoff(5.0)
        await srv.start()
        srv.record_lag = True
        stop = asyncio.Event()
        await srv.run(stop, duration_s=seconds)
        return srv

    srv = asyncio.run(main())
    c = srv.counters
    ticks = max(c["ticks"], 1)
    wall = seconds
    return {
        "vehicles": n_vehicles,
        "rate_hz": rate_hz,
        "ticks": c["ticks"],
        "expected_ticks": int(seconds * rate_hz),
        "late_pct": round(100.0 * (c["late_ticks"] + c["skipped_ticks"]) / (ticks + c["skipped_ticks"]), 2),  # skipped = missed = late
        "skipped_ticks": c["skipped_ticks"],
        "busy_pct_of_core": round(100.0 * srv.busy_s / wall, 1),
        "tx_msgs_per_s": round(c["tx_packets"] / wall, 1),
        "tx_datagrams_per_s": round(c["tx_datagrams"] / wall, 1),
        "tx_errors": c["tx_errors"],
        "sitl_us_per_msg": round(1e6 * srv.busy_s / max(c["tx_packets"], 1), 2),
        "p99_lag_ms": round(1e3 * sorted(srv.tick_lag_s)[int(0.99 * (len(srv.tick_lag_s) - 1))], 2) if srv.tick_lag_s else None,
        "airborne_at_end": sum(srv.swarm.airborne(i) for i in range(n_vehicles)),
    }


def encode_only(n_vehicles: int, rate_hz: float, seconds: float = 1.0) -> dict:
    """pymavlink alone: pack one second's worth of the same messages the SITL sends (vehicles flying, as in run_case)."""
    from sim.sitl.config import SitlConfig
    from sim.sitl.vehicle import Swarm, m

    cfg = SitlConfig(n_vehicles=n_vehicles, telemetry_rate_hz=rate_hz, tick_rate_hz=rate_hz, physics_dt_s=min(0.02, 1.0 / rate_hz), peer_report_rate_hz=10.0)
    sw = Swarm(cfg)
    for v in sw.vehicles:
        v._arm(0.0)
        v._enter_takeoff(5.0)
    msgs = []
    t = 0.0
    for _ in range(int(seconds * rate_hz)):
        msgs.extend(sw.tick(t))
        t += 1.0 / rate_hz
    encoders = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(n_vehicles)]
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for i, msg in msgs:
            e = encoders[i]
            msg.pack(e)
            e.seq = (e.seq + 1) % 256  # as the SITL's link does (pack() alone does not advance it)
        best = min(best, time.perf_counter() - t0)
    return {"msgs": len(msgs), "encode_us_per_msg": round(1e6 * best / len(msgs), 2), "encode_pct_of_core": round(100 * best / seconds, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs (< ~90 s in all)")
    ap.add_argument("--idle", action="store_true", help="vehicles stay disarmed on the ground (physics skipped)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    sim_cpu = cpus[0] if cpus else None
    sink_cpu = cpus[1] if len(cpus) > 1 else None
    if sim_cpu is not None:
        os.sched_setaffinity(0, {sim_cpu})

    seconds = 4.0 if args.quick else 15.0
    cases = ([(8, 50.0), (16, 50.0), (32, 50.0), (64, 50.0), (32, 100.0), (100, 10.0)] if args.quick
             else [(8, 50.0), (16, 50.0), (32, 50.0), (48, 50.0), (64, 50.0), (96, 50.0), (32, 100.0), (64, 100.0), (100, 10.0), (200, 10.0)])

    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    console = Console(stderr=True)
    ctx = mp.get_context("spawn")
    port_q, out_q, stop = ctx.Queue(), ctx.Queue(), ctx.Event()
    results = []
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("sitl_rate", total=len(cases))
        for nv, rate in cases:
            stop.clear()
            proc = ctx.Process(target=_sink, args=(port_q, stop, out_q, sink_cpu), daemon=True)
            proc.start()
            port = port_q.get(timeout=30)
            ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            ctl.sendto(b"START", ("127.0.0.1", port))
            ctl.close()
            time.sleep(0.1)
            r = run_case(nv, rate, seconds, port, idle=args.idle)
            time.sleep(0.3)
            stop.set()
            n_rx, _, _ = out_q.get(timeout=30)
            proc.join(10)
            r["rx_msgs_per_s_at_sink"] = round(n_rx / seconds, 1)
            results.append(r)
            if (nv, rate) == (32, 50.0):
                enc = encode_only(32, 50.0)  # the baseline, measured right after the target case
            if (nv, rate) == (100, 10.0):
                enc100 = encode_only(100, 10.0)
            prog.advance(task)
    target = next(r for r in results if r["vehicles"] == 32 and r["rate_hz"] == 50.0)
    big = next(r for r in results if r["vehicles"] == 100 and r["rate_hz"] == 10.0)

    table = Table(title="SITL real-time rate (one core)")
    for col in ("vehicles", "rate_hz", "late_pct", "busy_pct_of_core", "tx_msgs_per_s", "rx_msgs_per_s_at_sink", "sitl_us_per_msg", "p99_lag_ms"):
        table.add_column(col, justify="right")
    for r in results:
        table.add_row(*(str(r[c]) for c in ("vehicles", "rate_hz", "late_pct", "busy_pct_of_core", "tx_msgs_per_s", "rx_msgs_per_s_at_sink", "sitl_us_per_msg", "p99_lag_ms")))
    console.print(table)
    console.print(f"pymavlink encode only (32 vehicles x 50 Hz, {enc['msgs']} msgs): {enc['encode_us_per_msg']} us/msg = {enc['encode_pct_of_core']} % of a core")
    console.print(f"pymavlink encode only (100 vehicles x 10 Hz, {enc100['msgs']} msgs): {enc100['encode_us_per_msg']} us/msg = {enc100['encode_pct_of_core']} % of a core")

    ok50 = [r["vehicles"] for r in results if r["rate_hz"] == 50.0 and r["late_pct"] < 5.0]
    out = {
        "bench": "sitl_rate",
        "quick": args.quick,
        "seconds_per_case": seconds,
        "cases": results,
        "target_32x50_late_pct": {"value": target["late_pct"], "unit": "%", "target": "< 5"},
        "target_met": target["late_pct"] < 5.0,
        "max_vehicles_at_50hz_under_5pct_late": {"value": max(ok50) if ok50 else 0, "unit": "vehicles", "of_tried": sorted({r['vehicles'] for r in results if r['rate_hz'] == 50.0})},
        "sitl_cost_per_msg_32x50": {"value": target["sitl_us_per_msg"], "unit": "us/msg"},
        "baseline_pymavlink_encode_per_msg": {"value": enc["encode_us_per_msg"], "unit": "us/msg"},
        "ratio_sitl_over_encode": {"value": round(target["sitl_us_per_msg"] / enc["encode_us_per_msg"], 2), "unit": "x"},
        "busy_pct_of_core_32x50": {"value": target["busy_pct_of_core"], "unit": "%"},
        "baseline_encode_pct_of_core_32x50": {"value": enc["encode_pct_of_core"], "unit": "%"},
        "target_100x10_late_pct": {"value": big["late_pct"], "unit": "%", "target": "< 5"},
        "target_100x10_met": big["late_pct"] < 5.0,
        "msgs_per_s_100x10": {"value": big["tx_msgs_per_s"], "unit": "msg/s", "received_at_sink": big["rx_msgs_per_s_at_sink"]},
        "sitl_cost_per_msg_100x10": {"value": big["sitl_us_per_msg"], "unit": "us/msg"},
        "baseline_pymavlink_encode_per_msg_100x10": {"value": enc100["encode_us_per_msg"], "unit": "us/msg"},
        "ratio_sitl_over_encode_100x10": {"value": round(big["sitl_us_per_msg"] / enc100["encode_us_per_msg"], 2), "unit": "x"},
        "busy_pct_of_core_100x10": {"value": big["busy_pct_of_core"], "unit": "%"},
        "flying": not args.idle,
    }
    out["caveats"] = ("busy = wall time inside ticks (includes preemption on a shared machine); "
                      + ("vehicles idle on the ground; " if args.idle else "vehicles armed, taking off and holding at 5 m; ")
                      + "no inbound traffic; baseline = pymavlink encoding of the same messages only")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
