"""Stage ``score``: metrics per drive and per data set, the results table and the figures.

Reads ``estimates/index.csv``, the estimates and the drive tables it lists (this run's, or
those of ``input=<run folder>``) and ``data/skipped.csv``.

Writes ``metrics.csv`` (one row per model and drive: the paper's ATE/m, the standard ATE with
alignment none / origin / SE(2), ATE per metre, max and final error, distance), ``metrics.json``
(per data set and model: mean and population std of each metric), ``report.md``, figures under
``figures/``, and, when a data set of the paper's Table I is present, ``table1.md`` and
``table1.csv`` with the paper's numbers beside ours.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mcan.io import read_drive
from mcan.metrics import evaluate, position_errors, segment_errors
from pipeline import log
from pipeline.config.schema import Config
from pipeline.config.validate import resolve_objective
from pipeline.errors import StageError
from pipeline.records.files import write_csv_atomic, write_json_atomic, write_text_atomic
from pipeline.records.layout import TRACK_INDEX, find_input
from pipeline.sources.stamped import reference_of, scored_part, truth_notes
from pipeline.stages.studies import noise_study, true_distance

__all__ = ["PAPER_TABLE1", "results_table", "score", "table1_markdown"]

#: The paper's Table I: ATE/m mean and std per data set, (single-scale, multiscale).
PAPER_TABLE1: dict[str, dict[str, tuple[float, float]]] = {
    "Tokyo": {"single": (1.093, 0.110), "multi": (0.068, 0.010)},
    "NewYork": {"single": (0.893, 0.137), "multi": (0.070, 0.028)},
    "Brisbane": {"single": (0.934, 0.102), "multi": (0.070, 0.019)},
    "Berlin": {"single": (0.896, 0.166), "multi": (0.046, 0.021)},
    "kitti": {"single": (0.136, 0.138), "multi": (0.041, 0.026)},
}
#: Table I's KITTI row is sequences 00-10. The authors' saved result files (Results/Kitti of their
#: repository) rescored on a subset give (no std): KITTI drive set -> mean ATE/m per model. A run
#: over exactly such a subset is compared with these.
PAPER_KITTI_SUBSETS: dict[frozenset[str], dict[str, float]] = {
    frozenset(f"kitti/{i:02d}" for i in range(5)): {"single": 0.209, "multi": 0.0496},
}
METRICS = ["paper_ate_per_m", "ate", "ate_origin", "ate_se2", "ate_per_m", "max_error", "final_error"]


def _load_pairs(cfg: Config, run_dir: Path) -> tuple[pd.DataFrame, dict[tuple[str, str], tuple[Any, pd.DataFrame]]]:
    idx_path = find_input(cfg, run_dir, TRACK_INDEX)
    base = idx_path.parent.parent
    index = pd.read_csv(idx_path, keep_default_na=False)
    pairs = {}
    for rec in index.itertuples():
        if rec.status != "ok":
            continue
        drive = read_drive(base / rec.drive_file)  # relative to the run folder
        if cfg.data.max_steps:
            drive = drive.head(cfg.data.max_steps)
        pairs[(rec.model, rec.drive)] = (drive, pd.read_parquet(base / rec.estimates))
    return index, pairs


def _fmt(mean: float, std: float) -> str:
    """``mean ± std`` with 4 decimals (the paper's style), or 2 significant digits of a smaller mean."""
    decimals = 4
    if np.isfinite(mean) and 0 < abs(mean) < 0.01:
        decimals = max(4, 1 - math.floor(math.log10(abs(mean))))
    return f"{mean:.{decimals}f} ± {std:.{decimals}f}"


def score(cfg: Config, run_dir: Path) -> dict[str, Any]:
    """Score every tracked drive; returns ``{"metrics", "summary", "table1", "objective"}``."""
    index, pairs = _load_pairs(cfg, run_dir)
    rows = []
    for rec in index.itertuples():
        row: dict[str, Any] = {"model": rec.model, "dataset": rec.dataset, "drive": rec.drive, "status": rec.status}
        if rec.status == "ok":
            drive, est = pairs[(rec.model, rec.drive)]
            gt, est_xy, covered = scored_part(drive, est[["x", "y"]].to_numpy())  # the poses the truth covers
            e = evaluate(gt, est_xy, distance=true_distance(drive))
            row.update(e.to_dict(), reference=reference_of(drive), **covered)
        else:
            row.update({m: float("inf") for m in METRICS})
            row["failed_step"] = rec.failed_step
        rows.append(row)
    metrics = pd.DataFrame(rows)
    write_csv_atomic(metrics, run_dir / "metrics.csv")
    summary = (
        metrics.groupby(["dataset", "model"], sort=False)
        .agg(**{f"{m}_mean": (m, "mean") for m in METRICS}, **{f"{m}_std": (m, lambda s: float(np.std(s)))
                                                               for m in METRICS},
             n_paths=("drive", "size"), n_failed=("status", lambda s: int((s != "ok").sum())))
        .reset_index()
    )
    table1 = _table1(summary, metrics)
    obj_model = resolve_objective(cfg)
    obj_rows = metrics[metrics.model == obj_model]
    objective = float(obj_rows.paper_ate_per_m.mean()) if len(obj_rows) else math.nan

    def _finite(x: Any) -> Any:
        return x if not isinstance(x, float) or np.isfinite(x) else None

    write_json_atomic({
        "objective": {"model": obj_model, "paper_ate_per_m_mean": _finite(objective)},
        "summary": [{k: _finite(v) for k, v in r.items()} for r in summary.to_dict("records")],
        "per_drive": [{k: _finite(v) for k, v in r.items()} for r in metrics.to_dict("records")],
    }, run_dir / "metrics.json")
    noise_study(cfg, run_dir)  # report.noise_study: robustness to odometry noise (skipped without levels)
    figures = _figures(cfg, run_dir, metrics, pairs) if cfg.report.figures else []
    extra = (run_dir / "figures" / "speed_range.png", run_dir / "figures" / "noise_study.png",
             run_dir / "tune" / "ga_fitness.png")
    figures += [p for p in extra if p.is_file()]
    skipped = _skipped(cfg, run_dir)
    write_text_atomic(run_dir / "report.md", _report(cfg, run_dir, summary, table1, figures) + skipped
                      + truth_notes(metrics, {name: d for (_, name), (d, _) in pairs.items()}))
    if table1 is not None:
        write_csv_atomic(table1, run_dir / "table1.csv")
        write_text_atomic(run_dir / "table1.md", table1_markdown(table1) + skipped)
    log.info("score: %d drives scored, objective (%s mean paper ATE/m) = %.5f", len(metrics), obj_model, objective)
    return {"metrics": metrics, "summary": summary, "table1": table1, "objective": objective,
            "objective_model": obj_model}


def _skipped(cfg: Config, run_dir: Path) -> str:
    """Markdown lines naming the data sets or sequences that were skipped (files absent)."""
    try:
        frame = pd.read_csv(find_input(cfg, run_dir, Path("data") / "skipped.csv"))
    except (StageError, pd.errors.EmptyDataError):
        return ""
    if frame.empty:
        return ""
    lines = ["", "Skipped (files absent):", ""]
    lines += [f"- {r.dataset} {r.item}: {r.reason}" for r in frame.itertuples()]
    return "\n".join(lines) + "\n"


def _table1(summary: pd.DataFrame, metrics: pd.DataFrame) -> pd.DataFrame | None:
    rows = []
    for r in summary.itertuples():
        paper = PAPER_TABLE1.get(r.dataset, {}).get(r.model)
        if paper is None:
            continue
        if r.dataset == "kitti":  # a KITTI subset is compared with the same subset (no std: NaN)
            drives = frozenset(metrics.drive[(metrics.dataset == r.dataset) & (metrics.model == r.model)])
            sub = PAPER_KITTI_SUBSETS.get(drives, {}).get(r.model)
            paper = (sub, math.nan) if sub is not None else paper
        rows.append({"dataset": r.dataset, "model": r.model, "ate_per_m_mean": r.paper_ate_per_m_mean,
                     "ate_per_m_std": r.paper_ate_per_m_std, "n_paths": r.n_paths,
                     "paper_mean": paper[0], "paper_std": paper[1]})
    return pd.DataFrame(rows) if rows else None


def table1_markdown(t: pd.DataFrame) -> str:
    lines = ["# Table I: ATE per metre (paper metric: (RMSE_x + RMSE_y) / distance, no alignment)", "",
             "| data set | model | ours (mean ± std) | paths | paper (mean ± std) | ours / paper |",
             "|---|---|---|---|---|---|"]
    for r in t.itertuples():
        paper = (_fmt(r.paper_mean, r.paper_std) if np.isfinite(r.paper_std)
                 else f"{r.paper_mean:.4f} (same sequences, authors' results)")
        lines.append(f"| {r.dataset} | {r.model} | {_fmt(r.ate_per_m_mean, r.ate_per_m_std)} | {r.n_paths} | "
                     f"{paper} | {r.ate_per_m_mean / r.paper_mean:.3f} |")
    return "\n".join(lines) + "\n"


def results_table(summary: pd.DataFrame) -> str:
    """The per-data-set results as a Markdown table."""
    lines = ["| data set | model | paths | paper ATE/m | ATE (m) | ATE SE(2) (m) | max error (m) | failed |",
             "|---|---|---|---|---|---|---|---|"]
    for r in summary.itertuples():
        lines.append(
            f"| {r.dataset} | {r.model} | {r.n_paths} | {_fmt(r.paper_ate_per_m_mean, r.paper_ate_per_m_std)} | "
            f"{r.ate_mean:.2f} | {r.ate_se2_mean:.2f} | {r.max_error_mean:.2f} | {r.n_failed} |")
    return "\n".join(lines) + "\n"


def _report(cfg: Config, run_dir: Path, summary: pd.DataFrame, table1: pd.DataFrame | None,
            figures: list[Path]) -> str:
    parts = [f"# MCAN run: {cfg.experiment_name}", "", f"Run folder: `{run_dir}`", "",
             "## Results (mean ± population std over the drives of each data set)", "", results_table(summary)]
    if table1 is not None:
        parts += ["", table1_markdown(table1).replace("# Table I", "## Table I")]
    if figures:
        parts += ["", "## Figures", ""] + [f"![{f.stem}]({f.relative_to(run_dir)})" for f in figures]
    return "\n".join(parts) + "\n"


def _figures(cfg: Config, run_dir: Path, metrics: pd.DataFrame,
             pairs: dict[tuple[str, str], tuple[Any, pd.DataFrame]]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = run_dir / "figures"
    out.mkdir(parents=True, exist_ok=True)
    models = list(dict.fromkeys(metrics.model))
    written = []
    for dataset, group in metrics.groupby("dataset", sort=False):
        drives = list(dict.fromkeys(group.drive))[:6]
        # trajectories against ground truth (paper Fig. 2/5)
        fig, axes = plt.subplots(1, len(drives), figsize=(4 * len(drives), 4), squeeze=False)
        for ax, name in zip(axes[0], drives, strict=True):
            gt = None
            for model in models:
                if (model, name) in pairs:
                    drive, est = pairs[(model, name)]
                    gt = drive
                    ax.plot(est.x, est.y, lw=1, label=model)
            if gt is not None:
                ax.plot(gt.x, gt.y, "k--", lw=1, label=reference_of(gt))
            ax.set_title(name, fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("x (m)")
        axes[0][0].set_ylabel("y (m)")
        axes[0][0].legend(fontsize=8)
        fig.tight_layout()
        p = out / f"trajectories_{dataset}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
        # error over time, single vs multi (paper Fig. 7), first drive
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for model in models:
            if (model, drives[0]) in pairs:
                drive, est = pairs[(model, drives[0])]
                ax.plot(position_errors(drive.xy, est[["x", "y"]].to_numpy()), label=model)
        ax.set_xlabel("step")
        ax.set_ylabel("position error (m)")
        ax.set_yscale("log")
        ax.set_title(f"error over time, {drives[0]}")
        ax.legend()
        fig.tight_layout()
        p = out / f"error_over_time_{dataset}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
        # per-segment error (paper Fig. 8)
        seg: dict[str, list[float]] = {m: [] for m in models}
        for (model, name), (drive, est) in pairs.items():
            if name in set(group.drive) and drive.distance > cfg.report.segment_length_m:
                seg[model] += segment_errors(drive.xy, est[["x", "y"]].to_numpy(), cfg.report.segment_length_m).tolist()
        if any(seg.values()):
            fig, ax = plt.subplots(figsize=(5, 3.5))
            ax.boxplot([seg[m] for m in models if seg[m]], tick_labels=[m for m in models if seg[m]])
            ax.set_ylabel(f"ATE within {cfg.report.segment_length_m:g} m segments (m)")
            ax.set_yscale("log")
            ax.set_title(f"per-segment error, {dataset}")
            fig.tight_layout()
            p = out / f"segment_error_{dataset}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            written.append(p)
    return written
