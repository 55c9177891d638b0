"""``python -m pipeline.logs repair <run folder>``: complete the log files of a killed run;
``python -m pipeline.logs compare RUN_A RUN_B [...] [--drive NAME] -o OUT.rrd``: runs side by side.

Every ``.mcap`` and ``.rrd`` under the folder is checked; a file that a killed run left
without its summary/footer is rewritten with every record it holds and marked ``cut short``
(see :mod:`pipeline.logs.repair`); a file with nothing to keep is renamed ``<name>.empty`` and
the others are still repaired; a ``status.json`` left ``running`` by a process that is gone
becomes ``killed``. Exit code 0 when every file is readable afterwards, 2 with a one-line
reason otherwise (a run whose process still runs is left alone).

``compare`` writes one Rerun recording of one drive with the truth and every run's estimates
and their position errors, each named by its run folder and the overrides that differ between
the runs (:mod:`pipeline.logs.compare`). Exit code 0, or 2 with a one-line reason.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcan.errors import MCANError
from pipeline.errors import StageError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.logs", description="Tools for the run logs.")
    sub = ap.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("repair", help="complete the .mcap/.rrd files of a run that was killed")
    rep.add_argument("folder", type=Path, help="run folder (or any folder holding run logs)")
    cmp = sub.add_parser("compare", help="one Rerun recording of a drive with the estimates of several runs")
    cmp.add_argument("runs", nargs="*", type=Path, help="run folders (two or more; a sweep's job folders)")
    cmp.add_argument("--drive", help="the drive to compare (default: the first drive every run holds)")
    cmp.add_argument("-o", "--out", type=Path, required=True, help="the recording to write (.rrd)")
    args = ap.parse_args(argv)
    if args.command == "compare":
        return _compare(args)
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


def _compare(args: argparse.Namespace) -> int:
    from pipeline.logs.compare import compare, error_summary

    try:
        drive, estimates, notes = compare(args.runs, args.out, args.drive)
    except (StageError, MCANError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for note in notes:
        print(f"note: {note}")
    for e in estimates:
        print(f"{e.label}: {error_summary(e)}")
    print(f"wrote {args.out}: drive {drive}, {len(estimates[0].error) - 1} steps, {len(estimates)} estimates "
          f"(open it with: rerun {args.out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
