"""Exceptions raised by :mod:`mcan`.

Every error the library raises on bad input derives from :class:`MCANError`, so callers can
catch the whole family; each subclass also derives from the matching builtin.
"""

from __future__ import annotations


class MCANError(Exception):
    """Base class of every error raised by :mod:`mcan`."""


class ConfigError(MCANError, ValueError):
    """A parameter is missing, of the wrong type or outside its valid range."""


class TrajectoryError(MCANError, ValueError):
    """A drive (velocities or poses) is malformed: NaN, infinite, negative speed, bad shape."""


class DataFormatError(MCANError, ValueError):
    """A data file (KITTI poses, paper drive, map) does not have the expected layout."""


class NetworkCollapseError(MCANError, RuntimeError):
    """The activity of an attractor network vanished or became non-finite.

    Attributes
    ----------
    step:
        Index of the time step (0-based) at which the collapse was detected, or ``None`` if
        it happened outside a drive (for instance while settling the initial bump).
    network:
        Name of the network that collapsed (``"ring"`` or ``"sheet[k]"``).
    """

    def __init__(self, message: str, *, step: int | None = None, network: str = "") -> None:
        super().__init__(message)
        self.step = step
        self.network = network
