"""Sweep summary: one table of every job's overrides and metrics, written after a multirun.

Registered as a Hydra callback by the sweep presets (``hydra.callbacks.summary``). After the
last job it reads each job folder of the sweep (``.hydra/overrides.yaml`` and
``metrics.json``) and writes ``summary.csv`` into the sweep folder, sorted by the objective
(best first). ``status`` and ``error`` come from each job's ``status.json``: a job that failed,
was interrupted, left no record, or whose objective is not finite is not ``ok`` and has no
objective. Every multirun gets this callback (``conf/config.yaml``), so ``summary.csv`` always
exists after one.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import pandas as pd
import yaml
from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from pipeline.records.files import write_csv_atomic
from pipeline.records.status import read_status

log = logging.getLogger("pipeline.sweep")

__all__ = ["SweepSummary", "summarize_sweep"]


def _job_row(job: Path) -> dict[str, Any]:
    """One job folder as a row: its overrides, status, error, objective and metrics."""
    row: dict[str, Any] = {"job": job.name}
    ov = job / ".hydra" / "overrides.yaml"
    for item in (yaml.safe_load(ov.read_text()) or []) if ov.is_file() else []:
        key, _, val = str(item).partition("=")
        if not key.startswith(("hydra", "experiment", "+experiment")):
            row[key] = val
    status = read_status(job)
    metrics = job / "metrics.json"
    data = json.loads(metrics.read_text()) if metrics.is_file() else None
    objective = data["objective"]["paper_ate_per_m_mean"] if data else None
    if status is None:
        row.update(status="failed", error="no status.json: the job did not start")
    elif status["status"] == "running":
        row.update(status="failed", error="the job ended without finishing its record (killed?)")
    else:
        err = status.get("error") or {}
        row.update(status=status["status"], error=f"{err['type']}: {err['message']}" if err else "")
    if row["status"] == "ok" and (objective is None or not math.isfinite(objective)):
        row.update(status="failed", error=f"objective is not finite ({objective})")
    row["objective"] = objective if row["status"] == "ok" else None
    for s in data["summary"] if data else []:
        for key in ("paper_ate_per_m_mean", "paper_ate_per_m_std", "ate_mean", "max_error_mean", "n_failed"):
            row[f"{s['dataset']}/{s['model']}/{key}"] = s[key]
    return row


def summarize_sweep(sweep_dir: str | Path) -> pd.DataFrame:
    """Collect the jobs of a sweep folder into one table (also written as ``summary.csv``)."""
    sweep_dir = Path(sweep_dir)
    jobs = sorted((p for p in sweep_dir.iterdir() if (p / ".hydra").is_dir()), key=lambda p: p.name)
    frame = pd.DataFrame([_job_row(job) for job in jobs], columns=None if jobs else ["job", "status", "error",
                                                                                      "objective"])
    if len(frame):
        frame = frame.sort_values("objective", na_position="last", kind="stable").reset_index(drop=True)
    write_csv_atomic(frame, sweep_dir / "summary.csv")
    return frame


#: The last summary this process wrote (read by :func:`pipeline.run.cli` for the exit code).
LAST_SUMMARY: dict[str, pd.DataFrame] = {}


#: The folder of the sweep this process started (set when the multirun starts), for a summary
#: written after the sweep stopped early (Ctrl-C, a sweeper that gave up).
SWEEP_DIR: list[Path] = []


class SweepSummary(Callback):
    """Hydra callback that writes the sweep summary table after a multirun."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        SWEEP_DIR[:] = [Path(config.hydra.sweep.dir)]

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        if not sweep_dir.is_dir():
            return
        frame = summarize_sweep(sweep_dir)
        LAST_SUMMARY["frame"] = frame
        n_failed = int((frame.status != "ok").sum()) if len(frame) else 0
        log.info("sweep summary: %d jobs (%d failed) -> %s", len(frame), n_failed, sweep_dir / "summary.csv")
        if len(frame):
            cols = [c for c in frame.columns if "/" not in c or c.endswith("paper_ate_per_m_mean")]
            print(frame[cols].to_string(index=False))
