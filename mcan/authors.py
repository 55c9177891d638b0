"""The authors' own network update ("reference dynamics"), as their published code runs it.

Joseph, Fischer and Milford publish the code behind Table I as
``theresejoseph/Trajectory_Tracking_via_MCAN``, ``Scripts/CAN.py``: the classes
``attractorNetwork`` (ring) and ``attractorNetwork2D`` (sheets), the step loop
``headDirectionAndPlaceNoWrapNet`` and the per-step sheet update
``hierarchicalNetwork2DGridNowrapNet``. This module reimplements that behaviour (compiled with
numba, the sheets updated in the window around the bump) so that ``model.dynamics=reference``
runs the paper's experiments with the paper's own dynamics. Where their code departs from the
paper's equations, the code is followed; every such point is listed below.

Units: ``v`` in m/step, ``w`` in rad/step, positions in m; inside the networks shifts are in
neurons and the decoded heading in degrees (one ring neuron per degree for 360 neurons).

Head-direction ring (``attractorNetwork.update_weights_dynamics``, ``headDirection``)
    Start: neurons ``i0 - A .. i0 + A`` hold a normal density of standard deviation
    ``std(-A..A) = sqrt(A (A + 1) / 3)``, ``i0`` the neuron of the start heading. Each step
    runs ``iterations`` updates with the **whole** heading change ``delta = w * 180 / pi``
    neurons each; one update of ``X`` is

    * copy and shift (eq. 4-5): ``S = gamma X`` moved by ``trunc(delta)`` and mixed linearly
      with its neighbour towards the sign of the fractional part;
    * excitation (eq. 6) of the *unshifted* activity: ``eps = X * K``, ``K`` a normal density
      of standard deviation ``sqrt(E (E + 1) / 3)`` on ``-E .. E``;
    * inhibition (eq. 7) from the excitation only: ``mu = phi sum(eps)``;
    * ``X <- 2 X + S + eps - mu`` (their code adds ``X`` to the copy and the copy to ``X``),
      L2-normalised *before* rectification (eq. 3), then rectified.

    Heading: circular mean over the 11 neurons around the peak (``activityDecodingAngle``).
Sheets (``attractorNetwork2D.update_weights_dynamics``)
    Start: the excitation Gaussian (radius ``E``, not ``A``: the activation radius is unused by
    their sheets) at cell (0, 0), then one update without motion. The step's speed goes to the
    sheet chosen by ``scale_selection`` (smallest scale ``s >= v``, else the largest), which
    runs ``iterations`` updates, **each** with the whole shift ``v / s`` neurons along the
    decoded heading, ``(d_row, d_col) = round(v / s (sin, cos)(heading), 6)``. One update:

    * copy and shift: ``M`` = ``X`` moved by ``trunc(d_row), trunc(d_col)``; their
      ``fractional_shift`` then forms, with ``f`` the fractional part towards its sign,
      ``(1 - f_c) M + f_c M_col + (1 - f_r) M + f_r M_row`` (each axis at half weight), but
      keeps only ``M`` when the row part is 0 (the column fraction is dropped: motion at
      exactly 0 or 180 degrees moves by whole neurons) and uses ``(2 - f_r) M + f_r M_row``
      when the column part is 0; the result is L2-normalised and scaled by ``gamma``;
    * excitation (eq. 6): the copy convolved (wrapped) with ``exp(-d^2 / (2 E^2))`` per axis;
    * inhibition (eq. 7): ``mu = phi sum(X + C + eps)``;
    * ``X <- max(X + C + eps - mu, 0)``, then L2-normalised (eq. 3).
Decoding and wraparound (``activityDecoding``, ``update_weights_dynamics``)
    A sheet's x is decoded along the row holding its maximum, y along the column holding it:
    circular mean over the 11 cells around the peak, a result above ``N - 1`` reads 0. After
    every update the decoded cells are rounded and compared with those before it: a smaller
    column while the heading points right (``<= 90`` or ``>= 270`` degrees) counts a wrap +1,
    a larger one while it points left (``90 .. 270``) counts -1; rows likewise with ``0 .. 180``
    and ``180 .. 360``. Position: ``sum_k s_k (decoded_k + N wraps_k)`` (less the start
    decode, which is 0 for their decoding).

Their experiments start at the origin with heading 0. Here the networks run in the frame of
the start pose (bumps at cell 0 and neuron 0, as theirs) and the estimate is rotated and
moved into the drive's frame; for the paper's drives (origin, heading 0) this is the identity.
Gain compensation, ``settle_iterations``, ``max_speed`` and ``max_turn`` of the
:class:`~mcan.tracker.TrackerConfig` have no counterpart in their code and are not used.

:class:`ReferenceChanges` switches single differences to this project's choices for the
ablation (split shift, bilinear fractional shift, unwrapped wrap counting, marginal decoding);
all off is the authors' code.

Why their single-scale baseline fails (measured with :class:`AuthorsTracker`, heading 30
degrees, steady displacement per commanded neuron): with the whole shift in each of the 3
updates and the half-weight fractions, a bump moves 0.89-0.91x the command for shifts up to
one neuron per step, but 1.3-1.8x for 1.5-20 neurons, where the integer part is applied three
times. Every multiscale sheet is driven below one neuron per step (0.9x, Table I's 0.05),
the 1 m/neuron single-scale sheet up to 20 (a track about twice too long, Table I's 0.9-1.1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Protocol

import numba
import numpy as np
from numpy.typing import NDArray

from mcan.errors import ConfigError, NetworkCollapseError, TrajectoryError
from mcan.network import _support_1d
from mcan.params import NetworkParams
from mcan.tracker import Pose, Tracker, TrackerBase, TrackerConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "DYNAMICS",
    "AuthorsTracker",
    "ReferenceChanges",
    "check_dynamics",
    "make_tracker",
    "ring_kernel",
    "ring_start",
    "sheet_kernel",
    "sheet_start",
]

#: Values of ``model.dynamics``: this project's tracker, or the authors' update.
DYNAMICS = ("mcan", "reference")
#: Neurons either side of the peak that their decoders average over (``radius=5``).
DECODE_RADIUS = 5


@dataclass(frozen=True)
class ReferenceChanges:
    """Single departures from the authors' update towards this project's choices (ablation).

    Attributes
    ----------
    split_shift:
        Each of the sheets' ``iterations`` updates applies ``1 / iterations`` of the step's
        shift instead of the whole shift (the ring keeps theirs: its parameters are tuned for
        it, and this project's ring is not part of the comparison).
    bilinear_shift:
        The sheets' fractional shift is the bilinear interpolation of both axes at full weight
        (eq. 4-5 as written) instead of their half-weight, column-dropping ``fractional_shift``.
    unwrap:
        Wraps are counted by unwrapping the decoded motion (a jump over ``N / 2`` neurons is a
        wrap) instead of from the shift direction.
    marginal_decoding:
        Sheets and ring are decoded by the circular mean of the whole activity (marginal per
        axis, eq. 8) instead of the 11 cells around the peak of one row/column.
    """

    split_shift: bool = False
    bilinear_shift: bool = False
    unwrap: bool = False
    marginal_decoding: bool = False

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> ReferenceChanges:
        """Build from a mapping of the field names to booleans; an unknown name is an error."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"unknown reference change(s) {unknown}; valid: {sorted(names)}")
        bad = {k: v for k, v in d.items() if not isinstance(v, bool)}
        if bad:
            raise ConfigError(f"reference changes must be true or false, got {bad}")
        return cls(**dict(d))


# --------------------------------------------------------------------------------------------
# kernels and start states
# --------------------------------------------------------------------------------------------
def ring_kernel(radius: int) -> FloatArray:
    """Their 1-D weights (``attractorNetwork.full_weights``) on ``-radius .. radius``.

    A normal density with the population standard deviation of the integers ``-r .. r``,
    ``sigma = sqrt(r (r + 1) / 3)``: ``exp(-d^2 / (2 sigma^2)) / (sigma sqrt(2 pi))``. Used for
    the ring's excitation (``radius = E``) and its start bump (``radius = A``).
    """
    d = np.arange(-radius, radius + 1, dtype=np.float64)
    sigma = float(np.std(d))
    return np.asarray(np.exp(-(d**2) / (2.0 * sigma**2)) / (sigma * math.sqrt(2.0 * math.pi)))


def sheet_kernel(radius: int) -> FloatArray:
    """1-D factor of their sheet Gaussian (``attractorNetwork2D.full_weights``).

    ``exp(-u^2 / 2)`` on ``u = linspace(-1, 1, 2 radius + 1)``, i.e. ``exp(-d^2 / (2 radius^2))``
    for ``|d| <= radius`` neurons, peak 1; the 2-D kernel is the outer product of two.
    """
    u = np.linspace(-1.0, 1.0, 2 * radius + 1)
    return np.asarray(np.exp(-(u**2) / 2.0))


def ring_start(n: int, params: NetworkParams, neuron: int = 0) -> FloatArray:
    """The ring's start activity (``headDirection``): :func:`ring_kernel` ``(A)`` around ``neuron``."""
    x = np.zeros(n)
    a = params.activation_radius
    x[(neuron + np.arange(-a, a + 1)) % n] = ring_kernel(a)
    return x


def sheet_start(n: int, params: NetworkParams) -> FloatArray:
    """A sheet's start activity: the excitation Gaussian at cell (0, 0) after one update at rest.

    Their ``headDirectionAndPlaceNoWrapNet`` sets ``excitations(0, 0)`` and applies
    ``update_weights_dynamics_row_col(., 0, 0)``, ``iterations`` times from the same start, so
    the result is one update.
    """
    k = sheet_kernel(params.excitation_radius)
    e = params.excitation_radius
    x = np.zeros((n, n))
    idx = np.arange(-e, e + 1) % n
    x[np.ix_(idx, idx)] = np.outer(k, k)
    bb = _bbox(x)
    work = _sheet_work(n, e)
    if not _sheet_update(x, bb, 0.0, 0.0, params.gamma, params.phi, k, work, False):
        raise ConfigError(f"reference sheet: the start bump collapses with gamma={params.gamma}, phi={params.phi}")
    return x


def _sheet_work(n: int, radius: int) -> FloatArray:
    """Scratch of :func:`_sheet_update` for an ``n x n`` sheet with excitation radius ``radius``."""
    return np.zeros(3 * (n + 2 * radius + 2) ** 2)


def _bbox(x: FloatArray) -> IntArray:
    out = np.zeros(4, dtype=np.int64)
    out[0], out[1] = _support_1d(np.ascontiguousarray(x.any(axis=1)), 0, x.shape[0], True)
    out[2], out[3] = _support_1d(np.ascontiguousarray(x.any(axis=0)), 0, x.shape[1], True)
    return out


# --------------------------------------------------------------------------------------------
# compiled pieces
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def _round_half_even(x: float) -> float:
    """Python's ``round(x, 0)``."""
    r = float(math.floor(x + 0.5))
    if r - x == 0.5 and r % 2.0 != 0.0:
        r -= 1.0
    return r


@numba.njit(cache=True)
def _axis_shift(d: float) -> tuple[int, int, float]:
    """``(trunc(d), sign, f)``: their integer shift, the side and weight of the fractional part.

    ``sign`` is 0 when ``d % 1 == 0`` (no fractional part), else +1/-1 with the sign of ``d``;
    ``f`` is ``d % 1`` for ``d > 0`` and ``1 - d % 1`` otherwise (``fractional_shift``).
    """
    m = d - math.floor(d)  # Python's d % 1
    if m == 0.0:
        return int(d), 0, 0.0
    if d > 0:
        return int(d), 1, m
    return int(d), -1, 1.0 - m


@numba.njit(cache=True)
def _window(start: int, length: int, n: int, k: int, s: int, radius: int) -> tuple[int, int, bool]:
    """Window ``[lo, lo + wl)`` holding the old support, its shifted copy and the excitation."""
    lo = min(start, start + k + min(0, s) - radius)
    hi = max(start + length, start + length + k + max(0, s) + radius)
    if hi - lo >= n:
        return 0, n, True
    return lo % n, hi - lo, False


@numba.njit(cache=True)
def _fractional(m: FloatArray, cp: FloatArray, a: int, b: int, sr: int, sc: int, f_r: float, f_c: float,
                bilinear: bool) -> float:
    """Their ``fractional_shift`` of the truncated-shifted ``m`` at cell ``(a, b)`` (or bilinear)."""
    v = float(m[a, b])
    if bilinear:
        v = ((1.0 - f_r) * ((1.0 - f_c) * v + f_c * m[a, b - sc])
             + f_r * ((1.0 - f_c) * m[a - sr, b] + f_c * m[a - sr, b - sc]))
    elif sr != 0 and sc != 0:  # both fractional: each axis at half weight
        v = (2.0 - f_c - f_r) * v + f_c * m[a, b - sc] + f_r * m[a - sr, b]
    elif sr != 0:  # column part 0: M_new is M, then the row term is added to it
        v = (2.0 - f_r) * v + f_r * m[a - sr, b]
    # row part 0: their code keeps M (the column fraction is dropped)
    cp[a, b] = v
    return v


@numba.njit(cache=True)
def _excite(x: FloatArray, rows: IntArray, cols: IntArray, cp: FloatArray, tmp: FloatArray, out: FloatArray,
            k1: FloatArray, h: int, wr: int, wc: int) -> float:
    """``out = X + C + eps`` on the window cells (eq. 6: ``eps`` the copy ``C`` convolved with the
    separable kernel, columns then rows, halo ``h``); returns its sum. ``rows``/``cols`` map the
    halo window to the torus."""
    e = k1.size // 2
    er = wr + 2 * h
    for a in range(1, er - 1):
        for b in range(h, h + wc):
            acc = 0.0
            for d in range(-e, e + 1):
                acc += k1[d + e] * cp[a, b - d]
            tmp[a, b] = acc
    total = 0.0
    for a in range(h, h + wr):
        for b in range(h, h + wc):
            acc = 0.0
            for d in range(-e, e + 1):
                acc += k1[d + e] * tmp[a - d, b]
            t = x[rows[a], cols[b]] + cp[a, b] + acc
            out[a, b] = t
            total += t
    return total


@numba.njit(cache=True)
def _sheet_update(x: FloatArray, bbox: IntArray, dr: float, dc: float, gamma: float, phi: float,
                  k1: FloatArray, work: FloatArray, bilinear: bool) -> bool:
    """One sheet update of their ``update_weights_dynamics`` in place, in the bump's window.

    ``dr``, ``dc``: shift in rows and columns (neurons, already rounded to 6 decimals);
    ``bbox``: ``[row0, rows, col0, cols]`` of the support, updated; ``work``: 1-D scratch of at
    least ``3 (N + 2 E + 2)^2`` values. The window is grown by a halo of ``E + 1`` cells read
    from the torus, so no index wraps inside the loops. Returns ``False`` (``x`` unchanged) if
    nothing is left after rectification or the result is not finite.
    """
    nr, nc = x.shape
    e = k1.size // 2
    h = e + 1
    tr, sr, f_r = _axis_shift(dr)
    tc, sc, f_c = _axis_shift(dc)
    r0, wr, fr = _window(bbox[0], bbox[1], nr, tr, sr, e)
    c0, wc, fc = _window(bbox[2], bbox[3], nc, tc, sc, e)
    er, ec = wr + 2 * h, wc + 2 * h
    sz = er * ec
    m = work[0:sz].reshape((er, ec))
    cp = work[sz:2 * sz].reshape((er, ec))
    tmp = work[2 * sz:3 * sz].reshape((er, ec))
    rows = np.empty(er, dtype=np.int64)
    cols = np.empty(ec, dtype=np.int64)
    for a in range(er):
        rows[a] = (r0 - h + a - tr) % nr
    for b in range(ec):
        cols[b] = (c0 - h + b - tc) % nc
    for a in range(er):
        for b in range(ec):
            m[a, b] = x[rows[a], cols[b]]  # X moved by the truncated shift, on the torus
    ss = 0.0
    for a in range(1, er - 1):
        for b in range(1, ec - 1):
            v = _fractional(m, cp, a, b, sr, sc, f_r, f_c, bilinear)
            if h <= a < h + wr and h <= b < h + wc:
                ss += v * v
    if not (ss > 0.0 and math.isfinite(ss)):
        return False
    g = gamma / math.sqrt(ss)  # their copy is L2-normalised, then scaled by gamma
    for a in range(1, er - 1):
        for b in range(1, ec - 1):
            cp[a, b] *= g
    for a in range(er):
        rows[a] = (r0 - h + a) % nr
    for b in range(ec):
        cols[b] = (c0 - h + b) % nc
    mu = phi * _excite(x, rows, cols, cp, tmp, m, k1, h, wr, wc)  # inhibition from the total input (eq. 7)
    ss = 0.0
    for a in range(h, h + wr):
        for b in range(h, h + wc):
            t = m[a, b] - mu
            t = t if t > 0.0 else 0.0
            m[a, b] = t
            ss += t * t
    if not (ss > 0.0 and math.isfinite(ss)):
        return False
    inv = 1.0 / math.sqrt(ss)
    occ_r = np.zeros(wr, dtype=np.bool_)
    occ_c = np.zeros(wc, dtype=np.bool_)
    for a in range(wr):
        for b in range(wc):
            val = m[a + h, b + h] * inv
            x[rows[a + h], cols[b + h]] = val
            if val > 0.0:
                occ_r[a] = True
                occ_c[b] = True
    bbox[0], bbox[1] = _support_1d(occ_r, r0, nr, fr)
    bbox[2], bbox[3] = _support_1d(occ_c, c0, nc, fc)
    return True


@numba.njit(cache=True)
def _ring_update(x: FloatArray, delta: float, gamma: float, phi: float, k1: FloatArray, work: FloatArray) -> bool:
    """One update of their ``attractorNetwork.update_weights_dynamics`` (then rectified), in place.

    ``delta``: heading change in neurons. Returns ``False`` if the activity vanished.
    """
    n = x.size
    e = k1.size // 2
    t = int(delta)
    frac = delta - t
    s = 1 if frac > 0 else -1
    af = abs(frac)
    full = work[0]
    new = work[1]
    full[:] = 0.0
    for i in range(n):
        if x[i] > 0.0:
            full[(i + t) % n] = x[i] * gamma
    exc_sum = 0.0
    for i in range(n):
        acc = 0.0
        for d in range(-e, e + 1):
            acc += k1[d + e] * x[(i - d) % n]
        shifted = full[i] * (1.0 - af) + full[(i - s) % n] * af
        new[i] = 2.0 * x[i] + shifted + acc  # X + (shift + X) + excitation
        exc_sum += acc
    mu = phi * exc_sum
    ss = 0.0
    for i in range(n):
        new[i] -= mu
        ss += new[i] * new[i]
    norm = math.sqrt(ss)  # normalised before rectification
    if not (norm > 0.0 and math.isfinite(norm)):
        return False
    alive = False
    for i in range(n):
        val = new[i] / norm
        x[i] = val if val > 0.0 else 0.0
        alive = alive or val > 0.0
    return alive


@numba.njit(cache=True)
def _circ_deg(s: float, c: float) -> float:
    """``degrees(atan2(s, c)) % 360`` (Python modulo)."""
    r = float(np.fmod(math.atan2(s, c) * (180.0 / math.pi), 360.0))
    return r + 360.0 if r < 0.0 else r


@numba.njit(cache=True)
def _decode_line(x: FloatArray, fixed: int, axis: int, peak: int) -> float:
    """Their ``activityDecoding`` of row (``axis=1``) or column (``axis=0``) ``fixed``, in neurons."""
    n = x.shape[axis]
    s = 0.0
    c = 0.0
    for i in range(-DECODE_RADIUS, DECODE_RADIUS + 1):
        j = (peak + i) % n
        val = x[fixed, j] if axis == 1 else x[j, fixed]
        ang = (j * 360.0 / n) * (math.pi / 180.0)
        s += val * math.sin(ang)
        c += val * math.cos(ang)
    pos = n * (_circ_deg(s, c) / 360.0)
    return 0.0 if pos > n - 1 else pos


@numba.njit(cache=True)
def _decode_sheet(x: FloatArray, bb: IntArray, marginal: bool) -> tuple[float, float]:
    """``(column, row)`` of the bump in neurons: their peak decoding, or the marginal circular mean."""
    nr, nc = x.shape
    best = -1.0
    rmax = nr
    cmax = nc
    sr = cr = sc = cc = 0.0
    for a in range(bb[1]):
        r = (bb[0] + a) % nr
        for b in range(bb[3]):
            c = (bb[2] + b) % nc
            v = x[r, c]
            if marginal and v != 0.0:
                ar = 2.0 * math.pi * r / nr
                ac = 2.0 * math.pi * c / nc
                sr += v * math.sin(ar)
                cr += v * math.cos(ar)
                sc += v * math.sin(ac)
                cc += v * math.cos(ac)
            if v > best:
                best, rmax, cmax = v, r, c
            elif v == best:
                rmax = min(rmax, r)
                cmax = min(cmax, c)
    if marginal:
        return _circ_deg(sc, cc) * nc / 360.0, _circ_deg(sr, cr) * nr / 360.0
    # numpy's argmax: the first row (column) holding the maximum, and its first peak cell
    pc = nc
    pr = nr
    for b in range(bb[3]):
        c = (bb[2] + b) % nc
        if x[rmax, c] == best:
            pc = min(pc, c)
    for a in range(bb[1]):
        r = (bb[0] + a) % nr
        if x[r, cmax] == best:
            pr = min(pr, r)
    return _decode_line(x, rmax, 1, pc), _decode_line(x, cmax, 0, pr)


@numba.njit(cache=True)
def _decode_ring(x: FloatArray, marginal: bool) -> float:
    """Heading in degrees, ``[0, 360)``: their ``activityDecodingAngle`` or the whole-ring mean."""
    n = x.size
    peak = 0
    for i in range(n):
        if x[i] > x[peak]:
            peak = i
    lo, hi = (0, n) if marginal else (peak - DECODE_RADIUS, peak + DECODE_RADIUS + 1)
    s = 0.0
    c = 0.0
    for i in range(lo, hi):
        j = i % n
        ang = (j * 360.0 / n) * (math.pi / 180.0)
        s += x[j] * math.sin(ang)
        c += x[j] * math.cos(ang)
    return _circ_deg(s, c)


@numba.njit(cache=True)
def _wrap_count(prev: float, new: float, n: int, heading: float, axis: int, unwrap: bool) -> int:
    """Wraps counted by one update on one axis (0 = columns/x, 1 = rows/y).

    Their rule compares the rounded decoded cells with the heading's side (degrees); with
    ``unwrap`` a jump of more than ``n / 2`` neurons is a wrap.
    """
    if unwrap:
        d = new - prev
        return 1 if d < -n / 2.0 else (-1 if d > n / 2.0 else 0)
    p = _round_half_even(prev)
    q = _round_half_even(new)
    if axis == 0:
        if p > q and (heading <= 90.0 or heading >= 270.0):
            return 1
        if p < q and 90.0 <= heading <= 270.0:
            return -1
        return 0
    if p > q and 0.0 <= heading <= 180.0:
        return 1
    if p < q and 180.0 <= heading <= 360.0:
        return -1
    return 0


@numba.njit(cache=True)
def _select(v: float, scales: FloatArray) -> int:
    """Their ``scale_selection``: the smallest scale ``>= |v|``, else the largest.

    Their drives never reverse; for signed odometry the magnitude selects the sheet and the
    sign moves its bump backwards (identical to theirs for ``v >= 0``)."""
    for j in range(scales.size):
        if abs(v) <= scales[j]:
            return j
    return scales.size - 1


@numba.njit(cache=True)
def _move_sheet(k: int, speed: float, heading: float, sheets: FloatArray, bbs: IntArray, k1: FloatArray,
                gamma: float, phi: float, iters: int, work: FloatArray, dec: FloatArray, wraps: IntArray,
                flags: NDArray[np.bool_]) -> bool:
    """``iterations`` updates of sheet ``k`` by ``speed`` neurons along ``heading`` degrees,
    decoding and counting wraps after each (``hierarchicalNetwork2DGridNowrapNet``)."""
    n = sheets.shape[1]
    rad = heading * (math.pi / 180.0)
    dr = np.rint(speed * math.sin(rad) * 1e6) / 1e6  # numpy's round(., 6)
    dc = np.rint(speed * math.cos(rad) * 1e6) / 1e6
    for _ in range(iters):
        if not _sheet_update(sheets[k], bbs[k], dr, dc, gamma, phi, k1, work, flags[1]):
            return False
        col, row = _decode_sheet(sheets[k], bbs[k], flags[3])
        wraps[k, 0] += _wrap_count(dec[k, 0], col, n, heading, 0, flags[2])
        wraps[k, 1] += _wrap_count(dec[k, 1], row, n, heading, 1, flags[2])
        dec[k, 0] = col
        dec[k, 1] = row
    return True


@numba.njit(cache=True)
def _run_steps(
    v: FloatArray, w: FloatArray, t0: int,
    ring: FloatArray, ring_k: FloatArray, ring_gamma: float, ring_phi: float, ring_iters: int,
    ring_work: FloatArray,
    sheets: FloatArray, bbs: IntArray, k1: FloatArray, gamma: float, phi: float, iters: int, work: FloatArray,
    scales: FloatArray, dec: FloatArray, dec0: FloatArray, wraps: IntArray, state: FloatArray,
    flags: NDArray[np.bool_],
    out_x: FloatArray, out_y: FloatArray, out_h: FloatArray, out_scale: NDArray[np.int8],
    out_wraps: NDArray[np.int32],
) -> tuple[int, int]:
    """Run ``len(v)`` steps of ``headDirectionAndPlaceNoWrapNet``; ``(status, failed_step)``,
    status 0 ok, 1 ring collapsed, ``2 + k`` sheet ``k`` collapsed.

    ``state`` = ``[x0, y0, heading0 (rad), last decoded heading (deg), heading change (deg)]``;
    ``flags`` = :class:`ReferenceChanges` in field order.
    """
    n = sheets.shape[1]
    m = scales.size
    c0 = math.cos(state[2])
    s0 = math.sin(state[2])
    for t in range(v.size):
        delta = w[t] * (180.0 / math.pi) * ring.size / 360.0  # neurons (= degrees for 360), whole per update
        for _ in range(ring_iters):
            if not _ring_update(ring, delta, ring_gamma, ring_phi, ring_k, ring_work):
                return 1, t0 + t
        heading = _decode_ring(ring, flags[3])
        state[4] += (heading - state[3] + 180.0) % 360.0 - 180.0
        state[3] = heading
        k = _select(v[t], scales)
        speed = v[t] / scales[k]
        if flags[0]:
            speed /= iters
        if not _move_sheet(k, speed, heading, sheets, bbs, k1, gamma, phi, iters, work, dec, wraps, flags):
            return 2 + k, t0 + t
        px = 0.0
        py = 0.0
        for j in range(m):
            px += scales[j] * (dec[j, 0] + n * wraps[j, 0] - dec0[j, 0])
            py += scales[j] * (dec[j, 1] + n * wraps[j, 1] - dec0[j, 1])
        out_x[t] = state[0] + c0 * px - s0 * py
        out_y[t] = state[1] + s0 * px + c0 * py
        out_h[t] = state[2] + state[4] * (math.pi / 180.0)
        out_scale[t] = k
        for j in range(m):
            out_wraps[t, j, 0] = wraps[j, 0]
            out_wraps[t, j, 1] = wraps[j, 1]
    return 0, -1


# --------------------------------------------------------------------------------------------
# the tracker
# --------------------------------------------------------------------------------------------
class AuthorsTracker(TrackerBase):
    """Streaming and batch tracker with the authors' update; the interface of :class:`~mcan.tracker.Tracker`.

    Parameters
    ----------
    config:
        Architecture (``scales`` m per neuron, ``size``, ``ring_neurons``) and the ``sheet`` /
        ``ring`` parameters, read as their ``(num_links, excite, activity_mag, inhibit_scale,
        iterations)``; the paper's set is ``conf/network/authors.yaml``.
    changes:
        Departures from their update for the ablation (default: none).
    x0, y0, heading0:
        Start pose (m, m, rad).

    Raises
    ------
    ConfigError
        If the sheets are smaller than the 11-cell decoding window or a start bump collapses.
    NetworkCollapseError
        If a network's activity vanishes during a drive (carries the step).
    """

    _what = "reference tracker"

    def __init__(self, config: TrackerConfig | None = None, *, changes: ReferenceChanges | None = None,
                 x0: float = 0.0, y0: float = 0.0, heading0: float = 0.0) -> None:
        self.config = config or TrackerConfig()
        self.changes = changes or ReferenceChanges()
        cfg = self.config
        if cfg.size < 2 * DECODE_RADIUS + 1:
            raise ConfigError(f"reference tracker: size {cfg.size} is smaller than the "
                              f"{2 * DECODE_RADIUS + 1}-cell decoding window of the authors' code")
        n, m = cfg.size, len(cfg.scales)
        self._scales = np.asarray(cfg.scales, dtype=np.float64)
        self._k1 = sheet_kernel(cfg.sheet.excitation_radius)
        self._ring_k = ring_kernel(cfg.ring.excitation_radius)
        self._work = _sheet_work(n, cfg.sheet.excitation_radius)
        self._ring_work = np.zeros((2, cfg.ring_neurons))
        self._flags = np.array([getattr(self.changes, f.name) for f in fields(ReferenceChanges)], dtype=np.bool_)
        self._sheet_base = sheet_start(n, cfg.sheet)
        self._sheet_base_bb = _bbox(self._sheet_base)
        self._sheet_base_dec = np.array(_decode_sheet(self._sheet_base, self._sheet_base_bb,
                                                      self.changes.marginal_decoding))
        self._ring_base = ring_start(cfg.ring_neurons, cfg.ring)
        self._m = m
        self.reset(x0=x0, y0=y0, heading0=heading0)

    def reset(self, *, x0: float = 0.0, y0: float = 0.0, heading0: float = 0.0) -> None:
        """Bumps back at cell (0, 0) and neuron 0 (the start pose's frame), wraps cleared."""
        for name, val in (("x0", x0), ("y0", y0), ("heading0", heading0)):
            if not math.isfinite(val):
                raise TrajectoryError(f"reference tracker: start pose {name} = {val} is not finite")
        self._ring = self._ring_base.copy()
        self._sheets = np.stack([self._sheet_base] * self._m)
        self._bbs = np.tile(self._sheet_base_bb, (self._m, 1))
        self._dec = np.tile(self._sheet_base_dec, (self._m, 1))
        self._dec0 = self._dec.copy()
        self._wraps = np.zeros((self._m, 2), dtype=np.int64)
        self._state = np.array([x0, y0, heading0, _decode_ring(self._ring, self.changes.marginal_decoding), 0.0])
        self._t = 0
        self._pose = Pose(float(x0), float(y0), float(heading0), 0)

    def _advance(self, v: FloatArray, w: FloatArray, out: dict[str, NDArray[Any]], offset: int) -> None:
        cfg = self.config
        sl = slice(offset, offset + v.size)
        status, failed = _run_steps(
            v, w, self._t, self._ring, self._ring_k, cfg.ring.gamma, cfg.ring.phi, cfg.ring.iterations,
            self._ring_work, self._sheets, self._bbs, self._k1, cfg.sheet.gamma, cfg.sheet.phi,
            cfg.sheet.iterations, self._work, self._scales, self._dec, self._dec0, self._wraps, self._state,
            self._flags, out["x"][sl], out["y"][sl], out["h"][sl], out["scale"][sl], out["wraps"][sl],
        )
        if status != 0:
            net = "ring" if status == 1 else f"sheet[{status - 2}] (scale {cfg.scales[status - 2]} m)"
            raise NetworkCollapseError(f"the {net} activity collapsed (all zero or not finite) at step {failed} "
                                       "(reference dynamics)", step=int(failed), network=net)
        self._t += v.size


def make_tracker(config: TrackerConfig, dynamics: str = "mcan",
                 changes: ReferenceChanges | None = None) -> Tracker | AuthorsTracker:
    """The tracker of ``dynamics``: ``"mcan"`` (:class:`~mcan.tracker.Tracker`) or ``"reference"``
    (:class:`AuthorsTracker`, with the ablation ``changes``)."""
    if dynamics == "mcan":
        if changes is not None and changes != ReferenceChanges():
            raise ConfigError(f"reference changes {changes} only apply to dynamics 'reference'")
        return Tracker(config)
    if dynamics == "reference":
        return AuthorsTracker(config, changes=changes)
    raise ConfigError(f"dynamics must be one of {list(DYNAMICS)}, got {dynamics!r}")


# --------------------------------------------------------------------------------------------
# config check
# --------------------------------------------------------------------------------------------
class _ModelSettings(Protocol):
    @property
    def dynamics(self) -> str: ...
    @property
    def compensate_gain(self) -> bool: ...
    @property
    def reference(self) -> Any: ...
    @property
    def trackers(self) -> Mapping[str, Any]: ...


class _Settings(Protocol):
    @property
    def model(self) -> _ModelSettings: ...
    @property
    def report(self) -> Any: ...


def check_dynamics(cfg: _Settings) -> None:
    """Check ``model.dynamics`` and ``model.reference.*`` of a run config before any stage runs.

    Raises
    ------
    ConfigError
        Naming the key and value: an unknown dynamics, gain compensation asked of the
        reference dynamics (their code has none), a study that would track with the other
        tracker (``report.speed_ranges``, ``report.noise_study``), sheets smaller than the decoding window, or
        reference changes with ``mcan``.
    """
    model = cfg.model
    if model.dynamics not in DYNAMICS:
        raise ConfigError(f"model.dynamics={model.dynamics!r}: choose from {list(DYNAMICS)}")
    ref = model.reference
    values = {f: getattr(ref, f) for f in (x.name for x in fields(ReferenceChanges))}
    changes = ReferenceChanges.from_mapping(values)
    if model.dynamics == "reference" and model.compensate_gain:
        raise ConfigError("model.compensate_gain=true: the reference dynamics (the authors' update) have no gain "
                          "compensation; pass model.compensate_gain=false or use experiment=reproduce_reference")
    if model.dynamics == "reference":
        if list(cfg.report.speed_ranges):
            raise ConfigError(f"report.speed_ranges={list(cfg.report.speed_ranges)}: the speed-range study tracks "
                              "with this project's tracker only; pass report.speed_ranges=[] with "
                              "model.dynamics=reference")
        study = getattr(cfg.report, "noise_study", None)
        for kind in ("speed_scale", "speed_white", "heading_bias", "heading_white"):
            if list(getattr(study, kind, [])):
                raise ConfigError(f"report.noise_study.{kind}={list(getattr(study, kind))}: the noise study tracks "
                                  "with this project's tracker only; leave it empty with model.dynamics=reference")
        for name, spec in model.trackers.items():
            if spec.size < 2 * DECODE_RADIUS + 1:
                raise ConfigError(f"model.trackers.{name}.size={spec.size}: the reference dynamics decode over "
                                  f"{2 * DECODE_RADIUS + 1} cells and need a size of at least that")
    if model.dynamics == "mcan" and changes != ReferenceChanges():
        on = [k for k, val in values.items() if val]
        raise ConfigError(f"model.reference.{on[0]}=true only applies to model.dynamics=reference "
                          f"(model.dynamics={model.dynamics})")
