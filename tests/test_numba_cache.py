"""numba's on-disk cache follows the package's sources: an edit of a module that a compiled function
calls (``network.py`` under the tracker's loop in ``tracker.py``) is compiled afresh, not served stale."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

TRACK = """
import os, numpy as np
from mcan.tracker import Tracker, TrackerConfig
tr = Tracker(TrackerConfig(scales=(1.0,), size=32, compensate_gain=False, settle_iterations=20, max_turn=0.05))
res = tr.run(np.full(5, 0.8), np.zeros(5))
print(os.environ["NUMBA_CACHE_DIR"], repr(float(res.x[-1])))
"""

# a changed decoding in network.py: the decoded position moved by a small periodic amount (it cancels
# nowhere, and the decoding stays a smooth one-to-one map of the circle, so the networks still
# measure and pass the tracker's envelope)
EDIT = """


_undistorted_decode = _decode_axis_window


@numba.njit(cache=True)
def _decode_axis_window(x, bbox, axis):  # type: ignore[no-redef]
    n = x.shape[axis]
    p = _undistorted_decode(x, bbox, axis)
    return (p + 0.05 * math.sin(2.0 * math.pi * p / n)) % n
"""


def _copy_package(tmp: Path) -> Path:
    shutil.copytree(ROOT / "mcan", tmp / "mcan", ignore=shutil.ignore_patterns("__pycache__"))
    return tmp / "mcan"


def _run(tmp: Path, code: str, cache_dir: Path | None = None) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(tmp)
    if cache_dir is not None:  # a base of the user's: nothing cached there yet compiles everything afresh
        env["NUMBA_CACHE_DIR"] = str(cache_dir)
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.split()


def test_the_cache_folder_is_named_by_the_sources_and_old_ones_are_removed(tmp_path: Path) -> None:
    pkg = _copy_package(tmp_path)
    code = "import mcan, os; print(os.environ['NUMBA_CACHE_DIR'])"
    (first,) = _run(tmp_path, code)
    Path(first).mkdir(parents=True)
    assert Path(first).parent == pkg / "__pycache__" and Path(first).name.startswith("numba-")
    assert _run(tmp_path, code) == [first]  # the same sources: the same folder
    with (pkg / "io" / "kitti.py").open("a") as fh:  # any module of the package counts
        fh.write("\n# edited\n")
    (second,) = _run(tmp_path, code)
    assert second != first and Path(second).parent == pkg / "__pycache__"
    assert not Path(first).exists()  # the stale folder is gone
    env_dir = tmp_path / "elsewhere"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(tmp_path), "NUMBA_CACHE_DIR": str(env_dir)})
    assert Path(out.stdout.strip()).parent == env_dir  # a NUMBA_CACHE_DIR the user set is the base


@pytest.mark.slow
def test_an_edit_of_a_called_module_is_compiled_afresh(tmp_path: Path) -> None:
    pkg = _copy_package(tmp_path)
    cache1, x1 = _run(tmp_path, TRACK)
    assert list(Path(cache1).rglob("*tracker._run_steps*.nbi"))  # the loop was cached
    assert _run(tmp_path, TRACK) == [cache1, x1]  # and is served from the cache
    with (pkg / "network.py").open("a") as fh:
        fh.write(EDIT)
    cache2, x2 = _run(tmp_path, TRACK)
    assert cache2 != cache1
    _, fresh = _run(tmp_path, TRACK, cache_dir=tmp_path / "fresh")  # every function compiled from the edited sources
    assert abs(float(fresh) - float(x1)) > 1e-3  # the edit moves the estimate
    # the new decoding ran everywhere (a cache not keyed by the sources gave the old 3.4224 for a fresh 3.3913)
    assert float(x2) == float(fresh)
