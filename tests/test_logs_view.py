"""North up, east right in the Rerun views: from the recording read back, and (slow) from a
rendering by Rerun's web viewer in headless Chromium."""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs import LogSettings, track_with_logs

pytest.importorskip("rerun")
from rerun.chunk import RrdReader
from test_logs_rerun import static_value, table

from pipeline.logs.rerun_sink import COLORS

LEG = 60  # steps per leg, 1 m per step


def _north_then_east() -> Drive:
    w = np.zeros(2 * LEG)
    w[LEG] = -math.pi / 2  # turn right: from north to east
    return Drive.from_velocities(np.ones(2 * LEG), w, x0=500_000.0, y0=6_700_000.0, heading0=math.pi / 2, dt=0.1,
                                 name="north-east")


def _record(out: Path, level: str = "full") -> Path:
    d = _north_then_east()
    tr = Tracker(TrackerConfig.multiscale(size=64), x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    track_with_logs(tr, d, out, LogSettings(level=level, snapshot_every=10, mcap=False), run_meta={"model": "multi"})
    return out / "run.rrd"


def _drawn(reader: Any, parent: str, xy: np.ndarray) -> np.ndarray:
    """Screen coordinates (x right, y down) of points logged under ``parent``'s transform."""
    scale = np.array(static_value(reader, parent, "Transform3D:scale")[0][:2])
    try:
        shift = np.array(static_value(reader, parent, "Transform3D:translation")[0][:2])
    except AssertionError:  # no translation logged
        shift = np.zeros(2)
    return xy * scale + shift  # Rerun's 2-D views draw +y downwards: drawn y is the screen's y


def test_trajectory_and_sheets_are_north_up_east_right(tmp_path: Path) -> None:
    rrd = _record(tmp_path)
    reader = RrdReader(str(rrd))
    store = reader.stream().collect()
    pos = np.array(table(store, "/world/view/position").column("/world/view/position:Points2D:positions")
                   .to_pylist())[:, 1]  # the estimate
    screen = _drawn(reader, "/world/view", pos)
    north, east = screen[LEG] - screen[0], screen[-1] - screen[LEG]
    assert north[1] < 0 and abs(north[0]) < 0.1 * abs(north[1])  # first leg: straight up the screen
    assert east[0] > 0 and abs(east[1]) < 0.1 * east[0]  # second leg: to the right
    assert abs(north[1]) == pytest.approx(east[0], rel=0.1)  # one scale on both axes (the legs are as long)

    # at 1 m/step sheet 1 (1 m/neuron) moves: its bump goes up 20 neurons, then right 20
    t = table(store, "/activity/scale1/view/bump")
    steps = t.column("step").to_pylist()

    def centre(row: int) -> np.ndarray:
        buf = t.column("/activity/scale1/view/bump:DepthImage:buffer")[row].as_py()[0]
        fmt = t.column("/activity/scale1/view/bump:DepthImage:format")[row].as_py()[0]
        tx, ty, _ = t.column("/activity/scale1/view/bump:Transform3D:translation")[row].as_py()[0]
        a = np.frombuffer(bytes(buf), np.float32).reshape(fmt["height"], fmt["width"])
        r, c = np.unravel_index(np.argmax(a), a.shape)
        return np.array([tx + c + 0.5, ty + r + 0.5])  # (x, y) in the sheet, before the view's flip

    a, b, c, d = (_drawn(reader, "/activity/scale1/view", centre(steps.index(s))[None])[0] for s in (0, 20, 60, 80))
    assert b[1] - a[1] == pytest.approx(-20, abs=2) and abs(b[0] - a[0]) < 2  # north: up the screen
    assert d[0] - c[0] == pytest.approx(20, abs=2) and abs(d[1] - c[1]) < 2  # east: to the right


@pytest.mark.slow
def test_rendered_trajectory_runs_north_up(tmp_path: Path) -> None:
    """Rerun's web viewer in headless Chromium draws the north leg going up and the east leg
    going right (the pixels of the two paths in the trajectory view)."""
    from PIL import Image

    from pipeline.logs.screenshots import BROWSERS, screenshot

    if not any(shutil.which(b) for b in BROWSERS):
        pytest.skip("no Chromium: install it with `apt-get install -y chromium` to render the recording")
    png = screenshot(_record(tmp_path, level="light"), tmp_path / "shot.png")
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    top = img[40 : int(0.44 * img.shape[0])]  # the trajectory view (below the viewer's top bar)
    mask = np.abs(top - np.array(COLORS["truth"])).sum(axis=2) < 40  # the truth path's blue
    ys, xs = np.nonzero(mask)
    assert xs.size > 200, "no trajectory drawn"
    width, height = xs.max() - xs.min(), ys.max() - ys.min()
    assert width > 0.5 * height and height > 0.5 * width  # both legs are drawn
    start = np.argmax(ys)  # the lowest pixel: the start of the north leg
    end = np.argmax(xs)  # the rightmost pixel: the end of the east leg
    assert xs[start] - xs.min() < 0.1 * width  # the north leg runs up the left side ...
    assert ys[end] - ys.min() < 0.1 * height  # ... and the east leg along the top, to the right
