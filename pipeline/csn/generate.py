"""Generate City Scale Navigation drives and write them to a folder.

One drive = a chained random route (:func:`pipeline.csn.routes.plan_route`) driven by the
kinematic bicycle car (:func:`mcan.vehicle.drive_route`), sampled every ``dt`` seconds. The
recorded odometry is the chord construction of :func:`mcan.vehicle.chord_odometry`, so the
canonical integrator :func:`mcan.drive.integrate` reproduces the true positions (to ~1e-9 m).

Randomness: drive ``i`` of a call with ``seed`` plans its route with
``numpy.random.default_rng([seed, i, 0])`` and draws its odometry noise from
``default_rng([seed, i, 1])``, so a drive does not depend on how many drives are generated
with it, and the same seed gives the same drives bit for bit.

Output folder of :func:`write_city_drives`::

    drives/000.parquet ...   one drive table each (mcan.io.table layout)
    summary.csv              one row per drive (see :func:`summarize_drive`)
    map.png                  the city map with the drives (optional)

All drives are generated in memory first; files are then written one by one, each via a
temporary file and a rename, so an error never leaves a half-written or corrupted file and
earlier outputs stay intact. The pipeline's ``generate`` stage (:mod:`pipeline.stages.generate`) instead has
the ``compute`` backend's workers make and write each drive (:func:`generate_drive`,
:func:`write_drive_file`), then writes the summary and the map (:func:`finish_drives_folder`);
as each drive depends on ``seed`` and its index only, the files are the same bytes whatever ran
them.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mcan.drive import Drive
from mcan.errors import ConfigError, TrajectoryError
from mcan.io.table import write_drive
from mcan.vehicle import BicycleParams, chord_odometry, drive_route
from pipeline.csn.errors import RouteError
from pipeline.csn.network import StreetNetwork
from pipeline.csn.noise import OdometryNoise, apply_noise
from pipeline.csn.routes import plan_route, trim_route
from pipeline.records.files import write_text_atomic

log = logging.getLogger(__name__)

__all__ = [
    "SUMMARY_COLUMNS",
    "count_turns",
    "finish_drives_folder",
    "generate_drive",
    "generate_drives",
    "summarize_drive",
    "write_city_drives",
    "write_drive_file",
    "write_drives_folder",
]

#: Extra route length planned beyond the target, to absorb the vehicle cutting corners.
ROUTE_MARGIN = 0.005
ROUTE_MARGIN_M = 20.0

SUMMARY_COLUMNS = (
    "drive",
    "file",
    "city",
    "seed",
    "steps",
    "dt_s",
    "length_m",
    "duration_s",
    "mean_speed_mps",
    "max_speed_mps",
    "turns",
    "max_cross_track_m",
    "legs",
)


def _check_inputs(n: int, length_m: float, dt: float) -> None:
    if not (isinstance(n, int | np.integer) and n >= 1):
        raise ConfigError(f"number of drives must be a positive integer, got {n!r}")
    if not (isinstance(length_m, int | float) and math.isfinite(length_m) and length_m > 0):
        raise ConfigError(f"drive length must be a positive number of metres, got {length_m!r}")
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be a positive number of seconds, got {dt!r}")


def generate_drive(
    net: StreetNetwork,
    *,
    index: int,
    length_m: float,
    dt: float = 1.0,
    seed: int = 0,
    vehicle: BicycleParams | None = None,
    noise: OdometryNoise | None = None,
) -> tuple[Drive, dict[str, NDArray[np.float64]]]:
    """Generate drive number ``index`` of ``seed`` (see :func:`generate_drives`)."""
    _check_inputs(1, length_m, dt)
    vehicle = vehicle or BicycleParams()
    route_rng = np.random.default_rng([int(seed), int(index), 0])
    full = plan_route(net, length_m * 1.1 + 200.0, route_rng, trim=False)
    # drive the route cut a little beyond the target; cutting corners and stopping shorten the
    # driven track slightly, so extend the cut if the drive falls short
    cut = length_m * (1.0 + ROUTE_MARGIN) + ROUTE_MARGIN_M
    for _ in range(4):
        route = trim_route(full, cut)
        try:
            trace = drive_route(route.xy, route.speed_limit, vehicle, dt, route_rng)
            v, w, heading = chord_odometry(trace.positions)
        except TrajectoryError as exc:
            raise RouteError(f"{net.name} drive {index}: {exc}") from exc
        driven = float(v.sum())
        if driven >= length_m or route.length >= full.length:
            break
        cut += 2.0 * (length_m - driven) + ROUTE_MARGIN_M
    extra: dict[str, NDArray[np.float64]] = {
        "yaw": trace.yaw,
        "speed_mps": trace.speed,
        "steer": trace.steer,
        "speed_limit_mps": trace.speed_limit,
        "cross_track_m": trace.cross_track,
    }
    v_out, w_out = v, w
    if noise is not None and not noise.is_zero:
        v_out, w_out = apply_noise(v, w, noise, np.random.default_rng([int(seed), int(index), 1]))
        extra["v_true"] = v
        extra["w_true"] = w
    meta: dict[str, Any] = {
        "source": "csn",
        "city": net.name,
        "seed": int(seed),
        "index": int(index),
        "dt": float(dt),
        "crs": net.crs,
        "map_source": net.source,
        "target_length_m": float(length_m),
        "route_length_m": float(route.length),
        "legs": int(route.legs),
        "vehicle": asdict(vehicle),
        "noise": noise.to_dict() if noise is not None else None,
        "max_cross_track_m": float(trace.cross_track.max()),
    }
    pos = trace.positions
    drive = Drive(
        v_out,
        w_out,
        pos[:, 0].copy(),
        pos[:, 1].copy(),
        heading,
        dt=float(dt),
        name=f"{net.name}/{index}",
        meta=meta,
    )
    return drive, extra


def generate_drives(
    net: StreetNetwork,
    *,
    n: int,
    length_m: float,
    dt: float = 1.0,
    seed: int = 0,
    vehicle: BicycleParams | None = None,
    noise: OdometryNoise | None = None,
) -> list[tuple[Drive, dict[str, NDArray[np.float64]]]]:
    """Generate ``n`` drives of at least about ``length_m`` metres on ``net``.

    Parameters
    ----------
    net:
        Street network (from :func:`~pipeline.csn.network.load_street_network`).
    n:
        Number of drives.
    length_m:
        Target length of each drive (m). The route is cut ``0.5 % + 20 m`` beyond it (further
        if the car, which cuts corners, falls short) and driven from rest to rest, so the
        driven length is at least the target.
    dt:
        Output step (s); ``v`` is then in m/step, 0-20 m/step at ``dt = 1``.
    seed:
        Master seed (see the module docstring).
    vehicle:
        Car and controller parameters.
    noise:
        Optional odometry noise; the drive's ``v, w`` are then noisy and the clean values are
        in the extra columns ``v_true``, ``w_true``. ``x, y, heading`` are always the truth.

    Returns
    -------
    list of (Drive, dict)
        Each drive with its extra per-pose columns: ``yaw`` (physical yaw, rad), ``speed_mps``,
        ``steer`` (rad), ``speed_limit_mps``, ``cross_track_m`` and, with noise, ``v_true``,
        ``w_true`` (per step).
    """
    _check_inputs(n, length_m, dt)
    return [
        generate_drive(
            net, index=i, length_m=length_m, dt=dt, seed=seed, vehicle=vehicle, noise=noise
        )
        for i in range(int(n))
    ]


def count_turns(drive: Drive, *, window_m: float = 30.0, threshold_deg: float = 45.0) -> int:
    """Number of turns of a drive.

    A turn is a maximal stretch of the drive over which the true heading changes by more than
    ``threshold_deg`` within ``window_m`` metres of travel: for every pose ``i`` the heading
    change to the first pose at least ``window_m`` metres further on is measured, and each run
    of consecutive poses above the threshold counts as one turn. Measuring over distance (not
    time) makes stops irrelevant; 45 deg within 30 m catches every corner taken at an
    intersection and ignores gentle road bends.
    """
    # distance along the true track (not the possibly noisy v); heading is the unwrapped truth
    step = np.hypot(np.diff(drive.x), np.diff(drive.y))
    dist = np.concatenate(([0.0], np.cumsum(step)))
    j = np.searchsorted(dist, dist + window_m, side="left")
    valid = j < dist.size
    if not valid.any():
        return 0
    i = np.flatnonzero(valid)
    change = np.abs(drive.heading[j[valid]] - drive.heading[i])
    above = np.zeros(dist.size, dtype=bool)
    above[i] = change > math.radians(threshold_deg)
    starts = above & ~np.concatenate(([False], above[:-1]))
    return int(starts.sum())


def summarize_drive(
    drive: Drive, extra: dict[str, NDArray[np.float64]] | None = None
) -> dict[str, Any]:
    """Summary statistics of one drive (one row of ``summary.csv``).

    Keys: ``drive`` (name), ``city``, ``seed``, ``steps``, ``dt_s``, ``length_m`` (true track
    length), ``duration_s`` (steps x dt), ``mean_speed_mps`` (length / duration),
    ``max_speed_mps`` (largest true per-step speed / dt), ``turns`` (:func:`count_turns`),
    ``max_cross_track_m`` (largest distance from the planned route, if known) and ``legs``.
    """
    step = np.hypot(np.diff(drive.x), np.diff(drive.y))
    length = float(step.sum())
    duration = drive.n_steps * drive.dt
    cte = float("nan")
    if extra and "cross_track_m" in extra:
        cte = float(np.max(extra["cross_track_m"]))
    elif "max_cross_track_m" in drive.meta:
        cte = float(drive.meta["max_cross_track_m"])
    return {
        "drive": drive.name,
        "city": drive.meta.get("city", ""),
        "seed": drive.meta.get("seed", ""),
        "steps": drive.n_steps,
        "dt_s": drive.dt,
        "length_m": round(length, 3),
        "duration_s": round(duration, 6),
        "mean_speed_mps": round(length / duration, 4),
        "max_speed_mps": round(float(step.max()) / drive.dt, 4),
        "turns": count_turns(drive),
        "max_cross_track_m": round(cte, 4),
        "legs": drive.meta.get("legs", ""),
    }


def write_city_drives(
    net: StreetNetwork,
    out_dir: str | os.PathLike[str],
    *,
    n: int,
    length_m: float,
    dt: float = 1.0,
    seed: int = 0,
    vehicle: BicycleParams | None = None,
    noise: OdometryNoise | None = None,
    plot: bool = True,
) -> list[dict[str, Any]]:
    """Generate ``n`` drives and write them, their summary and a map into ``out_dir``.

    Parameters are those of :func:`generate_drives`; ``plot`` also writes ``map.png``.

    Returns
    -------
    list of dict
        The summary rows (also written to ``summary.csv``).
    """
    drives = generate_drives(
        net, n=n, length_m=length_m, dt=dt, seed=seed, vehicle=vehicle, noise=noise
    )
    return write_drives_folder(net, out_dir, drives, plot=plot)


def write_drives_folder(
    net: StreetNetwork,
    out_dir: str | os.PathLike[str],
    drives: list[tuple[Drive, dict[str, NDArray[np.float64]]]],
    *,
    plot: bool = True,
) -> list[dict[str, Any]]:
    """Write drives made by :func:`generate_drive` (drive ``i`` at position ``i``) into ``out_dir``.

    The folder layout is the module docstring's: ``drives/<i>.parquet`` (:func:`write_drive_file`),
    ``summary.csv`` and, with ``plot``, ``map.png`` (:func:`finish_drives_folder`).

    Returns
    -------
    list of dict
        The summary rows (also written to ``summary.csv``).
    """
    rows = [write_drive_file(out_dir, i, drive, extra) for i, (drive, extra) in enumerate(drives)]
    finish_drives_folder(net, out_dir, rows, [d for d, _ in drives] if plot else None)
    return rows


def write_drive_file(
    out_dir: str | os.PathLike[str], index: int, drive: Drive, extra: dict[str, NDArray[np.float64]]
) -> dict[str, Any]:
    """Write drive number ``index`` as ``drives/<index>.parquet`` in ``out_dir``; returns its summary row.

    The file appears whole or not at all (a temporary file and a rename); an interrupt while it
    is written removes the temporary file.
    """
    rel = Path("drives") / f"{index:03d}.parquet"
    path = Path(out_dir) / rel
    try:
        write_drive(drive, path, extra)
    except BaseException:
        for partial in path.parent.glob(f"{path.name}.tmp*"):
            partial.unlink(missing_ok=True)
        raise
    row = summarize_drive(drive, extra)
    row["file"] = rel.as_posix()
    return {key: row[key] for key in SUMMARY_COLUMNS}


def finish_drives_folder(
    net: StreetNetwork, out_dir: str | os.PathLike[str], rows: list[dict[str, Any]],
    drives: list[Drive] | None = None,
) -> None:
    """Write ``summary.csv`` (``rows`` in drive order) and, given the ``drives``, ``map.png``."""
    out = Path(out_dir)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(out / "summary.csv", buf.getvalue())
    if drives is not None:
        from pipeline.csn.plot import plot_city_map

        plot_city_map(net, drives, out / "map.png")
    log.info("wrote %d %s drives to %s", len(rows), net.name, out)
