"""Time-stamped odometry -> per-step ``v``, ``w``: the arithmetic behind the ROS 2 bag and CSV readers.

Pure numpy, no file format: the readers in ``pipeline/sources/`` parse messages or rows into
arrays and hand them here.

Steps of a stamped drive
------------------------
Odometry arrives as ``N + 1`` samples at stamps ``t_0 < t_1 < ... < t_N`` (seconds, irregular
intervals allowed). Step ``k`` is the interval ``[t_k, t_{k+1}]``, so the drive has ``N`` steps
and ``N + 1`` poses, pose ``k`` at ``t_k`` (row 0 of the drive table is the start pose at
``t_0``). For the tracker, whose inputs are per step (:mod:`mcan.drive`):

* ``v_k`` is the distance travelled during step ``k`` (m): the integral of the forward speed
  over ``[t_k, t_{k+1}]``;
* ``w_k`` is the heading change during step ``k`` (rad): the integral of the yaw rate over
  the same interval.

From a twist (``linear.x`` m/s, ``angular.z`` rad/s, one sample per stamp) the integral
follows one of three rules (:data:`TWIST_RULES`), with ``dt_k = t_{k+1} - t_k``:

* ``trapezoid`` (samples are instantaneous velocities, linear in between):
  ``v_k = (s_k + s_{k+1}) / 2 * dt_k``;
* ``previous`` (each sample holds until the next stamp): ``v_k = s_k * dt_k``;
* ``next`` (each sample is the mean velocity over the interval that ends at its stamp, as
  wheel-odometry drivers that difference encoder counts publish it): ``v_k = s_{k+1} * dt_k``.

From positions (pose differences) the KITTI convention applies: ``v_k = |p_{k+1} - p_k|``, the
heading of a step is the direction of its displacement (the last heading is kept while
standing still), ``w_k`` is the change of that heading wrapped to (-pi, pi].

Reversing
---------
``v`` is signed: a step with a negative forward displacement (the robot reversing) is fed as
``v_k < 0``, and the tracker moves its bump backwards along the heading, which stays the body
heading. A tiny negative speed (encoder jitter of a few mm/s) is then a tiny step backwards,
never a turn. From positions alone the body heading is unknown and the KITTI convention (the
direction of motion) holds; given the body yaw of each pose, :func:`steps_from_positions`
signs each step by the body's facing, so reversing is reversing there too.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mcan.drive import wrap_angle
from mcan.errors import DataFormatError

FloatArray = NDArray[np.float64]

__all__ = [
    "TWIST_RULES",
    "check_stamps",
    "interpolate_poses",
    "steps_from_positions",
    "steps_from_twist",
    "yaw_from_quaternion",
]

#: Integration rules of a twist over a step (see the module docstring).
TWIST_RULES: tuple[str, ...] = ("trapezoid", "previous", "next")


def check_stamps(t: ArrayLike, *, max_gap: float | None = None, what: str = "odometry",
                 item: str = "sample", limit_name: str = "the limit") -> FloatArray:
    """Check that stamps (s) are finite, strictly increasing and without gaps over ``max_gap``.

    Parameters
    ----------
    t:
        Stamps in seconds, one per sample, in the order they were read.
    max_gap:
        Longest allowed interval between consecutive stamps (s); ``None`` disables the check.
    what:
        Name of the series, used in the messages (e.g. ``"bag run1, topic /odom"``).
    item:
        What one sample is called in the messages (``"message"``, ``"row"``).
    limit_name:
        What the gap limit is called in the messages (e.g. the config key that sets it).

    Returns
    -------
    The stamps as a float64 vector.

    Raises
    ------
    DataFormatError
        Fewer than two samples, a non-finite stamp, a stamp earlier than its predecessor
        (non-monotonic), two equal stamps (duplicate) or a gap longer than ``max_gap``; the
        message names the sample indices and their times.
    """
    ta = np.asarray(t, dtype=np.float64)
    if ta.ndim != 1 or ta.size < 2:
        raise DataFormatError(f"{what}: needs at least 2 time-stamped samples to make one step, found {ta.size}")

    def at(i: int) -> str:
        return f"t = {ta[i]:.9g} s"

    bad = np.flatnonzero(~np.isfinite(ta))
    if bad.size:
        raise DataFormatError(f"{what}: {item} {bad[0]} has a non-finite time stamp ({ta[bad[0]]})")
    d = np.diff(ta)
    back = np.flatnonzero(d < 0)
    if back.size:
        i = int(back[0])
        raise DataFormatError(f"{what}: time stamps are not monotonic: {item} {i + 1} ({at(i + 1)}) comes after "
                              f"{item} {i} ({at(i)}), {-d[i]:.6g} s earlier")
    dup = np.flatnonzero(d == 0)
    if dup.size:
        i = int(dup[0])
        raise DataFormatError(f"{what}: duplicate time stamp: {item}s {i} and {i + 1} are both at {at(i)} "
                              f"({dup.size} duplicate(s) in all)")
    if max_gap is not None:
        gap = np.flatnonzero(d > max_gap)
        if gap.size:
            i = int(gap[0])
            raise DataFormatError(
                f"{what}: gap of {d[i]:.6g} s between {item} {i} ({at(i)}) and {item} {i + 1} ({at(i + 1)}) "
                f"is longer than {limit_name} = {max_gap:g} s ({gap.size} such gap(s); raise it to accept them)")
    return ta


def _integrate_samples(rate: FloatArray, dt: FloatArray, rule: str) -> FloatArray:
    if rule == "trapezoid":
        return np.asarray(0.5 * (rate[:-1] + rate[1:]) * dt, dtype=np.float64)
    if rule == "previous":
        return np.asarray(rate[:-1] * dt, dtype=np.float64)
    if rule == "next":
        return np.asarray(rate[1:] * dt, dtype=np.float64)
    raise DataFormatError(f"unknown twist integration rule {rule!r}; use one of {list(TWIST_RULES)}")


def steps_from_twist(t: ArrayLike, speed: ArrayLike, yaw_rate: ArrayLike, *, rule: str = "trapezoid"
                     ) -> tuple[FloatArray, FloatArray, int]:
    """Per-step ``v`` (m) and ``w`` (rad) from twist samples at stamps ``t`` (s).

    Parameters
    ----------
    t:
        Stamps (s), strictly increasing (see :func:`check_stamps`), shape ``(N + 1,)``.
    speed:
        Forward speed ``linear.x`` (m/s) at each stamp; negative while reversing.
    yaw_rate:
        Yaw rate ``angular.z`` (rad/s, counter-clockwise) at each stamp.
    rule:
        One of :data:`TWIST_RULES` (module docstring).

    Returns
    -------
    v, w, n_reversing:
        ``v`` (m/step, signed: negative while reversing) and ``w`` (rad/step, wrapped to
        (-pi, pi]), shape ``(N,)``, and the number of steps with ``v < 0``.
    """
    ta = np.asarray(t, dtype=np.float64)
    s = np.asarray(speed, dtype=np.float64)
    r = np.asarray(yaw_rate, dtype=np.float64)
    if s.shape != ta.shape or r.shape != ta.shape:
        raise DataFormatError(f"twist: {ta.size} stamps but {s.size} speeds and {r.size} yaw rates")
    for name, arr in (("speed", s), ("yaw rate", r)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise DataFormatError(f"twist: {name} of sample {bad[0]} is not finite ({arr[bad[0]]})")
    dt = np.diff(ta)
    d = _integrate_samples(s, dt, rule)
    turn = _integrate_samples(r, dt, rule)
    return d, wrap_angle(turn), int(np.count_nonzero(d < 0))


def steps_from_positions(x: ArrayLike, y: ArrayLike, *, heading0: float | None = None,
                         yaw: ArrayLike | None = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per-step ``v``, ``w`` from planar positions (m) by pose differences.

    Parameters
    ----------
    x, y:
        Positions of the ``N + 1`` poses (m).
    heading0:
        Heading of the start pose (rad), e.g. the odometry's yaw at ``t_0``; the first step then
        turns from it to the first step's heading. ``None``: the start heading is the heading of
        the first moving step, so ``w[0] == 0``.
    yaw:
        Body yaw of each pose (rad), shape ``(N + 1,)``, or ``None``. Without it the KITTI
        convention holds: ``v_k = |p_{k+1} - p_k| >= 0`` and a step's heading is the direction
        of its displacement. With it, a step whose displacement points against the body's facing
        (the mean of the yaws at its two ends, within 90 degrees) is a reversing step: ``v_k < 0``
        and its heading is the displacement's direction plus ``pi``, i.e. the body's.

    Returns
    -------
    v, w, heading:
        ``v`` (m/step, signed), ``w`` (rad/step, wrapped to (-pi, pi]) of shape ``(N,)``, and
        the accumulated heading of the ``N + 1`` poses, starting at the start heading.
        Integrating ``v, w`` with :func:`mcan.drive.integrate` reproduces ``x, y`` to rounding.
        While standing still the last heading is kept.

    Raises
    ------
    DataFormatError
        If the positions never change (no heading can be derived) or are not finite.
    """
    px = np.asarray(x, dtype=np.float64)
    py = np.asarray(y, dtype=np.float64)
    if px.shape != py.shape or px.ndim != 1 or px.size < 2:
        raise DataFormatError(f"positions: need two equal-length vectors of >= 2 poses, got {px.shape}, {py.shape}")
    if not (np.all(np.isfinite(px)) and np.all(np.isfinite(py))):
        raise DataFormatError("positions: contain NaN or infinite values")
    dx, dy = np.diff(px), np.diff(py)
    v = np.hypot(dx, dy)
    moving = v > 0
    if not moving.any():
        raise DataFormatError("positions: the vehicle never moves; cannot derive a heading")
    raw = np.arctan2(dy, dx)
    if yaw is not None:
        ya = np.unwrap(np.asarray(yaw, dtype=np.float64))
        if ya.shape != px.shape or not np.all(np.isfinite(ya)):
            raise DataFormatError(f"positions: need one finite yaw per pose ({px.size}), got shape {ya.shape}")
        facing = 0.5 * (ya[:-1] + ya[1:])
        back = moving & (np.cos(raw - facing) < 0)
        v = np.where(back, -v, v)
        raw = np.where(back, raw + np.pi, raw)
    idx = np.maximum.accumulate(np.where(moving, np.arange(v.size), -1))
    first = int(np.argmax(moving))
    h0 = float(raw[first]) if heading0 is None else float(heading0)
    step_heading = np.where(idx >= 0, raw[np.maximum(idx, 0)], h0)  # before the first move: the start heading
    w = wrap_angle(np.diff(np.concatenate(([h0], step_heading))))
    heading = h0 + np.concatenate(([0.0], np.cumsum(w)))
    return v, w, heading


def yaw_from_quaternion(qx: ArrayLike, qy: ArrayLike, qz: ArrayLike, qw: ArrayLike) -> FloatArray:
    """Yaw (rad, about +z, counter-clockwise) of unit quaternions ``(x, y, z, w)``."""
    x, y, z, w = (np.asarray(a, dtype=np.float64) for a in (qx, qy, qz, qw))
    return np.asarray(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)), dtype=np.float64)


def interpolate_poses(t_src: ArrayLike, x: ArrayLike, y: ArrayLike, yaw: ArrayLike, t_query: ArrayLike, *,
                      what: str = "ground truth") -> tuple[FloatArray, FloatArray, FloatArray]:
    """Planar poses at the stamps ``t_query``, linearly interpolated between samples at ``t_src``.

    The yaw is unwrapped before interpolation, so the result is continuous through +-pi.
    ``t_src`` must be strictly increasing (:func:`check_stamps`; its gap limit is what bounds the
    interpolation span), and every query must lie within ``[t_src[0], t_src[-1]]``.

    Raises
    ------
    DataFormatError
        If a query stamp is outside the source's time span (the message names it).
    """
    ts = np.asarray(t_src, dtype=np.float64)
    tq = np.asarray(t_query, dtype=np.float64)
    outside = np.flatnonzero((tq < ts[0]) | (tq > ts[-1]))
    if outside.size:
        i = int(outside[0])
        raise DataFormatError(f"{what}: sample {i} at t = {tq[i]:.9g} s lies outside its time span "
                              f"[{ts[0]:.9g}, {ts[-1]:.9g}] s; cannot match it")
    unwrapped = np.unwrap(np.asarray(yaw, dtype=np.float64))
    return (np.asarray(np.interp(tq, ts, np.asarray(x, dtype=np.float64)), dtype=np.float64),
            np.asarray(np.interp(tq, ts, np.asarray(y, dtype=np.float64)), dtype=np.float64),
            np.asarray(np.interp(tq, ts, unwrapped), dtype=np.float64))
