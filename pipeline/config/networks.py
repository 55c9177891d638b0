"""Network parameter files (``conf/network/*.yaml`` format) and the trackers they configure.

The file format::

    # header comments (how the parameters were produced)
    sheet: {activation_radius: 4, excitation_radius: 2, gamma: 0.5, phi: 0.002, iterations: 2}
    ring: {activation_radius: 4, excitation_radius: 3, gamma: 3.0, phi: 0.005, iterations: 2}
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from mcan.errors import ConfigError
from mcan.params import NetworkParams
from mcan.tracker import TrackerConfig
from pipeline.config.schema import Config, NetworkConf, ParamsConf
from pipeline.errors import StageError
from pipeline.records.files import write_text_atomic


def to_params(p: ParamsConf) -> NetworkParams:
    """Schema -> validated library parameters."""
    return NetworkParams(**asdict(p))


def network_params(net: NetworkConf) -> tuple[NetworkParams, NetworkParams]:
    """``(sheet, ring)`` parameters of a network config."""
    return to_params(net.sheet), to_params(net.ring)


def network_conf(path: Path) -> NetworkConf:
    """A network parameter file (``conf/network/*.yaml`` format) as a :class:`NetworkConf`."""
    sheet, ring = load_network_yaml(path)
    return NetworkConf(sheet=ParamsConf(**sheet.to_dict()), ring=ParamsConf(**ring.to_dict()), source=str(path),
                       file=str(path))


def network_text(net: NetworkConf, header: str = "") -> str:
    """The parameter file text of a :class:`NetworkConf`."""
    return network_yaml_text(*network_params(net), header.splitlines())


def tracker_configs(cfg: Config, net: NetworkConf) -> dict[str, TrackerConfig]:
    """One :class:`~mcan.tracker.TrackerConfig` per tracker of the ``model`` group."""
    sheet, ring = network_params(net)
    if not cfg.model.trackers:
        raise StageError("model.trackers is empty: choose model=both, multiscale, singlescale or custom")
    return {
        name: TrackerConfig(
            scales=tuple(spec.scales), size=spec.size, sheet=sheet, ring=ring,
            ring_neurons=cfg.model.ring_neurons, compensate_gain=cfg.model.compensate_gain,
            max_speed=cfg.model.max_speed, max_turn=cfg.model.max_turn,
        )
        for name, spec in cfg.model.trackers.items()
    }


_KEY_ORDER = ("activation_radius", "excitation_radius", "gamma", "phi", "iterations")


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
