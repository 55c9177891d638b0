"""Render recordings in Rerun's web viewer with headless Chromium and save PNGs (``make screenshots``).

``python -m pipeline.logs.screenshots [--rrd FILE ...] [--out DIR] [--docs]``

Without ``--rrd`` a demo recording is made first: the first 600 steps of KITTI 00 when
``../shared/data`` is there, else a simulated drive, tracked by the multiscale tracker at the
``full`` level. Each recording is served by ``rerun FILE --web-viewer`` on 127.0.0.1, opened in
Chromium through playwright, and saved once the viewer has drawn it, in both of the viewer's
themes (it follows the browser's ``prefers-color-scheme``, set through playwright's
``color_scheme``): ``<out>/<name>.png`` (dark) and ``<out>/<name>_light.png`` (light).
``--docs`` also copies the demo's pictures to ``docs/rerun_layout.png`` and
``docs/rerun_layout_light.png``.

Needs Debian's ``chromium`` (or ``chromium-headless-shell``); nothing is installed here. The
viewer's CLI keeps settings under ``$HOME``; a throwaway home is used.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal
from urllib.parse import quote

import numpy as np

from pipeline.errors import StageError

ROOT = Path(__file__).resolve().parents[2]
KITTI00 = ROOT.parent / "shared" / "data" / "kitti" / "poses" / "00.txt"
BROWSERS = ("chromium", "chromium-headless-shell", "chromium-browser", "google-chrome")
Theme = Literal["dark", "light"]
#: The viewer's themes (it follows the browser's colour scheme).
THEMES: tuple[Theme, ...] = ("dark", "light")
INSTALL_HINT = "install it with `sudo apt-get install -y chromium` (Debian/Ubuntu), then run `make screenshots` again"


def theme_png(stem: Path, theme: str) -> Path:
    """The picture of ``stem`` in ``theme``: ``<stem>.png`` (dark) or ``<stem>_light.png``."""
    return stem.with_name(stem.name + ("" if theme == "dark" else f"_{theme}") + ".png")


def find_browser() -> str:
    """Path of a Chromium executable, or a :class:`StageError` saying how to install one."""
    for name in BROWSERS:
        found = shutil.which(name)
        if found:
            return found
    raise StageError(f"screenshots: no Chromium found (tried {', '.join(BROWSERS)}); {INSTALL_HINT}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, proc: subprocess.Popen[bytes], timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise StageError(f"screenshots: the rerun web viewer exited with code {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise StageError(f"screenshots: the rerun web viewer did not open port {port} within {timeout:.0f} s")


@contextlib.contextmanager
def web_viewer(rrd: Path, home: Path) -> Iterator[str]:
    """Serve ``rrd`` with Rerun's web viewer on 127.0.0.1; yields the URL to open."""
    from pipeline.logs.repair import rerun_cli

    grpc, web = _free_port(), _free_port()
    cmd = [rerun_cli(), str(rrd), "--web-viewer", "--bind", "127.0.0.1", "--port", str(grpc),
           "--web-viewer-port", str(web)]
    env = {**os.environ, "HOME": str(home), "BROWSER": "true"}  # BROWSER=true: do not open a desktop browser
    # its own process group: the `rerun` entry point runs the viewer as a child process, and
    # both must stop with the screenshot
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        _wait_port(web, proc, 30.0)
        _wait_port(grpc, proc, 30.0)
        source = quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        yield f"http://127.0.0.1:{web}/?url={source}&renderer=webgl"
    finally:
        _stop_group(proc)


def _stop_group(proc: subprocess.Popen[bytes]) -> None:
    """Stop the process group led by ``proc`` (started with ``start_new_session``)."""
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 10.0)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=wait)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)  # a child left behind by the entry point
            return
        except subprocess.TimeoutExpired:
            continue


def screenshot(rrd: Path, png: Path, *, size: tuple[int, int] = (1600, 1000), settle_s: float = 5.0,
               browser: str | None = None, theme: Theme = "dark") -> Path:
    """Render ``rrd`` in the web viewer in ``theme`` (``dark`` or ``light``: the viewer follows
    the browser's ``prefers-color-scheme``) and save ``png``."""
    if theme not in THEMES:
        raise StageError(f"screenshots: theme {theme!r} is not one of {', '.join(THEMES)}")
    from playwright.sync_api import sync_playwright

    exe = browser or find_browser()
    png.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="mcan-shot-") as home, web_viewer(rrd, Path(home)) as url, \
            sync_playwright() as p:
        chrome = p.chromium.launch(executable_path=exe, headless=True,
                                   args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                         "--ignore-gpu-blocklist", "--no-sandbox"])
        try:
            page = chrome.new_page(viewport={"width": size[0], "height": size[1]}, color_scheme=theme)
            page.goto(url, wait_until="load", timeout=60_000)
            page.wait_for_selector("canvas", timeout=60_000)
            _wait_loaded(page, settle_s)
            page.screenshot(path=str(png), timeout=120_000)
        finally:
            chrome.close()
    return png


def _wait_loaded(page: Any, settle_s: float, limit_s: float = 300.0, same: int = 4) -> None:
    """Wait until the viewer has taken in the whole recording: the page (the viewer follows
    the newest data) looks the same in ``same`` pictures taken 2.5 s apart (a busy machine can
    stall the viewer for a few seconds while it loads); then ``settle_s``."""
    page.wait_for_timeout(3000)
    end = time.monotonic() + limit_s
    shots: list[bytes] = []
    while time.monotonic() < end:
        shots = [*shots[-(same - 1):], page.screenshot(timeout=120_000)]  # a loaded machine draws slowly
        if len(shots) == same and len(set(shots)) == 1:
            break
        page.wait_for_timeout(2500)
    page.wait_for_timeout(int(settle_s * 1000))


def demo_recording(out_dir: Path, *, level: str = "full", steps: int = 600) -> Path:
    """Track a drive with logs and return its ``run.rrd`` (KITTI 00's start, else a simulated drive)."""
    from mcan.drive import Drive
    from mcan.io import load_kitti_drive
    from mcan.tracker import Tracker, TrackerConfig
    from pipeline.logs import LogSettings, track_with_logs

    if KITTI00.is_file():
        drive = load_kitti_drive(KITTI00).head(steps)
    else:
        rng = np.random.default_rng(0)
        w = np.where(np.arange(steps) % 300 == 150, np.pi / 2, 0.0) + rng.normal(0, 0.01, steps)
        drive = Drive.from_velocities(np.abs(rng.normal(1.2, 0.4, steps)), w, dt=0.1, name="simulated/0")
    tracker = Tracker(TrackerConfig.multiscale(), x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    track_with_logs(tracker, drive, out_dir, LogSettings(level=level, mcap=False), run_meta={"model": "multi"})
    return out_dir / "run.rrd"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.logs.screenshots", description=__doc__.splitlines()[0])
    ap.add_argument("--rrd", type=Path, action="append", default=[], help="recording(s) to render")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "screenshots", help="folder of the PNGs")
    ap.add_argument("--docs", action="store_true",
                    help="also write docs/rerun_layout.png and docs/rerun_layout_light.png (demo recording)")
    ap.add_argument("--settle", type=float, default=5.0, help="seconds the viewer gets to draw once loaded")
    args = ap.parse_args(argv)
    try:
        browser = find_browser()
        todo = [(p, args.out / f"{p.parent.name}_{p.stem}") for p in args.rrd]
        if not todo:
            demo = demo_recording(args.out / "demo")
            todo = [(demo, args.out / "rerun_layout")]
        for rrd, _ in todo:
            if not rrd.is_file():
                raise StageError(f"screenshots: {rrd} does not exist")
        for rrd, stem in todo:
            for theme in THEMES:
                png = screenshot(rrd, theme_png(stem, theme), settle_s=args.settle, browser=browser, theme=theme)
                print(f"wrote {png} (from {rrd}, {theme} theme)")
        if args.docs and not args.rrd:
            for theme in THEMES:
                docs = theme_png(ROOT / "docs" / "rerun_layout", theme)
                shutil.copyfile(theme_png(todo[0][1], theme), docs)
                print(f"wrote {docs}")
    except StageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
