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
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mcan.errors import NetworkCollapseError
from mcan.network import (
    _decode_axis_window,
    bbox_of,
    excitation_kernel,
    init_activity,
    sheet_iterate_local,
)
from mcan.params import NetworkParams

FloatArray = NDArray[np.float64]

__all__ = ["GainTable", "measure_gain", "settled_bump"]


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
    """

    command: FloatArray
    displacement: FloatArray
    valid: bool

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


def measure_gain(
    params: NetworkParams,
    *,
    ring: bool,
    size: int,
    max_command: float,
    n_commands: int = 49,
    warmup_steps: int = 6,
    measure_steps: int = 12,
) -> GainTable:
    """Measure the steady displacement per step for commands in ``[0, max_command]``.

    For each command ``c`` the settled bump is driven with ``c`` neurons per step (split over
    ``params.iterations`` iterations, as in the tracker) along the column axis; after
    ``warmup_steps`` the decoded displacement is averaged over ``measure_steps`` steps. The
    table is cut where the displacement stops increasing or the bump collapses.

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
    """
    shape = (1, size) if ring else (size, size)
    k = excitation_kernel(params.excitation_radius)
    kr = np.ones(1) if ring else k
    work = np.zeros((4, *shape))
    try:
        base = settled_bump(params, shape, ring=ring)
    except NetworkCollapseError:
        return GainTable(np.zeros(1), np.zeros(1), False)
    commands = np.linspace(0.0, max_command, n_commands)
    disp = np.full(n_commands, np.nan)
    iters = params.iterations
    for i, c in enumerate(commands):
        x = base.copy()
        bb = bbox_of(x)
        pos = _decode_axis_window(x, bb, 1)
        travelled = 0.0
        ok = True
        for step in range(warmup_steps + measure_steps):
            for _ in range(iters):
                if not sheet_iterate_local(x, bb, c / iters, 0.0, params.gamma, params.phi, kr, k, work):
                    ok = False
                    break
            if not ok or 2 * bb[3] > size:  # collapsed, or spread over half the axis: not a bump
                ok = False
                break
            new = _decode_axis_window(x, bb, 1)
            delta = (new - pos + size / 2) % size - size / 2
            pos = new
            if step >= warmup_steps:
                travelled += delta
        if not ok:
            break
        disp[i] = travelled / measure_steps
    # strictly increasing prefix
    n_ok = 1
    while n_ok < n_commands and np.isfinite(disp[n_ok]) and disp[n_ok] > disp[n_ok - 1] + 1e-9:
        n_ok += 1
    if n_ok < 3:
        return GainTable(commands[:1], np.zeros(1), False)
    d = disp[:n_ok].copy()
    d[0] = 0.0
    return GainTable(commands[:n_ok].copy(), d, True)
