"""MCAN: trajectory tracking with Multiscale Continuous Attractor Networks.

Pure-numpy implementation of Joseph, Fischer and Milford, "Trajectory Tracking via Multiscale
Continuous Attractor Networks", IROS 2023: 2D attractor sheets and a 1D head-direction ring
(section III-A, III-C), the multiscale tracker (section III-B) and the metrics used to score it.
File formats live in :mod:`mcan.io`; nothing else in the package touches the disk.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import sys
from pathlib import Path


def _key_numba_cache_by_sources() -> None:
    """Point numba's on-disk cache at a folder named by a digest of this package's sources.

    numba reuses a cached compiled function as long as the function's own file is unchanged,
    even when a function it calls in another module has changed (the tracker's loop in
    ``tracker.py`` calls the sheet update in ``network.py``), so an edit or an update of the
    package could run the old code. A folder per source digest, ``numba-<digest>``, under
    ``NUMBA_CACHE_DIR`` (default: this package's ``__pycache__``), makes any source change a
    fresh cache; child processes inherit the same folder. Older folders in the default place
    are removed.
    """
    here = Path(__file__).resolve().parent
    digest = hashlib.sha1(usedforsecurity=False)
    for src in sorted(here.rglob("*.py")):
        digest.update(src.relative_to(here).as_posix().encode() + b"\0" + src.read_bytes())
    name = f"numba-{digest.hexdigest()[:16]}"
    current = os.environ.get("NUMBA_CACHE_DIR")
    if current and Path(current).name == name:
        return
    base = Path(current) if current else here / "__pycache__"
    target = base / name
    os.environ["NUMBA_CACHE_DIR"] = str(target)
    if "numba" in sys.modules:  # numba read its settings at import: set them there too
        sys.modules["numba"].config.CACHE_DIR = str(target)
    if not current and base.is_dir():
        for old in base.glob("numba-*"):
            if old.name != name:
                shutil.rmtree(old, ignore_errors=True)


_key_numba_cache_by_sources()

from mcan.drive import Drive, integrate, wrap_angle  # noqa: E402
from mcan.errors import ConfigError, DataFormatError, MCANError, NetworkCollapseError, TrajectoryError  # noqa: E402

logging.getLogger(__name__).addHandler(logging.NullHandler())

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DataFormatError",
    "Drive",
    "MCANError",
    "NetworkCollapseError",
    "TrajectoryError",
    "integrate",
    "wrap_angle",
]
