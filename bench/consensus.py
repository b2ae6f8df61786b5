"""Benchmark: batched exact geometric median vs hdmedians in a loop, accuracy vs scipy; defense step cost.

Workload (issue 3): N reporters in {3, 5, 9, 17, 33}, 40 % liars (round(0.4 N)) whose
reports carry a bias N(500, 1000) per coordinate, honest reports = truth + N(0, 1),
truth ~ U(-1, 1)^d, d in {2, 4}, E = 2N entities, B batches -> M = B*E medians per setting.

Timing method (per setting; the machine is shared, so only same-moment ratios count):
- the baseline's sample: ``--hd-samples`` problems (default 4000, or all M if fewer)
  drawn uniformly without replacement from the M problems, so its mix of easy
  (data-point) and hard medians is the workload's;
- ``--rounds`` interleaved rounds (default 5, ``--quick`` 3); round r times, back to back,
  (a) ours, ``agents.consensus.geometric_median``, on all M problems at once in float32
  (the call repeated k times, k fixed per setting from a warm-up so a round's timing
  window is >= ~0.15 s like the baseline's) and (b) ``hdmedians.geomedian`` (Cython
  Weiszfeld, eps 1e-8) in a Python loop over the sample. Round r's ratio is
  (ours medians/s) / (hdmedians medians/s) of that round; the setting reports the
  median, min and max of the per-round ratios and the median per-round rate of each;
- float64 (ours only) is timed once per round after the pair, against the same round's
  hdmedians rate;
- accuracy: max over the first ``--ref-samples`` problems of the sample of
  ``||y - y*|| / max(||y*||, s)`` where y* is
  :func:`agents.consensus.reference.scipy_geometric_median` of the same (dtype-rounded)
  input and s the median distance of the points to y* (the honest spread); outputs of
  every timed call are checked for NaN/inf.
Then the cost of one env step of every defense (``make_defense``) at B in {32, 1024},
N in {3, 9}, E = 2N, d = 2, against the simulator's ``MeanFusion`` measured alongside.

Prints tables and ends with exactly one JSON line (headline: N = 9, d = 2). ``--quick``
runs B=256, 3 rounds, fewer reference samples (< ~60 s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents.consensus import make_defense  # noqa: E402
from agents.consensus.geomedian import geometric_median  # noqa: E402
from agents.consensus.reference import scipy_geometric_median  # noqa: E402


def workload(B: int, N: int, d: int, rng: np.random.Generator) -> np.ndarray:
    """``(B, E=2N, N, d)`` float64 reports of the issue's workload."""
    E = 2 * N
    truth = rng.uniform(-1.0, 1.0, (B, E, 1, d))
    X = truth + rng.normal(0.0, 1.0, (B, E, N, d))
    n_liars = int(round(0.4 * N))
    X[:, :, :n_liars] += rng.normal(500.0, 1000.0, (B, E, n_liars, d))
    return X


def rel_err(y: np.ndarray, ref: np.ndarray, X: np.ndarray) -> np.ndarray:
    spread = np.median(np.linalg.norm(X - ref[:, None, :], axis=-1), axis=-1)
    return np.linalg.norm(y - ref, axis=-1) / np.maximum(np.linalg.norm(ref, axis=-1), spread)


def _time_calls(X: torch.Tensor, k: int) -> tuple[float, torch.Tensor]:
    """Seconds per call of ``geometric_median(X)`` over ``k`` back-to-back calls."""
    t = time.perf_counter()
    for _ in range(k):
        y = geometric_median(X)
    return (time.perf_counter() - t) / k, y


def time_hdmedians(Xf: np.ndarray) -> tuple[float, np.ndarray]:
    """Seconds for ``hdmedians.geomedian`` on every problem of ``Xf (S, n, d)`` in a loop."""
    import hdmedians

    Xt = np.ascontiguousarray(Xf.transpose(0, 2, 1))  # hdmedians wants (d, n)
    out = np.empty((len(Xt), Xt.shape[1]))
    t = time.perf_counter()
    for i, x in enumerate(Xt):
        out[i] = np.asarray(hdmedians.geomedian(x)).reshape(-1)
    return time.perf_counter() - t, out


#: a round's timing window for ours (the call is repeated to fill it), seconds
WINDOW_S = 0.15


def bench_median(args, rng, progress) -> list[dict]:
    rows = []
    settings = [(N, d) for N in args.n for d in args.d]
    task = progress.add_task("geometric median", total=len(settings) * args.rounds)
    for N, d in settings:
        X = workload(args.batches, N, d, rng).reshape(-1, N, d)
        M = X.shape[0]
        hs = min(args.hd_samples, M)
        sample = np.sort(rng.choice(M, size=hs, replace=False))
        Xs = X[sample]
        row: dict = {"n": N, "d": d, "problems": M, "hd_sample": hs, "rounds": args.rounds}
        X32, X64 = torch.tensor(X, dtype=torch.float32), torch.tensor(X, dtype=torch.float64)
        k = {}
        for name, Xt in (("f32", X32), ("f64", X64)):
            geometric_median(Xt[:64])  # warm-up
            el, _ = _time_calls(Xt, 1)
            k[name] = max(1, min(50, int(np.ceil(WINDOW_S / max(el, 1e-6)))))
        r32, r64, rhd, nonfinite = [], [], [], {"f32": 0, "f64": 0}
        for _ in range(args.rounds):
            el, y32 = _time_calls(X32, k["f32"])
            r32.append(M / el)
            el, yh = time_hdmedians(Xs)
            rhd.append(hs / el)
            el, y64 = _time_calls(X64, k["f64"])
            r64.append(M / el)
            nonfinite["f32"] = max(nonfinite["f32"], int((~torch.isfinite(y32)).any(-1).sum()))
            nonfinite["f64"] = max(nonfinite["f64"], int((~torch.isfinite(y64)).any(-1).sum()))
            progress.advance(task)
        r32, r64, rhd = np.array(r32), np.array(r64), np.array(rhd)
        ratio32, ratio64 = r32 / rhd, r64 / rhd
        kref = min(args.ref_samples, hs)
        for name, Xt, y in (("f32", X32, y32), ("f64", X64, y64)):
            Xr = Xt[torch.as_tensor(sample[:kref])].double().numpy()
            ref = np.stack([scipy_geometric_median(x) for x in Xr])
            err = rel_err(y.double().numpy()[sample[:kref]], ref, Xr)
            row[f"ours_{name}_medians_per_s"] = float(np.median(r32 if name == "f32" else r64))
            row[f"ours_{name}_max_rel_err"] = float(err.max())
            row[f"ours_{name}_nonfinite"] = nonfinite[name]
            if name == "f64":
                ref64 = ref
        row["hdmedians_medians_per_s"] = float(np.median(rhd))
        row["hdmedians_max_rel_err"] = float(rel_err(yh[:kref], ref64, X[sample[:kref]]).max())
        for name, ratio in (("f32", ratio32), ("f64", ratio64)):
            row[f"ratio_{name}_vs_hdmedians"] = float(np.median(ratio))
            row[f"ratio_{name}_vs_hdmedians_min"] = float(ratio.min())
            row[f"ratio_{name}_vs_hdmedians_max"] = float(ratio.max())
        row["calls_per_round_f32"] = k["f32"]
        rows.append(row)
    return rows


DEFENSE_NAMES = ("mean", "geomed", "geomed_su", "geomed_su_excl", "coord_median", "trimmed_mean", "krum", "multikrum", "wmsr")


def bench_defenses(args, progress) -> list[dict]:
    from sim.attacks import BiasAttack, apply_attack
    from sim.comm import MeanFusion

    rows = []
    combos = [(B, N) for B in args.defense_b for N in args.defense_n]
    task = progress.add_task("defenses", total=len(combos) * (len(DEFENSE_NAMES) + 1))
    for B, N in combos:
        g = torch.Generator().manual_seed(B * 100 + N)
        E, d = 2 * N, 2
        truth = torch.rand(B, 1, E, d, generator=g) * 2 - 1
        own = truth + 0.01 * torch.randn(B, N, E, d, generator=g)
        mal = torch.zeros(B, N, dtype=torch.bool)
        mal[:, : int(round(0.4 * N))] = True
        rep = apply_attack(own, mal, BiasAttack(mu=500.0, sigma=1000.0), g)

        def step_ms(fn) -> float:
            fn(own, rep, None)
            ts = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                fn(own, rep, None)
                ts.append(time.perf_counter() - t)
            return 1e3 * float(np.median(ts))

        base = step_ms(MeanFusion())
        progress.advance(task)
        for name in DEFENSE_NAMES:
            kw = {"sensor_noise": 0.01} if name == "geomed_su_excl" else {}
            ms = step_ms(make_defense(name, **kw))
            rows.append({"defense": name, "B": B, "N": N, "E": E, "step_ms": ms, "meanfusion_step_ms": base, "ratio_vs_meanfusion": ms / base})
            progress.advance(task)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="B=256, 3 rounds, fewer reference samples and repeats (< ~60 s)")
    p.add_argument("--batches", type=int, default=1024, help="B (medians per setting = B * 2N)")
    p.add_argument("--n", type=int, nargs="+", default=[3, 5, 9, 17, 33])
    p.add_argument("--d", type=int, nargs="+", default=[2, 4])
    p.add_argument("--rounds", type=int, default=5, help="interleaved ours/hdmedians timing rounds per setting")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per defense step figure")
    p.add_argument("--ref-samples", type=int, default=400)
    p.add_argument("--hd-samples", type=int, default=4000)
    p.add_argument("--defense-b", type=int, nargs="+", default=[32, 1024])
    p.add_argument("--defense-n", type=int, nargs="+", default=[3, 9])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.quick:
        args.batches, args.rounds, args.repeats, args.ref_samples = 256, 3, 3, 100
    if args.rounds < 1 or args.hd_samples < 1 or args.ref_samples < 1 or args.batches < 1:
        p.error("--batches, --rounds, --hd-samples and --ref-samples must be >= 1")
    torch.set_num_threads(1)
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    console = Console(stderr=True, width=None if sys.stderr.isatty() else 170)
    rng = np.random.default_rng(args.seed)
    with Progress(console=console, transient=True) as progress:
        med = bench_median(args, rng, progress)
        dfs = bench_defenses(args, progress)
    t = Table(title=f"geometric median, B={args.batches}, E=2N, 40 % liars N(500, 1000), 1 torch thread; "
              f"medians of {args.rounds} interleaved rounds")
    for col in ("N", "d", "medians", "hd sample", "ours f32 /s", "ours f64 /s", "hdmedians /s", "f32 / hd (min-max)", "err f32", "err f64", "err hd"):
        t.add_column(col, justify="right")
    for r in med:
        t.add_row(
            str(r["n"]), str(r["d"]), str(r["problems"]), str(r["hd_sample"]),
            f"{r['ours_f32_medians_per_s']:,.0f}", f"{r['ours_f64_medians_per_s']:,.0f}", f"{r['hdmedians_medians_per_s']:,.0f}",
            f"{r['ratio_f32_vs_hdmedians']:.1f}x ({r['ratio_f32_vs_hdmedians_min']:.1f}-{r['ratio_f32_vs_hdmedians_max']:.1f})", f"{r['ours_f32_max_rel_err']:.1e}", f"{r['ours_f64_max_rel_err']:.1e}",
            f"{r['hdmedians_max_rel_err']:.1e}",
        )
    console.print(t)
    t2 = Table(title="one env step of each defense (ms), d=2, E=2N, vs sim.comm.MeanFusion")
    for col in ("defense", "B", "N", "ms", "MeanFusion ms", "ratio"):
        t2.add_column(col, justify="right")
    for r in dfs:
        t2.add_row(r["defense"], str(r["B"]), str(r["N"]), f"{r['step_ms']:.2f}", f"{r['meanfusion_step_ms']:.3f}", f"{r['ratio_vs_meanfusion']:.0f}x")
    console.print(t2)
    head = next((r for r in med if r["n"] == 9 and r["d"] == 2), med[0])
    out = {
        "bench": "consensus",
        "quick": bool(args.quick),
        "torch_threads": 1,
        "headline": {
            "setting": f"N={head['n']}, d={head['d']}, B*E={head['problems']}, hdmedians sample {head['hd_sample']}",
            "baseline": "hdmedians.geomedian (Cython Weiszfeld, eps 1e-8) in a Python loop",
            "method": f"median of {args.rounds} interleaved rounds (ours on all B*E, then hdmedians on a uniform sample)",
            "ours_f32_medians_per_s": round(head["ours_f32_medians_per_s"]),
            "hdmedians_medians_per_s": round(head["hdmedians_medians_per_s"]),
            "ratio_f32_vs_hdmedians": round(head["ratio_f32_vs_hdmedians"], 2),
            "ratio_f32_vs_hdmedians_min": round(head["ratio_f32_vs_hdmedians_min"], 2),
            "ratio_f32_vs_hdmedians_max": round(head["ratio_f32_vs_hdmedians_max"], 2),
            "max_rel_err_f32": head["ours_f32_max_rel_err"],
            "max_rel_err_f64": head["ours_f64_max_rel_err"],
        },
        "max_rel_err_all_settings": max(max(r["ours_f32_max_rel_err"], r["ours_f64_max_rel_err"]) for r in med),
        "nonfinite_all_settings": sum(r["ours_f32_nonfinite"] + r["ours_f64_nonfinite"] for r in med),
        "median": [{k: (round(v, 3) if isinstance(v, float) and "err" not in k else v) for k, v in r.items()} for r in med],
        "defense_step": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in dfs],
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
