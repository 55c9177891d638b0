"""Stage ``track``: run every tracker of the ``model`` group over every drive of the run.

Reads ``data/index.csv`` and the drive tables it lists (this run's, or those of
``input=<run folder>``) and the network parameters (the ``network`` group, or
``tune/tuned_network.yaml`` when this run tuned them).

Writes ``estimates/<model>/<dataset>/<drive>.parquet`` (per pose: ``step``, ``x``, ``y``,
``heading``, ``scale_index`` (-1 for the start pose) and the wraparound buffers
``wrap_x_k``/``wrap_y_k`` per sheet), ``estimates/index.csv`` (status per model and drive; the
``drive_file`` and ``estimates`` paths are relative to the run folder, so a moved run folder can
be scored again), ``params/network.yaml`` (the parameters used) and, unless ``logs.level=off``,
the run logs ``logs/<model>/<drive>/run.mcap`` and ``run.rrd``. A network collapse on one drive
is recorded (status ``collapsed``, with the step) and the stage goes on.

Each (model, drive) pair is one task of :func:`track_drive`, fanned out over the ``compute``
backend (:mod:`pipeline.compute`); the index lists the tasks in the same order whatever the
backend and the worker count, and each task's outputs depend on its inputs only.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from omegaconf import OmegaConf

from mcan.authors import AuthorsTracker, ReferenceChanges, make_tracker
from mcan.drive import Drive
from mcan.errors import NetworkCollapseError
from mcan.io import read_drive
from mcan.tracker import Tracker, TrackerConfig, TrackResult
from pipeline import log
from pipeline.compute import map_tasks
from pipeline.config.networks import network_text, tracker_configs
from pipeline.config.schema import Config, NetworkConf
from pipeline.records.files import write_csv_atomic, write_text_atomic
from pipeline.records.layout import PARAMS, TRACK_INDEX, read_index, safe_name
from pipeline.stages.progress import progress

__all__ = ["DriveTask", "TrackContext", "estimates_frame", "track", "track_drive"]


@dataclass(frozen=True)
class TrackContext:
    """What every task of a track stage shares (shipped once per worker).

    Attributes
    ----------
    cfg:
        The run's config.
    run_dir:
        Absolute run folder the outputs go to.
    data_root:
        Absolute folder the drive index's ``file`` paths start from.
    trackers:
        Tracker architecture per model name.
    log_settings:
        ``pipeline.logs.LogSettings`` when run logs are written, else ``None``.
    run_meta:
        Facts about the run stored in the log files (resolved config, seed).
    """

    cfg: Config
    run_dir: Path
    data_root: Path
    trackers: dict[str, TrackerConfig]
    log_settings: Any
    run_meta: dict[str, Any]


@dataclass(frozen=True)
class DriveTask:
    """One task: one drive tracked by one model.

    Attributes
    ----------
    model:
        Model name (key of ``ctx.trackers``).
    dataset:
        Data set of the drive.
    file:
        Drive file, relative to ``ctx.data_root`` (as in ``data/index.csv``).
    log:
        Write the run logs of this drive.
    """

    model: str
    dataset: str
    file: str
    log: bool


def estimates_frame(res: TrackResult) -> pd.DataFrame:
    """A tracking result as a table, one row per pose."""
    n = res.x.size
    cols: dict[str, Any] = {
        "step": np.arange(n), "x": res.x, "y": res.y, "heading": res.heading,
        "scale_index": np.concatenate(([-1], res.scale_index.astype(np.int16))),
    }
    for k in range(res.wraps.shape[1]):
        for a, axis in enumerate("xy"):
            cols[f"wrap_{axis}_{k}"] = np.concatenate(([0], res.wraps[:, k, a]))
    return pd.DataFrame(cols)


# ------------------------------------------------------------------------------------------
# the per-drive worker
# ------------------------------------------------------------------------------------------
_TRACKERS: dict[tuple[Any, ...], Tracker | AuthorsTracker] = {}  # per worker process: set-up done once per model


def _tracker(ctx: TrackContext, model: str) -> Tracker | AuthorsTracker:
    """The tracker of ``model`` (built once per process, architecture and dynamics, then reset per drive)."""
    changes = ReferenceChanges(**asdict(ctx.cfg.model.reference))
    key = (model, ctx.trackers[model], ctx.cfg.model.dynamics, changes)
    if key not in _TRACKERS:
        if len(_TRACKERS) >= 8:
            _TRACKERS.clear()
        _TRACKERS[key] = make_tracker(ctx.trackers[model], ctx.cfg.model.dynamics, changes)
    return _TRACKERS[key]


def _load_drive(ctx: TrackContext, task: DriveTask) -> Drive:
    drive = read_drive(ctx.data_root / task.file)
    return drive.head(ctx.cfg.data.max_steps) if ctx.cfg.data.max_steps else drive


def _run(ctx: TrackContext, task: DriveTask, tracker: Tracker, drive: Drive) -> TrackResult:
    """Track one drive from its start pose, with run logs when the task asks for them."""
    tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    if not task.log:
        return tracker.run(drive.v, drive.w)
    from pipeline.logs import track_with_logs

    tcfg = ctx.trackers[task.model]
    meta = {**ctx.run_meta, "model": task.model,
            "tracker": {"scales": list(tcfg.scales), "size": tcfg.size, "sheet": asdict(tcfg.sheet),
                        "ring": asdict(tcfg.ring)}}
    return track_with_logs(tracker, drive, ctx.run_dir / "logs" / task.model / safe_name(drive.name),
                           ctx.log_settings, run_meta=meta)


def _write_estimates(ctx: TrackContext, task: DriveTask, drive: Drive, res: TrackResult) -> str:
    """Write the estimates file atomically; returns its path relative to the run folder."""
    out_path = ctx.run_dir / "estimates" / task.model / task.dataset / f"{safe_name(drive.name)}.parquet"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f"{out_path.name}.tmp{os.getpid()}")
    estimates_frame(res).to_parquet(tmp, index=False)
    tmp.replace(out_path)
    return out_path.relative_to(ctx.run_dir).as_posix()


def track_drive(ctx: TrackContext, task: DriveTask) -> dict[str, Any]:
    """Track one drive with one model: estimates file, run logs (if asked), and its index row.

    Runs in a worker process (or in the stage's own process with one worker); it prints nothing
    and draws no progress bar. A network collapse is returned as status ``collapsed`` with the
    failed step and a ``message`` the stage logs.
    """
    drive = _load_drive(ctx, task)
    tracker = _tracker(ctx, task.model)
    status, step, message, out = "ok", None, "", ""
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        res = _run(ctx, task, tracker, drive)
    except NetworkCollapseError as exc:
        status, step, message = "collapsed", exc.step, f"{task.model} on {drive.name}: {exc}"
    else:
        out = _write_estimates(ctx, task, drive, res)
        if ctx.cfg.logs.ros2_odometry:
            from pipeline.logs.ros2_out import write_estimate_odometry

            write_estimate_odometry(ctx.data_root / task.file, drive, res.x, res.y, res.heading,
                                    ctx.run_dir / "ros2" / task.model / safe_name(drive.name),
                                    model=task.model)
    sec, cpu = time.perf_counter() - t0, time.process_time() - c0
    drive_file = Path(os.path.relpath(ctx.data_root / task.file, ctx.run_dir)).as_posix()
    return {"model": task.model, "dataset": task.dataset, "drive": drive.name, "drive_file": drive_file,
            "estimates": out, "status": status, "failed_step": step, "steps": drive.n_steps, "seconds": sec,
            "cpu_s": cpu, "steps_per_s": drive.n_steps / sec if sec > 0 else None, "message": message}


# ------------------------------------------------------------------------------------------
# the stage
# ------------------------------------------------------------------------------------------
def _context(cfg: Config, run_dir: Path, data_root: Path, net: NetworkConf) -> TrackContext:
    settings = None
    if cfg.logs.level != "off" and (cfg.logs.mcap or cfg.logs.rerun):
        from pipeline.logs import LogSettings

        settings = LogSettings.from_config(cfg.logs)
    resolved = OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)
    return TrackContext(cfg=cfg, run_dir=run_dir.resolve(), data_root=data_root.resolve(),
                        trackers=tracker_configs(cfg, net), log_settings=settings,
                        run_meta={"config": resolved, "seed": cfg.seed})


def _tasks(ctx: TrackContext, index: pd.DataFrame) -> list[DriveTask]:
    """One task per model and drive, model by model in index order; the first ``logs.max_drives``
    drives of each data set are logged."""
    limit = ctx.cfg.logs.max_drives
    tasks = []
    for model in ctx.trackers:
        seen: dict[str, int] = {}
        for rec in index.itertuples():
            n = seen.get(rec.dataset, 0)
            seen[rec.dataset] = n + 1
            do_log = ctx.log_settings is not None and (limit is None or n < limit)
            tasks.append(DriveTask(model=model, dataset=rec.dataset, file=str(rec.file), log=do_log))
    return tasks


def track(cfg: Config, run_dir: Path, *, network: NetworkConf | None = None) -> dict[str, Any]:
    """Track every drive; returns ``{"index": DataFrame, "network": NetworkConf}``."""
    net = network or cfg.network
    index, data_root = read_index(cfg, run_dir)
    write_text_atomic(run_dir / PARAMS, network_text(net, f"network parameters used by this run (from {net.source})"))
    ctx = _context(cfg, run_dir, data_root, net)
    tasks = _tasks(ctx, index)
    for rec in index.itertuples():  # every drive inside every tracker's operating envelope, before any work
        drive = _load_drive(ctx, DriveTask(model="", dataset=rec.dataset, file=str(rec.file), log=False))
        for model in ctx.trackers:
            tracker = _tracker(ctx, model)
            if isinstance(tracker, Tracker):
                tracker.check_input(drive.v, drive.w, what=f"drive {drive.name} ({rec.file}), {model} tracker")
    steps = dict(zip(index.file.astype(str), index.steps, strict=True))  # longest drives first to the workers
    with progress(cfg, len(tasks), "track") as bar:
        rows = map_tasks(cfg.compute, track_drive, ctx, tasks, on_done=bar.advance,
                         costs=[steps[t.file] for t in tasks])
    for row in rows:
        message = row.pop("message")
        if message:
            log.warning("%s", message)
    frame = pd.DataFrame(rows)
    write_csv_atomic(frame, run_dir / TRACK_INDEX)
    ok = frame[frame.status == "ok"]
    log.info("track: %d runs (%d ok) on %s, %.0f steps/s per worker on average (tracker set-up and logging "
             "included)", len(frame), len(ok), cfg.compute.backend, ok.steps.sum() / max(ok.seconds.sum(), 1e-9))
    return {"index": frame, "network": net}
