"""Route planning on a :class:`~pipeline.csn.network.StreetNetwork`.

A route is a chain of legs. The first origin is a random node; every leg goes from the current
node to a random destination by the fastest path (edge weight ``travel_time``), and legs are
added until the route is at least the requested length, so a drive can be much longer than the
map is wide. Origins and destinations are drawn among intersections (nodes with at least three
neighbours) when the map has any, and a leg may not start by driving straight back along the
edge the previous leg arrived on (no U-turns at leg junctions; if no such path exists another
destination is drawn). The geometry of each edge (its shapely ``geometry`` or the straight line
between its nodes) is concatenated into one polyline in metres.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import networkx as nx
import numpy as np
from numpy.typing import NDArray

from pipeline.csn.errors import RouteError
from pipeline.csn.network import StreetNetwork

__all__ = ["Route", "edge_polyline", "path_polyline", "plan_route", "shortest_path"]

FloatArray = NDArray[np.float64]
KPH = 1.0 / 3.6  # km/h -> m/s


@dataclass(frozen=True)
class Route:
    """A planned route.

    Attributes
    ----------
    xy:
        Polyline vertices (m), shape ``(N, 2)``.
    speed_limit:
        Speed limit (m/s) of the segment that starts at each vertex, shape ``(N,)`` (the last
        entry repeats the last segment's limit).
    nodes:
        The graph nodes visited, in order.
    legs:
        Number of origin-destination legs chained.
    """

    xy: FloatArray
    speed_limit: FloatArray
    nodes: list[int] = field(default_factory=list)
    legs: int = 0

    @property
    def length(self) -> float:
        """Polyline length (m)."""
        return float(np.hypot(*np.diff(self.xy, axis=0).T).sum())


def _best_edge(graph: nx.MultiDiGraph, u: int, v: int) -> dict[str, Any]:
    edges = graph.get_edge_data(u, v)
    if not edges:
        raise RouteError(f"the network has no edge {u} -> {v}")
    return dict(
        min(edges.values(), key=lambda d: float(d.get("travel_time", d.get("length", 0.0))))
    )


def edge_polyline(graph: nx.MultiDiGraph, u: int, v: int, data: dict[str, Any]) -> FloatArray:
    """Vertices (m) of the edge ``u -> v``, oriented from ``u`` to ``v``, shape ``(K >= 2, 2)``."""
    pu = np.array([graph.nodes[u]["x"], graph.nodes[u]["y"]], dtype=np.float64)
    pv = np.array([graph.nodes[v]["x"], graph.nodes[v]["y"]], dtype=np.float64)
    geom = data.get("geometry")
    if geom is None:
        return np.vstack((pu, pv))
    pts = np.asarray(geom.coords, dtype=np.float64)[:, :2]
    if np.hypot(*(pts[0] - pu)) > np.hypot(*(pts[-1] - pu)):
        pts = pts[::-1]
    return pts


def path_polyline(graph: nx.MultiDiGraph, nodes: list[int]) -> tuple[FloatArray, FloatArray]:
    """Polyline (m) and per-vertex speed limit (m/s) of a node path.

    Returns
    -------
    xy, speed_limit:
        Shapes ``(N, 2)`` and ``(N,)``; ``speed_limit[i]`` holds for the segment from vertex
        ``i`` to ``i + 1``. Repeated vertices are removed.
    """
    if len(nodes) < 2:
        raise RouteError(f"a path needs at least two nodes, got {len(nodes)}")
    parts: list[FloatArray] = []
    speeds: list[FloatArray] = []
    for k, (u, v) in enumerate(itertools.pairwise(nodes)):
        data = _best_edge(graph, u, v)
        pts = edge_polyline(graph, u, v, data)
        if k > 0:
            pts = pts[1:]
        parts.append(pts)
        speeds.append(np.full(pts.shape[0], float(data.get("speed_kph", 30.0)) * KPH))
    xy = np.vstack(parts)
    lim = np.concatenate(speeds)
    # the limit at vertex i must be that of segment i: shift by one within each edge
    # (vertex 0 of an edge starts that edge; its first point came from the previous edge)
    lim_seg = np.empty_like(lim)
    lim_seg[:-1] = lim[1:]
    lim_seg[-1] = lim[-1]
    # drop the first of two coincident vertices (its zero-length segment carries no limit)
    keep = np.concatenate((np.hypot(*np.diff(xy, axis=0).T) > 1e-9, [True]))
    return xy[keep], lim_seg[keep]


def shortest_path(
    graph: nx.MultiDiGraph, origin: int, destination: int, *, forbid: tuple[int, int] | None = None
) -> list[int]:
    """Fastest node path (by ``travel_time``) from ``origin`` to ``destination``.

    Parameters
    ----------
    forbid:
        An edge ``(u, v)`` that may not be used (all its parallel edges).

    Raises
    ------
    RouteError
        If either node is not in the graph or no path exists.
    """
    for node in (origin, destination):
        if node not in graph:
            raise RouteError(f"node {node} is not in the street network")

    def weight(u: int, v: int, d: dict[Any, dict[str, Any]]) -> float | None:
        if forbid is not None and (u, v) == forbid:
            return None
        return min(float(e.get("travel_time", e.get("length", 1.0))) for e in d.values())

    try:
        return list(nx.shortest_path(graph, origin, destination, weight=weight))
    except nx.NetworkXNoPath as exc:
        raise RouteError(f"no drivable path from node {origin} to node {destination}") from exc


def _candidates(graph: nx.MultiDiGraph) -> list[int]:
    nodes = list(graph.nodes)
    inter = [n for n in nodes if len(set(graph.predecessors(n)) | set(graph.successors(n))) >= 3]
    return inter if len(inter) >= 2 else nodes


def plan_route(
    net: StreetNetwork,
    length_m: float,
    rng: np.random.Generator,
    *,
    trim: bool = True,
    max_tries: int = 50,
) -> Route:
    """Chain random legs until the route is at least ``length_m`` metres long.

    Parameters
    ----------
    net:
        The street network.
    length_m:
        Minimum route length (m).
    rng:
        Random generator (the only source of randomness).
    trim:
        Cut the route at exactly ``length_m`` (the last leg then ends between nodes).
    max_tries:
        Destinations drawn per leg before giving up.

    Raises
    ------
    RouteError
        If the network is too small or no leg can be planned.
    """
    graph = net.graph
    if not (np.isfinite(length_m) and length_m > 0):
        raise RouteError(f"route length must be a positive number of metres, got {length_m!r}")
    cand = _candidates(graph)
    if len(cand) < 2:
        raise RouteError(
            f"{net.name}: the street network has fewer than two nodes to route between"
        )
    current = cand[int(rng.integers(len(cand)))]
    nodes: list[int] = [current]
    total = 0.0
    legs = 0
    while total < length_m:
        arrived = (nodes[-2], nodes[-1]) if len(nodes) >= 2 else None
        forbid = (arrived[1], arrived[0]) if arrived else None
        path: list[int] | None = None
        last_error: RouteError | None = None
        for attempt in range(max_tries):
            dest = cand[int(rng.integers(len(cand)))]
            if dest == current:
                continue
            try:
                path = shortest_path(
                    graph, current, dest, forbid=forbid if attempt < max_tries - 1 else None
                )
                break
            except RouteError as exc:
                last_error = exc
        if path is None:
            raise RouteError(
                f"{net.name}: cannot plan a leg from node {current} after {max_tries} "
                f"destinations ({last_error})"
            )
        xy, _ = path_polyline(graph, path)
        total += float(np.hypot(*np.diff(xy, axis=0).T).sum())
        nodes.extend(path[1:])
        current = path[-1]
        legs += 1
    xy, lim = path_polyline(graph, nodes)
    if trim:
        xy, lim = _trim(xy, lim, length_m)
    return Route(xy=xy, speed_limit=lim, nodes=nodes, legs=legs)


def _trim(xy: FloatArray, lim: FloatArray, length_m: float) -> tuple[FloatArray, FloatArray]:
    """Cut a polyline at arc length ``length_m`` (interpolating the new end point)."""
    cum = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))))
    if cum[-1] <= length_m:
        return xy, lim
    k = int(np.searchsorted(cum, length_m, side="left"))  # cum[k-1] < length_m <= cum[k]
    f = (length_m - cum[k - 1]) / (cum[k] - cum[k - 1])
    end = xy[k - 1] + f * (xy[k] - xy[k - 1])
    return np.vstack((xy[:k], end)), np.concatenate((lim[:k], lim[k - 1 : k]))
