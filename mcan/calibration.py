"""Measured motion gain of an attractor network and its inverse.

The bump does not move by exactly the commanded shift: after the copy-and-shift the update
adds the *unshifted* activity ``X`` back (eq. 3), excitation and inhibition reshape the bump,
and the decoded motion per step is a non-linear function ``g(c)`` of the commanded shift
``c`` that depends on ``gamma``, ``E``, ``phi`` and the iterations per step. This module
measures ``g`` on the network itself (steady motion of a settled bump, decoded by circular
mean) and inverts it, so a tracker can command ``c = g^-1(d)`` to move the bump by the desired
``d`` neurons. The network dynamics are unchanged: only the velocity input is rescaled.

The steady gain leaves two offsets that do not grow with the distance, measured here too
(:func:`measure_transients`) and made up for in the velocity input (:func:`transient_xy`): the
start lag (a bump set moving from rest moves slower while its moving shape builds up, and
keeps the loss) and the cross-axis drift (a bump moving along one axis creeps along the other
toward the half-neuron phase there).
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

__all__ = ["MIN_GAIN", "REST_TOLERANCE", "GainTable", "Transients", "check_gain", "check_network", "command_grid",
           "compensate", "compensate_xy", "measure_cross", "measure_gain", "measure_transients", "settled_bump",
           "transient_xy"]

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


# --------------------------------------------------------------------------------------------
# transients of a sheet's bump: the start lag and the cross-axis phase drift
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Transients:
    """What a sheet's bump does beyond its steady gain (:func:`measure_transients`), per step.

    Attributes
    ----------
    lag, lag_step:
        Start lag: a bump set moving from rest trails the steady motion of the gain table by a
        fixed amount once its moving shape has built up (it elongates along the motion over a
        few tens of steps, moving slower meanwhile). ``lag[i, j]`` is that amount (neurons,
        along the axis moving at ``i * lag_step`` neurons/step while the other moves at
        ``j * lag_step``; negative: it leads). Stopping does not give it back.
    build, relax:
        Rates (per step) at which the moving shape builds up while the sheet moves, and
        relaxes back to the shape at rest while it is updated without motion: the part of
        the lag still to come after ``t`` steps of motion from rest is ``(1 - build)^t``.
    drift, drift_step:
        Cross-axis drift: a bump moving along one axis creeps along the other toward the
        half-neuron phase there. ``drift[p, j]`` is that motion (neurons/step) at sub-neuron
        phase ``p / (P - 1) / 2`` (``P`` rows, phases 0 to 0.5) along the still axis, while the
        other moves at ``j * drift_step`` neurons/step; it is odd about phase 0.5 (phase
        ``1 - q`` drifts by minus the drift at ``q``).
    """

    lag: FloatArray = field(default_factory=lambda: np.zeros((1, 1)))
    lag_step: float = 0.0
    build: float = 0.0
    relax: float = 0.0
    drift: FloatArray = field(default_factory=lambda: np.zeros((1, 1)))
    drift_step: float = 0.0

    @property
    def valid(self) -> bool:
        """Whether any correction was measured (``False``: :func:`transient_xy` leaves the motion as it is)."""
        return bool(self.lag.shape[0] > 1 or self.drift.shape[0] > 1)


@numba.njit(cache=True)
def _interp_row(row: FloatArray, step: float, m: float) -> float:
    """``row`` (values at ``0, step, 2 step, ...``) at ``m``, linear, clamped at the end."""
    u = min(m / step, float(row.size - 1))
    i = min(int(u), row.size - 2)
    f = u - i
    return float((1.0 - f) * row[i] + f * row[i + 1])


@numba.njit(cache=True)
def _drift_at(drift: FloatArray, drift_step: float, position: float, other: float) -> float:
    """Cross-axis drift (neurons/step) of a bump decoded at ``position`` (neurons) along the
    still axis while the other axis moves by ``other`` neurons/step (:attr:`Transients.drift`)."""
    phase = position - math.floor(position)
    sign = 1.0
    if phase > 0.5:
        phase = 1.0 - phase
        sign = -1.0
    u = phase * 2.0 * (drift.shape[0] - 1)
    i = min(int(u), drift.shape[0] - 2)
    f = u - i
    return float(sign * ((1.0 - f) * _interp_row(drift[i], drift_step, other)
                         + f * _interp_row(drift[i + 1], drift_step, other)))


@numba.njit(cache=True)
def transient_xy(dx: float, dy: float, pos_x: float, pos_y: float, state: FloatArray, k: int, lag: FloatArray,
                 lag_step: float, build: float, relax: float, drift: FloatArray,
                 drift_step: float) -> tuple[float, float]:
    """Displacement (neurons/step) to ask of a sheet whose bump should move by ``(dx, dy)``.

    ``pos_x``, ``pos_y`` are its decoded position (neurons) before the step and ``state[k]``
    the fraction of its start lag already built up (0 at rest shape, updated in place).
    The lag still to come, ``lag(|dx|, |dy|) * (1 - state)``, is made up at the rate ``build``
    (``lag(.) * build * (1 - state)`` per step, along each axis in the direction of its motion),
    the cross-axis drift along each axis is subtracted, and the state builds up (or relaxes
    at ``relax`` when the sheet moves by less than ``lag_step``). Then invert the gain
    (:func:`compensate_xy`). The identity for tables of size 1.
    """
    ax = abs(dx)
    ay = abs(dy)
    ox = dx
    oy = dy
    if lag.shape[0] > 1:
        a = state[k]
        owed = build * (1.0 - a)
        lx = _bilinear(lag, ax / lag_step, ay / lag_step)
        ly = _bilinear(lag, ay / lag_step, ax / lag_step)
        ox += owed * (lx if dx >= 0 else -lx) if ax > 0.0 else 0.0
        oy += owed * (ly if dy >= 0 else -ly) if ay > 0.0 else 0.0
        moving = min(1.0, math.hypot(ax, ay) / lag_step)
        state[k] = a + moving * build * (1.0 - a) - (1.0 - moving) * relax * a
    if drift.shape[0] > 1:  # measured on a still axis: faded out as the axis itself moves
        ox -= max(0.0, 1.0 - ax / drift_step) * _drift_at(drift, drift_step, pos_x, ay)
        oy -= max(0.0, 1.0 - ay / drift_step) * _drift_at(drift, drift_step, pos_y, ax)
    return ox, oy


@numba.njit(cache=True)
def _drive(x: FloatArray, bb: NDArray[np.int64], dx: float, dy: float, steps: int, iters: int, gamma: float,
           phi: float, k: FloatArray, work: FloatArray, tab_d: FloatArray, tab_c: FloatArray, cross: FloatArray,
           cross_step: float, out: FloatArray) -> bool:
    """Move the bump ``x`` (support box ``bb``, both updated in place) by ``(dx, dy)`` neurons per step
    for ``steps`` steps through the gain inverse (:func:`compensate_xy`), as the tracker does.

    ``out[t]`` receives the unwrapped decoded motion (columns, rows) after step ``t`` minus the
    asked one (``out`` may have fewer rows than ``steps``: the later steps are not recorded).
    Returns ``False`` if the bump collapses or spreads over a whole axis.
    """
    n_rows, size = x.shape
    cx, cy = compensate_xy(dx, dy, tab_d, tab_c, cross, cross_step)
    px = _decode_axis_window(x, bb, 1)
    py = _decode_axis_window(x, bb, 0)
    ex = 0.0
    ey = 0.0
    for t in range(steps):
        for _ in range(iters):
            if not sheet_iterate_local(x, bb, cx / iters, cy / iters, gamma, phi, k, k, work):
                return False
        if bb[3] >= size or bb[1] >= n_rows:
            return False
        nx = _decode_axis_window(x, bb, 1)
        ny = _decode_axis_window(x, bb, 0)
        ex += (nx - px - dx + size / 2) % size - size / 2
        ey += (ny - py - dy + n_rows / 2) % n_rows - n_rows / 2
        px = nx
        py = ny
        if t < out.shape[0]:
            out[t, 0] = ex
            out[t, 1] = ey
    return True


def _fit_lag(err: FloatArray, disp: tuple[float, float], rates: FloatArray) -> tuple[FloatArray, float, float]:
    """Fit ``err[t, axis] = c - L (1 - (1 - r)^(t+1)) + s (t+1) + ripple`` to a start from rest.

    The ripple is a Fourier series (3 harmonics) in each moving axis' sub-neuron phase
    ``disp * (t+1)``; ``r`` is shared by the axes and chosen from ``rates`` by least squares
    (for every rate at once: the build-up column is projected off the other columns).
    Returns the offsets ``L - c`` per axis (0 for an axis that does not move: neurons), ``r``
    and the fraction of the error's variance the fit leaves.
    """
    t = np.arange(1, err.shape[0] + 1, dtype=np.float64)
    build = -(1.0 - (1.0 - rates[None, :]) ** t[:, None])  # (T, R)
    moving = [axis for axis in range(2) if disp[axis] != 0.0]
    cost = np.zeros(rates.size)
    fixed = {}
    for axis in moving:
        psi = 2.0 * math.pi * ((disp[axis] * t) % 1.0)
        cols = [np.ones_like(t), t] + [f(h * psi) for h in (1, 2, 3) for f in (np.cos, np.sin)]
        q, _ = np.linalg.qr(np.column_stack(cols))
        y = err[:, axis] - q @ (q.T @ err[:, axis])
        b = build - q @ (q.T @ build)
        cost += float(y @ y) - (b.T @ y) ** 2 / np.maximum(np.sum(b * b, axis=0), 1e-300)
        fixed[axis] = np.column_stack(cols)
    if not moving:
        return np.zeros(2), 0.0, 1.0
    best = int(np.argmin(cost))
    lags = np.zeros(2)
    for axis in moving:
        a = np.column_stack((build[:, best], fixed[axis]))
        coef, *_ = np.linalg.lstsq(a, err[:, axis], rcond=None)
        lags[axis] = coef[0] - coef[1]
    var = float(sum(np.sum((err[:, a] - err[:, a].mean()) ** 2) for a in moving))
    return lags, float(rates[best]), float(cost[best]) / var if var > 0 else 1.0


#: Schedule of :func:`measure_transients`: steps of a start from rest (and of a restart), the
#: cells of the lag table along each axis (commands every ``fine_to / LAG_CELLS``), the build-up
#: rates tried, the stops (steps) of the relaxation measurement, the phases of the drift table
#: (0 to 0.5) and its warm-up and measured steps.
LAG_STEPS, LAG_CELLS = 200, 8
BUILD_RATES = np.geomspace(0.005, 0.3, 24)
RELAX_STOPS = (0, 5, 10, 20, 40, 80, 160)
DRIFT_PHASES, DRIFT_WARMUP, DRIFT_STEPS = 5, 100, 100


class _Sheet:
    """A sheet network driven through its gain inverse (the measurements of :func:`measure_transients`)."""

    def __init__(self, params: NetworkParams, size: int, table: GainTable) -> None:
        self.p = params
        self.k = excitation_kernel(params.excitation_radius)
        self.work = np.zeros((4, size, size))
        self.base = settled_bump(params, (size, size))
        self.tab = (table.displacement, table.command, table.cross, table.cross_step)

    def start(self) -> tuple[FloatArray, NDArray[np.int64]]:
        """A fresh settled bump and its support box."""
        x = self.base.copy()
        return x, bbox_of(x)

    def drive(self, x: FloatArray, bb: NDArray[np.int64], dx: float, dy: float, steps: int,
              record: int = 0) -> FloatArray:
        """Move ``x`` by ``(dx, dy)`` neurons per step (:func:`_drive`); the errors of the first ``record`` steps."""
        out = np.zeros((record, 2))
        if not _drive(x, bb, dx, dy, steps, self.p.iterations, self.p.gamma, self.p.phi, self.k, self.work,
                      *self.tab, out):
            raise NetworkCollapseError("the bump did not survive the transient measurement", network="sheet")
        return out


def _lag_table(net: _Sheet, h: float) -> tuple[FloatArray, float]:
    """Start lags (neurons) for commands ``(i h, j h)`` (:attr:`Transients.lag`) and the build-up rate.

    Each pair ``i <= j`` is driven from the settled bump for :data:`LAG_STEPS` steps and fitted
    by :func:`_fit_lag` with a rate of its own; the square sheet's symmetry gives ``(j, i)``.
    The sheet's rate is the median of the fits whose lag is at least a quarter of the largest
    (where the rate is well defined) and whose rate is above the smallest tried; every pair is
    then fitted again with that rate. A build-up whose time constant is more than a quarter of
    the measured steps is not over within them and cannot be told from a steady gain error: no lag
    is measured then (zeros, rate 0).
    """
    n = LAG_CELLS
    runs: list[tuple[int, int, FloatArray]] = []
    fits: list[tuple[float, float]] = []
    for i in range(n + 1):
        for j in range(max(i, 1), n + 1):
            x, bb = net.start()
            err = net.drive(x, bb, i * h, j * h, LAG_STEPS, LAG_STEPS)
            lags, r, _ = _fit_lag(err, (i * h, j * h), BUILD_RATES)
            runs.append((i, j, err))
            fits.append((r, float(np.abs(lags).max())))
    big = max(size for _, size in fits)
    rates = [r for r, size in fits if size >= 0.25 * big and r > BUILD_RATES[0]]
    build = float(np.median(rates)) if big > 0 and rates else 0.0
    lag = np.zeros((n + 1, n + 1))
    if build < 4.0 / LAG_STEPS:
        return lag, 0.0
    for i, j, err in runs:
        lags = _fit_lag(err, (i * h, j * h), np.array([build]))[0]
        lag[i, j], lag[j, i] = (lags[0], lags[1]) if i != j else (lags.mean(), lags.mean())
    return lag, build


def _relax_rate(net: _Sheet, lag: FloatArray, h: float, build: float) -> float:
    """Rate (per step) at which a moving bump's shape relaxes while its sheet is updated at rest.

    The bump is driven along one axis at the command of the largest start lag, held for each
    of :data:`RELAX_STOPS` steps, driven again: the lag of the restart grows from none to the
    start lag from rest as ``1 - (1 - relax)^stop``.
    """
    i = int(np.argmax(np.abs(lag[:, 0])))
    if i == 0 or build <= 0.0:
        return 0.0
    m = i * h
    again = []
    for stop in RELAX_STOPS:
        x, bb = net.start()
        net.drive(x, bb, m, 0.0, LAG_STEPS)
        net.drive(x, bb, 0.0, 0.0, stop)
        err = net.drive(x, bb, m, 0.0, LAG_STEPS, LAG_STEPS)
        again.append(_fit_lag(err, (m, 0.0), np.array([build]))[0][0])
    full = lag[i, 0] - again[0]
    frac = (np.array(again) - again[0]) / full
    stops = np.asarray(RELAX_STOPS, dtype=np.float64)
    cost = [float(np.sum((1.0 - (1.0 - r) ** stops - frac) ** 2)) for r in BUILD_RATES]
    return float(BUILD_RATES[int(np.argmin(cost))])


def _drift_table(net: _Sheet, h: float) -> FloatArray:
    """Cross-axis drift (neurons/step) at phases ``0, 1/8, ..., 1/2`` (:data:`DRIFT_PHASES`) of the
    still axis for motions ``j h`` (``j = 0 .. LAG_CELLS``) along the other (:attr:`Transients.drift`).

    The settled bump is moved slowly (0.01 neurons/step) along the columns to each inner phase
    and left at rest for 50 steps; it is then driven along the rows, and after
    :data:`DRIFT_WARMUP` steps the slope of its column position over :data:`DRIFT_STEPS` steps
    is the drift at the phase it was decoded at (interpolated onto the table's phases, with
    none at phases 0 and 1/2, where the bump is symmetric).
    """
    phases = np.linspace(0.0, 0.5, DRIFT_PHASES)
    drift = np.zeros((DRIFT_PHASES, LAG_CELLS + 1))
    t = np.arange(DRIFT_STEPS, dtype=np.float64)
    for j in range(1, LAG_CELLS + 1):
        at = [0.0]
        val = [0.0]
        for q in phases[1:-1]:
            x, bb = net.start()
            net.drive(x, bb, 0.01, 0.0, round(q / 0.01))
            net.drive(x, bb, 0.0, 0.0, 50)
            net.drive(x, bb, 0.0, j * h, DRIFT_WARMUP)
            start = _decode_axis_window(x, bb, 1)
            err = net.drive(x, bb, 0.0, j * h, DRIFT_STEPS, DRIFT_STEPS)
            at.append(float((start + err[DRIFT_STEPS // 2, 0]) % 1.0))
            val.append(float(np.polyfit(t, err[:, 0], 1)[0]))
        at.append(0.5)
        val.append(0.0)
        order = np.argsort(at)
        drift[:, j] = np.interp(phases, np.asarray(at)[order], np.asarray(val)[order])
    return drift


@functools.lru_cache(maxsize=64)
def measure_transients(params: NetworkParams, *, size: int, max_command: float, fine_to: float) -> Transients:
    """Measure a sheet's start lag, its build-up and relaxation rates and its cross-axis drift.

    The steady gain table (:func:`measure_cross` with ``max_command`` and ``fine_to``) makes a
    bump in steady motion move as asked; these are what it leaves (see :class:`Transients`),
    measured through that table over commands up to ``fine_to`` (every ``fine_to / LAG_CELLS``):
    the lag of a start from rest per pair of commands (:func:`_lag_table`), the relaxation at
    rest (:func:`_relax_rate`) and the drift (:func:`_drift_table`). No correction (an empty
    :class:`Transients`) for a network whose gain table is not valid or does not reach ``fine_to``,
    or whose bump does not survive the measurement.

    Cached per argument set.
    """
    table = measure_cross(params, size=size, max_command=max_command, fine_to=fine_to)
    if not table.valid or table.command[-1] < fine_to or table.cross.shape[0] < 2:
        return Transients()
    net = _Sheet(params, size, table)
    h = fine_to / LAG_CELLS
    try:
        lag, build = _lag_table(net, h)
        relax = _relax_rate(net, lag, h, build)
        drift = _drift_table(net, h)
    except NetworkCollapseError:
        return Transients()
    for arr in (lag, drift):
        arr.setflags(write=False)
    return Transients(lag, h, build, relax, drift, h)
