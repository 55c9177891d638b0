"""Route planning on a :class:`~pipeline.csn.network.StreetNetwork`.

A route is a chain of legs. The first origin is a random node; every leg goes from the current
node to a random destination by the fastest path (edge weight ``travel_time``), and legs are
added until the route is at least the requested length, so a drive can be much longer than the
map is wide. Origins and destinations are drawn among intersections (nodes with at least three
neighbours) when the map has any, and a leg may not start by driving straight back along the
edge the previous leg arrived on (no U-turns at leg junctions; if no such path exists another
destination is drawn); legs are planned with :func:`turn_limited_path`, which never turns by
more than ``max_turn_deg`` (default 120 deg) at a node, hairpins being undrivable on the
centreline. The geometry of each edge (its shapely ``geometry`` or the straight line
between its nodes) is concatenated into one polyline in metres.
"""

from __future__ import annotations

import heapq
import itertools
import weakref
from dataclasses import dataclass, field
from typing import Any

import networkx as nx
import numpy as np
from numpy.typing import NDArray

from pipeline.csn.errors import RouteError
from pipeline.csn.network import StreetNetwork

__all__ = [
    "Route",
    "edge_polyline",
    "max_turn",
    "path_polyline",
    "plan_route",
    "shortest_path",
    "turn_limited_path",
]

FloatArray = NDArray[np.float64]
KPH = 1.0 / 3.6  # km/h -> m/s
_TURN_REACH_M = 5.0  # edge directions at a node are measured over this distance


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


_TABLES: weakref.WeakKeyDictionary[nx.MultiDiGraph, dict[tuple[int, int], _EdgeInfo]] = (
    weakref.WeakKeyDictionary()
)


@dataclass(frozen=True)
class _EdgeInfo:
    cost: float  # travel time (s) of the fastest parallel edge
    head: float  # heading (rad) leaving u
    tail: float  # heading (rad) arriving at v
    inner: float  # sharpest turn (rad) inside the edge geometry


def _direction(pts: FloatArray, reach: float) -> float:
    """Heading from pts[0] to the point ``reach`` metres along the polyline (or its end)."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.cumsum(seg)
    k = int(min(np.searchsorted(cum, reach), len(seg) - 1))
    d = pts[k + 1] - pts[0]
    if np.hypot(*d) < 1e-9:
        d = pts[-1] - pts[0]
    return float(np.arctan2(d[1], d[0]))


def _edge_table(graph: nx.MultiDiGraph) -> dict[tuple[int, int], _EdgeInfo]:
    table = _TABLES.get(graph)
    if table is None:
        table = {}
        for u, v in {(u, v) for u, v in graph.edges() if u != v}:
            data = _best_edge(graph, u, v)
            pts = edge_polyline(graph, u, v, data)
            keep = np.concatenate((np.hypot(*np.diff(pts, axis=0).T) > 1e-9, [True]))
            pts = pts[keep]
            if pts.shape[0] < 2:
                continue
            table[(u, v)] = _EdgeInfo(
                cost=float(data.get("travel_time", data.get("length", 1.0))),
                head=_direction(pts, _TURN_REACH_M),
                tail=_direction(pts[::-1], _TURN_REACH_M) + np.pi,
                inner=max_turn(pts),
            )
        _TABLES[graph] = table
    return table


def _turn(a: float, b: float) -> float:
    return abs(float(np.mod(b - a + np.pi, 2 * np.pi) - np.pi))


_ALIVE: weakref.WeakKeyDictionary[nx.MultiDiGraph, dict[float, frozenset[tuple[int, int]]]] = (
    weakref.WeakKeyDictionary()
)


def drivable_edges(
    graph: nx.MultiDiGraph, max_turn_deg: float = 120.0
) -> frozenset[tuple[int, int]]:
    """Edges ``(u, v)`` on which a car can drive on forever without sharp turns.

    The edges form the largest strongly connected component of the transition graph whose
    arcs are the turns ``(u, v) -> (v, w)`` of at most ``max_turn_deg`` (no U-turns), edges
    with a sharper bend inside their geometry excluded. Cached per graph.
    """
    per_graph = _ALIVE.setdefault(graph, {})
    key = float(max_turn_deg)
    if key in per_graph:
        return per_graph[key]
    table = _edge_table(graph)
    limit = np.radians(max_turn_deg)
    trans = nx.DiGraph()
    for (u, v), info in table.items():
        if info.inner > limit:
            continue
        trans.add_node((u, v))
        for w in graph.successors(v):
            nxt = table.get((v, w))
            if (
                nxt is not None
                and w != u
                and nxt.inner <= limit
                and _turn(info.tail, nxt.head) <= limit
            ):
                trans.add_edge((u, v), (v, w))
    comps = list(nx.strongly_connected_components(trans)) if trans.number_of_nodes() else []
    alive = frozenset(max(comps, key=len)) if comps else frozenset()
    per_graph[key] = alive
    return alive


def turn_limited_path(
    graph: nx.MultiDiGraph,
    origin: int,
    destination: int,
    *,
    max_turn_deg: float = 120.0,
    arrival_heading: float | None = None,
) -> list[int]:
    """Fastest node path that never turns by more than ``max_turn_deg`` at a node.

    Dijkstra over directed edges (states) whose transitions ``(u, v) -> (v, w)`` are allowed only
    if the heading change at ``v`` (measured over the first/last ``5 m`` of the edges) is at most
    ``max_turn_deg``; edges with a sharper bend inside their own geometry are not used either.
    ``arrival_heading`` (rad) constrains the first edge the same way (the previous leg's final
    heading), which also forbids U-turns at leg junctions. Only edges in the largest strongly
    connected set of edge-to-edge transitions are used (:func:`drivable_edges`), so a leg never
    ends where the next one would have to start with a hairpin.

    Raises
    ------
    RouteError
        If either node is not in the graph or no such path exists.
    """
    for node in (origin, destination):
        if node not in graph:
            raise RouteError(f"node {node} is not in the street network")
    if origin == destination:
        raise RouteError(f"origin and destination are the same node {origin}")
    table = _edge_table(graph)
    limit = np.radians(max_turn_deg)
    alive = drivable_edges(graph, max_turn_deg)
    dist: dict[tuple[int, int], float] = {}
    parent: dict[tuple[int, int], tuple[int, int] | None] = {}
    heap: list[tuple[float, int, tuple[int, int]]] = []
    count = 0
    for w in graph.successors(origin):
        info = table.get((origin, w))
        if info is None or (origin, w) not in alive:
            continue
        if arrival_heading is not None and _turn(arrival_heading, info.head) > limit:
            continue
        if info.cost < dist.get((origin, w), np.inf):
            dist[(origin, w)] = info.cost
            parent[(origin, w)] = None
            heapq.heappush(heap, (info.cost, count, (origin, w)))
            count += 1
    done: set[tuple[int, int]] = set()
    while heap:
        d, _, state = heapq.heappop(heap)
        if state in done:
            continue
        done.add(state)
        _u, v = state
        if v == destination:
            path = [v]
            cur: tuple[int, int] | None = state
            while cur is not None:
                path.append(cur[0])
                cur = parent[cur]
            return path[::-1]
        tail = table[state].tail
        for w in graph.successors(v):
            nxt = (v, w)
            info = table.get(nxt)
            if info is None or nxt in done or nxt not in alive or _turn(tail, info.head) > limit:
                continue
            nd = d + info.cost
            if nd < dist.get(nxt, np.inf):
                dist[nxt] = nd
                parent[nxt] = state
                heapq.heappush(heap, (nd, count, nxt))
                count += 1
    raise RouteError(
        f"no drivable path from node {origin} to node {destination} without turns sharper than "
        f"{max_turn_deg:g} deg"
    )


def max_turn(xy: FloatArray) -> float:
    """Largest heading change (rad, in [0, pi]) at the vertices of a polyline."""
    d = np.diff(np.asarray(xy, dtype=np.float64), axis=0)
    d = d[np.hypot(d[:, 0], d[:, 1]) > 1e-9]
    if d.shape[0] < 2:
        return 0.0
    theta = np.arctan2(d[:, 1], d[:, 0])
    turn = np.abs(np.mod(np.diff(theta) + np.pi, 2 * np.pi) - np.pi)
    return float(turn.max())


def _candidates(graph: nx.MultiDiGraph, max_turn_deg: float) -> list[int]:
    alive = drivable_edges(graph, max_turn_deg)
    ends = {v for _, v in alive}
    nodes = [n for n in graph.nodes if n in ends] or list(graph.nodes)
    inter = [n for n in nodes if len(set(graph.predecessors(n)) | set(graph.successors(n))) >= 3]
    return inter if len(inter) >= 2 else nodes


def plan_route(
    net: StreetNetwork,
    length_m: float,
    rng: np.random.Generator,
    *,
    trim: bool = True,
    max_turn_deg: float = 120.0,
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
    max_turn_deg:
        Largest turn at a node, also at leg junctions (see :func:`turn_limited_path`); hairpins
        cannot be driven by a car (turning radius ~4 m) without leaving the road centreline by
        several metres. If no leg from the current node satisfies it, the plain fastest path
        (without a U-turn onto the arrival edge) is used.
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
    cand = _candidates(graph, max_turn_deg)
    if len(cand) < 2:
        raise RouteError(
            f"{net.name}: the street network has fewer than two nodes to route between"
        )
    current = cand[int(rng.integers(len(cand)))]
    nodes: list[int] = [current]
    arrival: float | None = None  # heading (rad) at the end of the route so far
    total = 0.0
    legs = 0
    while total < length_m:
        path: list[int] | None = None
        last_error: RouteError | None = None
        for _attempt in range(max_tries):
            dest = cand[int(rng.integers(len(cand)))]
            if dest == current:
                continue
            try:
                path = turn_limited_path(
                    graph, current, dest, max_turn_deg=max_turn_deg, arrival_heading=arrival
                )
                break
            except RouteError as exc:
                last_error = exc
        if path is None:  # no turn-limited leg: fall back to the plain fastest path
            forbid = (nodes[-1], nodes[-2]) if len(nodes) >= 2 else None
            for _ in range(max_tries):
                dest = cand[int(rng.integers(len(cand)))]
                if dest == current:
                    continue
                try:
                    path = shortest_path(graph, current, dest, forbid=forbid)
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
        arrival = _edge_table(graph)[(path[-2], path[-1])].tail
        current = path[-1]
        legs += 1
    xy, lim = path_polyline(graph, nodes)
    if trim:
        xy, lim = _trim(xy, lim, length_m)
    return Route(xy=xy, speed_limit=lim, nodes=nodes, legs=legs)


def trim_route(route: Route, length_m: float) -> Route:
    """The first ``length_m`` metres of a route (the whole route if it is shorter)."""
    xy, lim = _trim(route.xy, route.speed_limit, length_m)
    return Route(xy=xy, speed_limit=lim, nodes=list(route.nodes), legs=route.legs)


def _trim(xy: FloatArray, lim: FloatArray, length_m: float) -> tuple[FloatArray, FloatArray]:
    """Cut a polyline at arc length ``length_m`` (interpolating the new end point)."""
    cum = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))))
    if cum[-1] <= length_m:
        return xy, lim
    k = int(np.searchsorted(cum, length_m, side="left"))  # cum[k-1] < length_m <= cum[k]
    f = (length_m - cum[k - 1]) / (cum[k] - cum[k - 1])
    end = xy[k - 1] + f * (xy[k] - xy[k - 1])
    return np.vstack((xy[:k], end)), np.concatenate((lim[:k], lim[k - 1 : k]))
