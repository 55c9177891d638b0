"""``hydra.sweeper._target_: hydra_plugins.mcan_sweeper.study_sweeper.StudySweeper``.

Hydra's Optuna sweeper running :class:`pipeline.sweeps.optuna_sweeper.StudySweeperImpl` (a sampler
seed per trial, stale trials marked failed, errors on record). The logic lives in
:mod:`pipeline.sweeps.optuna_sweeper`; Hydra only instantiates sweepers from this namespace.
"""

from __future__ import annotations

from typing import Any

from hydra_plugins.hydra_optuna_sweeper.optuna_sweeper import OptunaSweeper


class StudySweeper(OptunaSweeper):
    """Hydra's ``OptunaSweeper`` with studies that learn when continued (see :mod:`pipeline.sweeps.optuna_sweeper`)."""

    def __init__(self, **kwargs: Any) -> None:
        from pipeline.sweeps.optuna_sweeper import StudySweeperImpl

        self.sweeper = StudySweeperImpl(**kwargs)
