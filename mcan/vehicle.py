"""Kinematic bicycle vehicle with pure-pursuit steering and a speed-limit-following controller.

This is the vehicle of the City Scale Navigation (CSN) simulator. It is pure numpy (the
per-substep loop is compiled with numba) and knows nothing about maps: it receives a route as a
polyline in metres plus the speed limit along it and returns the simulated track.

Model
-----
* **Bicycle model** (reference point = rear axle, wheelbase ``L``)::

      x'   = v cos(yaw)
      y'   = v sin(yaw)
      yaw' = v tan(delta) / L

  integrated with a midpoint (RK2) rule over physics substeps of ``BicycleParams.substep``
  seconds (the output step ``dt`` is split into an integer number of equal substeps).
* **Steering**: pure pursuit towards the route point ``lookahead_min + lookahead_time * v``
  metres ahead of the vehicle's projection on the route, ``delta = atan(2 L sin(alpha) / l_d)``,
  clipped to ``+-max_steer`` and rate-limited to ``max_steer_rate``.
* **Speed**: an offline speed profile along the route is the minimum of the road's speed limit,
  ``max_speed`` and the curvature limit ``sqrt(max_lateral_accel / |kappa|)`` (curvature
  measured as the heading change over ``+-curvature_window`` metres, so polyline corners count
  as real turns). A backward pass makes the vehicle brake ahead of corners and slower roads
  within ``max_decel``; a forward pass limits acceleration to ``max_accel``; the profile starts
  and ends at rest. In the loop a first-order controller follows the profile a short distance
  ahead (``speed_time_constant``), with the acceleration clipped to ``[-max_decel, max_accel]``.

Recorded odometry
-----------------
:func:`chord_odometry` turns the sampled positions (one per output step) into per-step
``v`` (m/step) and ``w`` (rad/step) exactly like :func:`mcan.io.kitti.drive_from_poses`: ``v_k``
is the length of the chord from pose ``k`` to ``k + 1``, the heading of step ``k`` is the chord's
direction (the last heading is kept while standing still) and ``w_k`` the wrapped heading change.
Integrating them with :func:`mcan.drive.integrate` reproduces the sampled positions to rounding
(~1e-9 m over 10 km). The vehicle's physical yaw differs slightly from the chord heading and is
returned separately.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mcan.drive import wrap_angle
from mcan.errors import ConfigError, TrajectoryError

FloatArray = NDArray[np.float64]

__all__ = [
    "BicycleParams",
    "VehicleTrace",
    "chord_odometry",
    "drive_route",
    "resample_polyline",
    "speed_profile",
]


@dataclass(frozen=True)
class BicycleParams:
    """Parameters of the simulated car, its controllers and the physics integration.

    Attributes
    ----------
    wheelbase:
        Distance between the axles (m).
    max_steer:
        Largest front-wheel steering angle (rad); 0.61 rad = 35 deg, a turning radius of
        ``wheelbase / tan(max_steer)`` = 3.9 m at the rear axle.
    max_steer_rate:
        Largest steering-angle rate (rad/s).
    max_accel:
        Largest longitudinal acceleration (m/s^2).
    max_decel:
        Largest braking deceleration (m/s^2, positive).
    max_lateral_accel:
        Largest lateral acceleration allowed in curves (m/s^2); sets the corner speeds.
    max_speed:
        Hard speed cap (m/s); 20 m/s keeps a 1 s step inside the paper's 0-20 m/step range.
    substep:
        Physics substep (s); each output step is split into ``ceil(dt / substep)`` substeps.
    lookahead_min, lookahead_time:
        Pure-pursuit look-ahead distance ``lookahead_min + lookahead_time * v`` (m, s).
    speed_time_constant:
        Time constant of the speed controller (s); it also sets how far ahead along the
        route the profile is read (``v * speed_time_constant``, at least 2 m).
    path_resolution:
        Spacing (m) of the uniformly resampled route used by the controllers.
    curvature_window:
        Half-width (m) of the arc window over which route curvature is measured.
    speed_jitter:
        Driver variability: each drive cruises at a factor drawn uniformly from
        ``[1 - speed_jitter, 1]`` of the speed profile (needs an ``rng``; 0 = off).
    """

    wheelbase: float = 2.7
    max_steer: float = 0.61
    max_steer_rate: float = 1.2
    max_accel: float = 2.0
    max_decel: float = 3.5
    max_lateral_accel: float = 2.5
    max_speed: float = 20.0
    substep: float = 0.05
    lookahead_min: float = 3.0
    lookahead_time: float = 0.5
    speed_time_constant: float = 0.5
    path_resolution: float = 0.5
    curvature_window: float = 5.0
    speed_jitter: float = 0.0

    def __post_init__(self) -> None:
        positive = (
            "wheelbase",
            "max_steer",
            "max_steer_rate",
            "max_accel",
            "max_decel",
            "max_lateral_accel",
            "max_speed",
            "substep",
            "lookahead_min",
            "speed_time_constant",
            "path_resolution",
            "curvature_window",
        )
        for key in positive:
            val = getattr(self, key)
            if not (isinstance(val, int | float) and math.isfinite(val) and val > 0):
                raise ConfigError(
                    f"BicycleParams.{key} must be a positive finite number, got {val!r}"
                )
        if self.max_steer >= math.pi / 2:
            raise ConfigError(
                f"BicycleParams.max_steer must be below pi/2 rad, got {self.max_steer}"
            )
        if not (math.isfinite(self.lookahead_time) and self.lookahead_time >= 0):
            raise ConfigError(
                f"BicycleParams.lookahead_time must be >= 0, got {self.lookahead_time}"
            )
        if not (0.0 <= self.speed_jitter < 1.0):
            raise ConfigError(
                f"BicycleParams.speed_jitter must be in [0, 1), got {self.speed_jitter}"
            )

    @property
    def min_turn_radius(self) -> float:
        """Smallest turning radius of the rear axle (m)."""
        return self.wheelbase / math.tan(self.max_steer)


@dataclass(frozen=True)
class VehicleTrace:
    """The simulated track, sampled once per output step.

    Attributes
    ----------
    dt:
        Output step (s).
    positions:
        Rear-axle positions (m), shape ``(T + 1, 2)``; row 0 is the start.
    yaw:
        Physical yaw of the car (rad, unwrapped), shape ``(T + 1,)``.
    speed:
        Instantaneous speed at each sample (m/s), shape ``(T + 1,)``.
    steer:
        Steering angle at each sample (rad), shape ``(T + 1,)``.
    arc:
        Arc length of the vehicle's projection on the route (m), shape ``(T + 1,)``.
    speed_limit:
        Road speed limit at that projection (m/s), shape ``(T + 1,)``.
    cross_track:
        Largest distance from the route (m) over the substeps of the preceding step (row 0:
        at the start), shape ``(T + 1,)``.
    max_speed:
        Largest instantaneous speed (m/s) within each step, shape ``(T,)``.
    max_excess:
        Largest ``speed - speed_limit`` (m/s) within each step, shape ``(T,)``.
    route_length:
        Length of the followed route (m).
    """

    dt: float
    positions: FloatArray
    yaw: FloatArray
    speed: FloatArray
    steer: FloatArray
    arc: FloatArray
    speed_limit: FloatArray
    cross_track: FloatArray
    max_speed: FloatArray
    max_excess: FloatArray
    route_length: float

    @property
    def n_steps(self) -> int:
        """Number of output steps ``T``."""
        return int(self.positions.shape[0] - 1)


def resample_polyline(
    polyline: ArrayLike, values: ArrayLike, spacing: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Resample a polyline at a uniform arc-length spacing.

    Parameters
    ----------
    polyline:
        Vertices (m), shape ``(N, 2)``, ``N >= 2``. Repeated vertices are dropped.
    values:
        A value per vertex, shape ``(N,)``, holding for the segment that starts at that vertex
        (piecewise constant; the last entry is ignored).
    spacing:
        Target spacing (m); the actual spacing is ``length / ceil(length / spacing)``.

    Returns
    -------
    points, arc, vals:
        Resampled points ``(M, 2)``, their arc length ``(M,)`` (m, uniform, starting at 0 and
        ending at the polyline length) and the piecewise-constant value at each ``(M,)``.

    Raises
    ------
    TrajectoryError
        If the polyline has fewer than two distinct points or non-finite entries.
    """
    p = np.asarray(polyline, dtype=np.float64)
    vals_in = np.asarray(values, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
        raise TrajectoryError(f"route polyline must have shape (N >= 2, 2), got {p.shape}")
    if vals_in.shape != (p.shape[0],):
        raise TrajectoryError(
            f"speed limits must have one entry per route point ({p.shape[0]}), got {vals_in.shape}"
        )
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(vals_in))):
        raise TrajectoryError("route polyline or speed limits contain NaN or infinite values")
    seg = np.hypot(*np.diff(p, axis=0).T)
    keep = np.concatenate(([True], seg > 1e-9))
    p, vals_in = p[keep], vals_in[keep]
    if p.shape[0] < 2:
        raise TrajectoryError("route polyline has fewer than two distinct points")
    seg = np.hypot(*np.diff(p, axis=0).T)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    length = float(cum[-1])
    m = max(1, math.ceil(length / spacing))
    arc = np.linspace(0.0, length, m + 1)
    idx = np.clip(np.searchsorted(cum, arc, side="right") - 1, 0, seg.size - 1)
    frac = (arc - cum[idx]) / seg[idx]
    pts = p[idx] + frac[:, None] * (p[idx + 1] - p[idx])
    pts[-1] = p[-1]
    return pts, arc, vals_in[idx].copy()


def _curvature(points: FloatArray, spacing: float, window: float) -> FloatArray:
    """Unsigned curvature (1/m) of a uniformly resampled path over +-``window`` metres."""
    d = np.diff(points, axis=0)
    theta = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    theta = np.concatenate((theta, theta[-1:]))  # one heading per point
    k = max(1, round(window / spacing))
    n = theta.size
    i = np.arange(n)
    lo, hi = np.clip(i - k, 0, n - 1), np.clip(i + k, 0, n - 1)
    span = np.maximum((hi - lo) * spacing, spacing)
    return np.asarray(np.abs(theta[hi] - theta[lo]) / span, dtype=np.float64)


def _limit_accel(v: FloatArray, ds: float, a_acc: float, a_dec: float) -> FloatArray:
    """Backward (braking) and forward (acceleration) passes over a speed profile."""
    out = v.astype(np.float64).tolist()
    out[0] = 0.0
    out[-1] = 0.0
    two_dec, two_acc = 2.0 * a_dec * ds, 2.0 * a_acc * ds
    for i in range(len(out) - 2, -1, -1):  # brake ahead of slow zones
        cap = math.sqrt(out[i + 1] * out[i + 1] + two_dec)
        if out[i] > cap:
            out[i] = cap
    for i in range(1, len(out)):  # accelerate within limits
        cap = math.sqrt(out[i - 1] * out[i - 1] + two_acc)
        if out[i] > cap:
            out[i] = cap
    return np.asarray(out, dtype=np.float64)


def speed_profile(
    points: FloatArray, limits: FloatArray, spacing: float, params: BicycleParams
) -> FloatArray:
    """Feasible target speed (m/s) at each point of a uniformly resampled route.

    Parameters
    ----------
    points:
        Uniformly spaced route points (m), shape ``(M, 2)``.
    limits:
        Road speed limit at each point (m/s), shape ``(M,)``.
    spacing:
        Point spacing (m).
    params:
        Vehicle limits (``max_speed``, ``max_lateral_accel``, ``max_accel``, ``max_decel``).

    Returns
    -------
    numpy.ndarray
        The profile, shape ``(M,)``: 0 at both ends, never above the limit, the curvature speed
        or ``max_speed``, with braking/acceleration within ``max_decel``/``max_accel``.
    """
    kappa = _curvature(points, spacing, params.curvature_window)
    v_curve = np.sqrt(params.max_lateral_accel / np.maximum(kappa, 1e-9))
    v = np.minimum(np.minimum(limits, v_curve), params.max_speed)
    v = np.maximum(v, 0.0)
    return np.asarray(
        _limit_accel(v, spacing, params.max_accel, params.max_decel), dtype=np.float64
    )


@numba.njit(cache=True)
def _nearest_segment(
    px: FloatArray, py: FloatArray, x: float, y: float, j0: int, j1: int, best: float, bj: int, bt: float
) -> tuple[float, int, float]:
    """Closest point to ``(x, y)`` on segments ``j0 .. j1 - 1`` of a polyline, if closer than ``best``.

    Returns the squared distance (m^2), the segment index and the position along it (0-1).
    """
    for jj in range(j0, j1):
        sx = px[jj + 1] - px[jj]
        sy = py[jj + 1] - py[jj]
        t = ((x - px[jj]) * sx + (y - py[jj]) * sy) / (sx * sx + sy * sy)
        t = min(max(t, 0.0), 1.0)
        dx = px[jj] + t * sx - x
        dy = py[jj] + t * sy - y
        d2 = dx * dx + dy * dy
        if d2 < best:
            best = d2
            bj = jj
            bt = t
    return best, bj, bt


@numba.njit(cache=True)
def _simulate(
    px: FloatArray,
    py: FloatArray,
    vprof: FloatArray,
    vlim: FloatArray,
    ds: float,
    wheelbase: float,
    max_steer: float,
    max_steer_rate: float,
    a_acc: float,
    a_dec: float,
    vmax: float,
    h: float,
    n_sub: int,
    ld_min: float,
    ld_time: float,
    tau: float,
    max_out: int,
) -> tuple[FloatArray, FloatArray, bool]:  # pragma: no cover - compiled by numba
    """Substep loop: projection, pure pursuit, speed control, bicycle integration.

    Returns the per-output-step samples ``(x, y, yaw, v, steer, arc, limit)``, the per-step
    extremes ``(max cross-track, max speed, max speed - limit)`` and whether the car stopped
    at the end of the route.
    """
    n = px.size
    s_end = (n - 1) * ds
    out = np.zeros((max_out + 1, 7))
    ext = np.zeros((max_out + 1, 3))
    x = px[0]
    y = py[0]
    yaw = math.atan2(py[1] - py[0], px[1] - px[0])
    v = 0.0
    delta = 0.0
    j = 0
    s = 0.0
    out[0, 0] = x
    out[0, 1] = y
    out[0, 2] = yaw
    out[0, 6] = vlim[0]
    window = int((vmax * h + 2.0) / ds) + 4
    k = 0
    finished = False
    while k < max_out and not finished:
        cte_max = 0.0
        v_max = 0.0
        ex_max = -1e300
        for _ in range(n_sub):
            # --- projection on the route (forward local search) ---
            best, bj, bt = _nearest_segment(px, py, x, y, j, min(j + window, n - 1), 1e300, j, 0.0)
            if best > 64.0:  # lost the route (> 8 m): search 200 m ahead
                best, bj, bt = _nearest_segment(px, py, x, y, j, min(j + int(200.0 / ds), n - 1), best, bj, bt)
            j = bj
            s = (bj + bt) * ds
            cte = math.sqrt(best)
            # --- pure pursuit ---
            st = s + ld_min + ld_time * v
            if st > s_end:
                st = s_end
            fi = st / ds
            i0 = int(fi)
            if i0 >= n - 1:
                i0 = n - 2
            f = fi - i0
            tx = px[i0] + f * (px[i0 + 1] - px[i0])
            ty = py[i0] + f * (py[i0 + 1] - py[i0])
            ld = math.hypot(tx - x, ty - y)
            if ld > 1e-6:
                alpha = math.atan2(ty - y, tx - x) - yaw
                d_cmd = math.atan2(2.0 * wheelbase * math.sin(alpha), ld)
            else:
                d_cmd = delta
            if d_cmd > max_steer:
                d_cmd = max_steer
            elif d_cmd < -max_steer:
                d_cmd = -max_steer
            dmax = max_steer_rate * h
            if d_cmd - delta > dmax:
                delta += dmax
            elif d_cmd - delta < -dmax:
                delta -= dmax
            else:
                delta = d_cmd
            # --- speed controller ---
            lead = v * tau
            if lead < 2.0:
                lead = 2.0
            sa = s + lead
            if sa >= s_end:
                v_ref = 0.0
            else:
                fa = sa / ds
                ia = int(fa)
                fa -= ia
                v_ref = vprof[ia] + fa * (vprof[ia + 1] - vprof[ia])
            acc = (v_ref - v) / tau
            if sa >= s_end:
                acc = -a_dec  # final stop: brake fully (the profile already slowed the car)
            if acc > a_acc:
                acc = a_acc
            elif acc < -a_dec:
                acc = -a_dec
            v_new = v + acc * h
            if v_new < 0.0:
                v_new = 0.0
            elif v_new > vmax:
                v_new = vmax
            # --- midpoint integration of the bicycle model ---
            vm = 0.5 * (v + v_new)
            rate = vm * math.tan(delta) / wheelbase
            ym = yaw + 0.5 * rate * h
            x += vm * math.cos(ym) * h
            y += vm * math.sin(ym) * h
            yaw += rate * h
            v = v_new
            if cte > cte_max:
                cte_max = cte
            if v > v_max:
                v_max = v
            li = int(s / ds)
            if li > n - 1:
                li = n - 1
            ex = v - vlim[li]
            if ex > ex_max:
                ex_max = ex
            if v == 0.0 and sa >= s_end:
                finished = True
        k += 1
        out[k, 0] = x
        out[k, 1] = y
        out[k, 2] = yaw
        out[k, 3] = v
        out[k, 4] = delta
        out[k, 5] = s
        li = int(s / ds)
        if li > n - 1:
            li = n - 1
        out[k, 6] = vlim[li]
        ext[k, 0] = cte_max
        ext[k, 1] = v_max
        ext[k, 2] = ex_max
    return out[: k + 1], ext[: k + 1], finished


def drive_route(
    polyline: ArrayLike,
    speed_limits: ArrayLike,
    params: BicycleParams | None = None,
    dt: float = 1.0,
    rng: np.random.Generator | None = None,
) -> VehicleTrace:
    """Drive a car along a route, from rest at its first point to rest at its end.

    Parameters
    ----------
    polyline:
        Route vertices (m), shape ``(N, 2)``.
    speed_limits:
        Speed limit (m/s) of the segment starting at each vertex, shape ``(N,)``.
    params:
        Vehicle and controller parameters (default :class:`BicycleParams`).
    dt:
        Output step (s): one sample of the track every ``dt`` seconds.
    rng:
        Random generator, used only for ``params.speed_jitter``.

    Returns
    -------
    VehicleTrace
        The track sampled every ``dt`` seconds.

    Raises
    ------
    ConfigError
        If ``dt`` is not a positive finite number.
    TrajectoryError
        If the route is malformed or the car does not reach the end of the route.
    """
    params = params or BicycleParams()
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be a positive number of seconds, got {dt!r}")
    lim_in = np.asarray(speed_limits, dtype=np.float64)
    if lim_in.size and np.any(lim_in < 0):
        raise TrajectoryError("speed limits must be >= 0 m/s")
    pts, arc, lim = resample_polyline(polyline, lim_in, params.path_resolution)
    ds = float(arc[1] - arc[0])
    lim = np.minimum(lim, params.max_speed)
    prof = speed_profile(pts, lim, ds, params)
    if params.speed_jitter > 0:
        if rng is None:
            raise ConfigError("BicycleParams.speed_jitter > 0 needs a numpy Generator (rng)")
        prof = prof * float(rng.uniform(1.0 - params.speed_jitter, 1.0))
    n_sub = max(1, math.ceil(dt / params.substep - 1e-9))
    h = dt / n_sub
    length = float(arc[-1])
    # generous bound on the number of output steps: 1 m/s average plus a minute
    max_out = int(length / dt + 60.0 / dt) + 10
    out, ext, finished = _simulate(
        pts[:, 0].copy(),
        pts[:, 1].copy(),
        prof,
        lim,
        ds,
        params.wheelbase,
        params.max_steer,
        params.max_steer_rate,
        params.max_accel,
        params.max_decel,
        params.max_speed,
        h,
        n_sub,
        params.lookahead_min,
        params.lookahead_time,
        params.speed_time_constant,
        max_out,
    )
    if not finished:
        raise TrajectoryError(
            f"the vehicle did not reach the end of the {length:.0f} m route within {max_out} steps"
        )
    if out.shape[0] < 2:
        raise TrajectoryError("the simulated drive has no steps")
    return VehicleTrace(
        dt=float(dt),
        positions=np.ascontiguousarray(out[:, :2]),
        yaw=out[:, 2].copy(),
        speed=out[:, 3].copy(),
        steer=out[:, 4].copy(),
        arc=out[:, 5].copy(),
        speed_limit=out[:, 6].copy(),
        cross_track=ext[:, 0].copy(),
        max_speed=ext[1:, 1].copy(),
        max_excess=ext[1:, 2].copy(),
        route_length=length,
    )


def chord_odometry(positions: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per-step odometry from sampled positions (the KITTI reader's construction).

    Parameters
    ----------
    positions:
        Sampled positions (m), shape ``(T + 1, 2)``.

    Returns
    -------
    v, w, heading:
        ``v`` (m/step, shape ``(T,)``) is the chord length of each step, ``w`` (rad/step,
        ``(T,)``) the wrapped change of the chord heading and ``heading`` (rad, ``(T + 1,)``)
        the accumulated chord heading, starting with the direction of the first non-zero chord
        (so ``w[0] == 0``). While standing still the last heading is kept.
        :func:`mcan.drive.integrate` of ``v, w`` from ``(x0, y0, heading[0])`` reproduces the
        positions.

    Raises
    ------
    TrajectoryError
        If there are fewer than two positions or the vehicle never moves.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
        raise TrajectoryError(f"positions must have shape (T + 1 >= 2, 2), got {p.shape}")
    dx, dy = np.diff(p[:, 0]), np.diff(p[:, 1])
    v = np.hypot(dx, dy)
    raw = np.arctan2(dy, dx)
    moving = v > 0
    if not moving.any():
        raise TrajectoryError("the vehicle never moves; cannot derive a heading")
    idx = np.where(moving, np.arange(v.size), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.argmax(moving))
    step_heading = raw[idx]
    h0 = float(step_heading[0])
    w = wrap_angle(np.diff(np.concatenate(([h0], step_heading))))
    heading = h0 + np.concatenate(([0.0], np.cumsum(w)))
    return v, w, heading
