"""What the sinks receive: the run's metadata, blocks of per-step records and snapshots."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
import uuid
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackResult
from pipeline.logs.settings import LogSettings
from pipeline.records import provenance

if TYPE_CHECKING:
    from pipeline.logs.activity import SnapshotBatch

__all__ = [
    "Event",
    "RunMeta",
    "Sink",
    "Snapshot",
    "StepBlock",
    "build_meta",
    "config_hash",
    "error_status",
    "heading_deg",
    "package_versions",
    "place",
    "wraps_edge",
]

#: Drive metadata keys that may give the Unix time of the drive's first pose (seconds).
TIME_KEYS = ("t0_unix_s", "start_time_unix_s", "time_origin_unix_s")


@dataclass(frozen=True)
class RunMeta:
    """What the sinks know at the start of a run.

    Attributes
    ----------
    drive_name, n_steps, dt:
        The drive (``dt`` in seconds per step).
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
    model:
        Name of the tracker model (``multi``, ``single``, ...).
    recording_id:
        Identifier of this run, model and drive (Rerun recording id; also in the MCAP).
    origin:
        ``(x0, y0)`` in metres of the drive's coordinates: the local frame ``map`` has its
        origin there (positions in the files are ``x - x0``, ``y - y0``).
    crs:
        Coordinate reference system of the drive's coordinates (e.g. ``EPSG:32635``), if known.
    time_origin_ns, time_source:
        Unix time (ns) of step 0 and where it comes from (``drive`` = the data's own time,
        ``run start`` = the wall clock when logging started). Record times are
        ``time_origin_ns + step * dt``.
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
    model: str = ""
    recording_id: str = ""
    origin: tuple[float, float] = (0.0, 0.0)
    crs: str | None = None
    time_origin_ns: int = 0
    time_source: str = "run start"
    extra: dict[str, Any] = field(default_factory=dict)

    def step_ns(self, step: NDArray[np.int64] | int) -> Any:
        """Unix time in integer nanoseconds of ``step`` (scalar or array)."""
        rel = np.rint(np.asarray(step, dtype=np.float64) * (self.dt * 1e9)).astype(np.int64)
        return rel + np.int64(self.time_origin_ns)


@dataclass(frozen=True)
class Snapshot:
    """Activity of every network after ``step`` steps (exact float32 values).

    ``crops[k]`` is ``(row0, col0, values)``: a window of sheet ``k`` that holds all its
    non-zero cells (the activity is exactly zero outside it; rows = y, columns = x), cut on
    the torus: ``values[i, j]`` is cell ``((row0 + i) % size, (col0 + j) % size)``, so a bump
    across the sheet's edge keeps a small window. :attr:`peaks` gives each sheet's largest
    value; ``ring`` is the ring activity per neuron. ``est_x, est_y, est_heading`` is the
    estimated pose (local frame, rad).
    """

    step: int
    crops: tuple[tuple[int, int, NDArray[np.float32]], ...]
    ring: NDArray[np.float32]
    size: int
    est_x: float
    est_y: float
    est_heading: float

    @property
    def peaks(self) -> tuple[float, ...]:
        """Largest activity of each sheet."""
        return tuple(float(a.max()) if a.size else 0.0 for _, _, a in self.crops)

    def full(self, k: int) -> NDArray[np.float32]:
        """Sheet ``k`` as an ``N x N`` array."""
        return place(self.crops[k], self.size)


def heading_deg(rad: ArrayLike) -> NDArray[np.float64]:
    """Headings (rad, counter-clockwise from east, unwrapped) as both log files show them: degrees
    wrapped to [-180, 180)."""
    return np.asarray(np.mod(np.degrees(np.asarray(rad, dtype=np.float64)) + 180.0, 360.0) - 180.0)


def wraps_edge(crop: tuple[int, int, NDArray[Any]], size: int) -> bool:
    """Whether a crop ``(row0, col0, values)`` runs across the sheet's edge (see :class:`Snapshot`)."""
    r0, c0, a = crop
    return r0 + a.shape[0] > size or c0 + a.shape[1] > size


def place(crop: tuple[int, int, NDArray[Any]], size: int) -> NDArray[np.float32]:
    """The ``size x size`` sheet holding ``crop`` (zero elsewhere; windows wrap on the torus)."""
    out = np.zeros((size, size), np.float32)
    r0, c0, a = crop
    if wraps_edge(crop, size):
        out[np.ix_((r0 + np.arange(a.shape[0])) % size, (c0 + np.arange(a.shape[1])) % size)] = a
    else:
        out[r0 : r0 + a.shape[0], c0 : c0 + a.shape[1]] = a
    return out


@dataclass(frozen=True)
class Event:
    """A scale switch (``kind = "scale"``: the moving sheet changed to ``sheet``) or a
    wraparound (``kind = "wrap"``: ``sheet``'s bump crossed its edge along ``axis``)."""

    step: int
    kind: str
    sheet: int
    text: str


@dataclass(frozen=True)
class StepBlock:
    """Per-step records of one segment of a run, and what happened in it.

    ``steps`` are the time stamps (steps completed) of the poses in the block. The block
    starting at step 0 holds the start pose; there ``v``, ``w`` are ``NaN`` and
    ``scale_index`` is ``-1`` because no step led to it. Positions are in the local frame
    (:attr:`RunMeta.origin` subtracted), headings counter-clockwise from east (rad).

    Attributes
    ----------
    steps, v, w:
        Time stamps, and the odometry of the step that led to each pose (m/step, rad/step).
    est_x, est_y, est_heading, true_x, true_y, true_heading:
        Estimated and ground-truth poses (m, rad).
    scale_index:
        Sheet that moved during the step (``-1`` for the start pose).
    error, heading_error:
        ``|estimate - truth|`` (m) and the estimate's heading minus the truth's, wrapped to
        ``(-pi, pi]`` (rad).
    wraps:
        Wraparound counters per pose and sheet (x, y), shape ``(n, n_scales, 2)``.
    activity, events:
        The snapshots taken in the block (``full`` level; ``None`` without any), packed, and the
        scale switches / wraparounds.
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
    heading_error: NDArray[np.float64]
    wraps: NDArray[np.int32]
    activity: SnapshotBatch | None = None
    events: tuple[Event, ...] = ()

    def __len__(self) -> int:
        return int(self.steps.size)

    @property
    def snapshots(self) -> list[Snapshot]:
        """The block's snapshots one by one (:meth:`SnapshotBatch.snapshots`)."""
        return [] if self.activity is None else self.activity.snapshots()

    @classmethod
    def concat(cls, blocks: Sequence[StepBlock]) -> StepBlock:
        """One block holding every record of ``blocks`` (in order; at least one block)."""
        from pipeline.logs.activity import SnapshotBatch

        arrays = [f.name for f in dataclasses.fields(cls) if f.name not in ("activity", "events")]
        out = {n: np.concatenate([getattr(b, n) for b in blocks]) for n in arrays}
        batches = [b.activity for b in blocks if b.activity is not None]
        return cls(**out, activity=SnapshotBatch.concat(batches) if batches else None,
                   events=tuple(e for b in blocks for e in b.events))


@runtime_checkable
class Sink(Protocol):
    """Receiver of the records of one run (its methods run in the writer thread).

    A sink may also define ``on_snapshot(snap, tracker)``: it is then called in the tracking
    thread with each snapshot (``full`` level) before the block that holds it is handed over,
    and an exception there ends the run at that snapshot's step. The tracker may already be
    past ``snap.step`` (snapshots are recorded inside its loop). The file sinks have none, so
    nothing waits for them to start.

    A sink may also define ``on_last(block, result, error) -> list[BaseException]``: the run's
    last block (``None`` or empty: none) and its finish in one call, returning what went wrong
    instead of raising (:meth:`pipeline.logs.writer_process.ProcessSinks.on_last`: one message
    per writer process); without it the driver calls ``on_steps`` and ``on_finish``.
    """

    def on_start(self, meta: RunMeta, drive: Drive) -> None:
        """Open the output; ``drive`` gives the ground truth of the whole drive."""

    def on_steps(self, block: StepBlock) -> None:
        """Per-step records of the next segment (write them now)."""

    def on_finish(self, result: TrackResult | None, error: BaseException | None = None) -> None:
        """Finish the output. ``result`` is the (possibly partial) result, ``error`` the
        exception that ended the run early, if any."""


# --------------------------------------------------------------------------------------------
# run metadata
# --------------------------------------------------------------------------------------------
def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON types (dataclasses, mappings, arrays, paths, OmegaConf)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    from omegaconf import OmegaConf

    if OmegaConf.is_config(obj):
        return jsonable(OmegaConf.to_container(obj, resolve=True))
    return str(obj)


def config_hash(config: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON (sorted keys, no spaces) of a configuration."""
    text = json.dumps(jsonable(config), sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


_VERSION_PACKAGES = (
    "mcan", "numpy", "numba", "scipy", "mcap", "mcap-protobuf-support", "foxglove-sdk", "foxglove-schemas-protobuf",
    "protobuf", "rerun-sdk", "hydra-core", "omegaconf", "pyproj",
)


def package_versions() -> dict[str, str]:
    """Versions of Python and of the packages that shape a run and its files (looked up once
    per process, :func:`pipeline.records.provenance.package_versions`)."""
    return provenance.package_versions(_VERSION_PACKAGES)


def _time_origin(drive: Drive, run_meta: Mapping[str, Any]) -> tuple[int, str]:
    if run_meta.get("time_origin_ns") is not None:
        return int(run_meta["time_origin_ns"]), "caller"
    for key in TIME_KEYS:
        val = drive.meta.get(key)
        if isinstance(val, int | float) and not isinstance(val, bool) and math.isfinite(val) and val > 0:
            return round(float(val) * 1e9), f"drive ({key})"
    return time.time_ns(), "run start"


def build_meta(tracker: Tracker, drive: Drive, settings: LogSettings, run_meta: Mapping[str, Any],
               out_dir: Path) -> RunMeta:
    """The :class:`RunMeta` of logging ``drive`` with ``tracker`` into ``out_dir``."""
    skip = ("config", "seed", "model", "recording_id", "time_origin_ns", "crs", "origin")
    extra = {str(k): jsonable(v) for k, v in run_meta.items() if k not in skip}
    config = run_meta.get("config")
    cfg = jsonable(config) if config is not None else {"tracker": jsonable(tracker.config)}
    if not isinstance(cfg, dict):
        cfg = {"config": cfg}
    seed = run_meta.get("seed")
    tc = tracker.config
    model = str(run_meta.get("model") or ("single" if len(tc.scales) == 1 else "multi"))
    rec_id = str(run_meta.get("recording_id") or f"{model}:{drive.name}:{uuid.uuid4().hex[:12]}")
    origin = run_meta.get("origin") or (float(drive.x[0]), float(drive.y[0]))
    crs = run_meta.get("crs") or drive.meta.get("crs")
    t0, source = _time_origin(drive, run_meta)
    return RunMeta(
        drive_name=drive.name, n_steps=drive.n_steps, dt=float(drive.dt),
        scales=tuple(float(s) for s in tc.scales), size=int(tc.size), ring_neurons=int(tc.ring_neurons),
        settings=settings, config=cfg, config_hash=config_hash(cfg), seed=None if seed is None else int(seed),
        versions=package_versions(), model=model, recording_id=rec_id,
        origin=(float(origin[0]), float(origin[1])), crs=None if crs is None else str(crs),
        time_origin_ns=t0, time_source=source,
        extra={"tracker_config": jsonable(tc), "drive_meta": jsonable(drive.meta), "out_dir": str(out_dir),
               "activity_peak": float(tracker.sheet_activity.max()), "ring_peak": float(tracker.ring_activity.max()),
               **extra},
    )


def error_status(error: BaseException | None, result: TrackResult | None) -> dict[str, str]:
    """Status record of a run: ``ok``, ``failed`` or ``interrupted``, with the error and the
    number of steps that were logged."""
    steps = "0" if result is None else str(int(result.scale_index.size))
    if error is None:
        return {"status": "ok", "steps_logged": steps}
    status = "interrupted" if isinstance(error, KeyboardInterrupt | SystemExit) else "failed"
    out = {"status": status, "error_type": type(error).__name__, "error": str(error), "steps_logged": steps}
    failed_step = getattr(error, "step", None)
    if isinstance(failed_step, int) and not isinstance(failed_step, bool):
        out["failed_step"] = str(failed_step)
    return out


def lonlat_transformer(crs: str | None, *, without: str) -> Any:
    """A pyproj transformer from ``crs`` to WGS 84 longitude, latitude, or ``None`` (no CRS, or one
    pyproj does not understand: a warning says so, ending with ``without``, what the log then lacks)."""
    if not crs:
        return None
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError

    try:
        return Transformer.from_crs(CRS.from_user_input(crs), "EPSG:4326", always_xy=True)
    except CRSError as exc:
        warnings.warn(f"logs: CRS {crs!r} not understood ({exc}); {without}", stacklevel=3)
        return None
