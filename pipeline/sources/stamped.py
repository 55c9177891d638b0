"""Time-stamped odometry samples (from a bag or a CSV table) -> a drive with its real stamps.

The readers (:mod:`pipeline.sources.rosbag`, :mod:`pipeline.sources.csv_table`) fill an
:class:`OdometrySeries` and optionally a :class:`PoseSeries` of ground truth; :func:`build_drive`
turns them into a :class:`~mcan.drive.Drive` plus the per-pose columns the drive table keeps
(``t`` in seconds since the first sample, ``stamp_ns``, ``log_time_ns`` for bags and
``truth_covered`` with a truth). The per-step ``v``, ``w`` follow :mod:`mcan.io.stamped` (one
step per interval between samples).

Ground truth and the start pose
-------------------------------
* With ground truth, its poses are interpolated at the odometry stamps (linear in x, y and the
  unwrapped yaw). The start pose is the truth at the first kept stamp; the drive's
  ``x, y, heading`` are the truth.
* Truth gaps. With ``truth_max_gap`` a number of seconds (``data.truth_max_gap_s`` of
  ``data=rosbag``), the truth's intervals are not held to the odometry's gap limit: an odometry
  pose is *covered* when its stamp lies in a truth interval no longer than that limit (both ends
  included), and is scored only then (:func:`scored_part`). Odometry before the first and after
  the last covered stamp is dropped (logged); poses inside a longer truth interval stay in the
  drive (the truth is interpolated straight across, for plots only) but are not scored. The
  drive's ``meta["truth_coverage"]`` holds the covered pose ranges (inclusive indices), their
  times (s), the covered fraction and the samples dropped. With the default
  ``truth_max_gap=SAME_AS_ODOMETRY`` (the CSV reader) a truth interval over ``max_gap`` is an
  error, as for the odometry, and every kept pose is covered.
* A truth in an unrelated frame without heading (GPS: ``PoseSeries.aligned`` is ``False``) is
  moved into the odometry's frame: the rotation and translation that best fit it (least
  squares, Umeyama) to the odometry's own dead reckoning over the covered poses of the first
  ``truth_align_m`` metres of odometry travel (None: the whole drive). Its heading is the
  direction of its own track after that, and the odometry's heading at the start pose (which
  is what the tracker starts from). The fit is recorded in ``meta["truth"]["align"]``.
* Without ground truth, the drive's ``x, y, heading`` are the canonical dead reckoning of its
  own ``v, w`` from the odometry's first pose (the origin with heading 0 for a bare twist), and
  ``meta["ground_truth"]`` is ``False``: scores then measure how far the network drifts from
  the odometry it was given, which the score stage states.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mcan.drive import Drive, integrate
from mcan.errors import ConfigError, DataFormatError
from mcan.io.stamped import check_stamps, interpolate_poses, steps_from_positions, steps_from_twist
from mcan.metrics import umeyama_se2
from pipeline import log

__all__ = ["SAME_AS_ODOMETRY", "TRUTH_ALIGN_M", "TRUTH_MAX_GAP_S", "OdometrySeries", "PoseSeries", "StampedDrive",
           "build_drive", "check_gap", "covered_poses", "scored_part", "truth_notes"]

#: ``build_drive(truth_max_gap=...)``: the truth's intervals obey the odometry's gap limit (an error over it).
SAME_AS_ODOMETRY = "data.max_gap_s"
#: Default ``data.truth_max_gap_s`` (s): a truth at 0.5 Hz or faster, with some jitter, is interpolated.
TRUTH_MAX_GAP_S = 2.5
#: Default ``data.truth_align_m`` (m of odometry travel) over which a GPS truth is fitted to the odometry.
TRUTH_ALIGN_M = 50.0
#: The least distance (m) the odometry must move from its start within the fit window to orient a truth.
MIN_ALIGN_EXTENT_M = 5.0


@dataclass
class PoseSeries:
    """Planar poses at stamps: ``t_ns`` (int64 ns), ``x``, ``y`` (m), ``yaw`` (rad) or ``None``.

    ``aligned`` is ``False`` for a truth whose frame is related to the odometry's by an unknown
    rotation and translation (GPS projected to east/north metres; ``yaw`` is then ``None``);
    :func:`build_drive` fits it to the odometry. ``meta`` (JSON values) goes to the drive's
    ``meta["truth"]``.
    """

    t_ns: NDArray[np.int64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    yaw: NDArray[np.float64] | None
    frame_id: str = ""
    what: str = "ground truth"
    aligned: bool = True
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class OdometrySeries:
    """Odometry samples in reading order.

    Attributes
    ----------
    t_ns:
        Stamp of each sample (int64 ns; header stamps or record times for a bag).
    kind:
        ``"twist"`` (``speed``, ``yaw_rate`` set) or ``"pose"`` (``pose`` set).
    speed, yaw_rate:
        Forward speed (m/s) and yaw rate (rad/s) of each sample (twist).
    pose:
        Positions and yaw of each sample (pose differences; also the start pose of a twist
        drive without ground truth, when the messages carry a pose).
    log_ns:
        The time the bag recorded each sample (ns), if any.
    frame_id, child_frame_id:
        Frames of the odometry (``header.frame_id``, ``child_frame_id``).
    what:
        Where the samples come from, for messages (``"bag run1, topic /odom"``).
    item:
        What one sample is called in messages (``"message"``, ``"row"``).
    """

    t_ns: NDArray[np.int64]
    kind: str
    speed: NDArray[np.float64] | None = None
    yaw_rate: NDArray[np.float64] | None = None
    pose: PoseSeries | None = None
    log_ns: NDArray[np.int64] | None = None
    frame_id: str = ""
    child_frame_id: str = ""
    what: str = "odometry"
    item: str = "sample"
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class StampedDrive:
    """A drive and the per-pose columns its table keeps (``t`` in s, ``stamp_ns``, ``log_time_ns``)."""

    drive: Drive
    t: NDArray[np.float64]
    extra: dict[str, NDArray[Any]]


def _stamp(ns: Any) -> str:
    """An integer ns stamp as exact seconds text."""
    n = int(ns)
    return f"{n // 1_000_000_000}.{n % 1_000_000_000:09d}"


def _seconds(t_ns: NDArray[np.int64], origin: int) -> NDArray[np.float64]:
    return np.asarray((t_ns - origin) / 1e9, dtype=np.float64)


def _select(odom: OdometrySeries, keep: NDArray[np.bool_]) -> OdometrySeries:
    def cut(a: Any) -> Any:
        return None if a is None else a[keep]

    pose = odom.pose
    if pose is not None:
        pose = dataclasses.replace(pose, t_ns=pose.t_ns[keep], x=pose.x[keep], y=pose.y[keep], yaw=cut(pose.yaw))
    return dataclasses.replace(odom, t_ns=odom.t_ns[keep], speed=cut(odom.speed), yaw_rate=cut(odom.yaw_rate),
                               pose=pose, log_ns=cut(odom.log_ns))


def _covered(odom_ns: NDArray[np.int64], truth_ns: NDArray[np.int64], limit: float | None) -> NDArray[np.bool_]:
    """Which odometry stamps lie in a truth interval no longer than ``limit`` (s; None: any), ends included."""
    inside = (odom_ns >= truth_ns[0]) & (odom_ns <= truth_ns[-1])
    if limit is None:
        return np.asarray(inside)
    dense = np.diff(truth_ns) <= round(limit * 1e9)
    last = truth_ns.size - 2
    after = np.searchsorted(truth_ns, odom_ns, "right") - 1  # the interval that starts at or before the stamp
    before = np.searchsorted(truth_ns, odom_ns, "left") - 1  # the interval that ends at or after it
    ok_after = (after >= 0) & (after <= last) & dense[np.clip(after, 0, last)]
    ok_before = (before >= 0) & (before <= last) & dense[np.clip(before, 0, last)]
    return np.asarray(inside & (ok_after | ok_before))


def _clip_to_truth(odom: OdometrySeries, truth: PoseSeries, max_gap: float | None, truth_max_gap: float | str | None
                   ) -> tuple[OdometrySeries, NDArray[np.bool_], tuple[int, int]]:
    """The odometry between the first and the last covered stamp, which of its stamps are covered,
    and how many samples were dropped before and after (module docstring)."""
    same = truth_max_gap == SAME_AS_ODOMETRY
    limit = None if same or truth_max_gap is None else float(truth_max_gap)
    check_stamps(_seconds(truth.t_ns, int(truth.t_ns[0])), max_gap=max_gap if same else None, what=truth.what,
                 item="sample", limit_name="data.max_gap_s")
    covered = _covered(odom.t_ns, truth.t_ns, limit)
    span = f"{truth.what} covers {_stamp(truth.t_ns[0])} .. {_stamp(truth.t_ns[-1])} s"
    if limit is not None and not (np.diff(truth.t_ns) <= round(limit * 1e9)).any():
        raise DataFormatError(
            f"{span}, but no two of its {truth.t_ns.size} samples are within data.truth_max_gap_s = {limit:g} s "
            f"of each other (median interval {np.median(np.diff(truth.t_ns)) / 1e9:.6g} s); raise data.truth_max_gap_s "
            "to interpolate over longer intervals")
    idx = np.flatnonzero(covered)
    if idx.size < 2:
        where = "in that span" if limit is None else f"in its intervals up to data.truth_max_gap_s = {limit:g} s"
        raise DataFormatError(f"{span}, but fewer than two {odom.item}s of {odom.what} ({_stamp(odom.t_ns[0])} .. "
                              f"{_stamp(odom.t_ns[-1])} s) lie {where}")
    first, last = int(idx[0]), int(idx[-1])
    dropped = (first, odom.t_ns.size - 1 - last)
    if any(dropped):
        log.warning("%s: %d %s(s) before and %d after the ground truth's covered span are dropped", odom.what,
                    dropped[0], odom.item, dropped[1])
        keep = np.zeros(odom.t_ns.size, dtype=bool)
        keep[first:last + 1] = True
        odom = _select(odom, keep)
    return odom, covered[first:last + 1], dropped


def _steps(odom: OdometrySeries, t: NDArray[np.float64], twist_rule: str
           ) -> tuple[NDArray[np.float64], NDArray[np.float64], float | None]:
    """``v``, ``w`` and the odometry's own start heading (None if it has none)."""
    pose = odom.pose
    yaw0 = None if pose is None or pose.yaw is None else float(pose.yaw[0])
    if odom.kind == "twist":
        assert odom.speed is not None and odom.yaw_rate is not None
        try:
            v, w, n_rev = steps_from_twist(t, odom.speed, odom.yaw_rate, rule=twist_rule)
        except DataFormatError as exc:
            raise DataFormatError(f"{odom.what}: {exc}") from exc
        if n_rev:
            log.info("%s: %d reversing step(s): the tracker moves backwards along its heading", odom.what, n_rev)
        return v, w, yaw0
    if odom.kind == "pose":
        assert pose is not None
        try:
            v, w, heading = steps_from_positions(pose.x, pose.y, heading0=yaw0, yaw=pose.yaw)
        except DataFormatError as exc:
            raise DataFormatError(f"{odom.what}: {exc}") from exc
        return v, w, float(heading[0])
    raise DataFormatError(f"{odom.what}: unknown odometry kind {odom.kind!r}")


def _coverage(covered: NDArray[np.bool_], t: NDArray[np.float64], truth: PoseSeries, limit: float | None,
              same: bool, dropped: tuple[int, int]) -> dict[str, Any]:
    """``meta["truth_coverage"]``: covered pose ranges (inclusive indices) and their times (s); ``limit``
    (s) is the longest truth interval interpolated (None: no limit), ``same`` whether it is the odometry's."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], covered.astype(np.int8), [0]))))
    ranges = [[int(a), int(b) - 1] for a, b in zip(edges[::2], edges[1::2], strict=True)]
    key = "data.max_gap_s" if same else "data.truth_max_gap_s"
    return {"truth_max_gap_s": limit, "limit_key": key, "n_poses": int(covered.size),
            "n_covered": int(covered.sum()), "fraction": float(covered.mean()), "poses": ranges,
            "times_s": [[float(t[a]), float(t[b])] for a, b in ranges], "truth_samples": int(truth.t_ns.size),
            "truth_median_interval_s": float(np.median(np.diff(truth.t_ns)) / 1e9),
            "dropped_before": dropped[0], "dropped_after": dropped[1]}


def _fit_to_odometry(tx: NDArray[np.float64], ty: NDArray[np.float64], covered: NDArray[np.bool_],
                     odom_xy: NDArray[np.float64], v: NDArray[np.float64], align_m: float | None, truth: PoseSeries
                     ) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """A truth in an unrelated frame moved into the odometry's: the least-squares rotation and
    translation onto the odometry's dead reckoning ``odom_xy`` (m) at the covered poses within the
    first ``align_m`` metres of odometry travel (the whole drive for None). Returns the moved
    positions ``(T + 1, 2)`` (m) and the fit's record."""
    travelled = np.concatenate(([0.0], np.cumsum(np.abs(v))))
    window = covered & (travelled <= align_m) if align_m is not None else covered.copy()
    src, dst = np.column_stack((tx, ty))[window], odom_xy[window]
    extent = float(np.hypot(*(dst - dst[0]).T).max()) if len(dst) else 0.0
    std = truth.meta.get("median_horizontal_std_m")
    need = max(MIN_ALIGN_EXTENT_M, 5.0 * std) if std else MIN_ALIGN_EXTENT_M
    over = "the whole drive" if align_m is None else f"the first data.truth_align_m = {align_m:g} m of odometry"
    if extent < need:
        raise DataFormatError(
            f"{truth.what}: over {over} ({int(window.sum())} poses with truth) the odometry gets only {extent:.3g} m "
            f"from its start; at least {need:g} m are needed to orient the truth (it has no heading) to the "
            "odometry's frame; " + ("raise data.truth_align_m" if align_m is not None else "the drive is too short"))
    rot, shift = umeyama_se2(src, dst)
    xy = np.column_stack((tx, ty)) @ rot.T + shift
    rms = float(np.sqrt(np.mean(np.sum((xy[window] - dst) ** 2, axis=1))))
    idx = np.flatnonzero(window)
    return xy, {"method": "least-squares rotation and translation onto the odometry's dead reckoning",
                "window_m": align_m, "window_poses": [int(idx[0]), int(idx[-1])], "n_poses": int(idx.size),
                "rotation_deg": float(np.degrees(np.arctan2(rot[1, 0], rot[0, 0]))),
                "translation_m": [float(shift[0]), float(shift[1])], "rms_m": rms}


def _truth_poses(truth: PoseSeries, t: NDArray[np.float64], origin: int, v: NDArray[np.float64],
                 w: NDArray[np.float64], start: tuple[float, float, float], covered: NDArray[np.bool_],
                 align_m: float | None) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                                                 dict[str, Any]]:
    """The truth's ``x, y`` (m) and heading (rad) at the odometry times ``t`` (s since ``origin`` ns)
    and its ``meta["truth"]``; ``start`` is the odometry's own start pose (m, m, rad)."""
    yaw = truth.yaw if truth.yaw is not None else np.zeros(truth.x.size)
    tx, ty, tyaw = interpolate_poses(_seconds(truth.t_ns, origin), truth.x, truth.y, yaw, t, what=truth.what)
    info: dict[str, Any] = {"frame_id": truth.frame_id, **truth.meta}
    heading0 = None
    if not truth.aligned:
        ox, oy, _ = integrate(v, w, x0=start[0], y0=start[1], heading0=start[2])
        xy, info["align"] = _fit_to_odometry(tx, ty, covered, np.column_stack((ox, oy)), v, align_m, truth)
        tx, ty, heading0 = xy[:, 0], xy[:, 1], start[2]
        log.info("%s: moved into the odometry's frame (rotation %.2f deg, rms %.3g m over %d poses)", truth.what,
                 info["align"]["rotation_deg"], info["align"]["rms_m"], info["align"]["n_poses"])
    if truth.yaw is None:  # a truth without orientation: heading of its displacement
        try:
            _, _, tyaw = steps_from_positions(tx, ty, heading0=heading0)
        except DataFormatError as exc:
            raise DataFormatError(f"{truth.what}: {exc}") from exc
        info["heading"] = ("the direction of the truth's track" if heading0 is None else
                           "the odometry's at the start pose, then the direction of the truth's track")
    return tx, ty, tyaw, info


def _check_odometry_stamps(odom: OdometrySeries, max_gap: float | None) -> None:
    """Odometry stamps increasing, without an interval over ``max_gap`` (s); raises :class:`DataFormatError`."""
    if odom.t_ns.size == 0:
        check_stamps(np.zeros(0), what=odom.what, item=odom.item)
    try:
        check_stamps(_seconds(odom.t_ns, int(odom.t_ns[0])), max_gap=max_gap, what=odom.what, item=odom.item,
                     limit_name="data.max_gap_s")
    except DataFormatError as exc:
        raise DataFormatError(f"{exc}; t counts from the first {odom.item}, at stamp {_stamp(odom.t_ns[0])} s") from exc


def build_drive(odom: OdometrySeries, truth: PoseSeries | None, *, name: str, twist_rule: str,
                max_gap: float | None, meta: dict[str, Any], truth_max_gap: float | str | None = SAME_AS_ODOMETRY,
                truth_align_m: float | None = TRUTH_ALIGN_M) -> StampedDrive:
    """Check the stamps, integrate the steps, match the ground truth; see the module docstring.

    ``max_gap`` (s) bounds the odometry's intervals; ``truth_max_gap`` (s, None: no limit, or
    :data:`SAME_AS_ODOMETRY`) the truth intervals that are interpolated; ``truth_align_m`` (m) is
    the odometry travel over which a truth with ``aligned=False`` is fitted to the odometry.

    Raises
    ------
    DataFormatError
        Non-monotonic or duplicate stamps, a gap over ``max_gap`` (s), too few samples, a
        ground truth that does not cover the odometry; the message names the source and where.
    """
    _check_odometry_stamps(odom, max_gap)
    covered, dropped = None, (0, 0)
    if truth is not None:
        odom, covered, dropped = _clip_to_truth(odom, truth, max_gap, truth_max_gap)
    origin = int(odom.t_ns[0])
    t = _seconds(odom.t_ns, origin)
    v, w, own_heading0 = _steps(odom, t, twist_rule)
    p = odom.pose
    start = (float(p.x[0]) if p is not None else 0.0, float(p.y[0]) if p is not None else 0.0,
             own_heading0 if own_heading0 is not None else 0.0)
    info = {**meta, **odom.meta, "stamp0_ns": origin, "frame_id": odom.frame_id,
            "child_frame_id": odom.child_frame_id, "ground_truth": truth is not None}
    extra: dict[str, NDArray[Any]] = {"stamp_ns": odom.t_ns.astype(np.int64)}
    if odom.log_ns is not None:
        extra["log_time_ns"] = odom.log_ns.astype(np.int64)
    if truth is None:
        x, y, h = integrate(v, w, x0=start[0], y0=start[1], heading0=start[2])
        return StampedDrive(Drive(v, w, x, y, h, dt=float(t[-1] / v.size), name=name, meta=info), t, extra)
    assert covered is not None
    x, y, h, info["truth"] = _truth_poses(truth, t, origin, v, w, start, covered, truth_align_m)
    info["frame_id"] = truth.frame_id if truth.aligned and truth.frame_id else odom.frame_id
    same = truth_max_gap == SAME_AS_ODOMETRY
    limit = max_gap if same else None if truth_max_gap is None else float(truth_max_gap)
    info["truth_coverage"] = _coverage(covered, t, truth, limit, same, dropped)
    if not covered.all():
        c = info["truth_coverage"]
        log.warning("%s: the ground truth covers %d of %d poses (%.1f %%); poses in its intervals over "
                    "data.truth_max_gap_s = %g s are not scored", name, c["n_covered"], c["n_poses"],
                    100 * c["fraction"], truth_max_gap)
    extra["truth_covered"] = covered
    return StampedDrive(Drive(v, w, x, y, h, dt=float(t[-1] / v.size), name=name, meta=info), t, extra)


def check_gap(max_gap_s: float | None, key: str = "data.max_gap_s") -> None:
    """``max_gap_s`` (the setting ``key``) is ``None`` or a finite number of seconds > 0.

    Raises :class:`ConfigError` naming ``key`` otherwise.
    """
    ok = max_gap_s is None or (isinstance(max_gap_s, int | float) and not isinstance(max_gap_s, bool)
                               and bool(np.isfinite(max_gap_s)) and max_gap_s > 0)
    if not ok:
        raise ConfigError(f"{key}={max_gap_s!r}: must be a number of seconds > 0 (or null for no limit)")


def reference_of(drive: Drive) -> str:
    """What a drive's ``x, y`` are: ``"ground truth"``, or ``"odometry dead reckoning"`` for a
    recorded drive without one (``meta["ground_truth"] is False``)."""
    return "ground truth" if drive.meta.get("ground_truth", True) else "odometry dead reckoning"


def no_truth_note(metrics: Any) -> str:
    """Markdown for the report when some drives have no ground truth (empty otherwise); logs a warning.

    ``metrics`` is the score stage's per-drive table with its ``reference`` column.
    """
    if "reference" not in metrics.columns:
        return ""
    drives = sorted(set(metrics.drive[metrics.reference == "odometry dead reckoning"]))
    if not drives:
        return ""
    log.warning("no ground truth for %s: errors are measured against the odometry's own dead reckoning",
                ", ".join(drives))
    return "\n".join([
        "", "No ground truth for " + ", ".join(f"`{d}`" for d in drives) + " (no `data.truth_topic` / "
        "`data.truth_file`): their errors compare MCAN's estimate with the dead reckoning of the same odometry "
        "(how faithfully the network integrates it), not with where the robot was; distances are the "
        "odometry's.", ""])


def covered_poses(drive: Drive) -> NDArray[np.bool_] | None:
    """Which of a drive's ``T + 1`` poses its ground truth covers (``meta["truth_coverage"]``), or
    None for a drive without that record (every pose counts)."""
    cov = drive.meta.get("truth_coverage")
    if not cov:
        return None
    mask = np.zeros(drive.n_steps + 1, dtype=bool)
    for a, b in cov["poses"]:
        mask[int(a):int(b) + 1] = True  # a drive cut by data.max_steps keeps the ranges' start
    return mask


def scored_part(drive: Drive, est_xy: NDArray[np.float64]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, Any]]:
    """The truth and estimate positions ``(n, 2)`` (m) a drive is scored on: the poses its truth
    covers (:func:`covered_poses`), all for other drives; and the metrics row's extra columns
    (``truth_coverage``: the fraction of the drive's poses scored)."""
    mask = covered_poses(drive)
    if mask is None:
        return drive.xy, est_xy, {}
    return drive.xy[mask], np.asarray(est_xy)[mask], {"truth_coverage": float(mask.mean())}


def _ranges_text(cov: dict[str, Any], n_poses: int) -> str:
    """The covered pose ranges of ``meta["truth_coverage"]`` and their times (s), within ``n_poses``."""
    parts = [f"poses {a}–{min(b, n_poses - 1)} ({ta:.1f}–{tb:.1f} s)"
             for (a, b), (ta, tb) in zip(cov["poses"], cov["times_s"], strict=True) if a < n_poses]
    return ", ".join(parts)


def _drive_truth_note(name: str, drive: Drive) -> list[str]:
    """Report lines on one drive's ground truth: coverage, covariance, GPS frame fit."""
    lines = []
    cov, truth = drive.meta.get("truth_coverage") or {}, drive.meta.get("truth") or {}
    mask = covered_poses(drive)
    limit = "no limit" if cov.get("truth_max_gap_s") is None else f"{cov['truth_max_gap_s']:g} s"
    if cov and mask is not None and (not mask.all() or cov.get("dropped_before") or cov.get("dropped_after")):
        lines.append(
            f"- `{name}`: scored on {int(mask.sum())} of {mask.size} poses ({100 * mask.mean():.1f} %): "
            f"{_ranges_text(cov, mask.size)}. The truth ({cov['truth_samples']} samples, median interval "
            f"{cov['truth_median_interval_s']:.3g} s) is interpolated only inside its intervals up to "
            f"`{cov['limit_key']}` = {limit}; odometry messages dropped outside its covered "
            f"span: {cov['dropped_before']} before, {cov['dropped_after']} after. ATE/m divides by the distance "
            "of the whole (kept) drive.")
    if truth.get("kind") == "gps":
        a = truth["align"]
        lines.append(
            f"- `{name}`: the truth is GPS ({truth['n_fixes']} fixes; {truth['n_no_fix']} without a fix dropped), "
            f"projected to metres east/north ({truth['projection']}, origin {truth['origin_lat_deg']:.7f}°, "
            f"{truth['origin_lon_deg']:.7f}°) and moved into the odometry's frame by the rotation "
            f"({a['rotation_deg']:.2f}°) and translation that best fit it to the odometry's dead reckoning over "
            f"the first {a['window_m']} m (`data.truth_align_m`; {a['n_poses']} poses, rms {a['rms_m']:.3g} m). "
            "Its heading is its track's; the tracker starts from the odometry's heading.")
    std = truth.get("median_horizontal_std_m")
    if truth and "median_horizontal_std_m" in truth:
        said = (f"median horizontal std {std:.3g} m (from {truth['covariance']}): errors below about that are "
                "within the truth's own noise" if std is not None else "no covariance given (its noise is unknown)")
        lines.append(f"- `{name}`: ground truth {said}.")
    return lines


def truth_notes(metrics: Any, drives: dict[str, Drive]) -> str:
    """Markdown for the report on the recorded drives' ground truth (empty when nothing to say):
    :func:`no_truth_note`, then which poses each drive is scored on (when its truth does not cover
    all of it), a GPS truth's projection and frame fit, and the truth's covariance.

    ``metrics`` is the score stage's per-drive table, ``drives`` maps its ``drive`` names to drives.
    """
    lines = []
    for name in dict.fromkeys(metrics.drive if "drive" in metrics.columns else []):
        if name in drives:
            lines += _drive_truth_note(name, drives[name])
    text = no_truth_note(metrics)
    if lines:
        text += "\n".join(["", "Ground truth of the recorded drives:", "", *lines, ""])
    return text
