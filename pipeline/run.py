"""The pipeline: stages in order, one run folder, and the Hydra entry point.

``python -m pipeline [overrides]`` composes ``conf/config.yaml`` and runs ``stages`` (default
``[generate, track, score]``; ``tune`` is the genetic algorithm) into the Hydra run folder.
:func:`run` does the work and can be called from Python with a composed config; :func:`main`
only wraps it and returns the objective (the mean paper ATE/m of ``objective``'s model) for
sweepers.
"""

from __future__ import annotations

import errno
import io
import logging
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from mcan.errors import ConfigError, MCANError
from pipeline.compute import check_launcher
from pipeline.config.networks import network_conf
from pipeline.config.overrides import check_overrides
from pipeline.config.schema import Config, register, to_object
from pipeline.config.validate import STAGES, check_config
from pipeline.errors import Interrupted, RunFailed, StageError, Terminated, install_stop_handlers
from pipeline.records import mlflow_store
from pipeline.records.files import OUTPUT_ERRNOS, output_error, write_json_atomic, write_text_atomic
from pipeline.records.logfile import to_log_file
from pipeline.records.resume import resume_args
from pipeline.records.status import RunRecord

log = logging.getLogger("pipeline")

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")

__all__ = ["STAGES", "USER_ERRORS", "cli", "main", "run"]

#: Errors that are the user's to fix (a setting, a file, the data): reported as plain lines,
#: exit code 2. Anything else is a programming error and keeps its traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (MCANError, StageError, FileNotFoundError)

_STATE = {"task_started": False}


def _tune(cfg: Config, run_dir: Path) -> dict[str, Any]:
    from pipeline.stages.tune import run_tune

    return run_tune(cfg, run_dir / "tune")


def run(cfg: DictConfig | Config, run_dir: str | Path) -> dict[str, Any]:
    """Run the configured stages into ``run_dir``; returns each stage's results and ``objective``.

    Every setting is checked (:func:`pipeline.config.validate.check_config`) before anything is written.
    """
    c = to_object(cfg) if isinstance(cfg, DictConfig) else cfg
    run_dir = Path(run_dir)
    check_config(c)
    network = network_conf(Path(c.network.file)) if c.network.file else c.network
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(OmegaConf.structured(c), resolve=True))
    results: dict[str, Any] = {}
    timings: dict[str, float] = {}
    for stage in [s for s in STAGES if s in c.stages]:
        t0 = time.perf_counter()
        log.info("stage %s", stage)
        if stage == "generate":
            from pipeline.stages.generate import generate

            results[stage] = generate(c, run_dir)
        elif stage == "tune":
            results[stage] = _tune(c, run_dir)
            network = network_conf(run_dir / "tune" / "tuned_network.yaml")
            network.source = "tuned in this run (tune/tuned_network.yaml)"
        elif stage == "track":
            from pipeline.stages.track import track

            results[stage] = track(c, run_dir, network=network)
            if c.report.speed_ranges:
                from pipeline.stages.studies import speed_range_study

                results["speed_range"] = speed_range_study(c, run_dir, network)
        elif stage == "score":
            from pipeline.stages.score import score

            results[stage] = score(c, run_dir)
        timings[stage] = time.perf_counter() - t0
    write_json_atomic({"stages": timings, "total_s": sum(timings.values())}, run_dir / "timings.json")
    results["objective"] = results["score"]["objective"] if "score" in results else math.nan
    results["timings"] = timings
    results["run_dir"] = run_dir
    return results


def _print_results(res: dict[str, Any]) -> None:
    if "score" in res:
        from pipeline.stages.score import results_table, table1_markdown

        print("\n" + results_table(res["score"]["summary"]))
        if res["score"]["table1"] is not None:
            print(table1_markdown(res["score"]["table1"]))


def _check_objective(res: dict[str, Any]) -> None:
    """A scored run whose objective is not finite failed (a collapsed or missing model), never ``ok``."""
    if "score" not in res or math.isfinite(res["objective"]):
        return
    metrics = res["score"]["metrics"]
    model = res["score"]["objective_model"]
    rows = metrics[metrics.model == model]
    failed = int((rows.status != "ok").sum()) if len(rows) else 0
    raise RunFailed(f"objective: the mean paper ATE/m of model {model!r} is {res['objective']} "
                    f"({failed} of {len(rows)} drives failed; see estimates/index.csv)")


def output_error_text(exc: OSError, folder: str | Path) -> str:
    """One line for an output that cannot be written: the file (``folder``, the run or sweep
    folder, when the error names none: a library's writer), the reason, what to do."""
    where = exc.filename or folder
    return (f"cannot write {where}: {exc.strerror or exc} (errno {errno.errorcode.get(exc.errno or 0, exc.errno)}); "
            "free space or choose a writable folder (hydra.run.dir=... or hydra.sweep.dir=...)")


def _disk_full(folder: Path, probe_bytes: int = 1 << 16) -> OSError | None:
    """After a failure whose error names no errno (a writer thread of a library that gave up):
    ``ENOSPC`` when ``folder`` has no room for ``probe_bytes`` more, else ``None``."""
    probe = folder / f".space_probe_{os.getpid()}"
    try:
        with probe.open("wb") as fh:
            fh.write(b"\0" * probe_bytes)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        return OSError(exc.errno, exc.strerror, str(folder)) if exc.errno in (errno.ENOSPC, errno.EDQUOT) else None
    finally:
        probe.unlink(missing_ok=True)
    return None


def _log_to_file(line: str, exc: BaseException | None = None) -> None:
    """Append ``line`` (and a traceback for ``exc``) to the run's log file only, not the console."""
    to_log_file("pipeline", logging.ERROR, "%s", line, exc=exc)


def _failed(exc: BaseException, record: RunRecord, multirun: bool, close: Callable[[], object]) -> None:
    """Put a failure on record, then report it: plain lines for user errors, a traceback otherwise.

    ``close`` completes the run's other records (MLflow) once ``status.json`` holds the outcome,
    before the error line, so that the error line is the last of ``run.log`` and of the terminal.
    In a multirun the job returns ``None`` and the sweep goes on (the summary reads the job's
    record; Optuna marks a trial whose value is not a number as failed), except on an
    interrupt, which stops the sweep.
    """
    if isinstance(exc, KeyboardInterrupt):
        record.finish("interrupted", exc if str(exc) else Interrupted("interrupted by the user (Ctrl-C)"))
        close()
        _log_to_file(record.error_line)
        print(f"{record.error_line}\nrun folder: {record.run_dir}", file=sys.stderr)
        raise SystemExit(143 if isinstance(exc, Terminated) else 130) from None
    disk = output_error(exc) or _disk_full(record.run_dir)
    if disk is not None:  # a full disk, a read-only folder: the user's to fix
        exc = StageError(output_error_text(disk, record.run_dir))
    record.finish("failed", exc)
    close()
    user_error = isinstance(exc, USER_ERRORS)
    _log_to_file(record.error_line, None if user_error else exc)
    if user_error and not os.environ.get("HYDRA_FULL_ERROR"):
        kept = "status.json: failed" if record.write_error is None else \
            f"status.json could not be written: {record.write_error.strerror}"
        print(f"error: {exc}\nrun folder: {record.run_dir} ({kept})", file=sys.stderr)
        if multirun:
            return None
        raise SystemExit(2) from None
    if multirun:
        log.exception("job failed: %s", record.error_line)
        return None
    raise exc


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> float | None:
    """Hydra task: run the stages with a status record, print the results, return the objective.

    User errors (:data:`USER_ERRORS`) end as ``error: <message>`` on stderr and exit code 2,
    Ctrl-C as 130, SIGTERM as 143; each is on record in ``status.json`` and at the end of
    ``run.log``. In a multirun a failed job returns ``None`` so that the sweep goes on.
    """
    _STATE["task_started"] = True
    release_stderr()
    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    try:
        record = RunRecord.start(run_dir, overrides=list(hc.overrides.task), extra={
            "experiment_name": cfg.get("experiment_name"), "job": hc.job.num if multirun else None})
    except OSError as exc:
        if output_error(exc) is None:
            raise
        print(f"error: {output_error_text(exc, run_dir)}", file=sys.stderr)
        if multirun:
            return None
        raise SystemExit(2) from None
    tracking = mlflow_store.start(cfg, run_dir, record)  # the MLflow run (tracking=off: inert)
    try:
        res = run(cfg, run_dir)
        _print_results(res)
        _check_objective(res)
    except BaseException as exc:  # every outcome goes on record; _failed re-raises or returns None
        if isinstance(exc, SystemExit | GeneratorExit):
            raise
        def close(error: BaseException = exc) -> object:  # once status.json holds the outcome
            return tracking.finish(record.data["status"], error, quiet=True)

        _failed(exc, record, multirun, close)
        return None
    objective = float(res["objective"])
    record.finish("ok", objective=objective if math.isfinite(objective) else None,
                  timings=res["timings"])
    tracking.finish("ok", None, res)
    print(f"run folder: {run_dir}")
    return objective


def cli(argv: list[str] | None = None) -> None:
    """``python -m pipeline``: the Hydra entry point with the house exit codes.

    ``resume=<run folder>`` re-runs an interrupted run in its own folder with its own overrides
    (plus any given here): the GA continues from its checkpoint. Exit codes: 0 ok, 2 a user error
    (also Hydra's own config errors), 130 Ctrl-C, 143 SIGTERM, 1 a programming error, and for a
    multirun 1 when every job failed.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        args = resume_args(args)
        check_launcher(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    sys.argv = [sys.argv[0], *args]
    multirun = any(a in ("-m", "--multirun") for a in args)
    install_stop_handlers()
    logging.raiseExceptions = False  # a log line that cannot be written (full disk) prints no traceback
    _hold_stderr()
    try:
        main()
    except KeyboardInterrupt as exc:  # outside a task: while composing, or a sweep stopped
        code = 143 if isinstance(exc, Terminated) else 130
        release_stderr()
        print("interrupted", file=sys.stderr)
        if multirun:
            _sweep_exit(SystemExit(code))
        raise SystemExit(code) from None
    except SystemExit as exc:
        if exc.code == 1 and not _STATE["task_started"]:
            _config_error(args)  # Hydra reported a config error before any task ran
        release_stderr()
        if multirun:
            _sweep_exit(exc)
        raise
    finally:
        release_stderr()
    if multirun:
        _sweep_exit(None)


_HELD: list[tuple[io.StringIO, TextIO]] = []  # what Hydra writes to stderr before the run starts


def _hold_stderr() -> None:
    """Hold what is written to stderr until the run or sweep starts (:func:`release_stderr`).

    Hydra reports a bad override with several lines of its own; held, they are replaced by the
    one line of :func:`_config_error`. Anything else written meanwhile is passed on at the start.
    """
    _HELD.append((io.StringIO(), sys.stderr))
    sys.stderr = _HELD[-1][0]


def release_stderr(*, drop: bool = False) -> str:
    """Give stderr back and pass on what was held (``drop``: return it instead)."""
    if not _HELD:
        return ""
    held, real = _HELD.pop()
    sys.stderr = real
    text = held.getvalue()
    if not drop and text:
        real.write(text)
        real.flush()
    return text


class OutputsWritable(Callback):
    """Hydra callback: the run (or sweep) folder can be made before Hydra makes it, else one
    line and exit code 2 (Hydra itself would print a traceback for a read-only or full disk)."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        self._make(config.hydra.run.dir)

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        self._make(config.hydra.sweep.dir)

    @staticmethod
    def _make(folder: str) -> None:
        try:
            Path(folder).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            if exc.errno not in OUTPUT_ERRNOS:
                raise
            release_stderr()
            print(f"error: {output_error_text(exc, folder)}", file=sys.stderr)
            raise SystemExit(2) from None


class StderrRelease(Callback):
    """Hydra callback: stderr is given back once the configuration is composed, when the run or the
    first job in this process starts (a job composes its own configuration first). A sweep whose
    jobs run in worker processes gives it back when the sweep ends."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        release_stderr()

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        release_stderr()


def _config_error(args: list[str]) -> None:
    """Exit 2 with one line for a configuration Hydra could not compose (its own report if none is found)."""
    from pipeline.config.schema import CLAIMED

    hydra_said = release_stderr(drop=True)
    for folder in map(Path, CLAIMED):  # a sweep folder claimed for jobs that never started: nothing to keep
        if folder.is_dir() and {p.name for p in folder.iterdir()} <= {"multirun.yaml"}:
            shutil.rmtree(folder)
    try:
        check_overrides(args, config_dir=CONF_DIR)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    sys.stderr.write(hydra_said)
    raise SystemExit(2) from None


def _sweep_exit(exc: SystemExit | None) -> None:
    """Make sure the sweep's ``summary.csv`` exists, then exit 1 if every job failed.

    The summary callback writes it at the end of a sweep; when the sweeper itself stopped
    first (Optuna raises once no trial completed), it is written here from the job records.
    """
    from pipeline.config.schema import CLAIMED
    from pipeline.sweeps.sweep import LAST_SUMMARY, SWEEP_DIR, summarize_sweep

    frame = LAST_SUMMARY.get("frame")
    folder = SWEEP_DIR[0] if SWEEP_DIR else Path(CLAIMED[0]) if CLAIMED else None
    if frame is None and folder is not None and folder.is_dir():
        frame = summarize_sweep(folder)
        print(f"sweep summary: {len(frame)} jobs -> {folder / 'summary.csv'}", file=sys.stderr)
    if exc is not None and exc.code in (130, 143):
        raise exc
    if frame is not None and len(frame) and not (frame.status == "ok").any():
        print(f"every one of the {len(frame)} sweep jobs failed (see summary.csv)", file=sys.stderr)
        raise SystemExit(1) from None
    if exc is not None:
        raise exc


register()
