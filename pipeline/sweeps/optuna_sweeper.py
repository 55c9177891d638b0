"""Hydra's Optuna sweeper with studies that learn when they are continued.

Hydra's plugin (hydra-optuna-sweeper) asks Optuna for trials, launches them as jobs and tells
Optuna each job's objective. :class:`StudySweeperImpl`, run by the Hydra sweeper
``hydra_plugins.mcan_sweeper.study_sweeper.StudySweeper`` (``hydra.sweeper._target_`` in
``conf/experiment/optuna_sweep.yaml``), keeps all of that and adds what a stored study needs:

* **A sampler seed per trial.** Before a trial's parameters are drawn, the sampler is built
  again from its config (``hydra.sweeper.sampler``) with the seed
  ``SeedSequence([seed, trial number])``. The storage gives every trial of a study its own
  number, so continuing a study, or several sweeps on one storage, never draws the same
  parameters again, while a study started afresh with the same seed draws the same ones.
* **Stale trials.** Every trial records the sweep process (``sweep_pid``, ``sweep_host``,
  ``sweep_started``). When a stored study is opened, a trial still ``RUNNING`` whose sweep
  process on this host is gone (killed, or the machine restarted) is marked ``FAIL`` with an
  ``error`` user attribute. Trials of sweeps on other hosts are left as they are: whether their
  process lives cannot be told from here.
* **Errors on record.** A failed job's error (from its ``status.json``) is its trial's ``error``
  user attribute.
* **Interrupted sweeps.** When the sweep stops on Ctrl-C, SIGTERM or an error, the trials of the
  batch in flight are told from their job folders: a job that finished ``ok`` is ``COMPLETE``
  with its objective, any other ``FAIL`` with its error.
* **No completed trial.** When every trial failed, there is no best trial to report: the sweep
  says so in one line instead of Optuna's traceback, and the multirun ends with exit code 1
  (``summary.csv`` lists every job's error).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from hydra.core.utils import JobReturn, JobStatus
from hydra.utils import instantiate
from hydra_plugins.hydra_optuna_sweeper._impl import OptunaSweeperImpl
from omegaconf import DictConfig
from optuna.trial import Trial, TrialState

from pipeline.records.status import process_alive, read_status, this_process

__all__ = ["StudySweeperImpl", "mark_stale_trials"]

log = logging.getLogger("pipeline.sweep")


def _this_process() -> dict[str, Any]:
    """This sweep process, as the user attributes of its trials (``sweep_pid``, ``sweep_host``, ``sweep_started``)."""
    me = this_process()
    return {"sweep_pid": me["pid"], "sweep_host": me["host"], "sweep_started": me["pid_started"]}


def _gone(attrs: dict[str, Any]) -> bool:
    """Whether the sweep process recorded in a trial's user attributes is gone (on this host only)."""
    if "sweep_pid" not in attrs:
        return False
    return process_alive({"pid": attrs["sweep_pid"], "host": attrs.get("sweep_host"),
                          "pid_started": attrs.get("sweep_started")}) is False


def mark_stale_trials(study: optuna.Study) -> int:
    """Mark ``FAIL`` every ``RUNNING`` trial whose sweep process on this host is gone; returns how many."""
    stale = [t for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)) if _gone(t.user_attrs)]
    for t in stale:
        pid = t.user_attrs["sweep_pid"]
        # a FrozenTrial has no setter: the storage sets the attribute of the running trial by its id
        study._storage.set_trial_user_attr(t._trial_id, "error", f"its sweep process (pid {pid}) ended before "
                                           "the trial was told; marked failed when the study was next opened")
        study.tell(t.number, state=TrialState.FAIL)
    if stale:
        log.warning("study %s: %d trial(s) left running by a sweep that is gone marked failed: %s",
                    study.study_name, len(stale), [t.number for t in stale])
    return len(stale)


def _job_outcome(job_dir: Path) -> tuple[float | None, str]:
    """``(objective, error)`` of a job folder: the objective of an ``ok`` job, else ``None`` and why."""
    status = read_status(job_dir)
    if status is None:
        return None, f"no status.json in {job_dir}: the job did not start"
    if status.get("status") != "ok":
        err = status.get("error") or {}
        what = f"{err.get('type')}: {err.get('message')}" if err else "no error recorded"
        return None, f"{status.get('status')}: {what}"
    try:
        value = json.loads((job_dir / "metrics.json").read_text())["objective"]["paper_ate_per_m_mean"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return None, f"no objective in {job_dir / 'metrics.json'} ({exc})"
    if value is None or not math.isfinite(float(value)):
        return None, f"objective is not finite ({value})"
    return float(value), ""


def _job_dir(ret: JobReturn) -> Path | None:
    try:
        return Path(str(ret.hydra_cfg.hydra.runtime.output_dir)) if ret.hydra_cfg is not None else None
    except AttributeError:
        return None


class _ErrorsOnRecord:
    """The sweeper's launcher, which also writes each failed job's error onto its trial."""

    def __init__(self, launcher: Any, sweeper: StudySweeperImpl) -> None:
        self._launcher, self._sweeper = launcher, sweeper

    def launch(self, job_overrides: Any, initial_job_idx: int) -> list[JobReturn]:
        returns = list(self._launcher.launch(job_overrides, initial_job_idx=initial_job_idx))
        for (trial, _), ret in zip(self._sweeper.pending, returns, strict=False):
            job_dir = _job_dir(ret)
            if ret.status == JobStatus.FAILED:
                trial.set_user_attr("error", f"{type(ret._return_value).__name__}: {ret._return_value}")
            elif ret._return_value is None and job_dir is not None:
                trial.set_user_attr("error", _job_outcome(job_dir)[1] or "the job returned no objective")
        return returns

    def __getattr__(self, name: str) -> Any:
        return getattr(self._launcher, name)


class StudySweeperImpl(OptunaSweeperImpl):
    """:class:`OptunaSweeperImpl` with a seed per trial, stale trials failed, errors on record."""

    pending: list[tuple[Trial, int]]
    study: optuna.Study | None

    def setup(self, **kwargs: Any) -> None:
        super().setup(**kwargs)
        config: DictConfig = kwargs["config"]
        self._sampler_conf = config.hydra.sweeper.sampler
        self.launcher = _ErrorsOnRecord(self.launcher, self)  # type: ignore[assignment]
        self.pending = []
        self.study = None

    def _reseed(self, trial: Trial) -> None:
        seed = self._sampler_conf.get("seed") if "seed" in self._sampler_conf else None
        if seed is None:
            return
        derived = int(np.random.SeedSequence([int(seed), trial.number]).generate_state(1)[0])
        trial.study.sampler = instantiate(self._sampler_conf, seed=derived)

    def _configure_trials(self, trials: list[Trial], search_space_distributions: Any,
                          fixed_params: Any) -> Any:
        overrides = []
        for trial in trials:
            self.study = trial.study
            for key, value in _this_process().items():
                trial.set_user_attr(key, value)
            self._reseed(trial)
            overrides.extend(super()._configure_trials([trial], search_space_distributions, fixed_params))
        self.pending = [(t, self.job_idx + i) for i, t in enumerate(trials)]
        return overrides

    def sweep(self, arguments: list[str]) -> None:
        if self.storage is not None:
            with contextlib.suppress(KeyError):  # KeyError: no such study yet, the sweep creates it
                mark_stale_trials(optuna.load_study(study_name=self.study_name, storage=self.storage))
        try:
            super().sweep(arguments)
        except ValueError:
            if self.study is None or any(t.state == TrialState.COMPLETE for t in self.study.get_trials(deepcopy=False)):
                raise
            self._settle_pending()  # Optuna's best_trial found no completed trial: every job failed
            log.error("optuna sweep: no trial of study %s completed, so there is no best trial; every job's error is "
                      "in %s", self.study.study_name, Path(str(self.config.hydra.sweep.dir)) / "summary.csv")
        except BaseException:
            self._settle_pending()
            raise

    def _settle_pending(self) -> None:
        """Tell the trials of the batch in flight from their job folders (see the module notes)."""
        for trial, idx in self.pending:
            state = trial.study.get_trials(deepcopy=False)[trial.number].state
            if state != TrialState.RUNNING:
                continue
            value, error = _job_outcome(Path(str(self.config.hydra.sweep.dir)) / str(idx))  # type: ignore[union-attr]
            if value is not None:
                trial.study.tell(trial, values=[value])
            else:
                trial.set_user_attr("error", error)
                trial.study.tell(trial, state=TrialState.FAIL)
        self.pending = []
