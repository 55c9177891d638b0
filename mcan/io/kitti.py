"""KITTI odometry ground-truth poses -> drives.

A KITTI pose file (``poses/XX.txt``) has one line per frame (10 Hz) with 12 numbers: the
row-major 3x4 matrix ``[R|t]`` of the left camera in the frame of the first camera. Camera
axes are x right, y down, z forward, so the ground plane is x-z and the vehicle's planar
position is ``(t_x, t_z)``; seen from above, (x, z) is a right-handed frame, so we use it as
the plane's (x, y) directly.

Velocities are derived from the planar track:

* ``v[k] = |p[k+1] - p[k]|`` (m/step),
* the heading of step ``k`` is the direction of that displacement; while standing still
  (``v[k] == 0``) the previous heading is kept,
* ``w[k]`` is the heading change of step ``k``, wrapped to (-pi, pi]; the start heading is the
  direction of the first non-zero displacement, so ``w[0] == 0``.

Integrating ``v`` and ``w`` with :func:`mcan.drive.integrate` from the start pose reproduces
the planar track (to rounding, ~1e-9 m over a whole sequence).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mcan.drive import Drive
from mcan.errors import DataFormatError
from mcan.io.stamped import steps_from_positions

__all__ = ["drive_from_poses", "load_kitti_drive", "read_kitti_poses"]

KITTI_DT = 0.1  # s, the 10 Hz frame rate of the odometry benchmark


def read_kitti_poses(path: str | os.PathLike[str]) -> NDArray[np.float64]:
    """Read a KITTI pose file into an array of shape ``(n_frames, 3, 4)``.

    Raises
    ------
    DataFormatError
        If the file is missing, empty, or a line does not hold exactly 12 finite numbers
        (the message names the file and the line).
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"KITTI pose file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataFormatError(f"{path}: not a text file of poses (byte {exc.start} is not UTF-8 text); "
                              "a KITTI pose file holds 12 numbers per line") from exc
    except OSError as exc:
        raise DataFormatError(f"KITTI pose file {path} cannot be read ({exc.strerror})") from exc
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 12:
            raise DataFormatError(
                f"{path}, line {lineno}: expected 12 numbers (a row-major 3x4 [R|t]), found {len(parts)}"
            )
        try:
            vals = [float(p) for p in parts]
        except ValueError as exc:
            raise DataFormatError(f"{path}, line {lineno}: not a number ({exc})") from exc
        if not np.all(np.isfinite(vals)):
            raise DataFormatError(f"{path}, line {lineno}: contains NaN or infinite values")
        rows.append(vals)
    if len(rows) < 2:
        raise DataFormatError(f"{path}: needs at least 2 poses to define a drive, found {len(rows)}")
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)


def drive_from_poses(poses: NDArray[np.float64], *, name: str = "kitti", dt: float = KITTI_DT) -> Drive:
    """Convert KITTI poses ``(n, 3, 4)`` into a planar :class:`~mcan.drive.Drive`.

    The ground-truth ``x, y`` are the camera's ``(t_x, t_z)``; ``heading`` is the displacement
    heading defined in the module docstring.
    """
    px = poses[:, 0, 3]
    py = poses[:, 2, 3]
    try:
        v, w, heading = steps_from_positions(px, py)
    except DataFormatError as exc:
        raise DataFormatError(f"{name}: {exc}") from exc
    return Drive(v, w, px.copy(), py.copy(), heading, dt=dt, name=name,
                 meta={"source": "kitti", "frames": int(poses.shape[0])})


def load_kitti_drive(path: str | os.PathLike[str], *, name: str | None = None) -> Drive:
    """Read ``poses/XX.txt`` and return its drive (``name`` defaults to ``kitti/XX``)."""
    path = Path(path)
    return drive_from_poses(read_kitti_poses(path), name=name or f"kitti/{path.stem}")
