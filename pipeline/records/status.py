"""``status.json``: the record every run folder holds of how the run went.

Written when the run starts (``status: running``) and rewritten when it ends, atomically each
time, so the file is always whole::

    {"status": "ok" | "failed" | "interrupted" | "running",
     "error": {"type": "ConfigError", "message": "..."} | null,
     "started": "2026-12-13T18:53:21.123+00:00", "ended": ..., "duration_s": ...,
     "command": "python -m pipeline seed=1", "overrides": ["seed=1"], "cwd": ..., "run_dir": ...,
     "git": {"commit": "...", "dirty": false}, "versions": {...}, "pid": ..., "host": ...,
     "pid_started": <the process's start time, s since the epoch>,
     "attempts": [...earlier attempts of a resumed run...]}

A folder whose ``status.json`` still says ``running`` after its process is gone was killed
(``kill -9``, power loss): the pid and host say which process it was, and
:func:`process_alive` tells whether it still runs (on this host).
"""

from __future__ import annotations

import errno
import json
import os
import shlex
import socket
import sys
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import psutil

from pipeline.records.files import write_in_place, write_text_atomic
from pipeline.records.provenance import git_info, package_versions

__all__ = ["STATUS", "RunRecord", "command_line", "process_alive", "read_status", "this_process"]

STATUS = "status.json"


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command that started this process, as a shell line (``python -m pipeline ...``)."""
    argv = list(sys.argv if argv is None else argv)
    if argv and argv[0].endswith(("pipeline/__main__.py", "pipeline/run.py")):
        argv = ["python", "-m", "pipeline", *argv[1:]]
    return shlex.join(argv)


def read_status(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The ``status.json`` of a run folder, or ``None`` when it has none (or it is unreadable)."""
    path = Path(run_dir) / STATUS
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def this_process() -> dict[str, Any]:
    """``pid``, ``host`` and ``pid_started`` (the start time, s since the epoch) of this process."""
    return {"pid": os.getpid(), "host": socket.gethostname(), "pid_started": psutil.Process().create_time()}


def process_alive(record: dict[str, Any]) -> bool | None:
    """Whether the process a status record names still runs: ``None`` when it ran on another host.

    The pid and its start time must both match, so a pid the system gave to a later process does
    not count.
    """
    if record.get("host") != socket.gethostname():
        return None
    try:
        proc = psutil.Process(int(record["pid"]))
    except (psutil.NoSuchProcess, KeyError, TypeError, ValueError):
        return False
    started = record.get("pid_started")
    return started is None or abs(proc.create_time() - float(started)) < 1e-3


class RunRecord:
    """The status record of one run folder (see the module docstring)."""

    def __init__(self, run_dir: Path, data: dict[str, Any]) -> None:
        self.run_dir = run_dir
        self.data = data
        self._t0 = time.monotonic()
        self.write_error: OSError | None = None  # the last write of the record failed with this

    @classmethod
    def start(cls, run_dir: str | os.PathLike[str], *, overrides: Sequence[str] = (),
              extra: dict[str, Any] | None = None) -> RunRecord:
        """Write ``status: running`` with the provenance of this process; keep earlier attempts."""
        run_dir = Path(run_dir)
        attempts: list[dict[str, Any]] = []
        old = read_status(run_dir)
        if old is not None:
            attempts = [*old.get("attempts", []),
                        {k: old.get(k) for k in ("status", "error", "started", "ended", "command")}]
        data: dict[str, Any] = {
            "status": "running", "error": None, "started": _now(), "ended": None, "duration_s": None,
            "command": command_line(), "overrides": list(overrides), "cwd": str(Path.cwd()),
            "run_dir": str(run_dir.resolve()), "git": git_info(), "versions": package_versions(),
            **this_process(), **(extra or {}),
        }
        if attempts:
            data["attempts"] = attempts
        rec = cls(run_dir, data)
        rec._write()
        if rec.write_error is not None:  # no record, no run: the folder cannot be written
            raise rec.write_error
        return rec

    def finish(self, status: str, error: BaseException | None = None, **extra: Any) -> None:
        """Rewrite the record with the final ``status`` (``ok``, ``failed``, ``interrupted``)."""
        self.data.update(status=status, ended=_now(), duration_s=round(time.monotonic() - self._t0, 3), **extra)
        if error is not None:
            self.data["error"] = {"type": type(error).__name__, "message": str(error) or type(error).__name__}
        self._write()

    @property
    def error_line(self) -> str:
        """One line: ``failed: ConfigError: ...`` (empty while running or when ok)."""
        err = self.data.get("error")
        return f"{self.data['status']}: {err['type']}: {err['message']}" if err else ""

    def _write(self) -> None:
        """Write the record atomically; on a full disk, over the old record in the room it has.

        A record that cannot be written at all is kept in :attr:`write_error` (and the old
        file is left whole), so that the caller can say so; it never raises for it.
        """
        text = json.dumps(self.data, indent=2, default=str) + "\n"
        path = self.run_dir / STATUS
        try:
            write_text_atomic(path, text)
            self.write_error = None
        except OSError as exc:
            try:
                kept = exc.errno in (errno.ENOSPC, errno.EDQUOT) and write_in_place(path, text)
            except OSError:
                kept = False
            self.write_error = None if kept else exc
