"""Odometry noise for robustness experiments.

Each recorded step's odometry is corrupted as::

    v_noisy = max(0, (1 + scale_v) * v + bias_v + (sigma_v + sigma_v_rel * v) * n_v)   (m/step)
    w_noisy = (1 + scale_w) * w + bias_w + sigma_w * n_w                               (rad/step)

with ``n_v, n_w`` independent standard normal draws from a seeded numpy Generator. The speed is
clipped at zero because a drive's ``v`` must be non-negative. ``scale_*`` is a relative scale
*error* (0 = none, 0.02 = the odometer reads 2 % long); ``sigma_v_rel`` is white noise relative
to the speed (0.02 = "2 % white speed noise"); ``bias_*`` and ``sigma_*`` are per step, so they
depend on the drive's ``dt``.

The ground truth of a noisy drive is the clean one, so errors per metre divide by the true
distance travelled (:func:`pipeline.stages.studies.true_distance`), not by the sum of the noisy speeds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mcan.errors import ConfigError

__all__ = ["OdometryNoise", "apply_noise"]


@dataclass(frozen=True)
class OdometryNoise:
    """Odometry error model (all zero = clean odometry).

    Attributes
    ----------
    scale_v, scale_w:
        Relative scale errors of speed and turn (dimensionless).
    bias_v:
        Speed bias (m/step).
    sigma_v:
        Standard deviation of white speed noise (m/step).
    sigma_v_rel:
        Standard deviation of white speed noise relative to the speed (dimensionless).
    bias_w:
        Turn bias (rad/step).
    sigma_w:
        Standard deviation of white turn noise (rad/step).
    """

    scale_v: float = 0.0
    bias_v: float = 0.0
    sigma_v: float = 0.0
    sigma_v_rel: float = 0.0
    scale_w: float = 0.0
    bias_w: float = 0.0
    sigma_w: float = 0.0

    def __post_init__(self) -> None:
        for key, val in asdict(self).items():
            if not (isinstance(val, int | float) and math.isfinite(val)):
                raise ConfigError(f"OdometryNoise.{key} must be a finite number, got {val!r}")
        for key in ("sigma_v", "sigma_v_rel", "sigma_w"):
            if getattr(self, key) < 0:
                raise ConfigError(f"OdometryNoise.{key} must be >= 0, got {getattr(self, key)}")
        for key in ("scale_v", "scale_w"):
            if getattr(self, key) <= -1:
                raise ConfigError(f"OdometryNoise.{key} must be > -1, got {getattr(self, key)}")

    @property
    def is_zero(self) -> bool:
        """True when the model leaves odometry unchanged."""
        return all(val == 0 for val in asdict(self).values())

    def to_dict(self) -> dict[str, Any]:
        """The parameters as a plain dict (for drive metadata)."""
        return asdict(self)


def apply_noise(
    v: ArrayLike, w: ArrayLike, noise: OdometryNoise, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Corrupt per-step odometry ``v`` (m/step) and ``w`` (rad/step) with ``noise``.

    Both noise sequences are always drawn (``v`` first, then ``w``), so the same generator
    state gives the same noise whatever the parameters.
    """
    va = np.asarray(v, dtype=np.float64)
    wa = np.asarray(w, dtype=np.float64)
    nv = rng.standard_normal(va.shape)
    nw = rng.standard_normal(wa.shape)
    v_noisy = np.maximum(0.0, (1.0 + noise.scale_v) * va + noise.bias_v + (noise.sigma_v + noise.sigma_v_rel * va) * nv)
    w_noisy = (1.0 + noise.scale_w) * wa + noise.bias_w + noise.sigma_w * nw
    return v_noisy, w_noisy

