"""Where a run comes from: the git commit of the code, whether its tree was dirty, package versions."""

from __future__ import annotations

import functools
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["PROJECT_ROOT", "git_info", "package_versions"]

PROJECT_ROOT = Path(__file__).resolve().parents[2]

#: Packages whose versions shape a run's numbers and files.
VERSION_PACKAGES = (
    "mcan", "numpy", "numba", "scipy", "pandas", "pyarrow", "hydra-core", "omegaconf", "hydra-optuna-sweeper",
    "optuna", "osmnx", "networkx", "mcap", "mcap-protobuf-support", "foxglove-schemas-protobuf", "protobuf",
    "rerun-sdk", "ray", "mlflow",
)


def git_info(root: Path = PROJECT_ROOT) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the checkout at ``root``.

    ``None`` where ``root`` is not a git checkout or git is not installed (an installed package).
    """
    def _git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                                 check=False)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout if out.returncode == 0 else None

    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit.strip(), "dirty": None if status is None else bool(status.strip())}


def package_versions(names: tuple[str, ...] = VERSION_PACKAGES) -> dict[str, str]:
    """Versions of Python and of ``names`` (``"not installed"`` for an absent package), looked up
    once per process and list of names."""
    return dict(_versions(names))


@functools.lru_cache(maxsize=8)
def _versions(names: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    out = [("python", platform.python_version())]
    for name in names:
        try:
            out.append((name, metadata.version(name)))
        except metadata.PackageNotFoundError:
            out.append((name, "not installed"))
    return tuple(out)
