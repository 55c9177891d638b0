"""Shared fixtures: paths to the reference data beside the checkout."""

from __future__ import annotations

import signal
import subprocess
from pathlib import Path
from typing import Any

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


def release(proc: subprocess.Popen[Any]) -> None:
    """Close a started process's pipes and reap it, once it has ended or been killed (by its PID).

    For the ``finally`` of a test that reads the pipes with ``communicate()``: when an assertion
    fails before that call, the pipes would stay open until garbage collection, whose
    ``ResourceWarning`` pytest then reports as a failure of whichever test is running."""
    for pipe in (proc.stdin, proc.stdout, proc.stderr):
        if pipe is not None:
            pipe.close()
    proc.wait()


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
