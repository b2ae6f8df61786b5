"""Shared map plotting in the swarm frame (floor 1: imports nothing of the bridge; matplotlib only when called).

**The frame** every bridge map uses (the demo's, replay's): local NED metres from an origin
(lat, lon, alt AMSL) -- the gateway's swarm frame -- drawn **east to the right (x), north up
(y)**, equal scale on both axes, in metres, with a scale bar and a north arrow. Altitudes are
heights above the origin (``-down``).

- :func:`map_axes(ax) <map_axes>` labels an axes as a map (:func:`finish_map` sets the equal scale);
- :func:`plot_tracks(ax, tracks, ...) <plot_tracks>` draws tracks (start ``o``, end ``s``),
  homes (``H`` markers, moves joined by a dotted line), waypoints (numbered), landmarks (``x``);
- :func:`finish_map(ax) <finish_map>` adds the scale bar, the north arrow and the legend once
  the data limits are known.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["FRAME_DOC", "MapTrack", "finish_map", "map_axes", "nice_length", "plot_tracks"]

FRAME_DOC = "swarm frame: local NED metres from the origin; east to the right, north up, equal scale"


@dataclass
class MapTrack:
    """One track to draw: ``north_m``/``east_m`` ``(T,)`` metres in the swarm frame."""

    label: str
    north_m: np.ndarray
    east_m: np.ndarray
    style: dict[str, Any] = field(default_factory=dict)
    """Extra ``ax.plot`` keywords (``ls``, ``c``, ``lw``)."""


def map_axes(ax: Any, title: str = "") -> None:
    """Label ``ax`` as a map in the swarm frame (east (m) on x, north (m) on y, equal aspect, grid)."""
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.grid(True, lw=0.4, alpha=0.5)
    if title:
        ax.set_title(title)


def nice_length(span_m: float) -> float:
    """A round scale-bar length (1, 2, 5 x 10^k m) near a fifth of ``span_m``."""
    if not (span_m > 0 and math.isfinite(span_m)):
        return 1.0
    raw = span_m / 5.0
    k = 10.0 ** math.floor(math.log10(raw))
    for f in (1.0, 2.0, 5.0, 10.0):
        if f * k >= raw:
            return f * k
    return 10.0 * k


def plot_tracks(ax: Any, tracks: Sequence[MapTrack], *, homes: Iterable[tuple[str, np.ndarray]] = (),
                waypoints: Iterable[tuple[str, np.ndarray]] = (), landmarks: np.ndarray | None = None,
                landmark_label: str = "landmarks") -> None:
    """Draw tracks, homes ``(label, (K, 2) north/east)``, waypoints ``(label, (W, 2))`` and landmarks ``(L, 2)``."""
    for tr in tracks:
        n, e = np.asarray(tr.north_m, float), np.asarray(tr.east_m, float)
        ok = np.isfinite(n) & np.isfinite(e)
        if not ok.any():
            continue
        (line,) = ax.plot(e[ok], n[ok], lw=tr.style.pop("lw", 1.4), label=tr.label, **tr.style)
        c = line.get_color()
        ax.plot(e[ok][:1], n[ok][:1], "o", c=c, ms=5)
        ax.plot(e[ok][-1:], n[ok][-1:], "s", c=c, ms=5)
    first = True
    for label, h in homes:
        h = np.asarray(h, float).reshape(-1, 2)
        if not len(h):
            continue
        if len(h) > 1:
            ax.plot(h[:, 1], h[:, 0], ":", c="k", lw=0.8)
        ax.plot(h[:, 1], h[:, 0], "H", mfc="none", mec="k", ms=9, label="home (moves dotted)" if first else None)
        first = False
    first = True
    for label, w in waypoints:
        w = np.asarray(w, float).reshape(-1, 2)
        if not len(w):
            continue
        ax.plot(w[:, 1], w[:, 0], "--", c="0.5", lw=0.8)
        ax.plot(w[:, 1], w[:, 0], "D", c="0.4", ms=4, label="waypoints" if first else None)
        for k, (nn, ee) in enumerate(w):
            ax.annotate(str(k), (ee, nn), fontsize=6, xytext=(3, 3), textcoords="offset points")
        first = False
    if landmarks is not None and len(landmarks):
        lm = np.asarray(landmarks, float).reshape(-1, 2)
        ax.scatter(lm[:, 1], lm[:, 0], marker="x", s=70, c="k", label=landmark_label, zorder=5)


def finish_map(ax: Any, legend: bool = True, min_span_m: float = 10.0) -> None:
    """Limits (the data, padded, at least ``min_span_m`` wide), scale bar (lower left), north arrow and legend."""
    if ax.get_autoscale_on():
        dl = ax.dataLim
        box = (dl.x0, dl.x1, dl.y0, dl.y1) if np.isfinite([dl.x0, dl.x1, dl.y0, dl.y1]).all() else (-1.0, 1.0, -1.0, 1.0)
        pad = 1.15
    else:
        box = (*ax.get_xlim(), *ax.get_ylim())
        pad = 1.0
    cx, cy = (box[0] + box[1]) / 2, (box[2] + box[3]) / 2
    w = max((box[1] - box[0]) * pad, min_span_m)
    h = max((box[3] - box[2]) * pad, min_span_m)
    pos = ax.get_position()
    fw, fh = ax.figure.get_size_inches()
    r = (pos.width * fw) / max(pos.height * fh, 1e-9)  # the axes box's width / height
    if w / h < r:
        w = h * r
    else:
        h = w / r
    ax.set_xlim(cx - w / 2, cx + w / 2)
    ax.set_ylim(cy - h / 2, cy + h / 2)
    ax.set_aspect("equal", adjustable="box")
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    L = nice_length(x1 - x0)
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    ax.add_artist(AnchoredSizeBar(ax.transData, L, f"{L:g} m", "lower left", pad=0.5, borderpad=0.6, sep=3, frameon=False,
                                  size_vertical=0, fontproperties={"size": 7}))
    ax.annotate("N", xy=(0.95, 0.95), xytext=(0.95, 0.83), xycoords="axes fraction", ha="center", fontsize=9,
                arrowprops={"arrowstyle": "-|>", "color": "k"})
    if legend:
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(fontsize=7, loc="upper left")
