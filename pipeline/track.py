"""Stage ``track``: run every tracker of the ``model`` group over every drive of the run.

Writes ``estimates/<model>/<dataset>/<drive>.parquet`` (per pose: ``step``, ``x``, ``y``,
``heading``, ``scale_index`` (-1 for the start pose) and the wraparound buffers
``wrap_x_k``/``wrap_y_k`` per sheet), ``estimates/index.csv`` (status per model and drive),
``params/network.yaml`` (the parameters used) and, unless ``logs.level=off``, the run logs
``logs/<model>/<drive>/run.mcap`` and ``run.rrd``. A network collapse on one drive is
recorded (status ``collapsed``, with the step) and the stage goes on.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from omegaconf import OmegaConf

from mcan.errors import NetworkCollapseError
from mcan.io import read_drive
from mcan.tracker import Tracker, TrackResult
from pipeline.common import (
    PARAMS,
    TRACK_INDEX,
    log,
    network_text,
    progress,
    read_index,
    safe_name,
    tracker_configs,
    write_csv_atomic,
    write_text_atomic,
)
from pipeline.schema import Config, NetworkConf

__all__ = ["estimates_frame", "track"]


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


def track(cfg: Config, run_dir: Path, *, network: NetworkConf | None = None) -> dict[str, Any]:
    """Track every drive; returns ``{"index": DataFrame, "network": NetworkConf}``."""
    net = network or cfg.network
    index, data_root = read_index(cfg, run_dir)
    write_text_atomic(run_dir / PARAMS, network_text(net, f"network parameters used by this run (from {net.source})"))
    configs = tracker_configs(cfg, net)
    settings = None
    if cfg.logs.level != "off" and (cfg.logs.mcap or cfg.logs.rerun):
        from pipeline.logs import LogSettings

        settings = LogSettings(level=cfg.logs.level, snapshot_every=cfg.logs.snapshot_every, mcap=cfg.logs.mcap,
                               rerun=cfg.logs.rerun, compression=cfg.logs.compression)
    resolved = OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)
    rows = []
    with progress(cfg, len(configs) * len(index), "track") as bar:
        for model, tcfg in configs.items():
            tracker = Tracker(tcfg)
            logged: dict[str, int] = {}
            for rec in index.itertuples():
                drive = read_drive(data_root / rec.file)
                if cfg.data.max_steps:
                    drive = drive.head(cfg.data.max_steps)
                tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
                n_logged = logged.get(rec.dataset, 0)
                do_log = settings is not None and (cfg.logs.max_drives is None or n_logged < cfg.logs.max_drives)
                status, step, t0 = "ok", None, time.perf_counter()
                try:
                    if do_log:
                        from pipeline.logs import track_with_logs

                        res = track_with_logs(
                            tracker, drive, run_dir / "logs" / model / safe_name(drive.name), settings,
                            run_meta={"config": resolved, "seed": cfg.seed, "model": model,
                                      "tracker": {"scales": list(tcfg.scales), "size": tcfg.size,
                                                  "sheet": asdict(tcfg.sheet), "ring": asdict(tcfg.ring)}},
                        )
                        logged[rec.dataset] = n_logged + 1
                    else:
                        res = tracker.run(drive.v, drive.w)
                except NetworkCollapseError as exc:
                    status, step = "collapsed", exc.step
                    log.warning("%s on %s: %s", model, drive.name, exc)
                    res = None
                sec = time.perf_counter() - t0
                out = ""
                if res is not None:
                    out_path = run_dir / "estimates" / model / rec.dataset / f"{safe_name(drive.name)}.parquet"
                    out_path.parent.mkdir(parents=True, exist_ok=True)
                    tmp = out_path.with_name(out_path.name + ".tmp")
                    estimates_frame(res).to_parquet(tmp, index=False)
                    tmp.replace(out_path)
                    out = str(out_path.relative_to(run_dir))
                rows.append({"model": model, "dataset": rec.dataset, "drive": drive.name, "drive_file": str(
                    (data_root / rec.file).resolve()), "estimates": out, "status": status, "failed_step": step,
                    "steps": drive.n_steps, "seconds": sec,
                    "steps_per_s": drive.n_steps / sec if sec > 0 else None})
                bar.advance()
    frame = pd.DataFrame(rows)
    write_csv_atomic(frame, run_dir / TRACK_INDEX)
    ok = frame[frame.status == "ok"]
    log.info("track: %d runs (%d ok), %.0f steps/s on average (tracker set-up and logging included)",
             len(frame), len(ok),
             ok.steps.sum() / max(ok.seconds.sum(), 1e-9))
    return {"index": frame, "network": net}
