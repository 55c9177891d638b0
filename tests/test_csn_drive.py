"""Drives of the City Scale Navigation simulator on the embedded Helsinki network."""

from __future__ import annotations

import csv
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from mcan.drive import Drive, integrate
from mcan.errors import ConfigError
from mcan.io.table import read_drive
from mcan.vehicle import BicycleParams
from pipeline.csn.__main__ import main as csn_main
from pipeline.csn.errors import RouteError
from pipeline.csn.generate import (
    SUMMARY_COLUMNS,
    count_turns,
    generate_drive,
    generate_drives,
    write_city_drives,
)
from pipeline.csn.network import StreetNetwork, load_street_network
from pipeline.csn.noise import OdometryNoise, apply_noise
from pipeline.csn.routes import plan_route, shortest_path

LENGTH = 10_000.0


@pytest.fixture(scope="module")
def helsinki(tmp_path_factory: pytest.TempPathFactory) -> StreetNetwork:
    return load_street_network("helsinki", cache_dir=tmp_path_factory.mktemp("csn-cache"))


@pytest.fixture(scope="module")
def drive10(helsinki: StreetNetwork) -> tuple[Drive, dict[str, np.ndarray]]:
    return generate_drive(helsinki, index=0, length_m=LENGTH, dt=1.0, seed=0)


def test_ten_km_drive(drive10):
    drive, _ = drive10
    assert drive.distance >= LENGTH
    assert drive.distance < LENGTH * 1.02 + 100
    assert drive.dt == 1.0
    assert drive.meta["city"] == "helsinki" and drive.meta["seed"] == 0
    assert drive.meta["legs"] >= 2  # chained legs: the map is far smaller than 10 km


def test_integration_reproduces_the_true_track(drive10):
    drive, _ = drive10
    x, y, heading = integrate(drive.v, drive.w, x0=drive.x[0], y0=drive.y[0],
                              heading0=drive.heading[0])
    err = float(np.hypot(x - drive.x, y - drive.y).max())
    print(f"max integration error {err:.2e} m over {drive.distance:.0f} m")
    assert err <= 1e-6
    np.testing.assert_allclose(heading, drive.heading, atol=1e-9)


def test_vehicle_stays_on_the_road_and_within_limits(drive10):
    drive, extra = drive10
    cte = float(extra["cross_track_m"].max())
    print(f"max cross-track error {cte:.3f} m")
    assert cte < 3.0
    excess = extra["speed_mps"] - extra["speed_limit_mps"]
    assert excess.max() < 0.5
    assert extra["speed_mps"].max() <= 20.0
    assert drive.v.max() / drive.dt <= 20.0 + 1e-9
    assert drive.v.min() >= 0.0
    # the physical yaw stays close to the chord heading
    assert np.abs(np.angle(np.exp(1j * (extra["yaw"] - drive.heading)))).max() < 0.5


def test_same_seed_same_drive_different_seed_different_drive(helsinki, drive10):
    drive, _ = drive10
    again, _ = generate_drive(helsinki, index=0, length_m=LENGTH, dt=1.0, seed=0)
    for key in ("v", "w", "x", "y", "heading"):
        np.testing.assert_array_equal(getattr(drive, key), getattr(again, key))
    other, _ = generate_drive(helsinki, index=0, length_m=LENGTH, dt=1.0, seed=1)
    assert other.n_steps != drive.n_steps or not np.array_equal(other.x, drive.x)
    # drive i does not depend on how many drives are generated with it
    two = generate_drives(helsinki, n=2, length_m=2000.0, seed=5)
    one, _ = generate_drive(helsinki, index=1, length_m=2000.0, seed=5)
    np.testing.assert_array_equal(two[1][0].x, one.x)
    assert not np.array_equal(two[0][0].x[:10], two[1][0].x[:10])


def test_short_step_and_noise(helsinki):
    noise = OdometryNoise(scale_v=0.02, bias_v=0.001, sigma_v=0.01, bias_w=1e-4, sigma_w=1e-3)
    (drive, extra), = generate_drives(helsinki, n=1, length_m=1500.0, dt=0.5, seed=3,
                                      noise=noise)
    (clean, _), = generate_drives(helsinki, n=1, length_m=1500.0, dt=0.5, seed=3)
    np.testing.assert_array_equal(drive.x, clean.x)  # truth unchanged
    np.testing.assert_array_equal(extra["v_true"], clean.v)
    np.testing.assert_array_equal(extra["w_true"], clean.w)
    assert not np.array_equal(drive.v, clean.v)
    assert drive.v.min() >= 0
    assert clean.v.max() <= 20.0 * 0.5 + 1e-9
    assert drive.meta["noise"]["sigma_v"] == 0.01


def test_apply_noise_is_seeded_and_validated():
    v, w = np.linspace(0, 10, 50), np.zeros(50)
    noise = OdometryNoise(sigma_v=0.5, sigma_w=0.01)
    a = apply_noise(v, w, noise, np.random.default_rng(0))
    b = apply_noise(v, w, noise, np.random.default_rng(0))
    np.testing.assert_array_equal(a[0], b[0])
    assert a[0].min() >= 0
    same = apply_noise(v, w, OdometryNoise(), np.random.default_rng(0))
    np.testing.assert_array_equal(same[0], v)
    scaled = apply_noise(v, w, OdometryNoise(scale_v=0.1), np.random.default_rng(0))
    np.testing.assert_allclose(scaled[0], 1.1 * v)
    with pytest.raises(ConfigError):
        OdometryNoise(sigma_v=-1.0)
    with pytest.raises(ConfigError):
        OdometryNoise(scale_w=float("inf"))


def test_count_turns():
    # four straight 100 m legs joined by three 90 degree turns
    v = np.full(40, 10.0)
    w = np.zeros(40)
    w[[10, 20, 30]] = np.pi / 2
    assert count_turns(Drive.from_velocities(v, w)) == 3
    assert count_turns(Drive.from_velocities(v, np.full(40, 0.001))) == 0


def test_write_city_drives(helsinki, tmp_path: Path):
    out = tmp_path / "run"
    noise = OdometryNoise(sigma_v=0.05)
    rows = write_city_drives(helsinki, out, n=2, length_m=3000.0, dt=1.0, seed=7,
                             vehicle=BicycleParams(), noise=noise)
    assert (out / "map.png").stat().st_size > 10_000
    with (out / "summary.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert list(table[0]) == list(SUMMARY_COLUMNS)
    assert [r["file"] for r in table] == ["drives/000.parquet", "drives/001.parquet"]
    for row, summary in zip(table, rows, strict=True):
        drive = read_drive(out / row["file"])
        assert drive.dt == 1.0
        assert drive.meta["city"] == "helsinki" and drive.meta["seed"] == 7
        assert float(row["length_m"]) >= 3000.0
        assert float(row["duration_s"]) == drive.n_steps
        assert 0 < float(row["mean_speed_mps"]) <= float(row["max_speed_mps"]) <= 20.0
        assert int(row["turns"]) >= 1
        assert float(row["max_cross_track_m"]) < 3.0
        assert summary["drive"] == drive.name
    import pyarrow.parquet as pq

    t = pq.read_table(out / "drives" / "000.parquet").to_pandas()
    assert {"t", "v", "w", "x", "y", "heading", "yaw", "v_true", "w_true"} <= set(t.columns)
    assert t["v"].iloc[0] == 0.0 and t["t"].iloc[0] == 0.0
    assert not list(out.rglob("*.tmp"))


def test_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = tmp_path / "cli"
    code = csn_main(["--city", "helsinki", "--n", "2", "--length-km", "1", "--seed", "0",
                     "--out", str(out), "--no-plot"])
    assert code == 0
    assert "wrote 2 drive(s)" in capsys.readouterr().out
    assert sorted(p.name for p in (out / "drives").iterdir()) == ["000.parquet", "001.parquet"]
    assert not (out / "map.png").exists()


def _tiny(edges: list[tuple[int, int]], nodes: int = 3) -> StreetNetwork:
    g = nx.MultiDiGraph(crs="EPSG:32635")
    for n in range(nodes):
        g.add_node(n, x=100.0 * n, y=0.0)
    for u, v in edges:
        g.add_edge(u, v, length=100.0, travel_time=10.0, speed_kph=36.0)
    return StreetNetwork(graph=g, name="tiny", crs="EPSG:32635")


def test_no_path_is_a_clear_error():
    net = _tiny([(0, 1), (1, 0)])  # node 2 cannot be reached
    with pytest.raises(RouteError, match="no drivable path from node 0 to node 2"):
        shortest_path(net.graph, 0, 2)
    with pytest.raises(RouteError, match="not in the street network"):
        shortest_path(net.graph, 0, 99)
    with pytest.raises(RouteError, match="fewer than two nodes"):
        plan_route(_tiny([], nodes=1), 100.0, np.random.default_rng(0))


def test_errors_leave_earlier_outputs_intact(helsinki, tmp_path: Path):
    out = tmp_path / "run"
    write_city_drives(helsinki, out, n=1, length_m=500.0, seed=0, plot=False)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(ConfigError, match="number of drives"):
        write_city_drives(helsinki, out, n=0, length_m=500.0)
    with pytest.raises(RouteError, match="tiny"):
        write_city_drives(_tiny([], nodes=1), out, n=1, length_m=500.0)
    with pytest.raises(ConfigError, match="dt"):
        write_city_drives(helsinki, out, n=1, length_m=500.0, dt=-1.0)
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
