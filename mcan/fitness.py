"""Fitness functions of the genetic-algorithm tuner (paper section III-D).

The paper's fitness is minus the sum of absolute differences (SAD) between the decoded and the
true position (heading for the head-direction ring), on velocities drawn uniformly from the
network's operating range. Higher is better; 0 is perfect.

* :func:`ring_fitness`: a tracker with cheap sheets (one small sheet) is fed ``v = 0`` and
  ``w ~ U(-w_max, w_max)`` rad/step; SAD of the wrapped heading error against the integrated
  heading, over all ``T + 1`` poses.
* :func:`sheet_fitness`: the multiscale tracker (ring parameters fixed) is fed
  ``v ~ U(0, 20)`` m/step and small ``w ~ U(-w_max, w_max)``; SAD of ``|dx| + |dy|`` against
  :func:`mcan.drive.integrate`, over all ``T + 1`` poses.

A genome whose network collapses (:class:`~mcan.errors.NetworkCollapseError`, while settling or
while tracking) or that is not a valid configuration (:class:`~mcan.errors.ConfigError`, e.g.
an excitation kernel larger than the sheet, or a ring that cannot follow ``max_turn``), or whose
sheets cannot follow the fitness drive's speeds (:class:`~mcan.tracker.InputRangeError`), scores
:data:`COLLAPSED` (``-inf``): it ranks last and is counted by the GA as collapsed.
:func:`evaluate_genome` returns the reason beside the score, so a caller can say why a
generation collapsed.

The ring fitness runs the ring beside one small sheet of fixed parameters
(:data:`RING_FITNESS_SHEET`): a tracker needs a sheet, but at ``v = 0`` it never moves, so its
parameters must not be those being tuned elsewhere (a wide tuned sheet covers a 16 x 16 sheet
and would refuse every ring).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mcan.drive import integrate, wrap_angle
from mcan.errors import ConfigError, NetworkCollapseError
from mcan.params import NetworkParams
from mcan.tracker import DEFAULT_RING, DEFAULT_SHEET, InputRangeError, Tracker, TrackerConfig

FloatArray = NDArray[np.float64]

__all__ = [
    "COLLAPSED",
    "GENOME_CONFIG",
    "RING_FITNESS_CONFIG",
    "RING_FITNESS_SHEET",
    "Evaluation",
    "draw_velocities",
    "evaluate_genome",
    "params_from_genome",
    "ring_fitness",
    "sheet_fitness",
]

#: Fitness of a genome whose network collapses or whose parameters are invalid.
COLLAPSED = -math.inf

#: Parameters of the one small sheet beside the ring in the ring fitness (it never moves there).
RING_FITNESS_SHEET = DEFAULT_SHEET
#: Tracker used for the ring fitness: the real 360-neuron ring with one small, cheap sheet.
#: The paper's architecture as a sheet genome is tracked: steady gain compensation only (the
#: start lag and drift take 0.4-15 s per parameter set to measure; the tuned set gets them).
GENOME_CONFIG = TrackerConfig.multiscale(compensate_transients=False)
RING_FITNESS_CONFIG = TrackerConfig(scales=(1.0,), size=16, sheet=RING_FITNESS_SHEET, ring=DEFAULT_RING)


class Evaluation(NamedTuple):
    """A genome's fitness and, for a collapsed or refused genome, why.

    Attributes
    ----------
    fitness:
        ``-SAD`` (rad for the ring, m for the sheets), or :data:`COLLAPSED`.
    refusal:
        ``None`` for a finite fitness; else the error message that refused the genome.
    """

    fitness: float
    refusal: str | None = None


def draw_velocities(
    rng: np.random.Generator,
    n_steps: int,
    *,
    v_range: tuple[float, float] = (0.0, 20.0),
    w_max: float = 0.1,
) -> tuple[FloatArray, FloatArray]:
    """Velocities drawn uniformly from an operating range.

    Parameters
    ----------
    rng:
        Generator (the caller seeds it; the same draws are used for every genome of a generation).
    n_steps:
        Number of steps.
    v_range:
        Speed interval (m/step); ``(0, 0)`` gives ``v = 0`` (ring fitness).
    w_max:
        Heading changes are drawn from ``U(-w_max, w_max)`` (rad/step).

    Returns
    -------
    v, w:
        Arrays of shape ``(n_steps,)``; ``w`` is drawn first, then ``v``.
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 1:
        raise ConfigError(f"n_steps must be a positive integer, got {n_steps!r}")
    lo, hi = float(v_range[0]), float(v_range[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
        raise ConfigError(f"v_range must satisfy 0 <= low <= high, got {v_range!r}")
    if not (math.isfinite(w_max) and w_max >= 0.0):
        raise ConfigError(f"w_max must be a non-negative number, got {w_max!r}")
    w = rng.uniform(-w_max, w_max, int(n_steps))
    v = np.zeros(int(n_steps)) if hi == 0.0 else rng.uniform(lo, hi, int(n_steps))
    return v, w


def params_from_genome(genome: Mapping[str, Any], base: NetworkParams) -> NetworkParams:
    """``base`` with the genome's genes substituted (genes not tuned keep the base value).

    Raises
    ------
    ConfigError
        If a gene is not a network parameter or a value is invalid.
    """
    d = base.to_dict()
    unknown = set(genome) - set(d)
    if unknown:
        raise ConfigError(f"genome has unknown gene(s) {sorted(unknown)}; valid: {sorted(d)}")
    d.update(genome)
    return NetworkParams.from_dict(d)


def ring_fitness(
    params: NetworkParams, w: ArrayLike, *, config: TrackerConfig | None = None
) -> float:
    """Minus the SAD of the wrapped heading error of the head-direction ring.

    Parameters
    ----------
    params:
        Ring parameters to evaluate.
    w:
        Heading changes (rad/step); the tracker is fed ``v = 0``.
    config:
        Tracker architecture (default :data:`RING_FITNESS_CONFIG`); its ring parameters are
        replaced by ``params``.

    Returns
    -------
    float
        ``-sum_t |wrap(heading_est[t] - heading_true[t])|`` (rad), or :data:`COLLAPSED`.
    """
    return _ring(params, w, config).fitness


def _ring(params: NetworkParams, w: ArrayLike, config: TrackerConfig | None) -> Evaluation:
    wa = np.asarray(w, dtype=np.float64)
    v = np.zeros_like(wa)
    try:
        cfg = (config or RING_FITNESS_CONFIG).with_params(ring=params)
        res = Tracker(cfg).run(v, wa)
    except (NetworkCollapseError, ConfigError, InputRangeError) as exc:
        return Evaluation(COLLAPSED, str(exc))
    _, _, h = integrate(v, wa)
    return _finite(float(np.sum(np.abs(wrap_angle(res.heading - h)))))


def _finite(sad: float) -> Evaluation:
    return Evaluation(-sad) if math.isfinite(sad) else Evaluation(COLLAPSED, f"the error sum is not finite ({sad})")


def sheet_fitness(
    sheet_params: NetworkParams,
    ring_params: NetworkParams,
    v: ArrayLike,
    w: ArrayLike,
    *,
    config: TrackerConfig | None = None,
) -> float:
    """Minus the SAD of the decoded position of the multiscale tracker.

    Parameters
    ----------
    sheet_params:
        Sheet parameters to evaluate.
    ring_params:
        Fixed (given or already tuned) ring parameters.
    v, w:
        Speeds (m/step) and heading changes (rad/step).
    config:
        Tracker architecture (default :meth:`TrackerConfig.multiscale` without the start-lag and
        drift correction, as the tuner tracks a genome); its parameters are replaced by
        ``sheet_params`` and ``ring_params``.

    Returns
    -------
    float
        ``-sum_t (|x_est - x_true| + |y_est - y_true|)`` (m) against
        :func:`mcan.drive.integrate`, or :data:`COLLAPSED`.
    """
    return _sheet(sheet_params, ring_params, v, w, config).fitness


def _sheet(sheet_params: NetworkParams, ring_params: NetworkParams, v: ArrayLike, w: ArrayLike,
           config: TrackerConfig | None) -> Evaluation:
    va = np.asarray(v, dtype=np.float64)
    wa = np.asarray(w, dtype=np.float64)
    try:
        cfg = (config or GENOME_CONFIG).with_params(sheet=sheet_params, ring=ring_params)
        res = Tracker(cfg).run(va, wa)
    except (NetworkCollapseError, ConfigError, InputRangeError) as exc:
        return Evaluation(COLLAPSED, str(exc))
    x, y, _ = integrate(va, wa)
    return _finite(float(np.sum(np.abs(res.x - x) + np.abs(res.y - y))))


def evaluate_genome(
    target: str,
    genome: Mapping[str, Any],
    base: NetworkParams,
    ring: NetworkParams,
    v: ArrayLike,
    w: ArrayLike,
    config: TrackerConfig,
) -> Evaluation:
    """Fitness f(P_i) of one genome and, if it collapsed, why: the unit of work the GA hands out.

    Parameters
    ----------
    target:
        ``"ring"`` (:func:`ring_fitness` on ``w``; ``v`` is ignored) or ``"sheet"``
        (:func:`sheet_fitness` on ``v``, ``w`` with the fixed ``ring``).
    genome:
        ``{gene: value}``; genes not in the genome keep their ``base`` value.
    base:
        Base parameters of the tuned network.
    ring:
        Ring parameters held fixed while the sheets are tuned.
    v, w:
        The generation's velocities (m/step, rad/step).
    config:
        Tracker architecture of the fitness.

    Returns
    -------
    Evaluation
        ``-SAD``, or :data:`COLLAPSED` with the message that refused the genome.
    """
    try:
        params = params_from_genome(genome, base)
    except ConfigError as exc:
        return Evaluation(COLLAPSED, str(exc))
    if target == "ring":
        return _ring(params, w, config)
    if target == "sheet":
        return _sheet(params, ring, v, w, config)
    raise ConfigError(f"fitness target must be 'ring' or 'sheet', got {target!r}")
