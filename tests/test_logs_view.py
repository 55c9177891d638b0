"""North up, east right in the Rerun views: from the recording read back, and (slow) from a
rendering by Rerun's web viewer in headless Chromium; and (slow) the labels and series legible
in both of the viewer's themes, measured on its pictures."""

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
from test_logs_rerun import sheets_shown, static_value, table

from pipeline.logs.rerun_sink import COLORS, THEME_BACKGROUNDS, contrast_ratio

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
    steps = table(store, "/activity/scale1/view/bump/0").column("step").to_pylist()
    shown = dict(zip(steps, sheets_shown(store, 1, steps, 64, np.float32), strict=True))

    def centre(step: int) -> np.ndarray:
        r, c = np.unravel_index(np.argmax(shown[step]), shown[step].shape)
        return np.array([c + 0.5, r + 0.5])  # (x, y) in the sheet, before the view's flip

    a, b, c, d = (_drawn(reader, "/activity/scale1/view", centre(s)[None])[0] for s in (0, 20, 60, 80))
    assert b[1] - a[1] == pytest.approx(-20, abs=2) and abs(b[0] - a[0]) < 2  # north: up the screen
    assert d[0] - c[0] == pytest.approx(20, abs=2) and abs(d[1] - c[1]) < 2  # east: to the right


@pytest.mark.slow
def test_rendered_trajectory_runs_north_up(tmp_path: Path) -> None:
    """Rerun's web viewer in headless Chromium draws the north leg going up and the east leg
    going right (the pixels of the two paths in the trajectory view)."""
    from PIL import Image

    from pipeline.logs.screenshots import screenshot

    _needs_chromium()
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


def _needs_chromium() -> None:
    from pipeline.logs.screenshots import BROWSERS

    if not any(shutil.which(b) for b in BROWSERS):
        pytest.skip("no Chromium: install it with `apt-get install -y chromium` to render the recording")


def label_boxes(img: np.ndarray, fill: list[int], region: tuple[int, int, int, int],
                ) -> list[tuple[tuple[int, int, int, int], np.ndarray]]:
    """The boxes Rerun draws labels on inside ``region`` (rows ``y0:y1``, columns ``x0:x1``) of
    a picture: regions of the colour ``fill`` the size of a line of text, each with its text's
    colour as drawn: of its grey pixels (the labels are grey: the edges of the glyphs blend grey
    into grey; a drawing under the box is not), the one of highest contrast against ``fill``."""
    from scipy import ndimage

    y0, y1, x0, x1 = region
    sub = img[y0:y1, x0:x1]
    mask = np.abs(sub - np.array(fill)).max(axis=2) <= 1
    labels, _ = ndimage.label(ndimage.binary_closing(mask, iterations=2))  # the box, its text's holes closed
    out = []
    for box in ndimage.find_objects(labels):
        h, w = box[0].stop - box[0].start, box[1].stop - box[1].start
        if 12 <= h <= 30 and 14 <= w <= 200 and 0.4 <= mask[box].mean() <= 0.97:  # a box with text in it
            px = sub[box].reshape(-1, 3)
            grey = px[(np.ptp(px, axis=1) <= 3) & (np.abs(px - np.array(fill)).max(axis=1) > 1)]
            text = max(grey, key=lambda c: contrast_ratio(c, fill))
            out.append(((box[0].start + y0, box[1].start + x0, h, w), text))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("theme", ["dark", "light"])
def test_rendered_labels_and_series_are_legible(tmp_path: Path, theme: str) -> None:
    """In Rerun's web viewer, in its dark and its light theme, every label of the spatial views
    (start, grid values, compass, colour scales) is drawn in the label colour on a box whose
    colour, measured on the picture, gives it a WCAG contrast ratio >= 3; the views' background
    is the theme's (its label boxes found by their colour); and each plotted series is drawn in
    a colour with contrast >= 3 against it."""
    from PIL import Image

    from pipeline.logs.screenshots import screenshot

    _needs_chromium()
    png = screenshot(_record(tmp_path, level="full"), tmp_path / f"{theme}.png", theme=theme)
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    h, w = img.shape[:2]
    bg = THEME_BACKGROUNDS[theme]
    colours, counts = np.unique(img[60 : int(0.4 * h), int(0.55 * w) :].reshape(-1, 3), axis=0, return_counts=True)
    panel = colours[np.argmax(counts)]  # the trajectory view's background, measured
    assert np.abs(panel - bg["panel"]).max() <= 2, (theme, panel)

    label = COLORS["label"]
    regions = [(60, int(0.86 * h), 0, w // 2), (60, int(0.44 * h), w // 2, w)]  # sheets and ring; trajectory
    boxes = [b for r in regions for b in label_boxes(img, bg["label"], r)]
    assert len(boxes) >= 12, boxes  # grid values, start, compass, colour scales
    for box, text in boxes:
        assert np.abs(text - label).max() <= 10, (theme, box, text)  # drawn in the label colour ...
        assert contrast_ratio(text, bg["label"]) >= 3.0, (theme, box, text)  # ... legible on its box

    plots = img[int(0.47 * h) : int(0.8 * h), w // 2 :]  # the time-series views
    for name in ("error", "estimate", "truth", "heading_error", "v", "w"):
        drawn = int((np.abs(plots - np.array(COLORS[name])).max(axis=2) <= 12).sum())
        assert drawn >= 30, (theme, name, drawn)  # the series is drawn in its colour ...
        assert contrast_ratio(COLORS[name], panel) >= 3.0, (theme, name)  # ... legible on the panel
