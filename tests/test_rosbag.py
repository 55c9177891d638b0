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
from pipeline.ros2_out import ODOM_TOPIC, REFERENCE_TOPIC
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
            "twist_rule": "next", "max_gap_s": 1.0, "sources": ["rosbag"]}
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
