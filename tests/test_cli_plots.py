"""Plots a reader can read (issue 15): every line in demo.png and the experiments' curves has its own style and a
legend entry, the resilient line is not hidden under the no-attack line, the reference policies are in the legend.
The real plotting functions draw real figures; ``Figure.savefig`` is wrapped to keep the figure for inspection."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.figure  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def saved(monkeypatch):
    figs = []
    real = matplotlib.figure.Figure.savefig

    def keep(self, *a, **k):
        figs.append(self)
        return real(self, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    return figs


def _style(line):
    return (matplotlib.colors.to_hex(line.get_color()), str(line.get_linestyle()), str(line.get_marker()))


def test_demo_png_gives_every_vehicle_and_liar_its_own_style(tmp_path, saved):
    from bridge.demo import DemoConfig, _plot

    t = np.linspace(0, 1, 20)
    pos = np.stack([np.stack([t * (s + 1), t, 0 * t], -1) for s in range(5)], 1)  # (T, 5, 3)
    rows = [{"cycle": c, "t_s": c * 0.1, "byzantine": 0, "err_defense_m": 0.01, "err_mean_m": 100.0} for c in range(5)]
    _plot(tmp_path / "demo.png", rows, pos, tuple((1.0, 2.0, -2.5) for _ in range(5)), (2, 4), DemoConfig(vehicles=5))
    assert (tmp_path / "demo.png").is_file()
    ax = saved[-1].axes[0]
    lines = [ln for ln in ax.get_lines() if ln.get_label().startswith("sysid")]
    assert len(lines) == 5 and len({_style(ln) for ln in lines}) == 5
    liars = [ln for ln in lines if "byzantine" in ln.get_label()]
    assert len(liars) == 2 and liars[0].get_linestyle() != liars[1].get_linestyle()
    legend = {t.get_text() for t in ax.get_legend().get_texts()}
    assert {ln.get_label() for ln in lines} <= legend and "landmarks" in legend
    legend2 = {t.get_text() for t in saved[-1].axes[1].get_legend().get_texts()}
    assert legend2 == {"geomed_su", "mean (no defense)"}


def test_experiment_curves_keep_resilient_visible_and_references_in_the_legend(tmp_path, saved):
    from agents.report import plot_experiment

    x = list(range(0, 100, 10))
    same = [-50.0] * len(x)

    def setting(label, kind, m):
        return {"label": label, "kind": kind, "group": None, "runs": [],
                "curve": {"episode": x, "seeds": [[v + d for v in m] for d in (-1.0, 1.0)]}}

    lines_in = {"A2C": ("a2c", [-90.0] * len(x)), "MADDPG": ("mean", [-55.0] * len(x)),
                "resilient": ("geomed_su", same), "no attack": ("clean", same)}
    results = {"title": "fig4a", "settings": [setting(k, kind, m) for k, (kind, m) in lines_in.items()],
               "references": {"N=9": {"random": {"reward": -50.8}, "hover": {"reward": -45.4}}}}
    plot_experiment(results, tmp_path / "curves.png")
    ax = saved[-1].axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert len({_style(lines[k]) for k in lines_in}) == len(lines_in)
    res, clean = lines["resilient"], lines["no attack"]
    assert (res.get_linestyle(), res.get_marker()) != (clean.get_linestyle(), clean.get_marker())
    assert res.get_zorder() > clean.get_zorder()  # drawn over the identical no-attack line
    fig = saved[-1]  # one legend for the figure, off the curves (below a single panel, or in a spare one)
    legends = [*fig.legends, *(a.get_legend() for a in fig.axes if a.get_legend() is not None)]
    assert len(legends) == 1
    legend = {t.get_text() for t in legends[0].get_texts()}
    assert set(lines_in) | {"random policy (reference)", "hover (no-op) (reference)"} <= legend
