"""``python -m pipeline.logs repair <run folder>``: complete the log files of a killed run.

Every ``.mcap`` and ``.rrd`` under the folder is checked; a file that a killed run left
without its summary/footer is rewritten with every record it holds and marked ``cut short``
(see :mod:`pipeline.logs.repair`); a file with nothing to keep is renamed ``<name>.empty`` and
the others are still repaired; a ``status.json`` left ``running`` by a process that is gone
becomes ``killed``. Exit code 0 when every file is readable afterwards, 2 with a one-line
reason otherwise (a run whose process still runs is left alone).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcan.errors import MCANError
from pipeline.common import StageError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.logs", description="Tools for the run logs.")
    sub = ap.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("repair", help="complete the .mcap/.rrd files of a run that was killed")
    rep.add_argument("folder", type=Path, help="run folder (or any folder holding run logs)")
    args = ap.parse_args(argv)
    from pipeline.logs.repair import repair_run

    try:
        done = repair_run(args.folder)
    except (StageError, MCANError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not done:
        print(f"no .mcap or .rrd files under {args.folder}")
    for r in done:
        steps = "" if r.steps is None else f", up to step {r.steps}"
        print(f"{r.action:9s} {r.path}{steps} ({r.detail})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
