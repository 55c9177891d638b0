"""Network parameters of the attractor dynamics (paper section III-A, III-D).

The paper tunes four parameters per network with its genetic algorithm (Algorithm 1):

========  =====================  ========  ==============================================
symbol    field                  type      meaning
========  =====================  ========  ==============================================
A         ``activation_radius``  int       radius (neurons) of the initial Gaussian bump
                                           (eq. 1-2); also its standard deviation
E         ``excitation_radius``  int       radius (neurons) of the Gaussian excitation
                                           kernel (eq. 6); also its standard deviation
gamma     ``gamma``              float     motion confidence: weight of the copied-and-
                                           shifted activity C_f (eq. 5)
phi       ``phi``                float     global inhibition factor (eq. 7)
--        ``iterations``         int       network iterations per time step; the step's
                                           shift is split evenly across them
========  =====================  ========  ==============================================

The kernels follow the authors' reference implementation: a Gaussian of standard deviation
equal to its radius, with peak 1, truncated to ``[-radius, radius]`` on each axis.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from mcan.errors import ConfigError

__all__ = ["PARAM_LIMITS", "NetworkParams"]

#: Hard validity limits of each field (inclusive); the GA's search ranges are narrower and
#: come from the config (the paper's: A, E in [1, 10], gamma in [0, 1], phi in [1e-5, 5e-3]).
PARAM_LIMITS: dict[str, tuple[float, float]] = {
    "activation_radius": (1, 50),
    "excitation_radius": (1, 50),
    "gamma": (0.0, 100.0),
    "phi": (0.0, 0.5),
    "iterations": (1, 50),
}
_INTS = ("activation_radius", "excitation_radius", "iterations")


@dataclass(frozen=True)
class NetworkParams:
    """Parameters of one attractor network (ring or sheet), validated on construction.

    Raises
    ------
    ConfigError
        If a field is of the wrong type, not finite, or outside :data:`PARAM_LIMITS`.
    """

    activation_radius: int = 4
    excitation_radius: int = 2
    gamma: float = 0.5
    phi: float = 1e-3
    iterations: int = 2

    def __post_init__(self) -> None:
        for name, (lo, hi) in PARAM_LIMITS.items():
            val = getattr(self, name)
            if name in _INTS:
                if isinstance(val, bool) or not isinstance(val, int | float) or float(val) != int(val):
                    raise ConfigError(f"network parameter {name} must be an integer, got {val!r}")
                object.__setattr__(self, name, int(val))
            else:
                if isinstance(val, bool) or not isinstance(val, int | float):
                    raise ConfigError(f"network parameter {name} must be a number, got {val!r}")
                object.__setattr__(self, name, float(val))
            val = getattr(self, name)
            if not math.isfinite(val) or not lo <= val <= hi:
                raise ConfigError(f"network parameter {name} = {val!r} is outside its valid range [{lo}, {hi}]")

    # short aliases matching the paper's symbols
    @property
    def A(self) -> int:
        """Activation radius A (neurons)."""
        return self.activation_radius

    @property
    def E(self) -> int:
        """Excitation radius E (neurons)."""
        return self.excitation_radius

    def to_dict(self) -> dict[str, Any]:
        """The parameters as a plain dict (for configs and logs)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NetworkParams:
        """Build from a mapping; unknown keys are an error naming the key."""
        unknown = set(d) - set(PARAM_LIMITS)
        if unknown:
            raise ConfigError(f"unknown network parameter(s) {sorted(unknown)}; valid: {sorted(PARAM_LIMITS)}")
        return cls(**d)
