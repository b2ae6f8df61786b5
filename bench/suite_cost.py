"""The default test suite's cost from a CPU log (``SWARMGUARD_TEST_CPU_LOG=FILE python -m pytest``).

Wall time on a shared machine says little about an idle one; CPU time does. This prints the total
wall and CPU seconds, the CPU-bound estimate of the idle 2-core time (CPU / 2 with perfect overlap,
CPU / 1 serial), the costliest files and tests, and ends with one JSON line.

    SWARMGUARD_TEST_CPU_LOG=/tmp/cpu.jsonl python -m pytest && python bench/suite_cost.py /tmp/cpu.jsonl
    python bench/suite_cost.py --quick /tmp/cpu.jsonl   # the same (the log is the measurement)
"""

from __future__ import annotations

import argparse
import collections
import json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--quick", action="store_true", help="accepted for the bench convention (nothing to shorten)")
    ap.add_argument("--top", type=int, default=15)
    a = ap.parse_args()
    rows = [json.loads(line) for line in open(a.log) if line.strip()]
    wall = sum(r["wall_s"] for r in rows)
    cpu = sum(r["cpu_s"] + r["children_cpu_s"] for r in rows)
    by_file: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0, 0])
    for r in rows:
        f = by_file[r["test"].split("::")[0]]
        f[0] += r["wall_s"]
        f[1] += r["cpu_s"] + r["children_cpu_s"]
        f[2] += 1
    print(f"{len(rows)} tests: wall {wall:.0f} s, CPU {cpu:.0f} s (self + children)")
    print(f"{'file':58s} {'tests':>5s} {'wall s':>8s} {'CPU s':>8s}")
    for name, (w, c, n) in sorted(by_file.items(), key=lambda kv: -kv[1][1])[: a.top]:
        print(f"{name:58s} {n:5d} {w:8.1f} {c:8.1f}")
    print("costliest tests (CPU s):")
    for r in sorted(rows, key=lambda r: -(r["cpu_s"] + r["children_cpu_s"]))[: a.top]:
        print(f"  {r['cpu_s'] + r['children_cpu_s']:7.1f}  {r['test']}")
    print(json.dumps({"bench": "suite_cost", "tests": len(rows), "wall_s": {"value": round(wall, 1), "unit": "s"},
                      "cpu_s": {"value": round(cpu, 1), "unit": "s", "baseline": "wall_s", "ratio": round(cpu / wall, 3) if wall else None}}))


if __name__ == "__main__":
    main()
