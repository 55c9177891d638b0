"""The tracker's operating envelope: what it accepts it tracks, the rest it refuses by name;
a network that cannot track is refused when the tracker is built."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mcan.drive import integrate, wrap_angle
from mcan.errors import ConfigError, MCANError
from mcan.params import NetworkParams
from mcan.tracker import DEFAULT_RING, DEFAULT_SHEET, InputRangeError, Tracker, TrackerConfig


@pytest.fixture(scope="module")
def multi() -> Tracker:
    return Tracker(TrackerConfig.multiscale())


def test_speed_beyond_the_range_is_refused_naming_step_value_and_range(multi: Tracker) -> None:
    v = np.full(100, 10.0)
    v[37] = 100.0
    msg = (r"straight: step 37: v = 100 m/step is outside the tracker's speed range \[-20, 20\] m/step "
           r"\(max_speed = 20\)")
    with pytest.raises(InputRangeError, match=msg) as info:
        multi.check_input(v, np.zeros(100), what="straight")
    assert isinstance(info.value, MCANError)
    multi.reset()
    with pytest.raises(InputRangeError, match="step 37: v = 100"):
        multi.run(v, np.zeros(100))
    assert multi.steps_done == 0  # refused before any step ran


def test_turn_beyond_the_range_is_refused(multi: Tracker) -> None:
    w = np.zeros(10)
    w[4] = -3.5
    with pytest.raises(InputRangeError, match=r"step 4: w = -3\.5 rad/step is outside the tracker's turn range "
                                              r"\[-3\.14159, 3\.14159\] rad/step"):
        multi.check_input(np.ones(10), w)
    tr = Tracker(TrackerConfig.multiscale(max_turn=0.5))
    assert tr.turn_limit == 0.5
    with pytest.raises(InputRangeError, match=r"step 4: w = 0\.6 .*\[-0\.5, 0\.5\] rad/step \(max_turn = 0\.5\)"):
        tr.check_input(np.ones(10), np.where(np.arange(10) == 4, 0.6, 0.0))


def test_streaming_step_names_its_index(multi: Tracker) -> None:
    multi.reset()
    for _ in range(3):
        multi.step(5.0, 0.01)
    with pytest.raises(InputRangeError, match="tracker step: step 3: v = 25"):
        multi.step(25.0, 0.0)
    assert multi.steps_done == 3


def test_check_input_is_pure(multi: Tracker) -> None:
    multi.reset(x0=1.0, y0=2.0, heading0=0.3)
    before = (multi.pose, multi.steps_done, multi.sheet_activity, multi.ring_activity)
    v, w = multi.check_input([1.0, 19.5], [0.1, -3.0])
    assert v.dtype == np.float64 and w.tolist() == [0.1, -3.0]
    assert (multi.pose, multi.steps_done) == before[:2]
    assert np.array_equal(multi.sheet_activity, before[2]) and np.array_equal(multi.ring_activity, before[3])


@pytest.mark.parametrize("max_speed", [20.0, 100.0])
def test_every_accepted_speed_is_tracked_to_normal_accuracy(max_speed: float) -> None:
    """100 steps straight at the largest accepted speed land within 0.1 % (v = 100 used to give
    5,271 m of 10,000), and random drives over the whole range stay within 1 % of the distance."""
    tr = Tracker(TrackerConfig.multiscale(max_speed=max_speed))
    assert tr.speed_limit == max_speed
    res = tr.run(np.full(100, max_speed), np.zeros(100))
    assert res.x[-1] == pytest.approx(100 * max_speed, rel=1e-3)
    assert abs(res.y[-1]) < 1e-3 * 100 * max_speed
    rng = np.random.default_rng(3)
    v, w = rng.uniform(0.0, max_speed, 300), rng.normal(0.0, 0.05, 300)
    x, y, _ = integrate(v, w)
    tr.reset()
    res = tr.run(v, w)
    assert np.hypot(res.x - x, res.y - y).max() < 1e-2 * v.sum()


@pytest.mark.parametrize("w", [0.5, 2.924, 3.0, -3.0, math.pi, -math.pi])
def test_every_accepted_turn_is_followed(multi: Tracker, w: float) -> None:
    """A single jump of up to a half turn lands within 0.2 degrees (v = 0: a pose-derived spike)."""
    multi.reset(heading0=0.2)
    res = multi.run([0.0, 1.0], [w, 0.0])
    assert abs(float(wrap_angle(res.heading[-1] - 0.2 - w))) < 3.5e-3


def test_a_network_that_follows_less_narrows_the_envelope_by_name() -> None:
    """A 16 x 16 sheet cannot follow 20 neurons per step: the range is what it follows, and says so."""
    tr = Tracker(TrackerConfig(scales=(1.0,), size=16))
    assert 1.0 < tr.speed_limit < 20.0
    with pytest.raises(InputRangeError, match=r"speed range \[-[\d.]+, [\d.]+\] m/step \(the sheets follow at most "
                                              r"[\d.]+ m/step; max_speed = 20\)"):
        tr.check_input([tr.speed_limit * 1.01], [0.0])
    res = tr.run(np.full(50, tr.speed_limit), np.zeros(50))
    assert res.x[-1] == pytest.approx(50 * tr.speed_limit, rel=5e-3)


def test_max_turn_beyond_a_half_turn_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="max_turn must be at most pi"):
        TrackerConfig(max_turn=4.0)


@pytest.mark.parametrize(
    ("sheet", "ring", "match"),
    [
        ({"gamma": 0.0}, {}, r"^sheet network \(.*gamma=0,.*\): the bump does not move"),
        ({}, {"gamma": 0.0}, r"^ring network \(.*gamma=0,.*\): the bump does not move"),
        ({}, {"gamma": 0.01, "phi": 0.005}, r"^ring network \(.*gamma=0\.01,.*\): the bump barely moves.* gain 0\.0"),
        ({"phi": 0.2}, {}, r"^sheet network \(.*phi=0\.2,.*\): the initial bump collapses while settling"),
        ({}, {"phi": 0.3}, r"^ring network \(.*phi=0\.3,.*\): the initial bump collapses while settling"),
        ({"phi": 0.0}, {}, r"^sheet network \(.*phi=0,.*\): no bump: .* covers the whole network"),
        ({}, {"gamma": 0.3, "excitation_radius": 1},  # (compensated: the inverse gain runs out before pi)
         r"^ring network \(.*gamma=0\.3,.*\): it follows turns of at most 2\.\d+ rad/step, less than max_turn"),
        ({}, {"activation_radius": 39, "excitation_radius": 1, "gamma": 54.06, "phi": 2.531e-5},
         r"^ring network \(activation_radius=39, .*\): the bump does not come to rest \(it oscillates or drifts\)"),
    ],
)
def test_a_network_that_cannot_track_is_refused_when_built(sheet: dict[str, float], ring: dict[str, float],
                                                            match: str) -> None:
    cfg = TrackerConfig.multiscale(sheet=NetworkParams(**{**DEFAULT_SHEET.to_dict(), **sheet}),
                                   ring=NetworkParams(**{**DEFAULT_RING.to_dict(), **ring}))
    with pytest.raises(ConfigError, match=match):
        Tracker(cfg)
    if "follows turns" in match:
        return
    with pytest.raises(ConfigError, match=match):  # without gain compensation too
        Tracker(TrackerConfig.multiscale(sheet=cfg.sheet, ring=cfg.ring, compensate_gain=False))


def test_uncompensated_tracker_has_the_same_envelope_rule() -> None:
    tr = Tracker(TrackerConfig.multiscale(compensate_gain=False))
    assert (tr.speed_limit, tr.turn_limit) == (20.0, math.pi)
    with pytest.raises(InputRangeError, match="step 0: v = 21"):
        tr.run([21.0], [0.0])


def test_pipeline_refuses_a_drive_beyond_the_range_before_tracking(tmp_path: Path) -> None:
    """The track stage checks every drive's maximum first: nothing is tracked, the message names
    the drive, the step, the value and the range."""
    from hydra import compose, initialize_config_dir

    from pipeline.config.schema import register
    from pipeline.run import CONF_DIR, run

    register()
    over = ["data.n_drives=1", "data.length_km=0.6", "data.plot_map=false", "logs=off", "progress=false",
            "model.trackers.single.size=48", "model.trackers.multi.size=32", "model.max_speed=5"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=over)
    with pytest.raises(InputRangeError, match=r"drive helsinki/0 \(.*\), \w+ tracker: step \d+: v = [\d.]+ m/step is "
                                              r"outside the tracker's speed range \[-5, 5\] m/step"):
        run(cfg, tmp_path / "run")
    assert not list((tmp_path / "run").rglob("estimates/*/*/*.parquet"))


@pytest.mark.parametrize("kind", ["single", "multi"])
def test_both_trackers_track_every_speed_up_to_what_the_sheet_represents(kind: str, tmp_path: Path) -> None:
    """Up to the largest speed the largest sheet represents (its command stays below half the sheet:
    a little under 99 m/step single-scale, 784 m/step multiscale), a straight drive ends within 1 % of
    its length and no step decodes backwards; faster is refused by name, in the library and, past
    the sheet's geometric limit, before the pipeline does any work."""
    make = TrackerConfig.single_scale if kind == "single" else TrackerConfig.multiscale
    geometric = make().representable_speed
    assert geometric == (99.0 if kind == "single" else 784.0)
    top = Tracker(make(max_speed=geometric))
    limit = top.speed_limit
    assert 0.9 * geometric < limit <= geometric
    for vmax in (0.25 * limit, 0.5 * limit, limit):
        tr = Tracker(make(max_speed=vmax))
        assert tr.speed_limit == pytest.approx(vmax, rel=0.01)  # (the gain table is measured up to max_speed)
        vmax = tr.speed_limit
        res = tr.run(np.full(100, vmax), np.zeros(100))
        assert np.all(np.diff(res.x) > 0), vmax  # every step decoded forwards
        assert res.x[-1] == pytest.approx(100 * vmax, rel=0.01) and abs(res.y[-1]) < 0.01 * 100 * vmax, vmax
    with pytest.raises(InputRangeError, match=rf"outside .*\[-{limit:.6g}, {limit:.6g}\] m/step \(the largest sheet, "
                                              r".* represents at most"):
        top.run(np.full(10, limit + 0.5), np.zeros(10))
    from test_pipeline import TINY, cfg_of

    from pipeline.run import run

    model = "singlescale" if kind == "single" else "multiscale"
    tiny = [o for o in TINY if not o.startswith("model.trackers")]
    with pytest.raises(ConfigError, match=rf"model\.max_speed={geometric + 1}: model\.trackers\.{kind} .* "
                                          rf"represents at most {geometric:g} m/step"):
        run(cfg_of(*tiny, f"model={model}", f"model.max_speed={geometric + 1}"), tmp_path / "run")
    assert not (tmp_path / "run").exists()
