"""Shared fixtures: paths to the reference data beside the checkout."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from mcan.drive import Drive

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
KITTI_POSES = SHARED / "kitti" / "poses"
PAPER_DRIVES = SHARED / "csn-paper"


def pytest_configure(config: pytest.Config) -> None:
    """Take Ctrl-C as a terminal delivers it, also when the suite was started in the background.

    A shell without job control (``nohup make test &``, a script) starts its background
    commands with SIGINT ignored, and the pipelines the tests start inherit that: the tests of
    what Ctrl-C does would then test nothing (or wait for a stop that never comes).
    """
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def kitti00() -> Path:
    path = KITTI_POSES / "00.txt"
    if not path.is_file():
        pytest.skip(f"KITTI reference poses not found at {path} (the ../shared/data folder is absent)")
    return path


@pytest.fixture(scope="session")
def paper_root() -> Path:
    if not PAPER_DRIVES.is_dir():
        pytest.skip(f"the paper's drives are not found at {PAPER_DRIVES} (the ../shared/data folder is absent)")
    return PAPER_DRIVES


@pytest.fixture(scope="session")
def kitti04() -> Drive:
    """KITTI 04 (271 frames) as a drive."""
    from mcan.io import load_kitti_drive

    path = KITTI_POSES / "04.txt"
    if not path.is_file():
        pytest.skip(f"KITTI reference poses not found at {path} (the ../shared/data folder is absent)")
    return load_kitti_drive(path)
