"""Studies of the score stage: extra experiments of the paper's figures that need the trackers again.

They read the run's drive tables (``data/index.csv``) and write beside the score's files.

:func:`speed_range_study` — the paper's Fig. 3: ATE/m of the single- and multiscale trackers
on the Berlin drives when the Table I speeds are drawn from ``U(0, r)`` for growing ``r``
(m/step). Writes ``speed_range.csv`` and ``figures/speed_range.png``.

:func:`noise_study` — robustness to odometry noise: each noise kind of
``report.noise_study`` (speed scale error, white speed noise relative to the speed, heading
bias, white heading noise) at each of its levels is added to the clean odometry of the run's
drives (``report.noise_study.datasets``: data set or drive names, or ``all``); the multiscale
tracker, the single-scale tracker and dead reckoning (the canonical
integrator) get the *same* noisy input, and each is scored against the clean ground truth,
divided by the true distance; ``repeats`` noise draws per drive and level. Writes
``noise_study.csv`` (per drive and draw), ``noise_study_summary.csv``
and ``noise_study.md`` (per data set, kind and level: mean ± std of each and the ratio of each
tracker to dead reckoning) and ``figures/noise_study.png`` (ATE/m against noise level).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mcan.drive import Drive, integrate
from mcan.errors import ConfigError, NetworkCollapseError
from mcan.io import read_drive
from mcan.metrics import paper_ate_per_m, path_length
from mcan.tracker import Tracker
from pipeline import log
from pipeline.config.networks import network_conf, tracker_configs
from pipeline.config.schema import Config, NetworkConf
from pipeline.records.files import write_csv_atomic, write_text_atomic
from pipeline.records.layout import PARAMS, find_input, read_index

__all__ = ["NOISE_KINDS", "check_noise_study", "check_trackers", "noise_study", "speed_range_study", "true_distance"]

#: Noise kinds of the robustness study: config key -> (OdometryNoise field, axis label).
NOISE_KINDS: dict[str, tuple[str, str]] = {
    "speed_scale": ("scale_v", "speed scale error (fraction)"),
    "speed_white": ("sigma_v_rel", "white speed noise (fraction of v)"),
    "heading_bias": ("bias_w", "heading bias (rad/step)"),
    "heading_white": ("sigma_w", "white heading noise (rad/step)"),
}
DEAD_RECKONING = "dead_reckoning"


def true_distance(drive: Drive) -> float:
    """Distance travelled along a drive's ground truth (m).

    For a clean drive that is the sum of its speeds (:attr:`mcan.drive.Drive.distance`). A drive
    whose odometry carries noise (``meta["noise"]`` set, as the simulator records it) has the
    clean trajectory as its truth: its distance is the length of the true path (every odometry
    step is the chord between consecutive true poses), not the sum of the noisy speeds.
    """
    if drive.meta.get("noise"):
        return path_length(drive.xy)
    return drive.distance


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


def check_trackers(cfg: Config) -> None:
    """Every tracker of the run can track: its networks are built as the track stage builds them.

    A network whose bump collapses while settling, does not come to rest, does not move or
    cannot follow ``model.max_turn`` is a :class:`ConfigError` naming ``network.sheet`` or
    ``network.ring`` (and the parameter file), before any stage runs. Only for the ``track``
    stage with ``model.dynamics=mcan``, and not when the ``tune`` stage runs first: then track
    uses the tuned networks, and :func:`pipeline.stages.tune.check_ga` checks what the tuning keeps fixed.
    """
    if "track" not in cfg.stages or "tune" in cfg.stages or cfg.model.dynamics != "mcan" or not cfg.model.trackers:
        return
    net = network_conf(Path(cfg.network.file)) if cfg.network.file else cfg.network
    source = f" (from {cfg.network.file})" if cfg.network.file else ""
    for model, tcfg in tracker_configs(cfg, net).items():
        try:
            Tracker(tcfg)
        except ConfigError as exc:
            key = "network.ring" if str(exc).startswith("ring") else "network.sheet"
            raise ConfigError(f"{key}{source}, model.trackers.{model}: {exc}") from exc


# --------------------------------------------------------------------------------------------
# robustness to odometry noise
# --------------------------------------------------------------------------------------------
def _levels(cfg: Config) -> dict[str, list[float]]:
    ns = cfg.report.noise_study
    return {kind: [float(x) for x in getattr(ns, kind)] for kind in NOISE_KINDS if getattr(ns, kind)}


def check_noise_study(cfg: Config) -> None:
    """``report.noise_study``: finite levels, >= 0 for white noise, > -1 for a scale error."""
    for kind, levels in _levels(cfg).items():
        for x in levels:
            bad = not math.isfinite(x) or (kind.endswith("white") and x < 0) or (kind == "speed_scale" and x <= -1)
            if bad:
                rule = ">= 0" if kind.endswith("white") else "> -1" if kind == "speed_scale" else "finite"
                raise ConfigError(f"report.noise_study.{kind}: level {x!r} must be a finite number {rule}")
    reps = cfg.report.noise_study.repeats
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise ConfigError(f"report.noise_study.repeats={reps!r}: must be an integer >= 1")
    _study_names(cfg)


def _study_names(cfg: Config) -> list[str]:
    """``report.noise_study.datasets`` as a list of data set or drive names; ``[]`` = every drive.

    Raises
    ------
    ConfigError
        If it is neither ``all`` nor a list of non-empty names.
    """
    names = cfg.report.noise_study.datasets
    if isinstance(names, str):
        if names != "all":
            raise ConfigError(f"report.noise_study.datasets={names!r}: give `all` or a list of data set or drive "
                              "names, e.g. [Berlin, kitti/00]")
        return []
    if not isinstance(names, list | tuple):
        raise ConfigError(f"report.noise_study.datasets={names!r}: give `all` or a list of data set or drive names")
    for name in names:
        if not isinstance(name, str) or not name:
            raise ConfigError(f"report.noise_study.datasets: {name!r} is not a data set or drive name")
    return [str(n) for n in names]


def _noisy_inputs(cfg: Config, drives: list[Drive]) -> list[tuple[str, float, int, int, np.ndarray, np.ndarray]]:
    """``(kind, level, drive index, repeat, v, w)`` for every condition (level 0 first, shared by all
    kinds); ``report.noise_study.repeats`` noise draws per drive and level."""
    from pipeline.csn.noise import OdometryNoise, apply_noise

    out = [("clean", 0.0, i, 0, d.v, d.w) for i, d in enumerate(drives)]
    for kind, levels in _levels(cfg).items():
        field_name = NOISE_KINDS[kind][0]
        for level in levels:
            noise = OdometryNoise(**{field_name: level})
            # the noise of a condition depends on the seed, the drive, the kind, the level and the repeat only
            key = zlib.crc32(f"{kind}={level!r}".encode())
            for i, d in enumerate(drives):
                for r in range(cfg.report.noise_study.repeats):
                    rng = np.random.default_rng([cfg.seed, zlib.crc32(d.name.encode()), key, r])
                    v, w = apply_noise(d.v, d.w, noise, rng)
                    out.append((kind, level, i, r, v, w))
    return out


def _score_condition(trackers: dict[str, Any], d: Drive, v: np.ndarray, w: np.ndarray) -> dict[str, float]:
    """Paper ATE/m of every tracker and of dead reckoning on one noisy input, true distance."""
    dist = true_distance(d)
    x, y, _ = integrate(v, w, x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    errs = {DEAD_RECKONING: paper_ate_per_m(d.xy, np.column_stack((x, y)), dist)}
    for model, tracker in trackers.items():
        tracker.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
        try:
            errs[model] = paper_ate_per_m(d.xy, tracker.run(v, w).xy, dist)
        except NetworkCollapseError as exc:
            log.warning("noise study, %s on %s: %s", model, d.name, exc)
            errs[model] = math.inf
    return errs


def noise_study(cfg: Config, run_dir: Path, network: NetworkConf | None = None) -> pd.DataFrame | None:
    """Track noisy copies of the run's drives (see the module docstring); ``None`` without levels.

    The trackers are calibrated up to the largest noisy speed they will see (``max_speed`` is
    raised when the noise pushes a speed beyond it), so every input lies in their envelope.
    """
    if not _levels(cfg):
        return None
    net = network or network_conf(find_input(cfg, run_dir, PARAMS))
    index, base = read_index(cfg, run_dir)
    wanted = _study_names(cfg)
    rows_ds = index[index.dataset.isin(wanted) | index.drive.isin(wanted)] if wanted else index
    if rows_ds.empty:
        log.warning("noise study: no drive of %s in this run", wanted)
        return None
    drives = [read_drive(base / f) for f in rows_ds.file]
    if cfg.data.max_steps:
        drives = [d.head(cfg.data.max_steps) for d in drives]
    conditions = _noisy_inputs(cfg, drives)
    v_max = max(float(c[4].max()) for c in conditions)
    from mcan.authors import ReferenceChanges, make_tracker

    changes = ReferenceChanges(**asdict(cfg.model.reference))
    trackers = {model: make_tracker(replace(tcfg, max_speed=max(tcfg.max_speed, v_max)), cfg.model.dynamics, changes)
                for model, tcfg in tracker_configs(cfg, net).items()}
    rows: list[dict[str, Any]] = []
    for kind, level, i, rep, v, w in conditions:
        d = drives[i]
        for model, err in _score_condition(trackers, d, v, w).items():
            rows.append({"kind": kind, "level": level, "dataset": rows_ds.dataset.iloc[i], "drive": d.name,
                         "repeat": rep, "model": model, "paper_ate_per_m": err, "distance_m": true_distance(d)})
    frame = pd.DataFrame(rows)
    write_csv_atomic(frame, run_dir / "noise_study.csv")
    summary = _noise_summary(frame)
    write_csv_atomic(summary, run_dir / "noise_study_summary.csv")
    write_text_atomic(run_dir / "noise_study.md", noise_study_markdown(summary))
    if cfg.report.figures:
        _noise_figure(summary, run_dir / "figures" / "noise_study.png")
    log.info("noise study: %d noisy inputs x %d models + dead reckoning -> %s", len(conditions), len(trackers),
             run_dir / "noise_study.md")
    return summary


def _noise_summary(frame: pd.DataFrame) -> pd.DataFrame:
    """Mean and population std (over drives and repeats) per data set, kind, level and model, and
    the ratio of each mean to dead reckoning's."""
    g = frame.groupby(["dataset", "kind", "level", "model"], sort=False).paper_ate_per_m
    summary = g.agg(mean="mean", std=lambda s: float(np.std(s)), n="size").reset_index()
    dr = summary[summary.model == DEAD_RECKONING].set_index(["dataset", "kind", "level"])["mean"]
    key = pd.MultiIndex.from_frame(summary[["dataset", "kind", "level"]])
    with np.errstate(divide="ignore", invalid="ignore"):
        summary["ratio_to_dead_reckoning"] = summary["mean"].to_numpy() / dr.reindex(key).to_numpy()
    summary.loc[summary.kind == "clean", "ratio_to_dead_reckoning"] = np.nan  # dead reckoning is exact there
    return summary


def noise_study_markdown(summary: pd.DataFrame) -> str:
    """The study as Markdown tables: one per data set, a row per kind and level."""
    models = [m for m in dict.fromkeys(summary.model) if m != DEAD_RECKONING]
    lines = ["# Robustness to odometry noise: paper ATE/m (mean ± std), same noisy input for every column", "",
             "ATE/m divides by the true distance; the ratios are each tracker's mean over dead reckoning's.", ""]
    for dataset, grp in summary.groupby("dataset", sort=False):
        lines += [f"## {dataset}", "",
                  "| noise | level | " + " | ".join(models) + f" | {DEAD_RECKONING} | "
                  + " | ".join(f"{m} / DR" for m in models) + " |",
                  "|---|---|" + "---|" * (2 * len(models) + 1)]
        for (kind, level), cond in grp.groupby(["kind", "level"], sort=False):
            by = cond.set_index("model")
            cells = [f"{by.at[m, 'mean']:.2e} ± {by.at[m, 'std']:.1e}" for m in [*models, DEAD_RECKONING]]
            ratios = ["-" if not np.isfinite(by.at[m, "ratio_to_dead_reckoning"]) else
                      f"{by.at[m, 'ratio_to_dead_reckoning']:.3f}" for m in models]
            lines.append(f"| {kind} | {level:g} | " + " | ".join(cells + ratios) + " |")
        lines.append("")
    return "\n".join(lines)


def _noise_figure(summary: pd.DataFrame, path: Path) -> None:
    """ATE/m against noise level: one row per data set, one column per noise kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = list(dict.fromkeys(summary.dataset))
    kinds = [k for k in NOISE_KINDS if k in set(summary.kind)]
    fig, axes = plt.subplots(len(datasets), len(kinds), figsize=(3.6 * len(kinds), 3.0 * len(datasets)),
                             squeeze=False)
    for r, dataset in enumerate(datasets):
        ds = summary[summary.dataset == dataset]
        clean = ds[(ds.kind == "clean") & (ds.model != DEAD_RECKONING)]  # dead reckoning is exact there
        models = sorted(dict.fromkeys(ds.model), key=lambda m: (m == DEAD_RECKONING, m != "multi", m))
        for c, kind in enumerate(kinds):
            ax = axes[r][c]
            for model in models:
                cur = pd.concat([clean[clean.model == model], ds[(ds.kind == kind) & (ds.model == model)]])
                ax.errorbar(cur.level, cur["mean"], yerr=cur["std"], marker="o", ms=3, capsize=2, label=model)
            ax.set_yscale("log")
            ax.set_xlabel(NOISE_KINDS[kind][1])
            ax.set_title(f"{dataset}: {kind.replace('_', ' ')}", fontsize=9)
            if c == 0:
                ax.set_ylabel("ATE/m (paper metric)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
