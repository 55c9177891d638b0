"""Experiment tracking: every run and every sweep job is an MLflow run.

``tracking.uri`` chooses the store: ``sqlite:///outputs/mlflow.db`` (the default, a local file,
no server, offline), ``http(s)://host:port`` (a shared MLflow server); ``tracking=off`` records
nothing. What one run puts on record:

- params: the resolved config flattened to dot keys (``network.sheet.gamma``);
- metrics: ``<dataset>/<model>/<metric>`` per data set and model from ``metrics.json`` (paper
  ATE/m mean and std, ATE, max error, failed and path counts), ``objective`` and
  ``time/<stage>_s`` from ``timings.json``;
- tags: ``experiment``, ``seed``, ``git_commit``, ``status`` (running, ok, failed,
  interrupted), ``error``, ``command``, ``overrides``, ``run_dir``, and which processes ran and
  recorded it (``host``, ``pid``, ``pid_started``, ``recorder_pid``, ``recorder_pid_started``);
  MLflow's own status is FINISHED, FAILED or KILLED, its start and end times those of
  ``status.json``;
- artifacts: report (``report.md`` and ``report.html``, the same with its figures embedded, which
  the MLflow UI shows), metrics, Table I, figures, network parameters, config and status files,
  and ``logs.txt`` listing the MCAP / Rerun run logs (the files themselves with
  ``tracking.log_files=true``).

Cost. Importing mlflow and opening its SQL store takes 1.5-2 s of CPU, more than a run may spend
on tracking. So :func:`start` hands the work to a helper process (``python -m
pipeline.records.mlflow_store helper``): it imports mlflow and opens the MLflow run while the stages
compute, and :meth:`Tracker.finish` sends it the outcome through a pipe and waits for the
files to be logged. If the pipeline process dies before it finishes (``kill -9``), the pipe
closes and the helper records the run as KILLED. If both die, the run stays RUNNING until the
store is next opened here (by the next run's helper or ``make ui``): :func:`mark_stale` closes
it as KILLED once neither of its processes runs on this host.

A sweep is one parent run with one child run per job: :class:`SweepTracking` (registered in
``conf/config.yaml`` as ``hydra.callbacks.tracking``) opens the parent in ``on_multirun_start``
and writes its id to ``<sweep folder>/tracking.json``; each job reads it there, whatever
process or node it runs in (joblib workers, Ray, SLURM on a shared file system). Each run
folder gets its own ``tracking.json`` (store, experiment, run id, link) and ``tracking.log``
(the helper's messages).
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import select
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlparse

from hydra.experimental.callback import Callback

if TYPE_CHECKING:
    from omegaconf import DictConfig

    from pipeline.config.schema import Config
    from pipeline.records.status import RunRecord

log = logging.getLogger("pipeline.tracking")

__all__ = ["RECORD", "SweepTracking", "Tracker", "check_tracking", "flat_params", "resolve_uri", "start",
           "store_lock"]

RECORD = "tracking.json"  # in a run folder: its MLflow run; in a sweep folder: the parent run
HELPER_LOG = "tracking.log"
SCHEMES = ("sqlite", "http", "https")
MLFLOW_STATUS = {"ok": "FINISHED", "failed": "FAILED", "interrupted": "KILLED"}
#: Per data set and model, from ``metrics.json``'s summary.
SUMMARY_METRICS = ("paper_ate_per_m_mean", "paper_ate_per_m_std", "ate_mean", "max_error_mean", "n_failed",
                   "n_paths")
#: Run-folder files logged as artifacts (when present), then the globbed ones.
RUN_FILES = ("config.yaml", "status.json", "timings.json", "report.md", "metrics.csv", "metrics.json", "table1.md",
             "table1.csv", "params/network.yaml", "data/index.csv", "tune/tuned_network.yaml", "tune/ga_history.csv",
             "run.log")
RUN_GLOBS = ("figures/*.png", "tune/*.png", "data/*/map.png", ".hydra/*.yaml")
SWEEP_FILES = ("summary.csv", "multirun.yaml", "optimization_results.yaml")
LOG_GLOBS = ("logs/**/*.mcap", "logs/**/*.rrd")
LOG_SUFFIXES = tuple(Path(g).suffix for g in LOG_GLOBS)  # the run logs: uploaded as they are
LOCAL_UI = "http://127.0.0.1:5000"  # where `make ui` serves a local store
#: Tag of a new experiment: a model-training one (``mlflow.experimentKind``, which MLflow 3 UIs read;
#: 3.16's UI picks its view by the URL below instead, see docs/tracking.md).
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}
#: MLflow 3.16's UI shows an experiment as model training (runs table) with this query, else as GenAI.
UI_VIEW = "workflowType=machine_learning"
#: Environment of the helper and of ``make ui``: no usage reports sent by MLflow (offline, private),
#: no library warnings in the helper's log.
QUIET_ENV = {"MLFLOW_DISABLE_TELEMETRY": "true", "DO_NOT_TRACK": "1", "PYTHONWARNINGS": "ignore"}
_NO_FINISH = {
    "run": "the process that ran it ended without reporting how it ended (killed?)",
    "sweep": "the sweep stopped before its end (interrupted, or the sweeper gave up; see summary.csv)",
}


# --- configuration -------------------------------------------------------------------------


def sqlite_file(uri: str) -> str:
    """The file of a ``sqlite:///<file>`` URI (relative to the working directory unless absolute)."""
    return uri[len("sqlite:///"):] if uri.startswith("sqlite:///") else ""


def resolve_uri(uri: str, base: Path | None = None) -> str:
    """``uri`` with a relative SQLite file made absolute against ``base`` (default: the working directory)."""
    path = sqlite_file(uri)
    if not path:
        return uri
    return "sqlite:///" + str(((base or Path.cwd()) / path).resolve())


def artifact_root(uri: str) -> str | None:
    """Where a local store keeps its artifacts: ``mlartifacts/`` beside the database file (a server decides itself)."""
    path = sqlite_file(uri)
    return (Path(path).parent / "mlartifacts").as_uri() if path and Path(path).is_absolute() else None


def ui_url(base: str, experiment_id: str, run_id: str | None = None) -> str:
    """The MLflow UI page of an experiment's runs table (or of one run) under ``base``, in the model-training view."""
    page = f"runs/{run_id}" if run_id else "runs"
    return f"{base.rstrip('/')}/#/experiments/{experiment_id}/{page}?{UI_VIEW}"


def _epoch_ms(iso: str | None = None) -> int:
    """ms since the epoch of an ISO time (``status.json``'s ``started``, ``ended``); now when None or unreadable."""
    from datetime import datetime

    if iso:
        with contextlib.suppress(TypeError, ValueError):
            return round(datetime.fromisoformat(iso).timestamp() * 1000)
    return round(time.time() * 1000)


def check_tracking(cfg: Config) -> None:
    """The ``tracking`` settings: a store URI MLflow can use, a writable file or a server that answers."""
    from mcan.errors import ConfigError

    t = cfg.tracking
    if not t.enabled:
        return
    if not t.experiment.strip():
        raise ConfigError("tracking.experiment is empty: name the MLflow experiment (default: mcan)")
    if not (isinstance(t.timeout_s, int | float) and math.isfinite(t.timeout_s) and t.timeout_s > 0):
        raise ConfigError(f"tracking.timeout_s={t.timeout_s!r}: must be a number > 0 (seconds)")
    if not (isinstance(t.wait_s, int | float) and math.isfinite(t.wait_s) and t.wait_s >= 0):
        raise ConfigError(f"tracking.wait_s={t.wait_s!r}: must be a number >= 0 (seconds)")
    scheme = urlparse(t.uri).scheme
    if scheme not in SCHEMES:
        raise ConfigError(f"tracking.uri={t.uri}: unsupported scheme {scheme or '(none)'!r}; use "
                          "sqlite:///<file> (a local store) or http(s)://host:port (an MLflow server), or tracking=off")
    if scheme == "sqlite":
        _check_sqlite(t.uri)
    else:
        _check_server(t.uri)


def _check_sqlite(uri: str) -> None:
    from mcan.errors import ConfigError

    path = sqlite_file(uri)
    if not path or path.endswith("/"):
        raise ConfigError(f"tracking.uri={uri}: names no database file (write sqlite:///outputs/mlflow.db)")
    db = Path(path)
    if db.is_dir():
        raise ConfigError(f"tracking.uri={uri}: {db} is a folder, not a database file")
    folder = next(p for p in [db.parent, *db.parent.parents] if p.exists() or p == Path(p.anchor))
    if not folder.is_dir() or not os.access(folder, os.W_OK):
        raise ConfigError(f"tracking.uri={uri}: cannot create {db} ({folder} is not a writable folder)")


def _check_server(uri: str) -> None:
    """An MLflow server answers ``GET <uri>/health``."""
    import urllib.error
    import urllib.request

    from mcan.errors import ConfigError

    parts = urlparse(uri)
    if not parts.hostname:
        raise ConfigError(f"tracking.uri={uri}: names no host (write http://host:5000)")
    try:
        with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=5) as reply:
            ok = reply.status == 200
    except (urllib.error.URLError, OSError, ValueError) as exc:
        reason = getattr(exc, "reason", exc)
        raise ConfigError(f"tracking.uri={uri}: no MLflow server answers ({reason}); start one, "
                          "or use the local store (tracking=local) or tracking=off") from exc
    if not ok:
        raise ConfigError(f"tracking.uri={uri}: {uri}/health did not answer 200; is it an MLflow server?")


# --- what a run puts on record -------------------------------------------------------------


def flat_params(cfg: Config | DictConfig) -> dict[str, str]:
    """The resolved config as ``{dot.key: value}``; values as one would write them in an override."""
    from omegaconf import DictConfig, OmegaConf, open_dict

    node = cfg.copy() if isinstance(cfg, DictConfig) else OmegaConf.structured(cfg)
    if "hydra" in node:  # a sweep's config: Hydra's own settings are not the run's
        with open_dict(node):
            del node["hydra"]
    plain = OmegaConf.to_container(node, resolve=True, throw_on_missing=False)
    assert isinstance(plain, dict)
    return dict(_flatten(plain, ""))


def _flatten(obj: Any, prefix: str) -> Iterator[tuple[str, str]]:
    if isinstance(obj, dict) and obj:
        for key, val in obj.items():
            yield from _flatten(val, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(obj, list) and any(isinstance(v, dict | list) for v in obj):
        for i, val in enumerate(obj):
            yield from _flatten(val, f"{prefix}.{i}")
    else:
        yield prefix, obj if isinstance(obj, str) else json.dumps(obj)


def _metric_key(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-. " else "_" for c in str(name))


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_metrics(run_dir: Path, objective: float | None = None) -> dict[str, float]:
    """Metrics of a finished run folder: ``metrics.json`` per data set and model, ``timings.json``."""
    out: dict[str, float] = {}
    metrics = _read_json(run_dir / "metrics.json") or {}
    if objective is None:
        objective = (metrics.get("objective") or {}).get("paper_ate_per_m_mean")
    if objective is not None and math.isfinite(objective):
        out["objective"] = float(objective)
    for row in metrics.get("summary", []):
        for key in SUMMARY_METRICS:
            if row.get(key) is not None:
                out[f"{_metric_key(row['dataset'])}/{_metric_key(row['model'])}/{key}"] = float(row[key])
    timings = _read_json(run_dir / "timings.json") or {}
    for stage, seconds in (timings.get("stages") or {}).items():
        out[f"time/{_metric_key(stage)}_s"] = float(seconds)
    if timings.get("total_s") is not None:
        out["time/total_s"] = float(timings["total_s"])
    return out


def sweep_metrics(sweep_dir: Path) -> dict[str, float]:
    """Job count, failed jobs and the best objective from the sweep's ``summary.csv``."""
    import csv

    try:
        with (sweep_dir / "summary.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError:
        return {}
    values = [float(r["objective"]) for r in rows if r.get("status") == "ok" and r.get("objective")]
    out = {"n_jobs": float(len(rows)), "n_failed": float(sum(r.get("status") != "ok" for r in rows))}
    finite = [v for v in values if math.isfinite(v)]
    if finite:
        out["best_objective"] = min(finite)
    return out


def run_artifacts(folder: Path, kind: str, log_files: bool) -> list[tuple[Path, str | None]]:
    """``(file, artifact folder)`` pairs to upload from a run or sweep folder (relative layout kept)."""
    names = SWEEP_FILES if kind == "sweep" else RUN_FILES
    files = [folder / n for n in names]
    if kind != "sweep":
        files += sorted(p for g in RUN_GLOBS for p in folder.glob(g))
        if log_files:
            files += sorted(p for g in LOG_GLOBS for p in folder.glob(g))
    out: list[tuple[Path, str | None]] = []
    for path in files:
        if path.is_file():
            rel = path.parent.relative_to(folder).as_posix().lstrip(".")
            out.append((path, rel or None))
    return out


#: Style of ``report.html``: bordered tables, figures no wider than the page.
REPORT_CSS = ("body{font-family:sans-serif;margin:1em}table{border-collapse:collapse;margin:0.5em 0}"
              "th,td{border:1px solid #ccc;padding:2px 8px;text-align:right}img{max-width:100%;display:block}")
REPORT_EMBED_MAX = 20 * 2**20  # bytes of figures embedded in report.html; past it they stay links


def report_html(run_dir: Path) -> str | None:
    """``report.md`` as one HTML page with its figures embedded as ``data:`` URIs; None without a report.

    MLflow 3.16's UI shows a markdown artifact's relative images as their links, not as images,
    and an HTML artifact in a sandboxed frame of its own, where only embedded images load. A
    figure that is not a file inside the run folder, or past :data:`REPORT_EMBED_MAX` bytes of
    figures, stays a link.
    """
    import base64
    import html
    import mimetypes
    from urllib.parse import unquote

    from markdown_it import MarkdownIt  # a dependency of rich

    try:
        text = (run_dir / "report.md").read_text()
    except (OSError, UnicodeDecodeError):
        return None
    md = MarkdownIt("commonmark", {"html": False}).enable("table")
    tokens = md.parse(text)
    root, embedded = run_dir.resolve(), 0
    for image in (c for t in tokens for c in t.children or [] if c.type == "image"):
        src = unquote(str(image.attrGet("src") or ""))
        path = (run_dir / src).resolve()
        if not src or ":" in src or not path.is_relative_to(root):
            continue
        try:
            data = path.read_bytes()
        except OSError:  # not there (or not a file): the link stays
            continue
        embedded += len(data)
        if embedded > REPORT_EMBED_MAX:
            break
        mime = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        image.attrSet("src", f"data:{mime};base64,{base64.b64encode(data).decode()}")
    return (f'<!DOCTYPE html>\n<html><head><meta charset="utf-8"><title>{html.escape(run_dir.name)}</title>'
            f"<style>{REPORT_CSS}</style></head><body>\n{md.renderer.render(tokens, md.options, {})}</body></html>\n")


def log_paths(run_dir: Path) -> list[str]:
    """Absolute paths of the run's MCAP / Rerun logs."""
    return [str(p.resolve()) for g in LOG_GLOBS for p in sorted(run_dir.glob(g))]


# --- the helper process --------------------------------------------------------------------


class _Recording:
    """One MLflow run, opened and closed by the helper process."""

    def __init__(self, msg: dict[str, Any]) -> None:
        from mlflow.tracking import MlflowClient

        self.msg = msg
        self.folder = Path(msg["dir"])
        with store_lock(msg["uri"]):  # the first client of a new database file creates its tables
            self.client = MlflowClient(tracking_uri=msg["uri"])
            self.experiment_id = self._experiment(msg["experiment"], msg.get("artifact_root"))
        from pipeline.records.status import this_process

        me = this_process()  # the recorder: with the pipeline's process gone too, the run is stale
        tags = {**msg["tags"], "recorder_pid": str(me["pid"]), "recorder_pid_started": str(me["pid_started"])}
        if msg.get("parent_run_id"):
            tags["mlflow.parentRunId"] = msg["parent_run_id"]
        run = self.client.create_run(self.experiment_id, start_time=msg.get("start_ms"), run_name=msg["run_name"],
                                     tags=tags)
        self.run_id = run.info.run_id
        self._log_batch(params=msg["params"])
        base = msg["uri"] if msg["uri"].startswith("http") else LOCAL_UI
        self.record = {
            "uri": msg["uri"], "experiment": msg["experiment"], "experiment_id": self.experiment_id,
            "run_id": self.run_id, "parent_run_id": msg.get("parent_run_id"), "status": "RUNNING",
            "recorder_pid": me["pid"], "recorder_pid_started": me["pid_started"],
            "link": ui_url(base, self.experiment_id, self.run_id)}
        old = _read_json(self.folder / RECORD)  # the pipeline may have ended first (a loaded machine)
        _write_json(self.folder / RECORD, {**(old if isinstance(old, dict) else {}), **self.record})

    def _experiment(self, name: str, location: str | None) -> str:
        from mlflow.exceptions import MlflowException

        exp = self.client.get_experiment_by_name(name)
        if exp is None:
            try:
                return str(self.client.create_experiment(name, artifact_location=location, tags=EXPERIMENT_KIND))
            except MlflowException:  # created meanwhile by another run
                exp = self.client.get_experiment_by_name(name)
                if exp is None:
                    raise
        if exp.lifecycle_stage != "active":
            raise RuntimeError(f"MLflow experiment {name!r} is deleted in {self.msg['uri']}: restore it "
                               "(mlflow experiments restore) or choose tracking.experiment=<another name>")
        for key, value in EXPERIMENT_KIND.items():  # an experiment made before the tag was set, or by hand
            if key not in exp.tags:
                self.client.set_experiment_tag(exp.experiment_id, key, value)
        return str(exp.experiment_id)

    def _log_batch(self, params: dict[str, str] | None = None, metrics: dict[str, float] | None = None,
                   tags: dict[str, str] | None = None) -> None:
        """Params, metrics and tags in batches of MLflow's sizes (100 params or tags, 1000 metrics)."""
        from mlflow.entities import Metric, Param, RunTag

        now = int(time.time() * 1000)
        plist = [Param(k, v) for k, v in (params or {}).items()]
        mlist = [Metric(k, v, now, 0) for k, v in (metrics or {}).items()]
        tlist = [RunTag(k, v) for k, v in (tags or {}).items()]
        for i in range(max(len(plist) // 100, len(mlist) // 1000, len(tlist) // 100) + 1):  # one commit each
            self.client.log_batch(self.run_id, params=plist[100 * i:100 * (i + 1)],
                                  metrics=mlist[1000 * i:1000 * (i + 1)], tags=tlist[100 * i:100 * (i + 1)])

    def close(self, end: dict[str, Any]) -> None:
        kind = self.msg["kind"]
        status = end.get("status", "interrupted")
        metrics = sweep_metrics(self.folder) if kind == "sweep" else run_metrics(self.folder, end.get("objective"))
        tags = {"status": status}
        if end.get("error"):
            tags["error"] = end["error"][:8000]
            tags["mlflow.note.content"] = f"{status}: {end['error']}"[:8000]
        self._log_batch(metrics=metrics, tags=tags)
        with tempfile.TemporaryDirectory(prefix="mcan-record-") as tmp:
            for path, folder in run_artifacts(self.folder, kind, bool(self.msg.get("log_files"))):
                self.client.log_artifact(self.run_id, str(_as_now(path, Path(tmp), folder)), folder)
        if kind != "sweep":
            self.client.log_text(self.run_id, "\n".join(log_paths(self.folder)) + "\n", "logs.txt")
            page = report_html(self.folder)
            if page is not None:
                self.client.log_text(self.run_id, page, "report.html")
        if end.get("traceback"):
            self.client.log_text(self.run_id, end["traceback"], "error.txt")
        self.client.set_terminated(self.run_id, MLFLOW_STATUS.get(status, "KILLED"), end_time=end.get("end_ms"))
        old = _read_json(self.folder / RECORD)  # keep what the pipeline added meanwhile
        _write_json(self.folder / RECORD, {**(old if isinstance(old, dict) else {}), **self.record,
                                           "status": MLFLOW_STATUS.get(status, "KILLED")})


def _as_now(path: Path, into: Path, folder: str | None) -> Path:
    """The file to upload for ``path``: a copy of it as it is now, in ``into``, but for the run's
    ``.mcap``/``.rrd`` logs (finished before the run ends, and large).

    A file that grows while it is sent (``run.log``: the pipeline writes its last lines while the
    record closes) is sent with more bytes than its ``Content-Length`` says; a server then takes
    the excess for the start of the connection's next request and rejects that one ("400 ...
    Invalid HTTP request received").
    """
    if path.suffix in LOG_SUFFIXES:
        return path
    copy = into / (folder or "") / path.name
    copy.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(path, copy)
    return copy


@contextlib.contextmanager
def store_lock(uri: str) -> Iterator[None]:
    """An exclusive lock beside a SQLite store while it may be created (parallel first runs).

    Whoever opens a store that may not exist yet with MLflow's client takes it around the opening.
    """
    path = sqlite_file(uri)
    if not path:
        yield
        return
    import fcntl

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with Path(path + ".lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _pages(search: Any, *args: Any, **kwargs: Any) -> Iterator[Any]:
    """Every result of an MLflow ``search_*`` call, page after page."""
    token = None
    while True:
        page = search(*args, page_token=token, **kwargs)
        yield from page
        token = page.token
        if not token:
            return


def mark_stale(client: Any, keep: str | None = None) -> list[str]:
    """Close the RUNNING runs of the store whose two processes are gone from this host; their names.

    A run names the host, its pipeline process (tags ``pid``, ``pid_started``) and its recorder
    (``recorder_pid``, ``recorder_pid_started``); when neither runs any more (both killed: out of
    memory, a reboot, ``kill -9`` of both; or the recorder failed), nothing will close it. It is
    closed as KILLED with an ``error`` saying so, or, when the pipeline had reported how it ended
    (tag ``status`` not ``running``), with that outcome and a note that its record is incomplete.
    Runs of other hosts, runs without these tags and the run ``keep`` are left alone.
    """
    import socket

    from mlflow.entities import ViewType

    from pipeline.records.status import process_alive

    host = socket.gethostname()
    ids = [e.experiment_id for e in _pages(client.search_experiments, view_type=ViewType.ACTIVE_ONLY)]
    if not ids or "'" in host:
        return []
    closed = []
    for run in _pages(client.search_runs, ids, f"attributes.status = 'RUNNING' and tags.host = '{host}'"):
        tags = run.data.tags
        if run.info.run_id == keep or not (tags.get("pid") and tags.get("recorder_pid")):
            continue
        if any(process_alive({"host": host, "pid": tags[k], "pid_started": tags.get(f"{k}_started")}) is not False
               for k in ("pid", "recorder_pid")):
            continue
        _close_stale(client, run, host)
        closed.append(run.info.run_name or run.info.run_id)
    return closed


def _close_stale(client: Any, run: Any, host: str) -> None:
    """Close one run found by :func:`mark_stale`; end time: the end in its ``status.json``, else its last change."""
    from mlflow.entities import RunTag

    tags, run_id = run.data.tags, run.info.run_id
    gone = (f"its process (pid {tags['pid']}) and its recorder (pid {tags['recorder_pid']}) are gone from {host}, "
            "found when the store was next opened")
    outcome = tags.get("status", "running")
    if outcome == "running":  # how it ended was never reported
        why = f"killed without a record of how it ended: {gone}"
        new = {"status": "interrupted", "error": why, "mlflow.note.content": f"interrupted: {why}"}
    else:  # it ended, but its files or its end were not all logged (see tracking.log in its folder)
        new = {"mlflow.note.content": f"{outcome}; the record is incomplete: {gone}"}
    folder = Path(tags.get("run_dir") or "/nonexistent")
    status = _read_json(folder / "status.json")
    ended = status.get("ended") if isinstance(status, dict) else None
    stamps = [p.stat().st_mtime for p in (folder / "run.log", folder / "status.json") if p.is_file()]
    end_ms = _epoch_ms(ended) if ended else round(max(stamps) * 1000) if stamps else _epoch_ms()
    final = MLFLOW_STATUS.get(outcome, "KILLED")
    client.log_batch(run_id, tags=[RunTag(k, v[:8000]) for k, v in new.items()])
    client.set_terminated(run_id, final, end_time=max(end_ms, run.info.start_time))
    record = _read_json(folder / RECORD)
    if isinstance(record, dict) and record.get("run_id") == run_id:
        with contextlib.suppress(OSError):
            _write_json(folder / RECORD, {**record, "status": final})


def _write_json(path: Path, data: dict[str, Any]) -> None:
    from pipeline.records.files import write_text_atomic

    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def _while_running(rec: _Recording) -> None:
    """The helper's work while the stages compute: :func:`mark_stale`, and the import :func:`report_html` needs.

    A failure to close other runs is written to the helper's log, never this run's.
    """
    try:
        closed = mark_stale(rec.client, keep=rec.run_id)
    except Exception:  # other runs' records: a failure here is logged, never this run's
        traceback.print_exc()
    else:
        if closed:
            print(f"closed as KILLED, their processes gone from this host: {', '.join(closed)}", flush=True)
    if rec.msg["kind"] != "sweep":
        import markdown_it  # noqa: F401  (0.1-0.2 s: now, not in report_html at the end, which the run waits for)


def _helper() -> int:
    """Helper process: a start message on stdin opens the run, a finish message (or EOF) closes it.

    It forks at once and the process the pipeline started exits, so the pipeline never waits for
    it to end: past ``tracking.wait_s`` the record is completed here after the pipeline is gone.
    """
    if os.fork() > 0:
        os._exit(0)
    os.nice(10)  # the stages come first: the record may finish after them
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the pipeline, which reports it
    replies = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # anything printed goes to the helper's log, not into the replies

    def reply(**data: Any) -> None:
        with contextlib.suppress(OSError):
            replies.write(json.dumps(data) + "\n")

    def failed(exc: Exception, opened: bool) -> int:
        """Report a store failure in ``tracking.json``, then to the pipeline (which warns).

        ``opened``: the MLflow run was opened, so its record is there but incomplete. The record
        is written first: the pipeline adds to it once it has the reply, so it then reads the
        failure and keeps it (written after the reply, a slow helper's failure could be lost
        under the pipeline's own update of the record).
        """
        traceback.print_exc()
        text = f"{type(exc).__name__}: {exc}"
        old = _read_json(folder / RECORD)
        with contextlib.suppress(OSError):
            _write_json(folder / RECORD, {**(old if isinstance(old, dict) else {}),
                                          "status": "INCOMPLETE" if opened else "NOT RECORDED", "error": text})
        reply(error=text)
        return 1

    line = sys.stdin.readline()
    if not line:
        return 0
    msg = json.loads(line)
    folder = Path(msg["dir"])
    try:
        rec = _Recording(msg)
    except Exception as exc:  # any failure to reach the store is reported, never raised into a run
        return failed(exc, opened=False)
    reply(run_id=rec.run_id)
    _while_running(rec)
    line = sys.stdin.readline()
    why = _NO_FINISH["sweep" if msg["kind"] == "sweep" else "run"]
    end = json.loads(line) if line else {"status": "interrupted", "error": why}
    try:
        rec.close(end)
    except Exception as exc:  # as above
        return failed(exc, opened=True)
    reply(run_id=rec.run_id, done=True)
    return 0


# --- the pipeline side ---------------------------------------------------------------------


class Tracker:
    """Handle on one MLflow run being recorded by a helper process; inert when tracking is off."""

    def __init__(self, proc: subprocess.Popen[bytes] | None = None, folder: Path | None = None,
                 uri: str = "", timeout_s: float = 60.0, wait_s: float = 0.5, record: RunRecord | None = None) -> None:
        self._proc = proc
        self._record = record
        self._folder = folder
        self._uri = uri
        self._timeout = timeout_s
        self._wait = wait_s
        self._eof = False
        self.start_s = 0.0  # seconds :func:`start` took in the pipeline's process
        self._buf = b""
        self._run_id: str | None = None
        self._error: str | None = None

    @property
    def enabled(self) -> bool:
        return self._proc is not None

    def _reply(self, deadline: float) -> dict[str, Any] | None:
        """The helper's next reply line, or None on EOF / timeout."""
        assert self._proc is not None and self._proc.stdout is not None
        fd = self._proc.stdout.fileno()
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return None
            chunk = os.read(fd, 65536)
            if not chunk:
                self._eof = True
                return None
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        data = json.loads(line)
        if "error" in data:
            self._error = data["error"]
        self._run_id = data.get("run_id", self._run_id)
        return data if isinstance(data, dict) else None

    def run_id(self) -> str | None:
        """The MLflow run id once the helper has opened the run (waits up to ``tracking.timeout_s``)."""
        if self._proc is not None and self._run_id is None and self._error is None and not self._eof:
            self._reply(time.monotonic() + self._timeout)
        return self._run_id

    def finish(self, status: str, error: BaseException | None = None,
               results: dict[str, Any] | None = None, *, quiet: bool = False) -> str | None:
        """Close the run: ``status`` is ok, failed or interrupted (FINISHED, FAILED, KILLED in MLflow).

        ``results`` (what :func:`pipeline.run.run` returned) gives the objective; the metrics and
        files are read from the run folder. The error's text is the one ``status.json`` holds
        when the run has a status record. Waits up to ``tracking.wait_s`` for the record to be
        complete, then leaves the helper to complete it in the background (a loaded machine);
        returns the MLflow run id, or None when the run could not be recorded (with a warning).
        The run's MLflow end time is the ``ended`` of its status record (else now). A server
        that does not answer at the end is reported as an incomplete record, not as the run's
        outcome. With ``quiet`` (a failed run, whose error lines end the terminal output) the
        outcome is written to the run's log file only. Only the first call does anything.
        """
        proc = self._proc
        if proc is None or proc.stdin is None:
            return None
        objective = (results or {}).get("objective")
        recorded = (self._record.data.get("error") if self._record is not None else None) or {}
        text = f"{recorded['type']}: {recorded['message']}" if error is not None and recorded else _error_text(error)
        msg = {"status": status, "error": text, "traceback": _traceback_text(error),
               "objective": objective if isinstance(objective, float) and math.isfinite(objective) else None,
               "end_ms": _epoch_ms(self._record.data.get("ended") if self._record is not None else None)}
        with contextlib.suppress(OSError):  # a helper that already failed has closed its end
            proc.stdin.write((json.dumps(msg) + "\n").encode())
            proc.stdin.close()
        t0 = time.monotonic()
        done = False
        while not done and self._error is None and not self._eof:
            data = self._reply(t0 + self._wait)
            if data is None:
                break
            done = bool(data.get("done"))
        self._proc = None
        _release(proc)
        wait = time.monotonic() - t0
        if self._folder is not None:  # what tracking cost this process: opening it and waiting at the end
            rec = _read_json(self._folder / RECORD)
            _write_json(self._folder / RECORD, {**(rec if isinstance(rec, dict) else {}),
                                                "start_s": round(self.start_s, 3), "wait_s": round(wait, 3)})
        return self._say_outcome(MLFLOW_STATUS.get(status, "KILLED"), done, wait, quiet)

    def _say_outcome(self, status: str, done: bool, wait: float, quiet: bool) -> str | None:
        """One line on the record at the end of the run (see :meth:`finish`); the run id when it is or will be whole."""
        from pipeline.records.logfile import to_log_file

        say = functools.partial(to_log_file, log.name) if quiet else log.log
        folder = self._folder or Path()
        details = folder / HELPER_LOG
        if done:
            say(logging.INFO, "tracking: MLflow run %s (%s) in %s", self._run_id, status, self._uri)
            return self._run_id
        why = self._error or ("the recording process ended before the record was complete" if self._eof else None)
        if urlparse(self._uri).scheme in ("http", "https"):  # a server gone is the plainer reason
            why = _server_silent(self._uri) or why
        if why is not None and self._run_id is None:
            say(logging.WARNING, "tracking: the run was not recorded in %s: %s (details: %s)", self._uri, why, details)
            return None
        if why is not None:
            say(logging.WARNING, "tracking: the MLflow record of this run is incomplete: %s; everything is in the run "
                "folder %s (details: %s there)", why, folder, HELPER_LOG)
            return None
        say(logging.INFO, "tracking: MLflow run %s (%s) in %s, completed in the background (after %.1f s; details: %s)",
            self._run_id or "(being opened)", status, self._uri, wait, details)
        return self._run_id


def _server_silent(uri: str, timeout_s: float = 1.0) -> str | None:
    """Why the MLflow server at ``uri`` does not answer ``GET /health`` within ``timeout_s`` s; None if it does."""
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout_s) as reply:
            if reply.status == 200:
                return None
            return f"the server {uri} answers /health with {reply.status}"
    except (urllib.error.URLError, OSError, ValueError) as exc:
        return f"the server {uri} does not answer ({getattr(exc, 'reason', exc)})"


def _release(proc: subprocess.Popen[bytes]) -> None:
    """Close the pipes to the helper and reap the process started (it left at once, see :func:`_helper`)."""
    for pipe in (proc.stdout, proc.stdin):
        if pipe is not None:
            with contextlib.suppress(OSError):
                pipe.close()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)


def _error_text(error: BaseException | None) -> str | None:
    if error is None:
        return None
    return f"{type(error).__name__}: {error}" if str(error) else type(error).__name__


def _traceback_text(error: BaseException | None) -> str | None:
    if error is None or error.__traceback__ is None:
        return None
    return "".join(traceback.format_exception(type(error), error, error.__traceback__))


def _spawn(msg: dict[str, Any], folder: Path, timeout_s: float, wait_s: float,
           record: RunRecord | None = None) -> Tracker:
    """Start the helper process with its start message; its messages go to ``<folder>/tracking.log``."""
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / HELPER_LOG).open("ab") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.records.mlflow_store", "helper"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=err, cwd=Path(__file__).resolve().parents[2], start_new_session=True,
            env={**os.environ, **QUIET_ENV})
    assert proc.stdin is not None
    proc.stdin.write((json.dumps(msg) + "\n").encode())
    proc.stdin.flush()
    return Tracker(proc, folder, msg["uri"], timeout_s, wait_s, record)


def _hydra_job() -> tuple[Path, str, list[str]] | None:
    """``(job folder, job number, overrides)`` inside a Hydra multirun job, else None."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hc = HydraConfig.get()
    except ValueError:  # not inside a Hydra task
        return None
    if hc.mode != RunMode.MULTIRUN:
        return None
    return Path(hc.runtime.output_dir), str(hc.job.num), list(hc.overrides.task)


def _sweep_parent(job_dir: Path) -> dict[str, Any] | None:
    """The sweep's parent run record (``tracking.json`` in the sweep folder above the job folder)."""
    for folder in (job_dir.parent, *job_dir.parents):
        data = _read_json(folder / RECORD)
        if isinstance(data, dict) and data.get("run_id"):
            return data
        if (folder / "multirun.yaml").is_file():
            break
    return None


def _base_tags(cfg: Config | DictConfig, record: RunRecord | None, kind: str) -> dict[str, str]:
    from pipeline.records.status import this_process

    if record is not None:
        git = record.data.get("git") or {}
        command = record.data.get("command") or ""
        proc = {k: record.data.get(k) for k in ("pid", "host", "pid_started")}
    else:
        from pipeline.records.provenance import git_info
        from pipeline.records.status import command_line

        git, command, proc = git_info(), command_line(), this_process()
    commit = git.get("commit") or "unknown"
    tags = {"experiment": str(cfg.experiment_name), "seed": str(cfg.seed), "git_commit": commit,
            "git_dirty": str(git.get("dirty")).lower(), "status": "running", "kind": kind, "command": command,
            "mlflow.source.name": "python -m pipeline", "mlflow.source.type": "LOCAL",
            "mlflow.user": os.environ.get("USER", "unknown"), **{k: str(v) for k, v in proc.items() if v is not None}}
    if commit != "unknown":
        tags["mlflow.source.git.commit"] = commit
    return tags


def start(cfg: Config | DictConfig, run_dir: str | Path, record: RunRecord | None = None, *,
          parent: str | None = None) -> Tracker:
    """Open the MLflow run of one pipeline run (or sweep job); returns at once (see the module docstring).

    ``record`` is the run's status record (its git commit and command line are reused);
    ``parent`` a parent run id. Inside a multirun job the sweep's parent run is found by itself.
    A bad ``tracking`` setting gives an inert tracker here: :func:`check_tracking`, run with every
    other check, reports it.
    """
    from mcan.errors import ConfigError

    t0 = time.perf_counter()
    t = cfg.tracking
    try:
        check_tracking(cfg)  # type: ignore[arg-type]
    except ConfigError:
        return Tracker()
    if not t.enabled:
        return Tracker()
    run_dir = Path(run_dir).resolve()
    job = _hydra_job()
    sweep = _sweep_parent(job[0]) if job else None
    uri = sweep["uri"] if sweep else resolve_uri(t.uri)
    tags = {**_base_tags(cfg, record, "job" if job else "run"), "run_dir": str(run_dir)}
    if job:
        tags.update(job=job[1], overrides=shlex.join(job[2]))
    elif record is not None and record.data.get("overrides"):
        tags["overrides"] = shlex.join(record.data["overrides"])
    msg = {"kind": "job" if job else "run", "uri": uri, "experiment": sweep["experiment"] if sweep else t.experiment,
           "artifact_root": artifact_root(uri), "dir": str(run_dir), "log_files": t.log_files,
           "run_name": f"{cfg.experiment_name} #{job[1]}" if job else run_dir.name,
           "parent_run_id": parent or (sweep or {}).get("run_id"), "tags": tags, "params": flat_params(cfg),
           "start_ms": _epoch_ms(record.data.get("started") if record is not None else None)}
    tracker = _spawn(msg, run_dir, t.timeout_s, t.wait_s, record)
    tracker.start_s = time.perf_counter() - t0
    return tracker


class SweepTracking(Callback):
    """Hydra callback: a multirun is one MLflow parent run; its jobs are its children."""

    def __init__(self) -> None:
        self._tracker: Tracker | None = None

    def __getstate__(self) -> dict[str, Any]:
        """Launchers pickle the callbacks for their workers: the parent run stays with this process."""
        return {"_tracker": None}

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from omegaconf import OmegaConf

        from mcan.errors import ConfigError

        if not OmegaConf.select(config, "tracking.enabled", default=False):
            return
        try:
            check_tracking(config)  # type: ignore[arg-type]
        except ConfigError as exc:
            log.warning("tracking: no sweep run: %s", exc)
            return
        sweep_dir = Path(str(config.hydra.sweep.dir)).resolve()
        params = flat_params(config)
        space = OmegaConf.select(config, "hydra.sweeper.params", default=None) or {}
        params.update({f"sweep.{k}": str(v) for k, v in space.items()})
        params["sweep.sweeper"] = str(OmegaConf.select(config, "hydra.sweeper._target_", default=""))
        params["sweep.launcher"] = str(OmegaConf.select(config, "hydra.launcher._target_", default=""))
        uri = resolve_uri(config.tracking.uri)
        tags = {**_base_tags(config, None, "sweep"), "run_dir": str(sweep_dir),
                "overrides": shlex.join(OmegaConf.select(config, "hydra.overrides.task", default=[]) or [])}
        msg = {"kind": "sweep", "uri": uri, "experiment": config.tracking.experiment,
               "artifact_root": artifact_root(uri), "dir": str(sweep_dir), "log_files": False,
               "run_name": sweep_dir.name, "parent_run_id": None, "tags": tags, "params": params,
               "start_ms": _epoch_ms()}
        self._tracker = _spawn(msg, sweep_dir, float(config.tracking.timeout_s), float(config.tracking.wait_s))
        if self._tracker.run_id() is None:  # the jobs need the parent's id before they start
            self._tracker.finish("failed")
            self._tracker = None

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        """Close the parent run: FAILED when every job failed (``summary.csv``), else FINISHED."""
        if self._tracker is None:
            return
        counts = sweep_metrics(Path(str(config.hydra.sweep.dir)))
        if counts.get("n_jobs") and counts["n_failed"] == counts["n_jobs"]:
            why = RuntimeError(f"every one of the {counts['n_jobs']:.0f} sweep jobs failed (see summary.csv)")
            self._tracker.finish("failed", why)
        else:
            self._tracker.finish("ok")
        self._tracker = None


# --- command line --------------------------------------------------------------------------


def _ui_page(uri: str, experiment: str, base: str) -> tuple[str, list[str]]:
    """The page ``make ui`` opens (the experiment's runs table) and the stale runs it closed (:func:`mark_stale`)."""
    if not Path(sqlite_file(uri)).is_file():  # no run recorded yet: the server creates the store
        return base + "/", []
    from mlflow.tracking import MlflowClient

    with store_lock(uri):
        client = MlflowClient(tracking_uri=uri)
        closed = mark_stale(client)
        exp = client.get_experiment_by_name(experiment)
    if exp is None or exp.lifecycle_stage != "active":
        return base + "/", closed
    return ui_url(base, exp.experiment_id), closed


def _ui(args: list[str]) -> int:
    """``make ui``: the MLflow UI of the configured local store on http://127.0.0.1:<port>.

    Prints the page of the experiment's runs table (in the model-training view); first closes
    the runs left RUNNING by processes gone from this host (:func:`mark_stale`).
    """
    import argparse

    from hydra import compose, initialize_config_dir

    from pipeline.config.schema import register

    parser = argparse.ArgumentParser(prog="make ui", description="MLflow UI of the tracking store")
    parser.add_argument("--port", type=int, default=5000)
    opts, overrides = parser.parse_known_args(args)
    register()
    conf = Path(__file__).resolve().parents[2] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    uri = str(cfg.tracking.uri)
    if not cfg.tracking.enabled:
        print("error: tracking is off: nothing to show", file=sys.stderr)
        return 2
    if not uri.startswith("sqlite:///"):
        print(f"tracking.uri={uri} is a server: its UI is at {uri}", file=sys.stderr)
        return 2
    uri = resolve_uri(uri)
    root = artifact_root(uri)
    assert root is not None
    os.environ.update(QUIET_ENV)
    from mlflow.exceptions import MlflowException
    from sqlalchemy.exc import SQLAlchemyError

    try:
        page, closed = _ui_page(uri, str(cfg.tracking.experiment), f"http://127.0.0.1:{opts.port}")
    except (MlflowException, SQLAlchemyError, OSError) as exc:
        first = (str(exc).splitlines() or [""])[0]
        print(f"error: cannot open the store {uri}: {type(exc).__name__}: {first}", file=sys.stderr)
        return 2
    print(f"MLflow UI of {uri}: {page} (Ctrl-C stops it)", flush=True)
    if closed:
        print(f"closed as KILLED, their processes gone from this host: {', '.join(closed)}", flush=True)
    cmd = [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(opts.port),
           "--backend-store-uri", uri, "--default-artifact-root", root, "--workers", "1"]
    os.execve(sys.executable, cmd, {**os.environ, **QUIET_ENV, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})
    return 0  # not reached


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.records.mlflow_store helper`` (internal) or ``ui [--port N] [overrides]``."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["helper"]:
        return _helper()
    if args[:1] == ["ui"]:
        return _ui(args[1:])
    print("usage: python -m pipeline.records.mlflow_store ui [--port N] [tracking.uri=...]", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
