"""``resume=<run folder>``: continue an interrupted run in its own folder.

``python -m pipeline resume=outputs/runs/2026-12-13/18-53-21_tune`` (or ``make tune
ARGS='resume=...'``) re-runs the stages with the overrides that run was started with (its
``.hydra/overrides.yaml``) into the same folder; overrides given beside ``resume=`` replace
stored ones with the same key or are added. The genetic algorithm picks up its checkpoint
(``tune/checkpoint.json``, ``ga.resume=true``), so only the unfinished generations are run;
the other stages are deterministic and are re-run. ``status.json`` keeps the earlier attempts.

A run that is still running (its ``status.json`` names a live process) is refused, so two
processes never write one folder; so is a run on another host that still says ``running``
(whether it lives cannot be told from here), and a run that finished ``ok`` (nothing to resume).
"""

from __future__ import annotations

from pathlib import Path

import yaml

from mcan.errors import ConfigError
from pipeline.records.status import process_alive, read_status

__all__ = ["resume_args"]


def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def resume_args(args: list[str]) -> list[str]:
    """Command-line arguments with ``resume=<run folder>`` expanded (unchanged without it)."""
    resume = [a for a in args if a.startswith("resume=")]
    if not resume:
        return args
    if len(resume) > 1:
        raise ConfigError("resume= is given more than once")
    folder = Path(resume[0].split("=", 1)[1]).expanduser()
    stored = folder / ".hydra" / "overrides.yaml"
    if not stored.is_file():
        raise ConfigError(f"resume={folder}: not a run folder (no {stored.relative_to(folder)} in it)")
    if any(a in ("-m", "--multirun") for a in args):
        raise ConfigError("resume= continues one run; it cannot be combined with --multirun")
    _check_resumable(folder)
    try:
        old = [str(o) for o in yaml.safe_load(stored.read_text()) or []]
    except yaml.YAMLError as exc:
        raise ConfigError(f"resume={folder}: cannot read {stored} ({exc})") from exc
    given = [a for a in args if not a.startswith("resume=")]
    flags = [a for a in given if a.startswith("-")]
    new = [a for a in given if not a.startswith("-")]
    replaced = {_key(a) for a in new}
    kept = [o for o in old if _key(o) not in replaced and not _key(o).startswith("hydra.run.dir")]
    return [*flags, *kept, *new, f"hydra.run.dir={folder.resolve()}"]


def _check_resumable(folder: Path) -> None:
    """Refuse a run that is still running, may be running elsewhere, or finished ``ok``."""
    status = read_status(folder)
    if status is None:
        return
    state, pid, host = status.get("status"), status.get("pid"), status.get("host")
    if state == "running":
        alive = process_alive(status)
        if alive:
            raise ConfigError(f"resume={folder}: that run is still running (pid {pid} on {host}, started "
                              f"{status.get('started')}); wait for it to end, or stop it (kill {pid}), then resume")
        if alive is None:
            raise ConfigError(f"resume={folder}: status.json says the run is running on host {host} (pid {pid}); "
                              f"resume it there, where it can be told whether it still runs")
    if state == "ok":
        raise ConfigError(f"resume={folder}: that run finished ok at {status.get('ended')}; there is nothing to "
                          "resume (start a new run to run it again)")
