"""ROS 2 odometry out (``logs.ros2_odometry``): a real tracker's estimate of a known drive written as a
rosbag2 bag and read back with rosbags' Reader / AnyReader: the bag's layout and metadata, the
topics' types, QoS and hashes, the stamps, the child frames, the covariance convention, and the
pose and twist against the estimate (heading through +-pi, reversing)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML

from mcan.drive import Drive, wrap_angle
from mcan.errors import DataFormatError
from mcan.io.table import write_drive
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs.ros2_out import (
    BAG_VERSION,
    ODOM_QOS,
    ODOM_TOPIC,
    REFERENCE_CHILD_FRAME,
    REFERENCE_TOPIC,
    PlanarTrack,
    write_estimate_odometry,
    write_odometry_bag,
)

T0_NS = 1_700_000_000_000_000_000
N_STEPS = 240
MODELS = {"multi": TrackerConfig.multiscale(size=32), "single": TrackerConfig.single_scale(size=32)}


@pytest.fixture(scope="module")
def drive() -> Drive:
    """Four and a half turns (the heading crosses +-pi eight times) at 0.6-1.4 m per 0.1 s step."""
    k = np.arange(N_STEPS)
    v = 1.0 + 0.4 * np.sin(k / 17.0)
    w = 0.12 + 0.05 * np.cos(k / 11.0)
    return Drive.from_velocities(v, w, dt=0.1, name="test/circles", meta={"frame_id": "odom"})


@pytest.fixture(scope="module")
def stamps() -> tuple[np.ndarray, np.ndarray]:
    """Jittered header stamps (ns, 0.07-0.13 s apart) and record times 2 ms later."""
    steps = np.round((0.1 + np.random.default_rng(7).uniform(-0.03, 0.03, N_STEPS)) * 1e9).astype(np.int64)
    stamp = T0_NS + np.concatenate(([0], np.cumsum(steps)))
    return stamp, stamp + 2_000_000


@pytest.fixture(scope="module")
def estimates(drive: Drive) -> dict[str, Any]:
    return {model: Tracker(cfg).run(drive.v, drive.w) for model, cfg in MODELS.items()}


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory, drive: Drive, stamps: tuple[np.ndarray, np.ndarray],
         estimates: dict[str, Any]) -> dict[str, Path]:
    """One bag per model, written as the track stage does (``ros2/<model>/<drive>.mcap`` given);
    the estimate's heading is passed wrapped to (-pi, pi], as a tracker reporting yaw would."""
    root = tmp_path_factory.mktemp("run")
    stamp, log_ns = stamps
    table = write_drive(drive, root / "drives" / "test__circles.parquet",
                        extra={"stamp_ns": stamp, "log_time_ns": log_ns}, t=(stamp - stamp[0]) / 1e9)
    return {model: write_estimate_odometry(table, drive, res.x, res.y, wrap_angle(res.heading),
                                           root / "ros2" / model / "test__circles.mcap", model=model)
            for model, res in estimates.items()}


def read_bag(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """``{topic: [(record time ns, message)]}`` of a bag, read with AnyReader (the bag's own types)."""
    out: dict[str, list[tuple[int, Any]]] = {}
    with AnyReader([path]) as reader:
        for conn, timestamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append((timestamp, reader.deserialize(raw, conn.msgtype)))
    return out


def header_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def yaw(msg: Any) -> float:
    q = msg.pose.pose.orientation
    return float(2 * np.arctan2(q.z, q.w))


def test_a_bag_folder_per_model_and_drive(bags: dict[str, Path]) -> None:
    for model, bag in bags.items():
        assert bag == bag.parent.parent / model / "test__circles" and bag.is_dir()
        assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "test__circles.mcap"]
        assert sorted(p.name for p in bag.parent.iterdir()) == ["test__circles"]  # no temporary left
        info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["version"] == BAG_VERSION == 9 and info["storage_identifier"] == "mcap"
        assert info["relative_file_paths"] == ["test__circles.mcap"]
        assert info["message_count"] == 2 * (N_STEPS + 1)
        assert info["custom_data"]["model"] == model and info["custom_data"]["drive"] == "test/circles"
        assert info["custom_data"]["reference"] == "ground truth"


def test_connections_types_qos_and_hashes(bags: dict[str, Path]) -> None:
    store = get_typestore(Stores.ROS2_HUMBLE)
    msgdef, _ = store.generate_msgdef("nav_msgs/msg/Odometry", ros_version=2)
    with Reader(bags["multi"]) as reader:
        assert {c.topic for c in reader.connections} == {ODOM_TOPIC, REFERENCE_TOPIC}
        assert reader.message_count == 2 * (N_STEPS + 1)
        for conn in reader.connections:
            assert conn.msgtype == "nav_msgs/msg/Odometry" and conn.msgcount == N_STEPS + 1
            assert conn.digest == store.hash_rihs01("nav_msgs/msg/Odometry")
            assert conn.msgdef.data == msgdef  # the definition travels in the MCAP schema
            assert conn.ext.serialization_format == "cdr"  # type: ignore[union-attr]
            (qos,) = conn.ext.offered_qos_profiles  # type: ignore[union-attr]
            assert qos == ODOM_QOS
            assert (qos.history.name, qos.depth, qos.reliability.name, qos.durability.name) == (
                "KEEP_LAST", 10, "RELIABLE", "VOLATILE")


def test_stamps_are_the_inputs(bags: dict[str, Path], stamps: tuple[np.ndarray, np.ndarray]) -> None:
    stamp, log_ns = stamps
    for bag in bags.values():
        for topic, got in read_bag(bag).items():
            assert len(got) == N_STEPS + 1, topic
            heads = np.array([header_ns(m) for _, m in got])
            assert np.all(np.diff(heads) > 0)
            np.testing.assert_array_equal(heads, stamp)
            np.testing.assert_array_equal([t for t, _ in got], log_ns)


def test_child_frame_per_model_and_the_input_frame(bags: dict[str, Path]) -> None:
    for model, bag in bags.items():
        got = read_bag(bag)
        assert {m.child_frame_id for _, m in got[ODOM_TOPIC]} == {f"mcan_{model}"}
        assert {m.child_frame_id for _, m in got[REFERENCE_TOPIC]} == {REFERENCE_CHILD_FRAME}
        assert {m.header.frame_id for ms in got.values() for _, m in ms} == {"odom"}


def test_covariances_are_marked_unknown(bags: dict[str, Path]) -> None:
    unknown = np.zeros(36)
    unknown[0] = -1.0
    for bag in bags.values():
        for msgs in read_bag(bag).values():
            for _, m in msgs:
                np.testing.assert_array_equal(m.pose.covariance, unknown)
                np.testing.assert_array_equal(m.twist.covariance, unknown)


def test_pose_and_heading_follow_the_estimate_through_pi(bags: dict[str, Path], estimates: dict[str, Any],
                                                         stamps: tuple[np.ndarray, np.ndarray]) -> None:
    dt = np.diff(stamps[0]) / 1e9
    for model, bag in bags.items():
        est, odom = estimates[model], [m for _, m in read_bag(bag)[ODOM_TOPIC]]
        assert np.ptp(est.heading) > 8 * np.pi  # the wrapped heading the bag was given jumps by 2 pi
        np.testing.assert_allclose([m.pose.pose.position.x for m in odom], est.x, atol=1e-9)
        np.testing.assert_allclose([m.pose.pose.position.y for m in odom], est.y, atol=1e-9)
        assert all(m.pose.pose.orientation.w >= 0 for m in odom)
        h = np.unwrap([yaw(m) for m in odom])
        assert np.abs(np.diff(h)).max() < np.pi
        np.testing.assert_allclose(h, est.heading, atol=1e-9)
        rate = np.array([m.twist.twist.angular.z for m in odom])
        assert rate[0] == 0.0
        np.testing.assert_allclose(rate[1:], np.diff(est.heading) / dt, rtol=1e-9, atol=1e-9)
        assert np.abs(rate).max() < 3.0  # rad/s; a wrap would give 2 pi / 0.13 s = 48 rad/s


def test_twist_is_the_estimates_body_frame_motion(bags: dict[str, Path], estimates: dict[str, Any], drive: Drive,
                                                  stamps: tuple[np.ndarray, np.ndarray]) -> None:
    dt = np.diff(stamps[0]) / 1e9
    for model, bag in bags.items():
        est, got = estimates[model], read_bag(bag)
        odom = [m for _, m in got[ODOM_TOPIC]]
        dx, dy, h = np.diff(est.x), np.diff(est.y), est.heading[1:]
        forward = np.array([m.twist.twist.linear.x for m in odom])
        sideways = np.array([m.twist.twist.linear.y for m in odom])
        assert forward[0] == sideways[0] == 0.0
        np.testing.assert_allclose(forward[1:], (dx * np.cos(h) + dy * np.sin(h)) / dt, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(sideways[1:], (dy * np.cos(h) - dx * np.sin(h)) / dt, rtol=1e-9, atol=1e-9)
        assert np.all(forward[1:] > 0)  # the drive goes forwards
        np.testing.assert_allclose(forward[1:] * dt, drive.v, atol=0.1)  # and the tracker follows its speed
        ref = [m for _, m in got[REFERENCE_TOPIC]]
        # the canonical integrator moves along the new heading: the reference twist is v / dt, w / dt exactly
        np.testing.assert_allclose([m.twist.twist.linear.x for m in ref[1:]], drive.v / dt, rtol=1e-9)
        np.testing.assert_allclose([m.twist.twist.linear.y for m in ref[1:]], 0.0, atol=1e-9)
        np.testing.assert_allclose([m.twist.twist.angular.z for m in ref[1:]], drive.w / dt, rtol=1e-9)


def test_reversing_gives_a_negative_forward_speed(tmp_path: Path) -> None:
    stamp = T0_NS + np.arange(6, dtype=np.int64) * 200_000_000
    k = np.arange(6.0)
    tracks = {"/backwards": PlanarTrack("a", -0.5 * k, 0.0 * k, 0.0 * k),  # facing +x, moving -x
              "/turned": PlanarTrack("b", 0.5 * k, 0.0 * k, np.full(6, np.pi))}  # facing -x, moving +x
    bag = write_odometry_bag(tmp_path / "rev", stamp, stamp, tracks)
    for topic, msgs in read_bag(bag).items():
        np.testing.assert_allclose([m.twist.twist.linear.x for _, m in msgs], [0.0] + [-2.5] * 5, atol=1e-12,
                                   err_msg=topic)
        assert {m.header.frame_id for _, m in msgs} == {"map"}


def test_an_existing_bag_is_replaced(tmp_path: Path) -> None:
    stamp = T0_NS + np.arange(4, dtype=np.int64) * 100_000_000
    track = PlanarTrack("a", np.arange(4.0), np.zeros(4), np.zeros(4))
    first = write_odometry_bag(tmp_path / "b.mcap", stamp, stamp, {"/a": track})
    again = write_odometry_bag(tmp_path / "b", stamp, stamp, {"/a": track._replace(x=2 * track.x)})
    assert first == again == tmp_path / "b" and sorted(p.name for p in tmp_path.iterdir()) == ["b"]
    np.testing.assert_allclose([m.pose.pose.position.x for _, m in read_bag(again)["/a"]], 2 * track.x)


@pytest.mark.parametrize(("stamp", "x", "what"), [
    ([0, 10, 10, 20], [0.0, 1, 2, 3], "strictly increasing"),
    ([0, 10, 20, 30], [0.0, 1, 2], "values for 4 stamps"),
    ([0, 10, 20, 30], [0.0, 1, np.nan, 3], "non-finite"),
    ([0], [0.0], ">= 2 poses"),
])
def test_bad_tracks_are_one_line_and_write_nothing(tmp_path: Path, stamp: list[int], x: list[float],
                                                   what: str) -> None:
    n = len(stamp)
    track = PlanarTrack("a", np.array(x), np.zeros(len(x)), np.zeros(len(x)))
    with pytest.raises(DataFormatError, match=what) as err:
        write_odometry_bag(tmp_path / "bad", np.array(stamp, np.int64), np.zeros(n, np.int64), {"/a": track})
    assert "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []
