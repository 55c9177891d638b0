"""CSV odometry tables -> drives (``data=csv``).

One row per sample, with a header row. Two layouts, chosen by the columns present:

* **velocities** ``t, v, w``: forward speed ``v`` (m/s, negative while reversing) and yaw rate
  ``w`` (rad/s, counter-clockwise), integrated over each interval by ``data.twist_rule``
  (:mod:`mcan.io.stamped`), so each row-to-row interval is one step;
* **poses** ``t, x, y[, heading]``: positions (m) and, optionally, the yaw (rad,
  counter-clockwise from +x); steps by pose differences. The heading sets the start and signs
  the steps: a step against the heading is a reversing step (``v < 0``).

``t`` is in ``data.time_unit`` (``s``, ``ms``, ``us`` or ``ns``; absolute or relative). The column
names are ``data.columns.{t,v,w,x,y,heading}``. When both layouts' columns are present the
velocities are used. ``data.truth_file`` (optional) is a second table ``t, x, y[, heading]``
with the same names and time unit, matched to the odometry times; it may be sparser than the
odometry (interpolated within intervals up to ``data.truth_max_gap_s``; poses inside longer
ones are not scored). Without it, scores compare against the odometry's own dead reckoning
(:mod:`pipeline.sources.stamped`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from mcan.errors import ConfigError, DataFormatError
from mcan.io.stamped import TWIST_RULES
from pipeline.sources.stamped import OdometrySeries, PoseSeries, StampedDrive, build_drive, check_gap

__all__ = ["TIME_UNITS", "check_csv", "read_csv_drive"]

#: Nanoseconds per unit of the time column.
TIME_UNITS: dict[str, int] = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}


def _table(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise DataFormatError(f"CSV file {path} does not exist")
    try:
        frame = pd.read_csv(path, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{path}: not a readable CSV table ({exc})") from exc
    if frame.empty:
        raise DataFormatError(f"{path}: the table has no data rows")
    return frame


def _column(frame: pd.DataFrame, path: Path, name: str) -> NDArray[np.float64]:
    values = pd.to_numeric(frame[name], errors="coerce").to_numpy(np.float64)
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        i = int(bad[0])
        raise DataFormatError(f"{path}, data row {i + 1} (line {i + 2}), column {name!r}: "
                              f"{frame[name].iloc[i]!r} is not a finite number")
    return values


def _stamps(frame: pd.DataFrame, path: Path, name: str, unit: str) -> NDArray[np.int64]:
    if unit == "ns" and pd.api.types.is_integer_dtype(frame[name]):
        return frame[name].to_numpy(np.int64)  # integer nanoseconds exactly
    return np.round(_column(frame, path, name) * TIME_UNITS[unit]).astype(np.int64)


def _poses(frame: pd.DataFrame, path: Path, d: Any, what: str) -> PoseSeries:
    c = d.columns
    yaw = _column(frame, path, c.heading) if c.heading in frame.columns else None
    return PoseSeries(_stamps(frame, path, c.t, d.time_unit), _column(frame, path, c.x), _column(frame, path, c.y),
                      yaw, what=what)


def _has(frame: pd.DataFrame, *names: str) -> bool:
    return all(n in frame.columns for n in names)


def read_csv_drive(d: Any, *, name: str | None = None) -> StampedDrive:
    """Read the drive that ``d`` (the ``data`` config: :class:`pipeline.config.schema.DataConf`) describes."""
    path = Path(d.file)
    frame = _table(path)
    c = d.columns
    what = f"CSV {path.name}"
    if not _has(frame, c.t):
        raise DataFormatError(f"{path}: no time column {c.t!r} (data.columns.t); its columns: {list(frame.columns)}")
    if _has(frame, c.v, c.w):
        odom = OdometrySeries(_stamps(frame, path, c.t, d.time_unit), "twist", speed=_column(frame, path, c.v),
                              yaw_rate=_column(frame, path, c.w), what=what, item="row")
        layout = "velocities"
    elif _has(frame, c.x, c.y):
        pose = _poses(frame, path, d, what)
        odom = OdometrySeries(pose.t_ns, "pose", pose=pose, what=what, item="row")
        layout = "poses"
    else:
        raise DataFormatError(
            f"{path}: needs columns {c.v!r}, {c.w!r} (velocities) or {c.x!r}, {c.y!r} (poses) besides {c.t!r} "
            f"(data.columns.*); its columns: {list(frame.columns)}")
    truth = None
    if d.truth_file:
        tpath = Path(d.truth_file)
        tframe = _table(tpath)
        if not _has(tframe, c.t, c.x, c.y):
            raise DataFormatError(f"{tpath}: ground truth needs columns {c.t!r}, {c.x!r}, {c.y!r}; "
                                  f"its columns: {list(tframe.columns)}")
        truth = _poses(tframe, tpath, d, f"CSV {tpath.name} (ground truth)")
    meta = {"source": "csv", "file": str(path.resolve()), "layout": layout, "twist_rule": d.twist_rule,
            "truth_file": str(Path(d.truth_file).resolve()) if d.truth_file else None}
    return build_drive(odom, truth, name=name or f"csv/{path.stem}", twist_rule=d.twist_rule, max_gap=d.max_gap_s,
                       meta=meta, truth_max_gap=d.truth_max_gap_s)


def check_csv(cfg: Any) -> None:
    """Check the ``data.*`` settings of ``data=csv`` before any stage runs.

    The file (and truth file) must exist, the column names be distinct and non-empty, the time
    unit, integration rule and gap limit valid. Raises :class:`ConfigError` naming the key and
    value. A no-op unless ``csv`` is among ``data.sources`` and ``generate`` runs.
    """
    d = cfg.data
    if "csv" not in d.sources or "generate" not in cfg.stages:
        return
    if not d.file:
        raise ConfigError("data.file is not set: pass data.file=<table.csv> (columns t, v, w or t, x, y[, heading])")
    for key in ("file", "truth_file"):
        value = getattr(d, key)
        if value and not Path(value).is_file():
            raise ConfigError(f"data.{key}={value}: file not found")
    names = {k: getattr(d.columns, k) for k in ("t", "v", "w", "x", "y", "heading")}
    for key, value in names.items():
        if not isinstance(value, str) or not value.strip():
            raise ConfigError(f"data.columns.{key}={value!r}: give a column name")
    if len(set(names.values())) != len(names):
        raise ConfigError(f"data.columns={names}: every column needs its own name")
    if d.time_unit not in TIME_UNITS:
        raise ConfigError(f"data.time_unit={d.time_unit!r}: choose one of {list(TIME_UNITS)}")
    if d.twist_rule not in TWIST_RULES:
        raise ConfigError(f"data.twist_rule={d.twist_rule!r}: choose one of {list(TWIST_RULES)}")
    check_gap(d.max_gap_s)
    check_gap(d.truth_max_gap_s, "data.truth_max_gap_s")
