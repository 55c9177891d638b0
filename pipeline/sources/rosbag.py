"""ROS bags -> drives, with the ``rosbags`` library (pure Python; no ROS installation needed).

``data=rosbag``: ``data.bag`` is a ROS 1 bag (``.bag``), a rosbag2 folder (``metadata.yaml`` and
its ``.mcap`` or ``.db3`` files) or a single ``.mcap`` / ``.db3`` file; all are read through
:class:`rosbags.highlevel.AnyReader`, which decodes ROS 1 messages with the definitions the bag
carries. ``data.odom_topic`` gives the odometry (a topic name as recorded: ``/odom``, or
``odom`` without the leading slash, as many ROS 1 recordings have it):

* ``data.odom_from=twist`` (default): ``nav_msgs/msg/Odometry`` (``twist.twist``),
  ``geometry_msgs/msg/TwistStamped`` or ``geometry_msgs/msg/TwistWithCovarianceStamped``; the
  forward speed ``linear.x`` (m/s) and the yaw rate ``angular.z`` (rad/s) are integrated over
  each interval between messages by ``data.twist_rule`` (:mod:`mcan.io.stamped`);
* ``data.odom_from=pose``: ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped`` or
  ``geometry_msgs/msg/PoseWithCovarianceStamped``; pose differences (``v`` = distance, ``w`` =
  change of the displacement heading).

``data.truth_topic`` (optional) is the ground truth (:mod:`pipeline.sources.stamped`), interpolated
at the odometry stamps:

* a pose (any of the pose types above; ``geometry_msgs/msg/PoseWithCovarianceStamped`` is what
  AMCL and most localisers publish) is used in its own frame with its own heading; the tracker
  starts from it. Where the message has a pose covariance, the median horizontal std
  ``sqrt((var_x + var_y) / 2)`` (m) over the messages with a positive one is recorded;
* ``sensor_msgs/msg/NavSatFix`` (GPS): fixes with ``status.status < 0`` (no fix) or a non-finite
  latitude/longitude are dropped; the rest are projected to metres east (x) and north (y) by a
  transverse Mercator projection on WGS84 centred on the first kept fix (scale 1 there: below
  1e-6 distortion within 10 km; :func:`project_fixes`); the median horizontal std of the fixes
  whose ``position_covariance_type`` is not unknown is recorded. A GPS track has no heading and
  its frame differs from the odometry's by an unknown rotation and translation: it is moved into
  the odometry's frame by the least-squares fit to the odometry's dead reckoning over the first
  ``data.truth_align_m`` metres (see :mod:`pipeline.sources.stamped`).

``data.max_gap_s`` bounds the odometry's intervals only; the truth is interpolated inside its
intervals up to ``data.truth_max_gap_s`` (s) and only those poses are scored. Stamps are
``header.stamp`` (``data.stamps=header``) or the time the bag recorded each message
(``data.stamps=log``). ROS 2 message definitions come from the bag where it stores them, else
from the ROS 2 Humble type store; the types read here have the same definition in every ROS 2
release.

Every problem is a :class:`~mcan.errors.DataFormatError` (or :class:`~mcan.errors.ConfigError`
from :func:`check_rosbag`) naming the bag, the topic and where: a missing topic lists the bag's
topics and types, an unsupported type is named, an empty bag or an unknown storage says so.
Reading happens before anything is written.
"""

from __future__ import annotations

import re
import sqlite3
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mcan.errors import ConfigError, DataFormatError
from mcan.io.stamped import TWIST_RULES, yaw_from_quaternion
from pipeline import log
from pipeline.sources.stamped import OdometrySeries, PoseSeries, StampedDrive, build_drive, check_gap

__all__ = ["NAVSAT", "POSE_TYPES", "TRUTH_TYPES", "TWIST_TYPES", "bag_topics", "check_rosbag", "project_fixes",
           "read_rosbag_drive"]

#: Message types with a twist, and where the ``geometry_msgs/Twist`` sits in each.
TWIST_TYPES: dict[str, Callable[[Any], Any]] = {
    "nav_msgs/msg/Odometry": lambda m: m.twist.twist,
    "geometry_msgs/msg/TwistStamped": lambda m: m.twist,
    "geometry_msgs/msg/TwistWithCovarianceStamped": lambda m: m.twist.twist,
}
#: Message types with a pose, and where the ``geometry_msgs/Pose`` sits in each.
POSE_TYPES: dict[str, Callable[[Any], Any]] = {
    "nav_msgs/msg/Odometry": lambda m: m.pose.pose,
    "geometry_msgs/msg/PoseStamped": lambda m: m.pose,
    "geometry_msgs/msg/PoseWithCovarianceStamped": lambda m: m.pose.pose,
}
#: GPS fixes (latitude, longitude in degrees on WGS84).
NAVSAT = "sensor_msgs/msg/NavSatFix"
#: Message types a ground truth may have.
TRUTH_TYPES: dict[str, Callable[[Any], Any]] = {**POSE_TYPES, NAVSAT: lambda m: m}
#: Pose types with a 6x6 pose covariance (row-major, m^2 for x, y), and where it sits.
_POSE_COVARIANCE: dict[str, Callable[[Any], Any]] = {
    "nav_msgs/msg/Odometry": lambda m: m.pose.covariance,
    "geometry_msgs/msg/PoseWithCovarianceStamped": lambda m: m.pose.covariance,
}
#: NavSatFix.position_covariance_type values.
_COVARIANCE_TYPES = {0: "unknown", 1: "approximated", 2: "diagonal known", 3: "known"}
_STORAGE_HINT = ("a ROS 1 .bag file, a rosbag2 folder with metadata.yaml (storage mcap or sqlite3), a .mcap file "
                 "or a .db3 file")
_SUFFIXES = (".bag", ".mcap", ".db3")
#: A ROS topic name: slash-separated names of letters, digits and underscores (leading slash optional).
_TOPIC = re.compile(r"/?[A-Za-z_~][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")


@contextmanager
def _open(bag: Path) -> Iterator[Any]:
    """An open :class:`rosbags.highlevel.AnyReader`; storage problems become one plain error."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    if not bag.exists():
        raise DataFormatError(f"bag {bag} does not exist")
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        raise DataFormatError(f"bag {bag}: a folder without metadata.yaml is not a rosbag2 bag; give {_STORAGE_HINT}")
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except AnyReaderError as exc:
        raise DataFormatError(f"bag {bag}: unknown or unreadable storage ({exc}); give {_STORAGE_HINT}") from exc
    except (sqlite3.DatabaseError, OSError, ValueError, KeyError) as exc:
        raise DataFormatError(f"bag {bag}: cannot be read ({type(exc).__name__}: {exc})") from exc
    try:
        yield reader
    finally:
        reader.close()


def bag_topics(bag: str | Path) -> dict[str, tuple[str, int]]:
    """``{topic: (message type, message count)}`` of a bag."""
    with _open(Path(bag)) as reader:
        return {name: (info.msgtype or "?", int(info.msgcount)) for name, info in reader.topics.items()}


def _listing(topics: dict[str, tuple[str, int]]) -> str:
    if not topics:
        return "it has no topics"
    return "its topics: " + ", ".join(f"{t} ({ty}, {n} messages)" for t, (ty, n) in sorted(topics.items()))


def _check_topic(bag: Path, topics: dict[str, tuple[str, int]], topic: str, key: str,
                 types: dict[str, Callable[[Any], Any]], role: str) -> str:
    """The topic's message type; raises naming the bag's topics or the unsupported type."""
    if not topics or sum(n for _, n in topics.values()) == 0:
        raise DataFormatError(f"bag {bag} is empty: no messages on any topic ({_listing(topics)})")
    if topic not in topics:
        raise DataFormatError(f"bag {bag} has no topic {key}={topic}; {_listing(topics)}")  # as recorded
    msgtype, count = topics[topic]
    if msgtype not in types:
        raise DataFormatError(f"bag {bag}, {key}={topic}: message type {msgtype} is not supported for {role}; "
                              f"use a topic of type {', '.join(types)}")
    if count == 0:
        raise DataFormatError(f"bag {bag}, {key}={topic}: the topic has no messages")
    return msgtype


def _messages(reader: Any, topic: str, stamps: str) -> Iterator[tuple[int, int, Any]]:
    """``(stamp ns, log time ns, message)`` of one topic in the bag's order."""
    conns = [c for c in reader.connections if c.topic == topic]
    for conn, log_ns, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec if stamps == "header" else log_ns
        yield int(stamp), int(log_ns), msg


def _poses(rows: list[tuple[int, int, Any]], get: Callable[[Any], Any], what: str) -> PoseSeries:
    p = [get(m) for _, _, m in rows]
    q = np.array([(a.orientation.x, a.orientation.y, a.orientation.z, a.orientation.w) for a in p], dtype=np.float64)
    return PoseSeries(
        t_ns=np.array([r[0] for r in rows], dtype=np.int64),
        x=np.array([a.position.x for a in p], dtype=np.float64),
        y=np.array([a.position.y for a in p], dtype=np.float64),
        yaw=yaw_from_quaternion(q[:, 0], q[:, 1], q[:, 2], q[:, 3]) if len(q) else np.zeros(0),
        frame_id=rows[0][2].header.frame_id if rows else "", what=what)


def _median_std(var_x: NDArray[np.float64], var_y: NDArray[np.float64]) -> float | None:
    """Median of ``sqrt((var_x + var_y) / 2)`` (m) over the samples with both variances (m^2) positive."""
    ok = np.isfinite(var_x) & np.isfinite(var_y) & (var_x > 0) & (var_y > 0)
    return float(np.median(np.sqrt((var_x[ok] + var_y[ok]) / 2))) if ok.any() else None


def _truth_poses(rows: list[tuple[int, int, Any]], msgtype: str, what: str) -> PoseSeries:
    """A pose truth, with the median horizontal std of its covariance where the type has one."""
    truth = _poses(rows, POSE_TYPES[msgtype], what)
    if msgtype in _POSE_COVARIANCE:
        cov = np.array([np.asarray(_POSE_COVARIANCE[msgtype](m), dtype=np.float64)[[0, 7]] for _, _, m in rows])
        truth.meta = {"msgtype": msgtype, "covariance": "pose.covariance",
                      "median_horizontal_std_m": _median_std(cov[:, 0], cov[:, 1])}
    else:
        truth.meta = {"msgtype": msgtype}
    return truth


def project_fixes(lat_deg: NDArray[np.float64], lon_deg: NDArray[np.float64], lat0_deg: float, lon0_deg: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Metres east and north of ``(lat0_deg, lon0_deg)``: the transverse Mercator projection on WGS84
    centred there (scale 1 at the centre, y along its meridian), of latitudes/longitudes in degrees."""
    from pyproj import Transformer

    local = f"+proj=tmerc +lat_0={lat0_deg!r} +lon_0={lon0_deg!r} +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    east, north = Transformer.from_crs("EPSG:4326", local, always_xy=True).transform(lon_deg, lat_deg)
    return np.asarray(east, dtype=np.float64), np.asarray(north, dtype=np.float64)


def _fixes(rows: list[tuple[int, int, Any]], what: str) -> PoseSeries:
    """GPS fixes -> east/north positions (m) around the first kept fix, in no known frame (module docstring)."""
    lat = np.array([m.latitude for _, _, m in rows], dtype=np.float64)
    lon = np.array([m.longitude for _, _, m in rows], dtype=np.float64)
    status = np.array([m.status.status for _, _, m in rows], dtype=np.int64)
    keep = (status >= 0) & np.isfinite(lat) & np.isfinite(lon)
    if int(keep.sum()) < 2:
        raise DataFormatError(f"{what}: {int(keep.sum())} of {len(rows)} NavSatFix messages have a fix "
                              "(status >= 0 and a finite latitude and longitude); at least 2 are needed")
    bad = np.flatnonzero(keep & ((np.abs(lat) > 90) | (np.abs(lon) > 180)))
    if bad.size:
        i = int(bad[0])
        raise DataFormatError(f"{what}: message {i} has latitude {lat[i]}, longitude {lon[i]}; degrees within "
                              "+-90 and +-180 are expected")
    idx = np.flatnonzero(keep)
    east, north = project_fixes(lat[idx], lon[idx], float(lat[idx[0]]), float(lon[idx[0]]))
    cov = np.array([np.asarray(rows[i][2].position_covariance, dtype=np.float64)[[0, 4]] for i in idx])
    ctype = np.array([int(rows[i][2].position_covariance_type) for i in idx])
    cov[ctype == 0] = np.nan  # COVARIANCE_TYPE_UNKNOWN: the numbers mean nothing
    kinds, counts = np.unique(ctype, return_counts=True)
    meta = {"kind": "gps", "msgtype": NAVSAT, "n_fixes": int(idx.size), "n_no_fix": int(len(rows) - idx.size),
            "projection": "transverse Mercator on WGS84 centred on the first fix",
            "origin_lat_deg": float(lat[idx[0]]), "origin_lon_deg": float(lon[idx[0]]),
            "covariance": "position_covariance",
            "covariance_types": {_COVARIANCE_TYPES.get(int(k), str(int(k))): int(c) for k, c in zip(kinds, counts,
                                                                                                    strict=True)},
            "median_horizontal_std_m": _median_std(cov[:, 0], cov[:, 1])}
    if idx.size < len(rows):
        log.info("%s: %d message(s) without a fix dropped", what, len(rows) - idx.size)
    return PoseSeries(t_ns=np.array([rows[i][0] for i in idx], dtype=np.int64), x=east, y=north, yaw=None,
                      frame_id=rows[0][2].header.frame_id, what=what, aligned=False, meta=meta)


def _read_truth(reader: Any, bag: Path, topic: str, msgtype: str, stamps: str) -> PoseSeries:
    """The ground truth on ``topic``: GPS fixes (:func:`_fixes`) or poses (:func:`_truth_poses`)."""
    what = f"bag {bag.name}, topic {topic}"
    rows = list(_messages(reader, topic, stamps))
    return _fixes(rows, what) if msgtype == NAVSAT else _truth_poses(rows, msgtype, what)


def _read_series(reader: Any, bag: Path, topic: str, msgtype: str, d: Any) -> OdometrySeries:
    what = f"bag {bag.name}, topic {topic}"
    rows = list(_messages(reader, topic, d.stamps))
    if d.stamps == "header" and rows and all(r[0] == 0 for r in rows):
        raise DataFormatError(f"{what}: every header.stamp is zero; pass data.stamps=log to use the bag's record times")
    t_ns = np.array([r[0] for r in rows], dtype=np.int64)
    log_ns = np.array([r[1] for r in rows], dtype=np.int64)
    frame = rows[0][2].header.frame_id if rows else ""
    child = getattr(rows[0][2], "child_frame_id", "") if rows else ""
    pose = _poses(rows, POSE_TYPES[msgtype], what) if msgtype in POSE_TYPES else None
    meta = {"topic": topic, "msgtype": msgtype}
    if d.odom_from == "pose":
        return OdometrySeries(t_ns, "pose", pose=pose, log_ns=log_ns, frame_id=frame, child_frame_id=child,
                              what=what, item="message", meta=meta)
    tw = [TWIST_TYPES[msgtype](m) for _, _, m in rows]
    return OdometrySeries(t_ns, "twist", speed=np.array([a.linear.x for a in tw], dtype=np.float64),
                          yaw_rate=np.array([a.angular.z for a in tw], dtype=np.float64), pose=pose, log_ns=log_ns,
                          frame_id=frame, child_frame_id=child, what=what, item="message", meta=meta)


def _types_for(odom_from: str) -> dict[str, Callable[[Any], Any]]:
    return POSE_TYPES if odom_from == "pose" else TWIST_TYPES


def read_rosbag_drive(d: Any, *, name: str | None = None) -> StampedDrive:
    """Read the drive that ``d`` (the ``data`` config: :class:`pipeline.config.schema.DataConf`) describes."""
    bag = Path(d.bag)
    with _open(bag) as reader:
        topics = {t: (i.msgtype or "?", int(i.msgcount)) for t, i in reader.topics.items()}
        msgtype = _check_topic(bag, topics, d.odom_topic, "data.odom_topic", _types_for(d.odom_from),
                               f"odom_from={d.odom_from}")
        truth = None
        if d.truth_topic:
            ttype = _check_topic(bag, topics, d.truth_topic, "data.truth_topic", TRUTH_TYPES, "ground truth")
            truth = _read_truth(reader, bag, d.truth_topic, ttype, d.stamps)
        odom = _read_series(reader, bag, d.odom_topic, msgtype, d)
    stem = bag.stem if bag.is_file() else bag.name
    meta = {"source": "rosbag", "file": str(bag.resolve()), "odom_from": d.odom_from, "twist_rule": d.twist_rule,
            "stamps": d.stamps, "truth_topic": d.truth_topic}
    return build_drive(odom, truth, name=name or f"rosbag/{stem}", twist_rule=d.twist_rule, max_gap=d.max_gap_s,
                       meta=meta, truth_max_gap=d.truth_max_gap_s, truth_align_m=d.truth_align_m)


def check_rosbag(cfg: Any) -> None:
    """Check the ``data.*`` settings of ``data=rosbag`` before any stage runs.

    The bag must exist with a known storage and hold the odometry (and truth) topic with a
    supported type; the choices and limits (``data.max_gap_s``, ``data.truth_max_gap_s``,
    ``data.truth_align_m``) must be valid. Raises :class:`ConfigError` naming
    the key and value. A no-op unless ``rosbag`` is among ``data.sources`` and ``generate`` runs.
    """
    d = cfg.data
    if "rosbag" not in d.sources or "generate" not in cfg.stages:
        return
    if not d.bag:
        raise ConfigError(f"data.bag is not set: pass data.bag=<{_STORAGE_HINT}>")
    for key, value, allowed in (("odom_from", d.odom_from, ("twist", "pose")), ("stamps", d.stamps, ("header", "log")),
                                ("twist_rule", d.twist_rule, TWIST_RULES)):
        if value not in allowed:
            raise ConfigError(f"data.{key}={value!r}: choose one of {list(allowed)}")
    for key in ("odom_topic", "truth_topic"):
        topic = getattr(d, key)
        if (topic is not None or key == "odom_topic") and not (isinstance(topic, str) and _TOPIC.fullmatch(topic)):
            raise ConfigError(f"data.{key}={topic!r}: give a topic name as the bag has it, such as /odom or odom")
    check_gap(d.max_gap_s)
    check_gap(d.truth_max_gap_s, "data.truth_max_gap_s")
    align = d.truth_align_m
    if align is not None and not (isinstance(align, int | float) and not isinstance(align, bool)
                                  and bool(np.isfinite(align)) and align > 0):
        raise ConfigError(f"data.truth_align_m={align!r}: must be a distance in metres > 0 (or null for the whole "
                          "drive)")
    bag = Path(d.bag)
    if not bag.exists():
        raise ConfigError(f"data.bag={d.bag}: no such file or folder")
    if bag.is_file() and bag.suffix not in _SUFFIXES:
        raise ConfigError(f"data.bag={d.bag}: unknown storage {bag.suffix or '(no suffix)'!r}; give {_STORAGE_HINT}")
    try:
        topics = bag_topics(bag)
        _check_topic(bag, topics, d.odom_topic, "data.odom_topic", _types_for(d.odom_from), f"odom_from={d.odom_from}")
        if d.truth_topic:
            _check_topic(bag, topics, d.truth_topic, "data.truth_topic", TRUTH_TYPES, "ground truth")
    except DataFormatError as exc:
        raise ConfigError(str(exc)) from exc

