"""The paper's City Scale Navigation drives (``.npz``) -> drives.

Each file holds ``speeds`` (T,), ``angVel`` (T,), ``truePos`` (T, 2) and ``startPose`` (3,),
in map pixels and radians. ``truePos[k + 1]`` is ``truePos[k]`` moved by ``speeds[k]`` along
``startPose[2] + cumsum(angVel)[k]`` (the canonical turn-then-move order), so a file of T rows
is a start pose plus T - 1 steps.

The paper's Table I protocol (``protocol=True``) does not use ``speeds``: for path ``i`` of a
city with seed multiplier ``k`` it keeps ``angVel``, draws new speeds
``RandomState(i * k).uniform(0, 20, T')`` with ``T' = min(T, 1000)`` (bit-identical to the
paper's ``numpy.random.seed(i * k); numpy.random.uniform(0, 20, T')``), and takes as ground
truth the canonical integration of those speeds and ``angVel[:T']`` from the origin with
heading 0.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from mcan.drive import Drive
from mcan.errors import DataFormatError

__all__ = ["CITY_SEED_MULTIPLIER", "load_paper_drive", "paper_city_files", "path_index"]

#: Seed multiplier ``k`` of the Table I protocol, per city.
CITY_SEED_MULTIPLIER: dict[str, int] = {"Berlin": 1, "Tokyo": 2, "Brisbane": 3, "NewYork": 4}
PROTOCOL_MAX_STEPS = 1000
PROTOCOL_SPEED_RANGE = (0.0, 20.0)
_KEYS = ("speeds", "angVel", "truePos", "startPose")


def path_index(path: str | os.PathLike[str]) -> int:
    """The path index ``i`` of a drive file: the last number in its name (``Japan3.npz`` -> 3)."""
    nums = re.findall(r"\d+", Path(path).stem)
    if not nums:
        raise DataFormatError(f"{path}: no path index in the file name (expected e.g. NYC3.npz)")
    return int(nums[-1])


def paper_city_files(root: str | os.PathLike[str], city: str) -> list[Path]:
    """The ``.npz`` files of one city folder, sorted by path index (empty if the folder is absent)."""
    folder = Path(root) / city
    if not folder.is_dir():
        return []
    return sorted(folder.glob("*.npz"), key=path_index)


def load_paper_drive(
    path: str | os.PathLike[str],
    *,
    protocol: bool = True,
    seed_multiplier: int | None = None,
    max_steps: int = PROTOCOL_MAX_STEPS,
    speed_range: tuple[float, float] = PROTOCOL_SPEED_RANGE,
) -> Drive:
    """Load one of the paper's drive files.

    Parameters
    ----------
    path:
        ``<root>/<City>/<name><i>.npz``.
    protocol:
        Apply the Table I protocol (seeded uniform speeds, first ``max_steps`` steps, ground
        truth by integration). With ``False`` the file's own speeds and ``truePos`` (pixels) are
        returned unchanged.
    seed_multiplier:
        ``k`` of the protocol; by default looked up from the city folder name
        (:data:`CITY_SEED_MULTIPLIER`).
    max_steps, speed_range:
        ``T'`` and the speed interval (m/step) of the protocol.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"paper drive {path} does not exist")
    try:
        with np.load(path) as data:
            missing = [k for k in _KEYS if k not in data.files]
            if missing:
                raise DataFormatError(f"{path}: missing key(s) {missing}; found {data.files}")
            speeds = np.asarray(data["speeds"], np.float64)
            ang = np.asarray(data["angVel"], np.float64)
            true_pos = np.asarray(data["truePos"], np.float64)
            start = np.asarray(data["startPose"], np.float64)
    except (OSError, ValueError) as exc:
        raise DataFormatError(f"{path}: not a readable .npz drive ({exc})") from exc
    city = path.parent.name
    idx = path_index(path)
    name = f"{city}/{idx}"
    if speeds.ndim != 1 or ang.shape != speeds.shape or true_pos.shape != (speeds.size, 2) or start.shape != (3,):
        raise DataFormatError(
            f"{path}: inconsistent shapes speeds {speeds.shape}, angVel {ang.shape}, truePos {true_pos.shape}, "
            f"startPose {start.shape}"
        )
    if speeds.size < 2:
        raise DataFormatError(f"{path}: needs at least 2 rows, found {speeds.size}")
    if protocol:
        k = seed_multiplier if seed_multiplier is not None else CITY_SEED_MULTIPLIER.get(city)
        if k is None:
            raise DataFormatError(
                f"{path}: unknown city folder {city!r}; pass seed_multiplier (known: {sorted(CITY_SEED_MULTIPLIER)})"
            )
        n = min(speeds.size, int(max_steps))
        v = np.random.RandomState(idx * k).uniform(speed_range[0], speed_range[1], n)
        return Drive.from_velocities(
            v, ang[:n], name=name,
            meta={"source": "paper", "city": city, "path_index": idx, "seed": idx * k, "protocol": True, "unit": "m"},
        )
    v, w = speeds[:-1], ang[:-1]
    heading = start[2] + np.concatenate(([0.0], np.cumsum(w)))
    return Drive(v, w, true_pos[:, 0].copy(), true_pos[:, 1].copy(), heading, name=name,
                 meta={"source": "paper", "city": city, "path_index": idx, "protocol": False, "unit": "pixel"})
