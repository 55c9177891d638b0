"""Run logs a person can open: an MCAP file and a Rerun recording per tracked drive.

Logging lives at the edge of the project: :mod:`mcan` knows nothing about MCAP or Rerun. The
tracker is driven here in segments of ``snapshot_every`` steps; after each segment the sinks
receive the per-step estimates of that segment (:class:`StepBlock`) and, at the ``full``
level, a snapshot of the networks (:meth:`Sink.on_snapshot`). The files are finished in a
``finally`` block, so a run that fails or is interrupted leaves complete, readable files that
hold every step up to the last finished segment; the original exception propagates.

Time stamps
-----------
Every record is stamped with ``step`` = the number of steps completed (``0`` = the start pose,
before any step; ``n`` = the state after ``n`` steps, i.e. ``TrackResult.x[n]``) and with the
simulated time ``sim_time = step * dt`` seconds. The odometry ``v[t], w[t]`` of step ``t``
(0-based) and the scale that moved during it are stamped ``step = t + 1``, together with the
pose they produced. Snapshots are taken at ``step = 0, k, 2k, ...`` and at the last step.

See ``docs/logging.md`` for what each MCAP topic and Rerun entity holds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import platform
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackResult

__all__ = [
    "LEVELS",
    "LogSettings",
    "RunMeta",
    "Sink",
    "StepBlock",
    "config_hash",
    "package_versions",
    "track_with_logs",
]

#: Logging levels: ``full`` = everything (activity snapshots included), ``light`` = poses,
#: velocities, error and scale only, ``off`` = no files.
LEVELS = ("full", "light", "off")
COMPRESSIONS = ("zstd", "lz4", "none")

#: File names inside ``out_dir``.
MCAP_NAME = "run.mcap"
#: Per-step records are handed to the sinks in blocks of at least this many steps (and, when a
#: run ends early, everything known is handed over before the files are closed).
BLOCK_STEPS = 512
RRD_NAME = "run.rrd"


@dataclass(frozen=True)
class LogSettings:
    """What to log and how.

    Attributes
    ----------
    level:
        ``"full"`` (activity snapshots, ring, poses, velocities, error, scale), ``"light"``
        (poses, velocities, error and scale only) or ``"off"`` (no files).
    snapshot_every:
        Steps between two activity snapshots (and between two hand-overs of per-step records
        to the sinks, which bounds what a failed run can lose).
    mcap, rerun:
        Write ``run.mcap`` / ``run.rrd``.
    compression:
        MCAP chunk compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
    rrd_float16:
        Store the activity maps in the ``.rrd`` as float16 (half the size; the MCAP always
        holds float32).
    """

    level: str = "full"
    snapshot_every: int = 10
    mcap: bool = True
    rerun: bool = True
    compression: str = "zstd"
    rrd_float16: bool = False

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"logs: level must be one of {LEVELS}, got {self.level!r}")
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"logs: compression must be one of {COMPRESSIONS}, got {self.compression!r}")
        k = self.snapshot_every
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"logs: snapshot_every must be a positive integer, got {k!r}")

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
        """Build from a (Hydra/OmegaConf or plain) mapping; unknown keys are an error."""
        if cfg is None:
            return cls()
        names = {f.name for f in dataclasses.fields(cls)}
        data = dict(cfg.items())
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"logs: unknown settings {unknown}; known: {sorted(names)}")
        return cls(**data)


@dataclass(frozen=True)
class RunMeta:
    """What the sinks know at the start of a run.

    Attributes
    ----------
    drive_name, n_steps, dt:
        The drive.
    scales, size, ring_neurons:
        Architecture of the tracker (metres per neuron of each sheet, neurons per axis, ring).
    settings:
        The logging settings.
    config, config_hash:
        Resolved configuration (JSON-serialisable) and its SHA-256 (:func:`config_hash`).
    seed:
        Random seed of the run, if any.
    versions:
        Package versions (:func:`package_versions`).
    extra:
        Everything else the caller passed in ``run_meta`` (stringified in the files).
    """

    drive_name: str
    n_steps: int
    dt: float
    scales: tuple[float, ...]
    size: int
    ring_neurons: int
    settings: LogSettings
    config: dict[str, Any]
    config_hash: str
    seed: int | None
    versions: dict[str, str]
    extra: dict[str, Any] = field(default_factory=dict)

    def step_ns(self, step: NDArray[np.int64] | int) -> Any:
        """``step * dt`` in integer nanoseconds (scalar or array)."""
        return np.rint(np.asarray(step, dtype=np.float64) * (self.dt * 1e9)).astype(np.int64)


@dataclass(frozen=True)
class StepBlock:
    """Per-step records of one segment of a run.

    ``steps`` are the time stamps (steps completed) of the poses in the block. The block
    starting at step 0 holds the start pose; there ``v``, ``w`` and ``scale_index`` are
    ``NaN``/``-1`` because no step led to it.

    Attributes
    ----------
    steps:
        Time stamps, shape ``(n,)``.
    v, w:
        Odometry of the step that led to each pose (m/step, rad/step).
    est_x, est_y, est_heading, true_x, true_y, true_heading:
        Estimated and ground-truth poses (m, rad).
    scale_index:
        Sheet that moved during the step (``-1`` for the start pose).
    error:
        Planar position error ``|estimate - truth|`` (m).
    """

    steps: NDArray[np.int64]
    v: NDArray[np.float64]
    w: NDArray[np.float64]
    est_x: NDArray[np.float64]
    est_y: NDArray[np.float64]
    est_heading: NDArray[np.float64]
    true_x: NDArray[np.float64]
    true_y: NDArray[np.float64]
    true_heading: NDArray[np.float64]
    scale_index: NDArray[np.int8]
    error: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.steps.size)

    @classmethod
    def concat(cls, blocks: Sequence[StepBlock]) -> StepBlock:
        """One block holding every record of ``blocks`` (in order)."""
        names = [f.name for f in dataclasses.fields(cls)]
        if not blocks:
            return cls(
                **{
                    n: np.zeros(
                        0,
                        np.int8 if n == "scale_index" else np.int64 if n == "steps" else np.float64,
                    )
                    for n in names
                }
            )
        return cls(**{n: np.concatenate([getattr(b, n) for b in blocks]) for n in names})


@runtime_checkable
class Sink(Protocol):
    """Receiver of the records of one run."""

    def on_start(self, meta: RunMeta, drive: Drive) -> None:
        """Open the output; ``drive`` gives the ground truth of the whole drive."""

    def on_steps(self, block: StepBlock) -> None:
        """Per-step records of the next segment."""

    def on_snapshot(self, step: int, tracker: Tracker) -> None:
        """State of the networks after ``step`` steps (``full`` level only)."""

    def on_finish(self, result: TrackResult | None, error: BaseException | None = None) -> None:
        """Finish the output. ``result`` is the (possibly partial) result, ``error`` the
        exception that ended the run early, if any. Must not raise for a run's error."""


# --------------------------------------------------------------------------------------------
# run metadata
# --------------------------------------------------------------------------------------------
def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    try:  # OmegaConf containers
        from omegaconf import OmegaConf

        if OmegaConf.is_config(obj):
            return _jsonable(OmegaConf.to_container(obj, resolve=True))
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    return str(obj)


def config_hash(config: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON (sorted keys, no spaces) of a configuration."""
    text = json.dumps(_jsonable(config), sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


_VERSION_PACKAGES = (
    "mcan",
    "numpy",
    "numba",
    "scipy",
    "mcap",
    "mcap-protobuf-support",
    "foxglove-schemas-protobuf",
    "protobuf",
    "rerun-sdk",
    "hydra-core",
    "omegaconf",
)


def package_versions() -> dict[str, str]:
    """Versions of Python and of the packages that shape a run and its files."""
    out = {"python": platform.python_version()}
    for name in _VERSION_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _build_meta(tracker: Tracker, drive: Drive, settings: LogSettings, run_meta: Mapping[str, Any]) -> RunMeta:
    extra = {str(k): _jsonable(v) for k, v in run_meta.items() if k not in ("config", "seed")}
    config = run_meta.get("config")
    cfg = _jsonable(config) if config is not None else {"tracker": _jsonable(tracker.config)}
    if not isinstance(cfg, dict):
        cfg = {"config": cfg}
    seed = run_meta.get("seed")
    cfg_tracker = tracker.config
    return RunMeta(
        drive_name=drive.name,
        n_steps=drive.n_steps,
        dt=float(drive.dt),
        scales=tuple(float(s) for s in cfg_tracker.scales),
        size=int(cfg_tracker.size),
        ring_neurons=int(cfg_tracker.ring_neurons),
        settings=settings,
        config=cfg,
        config_hash=config_hash(cfg),
        seed=None if seed is None else int(seed),
        versions=package_versions(),
        extra={
            "tracker_config": _jsonable(cfg_tracker),
            "drive_meta": _jsonable(drive.meta),
            **extra,
        },
    )


# --------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------
def _block(
    drive: Drive,
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    h: NDArray[np.float64],
    scale: NDArray[np.int8],
    lo: int,
    hi: int,
) -> StepBlock:
    """Records of poses ``lo .. hi - 1``; ``x, y, h`` hold exactly those poses, ``scale`` the
    scale of the steps that led to them (``lo == 0``: the start pose, with no step)."""
    steps = np.arange(lo, hi, dtype=np.int64)
    first = 1 if lo == 0 else 0
    v = np.full(steps.size, np.nan)
    w = np.full(steps.size, np.nan)
    sc = np.full(steps.size, -1, dtype=np.int8)
    v[first:] = drive.v[lo + first - 1 : hi - 1]
    w[first:] = drive.w[lo + first - 1 : hi - 1]
    sc[first:] = scale
    tx, ty, th = drive.x[lo:hi], drive.y[lo:hi], drive.heading[lo:hi]
    err = np.hypot(x - tx, y - ty)
    return StepBlock(steps, v, w, x, y, h, tx, ty, th, sc, err)


def _partial_result(
    xs: list[NDArray[Any]],
    ys: list[NDArray[Any]],
    hs: list[NDArray[Any]],
    scales: list[NDArray[Any]],
    wraps: list[NDArray[Any]],
    n_scales: int,
) -> TrackResult:
    return TrackResult(
        x=np.concatenate(xs),
        y=np.concatenate(ys),
        heading=np.concatenate(hs),
        scale_index=np.concatenate(scales) if scales else np.zeros(0, np.int8),
        wraps=np.concatenate(wraps) if wraps else np.zeros((0, n_scales, 2), np.int32),
    )


def _make_sinks(out_dir: Path, settings: LogSettings) -> list[Sink]:
    sinks: list[Sink] = []
    if settings.mcap:
        from pipeline.logs.mcap_sink import McapSink

        sinks.append(McapSink(out_dir / MCAP_NAME, compression=settings.compression))
    if settings.rerun:
        from pipeline.logs.rerun_sink import RerunSink

        sinks.append(RerunSink(out_dir / RRD_NAME, float16=settings.rrd_float16))
    return sinks


def track_with_logs(
    tracker: Tracker,
    drive: Drive,
    out_dir: str | Path,
    settings: LogSettings | None = None,
    *,
    run_meta: Mapping[str, Any] | None = None,
    sinks: Sequence[Sink] | None = None,
) -> TrackResult:
    """Track ``drive`` from the tracker's current state and log the run.

    Parameters
    ----------
    tracker:
        A tracker set to the drive's start pose (e.g. freshly built or :meth:`Tracker.reset`).
    drive:
        The drive (odometry and ground truth).
    out_dir:
        Folder of the files (``run.mcap``, ``run.rrd``); created if missing.
    settings:
        What to log (default :class:`LogSettings`).
    run_meta:
        ``config`` (the resolved configuration, hashed into the files), ``seed`` and any other
        JSON-serialisable facts about the run, stored as file metadata.
    sinks:
        Sinks to use instead of the ones ``settings`` selects (mainly for tests).

    Returns
    -------
    TrackResult
        The same estimates as ``tracker.run(drive.v, drive.w)``.

    Raises
    ------
    BaseException
        Whatever ended the run (``NetworkCollapseError``, ``KeyboardInterrupt``, an error of a
        sink, ...), after every sink has finished its file with what was logged so far.
    """
    settings = settings or LogSettings()
    if not settings.enabled and sinks is None:
        return tracker.run(drive.v, drive.w)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = _build_meta(tracker, drive, settings, run_meta or {})
    active: list[Sink] = []
    result: TrackResult | None = None
    error: BaseException | None = None
    n_scales = len(tracker.config.scales)
    start = tracker.pose
    xs, ys, hs = [np.array([start.x])], [np.array([start.y])], [np.array([start.heading])]
    scs: list[NDArray[Any]] = [np.zeros(0, np.int8)]
    wrs: list[NDArray[Any]] = []
    sent = [0, 0]  # pieces of xs already handed to the sinks, poses already handed

    def deliver() -> None:
        """Hand the not yet delivered poses to every sink, as one block."""
        p, lo = sent
        if p == len(xs):
            return
        x, y, h = (np.concatenate(a[p:]) for a in (xs, ys, hs))
        block = _block(drive, x, y, h, np.concatenate(scs[p:]), lo, lo + x.size)
        sent[:] = [len(xs), lo + x.size]
        for sink in active:
            sink.on_steps(block)

    try:
        for sink in sinks if sinks is not None else _make_sinks(out, settings):
            sink.on_start(meta, drive)
            active.append(sink)
        if settings.snapshots:
            for sink in active:
                sink.on_snapshot(0, tracker)
        k = settings.snapshot_every
        total = drive.n_steps
        for lo in range(0, total, k):
            hi = min(lo + k, total)
            r = tracker.run(drive.v[lo:hi], drive.w[lo:hi])
            xs.append(r.x[1:])
            ys.append(r.y[1:])
            hs.append(r.heading[1:])
            scs.append(r.scale_index)
            wrs.append(r.wraps)
            if hi + 1 - sent[1] >= BLOCK_STEPS:
                deliver()
            if settings.snapshots:
                for sink in active:
                    sink.on_snapshot(hi, tracker)
        deliver()
        result = _partial_result(xs, ys, hs, scs, wrs, n_scales)
        return result
    except BaseException as exc:
        error = exc
        result = _partial_result(xs, ys, hs, scs, wrs, n_scales)
        raise
    finally:
        close_errors: list[BaseException] = []
        if error is not None:  # hand over what is known before closing
            try:
                deliver()
            except BaseException as exc:
                close_errors.append(exc)
        for sink in active:
            try:
                sink.on_finish(result, error)
            except BaseException as exc:  # keep closing the others; report below
                close_errors.append(exc)
        if close_errors and error is None:
            raise close_errors[0]
        if close_errors:  # the run's own error propagates; say what else went wrong
            print(
                f"logs: {len(close_errors)} sink(s) failed while closing after {error!r}: {close_errors[0]!r}",
                file=sys.stderr,
            )


def error_status(error: BaseException | None, result: TrackResult | None) -> dict[str, str]:
    """Status record of a run: ``ok``, ``failed`` or ``interrupted``, with the error and the
    number of steps that were logged."""
    steps = "0" if result is None else str(int(result.scale_index.size))
    if error is None:
        return {"status": "ok", "steps_logged": steps}
    status = "interrupted" if isinstance(error, KeyboardInterrupt | SystemExit) else "failed"
    out = {
        "status": status,
        "error_type": type(error).__name__,
        "error": str(error),
        "steps_logged": steps,
    }
    failed_step = getattr(error, "step", None)
    if isinstance(failed_step, int) and not isinstance(failed_step, bool):
        out["failed_step"] = str(failed_step)
    return out


def finite_or_none(x: float) -> float | None:
    """``x`` if finite, else ``None`` (for JSON)."""
    return x if math.isfinite(x) else None
