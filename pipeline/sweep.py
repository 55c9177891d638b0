"""Sweep summary: one table of every job's overrides and metrics, written after a multirun.

Registered as a Hydra callback by the sweep presets (``hydra.callbacks.summary``). After the
last job it reads each job folder of the sweep (``.hydra/overrides.yaml`` and
``metrics.json``) and writes ``summary.csv`` into the sweep folder, sorted by the objective
(best first); a job that failed has ``status = failed`` and no metrics.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import pandas as pd
import yaml
from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from pipeline.common import write_csv_atomic

log = logging.getLogger("pipeline.sweep")

__all__ = ["SweepSummary", "summarize_sweep"]


def summarize_sweep(sweep_dir: str | Path) -> pd.DataFrame:
    """Collect the jobs of a sweep folder into one table (also written as ``summary.csv``)."""
    sweep_dir = Path(sweep_dir)
    rows: list[dict[str, Any]] = []
    for job in sorted((p for p in sweep_dir.iterdir() if (p / ".hydra").is_dir()), key=lambda p: p.name):
        row: dict[str, Any] = {"job": job.name}
        ov = job / ".hydra" / "overrides.yaml"
        for item in yaml.safe_load(ov.read_text()) or [] if ov.is_file() else []:
            key, _, val = str(item).partition("=")
            if not key.startswith(("hydra", "experiment", "+experiment")):
                row[key] = val
        metrics = job / "metrics.json"
        if metrics.is_file():
            data = json.loads(metrics.read_text())
            row["status"] = "ok"
            row["objective"] = data["objective"]["paper_ate_per_m_mean"]
            for s in data["summary"]:
                for key in ("paper_ate_per_m_mean", "paper_ate_per_m_std", "ate_mean", "max_error_mean", "n_failed"):
                    row[f"{s['dataset']}/{s['model']}/{key}"] = s[key]
        else:
            row["status"] = "failed"
            row["objective"] = None
        rows.append(row)
    frame = pd.DataFrame(rows)
    if len(frame):
        frame = frame.sort_values("objective", na_position="last", kind="stable").reset_index(drop=True)
    write_csv_atomic(frame, sweep_dir / "summary.csv")
    return frame


class SweepSummary(Callback):
    """Hydra callback that writes the sweep summary table after a multirun."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        if not sweep_dir.is_dir():
            return
        frame = summarize_sweep(sweep_dir)
        n_failed = int((frame.status != "ok").sum()) if len(frame) else 0
        log.info("sweep summary: %d jobs (%d failed) -> %s", len(frame), n_failed, sweep_dir / "summary.csv")
        if len(frame):
            cols = [c for c in frame.columns if "/" not in c or c.endswith("paper_ate_per_m_mean")]
            print(frame[cols].to_string(index=False))
