"""CSV odometry tables and the stamped-odometry arithmetic: integration rules over irregular
intervals, reversing, truth matching, column names and units, named errors."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd
import pytest
from test_pipeline import cfg_of

from mcan.drive import Drive, integrate
from mcan.errors import ConfigError, DataFormatError
from mcan.io.stamped import check_stamps, interpolate_poses, steps_from_positions, steps_from_twist
from pipeline.sources.csv_table import check_csv, read_csv_drive


def jittered(n: int, seed: int = 0, dt: float = 0.1, jitter: float = 0.03) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate(([0.0], np.cumsum(dt + rng.uniform(-jitter, jitter, n - 1))))


def data_conf(path: Path, **kw: Any) -> SimpleNamespace:
    columns = SimpleNamespace(t="t", v="v", w="w", x="x", y="y", heading="heading")
    for key in list(kw):
        if key.startswith("col_"):
            setattr(columns, key[4:], kw.pop(key))
    base = {"file": str(path), "truth_file": None, "columns": columns, "time_unit": "s", "twist_rule": "trapezoid",
            "max_gap_s": 1.0, "truth_max_gap_s": 2.5, "sources": ["csv"]}
    return SimpleNamespace(**{**base, **kw})


# ------------------------------------------------------------------------------------------
# mcan.io.stamped
# ------------------------------------------------------------------------------------------
def _smooth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Speed 5 + 2 sin(0.3 t) m/s and yaw rate 0.2 cos(0.1 t) rad/s, with their exact integrals."""
    speed, rate = 5 + 2 * np.sin(0.3 * t), 0.2 * np.cos(0.1 * t)
    dist, turn = 5 * t - 2 / 0.3 * np.cos(0.3 * t), 2 * np.sin(0.1 * t)
    return speed, rate, np.diff(dist), np.diff(turn)


def test_trapezoid_integrates_instantaneous_samples_over_irregular_steps() -> None:
    t = jittered(600, seed=5)
    speed, rate, exact_v, exact_w = _smooth(t)
    v, w, n_rev = steps_from_twist(t, speed, rate, rule="trapezoid")
    assert n_rev == 0
    assert np.abs(v - exact_v).max() < 2e-4 and np.abs(w - exact_w).max() < 2e-6
    v_prev, _, _ = steps_from_twist(t, speed, rate, rule="previous")
    assert np.abs(v_prev - exact_v).max() > 20 * np.abs(v - exact_v).max()  # the hold rule is first order only


def test_next_rule_is_exact_for_interval_means() -> None:
    t = jittered(200, seed=6)
    _, _, exact_v, exact_w = _smooth(t)
    dt = np.diff(t)
    speed = np.concatenate(([0.0], exact_v / dt))
    rate = np.concatenate(([0.0], exact_w / dt))
    v, w, _ = steps_from_twist(t, speed, rate, rule="next")
    np.testing.assert_allclose(v, exact_v, atol=1e-12)
    np.testing.assert_allclose(w, exact_w, atol=1e-12)


def test_reversing_is_a_signed_speed_that_integrates_to_the_motion() -> None:
    t = np.arange(7.0)
    speed = np.array([1.0, 1.0, -1.0, -1.0, 0.0, 1.0, 1.0])
    rate = np.array([0.0, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0])
    v, w, n_rev = steps_from_twist(t, speed, rate, rule="previous")
    np.testing.assert_allclose(v, speed[:-1])  # backwards is v < 0, not a half turn
    np.testing.assert_allclose(w, rate[:-1])  # the heading is the body's throughout
    assert n_rev == 2
    x, y, h = integrate(v, w)
    d = speed[:-1]
    yaw = np.concatenate(([0.0], np.cumsum(rate[:-1])))
    np.testing.assert_allclose(h, yaw, atol=1e-12)
    np.testing.assert_allclose(x[1:], np.cumsum(d * np.cos(yaw[1:])), atol=1e-12)
    np.testing.assert_allclose(y[1:], np.cumsum(d * np.sin(yaw[1:])), atol=1e-12)


def test_encoder_jitter_below_zero_is_a_tiny_step_back_not_a_turn() -> None:
    t = np.arange(0.0, 5.0, 0.1)
    speed = np.where(np.arange(t.size) % 7 == 3, -0.0015, 0.0)  # a robot at rest, its encoder jittering
    v, w, n_rev = steps_from_twist(t, speed, np.zeros(t.size), rule="next")
    assert n_rev > 0 and np.all(w == 0.0) and np.abs(v).max() <= 0.0015 * 0.1 + 1e-15


def test_pose_differences_with_body_yaw_sign_reversing_steps() -> None:
    # facing +x (yaw 0) throughout: forwards 2 m, back 1.5 m, forwards 1 m
    x = np.array([0.0, 1.0, 2.0, 1.25, 0.5, 1.5])
    y = np.zeros(6)
    yaw = np.zeros(6)
    v, w, h = steps_from_positions(x, y, heading0=0.0, yaw=yaw)
    np.testing.assert_allclose(v, [1.0, 1.0, -0.75, -0.75, 1.0])
    np.testing.assert_allclose(w, 0.0, atol=1e-12)
    np.testing.assert_allclose(h, 0.0, atol=1e-12)
    xi, yi, _ = integrate(v, w, heading0=0.0)
    np.testing.assert_allclose(np.column_stack((xi, yi)), np.column_stack((x, y)), atol=1e-12)
    # without the yaw the direction of motion is the heading (KITTI): a half turn, v >= 0
    v2, w2, _ = steps_from_positions(x, y, heading0=0.0)
    assert np.all(v2 >= 0) and abs(abs(w2[2]) - np.pi) < 1e-12


def test_pose_differences_start_from_the_given_heading() -> None:
    x, y = np.array([0.0, 0.0, 1.0, 2.0]), np.array([0.0, 0.0, 1.0, 1.0])
    v, w, h = steps_from_positions(x, y, heading0=0.5)
    assert h[0] == 0.5 and w[0] == 0.0  # standing still: keep the start heading
    np.testing.assert_allclose(w[1], np.pi / 4 - 0.5)
    xi, yi, _ = integrate(v, w, heading0=0.5)
    np.testing.assert_allclose(np.column_stack((xi, yi)), np.column_stack((x, y)), atol=1e-12)
    with pytest.raises(DataFormatError, match="never moves"):
        steps_from_positions(np.zeros(3), np.zeros(3))


def test_truth_interpolation_is_linear_and_continuous_through_pi() -> None:
    ts = np.array([0.0, 1.0, 2.0])
    tx, ty, tyaw = interpolate_poses(ts, [0.0, 1.0, 2.0], [0.0, 2.0, 4.0], [3.0, -3.0, -2.9], np.array([0.5, 1.5]))
    np.testing.assert_allclose(tx, [0.5, 1.5])
    np.testing.assert_allclose(ty, [1.0, 3.0])
    np.testing.assert_allclose(tyaw[0], 3.0 + (2 * np.pi - 6.0) / 2)  # the short way round, not through 0
    with pytest.raises(DataFormatError, match=r"t = 2\.5 s lies outside its time span"):
        interpolate_poses(ts, [0, 1, 2], [0, 1, 2], [0, 0, 0], np.array([1.0, 2.5]))


def test_check_stamps_rejects_nan() -> None:
    with pytest.raises(DataFormatError, match="row 1 has a non-finite time stamp"):
        check_stamps([0.0, np.nan, 2.0], item="row")


# ------------------------------------------------------------------------------------------
# CSV tables
# ------------------------------------------------------------------------------------------
def test_velocity_table_with_renamed_columns_and_ms(tmp_path: Path, kitti04: Drive) -> None:
    t = jittered(kitti04.n_steps + 1, seed=7)
    dt = np.diff(t)
    table = pd.DataFrame({"time_ms": np.round(t * 1e3, 6), "speed": np.concatenate(([0.0], kitti04.v / dt)),
                          "yaw_rate": np.concatenate(([0.0], kitti04.w / dt))})
    table.to_csv(tmp_path / "odom.csv", index=False)
    truth = pd.DataFrame({"time_ms": np.round(t * 1e3, 6), "x": kitti04.x, "y": kitti04.y, "heading": kitti04.heading})
    truth.to_csv(tmp_path / "truth.csv", index=False)
    sd = read_csv_drive(data_conf(tmp_path / "odom.csv", truth_file=str(tmp_path / "truth.csv"), time_unit="ms",
                                  twist_rule="next", col_t="time_ms", col_v="speed", col_w="yaw_rate"))
    d = sd.drive
    np.testing.assert_allclose(d.v, kitti04.v, atol=1e-6)
    np.testing.assert_allclose(d.w, kitti04.w, atol=1e-6)
    np.testing.assert_allclose(d.xy, kitti04.xy, atol=1e-9)
    np.testing.assert_allclose(sd.t, t, atol=1e-9)
    assert d.meta["ground_truth"] and d.meta["layout"] == "velocities"


@pytest.mark.parametrize("with_heading", [True, False])
def test_pose_table(tmp_path: Path, kitti04: Drive, with_heading: bool) -> None:
    t = jittered(kitti04.n_steps + 1, seed=8)
    cols = {"t": t, "x": kitti04.x, "y": kitti04.y}
    if with_heading:
        cols["heading"] = kitti04.heading
    pd.DataFrame(cols).to_csv(tmp_path / "poses.csv", index=False)
    d = read_csv_drive(data_conf(tmp_path / "poses.csv")).drive
    assert not d.meta["ground_truth"] and d.meta["layout"] == "poses"
    np.testing.assert_allclose(d.v, kitti04.v, atol=1e-9)
    np.testing.assert_allclose(d.w, kitti04.w, atol=1e-9)
    np.testing.assert_allclose(d.xy, kitti04.xy, atol=1e-9)


def test_a_sparse_truth_table_is_interpolated_and_a_hole_in_it_is_not_scored(tmp_path: Path, kitti04: Drive) -> None:
    t = jittered(kitti04.n_steps + 1, seed=5)  # 10 Hz odometry
    dt = np.diff(t)
    pd.DataFrame({"t": t, "v": np.concatenate(([0.0], kitti04.v / dt)),
                  "w": np.concatenate(([0.0], kitti04.w / dt))}).to_csv(tmp_path / "odom.csv", index=False)
    tt = np.arange(t[0], t[-1], 1.0)  # truth at 1 Hz, with a 6 s hole from 10 s on
    tt = tt[(tt < 10.0) | (tt > 15.5)]
    truth = pd.DataFrame({"t": tt, **{k: np.interp(tt, t, getattr(kitti04, k)) for k in ("x", "y", "heading")}})
    truth.to_csv(tmp_path / "truth.csv", index=False)
    conf = data_conf(tmp_path / "odom.csv", truth_file=str(tmp_path / "truth.csv"), twist_rule="next")
    d = read_csv_drive(conf).drive  # max_gap_s = 1 s bounds the odometry; the truth's 1 s and 6 s are its own
    cov = d.meta["truth_coverage"]
    kept = t[cov["dropped_before"]:t.size - cov["dropped_after"]]
    after = np.searchsorted(tt, kept, side="left")  # the truth interval around each pose
    inside = (after > 0) & (tt[np.minimum(after, tt.size - 1)] - tt[np.maximum(after - 1, 0)] <= 2.5)
    expected = (np.isin(kept, tt)) | inside
    assert cov["limit_key"] == "data.truth_max_gap_s" and len(cov["poses"]) == 2
    assert cov["n_covered"] == int(expected.sum()) and 0.6 < cov["fraction"] < 0.9
    lo, hi = cov["times_s"][0][1], cov["times_s"][1][0]
    assert lo < 10.0 - t[0] and hi > 15.5 - t[0]  # the hole is left out, and only it
    np.testing.assert_allclose(d.xy[expected], np.column_stack((np.interp(kept, tt, truth.x),
                                                                np.interp(kept, tt, truth.y)))[expected], atol=1e-9)
    msg = _fails(tmp_path / "odom.csv", truth_file=str(tmp_path / "truth.csv"), twist_rule="next",
                 truth_max_gap_s=0.5)
    assert "data.truth_max_gap_s = 0.5 s" in msg


def test_ns_integer_stamps_are_kept_exactly(tmp_path: Path) -> None:
    ns = 1_700_000_000_123_456_789 + np.arange(5, dtype=np.int64) * 100_000_001
    pd.DataFrame({"t": ns, "x": np.arange(5.0), "y": np.zeros(5)}).to_csv(tmp_path / "p.csv", index=False)
    sd = read_csv_drive(data_conf(tmp_path / "p.csv", time_unit="ns"))
    np.testing.assert_array_equal(sd.extra["stamp_ns"], ns)


def _fails(path: Path, **kw: Any) -> str:
    with pytest.raises(DataFormatError) as info:
        read_csv_drive(data_conf(path, **kw))
    return str(info.value)


def test_bad_tables_say_what_and_where(tmp_path: Path) -> None:
    f = tmp_path / "a.csv"
    f.write_text("time,speed\n0,1\n1,1\n")
    msg = _fails(f)
    assert "no time column 't'" in msg and "['time', 'speed']" in msg
    msg = _fails(f, col_t="time")
    assert "needs columns 'v', 'w' (velocities) or 'x', 'y' (poses)" in msg and "['time', 'speed']" in msg
    f.write_text("t,v,w\n0,1,0\n0.1,fast,0\n0.2,1,0\n")
    assert "data row 2 (line 3), column 'v': 'fast' is not a finite number" in _fails(f)
    f.write_text("t,v,w\n0,1,0\n0.2,1,0\n0.1,1,0\n")
    assert "not monotonic: row 2 (t = 0.1 s) comes after row 1" in _fails(f)
    f.write_text("t,v,w\n0,1,0\n0.1,1,0\n5.1,1,0\n")
    assert "gap of 5 s between row 1 (t = 0.1 s) and row 2" in _fails(f)
    f.write_text("t,v,w\n")
    assert "no data rows" in _fails(f)
    f.write_text("t,v,w\n0,1,0\n1,1,0\n")
    (tmp_path / "truth.csv").write_text("t,x,y\n5,0,0\n6,1,0\n")
    assert "fewer than two rows" in _fails(f, truth_file=str(tmp_path / "truth.csv"))


def test_check_csv_names_key_and_value(tmp_path: Path) -> None:
    f = tmp_path / "a.csv"
    f.write_text("t,v,w\n0,1,0\n1,1,0\n")
    cases = [({"file": str(tmp_path / "nope.csv")}, "data.file="), ({"truth_file": "/no/truth.csv"}, "data.truth_file"),
             ({"col_v": "t"}, "every column needs its own name"), ({"col_x": " "}, "data.columns.x=' '"),
             ({"time_unit": "min"}, "data.time_unit='min'"), ({"twist_rule": "euler"}, "data.twist_rule='euler'"),
             ({"max_gap_s": 0.0}, "data.max_gap_s=0.0"), ({"truth_max_gap_s": -1}, "data.truth_max_gap_s=-1")]
    for kw, expected in cases:
        with pytest.raises(ConfigError, match=re.escape(expected)):
            check_csv(SimpleNamespace(data=data_conf(f, **kw), stages=["generate"]))
    check_csv(SimpleNamespace(data=data_conf(f), stages=["generate"]))


def test_pipeline_on_a_csv_table(tmp_path: Path, kitti04: Drive) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from pipeline.run import run

    t = 1000.0 + jittered(kitti04.n_steps + 1, seed=9)
    pd.DataFrame({"t": t, "x": kitti04.x, "y": kitti04.y}).to_csv(tmp_path / "poses.csv", index=False)
    run_dir = tmp_path / "run"
    res = run(cfg_of("data=csv", f"data.file={tmp_path / 'poses.csv'}", "model=multiscale", "logs=off",
                     "logs.ros2_odometry=true", "progress=false", "compute.n_jobs=1", "report.figures=false"), run_dir)
    metrics = res["score"]["metrics"]
    assert list(metrics.dataset) == ["csv"] and list(metrics.reference) == ["odometry dead reckoning"]
    table = pd.read_parquet(run_dir / "data" / "csv" / "drives" / "csv__poses.parquet")
    np.testing.assert_allclose(table.t, t - t[0], atol=1e-6)
    with (run_dir / "ros2" / "multi" / "csv__poses" / "csv__poses.mcap").open("rb") as fh:
        stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                  for _, ch, _, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
                  if ch.topic == "/mcan/odom"]
    np.testing.assert_allclose(stamps, t, atol=1e-6)
