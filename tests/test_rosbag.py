"""ROS 2 bags in, ROS 2 odometry out: bags written with rosbags from KITTI poses (MCAP and sqlite3
storage, jittered stamps) give the pose file's drive; the pipeline's /mcan/odom MCAP reads back
with the mcap reader; bad bags fail with a named error before anything is written."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from test_pipeline import cfg_of

from mcan.drive import Drive
from mcan.errors import ConfigError, DataFormatError
from mcan.io import read_drive
from mcan.metrics import paper_ate_per_m
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs.ros2_out import ODOM_TOPIC, REFERENCE_TOPIC
from pipeline.sources.rosbag import check_rosbag, read_rosbag_drive

STORE = get_typestore(Stores.ROS2_HUMBLE)
T = STORE.types
T0_NS = 1_700_000_000_000_000_000
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
ODOM, TWIST, TRUTH = "nav_msgs/msg/Odometry", "geometry_msgs/msg/TwistStamped", "geometry_msgs/msg/PoseStamped"


def jittered_stamps(n_poses: int, seed: int = 0, dt: float = 0.1, jitter: float = 0.03) -> np.ndarray:
    """Integer ns stamps of ``n_poses`` samples, intervals U(dt - jitter, dt + jitter)."""
    rng = np.random.default_rng(seed)
    steps = np.round((dt + rng.uniform(-jitter, jitter, n_poses - 1)) * 1e9).astype(np.int64)
    return T0_NS + np.concatenate(([0], np.cumsum(steps)))


def _header(ns: int, frame: str) -> Any:
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(ns // 10**9),
                                                                           nanosec=int(ns % 10**9)), frame_id=frame)


def _pose(x: float, y: float, h: float) -> Any:
    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=float(np.sin(h / 2)), w=float(np.cos(h / 2)))
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                                       orientation=q)


def _twist(speed: float, rate: float) -> Any:
    vec = T["geometry_msgs/msg/Vector3"]
    return T["geometry_msgs/msg/Twist"](linear=vec(x=float(speed), y=0.0, z=0.0),
                                        angular=vec(x=0.0, y=0.0, z=float(rate)))


def odometry_messages(drive: Drive, stamps: np.ndarray, msgtype: str = ODOM) -> list[Any]:
    """One message per pose, as a wheel-odometry driver publishes it: the pose, and the twist as the
    mean velocity over the interval that ends at the stamp (the ``next`` rule reproduces v, w exactly)."""
    dt = np.diff(stamps) / 1e9
    speed = np.concatenate(([0.0], drive.v / dt))
    rate = np.concatenate(([0.0], drive.w / dt))
    msgs = []
    for k, ns in enumerate(stamps):
        if msgtype == TWIST:
            msgs.append(T[TWIST](header=_header(ns, "base_link"), twist=_twist(speed[k], rate[k])))
            continue
        cov = np.zeros(36)
        msgs.append(T[ODOM](header=_header(ns, "odom"), child_frame_id="base_link",
                            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                                pose=_pose(drive.x[k], drive.y[k], drive.heading[k]), covariance=cov),
                            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(speed[k], rate[k]),
                                                                             covariance=cov)))
    return msgs


def truth_messages(drive: Drive, stamps: np.ndarray) -> list[Any]:
    return [T[TRUTH](header=_header(ns, "map"), pose=_pose(drive.x[k], drive.y[k], drive.heading[k]))
            for k, ns in enumerate(stamps)]


def write_bag(path: Path, topics: dict[str, tuple[str, list[Any], np.ndarray]], storage: str = "mcap") -> Path:
    """A rosbag2 folder: ``{topic: (msgtype, messages, record times ns)}``, messages in record-time order."""
    with Writer(path, version=9, storage_plugin=STORAGES[storage]) as bag:
        events = []
        for topic, (msgtype, msgs, log_ns) in topics.items():
            conn = bag.add_connection(topic, msgtype, typestore=STORE)
            events += [(int(t), conn, msgtype, m) for t, m in zip(log_ns, msgs, strict=True)]
        for t, conn, msgtype, m in sorted(events, key=lambda e: e[0]):
            bag.write(conn, t, STORE.serialize_cdr(m, msgtype))
    return path


def data_conf(bag: Path, **kw: Any) -> SimpleNamespace:
    base = {"bag": str(bag), "odom_topic": "/odom", "odom_from": "twist", "truth_topic": None, "stamps": "header",
            "twist_rule": "next", "max_gap_s": 1.0, "truth_max_gap_s": 2.5, "truth_align_m": 50.0,
            "sources": ["rosbag"]}
    return SimpleNamespace(**{**base, **kw})


@pytest.fixture(scope="module")
def multiscale() -> Tracker:
    return Tracker(TrackerConfig.multiscale())


def _track(tracker: Tracker, d: Drive) -> np.ndarray:
    tracker.reset(x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    return tracker.run(d.v, d.w).xy


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("odom_from", ["twist", "pose"])
def test_bag_drive_tracks_like_the_pose_file(tmp_path: Path, kitti04: Drive, multiscale: Tracker, storage: str,
                                             odom_from: str) -> None:
    stamps = jittered_stamps(kitti04.n_steps + 1)
    log_ns = stamps + 3_000_000  # recorded 3 ms after the stamp
    bag = write_bag(tmp_path / "bag", {"/odom": (ODOM, odometry_messages(kitti04, stamps), log_ns),
                                       "/ground_truth": (TRUTH, truth_messages(kitti04, stamps), log_ns + 1)}, storage)
    sd = read_rosbag_drive(data_conf(bag, odom_from=odom_from, truth_topic="/ground_truth"))
    d = sd.drive
    assert d.n_steps == kitti04.n_steps
    np.testing.assert_allclose(d.v, kitti04.v, atol=1e-9)
    np.testing.assert_allclose(d.w, kitti04.w, atol=1e-9)
    np.testing.assert_allclose(d.xy, kitti04.xy, atol=1e-9)
    np.testing.assert_allclose(d.heading[0], kitti04.heading[0], atol=1e-12)
    np.testing.assert_array_equal(sd.extra["stamp_ns"], stamps)  # the drive table keeps the real stamps
    np.testing.assert_array_equal(sd.extra["log_time_ns"], log_ns)
    np.testing.assert_allclose(sd.t, (stamps - stamps[0]) / 1e9)
    assert d.meta["ground_truth"] and d.meta["frame_id"] == "map"
    est_bag, est_file = _track(multiscale, d), _track(multiscale, kitti04)
    assert paper_ate_per_m(est_file, est_bag, kitti04.distance) < 1e-3
    ate_bag = paper_ate_per_m(d.xy, est_bag, d.distance)
    assert abs(ate_bag - paper_ate_per_m(kitti04.xy, est_file, kitti04.distance)) < 1e-3


def test_twist_stamped_without_truth_is_dead_reckoned(tmp_path: Path, kitti04: Drive) -> None:
    stamps = jittered_stamps(kitti04.n_steps + 1, seed=1)
    bag = write_bag(tmp_path / "bag", {"/cmd": (TWIST, odometry_messages(kitti04, stamps, TWIST), stamps)})
    d = read_rosbag_drive(data_conf(bag, odom_topic="/cmd")).drive
    assert not d.meta["ground_truth"]
    np.testing.assert_allclose(d.v, kitti04.v, atol=1e-9)
    # a bare twist starts at the origin with heading 0: the reference is the dead reckoning from there
    x, y = d.x - d.x[0], d.y - d.y[0]
    c, s = np.cos(kitti04.heading[0]), np.sin(kitti04.heading[0])
    gx, gy = kitti04.x - kitti04.x[0], kitti04.y - kitti04.y[0]
    np.testing.assert_allclose(np.column_stack((c * x - s * y, s * x + c * y)), np.column_stack((gx, gy)), atol=1e-6)


@pytest.mark.parametrize(("storage", "suffix"), [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_single_storage_file_and_log_stamps(tmp_path: Path, kitti04: Drive, storage: str, suffix: str) -> None:
    stamps = jittered_stamps(kitti04.n_steps + 1, seed=2)
    bag = write_bag(tmp_path / "bag", {"/odom": (ODOM, odometry_messages(kitti04, stamps), stamps + 7)}, storage)
    (single,) = bag.glob(f"*{suffix}")
    d = read_rosbag_drive(data_conf(single, odom_from="pose", stamps="log"))
    np.testing.assert_array_equal(d.extra["stamp_ns"], stamps + 7)
    np.testing.assert_allclose(d.drive.xy, kitti04.xy, atol=1e-9)  # Odometry pose at t0 starts the dead reckoning


def test_pipeline_writes_ros2_odometry_that_reads_back(tmp_path: Path, kitti04: Drive) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from pipeline.run import run

    stamps = jittered_stamps(kitti04.n_steps + 1, seed=3)
    log_ns = stamps + 2_000_000
    bag = write_bag(tmp_path / "bag", {"/odom": (ODOM, odometry_messages(kitti04, stamps), log_ns),
                                       "/ground_truth": (TRUTH, truth_messages(kitti04, stamps), log_ns)})
    run_dir = tmp_path / "run"
    res = run(cfg_of("data=rosbag", f"data.bag={bag}", "data.truth_topic=/ground_truth", "data.twist_rule=next",
                     "model=multiscale", "logs=off", "logs.ros2_odometry=true", "progress=false", "compute.n_jobs=1",
                     "report.figures=false"), run_dir)
    metrics = res["score"]["metrics"]
    assert list(metrics.reference) == ["ground truth"]
    assert metrics.paper_ate_per_m.iloc[0] < 1e-2
    table = pd.read_parquet(next((run_dir / "data" / "rosbag" / "drives").glob("*.parquet")))
    np.testing.assert_array_equal(table.stamp_ns.to_numpy(), stamps)
    est = pd.read_parquet(next((run_dir / "estimates" / "multi").rglob("*.parquet")))
    out = run_dir / "ros2" / "multi" / "rosbag__bag" / "rosbag__bag.mcap"
    with out.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        got: dict[str, list[Any]] = {ODOM_TOPIC: [], REFERENCE_TOPIC: []}
        for schema, channel, message, msg in reader.iter_decoded_messages():
            assert schema.name == "nav_msgs/msg/Odometry" and channel.message_encoding == "cdr"
            got[channel.topic].append((message.log_time, msg))
    odom = got[ODOM_TOPIC]
    assert len(odom) == len(got[REFERENCE_TOPIC]) == kitti04.n_steps + 1
    np.testing.assert_array_equal([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in odom], stamps)
    np.testing.assert_array_equal([t for t, _ in odom], log_ns)
    np.testing.assert_allclose([m.pose.pose.position.x for _, m in odom], est.x, atol=1e-9)
    np.testing.assert_allclose([m.pose.pose.position.y for _, m in odom], est.y, atol=1e-9)
    assert {m.header.frame_id for _, m in odom} == {"map"}
    ref = got[REFERENCE_TOPIC]
    np.testing.assert_allclose([m.pose.pose.position.x for _, m in ref], kitti04.x, atol=1e-9)
    # rosbags reads the output as a bag too: pose differences of /mcan/odom give back the estimate
    back = read_rosbag_drive(data_conf(out, odom_topic=ODOM_TOPIC, odom_from="pose")).drive
    np.testing.assert_allclose(back.xy, est[["x", "y"]].to_numpy(), atol=1e-9)


def test_without_truth_the_report_says_so(tmp_path: Path, kitti04: Drive) -> None:
    from pipeline.run import run

    stamps = jittered_stamps(kitti04.n_steps + 1, seed=4)
    bag = write_bag(tmp_path / "bag", {"/odom": (ODOM, odometry_messages(kitti04, stamps), stamps)})
    run_dir = tmp_path / "run"
    res = run(cfg_of("data=rosbag", f"data.bag={bag}", "model=multiscale", "logs=off", "progress=false",
                     "compute.n_jobs=1", "report.figures=false"), run_dir)
    assert list(res["score"]["metrics"].reference) == ["odometry dead reckoning"]
    assert "No ground truth for `rosbag/bag`" in (run_dir / "report.md").read_text()
    assert not read_drive(next((run_dir / "data").rglob("*.parquet"))).meta["ground_truth"]


# ------------------------------------------------------------------------------------------
# bad input: a named error, nothing half written
# ------------------------------------------------------------------------------------------
def _small_bag(tmp_path: Path, stamps: np.ndarray, **extra: tuple[str, list[Any], np.ndarray]) -> Path:
    x = np.linspace(0.0, 1.0, stamps.size)
    d = Drive.from_velocities(np.diff(x) + 0.1, np.zeros(stamps.size - 1))
    regular = T0_NS + np.arange(stamps.size) * 10**8
    topics = {"/odom": (ODOM, odometry_messages(d, regular), regular), **extra}
    msgs = topics["/odom"][1]
    for m, ns in zip(msgs, stamps, strict=True):  # header stamps as given (possibly out of order)
        m.header.stamp.sec, m.header.stamp.nanosec = int(ns // 10**9), int(ns % 10**9)
    return write_bag(tmp_path / "bag", topics)


def _reads(bag: Path, **kw: Any) -> str:
    with pytest.raises(DataFormatError) as info:
        read_rosbag_drive(data_conf(bag, **kw))
    return str(info.value)


def test_missing_topic_lists_the_bags_topics(tmp_path: Path) -> None:
    bag = _small_bag(tmp_path, T0_NS + np.arange(5) * 10**8)
    msg = _reads(bag, odom_topic="/wheel_odom")
    assert "no topic data.odom_topic=/wheel_odom" in msg and "/odom (nav_msgs/msg/Odometry, 5 messages)" in msg
    cfg = SimpleNamespace(data=data_conf(bag, odom_topic="/wheel_odom"), stages=["generate"])
    with pytest.raises(ConfigError, match="/odom \\(nav_msgs/msg/Odometry"):
        check_rosbag(cfg)


def test_unsupported_type_is_named(tmp_path: Path) -> None:
    imu = T["sensor_msgs/msg/Imu"]
    msg = imu(header=_header(T0_NS, "imu"), orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
              orientation_covariance=np.zeros(9), angular_velocity=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
              angular_velocity_covariance=np.zeros(9),
              linear_acceleration=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
              linear_acceleration_covariance=np.zeros(9))
    imu_topic = ("sensor_msgs/msg/Imu", [msg], np.array([T0_NS]))
    bag = _small_bag(tmp_path, T0_NS + np.arange(3) * 10**8, **{"/imu": imu_topic})
    text = _reads(bag, odom_topic="/imu")
    assert "message type sensor_msgs/msg/Imu is not supported" in text and "nav_msgs/msg/Odometry" in text
    text = _reads(bag, truth_topic="/imu")
    assert "data.truth_topic=/imu" in text and "geometry_msgs/msg/PoseStamped" in text


def test_twist_stamped_cannot_give_pose_differences(tmp_path: Path) -> None:
    d = Drive.from_velocities(np.ones(3), np.zeros(3))
    bag = write_bag(tmp_path / "bag", {"/tw": (TWIST, odometry_messages(d, T0_NS + np.arange(4) * 10**8, TWIST),
                                               T0_NS + np.arange(4))})
    assert "geometry_msgs/msg/TwistStamped is not supported for odom_from=pose" in _reads(
        bag, odom_topic="/tw", odom_from="pose")


@pytest.mark.parametrize(("stamps", "expected"), [
    (T0_NS + np.array([0, 1, 3, 2, 4]) * 10**8, "not monotonic: message 3 (t = 0.2 s) comes after message 2"),
    (T0_NS + np.array([0, 1, 1, 2]) * 10**8, "duplicate time stamp: messages 1 and 2 are both at t = 0.1 s"),
    (T0_NS + np.array([0, 1, 2, 52, 53]) * 10**8, "gap of 5 s between message 2 (t = 0.2 s) and message 3"),
])
def test_bad_stamps_say_where(tmp_path: Path, stamps: np.ndarray, expected: str) -> None:
    bag = _small_bag(tmp_path, stamps)
    assert expected in _reads(bag, odom_from="pose")


def test_gap_limit_is_a_setting(tmp_path: Path) -> None:
    bag = _small_bag(tmp_path, T0_NS + np.array([0, 1, 2, 52, 53]) * 10**8)
    assert read_rosbag_drive(data_conf(bag, odom_from="pose", max_gap_s=None)).drive.n_steps == 4
    assert read_rosbag_drive(data_conf(bag, odom_from="pose", max_gap_s=6.0)).drive.n_steps == 4


def test_empty_bag_and_empty_topic(tmp_path: Path) -> None:
    with Writer(tmp_path / "empty", version=9, storage_plugin=StoragePlugin.MCAP) as bag:
        bag.add_connection("/odom", ODOM, typestore=STORE)
    assert "is empty: no messages on any topic" in _reads(tmp_path / "empty")
    bag = _small_bag(tmp_path, T0_NS + np.arange(3) * 10**8, **{"/gt": (TRUTH, [], np.zeros(0))})
    assert "data.truth_topic=/gt: the topic has no messages" in _reads(bag, truth_topic="/gt")
    one = write_bag(tmp_path / "one", {"/odom": (ODOM, odometry_messages(Drive.from_velocities([1.0], [0.0]),
                                                                          np.array([T0_NS, T0_NS + 10**8]))[:1],
                                                 np.array([T0_NS]))})
    assert "needs at least 2 time-stamped samples" in _reads(one)


def test_unknown_storage(tmp_path: Path) -> None:
    other = tmp_path / "old.zip"
    other.write_bytes(b"PK\x03\x04")
    cfg = SimpleNamespace(data=data_conf(other), stages=["generate"])
    with pytest.raises(ConfigError, match=r"unknown storage '\.zip'"):
        check_rosbag(cfg)
    ros1 = tmp_path / "cut.bag"  # a ROS 1 bag with nothing after its version line
    ros1.write_bytes(b"#ROSBAG V2.0\n")
    assert "unknown or unreadable storage" in _reads(ros1) or "cannot be read" in _reads(ros1)
    folder = tmp_path / "plain"
    folder.mkdir()
    assert "without metadata.yaml is not a rosbag2 bag" in _reads(folder)
    bag = _small_bag(tmp_path, T0_NS + np.arange(3) * 10**8)
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("storage_identifier: mcap", "storage_identifier: zarr"))
    assert "Storage plugin 'zarr' not supported" in _reads(bag)


def test_settings_are_checked_before_any_stage(tmp_path: Path) -> None:
    from pipeline.run import run

    bag = _small_bag(tmp_path, T0_NS + np.arange(3) * 10**8)
    for override, expected in [("data.odom_from=imu", "data.odom_from='imu'"),
                               ("data.max_gap_s=-1", "data.max_gap_s=-1"),
                               ("data.twist_rule=simpson", "data.twist_rule='simpson'"),
                               ("data.truth_max_gap_s=0", "data.truth_max_gap_s=0"),
                               ("data.truth_align_m=-5", "data.truth_align_m=-5"),
                               ("data.odom_topic=odom-raw", "data.odom_topic='odom-raw'"),
                               (f"data.bag={tmp_path / 'nope'}", "no such file or folder")]:
        with pytest.raises(ConfigError, match=re.escape(expected)):
            run(cfg_of("data=rosbag", f"data.bag={bag}", override, "logs=off", "progress=false"), tmp_path / "r")
        assert not (tmp_path / "r" / "data").exists()
    with pytest.raises(ConfigError, match=r"data\.bag"):
        run(cfg_of("data=rosbag", "logs=off", "progress=false"), tmp_path / "r")


def test_a_bad_bag_writes_no_drive(tmp_path: Path) -> None:
    from pipeline.run import run

    bag = _small_bag(tmp_path, T0_NS + np.array([0, 1, 1, 2]) * 10**8)  # passes the checks, fails to read
    run_dir = tmp_path / "run"
    with pytest.raises(DataFormatError, match="duplicate time stamp"):
        run(cfg_of("data=rosbag", f"data.bag={bag}", "data.odom_from=pose", "logs=off", "progress=false"), run_dir)
    assert not list(run_dir.rglob("*.parquet")) and not (run_dir / "data" / "index.csv").exists()


R1 = get_typestore(Stores.ROS1_NOETIC)


def _ros1(msg: Any, seq: int) -> Any:
    """A ROS 2 message of this module rebuilt as its ROS 1 twin (headers get a ``seq``)."""
    cls = R1.types[msg.__msgtype__]
    fields = {}
    for name in cls.__dataclass_fields__:
        if name == "__msgtype__":
            continue
        if name == "seq":
            fields[name] = seq
            continue
        value = getattr(msg, name)
        fields[name] = _ros1(value, seq) if hasattr(value, "__msgtype__") else value
    return cls(**fields)


def write_bag1(path: Path, topics: dict[str, tuple[str, list[Any], np.ndarray]]) -> Path:
    """A ROS 1 bag (rosbags' rosbag1 writer, as ``rosbag record`` writes it): ``{topic: (msgtype,
    messages, record times ns)}``; the messages are built as ROS 2 ones and converted."""
    from rosbags.rosbag1 import Writer as Writer1

    with Writer1(path) as bag:
        events = []
        for topic, (msgtype, msgs, log_ns) in topics.items():
            conn = bag.add_connection(topic, msgtype, typestore=R1)
            events += [(int(t), conn, msgtype, _ros1(m, k)) for k, (t, m) in enumerate(zip(log_ns, msgs, strict=True))]
        for t, conn, msgtype, m in sorted(events, key=lambda e: e[0]):
            bag.write(conn, t, R1.serialize_ros1(m, msgtype))
    return path


@pytest.mark.parametrize("odom_from", ["twist", "pose"])
def test_a_ros1_bag_with_topics_without_a_slash_is_read_directly(tmp_path: Path, kitti04: Drive,
                                                                 odom_from: str) -> None:
    stamps = jittered_stamps(kitti04.n_steps + 1, seed=3, dt=0.02, jitter=0.002)  # 50 Hz wheel odometry
    bag = write_bag1(tmp_path / "husky.bag", {"odom": (ODOM, odometry_messages(kitti04, stamps), stamps + 1_000_000),
                                              "groundtruth": (TRUTH, truth_messages(kitti04, stamps), stamps + 2)})
    conf = data_conf(bag, odom_topic="odom", truth_topic="groundtruth", odom_from=odom_from)
    check_rosbag(SimpleNamespace(data=conf, stages=["generate"]))  # a .bag and topics as recorded pass the checks
    sd = read_rosbag_drive(conf)
    d = sd.drive
    assert d.n_steps == kitti04.n_steps and d.meta["ground_truth"]
    np.testing.assert_allclose(d.v, kitti04.v, atol=1e-9)
    np.testing.assert_allclose(d.w, kitti04.w, atol=1e-9)
    np.testing.assert_allclose(d.xy, kitti04.xy, atol=1e-9)
    np.testing.assert_array_equal(sd.extra["stamp_ns"], stamps)
    with pytest.raises(DataFormatError, match=r"has no topic data\.odom_topic=/odom; its topics: groundtruth"):
        read_rosbag_drive(data_conf(bag))  # a name must be given as recorded; the listing shows how


# ------------------------------------------------------------------------------------------
# ground truth topics: GPS (NavSatFix), AMCL-like PoseWithCovarianceStamped, sparse truth, gaps
# ------------------------------------------------------------------------------------------
COV_POSE, NAVSAT = "geometry_msgs/msg/PoseWithCovarianceStamped", "sensor_msgs/msg/NavSatFix"
PLACE = (-27.4772, 153.0281)  # latitude, longitude (deg): QUT Gardens Point, Brisbane


def curvy_drive(n_steps: int, dt: float = 0.05, speed: float = 5.0) -> Drive:
    """A drive at ``speed`` m/s with ``n_steps`` steps of ``dt`` s, weaving left and right (turn rate up
    to 0.25 rad/s), in an odometry frame whose start pose is (3 m, -2 m, 0.3 rad)."""
    k = np.arange(n_steps)
    return Drive.from_velocities(np.full(n_steps, speed * dt), 0.25 * dt * np.sin(2 * np.pi * k / 600), x0=3.0,
                                 y0=-2.0, heading0=0.3, dt=dt)


def positions_at(drive: Drive, stamps: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The drive's positions ``(n, 2)`` (m) at the times ``at`` (ns), linear between its poses at ``stamps``."""
    return np.column_stack([np.interp(at, stamps, a) for a in (drive.x, drive.y)])


def navsat_messages(east: np.ndarray, north: np.ndarray, stamps: np.ndarray, sigma: float,
                    no_fix: tuple[int, ...] = ()) -> list[Any]:
    """GPS fixes at metres east/north of PLACE (geodesic forward on WGS84, independent of any map
    projection), with a diagonal position covariance of std ``sigma`` (m); ``no_fix`` indices get
    status -1 and latitude/longitude 0 as receivers without a fix publish them."""
    from pyproj import Geod

    n = stamps.size
    lon, lat, _ = Geod(ellps="WGS84").fwd(np.full(n, PLACE[1]), np.full(n, PLACE[0]),
                                          np.degrees(np.arctan2(east, north)), np.hypot(east, north))
    cov = np.diag([sigma**2, sigma**2, (2 * sigma) ** 2]).ravel()
    msgs = []
    for k, ns in enumerate(stamps):
        bad = k in no_fix
        msgs.append(T[NAVSAT](header=_header(ns, "gps"),
                              status=T["sensor_msgs/msg/NavSatStatus"](status=-1 if bad else 0, service=1),
                              latitude=0.0 if bad else float(lat[k]), longitude=0.0 if bad else float(lon[k]),
                              altitude=31.0, position_covariance=cov, position_covariance_type=2))
    return msgs


def cov_pose_messages(xy: np.ndarray, heading: np.ndarray, stamps: np.ndarray, sigma: float) -> list[Any]:
    """``PoseWithCovarianceStamped`` in ``map`` as AMCL publishes it, x/y std ``sigma`` (m)."""
    cov = np.zeros(36)
    cov[[0, 7, 35]] = sigma**2, sigma**2, 0.01
    return [T[COV_POSE](header=_header(ns, "map"), pose=T["geometry_msgs/msg/PoseWithCovariance"](
        pose=_pose(p[0], p[1], h), covariance=cov)) for p, h, ns in zip(xy, heading, stamps, strict=True)]


def test_fixes_project_to_metres_east_and_north() -> None:
    from pipeline.sources.rosbag import project_fixes

    east, north = np.array([0.0, 850.0, -1200.0, 30.0]), np.array([0.0, -400.0, 950.0, 2000.0])
    msgs = navsat_messages(east, north, T0_NS + np.arange(4) * 10**9, 1.0)
    lat, lon = np.array([m.latitude for m in msgs]), np.array([m.longitude for m in msgs])
    x, y = project_fixes(lat, lon, PLACE[0], PLACE[1])
    np.testing.assert_allclose(np.column_stack((x, y)), np.column_stack((east, north)), atol=0.01)  # 1 cm at 2 km


def test_gps_truth_is_projected_and_fitted_to_the_odometry(tmp_path: Path, multiscale: Tracker) -> None:
    from pipeline.sources.stamped import scored_part

    drive = curvy_drive(1800)  # 90 s at 20 Hz, 450 m
    stamps = jittered_stamps(drive.n_steps + 1, seed=5, dt=0.05, jitter=0.005)
    gps_ns = np.arange(stamps[0] + 13_000_000, stamps[-1], 200_000_000)  # 5 Hz, its own clock phase
    rng = np.random.default_rng(5)
    sigma, angle, offset = 1.0, 1.1, np.array([120.0, -40.0])  # GPS frame: ENU, rotated and shifted
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    clean = positions_at(drive, stamps, gps_ns)
    enu = clean @ rot.T + offset + rng.normal(0.0, sigma, clean.shape)
    no_fix = (7, 8, 200)
    bag = write_bag(tmp_path / "bag", {"/odom": (ODOM, odometry_messages(drive, stamps), stamps),
                                       "/fix": (NAVSAT, navsat_messages(enu[:, 0], enu[:, 1], gps_ns, sigma, no_fix),
                                                gps_ns)})
    conf = data_conf(bag, truth_topic="/fix")
    check_rosbag(SimpleNamespace(data=conf, stages=["generate"]))
    d = read_rosbag_drive(conf).drive
    truth = d.meta["truth"]
    assert truth["kind"] == "gps" and truth["n_no_fix"] == len(no_fix) and truth["n_fixes"] == gps_ns.size - 3
    assert truth["median_horizontal_std_m"] == pytest.approx(sigma) and truth["covariance_types"] == {
        "diagonal known": gps_ns.size - 3}
    assert truth["origin_lat_deg"] == pytest.approx(PLACE[0], abs=0.01)
    assert d.meta["frame_id"] == "odom" and truth["frame_id"] == "gps"  # moved into the odometry's frame
    assert truth["align"]["rotation_deg"] == pytest.approx(-np.degrees(angle), abs=1.0)
    assert truth["align"]["rms_m"] == pytest.approx(sigma * np.sqrt(2), rel=0.35)
    cov = d.meta["truth_coverage"]
    assert cov["dropped_before"] == 1 and cov["dropped_after"] == 1  # odometry before the first, after the last fix
    exact = drive.xy[1:-1]  # the odometry poses at the kept stamps
    err = np.hypot(*(d.xy - exact).T)
    assert np.sqrt(np.mean(err**2)) < 1.5 * sigma and np.median(err) < 1.5 * sigma  # within the GPS noise
    assert d.heading[0] == pytest.approx(drive.heading[1])  # the tracker starts from the odometry's heading
    est = _track(multiscale, d)
    gt, est_xy, extra = scored_part(d, est)
    assert extra == {"truth_coverage": 1.0}
    ate_gps, ate_exact = paper_ate_per_m(gt, est_xy, d.distance), paper_ate_per_m(exact, est, d.distance)
    assert ate_exact < 1e-2 and ate_gps < 1.5e-2  # the tracker's own error and the GPS noise, ~2 sigma / 450 m
    assert abs(ate_gps - ate_exact) < 3 * sigma / d.distance


def test_gps_errors_are_named(tmp_path: Path) -> None:
    drive = curvy_drive(200)  # 50 m
    stamps = T0_NS + np.arange(drive.n_steps + 1) * 50_000_000
    gps_ns = stamps[::4]
    xy = positions_at(drive, stamps, gps_ns)
    lost = navsat_messages(xy[:, 0], xy[:, 1], gps_ns, 1.0, no_fix=tuple(range(1, gps_ns.size)))
    bag = write_bag(tmp_path / "lost", {"/odom": (ODOM, odometry_messages(drive, stamps), stamps),
                                        "/fix": (NAVSAT, lost, gps_ns)})
    assert "1 of 51 NavSatFix messages have a fix" in _reads(bag, truth_topic="/fix")
    bag = write_bag(tmp_path / "ok", {"/odom": (ODOM, odometry_messages(drive, stamps), stamps),
                                      "/fix": (NAVSAT, navsat_messages(xy[:, 0], xy[:, 1], gps_ns, 1.0), gps_ns)})
    text = _reads(bag, truth_topic="/fix", truth_align_m=3.0)
    assert "data.truth_align_m = 3 m" in text and "at least 5 m are needed" in text
    assert text.endswith("raise data.truth_align_m")
    assert read_rosbag_drive(data_conf(bag, truth_topic="/fix", truth_align_m=None)).drive.meta["truth"]["align"][
        "window_m"] is None  # null: fitted over the whole drive


@pytest.mark.parametrize("ros1", [False, True])
def test_pose_with_covariance_truth(tmp_path: Path, kitti04: Drive, ros1: bool) -> None:
    stamps = jittered_stamps(kitti04.n_steps + 1, seed=6)
    topics = {"/odom": (ODOM, odometry_messages(kitti04, stamps), stamps),
              "/amcl_pose": (COV_POSE, cov_pose_messages(kitti04.xy, kitti04.heading, stamps, 0.2), stamps + 1)}
    bag = write_bag1(tmp_path / "run.bag", topics) if ros1 else write_bag(tmp_path / "bag", topics)
    sd = read_rosbag_drive(data_conf(bag, truth_topic="/amcl_pose"))
    d = sd.drive
    np.testing.assert_allclose(d.xy, kitti04.xy, atol=1e-9)
    np.testing.assert_allclose(d.heading, kitti04.heading, atol=1e-9)  # its own heading, in its own frame
    assert d.meta["frame_id"] == "map" and d.meta["truth"]["median_horizontal_std_m"] == pytest.approx(0.2)
    assert d.meta["truth_coverage"]["fraction"] == 1.0 and sd.extra["truth_covered"].all()


def test_sparse_truth_is_not_an_odometry_gap(tmp_path: Path, multiscale: Tracker) -> None:
    drive = curvy_drive(1200, speed=1.0)  # 60 s at 20 Hz, 1 m/s: a small robot
    stamps = jittered_stamps(drive.n_steps + 1, seed=7, dt=0.05, jitter=0.005)
    amcl_ns = np.arange(stamps[0], stamps[-1] + 1, 2_000_000_000)  # 0.5 Hz
    xy = positions_at(drive, stamps, amcl_ns)
    heading = np.interp(amcl_ns, stamps, drive.heading)
    bag = write_bag(tmp_path / "bag", {"/odom": (ODOM, odometry_messages(drive, stamps), stamps),
                                       "/amcl_pose": (COV_POSE, cov_pose_messages(xy, heading, amcl_ns, 0.05),
                                                      amcl_ns)})
    sd = read_rosbag_drive(data_conf(bag, truth_topic="/amcl_pose"))  # max_gap_s = 1 s holds the odometry only
    d, cov = sd.drive, sd.drive.meta["truth_coverage"]
    last = int(np.searchsorted(stamps, amcl_ns[-1], "right")) - 1  # odometry after the last pose is dropped
    assert d.n_steps == last and cov["dropped_after"] == drive.n_steps - last and cov["dropped_before"] == 0
    assert cov["fraction"] == 1.0 and cov["poses"] == [[0, last]] and cov["truth_median_interval_s"] == 2.0
    assert cov["times_s"] == [[0.0, pytest.approx((stamps[last] - stamps[0]) / 1e9)]]
    assert np.hypot(*(d.xy - drive.xy[:last + 1]).T).max() < 0.15  # a 2 m chord on a 4 m radius: 0.12 m off
    assert "truth_max_gap_s = 1 s" in _reads(bag, truth_topic="/amcl_pose", truth_max_gap_s=1.0)
    est = _track(multiscale, d)  # scores as against the exact track, to within the chords' error
    ate_sparse = paper_ate_per_m(d.xy, est, d.distance)
    ate_exact = paper_ate_per_m(drive.xy[:last + 1], est, d.distance)
    assert ate_exact < 1e-2 and abs(ate_sparse - ate_exact) < 0.2 / d.distance


def test_truth_gap_is_left_out_of_the_score(tmp_path: Path) -> None:
    from pipeline.run import run

    drive = curvy_drive(1200, speed=1.0)
    stamps = jittered_stamps(drive.n_steps + 1, seed=8, dt=0.05, jitter=0.005)
    truth_ns = np.arange(stamps[0] + 500_000_000, stamps[-1], 1_000_000_000)  # 1 Hz from 0.5 s on ...
    truth_ns = truth_ns[(truth_ns < stamps[0] + 20.6e9) | (truth_ns > stamps[0] + 40.4e9)]  # ... a hole 20.5-40.5 s
    xy, heading = positions_at(drive, stamps, truth_ns), np.interp(truth_ns, stamps, drive.heading)
    bag = write_bag(tmp_path / "bag", {"/odom": (ODOM, odometry_messages(drive, stamps), stamps),
                                       "/truth": (TRUTH, [T[TRUTH](header=_header(ns, "map"), pose=_pose(*p, h))
                                                          for p, h, ns in zip(xy, heading, truth_ns, strict=True)],
                                                  truth_ns)})
    run_dir = tmp_path / "run"
    res = run(cfg_of("data=rosbag", f"data.bag={bag}", "data.truth_topic=/truth", "data.twist_rule=next",
                     "model=multiscale", "logs=off", "progress=false", "compute.n_jobs=1", "report.figures=false"),
              run_dir)
    d = read_drive(next((run_dir / "data" / "rosbag" / "drives").glob("*.parquet")))
    cov = d.meta["truth_coverage"]
    t = (stamps - stamps[0]) / 1e9
    kept = t[cov["dropped_before"]:stamps.size - cov["dropped_after"]]
    inside = (kept - kept[0] <= 20.0 + 1e-9) | (kept - kept[0] >= 40.0 - 1e-9)
    assert cov["dropped_before"] == int(np.sum(t < 0.5)) and cov["n_covered"] == int(inside.sum())
    assert len(cov["poses"]) == 2 and cov["times_s"][0][1] <= 20.0 <= cov["times_s"][1][0] - 19.9
    row = res["score"]["metrics"].iloc[0]
    assert row.n_poses == cov["n_covered"] and row.truth_coverage == pytest.approx(cov["fraction"])
    assert 0.6 < row.truth_coverage < 0.7 and row.paper_ate_per_m < 5e-3
    est = pd.read_parquet(next((run_dir / "estimates" / "multi").rglob("*.parquet")))[["x", "y"]].to_numpy()
    mask = np.zeros(d.n_steps + 1, dtype=bool)
    for a, b in cov["poses"]:
        mask[a:b + 1] = True
    assert row.ate == pytest.approx(np.sqrt(np.mean(np.sum((est[mask] - d.xy[mask]) ** 2, axis=1))))
    report = (run_dir / "report.md").read_text()
    (a0, b0), (a1, b1) = cov["poses"]
    assert f"scored on {cov['n_covered']} of {d.n_steps + 1} poses" in report
    assert f"poses {a0}–{b0}" in report and f"poses {a1}–{b1}" in report and "`data.truth_max_gap_s` = 2.5 s" in report


# ------------------------------------------------------------------------------------------
# reversing: the estimate reverses too, with the body's heading and a negative speed
# ------------------------------------------------------------------------------------------
def reversing_drive(dt: float = 0.05) -> Drive:
    """A small robot: 20 s forwards at 1 m/s weaving, 8 s back at 0.5 m/s turning, 4 s at rest with
    its encoder jittering to -0.0015 m/s, 15 s forwards again; start pose (3 m, -2 m, 2.9 rad), so the
    heading crosses +-pi."""
    def n(s: float) -> int:
        return round(s / dt)

    k = np.arange(n(20))
    speed = np.concatenate((np.full(n(20), 1.0), np.full(n(8), -0.5), np.where(np.arange(n(4)) % 5 == 2, -0.0015, 0),
                            np.full(n(15), 1.0)))
    rate = np.concatenate((0.3 * np.sin(2 * np.pi * k / n(10)), np.full(n(8), 0.2), np.zeros(n(4)),
                           np.full(n(15), -0.1)))
    return Drive.from_velocities(speed * dt, rate * dt, x0=3.0, y0=-2.0, heading0=2.9, dt=dt)


def _read_odometry(bag_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``/mcan/odom`` of a rosbag2 folder read with rosbags: x, y, yaw (rad), twist linear.x, angular.z."""
    from rosbags.highlevel import AnyReader

    from mcan.io.stamped import yaw_from_quaternion

    with AnyReader([bag_dir], default_typestore=STORE) as reader:
        conns = [c for c in reader.connections if c.topic == ODOM_TOPIC]
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
    q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z,
                   m.pose.pose.orientation.w] for m in msgs])
    xy = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for m in msgs])
    yaw = yaw_from_quaternion(*q.T)
    twist = np.array([[m.twist.twist.linear.x, m.twist.twist.angular.z] for m in msgs])
    return xy, yaw, twist[:, 0], twist[:, 1]


@pytest.mark.parametrize(("form", "odom_from"), [("ros1", "twist"), ("ros2", "pose")])
def test_a_reversing_robot_is_tracked_reversing_and_published_with_its_heading(tmp_path: Path, form: str,
                                                                               odom_from: str) -> None:
    from pipeline.run import run

    drive = reversing_drive()
    stamps = jittered_stamps(drive.n_steps + 1, seed=11, dt=0.05, jitter=0.005)
    topics = {"odom": (ODOM, odometry_messages(drive, stamps), stamps + 1_000_000),
              "ground_truth": (TRUTH, truth_messages(drive, stamps), stamps + 2_000_000)}
    if form == "ros1":
        bag = write_bag1(tmp_path / "jackal.bag", topics)
    else:
        bag = write_bag(tmp_path / "turtlebot", {f"/{k}": v for k, v in topics.items()})
    slash = "" if form == "ros1" else "/"
    run_dir = tmp_path / "run"
    res = run(cfg_of("data=rosbag", f"data.bag={bag}", f"data.odom_topic={slash}odom", f"data.odom_from={odom_from}",
                     f"data.truth_topic={slash}ground_truth", "data.twist_rule=next", "model=multiscale", "logs=off",
                     "logs.ros2_odometry=true", "progress=false", "compute.n_jobs=1", "report.figures=false"), run_dir)
    d = read_drive(next((run_dir / "data" / "rosbag" / "drives").glob("*.parquet")))
    np.testing.assert_allclose(d.v, drive.v, atol=1e-9)  # the reversing steps are v < 0 on the way in
    row = res["score"]["metrics"].iloc[0]
    assert row.paper_ate_per_m < 2e-3  # 0.2 % of the 36 m driven
    (out,) = (run_dir / "ros2" / "multi").iterdir()
    xy, yaw, speed, turn = _read_odometry(out)
    assert len(yaw) == drive.n_steps + 1
    # heading: the body's throughout (no half turn while reversing), continuous through +-pi
    off = np.degrees(np.abs(np.angle(np.exp(1j * (yaw - drive.heading)))))
    assert off.max() < 3.0
    # speed sign follows the input: forwards > 0, backwards < 0; at rest (jitter) it stays near zero
    dt = np.diff(stamps) / 1e9
    given = drive.v / dt
    moving = np.abs(given) > 0.2
    inner = moving & np.concatenate(([False], moving[:-1])) & np.concatenate((moving[1:], [False]))
    assert np.all(np.sign(speed[1:][inner]) == np.sign(given[inner]))
    assert np.sum(given < -0.2) > 100 and np.all(np.abs(speed[1:][np.abs(given) < 0.01]) < 0.05)
    # the heading rate is the robot's (|w| <= 0.3 rad/s), no +-pi / dt spikes at the turnarounds
    assert np.abs(turn).max() < 0.5
    assert np.hypot(*(xy[-1] - drive.xy[-1])) < 0.1
