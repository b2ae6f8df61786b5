"""Replay read speed: records/s read + decoded, swarmguard's reader (with the report on) vs pymavlink's and fasttlogparser.

Candidates, timed on the same files in interleaved rounds (each round runs every candidate once,
in a rotated order):

- ``pymavlink``: the baseline, pymavlink's own log reader -- ``mavutil.mavlink_connection(path)``
  and ``recv_msg()`` until the end (every record decoded; its default dialect for files);
- ``swarmguard_report``: ``bridge.logs.read_logs`` + ``bridge.report.build_report`` -- every record
  decoded by ``bridge.decode.Decoder`` into the per-vehicle account (census, modes, armed, GPS,
  home, track, gaps, identity), the report dict built (what ``swarmguard replay LOG --report``
  computes; the PNG and the markdown written afterwards are a fixed cost, timed separately as
  ``report_files_s``);
- ``swarmguard_decode``: the same Decoder over the same records without the account (what the
  account costs is the difference);
- ``fasttlogparser``: a C++ tlog parser on the registry (``fasttlogparser.parseTLog(path)``; an extra
  for the bench only: ``pip install --no-build-isolation fasttlogparser``, needs scikit-build-core and
  pybind11; skipped if missing).

Files: the longest real logs under ``/work/ext/logs`` when present (MAVProxy 2-vehicle ArduCopter,
pymavlink PX4), else the committed ``tests/fixtures/real/*.tlog``; ``--log PATH`` adds one.

    python bench/replay.py --quick        # ~1-2 min on a loaded 2-core machine

Ends with one JSON line: per file and candidate records/s (median, min, max over rounds) and the
ratio to pymavlink's reader (median of per-round ratios; > 1 = faster).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROOT = Path(__file__).resolve().parents[1]
EXT = Path("/work/ext/logs")


def default_logs() -> list[Path]:
    real = [EXT / "ap2-swarm" / "ap2-swarm.tlog", EXT / "px4-2" / "px4-2-v1.tlog"]
    real = [p for p in real if p.is_file()]
    return real or sorted((ROOT / "tests" / "fixtures" / "real").glob("*.tlog"))


def run_pymavlink(path: Path) -> int:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    n = 0
    try:
        while conn.recv_msg() is not None:
            n += 1
    finally:
        conn.close()
    return n


def run_report(path: Path) -> int:
    from bridge.logs import read_logs
    from bridge.report import build_report

    flight = read_logs([path])
    build_report(flight)
    return flight.inputs[0].records


def run_decode(path: Path) -> int:
    from bridge.decode import Decoder
    from bridge.logs import scan_tlog

    dec = Decoder(own_sysid=-1)
    scan = scan_tlog(path)
    for t_us, pkt, _ in scan.records:
        dec.feed(pkt, datagram=True, now_s=t_us / 1e6)
    return len(scan.records)


def run_fast(path: Path) -> int:
    import fasttlogparser

    msgs, _ids = fasttlogparser.parseTLog(str(path))  # {message name: {field: column}}
    return sum(len(next(iter(cols.values()))) for cols in msgs.values() if cols)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 rounds instead of 7")
    ap.add_argument("--log", action="append", default=[], help="another .tlog to time (repeatable)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    rounds = 3 if args.quick else 7
    logs = [*default_logs(), *(Path(p) for p in args.log)]
    cands = {"pymavlink": run_pymavlink, "swarmguard_report": run_report, "swarmguard_decode": run_decode}
    try:
        import fasttlogparser  # noqa: F401

        cands["fasttlogparser"] = run_fast
    except ImportError:
        pass
    # warm-up: imports, dialect generation, caches (not timed)
    for fn in cands.values():
        fn(logs[0])
    results = {}
    for path in logs:
        times: dict[str, list[float]] = {k: [] for k in cands}
        counts: dict[str, int] = {}
        names = list(cands)
        for r in range(rounds):
            order = names[r % len(names):] + names[:r % len(names)]
            for k in order:
                t = time.perf_counter()
                counts[k] = cands[k](path)
                times[k].append(time.perf_counter() - t)
        records = counts["swarmguard_report"]
        row = {"records": records, "bytes": path.stat().st_size, "counted": counts}
        for k, ts in times.items():
            rates = [records / t for t in ts]
            row[k] = {"records_s": round(statistics.median(rates)), "min": round(min(rates)), "max": round(max(rates))}
            if k != "pymavlink":
                row[k]["ratio_vs_pymavlink"] = round(statistics.median(p / t for p, t in zip(times["pymavlink"], ts)), 3)
        # the report's files (PNG + markdown + JSON): a fixed cost per report, once
        from bridge.replay import forensic_report
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            forensic_report([path], d)
            row["report_files_s"] = round(time.perf_counter() - t - statistics.median(times["swarmguard_report"]), 3)
        results[path.name] = row
        print(f"{path.name}: {records} records; " + ", ".join(f"{k} {row[k]['records_s']}/s" + (f" ({row[k]['ratio_vs_pymavlink']}x)" if "ratio_vs_pymavlink" in row[k] else "")
                                                               for k in cands), file=sys.stderr)
    print(json.dumps({"bench": "replay", "quick": args.quick, "rounds": rounds, "unit": "records/s read + decoded (median over rounds)",
                      "baseline": "pymavlink mavutil.mavlink_connection(path).recv_msg() loop",
                      "candidates": list(cands), "files": results}))


if __name__ == "__main__":
    main()
