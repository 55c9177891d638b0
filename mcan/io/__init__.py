"""File formats at the edge of the library: drive tables (Parquet), KITTI poses, paper drives.

This subpackage is the only part of :mod:`mcan` that reads or writes files; the numerical core
(:mod:`mcan.network`, :mod:`mcan.tracker`, :mod:`mcan.metrics`, ...) never touches the disk.
"""

from mcan.io.kitti import drive_from_poses, load_kitti_drive, read_kitti_poses
from mcan.io.paper import load_paper_drive, paper_city_files
from mcan.io.table import drive_from_frame, drive_to_frame, read_drive, write_drive

__all__ = [
    "drive_from_frame",
    "drive_from_poses",
    "drive_to_frame",
    "load_kitti_drive",
    "load_paper_drive",
    "paper_city_files",
    "read_drive",
    "read_kitti_poses",
    "write_drive",
]
