"""Small file helpers shared by the stages: atomic writes and the network parameter file.

The network parameter file is the ``network`` config group's format (``conf/network/*.yaml``)::

    # header comments (how the parameters were produced)
    sheet: {activation_radius: 4, excitation_radius: 2, gamma: 0.5, phi: 0.002, iterations: 2}
    ring: {activation_radius: 4, excitation_radius: 3, gamma: 3.0, phi: 0.005, iterations: 2}
"""

from __future__ import annotations

import errno
import os
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mcan.errors import ConfigError
from mcan.params import NetworkParams

__all__ = ["OUTPUT_ERRNOS", "load_network_yaml", "network_yaml_text", "output_error", "write_in_place",
           "write_network_yaml", "write_text_atomic"]

#: ``OSError`` numbers that mean the outputs cannot be written there (full disk, quota,
#: read-only file system, no permission, file too large): the user's to fix, not a bug.
OUTPUT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG})

_KEY_ORDER = ("activation_radius", "excitation_radius", "gamma", "phi", "iterations")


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


def _fmt(v: int | float) -> str:
    if isinstance(v, int):
        return str(v)
    return np.format_float_positional(float(v), unique=True, trim="0")


def network_yaml_text(sheet: NetworkParams, ring: NetworkParams, header: Sequence[str] = ()) -> str:
    """The ``network`` config group text: header comment lines, then ``sheet:`` and ``ring:``."""
    lines = [f"# {h}".rstrip() for h in header]
    for name, p in (("sheet", sheet), ("ring", ring)):
        d = p.to_dict()
        lines.append(f"{name}: {{" + ", ".join(f"{k}: {_fmt(d[k])}" for k in _KEY_ORDER) + "}")
    return "\n".join(lines) + "\n"


def write_network_yaml(
    path: str | os.PathLike[str], sheet: NetworkParams, ring: NetworkParams, header: Sequence[str] = ()
) -> Path:
    """Write :func:`network_yaml_text` to ``path`` atomically."""
    return write_text_atomic(path, network_yaml_text(sheet, ring, header))


def load_network_yaml(path: str | os.PathLike[str]) -> tuple[NetworkParams, NetworkParams]:
    """Read a ``network`` config file and return validated ``(sheet, ring)`` parameters.

    Raises
    ------
    ConfigError
        If the file is missing, not YAML, lacks ``sheet``/``ring``, or holds an invalid value
        (the message names the file and the parameter).
    """
    import yaml

    path = Path(path)
    try:
        d = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read network parameters ({exc})") from exc
    if not isinstance(d, dict) or "sheet" not in d or "ring" not in d:
        raise ConfigError(f"{path}: a network config needs the keys 'sheet' and 'ring'")
    try:
        return NetworkParams.from_dict(dict(d["sheet"])), NetworkParams.from_dict(dict(d["ring"]))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
