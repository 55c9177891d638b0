"""Extra experiments of the paper's figures that need the trackers again.

:func:`speed_range_study` — the paper's Fig. 3: ATE/m of the single- and multiscale trackers
on the Berlin drives when the Table I speeds are drawn from ``U(0, r)`` for growing ``r``
(m/step). Writes ``speed_range.csv`` and ``figures/speed_range.png``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mcan.drive import Drive
from mcan.errors import NetworkCollapseError
from mcan.io import read_drive
from mcan.metrics import paper_ate_per_m
from mcan.tracker import Tracker
from pipeline.common import log, read_index, tracker_configs, write_csv_atomic
from pipeline.schema import Config, NetworkConf

__all__ = ["speed_range_study"]


def speed_range_study(
    cfg: Config, run_dir: Path, network: NetworkConf, *, dataset: str = "Berlin"
) -> pd.DataFrame | None:
    """Track ``dataset``'s drives with speeds ``U(0, r)`` for each ``r`` in ``report.speed_ranges``."""
    index, base = read_index(cfg, run_dir)
    rows_ds = index[index.dataset == dataset]
    if rows_ds.empty or not cfg.report.speed_ranges:
        return None
    drives = [read_drive(base / f) for f in rows_ds.file]
    rows: list[dict[str, Any]] = []
    for model, tcfg in tracker_configs(cfg, network).items():
        tracker = Tracker(tcfg)
        for r in cfg.report.speed_ranges:
            for d in drives:
                seed = int(d.meta.get("seed", 0))
                v = np.random.RandomState(seed).uniform(0.0, float(r), d.n_steps)
                drv = Drive.from_velocities(v, d.w, name=d.name)
                tracker.reset()
                try:
                    res = tracker.run(drv.v, drv.w)
                    err = paper_ate_per_m(drv.xy, res.xy, drv.distance)
                except NetworkCollapseError as exc:
                    log.warning("speed range %s, %s on %s: %s", r, model, d.name, exc)
                    err = float("inf")
                rows.append({"model": model, "speed_max": float(r), "drive": d.name, "paper_ate_per_m": err})
    frame = pd.DataFrame(rows)
    write_csv_atomic(frame, run_dir / "speed_range.csv")
    if cfg.report.figures:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.5))
        for model, g in frame.groupby("model", sort=False):
            s = g.groupby("speed_max").paper_ate_per_m.agg(["mean", "std"])
            ax.errorbar(s.index, s["mean"], yerr=s["std"], marker="o", capsize=3, label=model)
        ax.set_xlabel("speed range 0 - r (m/step)")
        ax.set_ylabel("ATE/m (paper metric)")
        ax.set_title(f"velocity range, {dataset} ({len(drives)} paths)")
        ax.legend()
        fig.tight_layout()
        (run_dir / "figures").mkdir(exist_ok=True)
        fig.savefig(run_dir / "figures" / "speed_range.png", dpi=110)
        plt.close(fig)
    return frame
