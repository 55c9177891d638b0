"""Progress bars of the stages (rich, on a terminal and outside multiruns only)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from pipeline.config.schema import Config


def show_progress(cfg: Config) -> bool:
    """Progress bars only on a terminal and outside multiruns (joblib workers would interleave)."""
    if not cfg.progress or not sys.stderr.isatty():
        return False
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.get().mode != RunMode.MULTIRUN
    except ValueError:  # no Hydra context (called from Python)
        return True


@contextmanager
def progress(cfg: Config, total: int, label: str) -> Iterator[Any]:
    """A rich progress bar (``advance()``) or a no-op when bars are off."""
    if not show_progress(cfg):
        class _Quiet:
            def advance(self, n: int = 1) -> None:
                pass

        yield _Quiet()
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  transient=False) as bar:
        task = bar.add_task(label, total=total)

        class _Bar:
            def advance(self, n: int = 1) -> None:
                bar.advance(task, n)

        yield _Bar()
