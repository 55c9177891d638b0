"""The run folder's layout: where the stages read and write, and inputs from an earlier run."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from pipeline.config.schema import Config
from pipeline.errors import StageError

INDEX = Path("data") / "index.csv"
PARAMS = Path("params") / "network.yaml"
ESTIMATES = Path("estimates")
TRACK_INDEX = ESTIMATES / "index.csv"


def safe_name(name: str) -> str:
    """A drive name (``kitti/00``) as a file stem (``kitti__00``)."""
    return name.replace("/", "__").replace(os.sep, "__")


def find_input(cfg: Config, run_dir: Path, rel: Path) -> Path:
    """``run_dir / rel`` if it exists, else the same file in ``cfg.input`` (an earlier run)."""
    here = run_dir / rel
    if here.exists():
        return here
    if cfg.input:
        there = Path(cfg.input) / rel
        if there.exists():
            return there
        raise StageError(f"{rel} is neither in this run ({run_dir}) nor in input={cfg.input}")
    raise StageError(f"{rel} not found in {run_dir}; run the stage that makes it first, or pass input=<run folder>")


def read_index(cfg: Config, run_dir: Path) -> tuple[pd.DataFrame, Path]:
    """The run's drive index (``data/index.csv``, here or in ``input``) and the folder its paths start from."""
    path = find_input(cfg, run_dir, INDEX)
    return pd.read_csv(path), path.parent.parent
