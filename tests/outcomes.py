"""Checks that a result is a real one, for the tests that compare two results or run a command.

A comparison of two runs (resumed vs uninterrupted, Ray vs local, 1 vs n workers) proves
nothing when both are broken in the same way, so each test first asserts with these helpers
that its result is what the command is for: every drive tracked below a bound, a GA whose
fitness improved without a generation that entirely collapsed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd


def mean_ate(run_dir: Path) -> dict[str, float]:
    """Mean paper ATE/m per model of a run folder; every drive must have been scored ``ok``."""
    metrics = pd.read_csv(run_dir / "metrics.csv")
    assert len(metrics) and (metrics.status == "ok").all(), metrics.to_string()
    assert np.isfinite(metrics.paper_ate_per_m).all(), metrics.to_string()
    return {str(k): float(v) for k, v in metrics.groupby("model").paper_ate_per_m.mean().items()}


def assert_tracked(run_dir: Path, bound: float) -> dict[str, float]:
    """Every drive ``ok`` and every model's mean paper ATE/m below ``bound``."""
    ate = mean_ate(run_dir)
    assert all(v < bound for v in ate.values()), ate
    return ate


def assert_the_ga_did_its_job(run_dir: Path, *, strictly: bool = True) -> None:
    """No generation of either network entirely collapsed, every best fitness finite and never
    worse than the one before, and (``strictly``) the last generation's best beats the first's."""
    hist = pd.read_csv(run_dir / "tune" / "ga_history.csv")
    assert set(hist.target) == {"ring", "sheet"}, set(hist.target)
    for target, h in hist.groupby("target"):
        assert (h.n_collapsed < h.n_evaluated).all(), (target, h.n_collapsed.tolist())
        best = h.sort_values("generation").best.to_numpy(dtype=float)
        assert np.isfinite(best).all() and (np.diff(best) >= 0).all(), (target, best)
        if strictly:
            assert best[-1] > best[0], (target, best)


#: Bound on the mean paper ATE/m of the tests' tiny runs (0.6 km drives, 32 x 32 multiscale and
#: 48 x 48 single-scale sheets); a network that does not track scores 0.3-1.
TINY_BOUND = 0.02
