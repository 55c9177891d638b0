"""Settings of the run logs and their check (``logs.*`` in the configuration)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from mcan.errors import ConfigError
from pipeline.config.schema import LogsConf

__all__ = ["BLOCK_STEPS", "COMPRESSIONS", "FLUSH_SECONDS", "LEVELS", "LIVE_URL", "LogSettings", "check_live_viewer",
           "check_logs", "live_url_problem"]

#: Logging levels: ``full`` = everything (activity snapshots included), ``light`` = poses,
#: velocities, error and scale only, ``off`` = no files.
LEVELS = ("full", "light", "off")
COMPRESSIONS = ("zstd", "lz4", "none")
#: Per-step records reach the files at least every this many steps ...
BLOCK_STEPS = 2048
#: ... and at least every this many seconds of wall time.
FLUSH_SECONDS = 1.0
#: Where ``logs.live=true`` streams the Rerun recordings by default: the viewer ``rerun`` starts
#: on this machine (it listens on port 9876 unless told otherwise); set in the config schema.
LIVE_URL: str = LogsConf.live_url
_LIVE_SCHEMES = {"rerun": 443, "rerun+https": 443, "rerun+http": 80}
#: How long the check before a run waits for the live viewer to answer (s).
LIVE_TIMEOUT_S = 3.0


def live_url_problem(url: Any) -> str | None:
    """What is wrong with a Rerun viewer URL (``None``: nothing): the scheme must be ``rerun+http``,
    ``rerun+https`` or ``rerun``, with a host, and the path ``/proxy``, as Rerun's ``GrpcSink`` takes it."""
    from urllib.parse import urlsplit

    want = "a Rerun viewer URL such as rerun+http://127.0.0.1:9876/proxy"
    if not isinstance(url, str):
        return want
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError:
        return want
    if parts.scheme not in _LIVE_SCHEMES or not parts.hostname or parts.path != "/proxy" or port == 0:
        return want
    return None


def _problems(level: Any, snapshot_every: Any, viewer_every: Any, compression: Any,
              flags: Mapping[str, Any], live_url: Any = LIVE_URL) -> list[tuple[str, Any, str]]:
    out: list[tuple[str, Any, str]] = []
    if level not in LEVELS:
        out.append(("level", level, f"one of {', '.join(LEVELS)}"))
    if isinstance(snapshot_every, bool) or not isinstance(snapshot_every, int) or snapshot_every < 1:
        out.append(("snapshot_every", snapshot_every, "an integer >= 1 (steps between two activity snapshots)"))
    if isinstance(viewer_every, bool) or not isinstance(viewer_every, int) or viewer_every < 1:
        out.append(("viewer_every", viewer_every, "an integer >= 1 (steps between two records of the viewer topics)"))
    if compression not in COMPRESSIONS:
        out.append(("compression", compression, f"one of {', '.join(COMPRESSIONS)}"))
    for name, val in flags.items():
        if not isinstance(val, bool):
            out.append((name, val, "true or false"))
    wrong_url = live_url_problem(live_url)
    if wrong_url:
        out.append(("live_url", live_url, wrong_url))
    if flags.get("live") is True and (level == "off" or flags.get("rerun") is False):
        out.append(("live", True, "false when no Rerun recording is written (logs.live streams the run.rrd "
                    "recording: it needs logs.rerun=true and logs.level full or light)"))
    return out


@dataclass(frozen=True)
class LogSettings:
    """What to log and how.

    Attributes
    ----------
    level:
        ``"full"`` (activity snapshots, ring, poses, velocities, error, scale), ``"light"``
        (poses, velocities, error and scale only) or ``"off"`` (no files).
    snapshot_every:
        Steps between two activity snapshots (every snapshot is in both files, exactly).
    viewer_every:
        Steps between two records of the MCAP's plotted metrics, activity images and ring
        drawing, and between two poses of its drawn paths; the frame transforms and map fixes
        are at every step, and every per-step record and every snapshot is in the MCAP's
        block topics regardless.
    mcap, rerun:
        Write ``run.mcap`` / ``run.rrd``.
    compression:
        MCAP chunk compression: ``"lz4"`` (default: the fastest to write), ``"zstd"`` (smallest) or ``"none"``.
    rrd_float16:
        Store the activity crops in the ``.rrd`` as float16 (the MCAP always holds float32).
    live:
        Also stream each Rerun recording, as it is written, to the viewer at ``live_url``
        (the ``.rrd`` file is written all the same; see docs/logging.md, "Live").
    live_url:
        The viewer's gRPC URL (default :data:`LIVE_URL`, the viewer ``rerun`` starts here).
    """

    level: str = "full"
    snapshot_every: int = 10
    viewer_every: int = 50
    mcap: bool = True
    rerun: bool = True
    compression: str = "lz4"
    rrd_float16: bool = False
    live: bool = False
    live_url: str = LIVE_URL

    def __post_init__(self) -> None:
        flags = {"mcap": self.mcap, "rerun": self.rerun, "rrd_float16": self.rrd_float16, "live": self.live}
        bad = _problems(self.level, self.snapshot_every, self.viewer_every, self.compression, flags, self.live_url)
        if bad:
            key, val, want = bad[0]
            raise ConfigError(f"logs.{key}={val!r}: must be {want}")

    @property
    def enabled(self) -> bool:
        """Whether any file is written."""
        return self.level != "off" and (self.mcap or self.rerun)

    @property
    def snapshots(self) -> bool:
        """Whether activity snapshots are logged."""
        return self.level == "full"

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> LogSettings:
        """Build from a plain mapping of these fields; an unknown key is an error."""
        if cfg is None:
            return cls()
        names = [f.name for f in dataclasses.fields(cls)]
        data = dict(cfg.items())
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ConfigError(f"logs: unknown settings {unknown}; known: {sorted(names)}")
        return cls(**data)

    @classmethod
    def from_config(cls, logs: Any) -> LogSettings:
        """Build from the run configuration's ``logs`` node (``LogsConf``): the fields it has
        with these names; its other keys (``max_drives``, ...) are not about the files."""
        names = [f.name for f in dataclasses.fields(cls)]
        return cls(**{n: getattr(logs, n) for n in names if hasattr(logs, n)})


def check_logs(cfg: Any) -> None:
    """Check the ``logs`` settings of a run configuration before any stage runs.

    Raises
    ------
    ConfigError
        Naming the key and the bad value (``logs.level``, ``logs.snapshot_every``, ``logs.viewer_every``,
        ``logs.compression``, ``logs.mcap``/``rerun``/``rrd_float16``/``live``, ``logs.live_url``,
        ``logs.max_drives``).
    """
    logs = cfg.logs
    flags = {n: getattr(logs, n) for n in ("mcap", "rerun", "rrd_float16", "live") if hasattr(logs, n)}
    bad = _problems(logs.level, logs.snapshot_every, getattr(logs, "viewer_every", 50), logs.compression, flags,
                    getattr(logs, "live_url", LIVE_URL))
    md = getattr(logs, "max_drives", None)
    if md is not None and (isinstance(md, bool) or not isinstance(md, int) or md < 0):
        bad.append(("max_drives", md, "null (every drive) or an integer >= 0"))
    if bad:
        key, val, want = bad[0]
        raise ConfigError(f"logs.{key}={val!r}: must be {want}")


def check_live_viewer(cfg: Any) -> None:
    """``logs.live=true``: the viewer at ``logs.live_url`` answers as a Rerun viewer does, before
    any stage runs (a stage that tracks streams to it). Within about :data:`LIVE_TIMEOUT_S`
    seconds: a TCP connection, then the (empty) gRPC call with which Rerun's SDK sends its
    messages; anything else listening there refuses that call.

    Raises
    ------
    ConfigError
        Nothing answers at ``logs.live_url``, or something that is not a Rerun viewer.
    """
    logs = cfg.logs
    if not getattr(logs, "live", False) or "track" not in cfg.stages:
        return
    import socket
    from urllib.parse import urlsplit

    import grpc

    url = logs.live_url
    parts = urlsplit(url)
    host, port = parts.hostname or "", parts.port or _LIVE_SCHEMES[parts.scheme]
    start = "start one with `rerun` (it listens on port 9876; `rerun --port <port>` for another) or give its URL"
    try:
        socket.create_connection((host, port), timeout=LIVE_TIMEOUT_S).close()
    except OSError as exc:
        raise ConfigError(f"logs.live_url={url}: no Rerun viewer answers there ({exc.strerror or exc}); "
                          f"{start}") from None
    target = f"{host}:{port}"
    channel = (grpc.insecure_channel(target) if parts.scheme == "rerun+http"
               else grpc.secure_channel(target, grpc.ssl_channel_credentials()))
    write = channel.stream_unary("/rerun.sdk_comms.v1alpha1.MessageProxyService/WriteMessages",
                                 request_serializer=bytes, response_deserializer=bytes)
    try:
        write(iter(()), timeout=LIVE_TIMEOUT_S)
    except grpc.RpcError as exc:
        code = exc.code() if isinstance(exc, grpc.Call) else None
        raise ConfigError(f"logs.live_url={url}: something answers there, but not as a Rerun viewer does "
                          f"({code.name if code else exc}); {start}") from None
    finally:
        channel.close()
