"""City Scale Navigation (CSN) simulator: drives on real OpenStreetMap street networks.

Street network (:mod:`pipeline.csn.network`) -> random chained routes
(:mod:`pipeline.csn.routes`) -> kinematic bicycle car (:mod:`mcan.vehicle`) -> drive tables
(:mod:`pipeline.csn.generate`), optional odometry noise (:mod:`pipeline.csn.noise`) and a map
figure (:mod:`pipeline.csn.plot`). Command line: ``python -m pipeline.csn --help``.
"""

from __future__ import annotations

from mcan.vehicle import BicycleParams
from pipeline.csn.errors import MapError, OfflineError, RouteError
from pipeline.csn.generate import (
    count_turns,
    generate_drive,
    generate_drives,
    summarize_drive,
    write_city_drives,
)
from pipeline.csn.network import CITY_PRESETS, StreetNetwork, load_street_network, save_graphml
from pipeline.csn.noise import OdometryNoise, apply_noise
from pipeline.csn.routes import Route, plan_route

__all__ = [
    "CITY_PRESETS",
    "BicycleParams",
    "MapError",
    "OdometryNoise",
    "OfflineError",
    "Route",
    "RouteError",
    "StreetNetwork",
    "apply_noise",
    "count_turns",
    "generate_drive",
    "generate_drives",
    "load_street_network",
    "plan_route",
    "save_graphml",
    "summarize_drive",
    "write_city_drives",
]
