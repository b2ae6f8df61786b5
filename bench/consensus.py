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

Compiled kernels (agents.consensus.kernels, numba):
- gateway cycles: R reporters x E entities x d=3 in {9x18, 32x64, 100x200} (E = 2R: R
  vehicles + R landmarks), truth moving U(-100, 100) m + 5 m/s, honest claims +- N(0, 0.2 m),
  40 % liars with the simulator's attacks (bias N(500, 1000), replacement U(-100, 100),
  colluding 5 m, ALIE, on-off bias 3/5), 5 % of claims lost (NaN). One cycle = median of
  every entity + residual (Lemma 1) update and suspects + state update per receiver + the
  plain-mean baseline. Ours: ``kernels.fuse_cycle`` (one compiled call, warm-started from
  the previous cycle's medians). Baseline: the same cycle from the library's torch
  functions as the gateway composes them today (``geometric_median`` with the kernel
  dispatch off, ``ResidualScorer``, ``state_update``, ``make_defense("mean")``). ``--rounds``
  interleaved rounds of ``--cycles`` cycles each (baseline then ours, same inputs, fresh
  state); per-cycle times: median and p99 over all rounds, the ratio per round (median,
  min, max); the largest median / fused difference between the two;
- dispatch crossover: ``geometric_median`` with the kernel forced vs the torch solvers,
  interleaved rounds, M problems of the issue-3 workload per (N, d, dtype); the smallest
  M where torch is faster;
- alternatives at the gateway size (9 x 18 x 3): torch ops per solver call x the measured
  cost of a numpy op on arrays that size (a lower bound for a numpy-vectorised port of
  the batched solver); the floor of one ``torch.compile`` d call (one Newton step's
  change of F) if inductor works here;
- the kernels' first-call time in this process (compile, or load from numba's cache).

Prints tables and ends with exactly one JSON line (headlines: N = 9, d = 2 vs hdmedians;
the gateway cycle at 9 x 18 x 3 under the bias attack). ``--quick`` runs B=256, 3 rounds,
fewer reference samples, cycles and crossover settings (~2 min here when loaded).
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

import agents.consensus.geomedian as gm  # noqa: E402
from agents.consensus import ResidualConfig, ResidualScorer, make_defense, state_update  # noqa: E402
from agents.consensus import kernels  # noqa: E402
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


# ----------------------------------------------------------------------------- compiled kernels

GATEWAY_SIZES = ((9, 18), (32, 64), (100, 200))
GATEWAY_ATTACKS = ("bias", "replacement", "colluding", "alie", "on_off")


def _attack(name: str):
    from sim.attacks import BiasAttack, CollusionAttack, OnOffAttack, ReplacementAttack, StealthyAttack

    return {
        "bias": BiasAttack(),
        "replacement": ReplacementAttack(low=-100.0, high=100.0),
        "colluding": CollusionAttack(magnitude=5.0),
        "alie": StealthyAttack(),
        "on_off": OnOffAttack(BiasAttack(), on_steps=3, off_steps=5),
    }[name]


def gateway_cycles(R: int, E: int, T: int, attack: str, seed: int) -> list[np.ndarray]:
    """T cycles of (R, E, 3) float64 claims (m, swarm frame), NaN = lost (see module doc)."""
    from sim.attacks import apply_attack

    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    pos = torch.rand(1, 1, E, 3, generator=g, dtype=torch.float64) * 200 - 100
    vel = 5.0 * torch.randn(1, 1, E, 3, generator=g, dtype=torch.float64)
    mal = torch.zeros(1, R, dtype=torch.bool)
    mal[:, : int(round(0.4 * R))] = True
    out = []
    for t in range(T):
        truth = pos + vel * (0.02 * t)
        rep = truth + 0.2 * torch.randn(1, R, E, 3, generator=g, dtype=torch.float64)
        rep = apply_attack(rep, mal, _attack(attack), g, t=t)[0].numpy().copy()
        rep[rng.random((R, E)) < 0.05] = np.nan
        out.append(rep)
    return out


GATEWAY_CFG = ResidualConfig(sensor_noise=0.0, r_min=0.5)  # the gateway's defaults
GATEWAY_BETA = 1.0


def torch_cycle(rep_np: np.ndarray, scorer: ResidualScorer, mean_defense):
    """One cycle from the library's torch functions, composed as the gateway does (kernel
    dispatch off: the torch solvers). -> (median (E, 3), fused (R, E, 3))."""
    rep = torch.as_tensor(rep_np)
    R, E, d = rep.shape
    valid = torch.isfinite(rep).all(-1)
    mask = valid.any(-1)
    clean = torch.where(valid[..., None], rep, torch.zeros((), dtype=rep.dtype))
    ref = torch.full((E, d), float("nan"), dtype=rep.dtype)
    has = valid.any(0)
    if bool(has.any()):
        idx = torch.nonzero(has).squeeze(-1)
        ref[idx] = geometric_median(clean.transpose(0, 1)[idx], mask=valid.transpose(0, 1)[idx])
    ref_c = torch.where(has[:, None], ref, torch.zeros_like(ref))
    scorer.update(clean[None], ref_c[None], (valid & has[None])[None])
    scorer.suspects()
    own = torch.where(valid[..., None], rep, ref[None].expand_as(rep))
    n = valid.sum(0).to(own.dtype)[None, None, :, None]
    fused = torch.where(has[None, :, None], state_update(own[None], ref[None, None], GATEWAY_BETA, n)[0], own)
    mean_defense(own[None], rep[None], mask[None])
    return ref.numpy(), fused.numpy()


def bench_gateway(args, progress) -> list[dict]:
    rows = []
    combos = [(R, E, a) for R, E in args.gateway_sizes for a in args.gateway_attacks]
    task = progress.add_task("gateway cycles", total=len(combos) * args.rounds)
    for R, E, attack in combos:
        cyc = gateway_cycles(R, E, args.cycles, attack, seed=R * 1000 + E)
        # warm-up both (and compile, if that has not happened yet)
        kernels.fuse_cycle(cyc[0], state=kernels.ResidualState.zeros(R, E, 3), cfg=GATEWAY_CFG, beta=GATEWAY_BETA)
        gm.KERNEL_DISPATCH = False
        torch_cycle(cyc[0], ResidualScorer(GATEWAY_CFG), make_defense("mean"))
        gm.KERNEL_DISPATCH = True
        t_ours, t_torch, ratios, med_diff, fused_diff, iters = [], [], [], 0.0, 0.0, []
        cpu_ours, cpu_torch = [], []
        for _ in range(args.rounds):
            gm.KERNEL_DISPATCH = False
            sc, mean_def, tt, ref = ResidualScorer(GATEWAY_CFG), make_defense("mean"), [], []
            for c in cyc:
                t, tc = time.perf_counter(), time.process_time()
                ref.append(torch_cycle(c, sc, mean_def))
                tt.append(time.perf_counter() - t)
                cpu_torch.append(time.process_time() - tc)
            gm.KERNEL_DISPATCH = True
            st, prev, to = kernels.ResidualState.zeros(R, E, 3), None, []
            for c, (rm, rf) in zip(cyc, ref):
                t, tc = time.perf_counter(), time.process_time()
                out = kernels.fuse_cycle(c, state=st, cfg=GATEWAY_CFG, beta=GATEWAY_BETA, init=prev)
                to.append(time.perf_counter() - t)
                cpu_ours.append(time.process_time() - tc)
                prev = out.median
                med_diff = max(med_diff, float(np.nanmax(np.abs(out.median - rm))))
                fused_diff = max(fused_diff, float(np.nanmax(np.abs(out.fused - rf))))
                iters.append(float(out.iterations.mean()))
            t_ours += to
            t_torch += tt
            ratios.append(float(np.median(tt) / np.median(to)))
            progress.advance(task)
        ours_ms, torch_ms = 1e3 * float(np.median(t_ours)), 1e3 * float(np.median(t_torch))
        rows.append({
            "R": R, "E": E, "d": 3, "attack": attack, "cycles": args.cycles, "rounds": args.rounds,
            "ours_cycle_ms": ours_ms, "ours_cycle_p99_ms": 1e3 * float(np.percentile(t_ours, 99)),
            "torch_cycle_ms": torch_ms, "torch_cycle_p99_ms": 1e3 * float(np.percentile(t_torch, 99)),
            "ours_cycle_cpu_ms": 1e3 * float(np.median(cpu_ours)), "torch_cycle_cpu_ms": 1e3 * float(np.median(cpu_torch)),
            "ratio_vs_torch": float(np.median(ratios)), "ratio_vs_torch_min": min(ratios), "ratio_vs_torch_max": max(ratios),
            "ours_medians_per_s": E / (ours_ms / 1e3), "torch_medians_per_s": E / (torch_ms / 1e3),
            "max_abs_median_diff_m": med_diff, "max_abs_fused_diff_m": fused_diff,
            "mean_iterations": float(np.mean(iters)),
        })
    return rows


CROSSOVER_SETTINGS = ((3, 2), (9, 2), (9, 3), (17, 2), (33, 3), (100, 3))
CROSSOVER_M = (16, 64, 256, 1024, 4096, 16384)


def bench_crossover(args, rng, progress) -> list[dict]:
    """kernel-forced vs torch ``geometric_median`` per (N, d, dtype) and M (see module doc)."""
    rows = []
    settings = [(N, d, dt) for N, d in args.crossover_settings for dt in ("f32", "f64")]
    task = progress.add_task("dispatch crossover", total=len(settings))
    old = gm.KERNEL_MAX_WORK, gm.KERNEL_MAX_PROBLEMS_F32
    for N, d, dt in settings:
        tdt = torch.float32 if dt == "f32" else torch.float64
        row = {"n": N, "d": d, "dtype": dt, "M": [], "kernel_us_per_median": [], "torch_us_per_median": [],
               "kernel_over_torch": []}
        for M in args.crossover_m:
            if M * N > args.crossover_max_work:
                continue
            B = -(-M // (2 * N))
            X = torch.tensor(workload(B, N, d, rng).reshape(-1, N, d)[:M], dtype=tdt)
            ks, ts = [], []
            for disp, acc in ((True, ks), (False, ts)):
                gm.KERNEL_DISPATCH, gm.KERNEL_MAX_WORK, gm.KERNEL_MAX_PROBLEMS_F32 = disp, 1 << 62, 1 << 62
                geometric_median(X)
            el = time.perf_counter()
            geometric_median(X)
            reps = max(1, min(200, int(0.02 / max(time.perf_counter() - el, 1e-6))))
            for _ in range(args.rounds):
                for disp, acc in ((True, ks), (False, ts)):
                    gm.KERNEL_DISPATCH = disp
                    t = time.perf_counter()
                    for _ in range(reps):
                        geometric_median(X)
                    acc.append((time.perf_counter() - t) / reps)
            k, t_ = float(np.median(ks)), float(np.median(ts))
            row["M"].append(M)
            row["kernel_us_per_median"].append(1e6 * k / M)
            row["torch_us_per_median"].append(1e6 * t_ / M)
            row["kernel_over_torch"].append(k / t_)
        slower = [m for m, r in zip(row["M"], row["kernel_over_torch"]) if r > 1.0]
        row["crossover_M"] = slower[0] if slower else None
        rows.append(row)
        progress.advance(task)
    gm.KERNEL_DISPATCH = True
    gm.KERNEL_MAX_WORK, gm.KERNEL_MAX_PROBLEMS_F32 = old
    return rows


def bench_alternatives(args) -> dict:
    """Bounds for the alternatives to numba at 9 x 18 x 3 (see module doc)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    X = torch.tensor(gateway_cycles(9, 18, 1, "bias", seed=1)[0])
    valid = torch.isfinite(X).all(-1)
    P = torch.where(valid[..., None], X, 0.0).transpose(0, 1).contiguous()
    V = valid.T.contiguous()

    class Count(TorchDispatchMode):
        n = 0

        def __torch_dispatch__(self, func, types, a=(), kw=None):
            Count.n += 1
            return func(*a, **(kw or {}))

    gm.KERNEL_DISPATCH = False
    with Count():
        geometric_median(P, mask=V)
    ops = Count.n
    t = time.perf_counter()
    for _ in range(20):
        geometric_median(P, mask=V)
    torch_ms = 1e3 * (time.perf_counter() - t) / 20
    gm.KERNEL_DISPATCH = True
    # numpy: the same mix of small ops on (9, 18) planes (elementwise, reduction over reporters, where)
    a, b = np.random.default_rng(0).normal(size=(2, 9, 18))
    m = a > 0
    def np_ops():
        c = a * b
        c = c + a
        c = np.sqrt(np.abs(c))
        s = c.sum(0)
        w = np.where(m, c, 0.0)
        return s, w
    reps = 2000
    t = time.perf_counter()
    for _ in range(reps):
        np_ops()
    np_us = 1e6 * (time.perf_counter() - t) / (reps * 6)
    out = {
        "torch_ops_per_median_call_9x18x3": ops,
        "torch_median_call_ms": torch_ms,
        "numpy_us_per_op_9x18": np_us,
        "numpy_port_lower_bound_ms": ops * np_us / 1e3,
    }
    # torch.compile floor: one compiled graph (the change of F of a step) on the same planes
    try:
        from agents.consensus.geomedian import _delta_f

        Dt = P.permute(2, 1, 0).contiguous()  # (3, 9, 18)
        w = V.T.to(torch.float64).contiguous()
        dist = torch.linalg.vector_norm(Dt, dim=0)
        p = torch.zeros(3, 18, dtype=torch.float64) + 0.01
        f = torch.compile(lambda w, D, dist, p: _delta_f(w, D, dist, p)[0], dynamic=False)
        t = time.perf_counter()
        f(w, Dt, dist, p)
        out["torch_compile_first_call_s"] = time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(200):
            f(w, Dt, dist, p)
        out["torch_compile_call_us"] = 1e6 * (time.perf_counter() - t) / 200
    except Exception as e:  # inductor needs a C++ toolchain; report why it is not measured
        out["torch_compile_error"] = f"{type(e).__name__}: {str(e)[:200]}"
    return out


def kernel_first_call() -> dict:
    """Seconds of the kernels' first call in this process: compile, or load numba's cache."""
    t = time.perf_counter()
    c = time.process_time()
    kernels.compile_kernels()
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    hits = sum(sum(f.stats.cache_hits.values()) for f in (getattr(kernels, n) for n in kernels._ENTRY_POINTS))
    misses = sum(sum(f.stats.cache_misses.values()) for f in (getattr(kernels, n) for n in kernels._ENTRY_POINTS))
    return {"kernels_first_call_s": wall, "kernels_first_call_cpu_s": cpu, "numba_cache_hits": hits,
            "numba_cache_misses": misses}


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
    p.add_argument("--cycles", type=int, default=30, help="gateway cycles per timing round")
    p.add_argument("--sections", nargs="+", default=["median", "defenses", "gateway", "crossover", "alternatives"],
                   choices=["median", "defenses", "gateway", "crossover", "alternatives"])
    args = p.parse_args(argv)
    args.gateway_sizes, args.gateway_attacks = GATEWAY_SIZES, GATEWAY_ATTACKS
    args.crossover_settings, args.crossover_m, args.crossover_max_work = CROSSOVER_SETTINGS, CROSSOVER_M, 1 << 21
    if args.quick:
        args.batches, args.rounds, args.repeats, args.ref_samples = 256, 3, 3, 100
        args.cycles = 10
        args.gateway_attacks = ("bias", "alie")
        args.crossover_settings, args.crossover_m, args.crossover_max_work = ((9, 2), (9, 3), (33, 3)), (64, 1024, 16384), 1 << 19
    if args.rounds < 1 or args.hd_samples < 1 or args.ref_samples < 1 or args.batches < 1:
        p.error("--batches, --rounds, --hd-samples and --ref-samples must be >= 1")
    torch.set_num_threads(1)
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    console = Console(stderr=True, width=None if sys.stderr.isatty() else 170)
    rng = np.random.default_rng(args.seed)
    secs = set(args.sections)
    first = kernel_first_call()
    with Progress(console=console, transient=True) as progress:
        med = bench_median(args, rng, progress) if "median" in secs else []
        dfs = bench_defenses(args, progress) if "defenses" in secs else []
        gw = bench_gateway(args, progress) if "gateway" in secs else []
        xo = bench_crossover(args, rng, progress) if "crossover" in secs else []
    alt = bench_alternatives(args) if "alternatives" in secs else {}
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
    if med:
        console.print(t)
    t2 = Table(title="one env step of each defense (ms), d=2, E=2N, vs sim.comm.MeanFusion")
    for col in ("defense", "B", "N", "ms", "MeanFusion ms", "ratio"):
        t2.add_column(col, justify="right")
    for r in dfs:
        t2.add_row(r["defense"], str(r["B"]), str(r["N"]), f"{r['step_ms']:.2f}", f"{r['meanfusion_step_ms']:.3f}", f"{r['ratio_vs_meanfusion']:.0f}x")
    if dfs:
        console.print(t2)
    if gw:
        t3 = Table(title=f"gateway cycle (median + residuals + state update + mean), ms per cycle; medians of "
                   f"{args.rounds} interleaved rounds x {args.cycles} cycles; ours = kernels.fuse_cycle, baseline = torch path")
        for col in ("R x E x d", "attack", "ours ms", "ours p99", "ours cpu ms", "torch ms", "torch cpu ms",
                    "ratio (min-max)", "ours medians/s", "max |dmedian| m", "max |dfused| m", "iters"):
            t3.add_column(col, justify="right")
        for r in gw:
            t3.add_row(f"{r['R']}x{r['E']}x3", r["attack"], f"{r['ours_cycle_ms']:.3f}", f"{r['ours_cycle_p99_ms']:.3f}",
                       f"{r['ours_cycle_cpu_ms']:.3f}", f"{r['torch_cycle_ms']:.2f}", f"{r['torch_cycle_cpu_ms']:.2f}",
                       f"{r['ratio_vs_torch']:.0f}x ({r['ratio_vs_torch_min']:.0f}-{r['ratio_vs_torch_max']:.0f})",
                       f"{r['ours_medians_per_s']:,.0f}", f"{r['max_abs_median_diff_m']:.1e}",
                       f"{r['max_abs_fused_diff_m']:.1e}", f"{r['mean_iterations']:.2f}")
        console.print(t3)
    if xo:
        t4 = Table(title="geometric_median: kernel forced / torch solvers, time ratio per M (< 1: kernel faster)")
        for col in ("N", "d", "dtype", "M: ratio (kernel us/median)", "crossover M"):
            t4.add_column(col, justify="right")
        for r in xo:
            cells = ", ".join(f"{m}: {q:.2f} ({k:.2f})" for m, q, k in zip(r["M"], r["kernel_over_torch"], r["kernel_us_per_median"]))
            t4.add_row(str(r["n"]), str(r["d"]), r["dtype"], cells, str(r["crossover_M"] or "none"))
        console.print(t4)
    if alt:
        console.print(f"alternatives at 9x18x3: {alt}")
    console.print(f"kernels first call: {first}")
    out = {"bench": "consensus", "quick": bool(args.quick), "torch_threads": 1, "sections": sorted(secs)}
    if med:
        head = next((r for r in med if r["n"] == 9 and r["d"] == 2), med[0])
        out["headline"] = {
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
            "kernel_dispatch": bool(gm.kernel_dispatch(torch.zeros(head["problems"], head["n"], head["d"]))),
        }
        out["max_rel_err_all_settings"] = max(max(r["ours_f32_max_rel_err"], r["ours_f64_max_rel_err"]) for r in med)
        out["nonfinite_all_settings"] = sum(r["ours_f32_nonfinite"] + r["ours_f64_nonfinite"] for r in med)
        out["median"] = [{k: (round(v, 3) if isinstance(v, float) and "err" not in k else v) for k, v in r.items()} for r in med]
    if dfs:
        out["defense_step"] = [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in dfs]
    if gw:
        g = next((r for r in gw if r["R"] == 9 and r["attack"] == "bias"), gw[0])
        out["gateway_headline"] = {
            "setting": f"R x E x d = {g['R']}x{g['E']}x3, {g['attack']}, 40 % liars, 5 % claims lost",
            "baseline": "the gateway's cycle from the torch functions (geometric_median torch solvers, ResidualScorer, state_update, mean)",
            "method": f"median of {args.rounds} interleaved rounds x {args.cycles} cycles",
            "ours_cycle_ms": round(g["ours_cycle_ms"], 4), "ours_cycle_p99_ms": round(g["ours_cycle_p99_ms"], 4),
            "ours_cycle_cpu_ms": round(g["ours_cycle_cpu_ms"], 4), "torch_cycle_ms": round(g["torch_cycle_ms"], 3),
            "torch_cycle_cpu_ms": round(g["torch_cycle_cpu_ms"], 3),
            "ratio_vs_torch": round(g["ratio_vs_torch"], 1), "ratio_vs_torch_min": round(g["ratio_vs_torch_min"], 1),
            "ratio_vs_torch_max": round(g["ratio_vs_torch_max"], 1),
            "ours_medians_per_s": round(g["ours_medians_per_s"]), "torch_medians_per_s": round(g["torch_medians_per_s"]),
            "goal_cycle_ms": 0.2,
        }
        out["gateway"] = [{k: (round(v, 5) if isinstance(v, float) and "diff" not in k else v) for k, v in r.items()} for r in gw]
        out["gateway_max_abs_median_diff_m"] = max(r["max_abs_median_diff_m"] for r in gw)
    if xo:
        out["crossover"] = [{k: ([round(x, 4) for x in v] if isinstance(v, list) and v and isinstance(v[0], float) else v)
                             for k, v in r.items()} for r in xo]
    if alt:
        out["alternatives_9x18x3"] = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in alt.items()}
    out["kernels_first_call"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in first.items()}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
