"""The default test suite's cost: its CPU log summarised, or the suite run end to end (beside CPU hogs).

Wall time on a shared machine says little about an idle one; CPU time does. From a CPU log
(``SWARMGUARD_TEST_CPU_LOG=FILE python -m pytest``; one line per test, from every xdist worker) this
prints the total CPU seconds (self + children) and the summed per-test wall, the costliest files and
tests, and ends with one JSON line.

``--run`` runs the README's test command (``python -m pytest``, the default suite on every core) itself
and measures it end to end: its wall time against the 5-minute target (issue 15), its exit status,
and the CPU log. ``--hogs K`` starts K busy-looping processes (nice 0, one Python loop each) beside it
for the whole run -- the loaded machine the suite must stay green on; they stop with the suite (and
after ``--max-s`` at the latest). ``--quick`` runs only tests/test_cli.py (the mechanism, in seconds).

    SWARMGUARD_TEST_CPU_LOG=/tmp/cpu.jsonl python -m pytest && python bench/suite_cost.py /tmp/cpu.jsonl
    python bench/suite_cost.py --run                 # the suite on an idle machine: wall vs 300 s
    python bench/suite_cost.py --run --hogs 2        # beside two CPU hogs
    python bench/suite_cost.py --run --durations-out tests/durations.json  # and refresh the suite's test order

``--durations-out FILE`` writes each test's wall seconds (those of at least 1 s) from the log: the file
tests/conftest.py orders the suite by (longest first, so that xdist's workers take the long tests at
the start and none of them starts last).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 300.0
"""Issue 15: the default suite in at most 5 minutes on an idle 2-core machine."""
HOG = "import time\nt = time.monotonic() + float(__import__('sys').argv[1])\nwhile time.monotonic() < t:\n    pass\n"


def summarise(log: str, top: int) -> dict:
    rows = [json.loads(line) for line in open(log) if line.strip()]
    wall = sum(r["wall_s"] for r in rows)
    cpu = sum(r["cpu_s"] + r["children_cpu_s"] for r in rows)
    by_file: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0, 0])
    for r in rows:
        f = by_file[r["test"].split("::")[0]]
        f[0] += r["wall_s"]
        f[1] += r["cpu_s"] + r["children_cpu_s"]
        f[2] += 1
    print(f"{len(rows)} tests: summed wall {wall:.0f} s, CPU {cpu:.0f} s (self + children)")
    print(f"{'file':58s} {'tests':>5s} {'wall s':>8s} {'CPU s':>8s}")
    for name, (w, c, n) in sorted(by_file.items(), key=lambda kv: -kv[1][1])[:top]:
        print(f"{name:58s} {n:5d} {w:8.1f} {c:8.1f}")
    print("costliest tests (CPU s):")
    for r in sorted(rows, key=lambda r: -(r["cpu_s"] + r["children_cpu_s"]))[:top]:
        print(f"  {r['cpu_s'] + r['children_cpu_s']:7.1f}  {r['test']}")
    return {"tests": len(rows), "tests_wall_sum_s": {"value": round(wall, 1), "unit": "s"},
            "cpu_s": {"value": round(cpu, 1), "unit": "s", "baseline": "tests_wall_sum_s", "ratio": round(cpu / wall, 3) if wall else None}}


DURATIONS_MIN_S = 1.0


def write_durations(log: str, path: str) -> int:
    """``{test id: wall s}`` of the log's tests of at least :data:`DURATIONS_MIN_S` -> ``path`` (JSON, sorted by id);
    returns how many."""
    rows = [json.loads(line) for line in open(log) if line.strip()]
    est = {r["test"]: round(r["wall_s"], 1) for r in rows if r["wall_s"] >= DURATIONS_MIN_S}
    Path(path).write_text(json.dumps(dict(sorted(est.items())), indent=0) + "\n")
    return len(est)


def run_suite(hogs: int, quick: bool, max_s: float, durations_out: str | None = None) -> dict:
    log = tempfile.NamedTemporaryFile(prefix="suite-cpu-", suffix=".jsonl", delete=False).name
    env = dict(os.environ, SWARMGUARD_TEST_CPU_LOG=log)
    procs = [subprocess.Popen([sys.executable, "-c", HOG, str(max_s)]) for _ in range(hogs)]
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *(["tests/test_cli.py"] if quick else [])]
    load0 = os.getloadavg()[0]
    t0 = time.monotonic()
    try:
        rc = subprocess.run(cmd, cwd=ROOT, env=env, timeout=max_s).returncode
    except subprocess.TimeoutExpired:
        rc = 124
    except KeyboardInterrupt:
        rc = 130
    wall = time.monotonic() - t0
    for p in procs:
        p.kill()
        p.wait(10)
    print(f"suite: rc {rc}, wall {wall:.0f} s beside {hogs} CPU hog(s) (load average {load0:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end; {os.cpu_count()} CPUs)")
    out = {"command": " ".join(["python", *cmd[1:]]), "hogs": hogs, "cpus": os.cpu_count(), "rc": rc, "quick": quick,
           "suite_wall_s": {"value": round(wall, 1), "unit": "s", "baseline": TARGET_S,
                            "baseline_name": "issue 15's target: 5 min on an idle 2-core machine", "ratio": round(TARGET_S / wall, 3)}}
    if os.path.getsize(log):
        out.update(summarise(log, 10))
        if durations_out and rc == 0 and not quick:
            print(f"suite: {write_durations(log, durations_out)} test durations -> {durations_out}")
    os.unlink(log)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", help="a CPU log to summarise (without --run)")
    ap.add_argument("--run", action="store_true", help="run the default suite and measure it end to end")
    ap.add_argument("--hogs", type=int, default=0, help="--run: busy-looping processes beside the suite")
    ap.add_argument("--max-s", type=float, default=3600.0, help="--run: stop the suite (and the hogs) after this long")
    ap.add_argument("--quick", action="store_true", help="--run: only tests/test_cli.py; a log: nothing to shorten")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--durations-out", default=None, metavar="FILE",
                    help="also write the tests' wall s (>= 1 s) to FILE (tests/durations.json orders the suite)")
    a = ap.parse_args()
    if a.run == (a.log is not None):
        ap.error("give a CPU log, or --run")
    if a.hogs < 0 or a.max_s <= 0:
        ap.error("--hogs must be >= 0 and --max-s > 0")
    if a.run:
        res = run_suite(a.hogs, a.quick, a.max_s, a.durations_out)
    else:
        res = summarise(a.log, a.top)
        if a.durations_out:
            print(f"{write_durations(a.log, a.durations_out)} test durations -> {a.durations_out}")
    print(json.dumps({"bench": "suite_cost", **res}))
    if a.run and res["rc"] != 0:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
