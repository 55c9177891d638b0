"""Errors raised by the City Scale Navigation simulator.

All derive from :class:`mcan.errors.MCANError`, so a caller can catch the whole family.
"""

from __future__ import annotations

from mcan.errors import DataFormatError, MCANError

__all__ = ["MapError", "OfflineError", "RouteError"]


class MapError(DataFormatError):
    """A street-network source is missing, unreadable, empty or has no drivable roads."""


class RouteError(MCANError, RuntimeError):
    """No route can be planned (no path between an origin and a destination, graph too small)."""


class OfflineError(MCANError, ConnectionError):
    """A map must be downloaded but the map server cannot be reached (and nothing is cached)."""
