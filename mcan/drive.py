"""Drives: per-step odometry with ground truth, and the canonical dead-reckoning integrator.

Conventions (used everywhere in the project)
--------------------------------------------
* Units are metres and radians; ``v`` and ``w`` are *per step* (the paper's convention):
  ``v[t]`` is the distance travelled during step ``t`` (m/step) and ``w[t]`` the heading change
  during step ``t`` (rad/step). A drive knows its step length ``dt`` in seconds.
* Heading is counter-clockwise from +x.
* The canonical integrator (:func:`integrate`) applies, for every step ``t``::

      heading += w[t]
      x += v[t] * cos(heading)
      y += v[t] * sin(heading)

  i.e. the heading is turned first and the vehicle then moves along the new heading. The
  simulator's self-check, the paper-protocol ground truth, the KITTI readers and the tests all
  use this one function.
* A drive of ``T`` steps has ``T + 1`` poses: pose 0 is the start pose and pose ``t + 1`` is the
  pose after step ``t``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mcan.errors import TrajectoryError

FloatArray = NDArray[np.float64]

__all__ = ["Drive", "integrate", "validate_velocities", "wrap_angle"]


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Wrap angles (rad) to the half-open interval (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    out = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    out = np.where(out == -np.pi, np.pi, out)
    return np.asarray(out, dtype=np.float64)


def validate_velocities(v: ArrayLike, w: ArrayLike, *, what: str = "drive") -> tuple[FloatArray, FloatArray]:
    """Check a pair of per-step velocity arrays and return them as float64 vectors.

    Parameters
    ----------
    v, w:
        Signed forward distance (m/step; negative while reversing, moving backwards along the
        heading) and heading change (rad/step), one value per step.
    what:
        Name of the drive, used in error messages.

    Raises
    ------
    TrajectoryError
        If the arrays are empty, not one-dimensional, of different lengths, or contain NaN or
        infinite values. The message names the first bad step.
    """
    va = np.asarray(v, dtype=np.float64)
    wa = np.asarray(w, dtype=np.float64)
    if va.ndim != 1 or wa.ndim != 1:
        raise TrajectoryError(f"{what}: v and w must be 1-D arrays, got shapes {va.shape} and {wa.shape}")
    if va.shape != wa.shape:
        raise TrajectoryError(f"{what}: v has {va.size} steps but w has {wa.size}; they must match")
    if va.size == 0:
        raise TrajectoryError(f"{what}: the drive is empty (0 steps)")
    for name, arr in (("v", va), ("w", wa)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise TrajectoryError(f"{what}: {name}[{bad[0]}] = {arr[bad[0]]} is not finite (step {bad[0]})")
    return va, wa


def integrate(
    v: ArrayLike,
    w: ArrayLike,
    *,
    x0: float = 0.0,
    y0: float = 0.0,
    heading0: float = 0.0,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Dead-reckon a drive with the canonical integrator (turn first, then move).

    Parameters
    ----------
    v:
        Signed forward distance per step (m/step, negative while reversing), shape ``(T,)``.
    w:
        Heading change per step (rad/step), shape ``(T,)``.
    x0, y0, heading0:
        Start pose (m, m, rad).

    Returns
    -------
    x, y, heading:
        Arrays of shape ``(T + 1,)``: the start pose followed by the pose after each step.
        ``heading`` is the accumulated (unwrapped) heading in radians.
    """
    va, wa = validate_velocities(v, w, what="integrate")
    heading = heading0 + np.concatenate(([0.0], np.cumsum(wa)))
    x = x0 + np.concatenate(([0.0], np.cumsum(va * np.cos(heading[1:]))))
    y = y0 + np.concatenate(([0.0], np.cumsum(va * np.sin(heading[1:]))))
    return x, y, heading


@dataclass(frozen=True)
class Drive:
    """One drive: per-step odometry plus the ground-truth poses.

    Attributes
    ----------
    v:
        Signed forward distance per step (m/step), shape ``(T,)``: negative while the vehicle
        reverses (it moves backwards along its heading, which keeps pointing where the body
        points).
    w:
        Heading change per step (rad/step), shape ``(T,)``.
    x, y:
        Ground-truth position (m), shape ``(T + 1,)``; index 0 is the start.
    heading:
        Ground-truth heading (rad, counter-clockwise from +x), shape ``(T + 1,)``.
    dt:
        Step length in seconds.
    name:
        Identifier of the drive (e.g. ``"kitti/00"`` or ``"Berlin/3"``).
    meta:
        Free-form metadata (city, seed, source file, ...); values must be JSON-serialisable.
    """

    v: FloatArray
    w: FloatArray
    x: FloatArray
    y: FloatArray
    heading: FloatArray
    dt: float = 1.0
    name: str = "drive"
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        v, w = validate_velocities(self.v, self.w, what=self.name)
        n = v.size + 1
        arrays = {}
        for key in ("x", "y", "heading"):
            arr = np.asarray(getattr(self, key), dtype=np.float64)
            if arr.shape != (n,):
                raise TrajectoryError(
                    f"{self.name}: {key} must have T + 1 = {n} entries (start pose + one per step), "
                    f"got shape {arr.shape}"
                )
            bad = np.flatnonzero(~np.isfinite(arr))
            if bad.size:
                raise TrajectoryError(f"{self.name}: {key}[{bad[0]}] is not finite")
            arrays[key] = arr
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise TrajectoryError(f"{self.name}: dt must be a positive number of seconds, got {self.dt}")
        object.__setattr__(self, "v", v)
        object.__setattr__(self, "w", w)
        for key, arr in arrays.items():
            object.__setattr__(self, key, arr)

    @classmethod
    def from_velocities(
        cls,
        v: ArrayLike,
        w: ArrayLike,
        *,
        x0: float = 0.0,
        y0: float = 0.0,
        heading0: float = 0.0,
        dt: float = 1.0,
        name: str = "drive",
        meta: dict[str, Any] | None = None,
    ) -> Drive:
        """Build a drive whose ground truth is the canonical integration of ``v`` and ``w``."""
        x, y, h = integrate(v, w, x0=x0, y0=y0, heading0=heading0)
        return cls(np.asarray(v, float), np.asarray(w, float), x, y, h, dt=dt, name=name, meta=dict(meta or {}))

    @property
    def n_steps(self) -> int:
        """Number of steps ``T``."""
        return int(self.v.size)

    @property
    def distance(self) -> float:
        """Distance travelled (m): the sum of the per-step distances, reversing included."""
        return float(np.abs(self.v).sum())

    @property
    def xy(self) -> FloatArray:
        """Ground-truth positions as an array of shape ``(T + 1, 2)``."""
        return np.column_stack((self.x, self.y))

    def head(self, n_steps: int) -> Drive:
        """The first ``n_steps`` steps of the drive (and their ``n_steps + 1`` poses)."""
        n = max(1, min(int(n_steps), self.n_steps))
        return Drive(
            self.v[:n], self.w[:n], self.x[: n + 1], self.y[: n + 1], self.heading[: n + 1],
            dt=self.dt, name=self.name, meta=dict(self.meta),
        )
