"""Stage ``generate``: the drives of a run, as drive tables under ``data/<dataset>/``.

Sources (``data.sources``):

* ``city`` — the City Scale Navigation simulator on the ``city`` street network;
* ``kitti`` — ``<data.kitti_root>/poses/XX.txt`` for ``data.kitti_sequences``;
* ``paper`` — ``<data.paper_drives_root>/<City>/*.npz`` under the Table I protocol, the first
  ``data.paper_paths[City]`` paths by index;
* ``rosbag`` — recorded odometry in the ROS 2 bag ``data.bag`` (:mod:`pipeline.sources.rosbag`);
* ``csv`` — recorded odometry in the CSV table ``data.file`` (:mod:`pipeline.sources.csv_table`).

Recorded drives keep their real stamps: the drive table's ``t`` is seconds since the first
sample, ``stamp_ns`` the stamps themselves (and ``log_time_ns`` the bag's record times).

A sequence or city whose files are absent is reported as skipped, not an error. The stage
writes ``data/index.csv`` (one row per drive: dataset, drive, file, steps, distance_m,
source) and ``data/skipped.csv``.

City drives are simulated (a car driven at 20 Hz along routes planned on the street graph):
each is one task of :func:`city_drive`, which makes the drive and writes its file, fanned out
over the ``compute`` backend (:mod:`pipeline.compute`) as the track stage's drives are. Drive
``i`` depends on ``seed`` and ``i`` only (its own random streams, :mod:`pipeline.csn.generate`)
and is written to ``drives/<i>.parquet`` whole or not at all; the street network reaches every
worker once (:func:`pipeline.compute.shared`). The files are the same bytes whatever the backend
and the worker count; after a stop or an error, the drives finished before it are whole files
and there is no summary or index.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from mcan.drive import Drive
from mcan.errors import MCANError
from mcan.io import load_kitti_drive, load_paper_drive, paper_city_files, write_drive
from mcan.io.paper import path_index
from mcan.vehicle import BicycleParams
from pipeline import log
from pipeline.compute import Shared, map_tasks, shared
from pipeline.config.schema import Config
from pipeline.errors import StageError
from pipeline.records.files import write_csv_atomic
from pipeline.records.layout import INDEX, safe_name
from pipeline.stages.progress import progress

if TYPE_CHECKING:
    from pipeline.csn import OdometryNoise, StreetNetwork

__all__ = ["CityContext", "city_drive", "generate"]


@dataclass(frozen=True)
class CityContext:
    """What every city-drive task shares (small: the network travels as a :class:`Shared` handle).

    Attributes
    ----------
    net:
        The street network.
    out_dir:
        Absolute folder of the city's drives (``data/<city>``).
    plot:
        Return each drive to the run's process too, for the map figure.
    length_m:
        Target length of each drive (m).
    dt:
        Output step (s).
    seed:
        The run's seed; drive ``i`` draws from ``default_rng([seed, i, 0])`` and ``[seed, i, 1]``.
    vehicle:
        Car and controller parameters.
    noise:
        Odometry noise, ``None`` for clean odometry.
    """

    net: Shared[StreetNetwork]
    out_dir: Path
    plot: bool
    length_m: float
    dt: float
    seed: int
    vehicle: BicycleParams
    noise: OdometryNoise | None


def city_drive(ctx: CityContext, index: int) -> dict[str, Any]:
    """Make city drive number ``index`` and write its file (a task: runs in a worker, prints nothing).

    Returns its ``summary.csv`` row (``summary``), its index entry (``drive``, ``steps``,
    ``distance_m``) and, with ``ctx.plot``, the drive itself (``track``; else ``None``).
    """
    from pipeline.csn.generate import generate_drive, write_drive_file

    drive, extra = generate_drive(ctx.net.get(), index=index, length_m=ctx.length_m, dt=ctx.dt, seed=ctx.seed,
                                  vehicle=ctx.vehicle, noise=ctx.noise)
    summary = write_drive_file(ctx.out_dir, index, drive, extra)
    return {"summary": summary, "drive": drive.name, "steps": drive.n_steps, "distance_m": drive.distance,
            "track": drive if ctx.plot else None}


def _task_error(exc: MCANError) -> MCANError:
    """The task's own error: Ray hands it back wrapped, its message followed by the remote traceback."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, MCANError) else exc


def _city_drives(cfg: Config, run_dir: Path) -> list[dict[str, Any]]:
    from pipeline.csn import OdometryNoise, load_street_network
    from pipeline.csn.generate import finish_drives_folder

    c = cfg.city
    net = load_street_network(
        c.source, center=tuple(c.center) if c.center else None, radius_m=c.radius_m,
        cache_dir=Path(c.cache_dir) if c.cache_dir else None, allow_download=c.allow_download,
    )
    noise = OdometryNoise(**vars(cfg.data.noise))
    n = cfg.data.n_drives
    out = (run_dir / "data" / c.name).resolve()
    with shared(cfg.compute, net, n) as net_ref, progress(cfg, n, f"generate {c.name}") as bar:
        ctx = CityContext(net=net_ref, out_dir=out, plot=cfg.data.plot_map, length_m=cfg.data.length_km * 1000.0,
                          dt=cfg.data.dt, seed=cfg.seed, vehicle=BicycleParams(**vars(cfg.data.vehicle)),
                          noise=None if noise.is_zero else noise)
        try:
            made = map_tasks(cfg.compute, city_drive, ctx, list(range(n)), on_done=bar.advance)
        except MCANError as exc:
            raise _task_error(exc) from None
    finish_drives_folder(net, out, [m["summary"] for m in made],
                         [m["track"] for m in made] if cfg.data.plot_map else None)
    files = sorted((out / "drives").glob("*.parquet"))
    if len(files) != len(made):
        raise StageError(f"generate: expected {len(made)} drive files in {out / 'drives'}, found {len(files)}")
    return [{"dataset": c.name, "file": run_dir / "data" / c.name / m["summary"]["file"], "source": "city",
             "drive": m["drive"], "steps": m["steps"], "distance_m": m["distance_m"]} for m in made]


def _save(drive: Drive, dataset: str, run_dir: Path, source: str) -> dict[str, Any]:
    path = write_drive(drive, run_dir / "data" / dataset / "drives" / f"{safe_name(drive.name)}.parquet")
    return {"dataset": dataset, "file": path, "source": source}


def _recorded(cfg: Config, run_dir: Path, source: str) -> dict[str, Any]:
    """The drive of a ROS 2 bag or a CSV table, read whole and checked before it is written."""
    if source == "rosbag":
        from pipeline.sources.rosbag import read_rosbag_drive

        sd = read_rosbag_drive(cfg.data)
    else:
        from pipeline.sources.csv_table import read_csv_drive

        sd = read_csv_drive(cfg.data)
    d = sd.drive
    log.info("%s: %d steps over %.1f s (mean step %.4f s), %.1f m, %s", d.name, d.n_steps, sd.t[-1], d.dt,
             d.distance, "with ground truth" if d.meta.get("ground_truth") else "no ground truth")
    path = write_drive(d, run_dir / "data" / source / "drives" / f"{safe_name(d.name)}.parquet", extra=sd.extra, t=sd.t)
    return {"dataset": source, "file": path, "source": source}


def generate(cfg: Config, run_dir: Path) -> dict[str, Any]:
    """Produce the run's drives; returns ``{"drives": DataFrame, "skipped": DataFrame}``."""
    entries: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    for source in cfg.data.sources:
        if source == "city":
            entries += _city_drives(cfg, run_dir)
        elif source == "kitti":
            root = Path(cfg.data.kitti_root).resolve()
            for seq in cfg.data.kitti_sequences:
                f = root / "poses" / f"{seq:02d}.txt"
                if not f.is_file():
                    skipped.append({"dataset": "kitti", "item": f"{seq:02d}", "reason": f"{f} not found"})
                    continue
                entries.append(_save(load_kitti_drive(f), "kitti", run_dir, "kitti"))
        elif source == "paper":
            root = Path(cfg.data.paper_drives_root).resolve()
            for city, n_paths in cfg.data.paper_paths.items():
                files = [f for f in paper_city_files(root, city) if path_index(f) < n_paths]
                if not files:
                    skipped.append({"dataset": city, "item": "*", "reason": f"no .npz files in {root / city}"})
                    continue
                if len(files) < n_paths:
                    log.warning("%s: %d of the paper's %d paths found in %s", city, len(files), n_paths, root / city)
                k = cfg.data.paper_seed_multipliers.get(city)
                for f in files:
                    d = load_paper_drive(f, seed_multiplier=k, max_steps=cfg.data.paper_max_steps,
                                         speed_range=(0.0, cfg.data.paper_speed_max))
                    entries.append(_save(d, city, run_dir, "paper"))
        elif source in ("rosbag", "csv"):
            entries.append(_recorded(cfg, run_dir, source))
        else:
            raise StageError(f"data.sources: unknown source {source!r}; use city, kitti, paper, rosbag or csv")
    for s in skipped:
        log.warning("skipped %s %s: %s", s["dataset"], s["item"], s["reason"])
    if not entries:
        raise StageError(
            "generate: no drive was produced (every source was skipped: "
            + "; ".join(s["reason"] for s in skipped) + ")"
        )
    from mcan.io import read_drive

    rows = []
    for e in entries:
        if "drive" not in e:  # what the city tasks report of the drive they wrote, the others read back
            d = read_drive(e["file"])
            e.update(drive=d.name, steps=d.n_steps, distance_m=d.distance)
        rows.append({"dataset": e["dataset"], "drive": e["drive"], "file": str(Path(e["file"]).relative_to(run_dir)),
                     "steps": e["steps"], "distance_m": e["distance_m"], "source": e["source"]})
    index = pd.DataFrame(rows)
    write_csv_atomic(index, run_dir / INDEX)
    skipped_df = pd.DataFrame(skipped, columns=["dataset", "item", "reason"])
    write_csv_atomic(skipped_df, run_dir / "data" / "skipped.csv")
    log.info("generate: %d drives (%s), %s in all", len(index),
             ", ".join(f"{k}: {v}" for k, v in index.groupby("dataset").size().items()),
             distance_text(float(index.distance_m.sum())))
    return {"drives": index, "skipped": skipped_df}


def distance_text(metres: float) -> str:
    """A distance for people: ``850 m`` below a kilometre, ``12.3 km`` from there."""
    return f"{metres:.0f} m" if metres < 999.5 else f"{metres / 1000:.1f} km"
