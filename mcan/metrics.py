"""Trajectory error metrics.

Two families are provided:

* the **paper's ATE/m** (Table I): ``(RMSE_x + RMSE_y) / distance travelled``, the sum of the
  per-axis root-mean-square errors, with no alignment, divided by the ground-truth distance.
  It is what the paper reports and what we compare to its numbers;
* the **standard ATE** (as in evo / Zhang & Scaramuzza 2018): the RMSE of the Euclidean
  position error after an explicit alignment: ``"none"``, ``"origin"`` (translate so the first
  poses coincide) or ``"se2"`` (the least-squares rotation + translation of Umeyama 1991),
  plus ATE per metre, the maximum error and the error over time.

Positions are arrays of shape ``(T, 2)`` in metres, estimate and ground truth paired by index.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mcan.errors import TrajectoryError

FloatArray = NDArray[np.float64]

__all__ = [
    "Alignment",
    "TrajectoryErrors",
    "align",
    "ate",
    "evaluate",
    "paper_ate_per_m",
    "path_length",
    "position_errors",
    "segment_errors",
    "umeyama_se2",
]


class Alignment(StrEnum):
    """How the estimate is aligned to the ground truth before the standard ATE."""

    NONE = "none"
    ORIGIN = "origin"
    SE2 = "se2"


def _pair(gt: ArrayLike, est: ArrayLike) -> tuple[FloatArray, FloatArray]:
    g = np.asarray(gt, dtype=np.float64)
    e = np.asarray(est, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != 2 or g.shape != e.shape:
        raise TrajectoryError(f"metrics: ground truth {g.shape} and estimate {e.shape} must both be (T, 2)")
    if g.shape[0] == 0:
        raise TrajectoryError("metrics: empty trajectories")
    for name, a in (("ground truth", g), ("estimate", e)):
        if not np.all(np.isfinite(a)):
            raise TrajectoryError(f"metrics: the {name} contains NaN or infinite values (first at row "
                                  f"{int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])})")
    return g, e


def path_length(xy: ArrayLike) -> float:
    """Length (m) of a polyline of shape ``(T, 2)``."""
    p = np.asarray(xy, dtype=np.float64)
    return float(np.hypot(*np.diff(p, axis=0).T).sum()) if len(p) > 1 else 0.0


def umeyama_se2(src: ArrayLike, dst: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Least-squares rigid transform ``dst ~ R @ src + t`` in the plane (Umeyama 1991, no scale).

    Returns
    -------
    R, t:
        Rotation ``(2, 2)`` and translation ``(2,)``.
    """
    d, s = _pair(dst, src)
    mu_s, mu_d = s.mean(axis=0), d.mean(axis=0)
    cov = (d - mu_d).T @ (s - mu_s) / len(s)
    u, _, vt = np.linalg.svd(cov)
    sign = np.eye(2)
    sign[1, 1] = 1.0 if np.linalg.det(u) * np.linalg.det(vt) >= 0 else -1.0
    rot = u @ sign @ vt
    return rot, mu_d - rot @ mu_s


def align(gt: ArrayLike, est: ArrayLike, alignment: Alignment | str = Alignment.NONE) -> FloatArray:
    """The estimate aligned to the ground truth (see :class:`Alignment`)."""
    g, e = _pair(gt, est)
    mode = Alignment(alignment)
    if mode is Alignment.NONE:
        return e.copy()
    if mode is Alignment.ORIGIN:
        return np.asarray(e - e[0] + g[0])
    rot, t = umeyama_se2(e, g)
    return np.asarray(e @ rot.T + t)


def position_errors(gt: ArrayLike, est: ArrayLike, alignment: Alignment | str = Alignment.NONE) -> FloatArray:
    """Euclidean position error (m) at every pose after alignment, shape ``(T,)``."""
    g, _ = _pair(gt, est)
    a = align(gt, est, alignment)
    return np.asarray(np.hypot(*(a - g).T))


def ate(gt: ArrayLike, est: ArrayLike, alignment: Alignment | str = Alignment.NONE) -> float:
    """Standard ATE (m): RMSE of the Euclidean position error after alignment."""
    err = position_errors(gt, est, alignment)
    return float(np.sqrt(np.mean(err**2)))


def paper_ate_per_m(gt: ArrayLike, est: ArrayLike, distance: float | None = None) -> float:
    """The paper's ATE per metre (Table I): ``(RMSE_x + RMSE_y) / distance``, no alignment.

    Parameters
    ----------
    gt, est:
        Positions ``(T, 2)`` (m).
    distance:
        Distance travelled (m); defaults to the ground-truth path length.
    """
    g, e = _pair(gt, est)
    dist = path_length(g) if distance is None else float(distance)
    if not dist > 0:
        raise TrajectoryError(f"metrics: the distance travelled must be > 0 for a per-metre error, got {dist}")
    rmse = np.sqrt(np.mean((e - g) ** 2, axis=0))
    return float((rmse[0] + rmse[1]) / dist)


def segment_errors(gt: ArrayLike, est: ArrayLike, segment_length: float) -> FloatArray:
    """Standard ATE (m, SE(2)-aligned) within consecutive segments of ``segment_length`` metres.

    Each segment is aligned on its own, so the error does not accumulate across segments (the
    paper's Fig. 8). Segments shorter than 3 poses are skipped.
    """
    g, e = _pair(gt, est)
    if not segment_length > 0:
        raise TrajectoryError(f"metrics: segment_length must be > 0, got {segment_length}")
    cum = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(g, axis=0).T))))
    seg_id = np.floor(cum / segment_length).astype(int)
    out = []
    for k in np.unique(seg_id):
        idx = np.flatnonzero(seg_id == k)
        if idx.size >= 3:
            out.append(ate(g[idx], e[idx], Alignment.SE2))
    return np.asarray(out, dtype=np.float64)


@dataclass(frozen=True)
class TrajectoryErrors:
    """All scores of one estimate against its ground truth (metres unless stated)."""

    paper_ate_per_m: float
    ate: float
    ate_origin: float
    ate_se2: float
    ate_per_m: float
    max_error: float
    final_error: float
    distance: float
    n_poses: int

    def to_dict(self) -> dict[str, Any]:
        """As a plain dict of floats and ints."""
        return asdict(self)


def evaluate(gt: ArrayLike, est: ArrayLike, *, distance: float | None = None) -> TrajectoryErrors:
    """Every metric of this module for one trajectory pair."""
    g, e = _pair(gt, est)
    dist = path_length(g) if distance is None else float(distance)
    if not dist > 0:
        raise TrajectoryError(f"metrics: the distance travelled must be > 0 for per-metre errors, got {dist}")
    err = position_errors(g, e)
    a = float(np.sqrt(np.mean(err**2)))
    return TrajectoryErrors(
        paper_ate_per_m=paper_ate_per_m(g, e, dist),
        ate=a,
        ate_origin=ate(g, e, Alignment.ORIGIN),
        ate_se2=ate(g, e, Alignment.SE2),
        ate_per_m=a / dist,
        max_error=float(err.max()),
        final_error=float(err[-1]),
        distance=dist,
        n_poses=len(g),
    )
