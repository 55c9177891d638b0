"""``python -m pipeline.logs compare RUN_A RUN_B [...] [--drive NAME] -o OUT.rrd``: runs side by side.

Writes one Rerun recording (application id :data:`APPLICATION_ID`) of one drive: its ground
truth and the estimate of every model of every run (``<run label>/multi``, ``<run
label>/single``), with each estimate's position error over time, so that two sweep trials or
two parameter sets can be looked at in one view.

What is read from each run folder:

* ``estimates/index.csv`` and the estimates it lists (``estimates/<model>/<dataset>/<drive>.parquet``,
  one row per pose) - written by the track stage of every run, whatever ``logs`` says;
* the drive file the index names (its poses are the ground truth), cut to the run's
  ``data.max_steps`` (``config.yaml``), as the score stage does; runs that tracked different
  numbers of its steps are compared on the steps they all hold (a note says so);
* ``.hydra/overrides.yaml`` (else the ``overrides`` of ``status.json``): the Hydra overrides.

A run is labelled by its folder (a sweep job ``<sweep folder>/<job>``) and the overrides that
differ between the runs compared (``hydra.*`` left out); a key a run does not override is shown
with the value that run used (its ``config.yaml``, or the group option of ``.hydra/hydra.yaml``).

Entities (timeline ``step`` = steps completed; positions in metres in the drive's local frame:
x east, y north, origin at the drive's first true pose, as in ``run.rrd``):

* ``/world/view`` (static) - the y-flip that puts north up (:data:`pipeline.logs.rerun_sink.FLIP`);
* ``/world/view/truth/path`` (static), ``/world/view/truth/position`` (per step);
* ``/world/view/estimate/<run label>/<model>/path`` (static) and ``.../position`` (per step);
* ``/error/<run label>/<model>`` - ``|estimate - truth|`` (m), per step;
* ``/runs`` (static) - each run: folder, status, command, overrides, errors.

Colours: the truth is grey, the estimates take :data:`PALETTE` in turn; every colour has a
contrast ratio of at least :data:`MIN_CONTRAST` with both a white and Rerun's dark background
(:func:`contrast`). A user error (not a run folder, fewer than two runs, no drive in common,
a ``--drive`` a run does not hold, the same drive with other poses) is a :class:`StageError`.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import rerun as rr
import rerun.blueprint as rrb
import yaml
from numpy.typing import NDArray

from mcan.errors import MCANError
from mcan.io import read_drive
from pipeline.errors import StageError
from pipeline.logs.rerun_sink import FLIP
from pipeline.records.layout import TRACK_INDEX
from pipeline.records.status import read_status
from pipeline.sources.stamped import covered_poses, reference_of

__all__ = ["APPLICATION_ID", "PALETTE", "TRUTH_COLOR", "Estimate", "Run", "compare", "contrast",
           "differing_overrides", "entity", "error_summary", "read_run"]

#: Application id of comparison recordings (their layout is kept apart from the runs' ``mcan_*``).
APPLICATION_ID = "mcan_compare"
#: Colour of the ground truth.
TRUTH_COLOR = (128, 128, 128)
#: Colours of the estimates, in turn (Okabe-Ito hues and others of middle lightness).
PALETTE = ((213, 94, 0), (0, 114, 178), (0, 158, 115), (204, 121, 167), (148, 103, 189), (170, 120, 0),
           (200, 50, 150), (0, 140, 160))
#: The backgrounds the colours must be readable on: white (light theme), Rerun's dark panels.
BACKGROUNDS = {"light": (255, 255, 255), "dark": (13, 16, 17)}
#: Least WCAG contrast ratio of every colour with each background (3 = large text / graphics).
MIN_CONTRAST = 3.0
#: Override keys that never tell runs apart (output folders, the sweeper, the launcher).
_IGNORED = ("hydra.", "hydra/")


def contrast(a: Sequence[int], b: Sequence[int]) -> float:
    """WCAG 2 contrast ratio of two sRGB colours (1 to 21)."""
    def lum(c: Sequence[int]) -> float:
        lin = [v / 12.92 if v <= 0.04045 else ((v + 0.055) / 1.055) ** 2.4 for v in (x / 255.0 for x in c)]
        return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]

    hi, lo = sorted((lum(a), lum(b)), reverse=True)
    return (hi + 0.05) / (lo + 0.05)


@dataclass(frozen=True)
class Run:
    """A run folder as the comparison reads it.

    Attributes
    ----------
    folder:
        The run folder.
    name:
        Its short name: the folder's name, or ``<sweep folder>/<job>`` for a sweep job.
    overrides:
        Its Hydra overrides (``key=value``), as given.
    index:
        ``estimates/index.csv`` (every model and drive the run tracked).
    base:
        The folder the index's paths start from.
    config:
        The run's resolved configuration (``config.yaml``; empty when absent).
    choices:
        The config group options of the run (``.hydra/hydra.yaml``: ``model: both``, ...).
    status:
        Its ``status.json`` (empty when absent).
    """

    folder: Path
    name: str
    overrides: tuple[str, ...]
    index: pd.DataFrame
    base: Path
    config: dict[str, Any]
    choices: dict[str, Any]
    status: dict[str, Any]

    @property
    def drives(self) -> list[str]:
        """The drives of the run, in index order."""
        return list(dict.fromkeys(self.index.drive.astype(str)))


@dataclass(frozen=True)
class Estimate:
    """One model's estimate of the compared drive in one run: positions (local frame, m) and
    ``error = |estimate - truth|`` (m; NaN at poses the ground truth does not cover)."""

    run: Run
    run_label: str
    model: str
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    error: NDArray[np.float64]

    @property
    def label(self) -> str:
        """``<run label>/<model>``: the name of the estimate in the recording."""
        return f"{self.run_label}/{self.model}"


def _yaml(path: Path) -> Any:
    try:
        return yaml.safe_load(path.read_text()) if path.is_file() else None
    except (OSError, yaml.YAMLError) as exc:
        raise StageError(f"{path}: not readable YAML ({str(exc).splitlines()[0]})") from exc


def _not_a_run(folder: Path) -> StageError:
    jobs = sorted(p.name for p in folder.iterdir() if (p / TRACK_INDEX).is_file()) if folder.is_dir() else []
    if jobs:
        return StageError(f"{folder} is a sweep folder, not a run: give its job folders "
                          f"({', '.join(str(folder / j) for j in jobs[:3])}{', ...' if len(jobs) > 3 else ''})")
    what = "no such folder" if not folder.exists() else f"no {TRACK_INDEX}: its track stage did not run"
    return StageError(f"{folder} is not a run folder ({what})")


def read_run(folder: str | os.PathLike[str]) -> Run:
    """The run in ``folder`` (its track index may be in the run given as its ``input``)."""
    folder = Path(folder)
    config = _yaml(folder / "config.yaml")
    config = config if isinstance(config, dict) else {}
    idx = folder / TRACK_INDEX
    if not idx.is_file() and config.get("input"):
        idx = Path(str(config["input"])) / TRACK_INDEX
    if not idx.is_file():
        raise _not_a_run(folder)
    try:
        index = pd.read_csv(idx, keep_default_na=False, dtype={"drive": str, "model": str})
    except (OSError, ValueError) as exc:
        raise StageError(f"{idx}: not a readable track index ({exc})") from exc
    missing = {"model", "drive", "drive_file", "estimates", "status"} - set(index.columns)
    if missing:
        raise StageError(f"{idx}: not a track index (no column {', '.join(sorted(missing))})")
    status = read_status(folder) or {}
    ov = _yaml(folder / ".hydra" / "overrides.yaml")
    overrides = tuple(str(o) for o in (ov if isinstance(ov, list) else status.get("overrides") or []))
    choices: Any = _yaml(folder / ".hydra" / "hydra.yaml")
    for key in ("hydra", "runtime", "choices"):
        choices = choices.get(key) if isinstance(choices, dict) else None
    resolved = folder.resolve()
    job = resolved.name.isdigit() and (resolved.parent / "multirun.yaml").is_file()
    name = f"{resolved.parent.name}/{resolved.name}" if job else resolved.name
    return Run(folder=folder, name=name, overrides=overrides, index=index, base=idx.parent.parent,
               config=config, choices=dict(choices or {}), status=status)


# --------------------------------------------------------------------------------------------
# labels: the overrides that differ
# --------------------------------------------------------------------------------------------
def _split(override: str) -> tuple[str, str]:
    key, _, value = override.partition("=")
    return key.lstrip("+~"), value


def _used_value(run: Run, key: str) -> Any:
    """What ``run`` used for ``key`` it did not override: its group option or its config's value."""
    if key in run.choices:
        return run.choices[key]
    node: Any = run.config
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return "(not set)"
        node = node[part]
    return node


def _value(text: str) -> Any:
    """An override's value as YAML reads it (``False`` and ``false``, ``0.30`` and ``0.3`` are one)."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _same(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _shown(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, default=str)


def differing_overrides(runs: Sequence[Run]) -> list[list[str]]:
    """Per run, ``key=value`` for every override key whose value differs between ``runs`` (a key
    a run does not override shows the value it used), in the order the keys first appear."""
    given = [dict(_split(o) for o in r.overrides) for r in runs]
    keys = [k for k in dict.fromkeys(k for g in given for k in g) if not k.startswith(_IGNORED)]
    shown = [{k: g[k] if k in g else _shown(_used_value(r, k)) for k in keys} for r, g in zip(runs, given, strict=True)]
    same = [{k: _same(_value(g[k]) if k in g else _used_value(r, k)) for k in keys}
            for r, g in zip(runs, given, strict=True)]
    differ = [k for k in keys if len({v[k] for v in same}) > 1]
    return [[f"{k}={v[k]}" for k in differ] for v in shown]


def _labels(runs: Sequence[Run]) -> list[str]:
    """``<name> (<differing overrides>)`` per run; names made unique by their parent folders."""
    names = [r.name for r in runs]
    depth = 1
    while len(set(names)) < len(names) and depth < 8:
        depth += 1
        names = ["/".join(r.folder.resolve().parts[-depth:]) for r in runs]
    return [f"{n} ({', '.join(d)})" if d else n for n, d in zip(names, differing_overrides(runs), strict=True)]


# --------------------------------------------------------------------------------------------
# the drive and the estimates
# --------------------------------------------------------------------------------------------
def choose_drive(runs: Sequence[Run], drive: str | None) -> str:
    """``drive`` when every run holds it, else (``None``) the first drive all runs hold."""
    if drive is not None:
        for r in runs:
            if drive not in r.drives:
                raise StageError(f"--drive {drive}: not in run {r.folder} (its drives: {', '.join(r.drives)})")
        return drive
    shared = [d for d in runs[0].drives if all(d in r.drives for r in runs[1:])]
    if not shared:
        held = "; ".join(f"{r.folder}: {', '.join(r.drives[:4])}{' ...' if len(r.drives) > 4 else ''}"
                         for r in runs)
        raise StageError(f"the runs share no drive ({held})")
    return shared[0]


def _truth(run: Run, rows: pd.DataFrame) -> tuple[NDArray[np.float64], NDArray[np.bool_] | None, str]:
    """The reference positions (drive coordinates, m) of the drive in ``rows`` as ``run`` scored
    it, which poses its ground truth covers (``None``: all), and what it is (``ground truth``)."""
    path = run.base / str(rows.drive_file.iloc[0])
    try:
        d = read_drive(path)
    except MCANError as exc:
        raise StageError(f"run {run.folder}: {exc}") from exc
    max_steps = (run.config.get("data") or {}).get("max_steps")
    if max_steps:
        d = d.head(int(max_steps))
    return np.column_stack((d.x, d.y)), covered_poses(d), reference_of(d)


def _estimates(run: Run, rows: pd.DataFrame, truth: NDArray[np.float64]) -> list[tuple[str, NDArray[np.float64]]]:
    """``(model, positions)`` of every model that tracked the drive (``status ok``)."""
    out = []
    for rec in rows[rows.status == "ok"].itertuples():
        path = run.base / str(rec.estimates)
        try:
            est = pd.read_parquet(path, columns=["x", "y"]).to_numpy(np.float64)
        except (OSError, ValueError) as exc:
            raise StageError(f"run {run.folder}: estimates {path} not readable ({exc})") from exc
        if est.shape != truth.shape or not np.isfinite(est).all():
            raise StageError(f"run {run.folder}: {path} holds {len(est)} poses (finite: {np.isfinite(est).all()}), "
                             f"its drive {len(truth)}")
        out.append((str(rec.model), est))
    return out


def load_estimates(runs: Sequence[Run], drive: str) -> tuple[NDArray[np.float64], list[Estimate], list[str]]:
    """The truth of ``drive`` (local frame: origin at its first pose), every estimate of it, and
    notes: a model left out (a network collapse leaves no estimate), a truth that is not one,
    runs that tracked different numbers of its steps (compared on the steps they share)."""
    labels = _labels(runs)
    rows = [run.index[run.index.drive.astype(str) == drive] for run in runs]
    truths = [_truth(run, r) for run, r in zip(runs, rows, strict=True)]
    n = min(len(t) for t, _, _ in truths)  # poses every run holds (data.max_steps may differ)
    truth0, covered, reference = truths[0][0][:n], truths[0][1], truths[0][2]
    covered = None if covered is None else covered[:n]
    origin = truth0[0].copy()
    notes = []
    if reference != "ground truth":
        notes.append(f"drive {drive} has no ground truth: the grey path is the {reference}")
    if covered is not None and not covered.all():
        notes.append(f"the ground truth covers {int(covered.sum())} of the {covered.size} poses: "
                     "the errors are left out (NaN, a gap in the plot) elsewhere")
    for run, (truth, _, _) in zip(runs[1:], truths[1:], strict=True):
        if not np.allclose(truth[:n], truth0, rtol=0.0, atol=1e-6):
            raise StageError(f"drive {drive} of run {run.folder} is not the drive of run {runs[0].folder} "
                             "(other poses: other data)")
    lengths = sorted({len(t) - 1 for t, _, _ in truths})
    if len(lengths) > 1:
        notes.append(f"the runs tracked {' or '.join(map(str, lengths))} steps of drive {drive} "
                     f"(data.max_steps): compared on the first {n - 1}")
    out = []
    for run, label, r, (truth, _, _) in zip(runs, labels, rows, truths, strict=True):
        for rec in r[r.status != "ok"].itertuples():
            notes.append(f"{label}/{rec.model}: no estimate (status {rec.status}, step {rec.failed_step})")
        for model, est in _estimates(run, r, truth):
            est = est[:n]
            err = np.hypot(*(est - truth0).T)
            if covered is not None:
                err = np.where(covered, err, np.nan)
            out.append(Estimate(run=run, run_label=label, model=model, x=est[:, 0] - origin[0],
                                y=est[:, 1] - origin[1], error=err))
    if not out:
        raise StageError(f"no run has an estimate of drive {drive} (every model's status: "
                         f"{', '.join(notes)})")
    return truth0 - origin, out, notes


# --------------------------------------------------------------------------------------------
# the recording
# --------------------------------------------------------------------------------------------
def _part(text: str) -> str:
    return str(rr.escape_entity_path_part(text))


def entity(est: Estimate) -> str:
    """Entity path of ``est``'s run and model under ``/world/view/estimate`` and ``/error``."""
    return f"{_part(est.run_label)}/{_part(est.model)}"


def blueprint(truth: NDArray[np.float64], estimates: Sequence[Estimate]) -> rrb.Blueprint:
    """The layout: the trajectories (north up, metres, fitted to every path) beside the position
    error of every estimate over time (legend on) and the run descriptions."""
    xy = np.vstack([truth, *(np.column_stack((e.x, e.y)) for e in estimates)])
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    pad = 0.05 * max(float((hi - lo).max()), 1.0)
    bounds = rrb.VisualBounds2D(x_range=[lo[0] - pad, hi[0] + pad], y_range=[-hi[1] - pad, -lo[1] + pad])
    traj = rrb.Spatial2DView(origin="/world", name="trajectories (m, north up): truth grey", visual_bounds=bounds)
    errors = rrb.TimeSeriesView(origin="/error", name="position error (m)", plot_legend=rrb.PlotLegend(visible=True))
    runs = rrb.TextDocumentView(origin="/runs", name="runs")
    return rrb.Blueprint(rrb.Horizontal(traj, rrb.Vertical(errors, runs, row_shares=[3, 2]), column_shares=[3, 2]),
                         rrb.TimePanel(timeline="step", state="collapsed"), collapse_panels=True)


def error_summary(e: Estimate) -> str:
    """``mean error ... m, max ... m, final ... m`` of ``e`` (over the poses its truth covers)."""
    err = e.error[np.isfinite(e.error)]
    if err.size == 0:
        return "no pose covered by the ground truth"
    return f"mean error {err.mean():.3f} m, max {err.max():.3f} m, last {err[-1]:.3f} m"


def runs_document(drive: str, estimates: Sequence[Estimate], notes: Sequence[str]) -> str:
    """Markdown description of the runs compared (``/runs``)."""
    lines = [f"# MCAN comparison: drive {drive}", ""]
    seen: set[int] = set()
    for e in estimates:
        r = e.run
        if id(r) not in seen:
            seen.add(id(r))
            git = r.status.get("git") or {}
            lines += [f"## {e.run_label}", "", f"- **folder**: {r.folder.resolve()}",
                      f"- **status**: {r.status.get('status', 'unknown')}",
                      f"- **command**: `{r.status.get('command', '')}`",
                      f"- **git commit**: {git.get('commit')}{' (dirty)' if git.get('dirty') else ''}",
                      f"- **overrides**: {', '.join(r.overrides) or '(none)'}", ""]
        lines.append(f"- **{e.model}**: {error_summary(e)}")
    lines += ["", *(f"- {n}" for n in notes)]
    return "\n".join(lines)


def _write(out: Path, drive: str, truth: NDArray[np.float64], estimates: Sequence[Estimate],
           notes: Sequence[str]) -> None:
    """Write the recording to ``out`` (through a temporary sibling: an error keeps an older file whole)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    try:
        _record(tmp, drive, truth, estimates, notes)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)


def _record(path: Path, drive: str, truth: NDArray[np.float64], estimates: Sequence[Estimate],
            notes: Sequence[str]) -> None:
    """The recording itself, saved to ``path``."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"compare:{drive}:{uuid.uuid4().hex[:12]}")
    try:
        rec.save(path, default_blueprint=blueprint(truth, estimates))
        rec.set_log_time_enabled(False)
        rec.send_recording_name(f"MCAN compare {drive}")
        steps = [rr.TimeColumn("step", sequence=np.arange(len(truth)))]
        rec.log("/runs", rr.TextDocument(runs_document(drive, estimates, notes), media_type=rr.MediaType.MARKDOWN),
                static=True)
        rec.log("/world/view", rr.Transform3D(scale=FLIP), static=True)
        rec.log("/world/view/truth/path", rr.LineStrips2D([truth], colors=[TRUTH_COLOR], radii=[-4.0],
                                                         draw_order=10.0, labels=["truth"], show_labels=False),
                static=True)
        rec.log("/world/view/truth/position", rr.Points2D.from_fields(colors=[TRUTH_COLOR], radii=[-7.0],
                                                                      draw_order=30.0), static=True)
        rec.send_columns("/world/view/truth/position", steps, rr.Points2D.columns(positions=truth))
        for i, e in enumerate(estimates):
            color, xy = PALETTE[i % len(PALETTE)], np.column_stack((e.x, e.y))
            where = f"/world/view/estimate/{entity(e)}"
            rec.log(f"{where}/path", rr.LineStrips2D([xy], colors=[color], radii=[-1.5], draw_order=20.0,
                                                     labels=[e.label], show_labels=False), static=True)
            rec.log(f"{where}/position", rr.Points2D.from_fields(colors=[color], radii=[-6.0], draw_order=31.0 + i,
                                                                labels=[e.label], show_labels=False), static=True)
            rec.send_columns(f"{where}/position", steps, rr.Points2D.columns(positions=xy))
            rec.log(f"/error/{entity(e)}", rr.SeriesLines(names=[e.label], colors=[color], widths=[2.0]), static=True)
            rec.send_columns(f"/error/{entity(e)}", steps, rr.Scalars.columns(scalars=e.error))
        rec.flush()
    finally:
        rec.disconnect()


def compare(folders: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
            drive: str | None = None) -> tuple[str, list[Estimate], list[str]]:
    """Write the comparison of ``folders``' runs on ``drive`` (default: the first drive they
    share) to ``out``; returns the drive, the estimates and a note per model left out."""
    if len(folders) < 2:
        raise StageError(f"compare needs two run folders or more, got {len(folders)}")
    out = Path(out)
    if out.suffix != ".rrd":
        raise StageError(f"-o {out}: the output must be an .rrd file")
    resolved = [Path(f).resolve() for f in folders]
    for i, f in enumerate(resolved):
        if f in resolved[:i]:
            raise StageError(f"run folder {folders[i]} is given twice")
    runs = [read_run(f) for f in folders]
    name = choose_drive(runs, drive)
    truth, estimates, notes = load_estimates(runs, name)
    try:
        _write(out, name, truth, estimates, notes)
    except OSError as exc:
        raise StageError(f"cannot write {out}: {exc.strerror or exc}") from exc
    return name, estimates, notes
