"""Tables, plots and the numbers in the docs, regenerated from the committed results files.

``swarmguard report`` (= :func:`report_all`) reads every ``docs/results/*.json`` written by
``swarmguard experiment NAME --results docs/results`` and writes, for each,
``docs/results/<name>.md`` (its tables) and ``docs/learning/<name>.png`` (its curves); then it
replaces the generated blocks of ``docs/learning.md``, ``docs/consensus.md`` and ``README.md``
(between ``<!-- BEGIN generated:<name> -->`` and ``<!-- END generated:<name> -->``) with them.
Nothing in those blocks is typed by hand.

Statistics (all over seeds; a run's number is its own mean over its episodes):

- a line's value: mean over its seeds with a 95 % confidence interval, Student t with n-1
  degrees of freedom, written ``mean [low, high]``;
- a comparison of two lines: the per-seed differences of runs with the same seed (same
  initial states, the same learner initialisation; paired), mean with its 95 % interval and
  the two-sided paired t-test p-value;
- the *training-curve statistic* (mean reward over all training episodes, over the last 10 %,
  and the drift last third minus middle third) and the *greedy evaluation* (final policy,
  argmax actions, the fixed evaluation episodes shared by every line) are separate tables.
"""

from __future__ import annotations

import json
import math
import re
import textwrap
from pathlib import Path
from typing import Any

MIN_SEEDS = 5
"""Seeds per line a result needs (issue 13); lines with fewer are marked preliminary."""
RESULTS_DIR = Path("docs/results")
FIGURES_DIR = Path("docs/learning")
DOCS = (Path("docs/learning.md"), Path("docs/consensus.md"), Path("README.md"))


# --- statistics -----------------------------------------------------------------------------------
def ci95(xs: list[float]) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean and its 95 % Student-t interval (NaN bounds for n < 2)."""
    xs = [x for x in xs if x is not None and x == x]
    if not xs:
        return float("nan"), float("nan"), float("nan")
    n = len(xs)
    m = sum(xs) / n
    if n < 2:
        return m, float("nan"), float("nan")
    from scipy.stats import t

    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1))
    h = float(t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return m, m - h, m + h


def paired(a: dict[int, float], b: dict[int, float]) -> dict[str, float]:
    """Differences ``a[s] - b[s]`` over the seeds both have: mean, 95 % interval, paired t-test p, n."""
    seeds = sorted(set(a) & set(b))
    d = [a[s] - b[s] for s in seeds if a[s] is not None and b[s] is not None]
    m, lo, hi = ci95(d)
    p = float("nan")
    if len(d) >= 2:
        from scipy.stats import ttest_1samp

        sd = math.sqrt(sum((x - m) ** 2 for x in d) / (len(d) - 1))
        p = 0.0 if sd == 0 and m != 0 else (1.0 if sd == 0 else float(ttest_1samp(d, 0.0).pvalue))
    return {"mean": m, "low": lo, "high": hi, "p": p, "n": len(d)}


def _f(x: float | None, nd: int = 1) -> str:
    return "–" if x is None or x != x else f"{x:.{nd}f}"


def fmt_ci(m: float, lo: float, hi: float, nd: int = 1) -> str:
    if m != m:
        return "–"
    if lo != lo:
        return _f(m, nd)
    return f"{m:.{nd}f} [{lo:.{nd}f}, {hi:.{nd}f}]"


def fmt_diff(d: dict[str, float], nd: int = 1) -> str:
    if d["n"] == 0 or d["mean"] != d["mean"]:
        return "–"
    p = d["p"]
    ps = "" if p != p else (" (p<0.001)" if p < 0.001 else f" (p={p:.2f})" if p >= 0.01 else f" (p={p:.3f})")
    return f"{d['mean']:+.{nd}f} [{d['low']:+.{nd}f}, {d['high']:+.{nd}f}]{ps}"


# --- per-line numbers -----------------------------------------------------------------------------
def values(setting: dict, path: str) -> dict[int, float]:
    """``{seed: value}`` of one run field, ``path`` like ``"eval.reward"`` or ``"train.reward_last10pct"``."""
    out = {}
    for run in setting["runs"]:
        v: Any = run
        for part in path.split("."):
            v = v.get(part) if isinstance(v, dict) else None
        if v is not None:
            out[run["seed"]] = float(v)
    return out


def line_ci(setting: dict, path: str) -> tuple[float, float, float]:
    return ci95(list(values(setting, path).values()))


def _by_label(results: dict) -> dict[str, dict]:
    return {s["label"]: s for s in results["settings"]}


def compare(results: dict, label: str, ref_label: str | None, path: str) -> dict[str, float]:
    lines = _by_label(results)
    if not ref_label or ref_label not in lines or label not in lines:
        return {"mean": float("nan"), "low": float("nan"), "high": float("nan"), "p": float("nan"), "n": 0}
    return paired(values(lines[label], path), values(lines[ref_label], path))


def _has_mpe2(results: dict) -> bool:
    return any(r.get("eval_mpe2") for s in results["settings"] for r in s["runs"])


def _reward_name(results: dict) -> str:
    return "designated reward" if _has_mpe2(results) else "reward"


# --- tables ---------------------------------------------------------------------------------------
def experiment_tables(results: dict, results_file: str = "") -> str:
    """The markdown block of one experiment: setting, greedy-evaluation table, training table, references."""
    name = results["experiment"]
    lines = [f"#### {results['title']}", ""]
    if results.get("note"):
        lines += [results["note"], ""]
    rf = results_file or f"docs/results/{name}.json"
    seeds = sorted({len(s["runs"]) for s in results["settings"]})
    lines += [f"Command: `{results['command']} --results docs/results`; results file `{rf}` "
              f"(code {results.get('code_commit') or '?'}, {results.get('created', '')}); seeds per line: "
              f"{'/'.join(map(str, seeds))}. Values: mean over seeds [95 % CI]; Δ: paired by seed [95 % CI] (p, paired t-test).", ""]
    mpe2 = _has_mpe2(results)
    rname = _reward_name(results)
    ev = results["eval"]
    lines += [f"Greedy evaluation: final policy, argmax actions, {ev['episodes']} fixed episodes (seed {ev['seed']}, the "
              "same starts for every line), under the line's own attack and defense.", ""]
    head = ["line", "seeds", f"eval, {rname}"] + (["eval, mpe2 reward"] if mpe2 else []) + \
           ["Δ vs clean", "Δ vs undefended", "β", "TPR", "FPR"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in results["settings"]:
        row = [s["label"], str(len(s["runs"])), fmt_ci(*line_ci(s, "eval.reward"))]
        if mpe2:
            row.append(fmt_ci(*line_ci(s, "eval_mpe2.reward")))
        row += [fmt_diff(compare(results, s["label"], s.get("clean_ref"), "eval.reward")),
                fmt_diff(compare(results, s["label"], s.get("undefended_ref"), "eval.reward")),
                fmt_ci(*line_ci(s, "eval.beta"), nd=2), fmt_ci(*line_ci(s, "eval.tpr"), nd=2),
                fmt_ci(*line_ci(s, "eval.fpr"), nd=3)]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Training curve (exploring policy, the line's own training episodes):", ""]
    head = ["line", "seeds", "episodes", "mean over training", "last 10 %", "last ⅓ − middle ⅓", "Δ last 10 % vs clean",
            "β (training)", "paper", "wall s/run"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in results["settings"]:
        drift = [values(s, "train.reward_last_third").get(k, None) for k in values(s, "train.reward_mid_third")]
        mids = values(s, "train.reward_mid_third")
        lasts = values(s, "train.reward_last_third")
        drift = [lasts[k] - mids[k] for k in mids if k in lasts]
        eps = sorted({int(r["train"]["episodes"]) for r in s["runs"]})
        wall = ci95(list(values(s, "train.wall_s").values()))[0]
        row = [s["label"], str(len(s["runs"])), "/".join(map(str, eps)), fmt_ci(*line_ci(s, "train.reward_mean")),
               fmt_ci(*line_ci(s, "train.reward_last10pct")), fmt_ci(*ci95(drift)),
               fmt_diff(compare(results, s["label"], s.get("clean_ref"), "train.reward_last10pct")),
               fmt_ci(*line_ci(s, "train.beta"), nd=2), "–" if s.get("paper") is None else f"{s['paper']:g}",
               _f(wall, 0)]
        lines.append("| " + " | ".join(row) + " |")
    refs = {k: {kind: v for kind, v in per.items() if not kind.startswith("coverage")}
            for k, per in (results.get("references") or {}).items()}
    cover = {(k, kind): v for k, per in (results.get("references") or {}).items() for kind, v in per.items()
             if kind.startswith("coverage")}
    if refs:
        kinds = sorted({k for per in refs.values() for k in per}, key=lambda k: REF_ORDER.index(k) if k in REF_ORDER else 99)
        cols = sorted({c for per in refs.values() for v in per.values() for c in v})
        lines += ["", f"Scripted references (attack-free, mean fusion, the same {ev['episodes']} evaluation episodes):", ""]
        head = ["reference"] + [f"{key}, {'mpe2 reward' if c == 'reward_mpe2' else rname}" for key in refs for c in cols
                                if any(c in v for v in refs[key].values())]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for kind in kinds:
            row = [REF_NAMES.get(kind, kind)]
            for key in refs:
                for c in cols:
                    if any(c in v for v in refs[key].values()):
                        row.append(_f(refs[key].get(kind, {}).get(c)))
            lines.append("| " + " | ".join(row) + " |")
    if cover:
        lines += ["", "Sensing coverage on the evaluation episodes (mean over steps): the fraction of (member, landmark) "
                  "pairs the member perceives itself; of landmarks some member perceives; of (member, landmark) pairs "
                  "only its peers perceive (the member has their reports alone); and of pairs whose peers' reports "
                  "hold no honest majority with the experiment's liars (at least half of the reporters lie, expected "
                  "over the random liar set: `agents.experiments.no_honest_majority`) -- where no median can outvote "
                  "the lies:", "",
                  "| sensing | policy | own view of a landmark | some member sees it | only peers see it | "
                  "no honest majority among the peers' reports |", "|---|---|---|---|---|---|"]
        for (k, kind), v in cover.items():
            nm = _f(v.get("no honest majority"), 2) + (f" ({v['liars']} liars)" if "liars" in v else "")
            lines.append(f"| {k} | {kind[len('coverage ('):-1]} | {_f(v['own view of a landmark'], 2)} | "
                         f"{_f(v['some member sees it'], 2)} | {_f(v.get('only peers see it'), 2)} | {nm} |")
    return "\n".join(lines) + "\n"


REF_ORDER = ["random", "hover", "nearest", "by_index", "hungarian"]
REF_NAMES = {"random": "random policy", "hover": "hover (no-op)", "nearest": "script: nearest landmark",
             "by_index": "script: landmark of own index", "hungarian": "script: Hungarian assignment (scipy)"}
KIND_COLOURS = {"clean": "black", "mean": "tab:red", "own": "tab:orange", "mean_su": "tab:pink", "geomed": "tab:olive",
                "geomed_su": "tab:blue", "geomed_su_reward": "tab:cyan", "coord_median": "tab:purple",
                "trimmed_mean": "tab:brown", "krum": "tab:gray", "excl": "tab:green", "geomed_su_q": "navy",
                "geomed_su_qf": "teal", "excl_q": "darkgreen", "a2c": "gold", "ddpg": "peru"}


QUORUM_SENSING = ("sensing_honest", "sensing_n9")
"""The partial-sensing experiments with quorum lines (one setting each): a headline column and findings each."""

_DASHES = ["-", "--", "-.", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 1)), (0, (8, 2))]
_MARKS = ["o", "s", "^", "D", "v", "P", "X", "*"]


def plot_experiment(results: dict, path: Path) -> None:
    """Learning curves: mean over seeds with its 95 % band, one panel per group. Every line kind has its own
    colour, dash and marker (lines on top of each other stay visible), the resilient / defended line is drawn over
    the others, and the scripted references (attack-free, the panel's team size) are horizontal lines in the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[dict]] = {}
    for s in results["settings"]:
        groups.setdefault(s.get("group") or "", []).append(s)
    if "" in groups and len(groups) > 1:  # ungrouped lines (the shared clean one) go into every panel
        common = groups.pop("")
        for g in groups.values():
            g[:0] = [c for c in common if c["label"] not in {x["label"] for x in g}]
    panels = list(groups.items())
    refs = {k: {kind: v for kind, v in per.items() if not kind.startswith("coverage")}
            for k, per in (results.get("references") or {}).items()}
    cols = min(2, len(panels))
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(7.5 if cols == 1 else 11, 4.4 if rows == 1 else 3.6 * rows), dpi=100,
                             squeeze=False)
    from scipy.stats import t as student

    style: dict[str, dict] = {}  # one style per line label across panels, in order of first appearance

    def style_of(s: dict, label: str) -> dict:
        key = s.get("kind") or label
        if key not in style:
            i = len(style)
            top = "resilient" in s["label"].lower() or s.get("kind") == "geomed_su"
            style[key] = {"color": KIND_COLOURS.get(s.get("kind", "")) or plt.get_cmap("tab10")(i % 10),
                          "ls": _DASHES[i % len(_DASHES)], "marker": _MARKS[i % len(_MARKS)], "markersize": 3.5,
                          "lw": 2.0 if top else 1.2, "zorder": 4 if top else 2}
        return style[key]

    for ax, (gname, lines) in zip(axes.flat, panels):
        for s in lines:
            seeds = s["curve"]["seeds"]
            x = s["curve"]["episode"]
            if not seeds or not x:
                continue
            n = len(seeds)
            m = [sum(c) / n for c in zip(*seeds)]
            if n > 1:
                q = float(student.ppf(0.975, n - 1)) / math.sqrt(n)
                h = [q * math.sqrt(sum((v - mu) ** 2 for v in c) / (n - 1)) for c, mu in zip(zip(*seeds), m)]
            else:
                h = [0.0] * len(m)
            label = s["label"].split(": ", 1)[-1] if gname else s["label"]
            st = style_of(s, label)
            ax.plot(x, m, label=label, markevery=max(1, len(x) // 8), **st)
            ax.fill_between(x, [a - b for a, b in zip(m, h)], [a + b for a, b in zip(m, h)], alpha=0.15, color=st["color"])
        keys = [k for k in refs if gname and (gname.startswith(k) or k in gname)] or (list(refs)[:1] if len(refs) == 1 else [])
        for j, kind in enumerate(k for k in REF_ORDER if any(k in refs[key] for key in keys)):
            for key in keys[:1]:
                v = refs[key].get(kind, {}).get("reward")  # the training reward (the curves' own)
                if v is not None and math.isfinite(v):
                    ax.axhline(v, color="black" if kind == "random" else "grey", lw=0.9, zorder=1,
                               ls=[":", "--", "-.", (0, (3, 3)), (0, (1, 3))][j % 5], label=f"{REF_NAMES.get(kind, kind)} (reference)")
        ax.set_title(gname or "\n".join(textwrap.wrap(results["title"], 100)), fontsize=8)
        ax.grid(alpha=0.3)
        ax.set_xlabel("training episode", fontsize=8)
        ax.set_ylabel(f"mean episode {_reward_name(results)} (per agent)", fontsize=7)
    # one legend for every panel (the same line kinds share a style), off the curves: in the spare panel if there is
    # one, else below the panels
    entries: dict[str, Any] = {}
    for ax in list(axes.flat)[:len(panels)]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(lab, h)
    spare = list(axes.flat)[len(panels):]
    for ax in spare:
        ax.set_visible(False)
    if len(panels) > 1:
        fig.suptitle("\n".join(textwrap.wrap(results["title"], 120)), fontsize=9)
    bottom = 0.0
    if spare and entries:
        spare[0].set_visible(True)
        spare[0].axis("off")
        spare[0].legend(list(entries.values()), list(entries), loc="center", fontsize=7, frameon=False)
    elif entries:
        ncol = 3 if cols > 1 else 2
        w, h = fig.get_size_inches()
        extra = 0.15 * math.ceil(len(entries) / ncol) + 0.1
        fig.set_size_inches(w, h + extra)
        bottom = extra / (h + extra)
        fig.legend(list(entries.values()), list(entries), loc="lower center", ncol=ncol, fontsize=6, frameon=False)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def render_experiment(results: dict, table_path: Path, plot_path: Path | None = None) -> None:
    """Write an experiment's table (markdown) and, with ``plot_path``, its curves."""
    kind = results.get("kind", "grid")
    text = RENDERERS[kind](results)
    table_path.write_text(text)
    if plot_path is not None and kind == "grid":
        plot_experiment(results, plot_path)


# --- the beta study and detection tables ----------------------------------------------------------
def beta_tables(results: dict) -> str:
    lines = [f"#### {results['title']}", "", results.get("note", ""), "",
             f"Command: `{results['command']} --results docs/results`; results file `docs/results/{results['experiment']}.json` "
             f"(code {results.get('code_commit') or '?'}, {results.get('created', '')}). Mean over the clean runs' seeds "
             "[95 % CI] of each run's mean β over all steps of the evaluation episodes (and, for the reward β under "
             "mean fusion, at the episodes' last step, where its running ρ has seen the whole episode).", ""]
    head = ["scenario", "attack", "liars", "flag β (geomed_su)", "reward β, mean fusion (calibration conditions)",
            "… at the last step", "reward β, geomed_su (as in the resilient learner)", "flag TPR", "flag FPR"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in results["rows"]:
        lines.append("| " + " | ".join([row["scenario"], row["attack"], str(row["liars"]),
                                        fmt_ci(*ci95(row["flags"]), nd=2), fmt_ci(*ci95(row["reward_mean_fusion"]), nd=2),
                                        fmt_ci(*ci95(row["reward_mean_fusion_last"]), nd=2),
                                        fmt_ci(*ci95(row["reward_defended"]), nd=2), fmt_ci(*ci95(row["tpr"]), nd=2),
                                        fmt_ci(*ci95(row["fpr"]), nd=3)]) + " |")
    cost = results.get("cost_ms") or {}
    if cost:
        lines += ["", "Cost per env step at B = 32 (median of the timed calls, ms; this shared machine, so ratios matter more "
                  "than absolute values):", "", "| part | ms |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in cost.items()]
    return "\n".join(lines) + "\n"


def attacks_eval_tables(results: dict) -> str:
    lines = [f"#### {results['title']}", "", results.get("note", ""), "",
             f"Command: `{results['command']} --results docs/results`; results file `docs/results/{results['experiment']}.json` "
             f"(code {results.get('code_commit') or '?'}, {results.get('created', '')}). Mean over the 5 policies [95 % CI]; "
             f"Δ paired by seed. The same policies without liars (mean fusion): {fmt_ci(*ci95(results['clean']))}.", ""]
    head = ["attack", "liars", "defense", "eval, designated reward", "eval, mpe2 reward", "Δ vs no liars", "Δ vs undefended",
            "β", "TPR", "FPR"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    clean = dict(enumerate(results["clean"]))
    for r in results["rows"]:
        mine = dict(zip(r["seeds"], r["reward"]))
        base = next(x for x in results["rows"] if x["key"] == r["key"] and x["defense"].startswith("mean"))
        und = dict(zip(base["seeds"], base["reward"]))
        lines.append("| " + " | ".join([r["attack"], str(r["liars"]), r["defense"], fmt_ci(*ci95(r["reward"])),
                                        fmt_ci(*ci95(r["reward_mpe2"])),
                                        fmt_diff(paired(mine, {s: clean[i] for i, s in enumerate(r["seeds"]) if i in clean})),
                                        "–" if r is base else fmt_diff(paired(mine, und)), fmt_ci(*ci95(r["beta"]), nd=2),
                                        fmt_ci(*ci95(r["tpr"]), nd=2), fmt_ci(*ci95(r["fpr"]), nd=3)]) + " |")
    return "\n".join(lines) + "\n"


def detection_tables(results: dict) -> str:
    lines = [f"#### {results['title']}", "", results.get("note", ""), "",
             f"Command: `{results['command']} --results docs/results`; results file `docs/results/{results['experiment']}.json` "
             f"(code {results.get('code_commit') or '?'}).", ""]
    head = ["attack (sim.attacks)", "TPR (last step)", "FPR (last step)", "FPR (any step)", "steps to detect",
            "error: mean", "error: geomed_su_excl", "error: … with β = #excluded (old)", "error: … no state update"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results["rows"]:
        lines.append("| " + " | ".join([r["attack"], _f(r["tpr"], 3), _f(r["fpr"], 3), _f(r["fpr_any"], 3),
                                        _f(r["steps_to_detect"], 1), _f(r["err_mean"], 4), _f(r["err_defense"], 4),
                                        _f(r["err_defense_old"], 4), _f(r["err_no_su"], 4)]) + " |")
    return "\n".join(lines) + "\n"


def headline_table(all_results: dict[str, dict]) -> str:
    """README's table: greedy evaluation reward of the main lines at every sensing radius (and fig 7's 60 %)."""
    cols: list[tuple[str, dict, str]] = []
    if "ablation" in all_results:
        cols.append(("full sensing", all_results["ablation"], ""))
    if "sensing" in all_results:
        for g in dict.fromkeys(s["group"] for s in all_results["sensing"]["settings"]):
            cols.append((g.replace("radius", "sensing radius"), all_results["sensing"], g))
    for H in (all_results.get(n) for n in QUORUM_SENSING):
        if H:
            c = (find(H, "mean") or {}).get("config", {})
            n, k, r = c.get("agents", "?"), c.get("malicious", "?"), c.get("sensing_radius", "?")
            cols.append(((f"N={n}, " if n != 5 else "") + f"sensing radius {r}, {k} of {n} lie", H, ""))
    if not cols:
        return ""
    kinds = [("clean", "clean, no liars"), ("mean", "undefended (mean)"), ("own", "own perception only"),
             ("geomed_su", "resilient (geomed + state update, flag β)"), ("excl", "residual exclusion"),
             ("excl_q", "residual exclusion + quorum 2f+1 (partial sensing)")]
    lines = ["| N=5, 2 of 5 lie unless the column says otherwise (bias N(500,1000)); greedy eval, designated reward | " +
             " | ".join(c[0] for c in cols) + " |", "|---|" + "---|" * len(cols)]
    for kind, name in kinds:
        row = [name]
        for _, res, g in cols:
            hit = [s for s in res["settings"] if s.get("kind") == kind and (s.get("group") or "") == g]
            row.append(fmt_ci(*line_ci(hit[0], "eval.reward")) if hit else "–")
        lines.append("| " + " | ".join(row) + " |")
    src = ", ".join(f"`docs/results/{n}.json`" for n in ("ablation", "sensing", *QUORUM_SENSING) if n in all_results)
    counts = []
    for title, res, g in cols:
        n = sorted({len(s["runs"]) for s in res["settings"] if (s.get("group") or "") == g})
        txt = "–".join(str(k) for k in (n[:1] + n[-1:] if len(n) > 1 else n))
        counts.append(f"{title}: {txt} seed{'s' if n != [1] else ''}" + (f" (below {MIN_SEEDS}: preliminary)" if n and n[0] < MIN_SEEDS else ""))
    return "\n".join(lines) + f"\n\nMean over seeds [95 % CI] ({'; '.join(counts)}); from {src} (`swarmguard report`).\n"


def grid_table(all_results: dict[str, dict]) -> str:
    """What was run: lines, runs, episodes and the measured training time of every grid."""
    lines = ["| experiment | lines | runs (new) | seeds | episodes per run | training wall time, all runs | per run (mean) |",
             "|---|---|---|---|---|---|---|"]
    seen: set[str] = set()
    total = 0.0
    for name, res in all_results.items():
        if res.get("kind", "grid") != "grid":
            continue
        runs = [r for s in res["settings"] for r in s["runs"]]
        new = [r for r in runs if r["run"] not in seen]
        seen |= {r["run"] for r in runs}
        wall = sum(r["train"]["wall_s"] for r in new)
        total += wall
        eps = sorted({int(r["train"]["episodes"]) for r in runs})
        seeds = sorted({len(s["runs"]) for s in res["settings"]})
        mean = sum(r["train"]["wall_s"] for r in runs) / max(1, len(runs))
        lines.append(f"| {name} | {len(res['settings'])} | {len(runs)} ({len(new)}) | {'/'.join(map(str, seeds))} | "
                     f"{'/'.join(map(str, eps))} | {wall / 3600:.1f} h | {mean:.0f} s |")
    lines.append(f"| **all** | | {len(seen)} distinct | | | **{total / 3600:.1f} h** | |")
    return "\n".join(lines) + "\n\nRuns shared between experiments (the same config) are counted once, where they first appear.\n"


# --- claims ---------------------------------------------------------------------------------------
def find(res: dict, kind: str, group: str | None = None) -> dict | None:
    """The line of ``kind`` (and ``group``; None = any) in an experiment's results."""
    for s in res["settings"]:
        if s.get("kind") == kind and (group is None or (s.get("group") or "") == group):
            return s
    return None


def claim(res: dict | None, a: str, b: str, *, group: str | None = None, path: str = "eval.reward",
          group_b: str | None = None) -> str:
    """"Δ [CI] (p)" of line kind ``a`` minus line kind ``b`` (paired by seed), or "–"."""
    if res is None:
        return "–"
    la, lb = find(res, a, group), find(res, b, group if group_b is None else group_b)
    if la is None or lb is None:
        return "–"
    return fmt_diff(paired(values(la, path), values(lb, path)))


def level(res: dict | None, kind: str, group: str | None = None, path: str = "eval.reward", nd: int = 1) -> str:
    if res is None:
        return "–"
    s = find(res, kind, group)
    return fmt_ci(*line_ci(s, path), nd=nd) if s else "–"


def _sensing_quorum_findings(H: dict) -> list[str]:
    """The claims of a partial-sensing experiment with quorum lines (one setting, no groups)."""
    cfg = (find(H, "mean") or {}).get("config", {})
    k, r = cfg.get("malicious", "?"), cfg.get("sensing_radius", "?")
    out = [f"- **Partial sensing, radius {r}, {k} liar{'s' if k != 1 else ''} of {cfg.get('agents', '?')}:** clean "
           f"{level(H, 'clean')}, undefended {level(H, 'mean')}, own-only {level(H, 'own')}, resilient "
           f"{level(H, 'geomed_su')}" + (f", median alone {level(H, 'geomed')}" if find(H, "geomed") else "") +
           f", residual exclusion {level(H, 'excl')}. Resilient − own-only {claim(H, 'geomed_su', 'own')}; exclusion − "
           f"own-only {claim(H, 'excl', 'own')}."]
    if find(H, "excl_q"):
        flag = (f", resilient + quorum 2β+1 (flag β) {level(H, 'geomed_su_q')}" if find(H, "geomed_su_q") else "")
        out.append(f"  With a quorum (fuse a landmark only where its reports can outvote the liars): resilient + quorum "
                   f"2f+1 {level(H, 'geomed_su_qf')}{flag}, exclusion + quorum 2f+1 {level(H, 'excl_q')}. Exclusion + "
                   f"quorum − own-only {claim(H, 'excl_q', 'own')}; − undefended {claim(H, 'excl_q', 'mean')}; − exclusion "
                   f"{claim(H, 'excl_q', 'excl')}; clean − exclusion + quorum {claim(H, 'clean', 'excl_q')}; resilient + "
                   f"quorum 2f+1 − own-only {claim(H, 'geomed_su_qf', 'own')}" +
                   (f"; flag-β quorum − own-only {claim(H, 'geomed_su_q', 'own')}" if find(H, "geomed_su_q") else "") + ".")
    return out


def findings(all_results: dict[str, dict]) -> str:
    """The results section's claims, each with its interval, computed from the results files."""
    A, S, T = all_results.get("ablation"), all_results.get("sensing"), all_results.get("attacks")
    out = []
    if A:
        out.append(f"- **Full sensing (ablation).** Greedy evaluation, designated reward: clean "
                   f"{level(A, 'clean')}, undefended {level(A, 'mean')}, own perception only {level(A, 'own')}, resilient "
                   f"{level(A, 'geomed_su')}. Resilient − clean {claim(A, 'geomed_su', 'clean')}; own-only − resilient "
                   f"{claim(A, 'own', 'geomed_su')}; resilient − undefended {claim(A, 'geomed_su', 'mean')}.")
        out.append(f"- **What the state update adds (full sensing):** geometric median + state update − median alone "
                   f"{claim(A, 'geomed_su', 'geomed')}; mean + state update − mean {claim(A, 'mean_su', 'mean')}; "
                   f"paper's reward β − flag β (both geomed + state update) {claim(A, 'geomed_su_reward', 'geomed_su')}; "
                   f"residual exclusion − resilient {claim(A, 'excl', 'geomed_su')}; coordinate median − resilient "
                   f"{claim(A, 'coord_median', 'geomed_su')}; trimmed mean − resilient {claim(A, 'trimmed_mean', 'geomed_su')}; "
                   f"Krum − resilient {claim(A, 'krum', 'geomed_su')}.")
        own_res = claim(A, "own", "geomed_su")
        d = compare(A, find(A, "own")["label"], find(A, "geomed_su")["label"], "eval.reward") \
            if find(A, "own") and find(A, "geomed_su") else None
        if d and d["n"] >= 2 and d["low"] <= 0 <= d["high"]:
            out.append(f"  With every entity in view, ignoring every report does as well as the defense (own-only − "
                       f"resilient {own_res}): the reports carry nothing a member lacks, so full sensing cannot show "
                       "what consensus is for; the partial-sensing sweep can.")
        fr, rw = find(A, "geomed_su"), find(A, "geomed_su_reward")
        if fr and rw:
            k = (fr.get("config") or {}).get("malicious", "the")
            out.append(f"  β with {k} liars (greedy evaluation, mean over steps): flag β {level(A, 'geomed_su', path='eval.beta', nd=2)}, "
                       f"paper's reward β {level(A, 'geomed_su_reward', path='eval.beta', nd=2)} (in training "
                       f"{level(A, 'geomed_su_reward', path='train.beta', nd=2)}): under the defense the team's reward "
                       "hardly drops, so a β read from the reward cannot see the liars the defense removes.")
        tm, cm = find(A, "trimmed_mean"), find(A, "coord_median")
        if tm and cm and all(values(tm, p) == values(cm, p) for p in ("eval.reward", "train.reward_mean")):
            n = (tm.get("config") or {}).get("agents", "N")
            out.append(f"  The trimmed mean and the coordinate median are identical run for run: with the default trim "
                       f"f = ⌊(n − 1)/2⌋ per side, the trimmed mean of the {n} reports is their coordinate median "
                       "(a distinct trimmed-mean line needs a smaller f, which 2 liars on one side would defeat).")
    if S:
        for g in dict.fromkeys(s["group"] for s in S["settings"]):
            ns = sorted({len(s["runs"]) for s in S["settings"] if s["group"] == g})
            seeds = f" ({ns[0]} seed{'s' if ns[0] != 1 else ''}" + (f", below {MIN_SEEDS}: preliminary)" if ns[0] < MIN_SEEDS else ")")
            out.append(f"- **{g}{seeds}:** clean {level(S, 'clean', g)}, undefended {level(S, 'mean', g)}, own-only "
                       f"{level(S, 'own', g)}, resilient {level(S, 'geomed_su', g)}, residual exclusion {level(S, 'excl', g)}. "
                       f"Resilient − own-only {claim(S, 'geomed_su', 'own', group=g)}; resilient − undefended "
                       f"{claim(S, 'geomed_su', 'mean', group=g)}; clean − resilient {claim(S, 'clean', 'geomed_su', group=g)}; "
                       f"exclusion − resilient {claim(S, 'excl', 'geomed_su', group=g)}.")
            if find(S, "geomed", g):
                out.append(f"  At {g}: median + state update − median alone {claim(S, 'geomed_su', 'geomed', group=g)}; "
                           f"mean + state update − mean {claim(S, 'mean_su', 'mean', group=g)}.")
            if find(S, "excl_q", g):
                out.append(f"  At {g}, with a quorum of 2f+1 reports: resilient + quorum {level(S, 'geomed_su_qf', g)}, "
                           f"exclusion + quorum {level(S, 'excl_q', g)}; resilient + quorum − own-only "
                           f"{claim(S, 'geomed_su_qf', 'own', group=g)}; exclusion + quorum − own-only "
                           f"{claim(S, 'excl_q', 'own', group=g)}.")
    for H in (all_results.get(n) for n in QUORUM_SENSING):
        if H:
            out += _sensing_quorum_findings(H)
    if T:
        for g in dict.fromkeys(s["group"] for s in T["settings"] if s["group"]):
            ex = f"; exclusion − resilient {claim(T, 'excl', 'geomed_su', group=g)}, its TPR {level(T, 'excl', g, 'eval.tpr', 2)}, " \
                 f"FPR {level(T, 'excl', g, 'eval.fpr', 3)}" if find(T, "excl", g) else ""
            out.append(f"- **{g}:** undefended {level(T, 'mean', g)}, resilient {level(T, 'geomed_su', g)} (clean "
                       f"{level(T, 'clean')}); resilient − undefended {claim(T, 'geomed_su', 'mean', group=g)}; resilient − "
                       f"clean {claim(T, 'geomed_su', 'clean', group=g, group_b='')}; flag TPR "
                       f"{level(T, 'geomed_su', g, 'eval.tpr', 2)}, FPR {level(T, 'geomed_su', g, 'eval.fpr', 3)}{ex}.")
    BT = all_results.get("beta")
    if BT:
        by_att: dict[tuple[str, str], list[dict]] = {}
        for r in BT["rows"]:
            by_att.setdefault((r["scenario"], r["attack"]), []).append(r)
        for (sc, att), rows in by_att.items():
            rows = sorted(rows, key=lambda r: r["liars"])
            seq = lambda key: ", ".join(fmt_ci(*ci95(r[key]), nd=2) for r in rows)  # noqa: E731
            notes = []
            if all(len(set(r["flags"])) == 1 for r in rows):
                notes.append("the flag β is the same for every seed's policy: residuals against the median do not depend "
                             "on where the entities are, and the evaluation episodes' noise and liars are fixed")
            if len(rows) > 1 and all(r["reward_mean_fusion"] == rows[0]["reward_mean_fusion"] for r in rows):
                notes.append("the reward β is identical for every liar count, seed by seed: this attack moves the team's "
                             "reward less than the calibration separates the liar counts, so the reward β reads the "
                             "episodes, not the liars")
            out.append(f"- **β, {sc.replace('_', ' ')}, {att}, {', '.join(str(r['liars']) for r in rows)} liars:** flag β "
                       f"{seq('flags')}; the paper's reward β under mean fusion (its calibration's conditions) "
                       f"{seq('reward_mean_fusion')}, under the defense (what the resilient learner sees) {seq('reward_defended')}"
                       + ("" if not notes else "; " + "; ".join(notes)) + ".")
    AE = all_results.get("attacks_eval")
    if AE:
        by: dict[str, dict[str, dict]] = {}
        for r in AE["rows"]:
            by.setdefault(r["attack"], {})[r["defense"].split(" ")[0]] = r
        for att, rows in by.items():
            parts = []
            for key, name in (("mean", "undefended"), ("own", "own-only"), ("geometric", "resilient"), ("residual", "exclusion")):
                if key in rows:
                    r = rows[key]
                    det = f" (TPR {fmt_ci(*ci95(r['tpr']), nd=2)}, FPR {fmt_ci(*ci95(r['fpr']), nd=3)})" \
                        if any(v == v for v in r["tpr"]) else ""
                    parts.append(f"{name} {fmt_ci(*ci95(r['reward']))}{det}")
            res_ = rows.get("geometric")
            und = rows.get("mean")
            gain = fmt_diff(paired(dict(zip(res_["seeds"], res_["reward"])), dict(zip(und["seeds"], und["reward"])))) \
                if res_ and und else "–"
            out.append(f"- **At deployment, {att}:** " + ", ".join(parts) + f"; resilient − undefended {gain} "
                       f"(no liars: {fmt_ci(*ci95(AE['clean']))}).")
    F7 = all_results.get("fig7")
    if F7:
        for g in dict.fromkeys(s["group"] for s in F7["settings"] if s["group"]):
            out.append(f"- **Fig 7, {g} (replacement N(500,1000)):** undefended {level(F7, 'mean', g)}, resilient "
                       f"{level(F7, 'geomed_su', g)}, own-only {level(F7, 'own', g)}, exclusion {level(F7, 'excl', g)}, clean "
                       f"{level(F7, 'clean')}; resilient − clean {claim(F7, 'geomed_su', 'clean', group=g, group_b='')}; "
                       f"own-only − resilient {claim(F7, 'own', 'geomed_su', group=g)}.")
    B4 = all_results.get("fig4b")
    if B4:
        out.append(f"- **Fig 4b (predator-prey, 1 of 3 predators lies):** clean {level(B4, 'clean')}, undefended "
                   f"{level(B4, 'mean')}, resilient {level(B4, 'geomed_su')}, own-only {level(B4, 'own')}; resilient − "
                   f"undefended {claim(B4, 'geomed_su', 'mean')}; resilient − clean {claim(B4, 'geomed_su', 'clean')}.")
    F5 = all_results.get("fig5")
    if F5:
        for g in dict.fromkeys(s["group"] for s in F5["settings"] if s["group"]):
            out.append(f"- **Fig 5, {g}:** clean {level(F5, 'clean', g)}, undefended {level(F5, 'mean', g)}, resilient "
                       f"{level(F5, 'geomed_su', g)}; resilient − clean {claim(F5, 'geomed_su', 'clean', group=g)}.")
    F6 = all_results.get("fig6")
    if F6:
        for g in dict.fromkeys(s["group"] for s in F6["settings"] if s["group"]):
            out.append(f"- **Fig 6, bias {g}:** undefended {level(F6, 'mean', g)}, resilient {level(F6, 'geomed_su', g)}; "
                       f"resilient − undefended {claim(F6, 'geomed_su', 'mean', group=g)}.")
    if not out:
        return ""
    return "\n".join(out) + "\n\nGreedy evaluation (final policy, fixed episodes), designated reward, mean over seeds [95 % CI]; " \
        "Δ paired by seed [95 % CI] (paired t-test p). Generated by `swarmguard report` from `docs/results/*.json`.\n"


RENDERERS = {"grid": experiment_tables, "beta": beta_tables, "detection": detection_tables,
             "attacks_eval": attacks_eval_tables}


# --- the docs -------------------------------------------------------------------------------------
_BLOCK = re.compile(r"(<!-- BEGIN generated:(?P<name>[\w.-]+) -->\n)(?P<body>.*?)(<!-- END generated:(?P=name) -->)", re.S)


def splice(text: str, blocks: dict[str, str]) -> tuple[str, list[str]]:
    """Replace every ``<!-- BEGIN generated:NAME -->...<!-- END generated:NAME -->`` whose NAME is in
    ``blocks``; returns the new text and the names replaced."""
    done = []

    def sub(m: re.Match) -> str:
        name = m.group("name")
        if name not in blocks:
            return m.group(0)
        done.append(name)
        return m.group(1) + blocks[name].rstrip("\n") + "\n" + m.group(4)

    return _BLOCK.sub(sub, text), done


def report_all(results_dir: str | Path = RESULTS_DIR, figures_dir: str | Path = FIGURES_DIR,
               docs: tuple[Path, ...] = DOCS) -> dict[str, list[str]]:
    """Regenerate every table, plot and doc block from the results files; returns ``{doc: [blocks]}``."""
    results_dir, figures_dir = Path(results_dir), Path(figures_dir)
    all_results = {}
    for path in sorted(results_dir.glob("*.json")):
        data = json.loads(path.read_text())
        all_results[data["experiment"]] = data
    blocks: dict[str, str] = {}
    for name, res in all_results.items():
        kind = res.get("kind", "grid")
        text = RENDERERS[kind](res)
        (results_dir / f"{name}.md").write_text(text)
        if kind == "grid":
            plot_experiment(res, figures_dir / f"{name}.png")
            text += f"\n![{name}](learning/{name}.png)\n"
        blocks[name] = text
    for key, fn in (("headline", headline_table), ("grid", grid_table), ("findings", findings)):
        text = fn(all_results)
        if text:
            blocks[key] = text
    done = {}
    for doc in docs:
        if not doc.is_file():
            continue
        new, names = splice(doc.read_text(), blocks)
        if names:
            doc.write_text(new)
        done[str(doc)] = names
    return done


__all__ = ["ci95", "compare", "experiment_tables", "fmt_ci", "fmt_diff", "headline_table", "paired", "plot_experiment",
           "render_experiment", "report_all", "splice", "values"]
