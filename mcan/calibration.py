"""Measured motion gain of an attractor network and its inverse.

The bump does not move by exactly the commanded shift: after the copy-and-shift the update
adds the *unshifted* activity ``X`` back (eq. 3), excitation and inhibition reshape the bump,
and the decoded motion per step is a non-linear function ``g(c)`` of the commanded shift
``c`` that depends on ``gamma``, ``E``, ``phi`` and the iterations per step. This module
measures ``g`` on the network itself (steady motion of a settled bump, decoded by circular
mean) and inverts it, so a tracker can command ``c = g^-1(d)`` to move the bump by the desired
``d`` neurons. The network dynamics are unchanged: only the velocity input is rescaled.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from mcan.errors import ConfigError, NetworkCollapseError
from mcan.network import (
    _decode_axis_window,
    bbox_of,
    excitation_kernel,
    init_activity,
    sheet_iterate_local,
)
from mcan.params import NetworkParams

FloatArray = NDArray[np.float64]

__all__ = ["MIN_GAIN", "REST_TOLERANCE", "GainTable", "check_gain", "check_network", "command_grid", "compensate",
           "compensate_xy", "measure_cross", "measure_gain", "settled_bump"]

#: Smallest motion gain ``g(c) / c`` of a usable network: below it the bump barely moves.
MIN_GAIN = 0.1
#: Largest change of any cell per update (activity has unit L2 norm) of a settled bump at rest.
REST_TOLERANCE = 1e-6


@dataclass(frozen=True)
class GainTable:
    """Monotone table of commanded shift ``c`` -> decoded displacement ``g(c)`` (neurons/step).

    Attributes
    ----------
    command:
        Commanded shifts (neurons per step), increasing, starting at 0.
    displacement:
        Measured steady displacement per step for each command, strictly increasing.
    valid:
        ``False`` when the network does not move monotonically at all (e.g. ``gamma == 0``);
        the inverse is then the identity.
    cross, cross_step:
        Sheets only (:func:`measure_cross`): ``cross[i, j]`` is the displacement along one axis
        for commands ``(i, j) * cross_step`` (this axis, the other one) over ``g(i * cross_step)``,
        the displacement without motion along the other axis. ``1 x 1`` (no correction) for a
        ring or a table without the measurement.
    """

    command: FloatArray
    displacement: FloatArray
    valid: bool
    cross: FloatArray = field(default_factory=lambda: np.ones((1, 1)))
    cross_step: float = 0.0

    @property
    def max_displacement(self) -> float:
        """Largest displacement per step the network can follow (neurons)."""
        return float(self.displacement[-1]) if self.valid else math.inf

    def small_shift_gain(self) -> float:
        """Gain ``g(c) / c`` at the smallest measured non-zero command."""
        if self.command.size < 2:
            return 1.0
        return float(self.displacement[1] / self.command[1])

    def inverse(self, d: float | FloatArray) -> FloatArray:
        """Command giving displacement ``d`` (signed; symmetric in the sign), clipped at the table end."""
        d = np.asarray(d, dtype=np.float64)
        if not self.valid:
            return d.copy()
        return np.asarray(np.sign(d) * np.interp(np.abs(d), self.displacement, self.command))

    def inverse_xy(self, dx: float, dy: float) -> tuple[float, float]:
        """Commands ``(cx, cy)`` moving a sheet's bump by ``(dx, dy)`` neurons in one step.

        Each axis is inverted with :meth:`inverse`, then corrected for the motion along the
        other axis: ``c_x = g^-1(d_x / cross(c_x0, c_y0))`` with the first commands ``c_x0``,
        ``c_y0`` (bilinear in :attr:`cross`, clamped at its edge), and the same for ``y`` with
        the axes swapped. The same arithmetic as the tracker's compiled step.
        """
        return compensate_xy(float(dx), float(dy), self.displacement if self.valid else np.zeros(1),
                             self.command if self.valid else np.zeros(1), self.cross, self.cross_step)


@numba.njit(cache=True)
def compensate(d: float, tab_d: FloatArray, tab_c: FloatArray) -> float:
    """Command (neurons/step, signed) giving displacement ``d`` by the table ``tab_d -> tab_c``
    (linear interpolation, clipped at the end; the identity for a table of size 1)."""
    if tab_d.size < 2:
        return d
    mag = np.interp(abs(d), tab_d, tab_c)
    return mag if d >= 0 else -mag


@numba.njit(cache=True)
def _bilinear(table: FloatArray, u: float, v: float) -> float:
    """``table`` at fractional indices ``(u, v)`` (bilinear, clamped at the edge)."""
    last = table.shape[0] - 1
    u = min(max(u, 0.0), float(last))
    v = min(max(v, 0.0), float(last))
    i = min(int(u), last - 1)
    j = min(int(v), last - 1)
    fu = u - i
    fv = v - j
    return float((1.0 - fu) * ((1.0 - fv) * table[i, j] + fv * table[i, j + 1])
                 + fu * ((1.0 - fv) * table[i + 1, j] + fv * table[i + 1, j + 1]))


@numba.njit(cache=True)
def compensate_xy(dx: float, dy: float, tab_d: FloatArray, tab_c: FloatArray, cross: FloatArray,
                  cross_step: float) -> tuple[float, float]:
    """Commands ``(cx, cy)`` (neurons/step) moving a sheet's bump by ``(dx, dy)`` (see :meth:`GainTable.inverse_xy`)."""
    cx = compensate(dx, tab_d, tab_c)
    cy = compensate(dy, tab_d, tab_c)
    if cross.shape[0] < 2 or tab_d.size < 2:
        return cx, cy
    ax = abs(cx) / cross_step
    ay = abs(cy) / cross_step
    return (compensate(dx / _bilinear(cross, ax, ay), tab_d, tab_c),
            compensate(dy / _bilinear(cross, ay, ax), tab_d, tab_c))


@functools.lru_cache(maxsize=64)
def _settled(params: NetworkParams, shape: tuple[int, int], ring: bool, iterations: int) -> FloatArray:
    n_rows, n_cols = shape
    x = init_activity(shape, (n_rows // 2, n_cols // 2), params.activation_radius)
    bb = bbox_of(x)
    k = excitation_kernel(params.excitation_radius)
    kr = np.ones(1) if ring else k
    work = np.zeros((4, *shape))
    prev = x.copy()
    for _ in range(iterations):
        if not sheet_iterate_local(x, bb, 0.0, 0.0, params.gamma, params.phi, kr, k, work):
            raise NetworkCollapseError(
                f"the initial bump collapsed while settling (params {params.to_dict()})",
                network="ring" if ring else "sheet",
            )
        if np.abs(x - prev).max() < 1e-14:
            break
        prev[...] = x
    x.setflags(write=False)
    return x


def settled_bump(params: NetworkParams, shape: tuple[int, int], *, ring: bool = False,
                 iterations: int = 2000) -> FloatArray:
    """The initial bump (eq. 1-2) at the centre of ``shape`` after updates at rest.

    Updates stop when no cell changes by more than 1e-14, or after ``iterations``.

    Cached per parameter set; a fresh writable copy is returned.

    Raises
    ------
    NetworkCollapseError
        If the bump dies out while settling.
    """
    return np.array(_settled(params, tuple(shape), ring, int(iterations)))


def _describe(params: NetworkParams, ring: bool) -> str:
    d = params.to_dict()
    return ("ring" if ring else "sheet") + " network (" + ", ".join(f"{k}={d[k]:g}" for k in d) + ")"


def check_network(params: NetworkParams, *, ring: bool, size: int, probe: int = 10,
                  gain: GainTable | None = None) -> None:
    """Refuse a network that cannot hold a bump at rest (or, given its ``gain``, does not move).

    The initial bump (eq. 1-2) is settled with updates at rest (:func:`settled_bump`, at most
    2000). It must not collapse, must stay a bump (activity not spread over a whole axis), must
    move with the commanded shift when ``gain`` is given (:func:`check_gain`), and must have
    come to rest: over ``probe`` further updates at rest no cell may change by more than
    :data:`REST_TOLERANCE` per update (a bump that oscillates, drifts or is still spreading or
    contracting fails). The checks run in that order, so the message names the first defect.

    Raises
    ------
    ConfigError
        Naming the network (``ring`` or ``sheet``), its parameters and what failed.
    """
    shape = (1, size) if ring else (size, size)
    what = _describe(params, ring)
    try:
        base = settled_bump(params, shape, ring=ring)
    except NetworkCollapseError as exc:
        raise ConfigError(f"{what}: the initial bump collapses while settling (all activity inhibited)") from exc
    x = base.copy()
    bb = bbox_of(x)
    if bb[3] >= size or (not ring and bb[1] >= size):
        raise ConfigError(f"{what}: no bump: after settling the activity covers the whole network")
    if gain is not None:
        check_gain(gain, params, ring=ring)
    k = excitation_kernel(params.excitation_radius)
    kr = np.ones(1) if ring else k
    work = np.zeros((4, *shape))
    change = 0.0
    for _ in range(probe):
        prev = x.copy()
        if not sheet_iterate_local(x, bb, 0.0, 0.0, params.gamma, params.phi, kr, k, work):
            raise ConfigError(f"{what}: the bump collapses at rest after settling")
        change = max(change, float(np.abs(x - prev).max()))
    if change > REST_TOLERANCE:
        raise ConfigError(
            f"{what}: the bump does not come to rest (it oscillates or drifts): after 2000 updates without "
            f"motion a cell still changes by {change:.1e} per update (limit {REST_TOLERANCE:g})"
        )


def check_gain(table: GainTable, params: NetworkParams, *, ring: bool) -> None:
    """Refuse a network whose bump does not move with the commanded shift.

    Raises
    ------
    ConfigError
        If the measured displacement does not grow with the command, or the small-shift gain
        ``g(c) / c`` is below :data:`MIN_GAIN` (e.g. ``gamma = 0``: the bump never moves).
    """
    what = _describe(params, ring)
    if not table.valid:
        raise ConfigError(f"{what}: the bump does not move with the commanded shift (no motion gain can be measured)")
    gain = table.small_shift_gain()
    if gain < MIN_GAIN:
        raise ConfigError(
            f"{what}: the bump barely moves: it follows a shift of {table.command[1]:.3g} neurons with gain "
            f"{gain:.3g} (at least {MIN_GAIN:g} needed)"
        )


def command_grid(max_command: float, n_commands: int, fine_to: float, fine_step: float) -> FloatArray:
    """Commands of a gain table (neurons/step), increasing: ``[0, fine_to]`` evenly at most every
    ``fine_step`` (where most steps land), then those of ``n_commands`` evenly spaced in
    ``[0, max_command]`` that lie beyond."""
    coarse = np.linspace(0.0, max_command, n_commands)
    top = min(fine_to, max_command)
    if top <= 0.0 or fine_step <= 0.0:
        return coarse
    fine = np.linspace(0.0, top, max(2, math.ceil(top / fine_step) + 1))
    return np.concatenate((fine, coarse[coarse > top + 0.25 * fine_step]))


@numba.njit(cache=True)
def _steady_displacement(x: FloatArray, bb: NDArray[np.int64], cx: float, cy: float, iters: int, gamma: float,
                         phi: float, kr: FloatArray, k: FloatArray, work: FloatArray, warmup_steps: int,
                         steps: int, slope: bool = True) -> tuple[float, float]:
    """Steady displacement per step (neurons; columns, rows) of the bump ``x`` driven with ``(cx, cy)`` neurons/step.

    ``x`` and its support box ``bb`` are updated in place (``cy`` must be 0 for a ring). After
    ``warmup_steps`` the unwrapped decoded position along each axis is fitted by a straight
    line over ``steps`` steps; the slopes are the displacements per step. The decoded position
    ripples with the bump's sub-neuron phase (the bump's shape and the circular mean depend on
    it, period one neuron); a least-squares slope over several whole periods averages that
    ripple out, where the mean over a few steps keeps the bias of the phases it happened to
    cover. With ``slope=False`` the displacement is the mean over the ``steps`` steps instead
    (for a bump driven from rest for a few steps, whose motion is not yet steady). ``nan`` if
    the bump collapses or spreads over a whole axis.
    """
    n_rows, size = x.shape
    two_d = cy != 0.0
    pos_x = _decode_axis_window(x, bb, 1)
    pos_y = _decode_axis_window(x, bb, 0) if two_d else 0.0
    track_x = 0.0
    track_y = 0.0
    warm_x = 0.0  # the tracks at the end of the warm-up
    warm_y = 0.0
    # running sums of the least-squares fits of the tracks against the step index
    s_t = 0.0
    s_tt = 0.0
    s_x = 0.0
    s_tx = 0.0
    s_y = 0.0
    s_ty = 0.0
    for step in range(warmup_steps + steps):
        for _ in range(iters):
            if not sheet_iterate_local(x, bb, cx / iters, cy / iters, gamma, phi, kr, k, work):
                return math.nan, math.nan
        if bb[3] >= size or (two_d and bb[1] >= n_rows):  # spread over a whole axis: not a bump
            return math.nan, math.nan
        new = _decode_axis_window(x, bb, 1)
        track_x += cx + (new - pos_x - cx + size / 2) % size - size / 2  # unwrapped around the command
        pos_x = new
        if two_d:
            new = _decode_axis_window(x, bb, 0)
            track_y += cy + (new - pos_y - cy + n_rows / 2) % n_rows - n_rows / 2
            pos_y = new
        t = float(step - warmup_steps)
        if t < 0.0:
            warm_x = track_x
            warm_y = track_y
        else:
            s_t += t
            s_tt += t * t
            s_x += track_x
            s_tx += t * track_x
            s_y += track_y
            s_ty += t * track_y
    if not slope:
        return (track_x - warm_x) / steps, (track_y - warm_y) / steps
    n = float(steps)
    den = n * s_tt - s_t * s_t
    return (n * s_tx - s_t * s_x) / den, (n * s_ty - s_t * s_y) / den


#: Steady-motion schedule of :func:`measure_gain` and :func:`measure_cross` (steps; neurons):
#: the warm-up from rest, the warm-up from the neighbouring command, the fewest steps and the
#: least travel a slope is fitted over.
FIRST_WARMUP_STEPS, WARMUP_STEPS, MEASURE_STEPS, TRAVEL = 100, 10, 20, 3.0


def _steady_schedule(c: float, first: bool, first_warmup_steps: int, warmup_steps: int, measure_steps: int,
                     travel: float) -> tuple[int, int]:
    """``(warm-up steps, measured steps)`` for command ``c`` (neurons/step): the longer warm-up
    from rest when ``first``, and at least ``travel`` neurons of motion measured."""
    return first_warmup_steps if first else warmup_steps, max(measure_steps, math.ceil(travel / c))


@functools.lru_cache(maxsize=64)
def measure_gain(
    params: NetworkParams,
    *,
    ring: bool,
    size: int,
    max_command: float,
    n_commands: int = 49,
    fine_to: float = 0.0,
    fine_step: float = 0.02,
    first_warmup_steps: int = FIRST_WARMUP_STEPS,
    warmup_steps: int = WARMUP_STEPS,
    measure_steps: int = MEASURE_STEPS,
    travel: float = TRAVEL,
    coarse_warmup_steps: int = 6,
    coarse_measure_steps: int = 12,
) -> GainTable:
    """Measure the steady displacement per step ``g(c)`` for commands ``c`` in ``[0, max_command]``.

    The commands are ``n_commands`` evenly spaced ones plus one every ``fine_step`` up to
    ``fine_to`` (:func:`command_grid`): the tracker inverts the table by linear interpolation,
    whose error is about ``g'' h^2 / 8`` for spacing ``h``, and a multiscale tracker's steps
    nearly all ask for at most one neuron per step. The settled bump is driven along the column
    axis with each command in increasing order, ``c`` neurons per step (split over
    ``params.iterations`` iterations, as in the tracker), continuing from the bump the previous
    command left; the displacement is the slope of its decoded position after a warm-up
    (:func:`_steady_displacement`, over at least ``measure_steps`` steps and ``travel`` neurons).
    A moving bump's shape takes on the order of a hundred steps to settle (its support grows as
    it moves, and the gain with it, by a few 1e-4), hence ``first_warmup_steps`` from rest and
    ``warmup_steps`` from the neighbouring command. Commands beyond ``fine_to`` (fast turns and
    the largest sheet's fast steps, which come one at a time in a drive) are measured from the
    settled bump at rest instead: ``coarse_warmup_steps``, then ``coarse_measure_steps``. Each
    step's decoded motion is unwrapped around the command, so a ring's table can reach half the
    ring. The table is cut where the displacement stops increasing or the bump collapses.

    Cached per argument set (the tables are read-only).

    Parameters
    ----------
    params:
        Network parameters.
    ring:
        Measure a ring (``1 x size``) instead of a ``size x size`` sheet.
    size:
        Number of neurons per axis.
    max_command:
        Largest commanded shift (neurons per step).
    fine_to, fine_step:
        Range ``[0, fine_to]`` measured every ``fine_step`` neurons per step (0: no fine part).
    """
    shape = (1, size) if ring else (size, size)
    k = excitation_kernel(params.excitation_radius)
    kr = np.ones(1) if ring else k
    work = np.zeros((4, *shape))
    try:
        base = settled_bump(params, shape, ring=ring)
    except NetworkCollapseError:
        return GainTable(np.zeros(1), np.zeros(1), False)
    commands = command_grid(max_command, n_commands, fine_to, fine_step)
    disp = np.full(commands.size, np.nan)
    disp[0] = 0.0
    x = base.copy()
    bb = bbox_of(x)
    for i in range(1, commands.size):
        cmd = float(commands[i])
        if cmd <= fine_to:  # steady motion, continuing from the previous command's bump
            warm, steps = _steady_schedule(cmd, i == 1, first_warmup_steps, warmup_steps, measure_steps, travel)
        else:  # beyond the fine range (fast turns, fast sheets: single steps in a drive): from rest
            x[...] = base
            bb[:] = bbox_of(base)
            warm, steps = coarse_warmup_steps, coarse_measure_steps
        disp[i] = _steady_displacement(x, bb, cmd, 0.0, params.iterations, params.gamma, params.phi, kr, k, work,
                                       warm, steps, cmd <= fine_to)[0]
        if not math.isfinite(disp[i]):
            break
    # strictly increasing prefix
    n_ok = 1
    while n_ok < commands.size and np.isfinite(disp[n_ok]) and disp[n_ok] > disp[n_ok - 1] + 1e-9:
        n_ok += 1
    if n_ok < 3:
        return GainTable(commands[:1], np.zeros(1), False)
    d = disp[:n_ok].copy()
    d[0] = 0.0
    c = commands[:n_ok].copy()
    for arr in (c, d):
        arr.setflags(write=False)
    return GainTable(c, d, True)


@functools.lru_cache(maxsize=64)
def measure_cross(
    params: NetworkParams,
    *,
    size: int,
    max_command: float,
    fine_to: float,
    n_steps: int = 8,
    first_warmup_steps: int = FIRST_WARMUP_STEPS,
    warmup_steps: int = WARMUP_STEPS,
    measure_steps: int = MEASURE_STEPS,
    travel: float = TRAVEL,
) -> GainTable:
    """The sheet's gain table with its cross-axis correction (:attr:`GainTable.cross`).

    A bump moving along both axes does not move along either as it does alone: the bilinear
    shift along one axis smooths the bump across it, which changes the motion along the other
    axis (by up to about 3e-3 of it for the shipped sheet). For commands ``a = i h``, ``b = j h``
    (``h = fine_to / n_steps``) the settled bump is driven with ``(a, b)`` neurons per step
    (for each ``i`` the ``j >= i`` in increasing order, continuing from the previous bump, warm-ups
    and slope fits as in :func:`measure_gain`), giving ``cross[i, j] = g_x(a, b) / g(a)`` and, by
    the symmetry of the square sheet, ``cross[j, i] = g_y(a, b) / g(b)``, with ``g`` the
    one-axis table of :func:`measure_gain` with ``max_command`` and ``fine_to`` (``cross[i, 0] = 1``).
    For ``i = 0`` the command along the first axis is ``h / 4`` instead of 0 (the ratio needs a
    motion).

    Cached per argument set.
    """
    base_table = measure_gain(params, ring=False, size=size, max_command=max_command, fine_to=fine_to)
    if not base_table.valid or base_table.command[-1] < fine_to:
        return base_table
    h = fine_to / n_steps
    k = excitation_kernel(params.excitation_radius)
    work = np.zeros((4, size, size))
    base = settled_bump(params, (size, size))
    cross = np.ones((n_steps + 1, n_steps + 1))

    def g(c: float) -> float:
        return float(np.interp(c, base_table.command, base_table.displacement))

    for i in range(n_steps + 1):
        a = i * h if i else 0.25 * h
        x = base.copy()
        bb = bbox_of(x)
        for j in range(max(i, 1), n_steps + 1):
            b = j * h
            warm, steps = _steady_schedule(a, j == max(i, 1), first_warmup_steps, warmup_steps, measure_steps, travel)
            gx, gy = _steady_displacement(x, bb, a, b, params.iterations, params.gamma, params.phi, k, k, work,
                                          warm, steps)
            if not (math.isfinite(gx) and math.isfinite(gy)):
                return base_table  # the bump does not survive the diagonal motion: no correction
            cross[i, j] = gx / g(a)
            if i:
                cross[j, i] = gy / g(b)
    cross.setflags(write=False)
    return GainTable(base_table.command, base_table.displacement, True, cross, h)
