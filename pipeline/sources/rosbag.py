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

``data.truth_topic`` (optional; any of the pose types) is the ground truth, interpolated at the
odometry stamps (:mod:`pipeline.sources.stamped`). Stamps are ``header.stamp``
(``data.stamps=header``) or the time the bag recorded each message (``data.stamps=log``).
ROS 2 message definitions come from the bag where it stores them, else from the ROS 2 Humble
type store; the types read here have the same definition in every ROS 2 release.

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

from mcan.errors import ConfigError, DataFormatError
from mcan.io.stamped import TWIST_RULES, yaw_from_quaternion
from pipeline.sources.stamped import OdometrySeries, PoseSeries, StampedDrive, build_drive, check_gap

__all__ = ["POSE_TYPES", "TWIST_TYPES", "bag_topics", "check_rosbag", "read_rosbag_drive"]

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
    """Read the drive that ``d`` (the ``data`` config: :class:`pipeline.schema.DataConf`) describes."""
    bag = Path(d.bag)
    with _open(bag) as reader:
        topics = {t: (i.msgtype or "?", int(i.msgcount)) for t, i in reader.topics.items()}
        msgtype = _check_topic(bag, topics, d.odom_topic, "data.odom_topic", _types_for(d.odom_from),
                               f"odom_from={d.odom_from}")
        truth = None
        if d.truth_topic:
            ttype = _check_topic(bag, topics, d.truth_topic, "data.truth_topic", POSE_TYPES, "ground truth")
            rows = list(_messages(reader, d.truth_topic, d.stamps))
            truth = _poses(rows, POSE_TYPES[ttype], f"bag {bag.name}, topic {d.truth_topic}")
        odom = _read_series(reader, bag, d.odom_topic, msgtype, d)
    stem = bag.stem if bag.is_file() else bag.name
    meta = {"source": "rosbag", "file": str(bag.resolve()), "odom_from": d.odom_from, "twist_rule": d.twist_rule,
            "stamps": d.stamps, "truth_topic": d.truth_topic}
    return build_drive(odom, truth, name=name or f"rosbag/{stem}", twist_rule=d.twist_rule, max_gap=d.max_gap_s,
                       meta=meta)


def check_rosbag(cfg: Any) -> None:
    """Check the ``data.*`` settings of ``data=rosbag`` before any stage runs.

    The bag must exist with a known storage and hold the odometry (and truth) topic with a
    supported type; the choices and limits must be valid. Raises :class:`ConfigError` naming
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
    bag = Path(d.bag)
    if not bag.exists():
        raise ConfigError(f"data.bag={d.bag}: no such file or folder")
    if bag.is_file() and bag.suffix not in _SUFFIXES:
        raise ConfigError(f"data.bag={d.bag}: unknown storage {bag.suffix or '(no suffix)'!r}; give {_STORAGE_HINT}")
    try:
        topics = bag_topics(bag)
        _check_topic(bag, topics, d.odom_topic, "data.odom_topic", _types_for(d.odom_from), f"odom_from={d.odom_from}")
        if d.truth_topic:
            _check_topic(bag, topics, d.truth_topic, "data.truth_topic", POSE_TYPES, "ground truth")
    except DataFormatError as exc:
        raise ConfigError(str(exc)) from exc

