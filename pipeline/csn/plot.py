"""Map figure of a City Scale Navigation run (like Fig. 4 of the paper).

Roads are drawn coloured by their speed limit (km/h, with a colour bar) and the drives on top,
each in its own colour with a start (circle) and end (square) marker. Rendered with the Agg
backend through :class:`matplotlib.figure.Figure` (no pyplot state, no display needed).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from mcan.drive import Drive
from pipeline.csn.network import StreetNetwork
from pipeline.csn.routes import edge_polyline

__all__ = ["plot_city_map"]


def plot_city_map(
    net: StreetNetwork,
    drives: Sequence[Drive],
    path: str | os.PathLike[str],
    *,
    title: str | None = None,
    dpi: int = 150,
) -> Path:
    """Draw the street network and the drives and save a PNG (atomically).

    Parameters
    ----------
    net:
        The street network (projected, metres).
    drives:
        Drives whose ground-truth ``x, y`` are in the network's CRS.
    path:
        Output PNG file.
    title:
        Figure title (default: the city name and the number of drives).
    dpi:
        Resolution.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    graph = net.graph
    segments = []
    speeds = []
    for u, v, data in graph.edges(data=True):
        segments.append(edge_polyline(graph, u, v, data))
        speeds.append(float(data.get("speed_kph", np.nan)))
    spd = np.asarray(speeds)
    finite = spd[np.isfinite(spd)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if hi <= lo:
        hi = lo + 1.0
    fig = Figure(figsize=(8, 8), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    roads = LineCollection(segments, cmap="viridis", norm=Normalize(lo, hi), linewidths=1.2)
    roads.set_array(spd)
    ax.add_collection(roads)
    cbar = fig.colorbar(roads, ax=ax, shrink=0.7)
    cbar.set_label("speed limit (km/h)")
    colours = ["#d62728", "#ff7f0e", "#e377c2", "#8c564b", "#17becf", "#bcbd22", "#9467bd"]
    for k, drive in enumerate(drives):
        c = colours[k % len(colours)]
        ax.plot(drive.x, drive.y, color=c, lw=1.0, alpha=0.85, label=drive.name)
        ax.plot(drive.x[0], drive.y[0], "o", color=c, ms=6, mec="k")
        ax.plot(drive.x[-1], drive.y[-1], "s", color=c, ms=6, mec="k")
    xy = net.node_xy()
    pad = 0.03 * float(np.ptp(xy, axis=0).max() or 1.0)
    ax.set_xlim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
    ax.set_ylim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.set_xlabel(f"x (m, {net.crs})")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"{net.name}: {len(drives)} drive(s)")
    if drives and len(drives) <= 10:
        ax.legend(loc="upper right", fontsize=8)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        fig.savefig(tmp, dpi=dpi, format="png")
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
