"""Writing run-folder files safely: atomic writes, in-place rewrites on a full disk, output errors."""

from __future__ import annotations

import errno
import json
import os
import uuid
from pathlib import Path
from typing import Any

import pandas as pd

OUTPUT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG})


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary sibling and a rename.

    The file appears whole or not at all; an existing file is only replaced once the new
    content is on disk, so an error never leaves a truncated or corrupted file behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with tmp.open("w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_in_place(path: Path, text: str) -> bool:
    """Overwrite a small existing file in the disk space it already has (a full disk has no room
    for a temporary sibling); ``False`` when the text would need more room than the file holds,
    in which case the file is left as it was."""
    data = text.encode("utf-8")
    try:
        held = path.stat().st_blocks * 512
    except OSError:
        return False
    if len(data) > held:
        return False
    with path.open("r+b") as fh:
        fh.write(data)
        fh.truncate(len(data))
        fh.flush()
        os.fsync(fh.fileno())
    return True


def output_error(exc: BaseException) -> OSError | None:
    """The ``OSError`` of :data:`OUTPUT_ERRNOS` behind ``exc`` (itself, or what caused it), if any."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if isinstance(cur, OSError) and cur.errno in OUTPUT_ERRNOS:
            return cur
        cur = cur.__cause__ or cur.__context__
    return None


def write_csv_atomic(frame: pd.DataFrame, path: Path) -> Path:
    """Write a table as CSV atomically."""
    return write_text_atomic(path, frame.to_csv(index=False))


def write_json_atomic(obj: Any, path: Path) -> Path:
    """Write JSON atomically (NaN is refused: it would be silent)."""
    return write_text_atomic(path, json.dumps(obj, indent=2, allow_nan=False, default=str) + "\n")
