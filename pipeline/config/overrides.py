"""A bad command-line override, said in one plain line.

Hydra reports a bad override (a misspelled key, an unknown group option, a value of the wrong
type) with several lines of its own and exit code 1. :func:`pipeline.run.cli` holds what Hydra
writes to stderr while it composes; when composing fails, :func:`check_overrides` composes the
same configuration again (for a sweep, with the first value of every swept key) and raises a
:class:`~mcan.errors.ConfigError` that names the override and, for a misspelled key, the nearest
valid key; an unknown option lists the group's options (without the schema's internal
``base_*`` entries). A good run composes once, as before. With Hydra's informational flags
(``--help``, ``--cfg``, ...) Hydra's own report is kept.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from mcan.errors import ConfigError

__all__ = ["check_overrides", "nearest_key"]

#: Flags after which Hydra does something else than a run (help, printing the config, ...).
_HYDRA_INFO = ("-h", "--help", "--hydra-help", "-c", "--cfg", "-i", "--info", "--shell-completion", "-sc")


def _first_value(parser: OverridesParser, text: str) -> str:
    """``text``, or for a sweep (``a=1,2``, ``range``, ``interval``, ``choice``) ``key=<first value>``."""
    override = parser.parse_override(text)
    if not override.is_sweep_override():
        return text
    if override.is_interval_sweep():
        first: Any = override.value().start
    else:
        first = next(iter(override.sweep_string_iterator()))
    return f"{override.get_key_element()}={first}"


def nearest_key(key: str, schema: Any) -> str:
    """``; did you mean <key>?`` for the valid key closest to a misspelled dotted ``key`` (or nothing)."""
    parts = key.lstrip("+~").split(".")
    node = schema
    for depth, part in enumerate(parts):
        if not OmegaConf.is_dict(node):
            return ""
        keys = [str(k) for k in node]
        if part not in keys:
            close = difflib.get_close_matches(part, keys, n=1, cutoff=0.6)
            return f"; did you mean {'.'.join([*parts[:depth], close[0]])}?" if close else \
                f"; valid keys there: {', '.join(sorted(keys))}"
        node = node[part]
    return ""


def _which(overrides: Sequence[str], key: str) -> str:
    """The override that sets ``key`` (or a key below it), else ``key`` itself."""
    bare = key.lstrip("+~")
    for o in overrides:
        k = o.lstrip("+~").split("=", 1)[0]
        if k == bare or k.startswith(bare + "."):
            return o
    return bare


def _compose(config_dir: str, overrides: Sequence[str]) -> Any:
    with initialize_config_dir(config_dir=config_dir, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides), return_hydra_config=True)


def _keys_without(config_dir: str, overrides: Sequence[str], culprit: str) -> Any:
    """The configuration composed without the failing override (where to look for the right key)."""
    from pipeline.config.schema import Config

    try:
        return _compose(config_dir, [o for o in overrides if o != culprit])
    except (ConfigCompositionException, MissingConfigException, OmegaConfBaseException):
        return OmegaConf.structured(Config)


def _plain(exc: BaseException, texts: Sequence[str], overrides: Sequence[str], config_dir: str) -> str:
    """One line for a composition error: the override, what is wrong, and what would be right."""
    if isinstance(exc, MissingConfigException):
        missing = str(exc.missing_cfg_file or "")
        group, _, option = missing.rpartition("/")
        options = [o for o in (exc.options or []) if not o.startswith("base_")]
        return f"{group}={option}: no such option in the '{group}' group; choose from {', '.join(options)}"
    cause = exc.__cause__ if isinstance(exc, ConfigCompositionException) and exc.__cause__ else exc
    if isinstance(cause, OmegaConfBaseException):
        key = str(getattr(cause, "full_key", "") or "")
        msg = str(cause).splitlines()[0]
        if key and ("not in" in msg or "not found" in msg):
            culprit = _which(overrides, key)
            hint = nearest_key(key, _keys_without(config_dir, overrides, culprit))
            return f"{_which(texts, key)}: no such key{f' {key}' if key != culprit.split('=')[0] else ''}{hint}"
        return f"{_which(texts, key) if key else 'override'}: {msg}"
    return str(exc).splitlines()[0]


def check_overrides(args: Sequence[str], *, config_dir: str) -> None:
    """Compose the configuration the command line asks for; raise a one-line ``ConfigError`` if it fails."""
    if any(a in _HYDRA_INFO or a.startswith(("--cfg=", "--info=")) for a in args):
        return
    parser = OverridesParser.create()
    texts = [a for a in args if not a.startswith("-")]
    try:
        overrides = [_first_value(parser, t) for t in texts]
    except OverrideParseException as exc:
        raise ConfigError(str(exc).splitlines()[0]) from exc
    from pipeline.config.schema import register, to_object

    register()
    try:
        to_object(_compose(config_dir, overrides))
    except (ConfigCompositionException, MissingConfigException, OmegaConfBaseException) as exc:
        raise ConfigError(_plain(exc, texts, overrides, config_dir)) from exc
