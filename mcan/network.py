"""Continuous attractor dynamics on a torus (paper section III-A) and on a ring (III-C).

One *iteration* of a network with activity ``X`` (non-negative, unit L2 norm) and a shift
``(s_x, s_y)`` in neurons runs the paper's stages in order:

1. **copy and shift** (eq. 4-5): ``C`` is ``X`` moved by the integer part of the shift with
   wraparound, then by the fractional part with linear interpolation between the two
   neighbouring cells, per axis, composed into a bilinear shift (so ``sum(C) == sum(X)``);
   ``C_f = gamma * C``.
2. **excitation** (eq. 6): every active cell excites its ``E``-neighbourhood with a Gaussian
   scaled by its activity, i.e. the wrapped convolution ``eps = C_f * K`` with the separable
   kernel ``K(d) = exp(-d^2 / (2 E^2))`` for ``|d| <= E`` on each axis.
3. **global inhibition** (eq. 7): ``mu = phi * sum(X + C_f + eps)``, the summed total input
   (as in the authors' reference implementation), subtracted from every cell.
4. **rectify and normalise** (eq. 3): ``X <- max(X + C_f + eps - mu, 0) / ||.||_2``. If nothing
   is left (or the result is not finite) the bump has collapsed.

Initialisation (eq. 1-2) is a Gaussian of standard deviation ``A`` on the ``(2A+1)^2`` cells
around the start cell.

Two implementations are provided:

* :func:`sheet_iterate_full` — the whole-array numpy reference (``np.roll`` and
  ``scipy.ndimage.convolve1d(mode="wrap")``), easy to check against the equations;
* :func:`sheet_iterate_local` — a compiled (numba) update that only touches the window
  spanned by the bump's support grown by the shift and the excitation radius. Everything
  outside that window is exactly zero before and after the update (rectification), so the
  result equals the full update to rounding while the cost no longer depends on ``N``. If the
  window covers an axis completely it wraps on that axis, i.e. it falls back to the full
  update there.

A ring of ``n`` neurons is a ``1 x n`` sheet whose row kernel is ``[1]``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from mcan.errors import NetworkCollapseError
from mcan.params import NetworkParams

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "bbox_of",
    "decode_axis",
    "excitation_kernel",
    "init_activity",
    "sheet_iterate_full",
    "sheet_iterate_local",
    "shift_bilinear",
]


# --------------------------------------------------------------------------------------------
# kernels and initial state
# --------------------------------------------------------------------------------------------
def excitation_kernel(radius: int) -> FloatArray:
    """1-D factor of the excitation kernel (eq. 6): ``exp(-d^2 / (2 radius^2))``, ``|d| <= radius``.

    The 2-D kernel is the outer product of two of these (it is separable). ``radius == 0``
    gives ``[1.0]`` (used for the row axis of a ring).
    """
    if radius <= 0:
        return np.ones(1)
    d = np.arange(-radius, radius + 1, dtype=np.float64)
    return np.exp(-(d**2) / (2.0 * float(radius) ** 2))


def init_activity(shape: tuple[int, int], center: tuple[int, int], radius: int) -> FloatArray:
    """Initial bump (eq. 1-2): a Gaussian of std ``radius`` on the cells within ``radius`` of ``center``.

    Parameters
    ----------
    shape:
        ``(n_rows, n_cols)`` of the network (a ring is ``(1, n)``).
    center:
        ``(row, col)`` of the start cell.
    radius:
        Activation radius ``A`` (neurons); rows are not spread when ``n_rows == 1``.

    Returns
    -------
    The activity, normalised to unit L2 norm.
    """
    nr, nc = shape
    x = np.zeros(shape)
    g = excitation_kernel(radius)
    gr = g if nr > 1 else np.ones(1)
    rr = (center[0] + np.arange(-(gr.size // 2), gr.size // 2 + 1)) % nr
    cc = (center[1] + np.arange(-radius, radius + 1)) % nc
    np.add.at(x, (rr[:, None], cc[None, :]), np.outer(gr, g))
    return x / np.linalg.norm(x)


# --------------------------------------------------------------------------------------------
# numpy reference (whole array)
# --------------------------------------------------------------------------------------------
def shift_bilinear(x: FloatArray, sx: float, sy: float) -> FloatArray:
    """Copy-and-shift (eq. 4-5) on the torus: move ``x`` by ``sx`` columns and ``sy`` rows.

    The integer part moves whole cells (wraparound); the fractional part ``f`` on each axis
    mixes each cell with its neighbour, ``(1 - f) x[i - k] + f x[i - k - 1]``; the two axes are
    composed (bilinear), so mass is conserved.
    """
    kx, ky = math.floor(sx), math.floor(sy)
    fx, fy = sx - kx, sy - ky
    out = np.zeros_like(x)
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        if wy == 0.0:
            continue
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            if wx == 0.0:
                continue
            out += (wy * wx) * np.roll(x, (ky + dy, kx + dx), axis=(0, 1))
    return out


def sheet_iterate_full(x: FloatArray, sx: float, sy: float, params: NetworkParams,
                       *, ring: bool = False) -> FloatArray:
    """One full-array network iteration (eq. 3-7), the numpy reference.

    Parameters
    ----------
    x:
        Activity ``(n_rows, n_cols)``; non-negative.
    sx, sy:
        Shift in neurons along columns and rows.
    params:
        Network parameters (``E``, ``gamma``, ``phi`` are used).
    ring:
        Treat ``x`` as a ring (``1 x n``): no excitation along rows.

    Raises
    ------
    NetworkCollapseError
        If no activity is left after rectification, or it is not finite.
    """
    from scipy import ndimage  # the reference only; the compiled update does not need scipy

    k = excitation_kernel(params.excitation_radius)
    cf = params.gamma * shift_bilinear(x, sx, sy)
    eps = ndimage.convolve1d(cf, k, axis=1, mode="wrap")
    if not ring:
        eps = ndimage.convolve1d(eps, k, axis=0, mode="wrap")
    total = x + cf + eps
    mu = params.phi * total.sum()
    out = np.maximum(total - mu, 0.0)
    norm = float(np.sqrt((out * out).sum()))
    if not (norm > 0.0 and math.isfinite(norm)):
        raise NetworkCollapseError("attractor activity collapsed (all zero or not finite)")
    return np.asarray(out / norm)


# --------------------------------------------------------------------------------------------
# compiled bump-local update
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def _axis_window(start: int, length: int, n: int, k: int, radius: int) -> tuple[int, int, bool]:
    """Window ``[w0, w0 + wl)`` holding the old support and the shifted, excited support."""
    lo = min(start, start + k - radius)
    hi = max(start + length, start + length + k + 1 + radius)
    wl = hi - lo
    if wl >= n:
        return 0, n, True
    return lo, wl, False


@numba.njit(cache=True)
def _support_1d(occ: NDArray[np.bool_], w0: int, n: int, full: bool) -> tuple[int, int]:
    """Start (mod n) and length of the smallest (circular) interval holding all occupied cells."""
    m = occ.size
    if not full:
        first = -1
        last = -1
        for i in range(m):
            if occ[i]:
                if first < 0:
                    first = i
                last = i
        if first < 0:
            return 0, 0
        return (w0 + first) % n, last - first + 1
    # full axis: the complement of the longest circular run of empty cells
    count = 0
    for i in range(m):
        if occ[i]:
            count += 1
    if count == 0:
        return 0, 0
    if count == m:
        return 0, m
    best_len = 0
    best_end = 0
    run = 0
    for j in range(2 * m):
        if not occ[j % m]:
            run += 1
            if run > best_len:
                best_len = min(run, m)
                best_end = j
        else:
            run = 0
    # empty run ends at best_end (inclusive); support starts right after it
    return (best_end + 1) % m, m - best_len


@numba.njit(cache=True)
def _segments(off: int, wl: int, full: bool, n: int) -> tuple[int, int, int, int, int, int]:
    """Cells of a window axis that read ``src = dst - off`` inside the window (neurons).

    Returns two segments ``(dst0, dst1, src0)``: destination cells ``[dst0, dst1)`` read source
    cells from ``src0`` on. A window that is not the whole axis reads nothing outside itself
    (that activity is zero), so one segment is used; a whole axis (``full``) wraps, which splits
    it in two.
    """
    if full:
        o = off % n
        return o, n, 0, 0, o, n - o
    lo = max(0, off)
    hi = max(lo, min(wl, wl + off))
    return lo, hi, lo - off, 0, 0, 0


@numba.njit(cache=True)
def _add_shifted(dst: FloatArray, src: FloatArray, weight: float, roff: int, coff: int,
                 fullr: bool, fullc: bool) -> None:
    """``dst[a, b] += weight * src[a - roff, b - coff]`` on the window (wrapped on full axes).

    Cells whose source lies outside a partial window axis get nothing (the source is zero
    there). Branch-free inner loops over contiguous rows.
    """
    wr, wc = dst.shape
    rs = _segments(roff, wr, fullr, wr)
    cs = _segments(coff, wc, fullc, wc)
    for i in range(2):
        r_lo, r_hi, r_src = rs[3 * i], rs[3 * i + 1], rs[3 * i + 2]
        for j in range(2):
            c_lo, c_hi, c_src = cs[3 * j], cs[3 * j + 1], cs[3 * j + 2]
            dc = c_src - c_lo
            for a in range(r_lo, r_hi):
                drow = dst[a]
                srow = src[a - r_lo + r_src]
                for b in range(c_lo, c_hi):
                    drow[b] += weight * srow[b + dc]


@numba.njit(cache=True)
def sheet_iterate_local(
    x: FloatArray,
    bbox: IntArray,
    sx: float,
    sy: float,
    gamma: float,
    phi: float,
    kern_r: FloatArray,
    kern_c: FloatArray,
    work: FloatArray,
) -> bool:
    """One network iteration (eq. 3-7) restricted to the bump's window, in place.

    Parameters
    ----------
    x:
        Activity ``(n_rows, n_cols)``, zero outside ``bbox``; updated in place.
    bbox:
        ``[row0, n_rows_support, col0, n_cols_support]`` of the support (start indices mod
        ``n``); updated in place to the new support.
    sx, sy:
        Shift in neurons along columns and rows.
    gamma, phi:
        Motion confidence and inhibition factor.
    kern_r, kern_c:
        1-D excitation kernels for the row and column axes (odd length ``2E + 1``).
    work:
        C-contiguous scratch array of shape ``(4, n_rows, n_cols)``.

    Returns
    -------
    ``False`` if the activity collapsed (nothing left, or not finite); ``x`` is then left
    unchanged.
    """
    nr, nc = x.shape
    er = kern_r.size // 2
    ec = kern_c.size // 2
    ky = math.floor(sy)
    kx = math.floor(sx)
    fy = sy - ky
    fx = sx - kx
    r0, wr, fullr = _axis_window(bbox[0], bbox[1], nr, ky, er)
    c0, wc, fullc = _axis_window(bbox[2], bbox[3], nc, kx, ec)
    # four contiguous (wr, wc) scratch arrays, so the window's rows are adjacent in memory
    flat = work.reshape(-1)
    m = wr * wc
    xl = flat[0:m].reshape((wr, wc))
    cf = flat[m : 2 * m].reshape((wr, wc))
    tmp = flat[2 * m : 3 * m].reshape((wr, wc))
    tot = flat[3 * m : 4 * m].reshape((wr, wc))
    flat[m : 4 * m] = 0.0
    # gather X into the window (the window's columns wrap at most once: c0 mod nc + wc < 2 nc)
    cm = c0 % nc
    split = min(wc, nc - cm)
    for a in range(wr):
        row = x[(r0 + a) % nr]
        dst = xl[a]
        for b in range(split):
            dst[b] = row[cm + b]
        for b in range(split, wc):
            dst[b] = row[cm + b - nc]
    # 1. copy and shift, bilinear (eq. 4-5): C = sum of the four weighted neighbours, C_f = gamma * C
    for p in range(2):
        wy = 1.0 - fy if p == 0 else fy
        if wy == 0.0:
            continue
        for q in range(2):
            wx = 1.0 - fx if q == 0 else fx
            if wx == 0.0:
                continue
            _add_shifted(cf, xl, wy * wx, ky + p, kx + q, fullr, fullc)
    for a in range(wr):
        crow = cf[a]
        for b in range(wc):
            crow[b] = gamma * crow[b]
    # 2. excitation: separable wrapped convolution with the Gaussian kernel (eq. 6),
    #    columns into tmp, then rows into tot
    for d in range(-ec, ec + 1):
        _add_shifted(tmp, cf, kern_c[d + ec], 0, d, fullr, fullc)
    for d in range(-er, er + 1):
        _add_shifted(tot, tmp, kern_r[d + er], d, 0, fullr, fullc)
    total = 0.0
    for a in range(wr):
        xrow = xl[a]
        crow = cf[a]
        trow = tot[a]
        for b in range(wc):
            t = xrow[b] + crow[b] + trow[b]
            trow[b] = t
            total += t
    # 3. global inhibition (eq. 7) and 4. rectification + L2 normalisation (eq. 3)
    mu = phi * total
    ss = 0.0
    for a in range(wr):
        trow = tot[a]
        for b in range(wc):
            t = trow[b] - mu
            if t > 0.0:
                trow[b] = t
                ss += t * t
            else:
                trow[b] = 0.0
    norm = math.sqrt(ss)
    if not (norm > 0.0 and math.isfinite(norm)):
        return False
    inv = 1.0 / norm
    occ_r = np.zeros(wr, dtype=np.bool_)
    occ_c = np.zeros(wc, dtype=np.bool_)
    for a in range(wr):
        row = x[(r0 + a) % nr]
        trow = tot[a]
        for b in range(wc):
            val = trow[b] * inv
            cb = cm + b
            row[cb if cb < nc else cb - nc] = val
            if val > 0.0:
                occ_r[a] = True
                occ_c[b] = True
    bbox[0], bbox[1] = _support_1d(occ_r, r0, nr, fullr)
    bbox[2], bbox[3] = _support_1d(occ_c, c0, nc, fullc)
    return True


def bbox_of(x: FloatArray) -> IntArray:
    """Support box ``[row0, n_rows, col0, n_cols]`` of a non-negative activity array (circular)."""
    out = np.zeros(4, dtype=np.int64)
    out[0], out[1] = _support_1d(np.ascontiguousarray(x.any(axis=1) if x.size else np.zeros(0, bool)), 0,
                                 x.shape[0], True)
    out[2], out[3] = _support_1d(np.ascontiguousarray(x.any(axis=0)), 0, x.shape[1], True)
    return out


# --------------------------------------------------------------------------------------------
# decoding
# --------------------------------------------------------------------------------------------
#: Indices between two exact sines and cosines in :func:`_trig_run` (the rotation in between
#: adds at most about 1e-15 per index).
_TRIG_EXACT_EVERY = 16


@numba.njit(cache=True)
def _trig_run(start: int, count: int, n: int, sn: FloatArray, cs: FloatArray) -> None:
    """``sn[i], cs[i] = sin, cos(2 pi (start + i) / n)`` for ``i < count``, by rotation.

    Every :data:`_TRIG_EXACT_EVERY`-th angle is computed exactly; the ones in between are the
    previous one rotated by ``2 pi / n`` (two multiply-adds per value instead of two calls).
    """
    step = 2.0 * math.pi / n
    cd = math.cos(step)
    sd = math.sin(step)
    for i in range(count):
        if i % _TRIG_EXACT_EVERY == 0:
            ang = 2.0 * math.pi * ((start + i) % n) / n
            sn[i] = math.sin(ang)
            cs[i] = math.cos(ang)
        else:
            sn[i] = sn[i - 1] * cd + cs[i - 1] * sd
            cs[i] = cs[i - 1] * cd - sn[i - 1] * sd


@numba.njit(cache=True)
def _decode_axis_window(x: FloatArray, bbox: IntArray, axis: int) -> float:
    """Circular mean (neurons, in [0, n)) of the marginal of ``x`` along ``axis`` (0 rows, 1 cols).

    Only the support box is read; the sines and cosines of its rows or columns come from
    :func:`_trig_run`.
    """
    nr, nc = x.shape
    n = nr if axis == 0 else nc
    c0 = bbox[2] % nc
    split = min(bbox[3], nc - c0)
    count = bbox[1] if axis == 0 else bbox[3]
    sn = np.empty(count)
    cs = np.empty(count)
    _trig_run(bbox[0] % nr if axis == 0 else c0, count, n, sn, cs)
    s = 0.0
    c = 0.0
    for a in range(bbox[1]):
        row = x[(bbox[0] + a) % nr]
        rs = 0.0
        for b in range(bbox[3]):
            val = row[c0 + b if b < split else c0 + b - nc]
            if axis == 0:
                rs += val
            else:
                s += val * sn[b]
                c += val * cs[b]
        if axis == 0:
            s += rs * sn[a]
            c += rs * cs[a]
    pos = math.atan2(s, c) * n / (2.0 * math.pi)
    if pos < 0.0:
        pos += n
    return float(pos)


def decode_axis(x: FloatArray, axis: int) -> float:
    """Sub-neuron bump position along ``axis`` by circular mean (paper eq. 8), in neurons.

    The activity is summed over the other axis and the population vector of the marginal on
    the ring of ``n`` neurons gives ``n / (2 pi) * atan2(sum m_i sin(2 pi i / n),
    sum m_i cos(2 pi i / n))``, returned in ``[0, n)``.
    """
    return float(_decode_axis_window(np.ascontiguousarray(x, dtype=np.float64), bbox_of(x), axis))
