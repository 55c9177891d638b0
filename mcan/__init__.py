"""MCAN: trajectory tracking with Multiscale Continuous Attractor Networks.

Pure-numpy implementation of Joseph, Fischer and Milford, "Trajectory Tracking via Multiscale
Continuous Attractor Networks", IROS 2023: 2D attractor sheets and a 1D head-direction ring
(section III-A, III-C), the multiscale tracker (section III-B) and the metrics used to score it.
File formats live in :mod:`mcan.io`; nothing else in the package touches the disk.
"""

from __future__ import annotations

import logging

from mcan.drive import Drive, integrate, wrap_angle
from mcan.errors import ConfigError, DataFormatError, MCANError, NetworkCollapseError, TrajectoryError

logging.getLogger(__name__).addHandler(logging.NullHandler())

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DataFormatError",
    "Drive",
    "MCANError",
    "NetworkCollapseError",
    "TrajectoryError",
    "integrate",
    "wrap_angle",
]
