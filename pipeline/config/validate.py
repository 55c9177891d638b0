"""Every check that can be made before a stage does any work.

:func:`check_config` runs each check of :data:`CHECKS` on the typed config and raises the first
problem as a :class:`~mcan.errors.ConfigError` whose message names the key and the value (and
the file, where a file is concerned). The entry point calls it before the first stage writes
anything, so a bad value never costs a generated drive set or a GA run.

Where a library class already validates a setting (network parameters, tracker architecture,
log settings), the check builds that class: the rule lives in one place and the check only
adds the config key to the message.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from mcan.authors import check_dynamics
from mcan.errors import ConfigError
from mcan.params import NetworkParams
from mcan.tracker import TrackerConfig
from pipeline.compute import check_compute, check_compute_reachable
from pipeline.config.schema import Config
from pipeline.logs.settings import check_live_viewer, check_logs
from pipeline.records.mlflow_store import check_tracking
from pipeline.sources import check_csv, check_rosbag
from pipeline.stages.studies import check_noise_study, check_trackers
from pipeline.stages.tune import check_ga

__all__ = ["CHECKS", "check_config", "resolve_objective"]

STAGES = ("generate", "tune", "track", "score")
SOURCES = ("city", "kitti", "paper", "rosbag", "csv")


def _positive(key: str, value: float | None, *, allow_zero: bool = False, integer: bool = False) -> None:
    """``value`` is a finite number > 0 (>= 0 with ``allow_zero``), an integer when asked."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if ok and integer:
        ok = float(value) == int(value)
    if not ok:
        kind = "an integer" if integer else "a number"
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"{key}={value!r}: must be {kind} {bound}")


def _named(prefix: str, values: dict[str, object], exc: ConfigError) -> ConfigError:
    """``exc`` re-worded as ``<prefix>.<field>=<value>: <reason>`` for the field it is about."""
    msg = str(exc)
    for name in sorted(values, key=len, reverse=True):
        if name in msg:
            return ConfigError(f"{prefix}.{name}={values[name]!r}: {msg}")
    return ConfigError(f"{prefix}: {msg}")


def _exists(key: str, path: str | None, *, folder: bool) -> None:
    if not path:
        return
    p = Path(path)
    if not (p.is_dir() if folder else p.is_file()):
        kind = "folder" if folder else "file"
        raise ConfigError(f"{key}={path}: {kind} not found")


def check_stages(cfg: Config) -> None:
    """``stages`` names known stages only, and ``input`` is an existing run folder."""
    unknown = [s for s in cfg.stages if s not in STAGES]
    if unknown or not cfg.stages:
        raise ConfigError(f"stages={list(cfg.stages)}: unknown or empty; choose from {list(STAGES)}")
    _exists("input", cfg.input, folder=True)
    reads = [s for s in ("track", "score") if s in cfg.stages]
    if reads and "generate" not in cfg.stages and not cfg.input:
        raise ConfigError(f"stages={list(cfg.stages)}: {reads[0]} without generate needs input=<run folder> to read "
                          "drives from")


def resolve_objective(cfg: Config) -> str:
    """The model whose mean paper ATE/m is the run's objective.

    ``objective=auto`` (the default) means ``multi`` when that model runs, else the only model;
    any other value must name a model of ``model.trackers``.
    """
    names = list(cfg.model.trackers)
    if cfg.objective == "auto":
        if "multi" in names:
            return "multi"
        if len(names) == 1:
            return names[0]
        raise ConfigError(f"objective=auto is ambiguous for models {names}; pass objective=<one of them>")
    if cfg.objective not in names:
        raise ConfigError(f"objective={cfg.objective}: no such model in this run; choose from {names}")
    return cfg.objective


def check_model(cfg: Config) -> None:
    """Every tracker's architecture and the objective (built as the library builds them)."""
    if not cfg.model.trackers:
        raise ConfigError("model.trackers is empty: choose model=both, multiscale, singlescale or custom")
    for key in ("max_speed", "max_turn"):
        _positive(f"model.{key}", getattr(cfg.model, key))
    for name, spec in cfg.model.trackers.items():
        try:
            tc = TrackerConfig(scales=tuple(spec.scales), size=spec.size, ring_neurons=cfg.model.ring_neurons,
                               max_speed=cfg.model.max_speed, max_turn=cfg.model.max_turn)
        except ConfigError as exc:
            if "ring_neurons" in str(exc):
                raise _named("model", {"ring_neurons": cfg.model.ring_neurons}, exc) from exc
            raise _named(f"model.trackers.{name}", {"scales": list(spec.scales), "size": spec.size}, exc) from exc
        if cfg.model.max_speed > tc.representable_speed:
            raise ConfigError(
                f"model.max_speed={cfg.model.max_speed!r}: model.trackers.{name} ({spec.size} neurons at "
                f"{tc.scales[-1]:g} m per neuron) represents at most {tc.representable_speed:g} m/step (a shift of "
                "half the sheet decodes as a move the other way); lower model.max_speed or use a larger sheet")
    resolve_objective(cfg)


def check_network(cfg: Config) -> None:
    """Sheet and ring parameters, or the parameter file that replaces them."""
    if cfg.network.file:
        from pipeline.config.networks import load_network_yaml

        _exists("network.file", cfg.network.file, folder=False)
        load_network_yaml(cfg.network.file)
        return
    for name in ("sheet", "ring"):
        values = asdict(getattr(cfg.network, name))
        try:
            NetworkParams(**values)
        except ConfigError as exc:
            raise _named(f"network.{name}", values, exc) from exc
    for name, spec in cfg.model.trackers.items():
        if 2 * cfg.network.sheet.excitation_radius + 1 > spec.size:
            raise ConfigError(f"network.sheet.excitation_radius={cfg.network.sheet.excitation_radius} is too large "
                              f"for model.trackers.{name}.size={spec.size}")


def check_data(cfg: Config) -> None:
    """Sources, sizes and the input files and folders they read."""
    d = cfg.data
    if not d.sources:
        raise ConfigError("data.sources is empty: list any of city, kitti, paper")
    for source in d.sources:
        if source not in SOURCES:
            raise ConfigError(f"data.sources: unknown source {source!r}; choose from {list(SOURCES)}")
    sources = list(d.sources) if "generate" in cfg.stages else []
    if d.max_steps is not None:
        _positive("data.max_steps", d.max_steps, integer=True)
    if "city" in sources:
        _positive("data.n_drives", d.n_drives, integer=True)
        _positive("data.length_km", d.length_km)
        _positive("data.dt", d.dt)
        _positive("city.radius_m", cfg.city.radius_m)
        for key, val in asdict(d.vehicle).items():
            _positive(f"data.vehicle.{key}", val)
        for key, val in asdict(d.noise).items():
            if not math.isfinite(val) or (key.startswith("sigma") and val < 0):
                raise ConfigError(f"data.noise.{key}={val!r}: must be finite (and >= 0 for a sigma)")
        src = cfg.city.source
        if any(src.endswith(ext) for ext in (".osm", ".pbf", ".graphml", ".xml")) or "/" in src:
            _exists("city.source", src, folder=False)
    if "kitti" in sources:
        _exists("data.kitti_root", d.kitti_root, folder=True)
        bad = [s for s in d.kitti_sequences if not 0 <= s <= 99]
        if bad or not d.kitti_sequences:
            raise ConfigError(f"data.kitti_sequences={list(d.kitti_sequences)}: give sequence numbers 0-99")
    if "paper" in sources:
        _exists("data.paper_drives_root", d.paper_drives_root, folder=True)
        _positive("data.paper_max_steps", d.paper_max_steps, integer=True)
        _positive("data.paper_speed_max", d.paper_speed_max)
        for city, n in d.paper_paths.items():
            _positive(f"data.paper_paths.{city}", n, integer=True)


def check_report(cfg: Config) -> None:
    """Segment length and the speed ranges of the Fig. 3 study."""
    _positive("report.segment_length_m", cfg.report.segment_length_m)
    for r in cfg.report.speed_ranges:
        _positive("report.speed_ranges", r)


#: The checks :func:`check_config` runs, in order. Each takes the typed config and raises a
#: :class:`ConfigError` naming the key and value.
CHECKS: list[Callable[[Config], None]] = [check_stages, check_model, check_network, check_data, check_logs,
                                          check_report, check_rosbag, check_csv, check_dynamics, check_compute,
                                          check_ga, check_tracking, check_noise_study, check_trackers,
                                          check_compute_reachable, check_live_viewer]


def check_config(cfg: Config) -> None:
    """Run every check of :data:`CHECKS`; the first problem is raised as a :class:`ConfigError`."""
    for check in CHECKS:
        check(cfg)
