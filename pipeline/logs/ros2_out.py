"""ROS 2 odometry out: a tracking estimate as ``nav_msgs/msg/Odometry`` in a rosbag2 bag.

With ``logs.ros2_odometry=true`` the track stage writes the folder ``ros2/<model>/<drive>/``
beside each estimate: a rosbag2 bag written with ``rosbags.rosbag2.Writer`` (bag format
version 9, MCAP storage with zstd chunks) holding ``metadata.yaml`` and ``<drive>.mcap``. The
bag's topics carry the message definitions, the RIHS01 type hashes and the QoS profile
rosbag2 records (:data:`ODOM_QOS`: reliable, volatile, keep last 10, the default publisher
profile), laid out as ``ros2 bag record`` writes a bag, for Foxglove and ``ros2 bag`` (the tests
read it back with rosbags' readers and the ``mcap`` reader). ``metadata.yaml``'s
``custom_data`` names the model, the drive, its drive table and what the reference is. Topics:

* ``/mcan/odom`` (:data:`ODOM_TOPIC`) — MCAN's estimate, one message per pose (``T + 1``).
  ``child_frame_id`` is ``mcan_<model>`` (``mcan_multi``, ``mcan_single``), so the estimates
  of several models are separate frames.
* ``/mcan/reference`` (:data:`REFERENCE_TOPIC`) — what the estimate is scored against (the
  ground truth, or for a drive without one the odometry's own dead reckoning), same layout,
  ``child_frame_id`` ``mcan_reference``, so the bag can be read alone.

Each message: ``pose.pose`` = (x, y, 0) m and the yaw quaternion of the heading (wrapped to
(-pi, pi], ``w >= 0``). ``twist.twist`` is the motion over the interval that ends at the stamp,
in the child frame (the body frame at the stamp; the canonical integrator turns first, then
moves along the new heading): ``linear.x`` the signed forward speed (m/s, negative when the
track moves backwards), ``linear.y`` the sideways speed (m/s), ``angular.z`` the heading rate
(rad/s) of the unwrapped heading, so a heading crossing +-pi gives no +-2 pi / dt spike. The
start pose has a zero twist. Covariances are unknown: MCAN has no error model of a single
estimate (its error is measured against the reference afterwards), so by the ROS convention
element 0 of both covariance arrays is -1 (the rest 0); consumers must not read them as zero
uncertainty.

Stamps are the input's: ``header.stamp`` is the input sample's stamp (``stamp_ns`` of the drive
table) and the bag's record time is the input bag's record time (``log_time_ns``), so Foxglove
lines the estimate up with the input bag whichever time it orders by. Drives without recorded
stamps (simulator, KITTI, paper drives) use ``t`` of their table from time 0.
``header.frame_id`` is the frame of the input poses (the ground truth's frame, else the
odometry's ``header.frame_id``; ``map`` when unknown). The folder appears whole or not at all.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import pyarrow.parquet as pq
from numpy.typing import NDArray
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from mcan.drive import Drive, wrap_angle
from mcan.errors import DataFormatError

__all__ = ["BAG_VERSION", "ODOM_QOS", "ODOM_TOPIC", "REFERENCE_CHILD_FRAME", "REFERENCE_TOPIC", "PlanarTrack",
           "bag_dir", "body_twist", "drive_times", "write_estimate_odometry", "write_odometry_bag"]

ODOM_TOPIC = "/mcan/odom"
REFERENCE_TOPIC = "/mcan/reference"
REFERENCE_CHILD_FRAME = "mcan_reference"
MSGTYPE = "nav_msgs/msg/Odometry"
BAG_VERSION: Literal[9] = 9  # rosbag2 metadata version of Iron / Jazzy (type hashes in metadata.yaml)
_INFINITE = QosTime(9_223_372_036, 854_775_807)  # RMW_DURATION_INFINITE
ODOM_QOS = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, _INFINITE, _INFINITE,
               QosLiveliness.AUTOMATIC, _INFINITE, avoid_ros_namespace_conventions=False)
"""The QoS profile offered on both topics: rclcpp's default publisher profile as rosbag2 records it."""


class PlanarTrack(NamedTuple):
    """One topic's track: its ``child_frame_id`` and per-pose x, y (m) and heading (rad), shape ``(n,)``."""

    child_frame_id: str
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    heading: NDArray[np.float64]


def drive_times(drive_file: str | os.PathLike[str]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``(header stamps, record times)`` in ns of every pose of a drive table.

    ``stamp_ns`` / ``log_time_ns`` when the table has them (recorded drives), else ``t`` (s)
    from time 0 for both.
    """
    table = pq.read_table(drive_file)
    names = set(table.column_names)
    if "stamp_ns" in names:
        stamp = table.column("stamp_ns").to_numpy().astype(np.int64)
    else:
        stamp = np.round(table.column("t").to_numpy().astype(np.float64) * 1e9).astype(np.int64)
    log_time = table.column("log_time_ns").to_numpy().astype(np.int64) if "log_time_ns" in names else stamp
    return stamp, log_time


def bag_dir(path: str | os.PathLike[str]) -> Path:
    """The bag folder for ``path``: ``path`` itself, or without its suffix for ``<drive>.mcap``.

    ``ros2/multi/kitti__00.mcap`` and ``ros2/multi/kitti__00`` both name the bag folder
    ``ros2/multi/kitti__00/`` (whose storage file is ``kitti__00.mcap``).
    """
    path = Path(path)
    return path.with_suffix("") if path.suffix == ".mcap" else path


def body_twist(x: NDArray[np.float64], y: NDArray[np.float64], heading: NDArray[np.float64],
               stamp_ns: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Forward and sideways speed (m/s) and heading rate (rad/s) over the interval ending at each pose.

    The displacement ``(dx, dy)`` (m) over ``dt = diff(stamp_ns) / 1e9`` s is turned into the body
    frame of the pose at the interval's end (heading ``h[k]``, rad): forward
    ``(dx cos h + dy sin h) / dt`` (signed), sideways ``(-dx sin h + dy cos h) / dt``; the rate is
    the difference of the unwrapped heading over ``dt``. Pose 0 gets zeros. Shapes ``(n,)``.
    """
    dt = np.diff(stamp_ns) / 1e9
    h = np.unwrap(np.asarray(heading, np.float64))
    dx, dy = np.diff(x), np.diff(y)
    c, s = np.cos(h[1:]), np.sin(h[1:])
    forward = np.concatenate(([0.0], (dx * c + dy * s) / dt))
    sideways = np.concatenate(([0.0], (-dx * s + dy * c) / dt))
    rate = np.concatenate(([0.0], np.diff(h) / dt))
    return forward, sideways, rate


def _check(path: Path, stamp_ns: NDArray[np.int64], log_ns: NDArray[np.int64], tracks: dict[str, PlanarTrack]) -> None:
    """One-line :class:`DataFormatError` for stamps or tracks that cannot make a bag."""
    n = int(stamp_ns.size)
    if n < 2 or np.any(np.diff(stamp_ns) <= 0):
        raise DataFormatError(f"{path}: needs >= 2 poses with strictly increasing stamps, got {n}")
    if log_ns.shape != stamp_ns.shape:
        raise DataFormatError(f"{path}: {log_ns.size} record times for {n} stamps")
    for topic, track in tracks.items():
        arrays = (track.x, track.y, track.heading)
        if any(np.shape(a) != (n,) for a in arrays):
            raise DataFormatError(f"{path}: {topic} has {[np.shape(a) for a in arrays]} values for {n} stamps")
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise DataFormatError(f"{path}: {topic} has a non-finite x, y or heading")


def _messages(store: Any, stamp_ns: NDArray[np.int64], frame_id: str, track: PlanarTrack) -> list[bytes]:
    """The CDR-serialised ``nav_msgs/msg/Odometry`` of every pose of ``track`` (see the module docstring)."""
    t = store.types
    vec, quat = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
    forward, sideways, rate = body_twist(track.x, track.y, track.heading, stamp_ns)
    yaw = wrap_angle(track.heading)
    unknown = np.zeros(36, dtype=np.float64)
    unknown[0] = -1.0
    out = []
    for k, ns in enumerate(stamp_ns.tolist()):
        stamp = t["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        pose = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(track.x[k]), y=float(track.y[k]), z=0.0),
            orientation=quat(x=0.0, y=0.0, z=float(np.sin(yaw[k] / 2)), w=float(np.cos(yaw[k] / 2))))
        twist = t["geometry_msgs/msg/Twist"](linear=vec(x=float(forward[k]), y=float(sideways[k]), z=0.0),
                                             angular=vec(x=0.0, y=0.0, z=float(rate[k])))
        msg = t[MSGTYPE](header=t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id),
                         child_frame_id=track.child_frame_id,
                         pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=unknown),
                         twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=unknown))
        out.append(bytes(store.serialize_cdr(msg, MSGTYPE)))
    return out


def _remove(path: Path) -> None:
    """Remove a file or a folder tree if it exists."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _swap_in(new: Path, dest: Path) -> None:
    """Move the finished bag folder ``new`` to ``dest``, replacing whatever is there."""
    old = dest.with_name(f".{dest.name}.{os.getpid()}.old")
    if dest.exists() or dest.is_symlink():
        _remove(old)
        dest.rename(old)
    new.rename(dest)
    _remove(old)


def write_odometry_bag(path: str | os.PathLike[str], stamp_ns: NDArray[np.int64], log_ns: NDArray[np.int64],
                       tracks: dict[str, PlanarTrack], *, frame_id: str = "map",
                       custom_data: dict[str, str] | None = None) -> Path:
    """Write planar tracks as ``nav_msgs/msg/Odometry`` topics of a rosbag2 bag (MCAP storage), atomically.

    Parameters
    ----------
    path:
        The bag folder (see :func:`bag_dir`; replaced if it exists). It holds ``metadata.yaml``
        and ``<folder name>.mcap``.
    stamp_ns, log_ns:
        Header stamp and record time (ns) of each pose, shape ``(n,)``, strictly increasing stamps.
    tracks:
        ``{topic: PlanarTrack}``, x, y in metres and heading in radians (wrapped or not).
    frame_id:
        ``header.frame_id`` of every message.
    custom_data:
        str -> str pairs for ``custom_data`` of ``metadata.yaml``.

    Returns
    -------
    The bag folder.
    """
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    dest = bag_dir(path)
    stamp_ns, log_ns = np.asarray(stamp_ns, np.int64), np.asarray(log_ns, np.int64)
    _check(dest, stamp_ns, log_ns, tracks)
    store = get_typestore(Stores.ROS2_HUMBLE)
    messages = {topic: _messages(store, stamp_ns, frame_id, track) for topic, track in tracks.items()}
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
    _remove(tmp)
    try:
        writer = Writer(tmp / dest.name, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for key, value in (custom_data or {}).items():
            writer.set_custom_data(key, value)
        with writer:
            conns = {topic: writer.add_connection(topic, MSGTYPE, typestore=store, offered_qos_profiles=[ODOM_QOS])
                     for topic in tracks}
            for k, log_time in enumerate(log_ns.tolist()):
                for topic, conn in conns.items():
                    writer.write(conn, log_time, messages[topic][k])
        _swap_in(tmp / dest.name, dest)
    finally:
        _remove(tmp)
    return dest


def write_estimate_odometry(drive_file: str | os.PathLike[str], drive: Drive, x: NDArray[np.float64],
                            y: NDArray[np.float64], heading: NDArray[np.float64], path: str | os.PathLike[str], *,
                            model: str, child_frame_id: str | None = None) -> Path:
    """Write one tracked drive's estimate (and its reference) as the bag folder ``bag_dir(path)``.

    ``drive`` is the drive as tracked (possibly cut to ``data.max_steps``); ``x, y`` (m) and
    ``heading`` (rad) the estimate of its ``T + 1`` poses; ``drive_file`` the drive table the
    stamps come from; ``model`` the tracker's name, which gives the estimate's child frame
    ``mcan_<model>`` unless ``child_frame_id`` is given. Returns the bag folder. See the module
    docstring for the topics and the message fields.
    """
    stamp, log_time = drive_times(drive_file)
    n = drive.n_steps + 1
    if stamp.size < n or np.size(x) != n:
        raise DataFormatError(f"{drive_file}: {stamp.size} stamps and {np.size(x)} estimated poses for a drive of "
                              f"{n} poses")
    frame = str(drive.meta.get("frame_id") or "map")
    tracks = {ODOM_TOPIC: PlanarTrack(child_frame_id or f"mcan_{model}", np.asarray(x, np.float64),
                                      np.asarray(y, np.float64), np.asarray(heading, np.float64)),
              REFERENCE_TOPIC: PlanarTrack(REFERENCE_CHILD_FRAME, drive.x, drive.y, drive.heading)}
    meta = {"model": model, "drive": drive.name, "drive_file": str(drive_file),
            "reference": "ground truth" if drive.meta.get("ground_truth", True) else "odometry dead reckoning",
            "covariance": "unknown (-1 in element 0)"}
    return write_odometry_bag(path, stamp[:n], log_time[:n], tracks, frame_id=frame, custom_data=meta)
