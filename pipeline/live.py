"""``python -m pipeline.live``: replay a drive or a recorded bag at real time (or ``--speed`` times
faster) through the streaming tracker, served to Foxglove over its WebSocket protocol.

::

    python -m pipeline.live outputs/runs/<run>/data/kitti/drives/kitti__00.parquet --speed 4
    python -m pipeline.live path/to/bag data.odom_topic=/odom data.truth_topic=/amcl_pose
    python -m pipeline.live odom.csv data.truth_file=truth.csv --model single --loop

Then open Foxglove, "Open connection", ``ws://127.0.0.1:8765`` (``--port``). The source is a drive
file written by the pipeline (``.parquet``), a CSV odometry table (``.csv``: read as ``data=csv``)
or anything else as a ROS bag (read as ``data=rosbag``, ``data.bag=<source>``); the optional
``key=value`` arguments are the pipeline's own overrides (``data.*`` of those sources,
``model=...``, ``network=...``), checked as a run checks them, so a bad value is one line and exit
code 2. ``--model`` picks one of ``model.trackers`` (default ``multi`` when there, else the only
one). Each odometry step is fed to :meth:`mcan.tracker.Tracker.step` when its time has come; ``--wait``
holds the replay until a client subscribes, ``--loop`` starts again at the end (else the server
stays up with the last pose until Ctrl-C, which ends it with exit code 130).

Topics (``map`` = the local frame of the run logs: metres east and north of the start pose; the
same schemas as ``run.mcap``, :mod:`pipeline.logs.mcap_sink`):

======================  =========================  ==============================================
``/tf``                 ``foxglove.FrameTransforms``  ``map -> base_link`` (estimate), ``map -> truth``
``/pose/estimate``      ``foxglove.PoseInFrame``      the estimate, every step
``/pose/truth``         ``foxglove.PoseInFrame``      the ground truth, every step
``/path/estimate``      ``foxglove.PosesInFrame``     the estimated path so far (at most 5 times a second)
``/path/truth``         ``foxglove.PosesInFrame``     the whole ground-truth path (once a second)
``/location/estimate``  ``foxglove.LocationFix``      latitude/longitude, every step (drives with a CRS)
``/location/truth``     ``foxglove.LocationFix``      same for the ground truth
``/metrics``            JSON ``mcan.Metrics``         step, error, headings, moving sheet, v, w
======================  =========================  ==============================================

Message times are the data's (``time origin + step * dt``, as in ``run.mcap``); a loop goes on
from the end of the previous one, so times only grow.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from mcap.well_known import MessageEncoding, SchemaEncoding

from mcan.drive import Drive, wrap_angle
from mcan.errors import ConfigError, MCANError
from pipeline.config.schema import Config
from pipeline.errors import StageError, Terminated, install_stop_handlers
from pipeline.logs import pb
from pipeline.logs.mcap_sink import JSON_SCHEMAS, protobuf_schema
from pipeline.logs.records import TIME_KEYS, heading_deg, lonlat_transformer

__all__ = ["DEFAULT_PORT", "LiveServer", "load_source", "main", "replay"]

#: Foxglove's default WebSocket port.
DEFAULT_PORT = 8765
PATH_EVERY_S = 0.2  # the estimated path, at most this often (wall time)
TRUTH_EVERY_S = 1.0  # the whole truth path again (a client that connects late gets it too)
MAX_PATH_POSES = 2000  # the paths are thinned to about this many poses
BACKLOG = 16384  # messages queued per client before the oldest are dropped


# ------------------------------------------------------------------------------------------
# the source: a drive file, a CSV table or a bag, with the pipeline's own config and checks
# ------------------------------------------------------------------------------------------
def _source_overrides(source: str) -> list[str]:
    path = Path(source)
    if path.suffix == ".parquet":
        return []
    if path.suffix == ".csv":
        return ["data=csv", f"data.file={source}"]
    return ["data=rosbag", f"data.bag={source}"]


def _compose(overrides: Sequence[str]) -> Config:
    """The run configuration of ``overrides`` (a bad override: one-line :class:`ConfigError`)."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import ConfigCompositionException, MissingConfigException
    from omegaconf.errors import OmegaConfBaseException

    from pipeline.config.overrides import check_overrides
    from pipeline.config.schema import register, to_object
    from pipeline.run import CONF_DIR

    register()
    try:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            return to_object(compose(config_name="config", overrides=list(overrides)))
    except (ConfigCompositionException, MissingConfigException, OmegaConfBaseException):
        check_overrides(list(overrides), config_dir=CONF_DIR)  # raises the one-line error
        raise


def load_source(source: str, overrides: Sequence[str] = ()) -> tuple[Config, Drive]:
    """The configuration and the drive of ``source`` (see the module doc), checked as a run checks them."""
    from mcan.authors import check_dynamics
    from mcan.io import read_drive
    from pipeline.config.validate import check_model, check_network
    from pipeline.sources import check_csv, check_rosbag

    extra = _source_overrides(source)
    cfg = _compose([*extra, "stages=[generate]", "tracking=off", *overrides])
    for check in (check_model, check_network, check_dynamics, check_rosbag, check_csv):
        check(cfg)
    if not extra:
        drive = read_drive(source)
    elif cfg.data.sources == ["csv"]:
        from pipeline.sources.csv_table import read_csv_drive

        drive = read_csv_drive(cfg.data).drive
    else:
        from pipeline.sources.rosbag import read_rosbag_drive

        drive = read_rosbag_drive(cfg.data).drive
    if cfg.data.max_steps:
        drive = drive.head(cfg.data.max_steps)
    if drive.n_steps == 0:
        raise StageError(f"{source}: the drive has no steps")
    return cfg, drive


def make_tracker(cfg: Config, model: str | None) -> tuple[str, Any]:
    """The tracker of ``model`` (default: ``multi`` when the config has it, else its only model),
    built as the track stage builds it."""
    from mcan.authors import ReferenceChanges
    from mcan.authors import make_tracker as build
    from pipeline.config.networks import network_conf, tracker_configs

    names = list(cfg.model.trackers)
    if model is None:
        model = "multi" if "multi" in names or len(names) != 1 else names[0]
    if model not in names:
        raise ConfigError(f"--model {model}: no such model in model.trackers; choose from {names}")
    net = network_conf(Path(cfg.network.file)) if cfg.network.file else cfg.network
    tcfg = tracker_configs(cfg, net)[model]
    return model, build(tcfg, cfg.model.dynamics, ReferenceChanges(**asdict(cfg.model.reference)))


# ------------------------------------------------------------------------------------------
# the server
# ------------------------------------------------------------------------------------------
@dataclass
class _Frame:
    """Where the drive sits: origin (subtracted, m), data time of step 0 (ns), step (ns)."""

    ox: float
    oy: float
    t0_ns: int
    dt_ns: int


class LiveServer:
    """The Foxglove WebSocket server and its channels (one per topic of the module doc)."""

    def __init__(self, drive: Drive, *, port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> None:
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name="mcan live", host=host, port=port, context=self.context,
                                                message_backlog_size=BACKLOG)
        except RuntimeError as exc:  # FoxgloveError: the port is taken or not ours
            raise ConfigError(f"--port {port}: cannot serve on {host}:{port} ({exc})") from None
        crs = drive.meta.get("crs")
        self.to_lonlat = lonlat_transformer(str(crs), without="no /location topics") if crs else None
        self.ch: dict[str, foxglove.Channel] = {}
        schemas = {m: protobuf_schema(m) for m in (FrameTransforms, PoseInFrame, PosesInFrame, LocationFix)}
        for topic, msg in (("/tf", FrameTransforms), ("/pose/estimate", PoseInFrame), ("/pose/truth", PoseInFrame),
                           ("/path/estimate", PosesInFrame), ("/path/truth", PosesInFrame)):
            self._channel(topic, schemas[msg])
        if self.to_lonlat is not None:
            for topic in ("/location/estimate", "/location/truth"):
                self._channel(topic, schemas[LocationFix], {"crs": str(crs)})
        metrics = JSON_SCHEMAS["/metrics"]
        self._channel("/metrics", foxglove.Schema(name=metrics["title"], encoding=SchemaEncoding.JSONSchema,
                                                  data=json.dumps(metrics).encode()), encoding=MessageEncoding.JSON)

    def _channel(self, topic: str, schema: foxglove.Schema, metadata: dict[str, str] | None = None,
                 encoding: str = MessageEncoding.Protobuf) -> None:
        self.ch[topic] = foxglove.Channel(topic, message_encoding=encoding, schema=schema, metadata=metadata or {},
                                          context=self.context)

    def subscribed(self) -> bool:
        """Whether a client subscribes to any channel (asked of the channels: no callback from the
        server's threads, which would need this interpreter while the server stops)."""
        return any(ch.has_sinks() for ch in self.ch.values())

    @property
    def port(self) -> int:
        return int(self.server.port)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the server; one that has not stopped after ``timeout_s`` is left to the exit."""
        done = threading.Thread(target=self.server.stop, name="foxglove-stop", daemon=True)
        done.start()
        done.join(timeout_s)

    # ----------------------------------------------------------------------------------------
    def poses(self, ns: int, est: tuple[float, float, float], truth: tuple[float, float, float]) -> None:
        """``/tf``, ``/pose/*`` and ``/location/*`` of one step (positions in ``map``)."""
        tf = FrameTransforms()
        for child, (x, y, h) in (("base_link", est), ("truth", truth)):
            tr = tf.transforms.add(parent_frame_id="map", child_frame_id=child)
            tr.timestamp.FromNanoseconds(ns)
            tr.translation.x, tr.translation.y = x, y
            tr.rotation.z, tr.rotation.w = math.sin(0.5 * h), math.cos(0.5 * h)
            pose = PoseInFrame(frame_id="map")
            pose.timestamp.FromNanoseconds(ns)
            pose.pose.position.x, pose.pose.position.y = x, y
            pose.pose.orientation.z, pose.pose.orientation.w = math.sin(0.5 * h), math.cos(0.5 * h)
            self.ch["/pose/estimate" if child == "base_link" else "/pose/truth"].log(
                pose.SerializeToString(), log_time=ns)
        self.ch["/tf"].log(tf.SerializeToString(), log_time=ns)

    def fixes(self, ns: int, xs: tuple[float, float], ys: tuple[float, float]) -> None:
        """``/location/estimate`` and ``/location/truth`` of one step (drive coordinates)."""
        if self.to_lonlat is None:
            return
        lon, lat = self.to_lonlat.transform(np.asarray(xs), np.asarray(ys))
        for i, (topic, frame) in enumerate((("/location/estimate", "base_link"), ("/location/truth", "truth"))):
            fix = LocationFix(frame_id=frame, latitude=float(lat[i]), longitude=float(lon[i]))
            fix.timestamp.FromNanoseconds(ns)
            self.ch[topic].log(fix.SerializeToString(), log_time=ns)

    def path(self, topic: str, ns: int, x: np.ndarray, y: np.ndarray, h: np.ndarray) -> None:
        head = PosesInFrame(frame_id="map")
        head.timestamp.FromNanoseconds(ns)
        self.ch[topic].log(head.SerializeToString() + pb.poses_blob(3, x, y, h), log_time=ns)

    def metrics(self, ns: int, values: dict[str, Any]) -> None:
        self.ch["/metrics"].log(json.dumps(values, allow_nan=False).encode(), log_time=ns)


# ------------------------------------------------------------------------------------------
# the replay
# ------------------------------------------------------------------------------------------
def _time_origin_ns(drive: Drive) -> int:
    """The data time of step 0 (as the run logs take it): the drive's own, else now."""
    for key in TIME_KEYS:
        val = drive.meta.get(key)
        if isinstance(val, int | float) and not isinstance(val, bool) and math.isfinite(val) and val > 0:
            return round(float(val) * 1e9)
    return time.time_ns()


def _metrics(step: int, est: tuple[float, float, float], truth: tuple[float, float, float], scale_index: int,
             v: float, w: float, scales: Sequence[float]) -> dict[str, Any]:
    """``/metrics`` of one step, as ``run.mcap`` has them (``est``, ``truth``: x, y in ``map``, heading)."""
    err = math.hypot(est[0] - truth[0], est[1] - truth[1])
    dh = float(wrap_angle(est[2] - truth[2]))  # (-pi, pi], as the run logs
    moved = scale_index >= 0
    return {"step": step, "error_m": err, "heading_deg": float(heading_deg(est[2])),
            "true_heading_deg": float(heading_deg(truth[2])), "heading_error_deg": math.degrees(dh),
            "scale_index": scale_index, "scale_m": float(scales[scale_index]) if moved else 0.0, "v": v, "w": w}


def replay(server: LiveServer, tracker: Any, drive: Drive, frame: _Frame, *, speed: float) -> float:
    """One pass over ``drive``: each step is tracked and published when its time has come
    (``step * dt / speed`` after the start, wall time); returns the wall time it took (s)."""
    ox, oy = frame.ox, frame.oy
    tx, ty, th = drive.x - ox, drive.y - oy, drive.heading
    stride = max(1, math.ceil((drive.n_steps + 1) / MAX_PATH_POSES))
    keep = np.arange(0, drive.n_steps + 1, stride)
    scales = tuple(tracker.config.scales)
    tracker.reset(x0=drive.x[0], y0=drive.y[0], heading0=drive.heading[0])
    start = tracker.pose
    path = [(start.x - ox, start.y - oy, start.heading)]
    server.poses(frame.t0_ns, path[0], (tx[0], ty[0], th[0]))
    wall0 = time.monotonic()
    last_path = last_truth = -math.inf
    for i in range(drive.n_steps):
        step = i + 1
        due = wall0 + step * drive.dt / speed
        if (wait := due - time.monotonic()) > 0:
            time.sleep(wait)
        pose = tracker.step(float(drive.v[i]), float(drive.w[i]))
        ns = frame.t0_ns + step * frame.dt_ns
        est, truth = (pose.x - ox, pose.y - oy, pose.heading), (tx[step], ty[step], th[step])
        server.poses(ns, est, truth)
        server.fixes(ns, (pose.x, drive.x[step]), (pose.y, drive.y[step]))
        server.metrics(ns, _metrics(step, est, truth, int(pose.scale_index), float(drive.v[i]), float(drive.w[i]),
                                    scales))
        if step % stride == 0:
            path.append(est)
        now = time.monotonic()
        if now - last_truth >= TRUTH_EVERY_S:
            server.path("/path/truth", ns, tx[keep], ty[keep], th[keep])
            last_truth = now
        if now - last_path >= PATH_EVERY_S or step == drive.n_steps:
            p = np.array([*path, est]).T
            server.path("/path/estimate", ns, p[0], p[1], p[2])
            last_path = now
    return time.monotonic() - wall0


def _serve(args: argparse.Namespace) -> None:
    cfg, drive = load_source(args.source, args.overrides)
    server = LiveServer(drive, port=args.port)
    try:
        model, tracker = make_tracker(cfg, args.model)
        if hasattr(tracker, "check_input"):
            tracker.check_input(drive.v, drive.w, what=f"{args.source}, {model} tracker")
        print(f"serving {drive.name} ({drive.n_steps} steps, {drive.n_steps * drive.dt:.1f} s at {args.speed:g}x, "
              f"model {model}) on ws://127.0.0.1:{server.port}", flush=True)
        if args.wait:
            print("waiting for a client to subscribe", flush=True)
            while not server.subscribed():
                time.sleep(0.05)
        frame = _Frame(float(drive.x[0]), float(drive.y[0]), _time_origin_ns(drive), round(drive.dt * 1e9))
        while True:
            took = replay(server, tracker, drive, frame, speed=args.speed)
            print(f"replayed {drive.n_steps} steps in {took:.2f} s ({drive.n_steps / took:.0f} steps/s; "
                  f"due: {drive.n_steps * drive.dt / args.speed:.2f} s)", flush=True)
            if not args.loop:
                break
            frame.t0_ns += (drive.n_steps + 1) * frame.dt_ns  # times keep growing
        while True:  # the last pose stays on screen until Ctrl-C
            time.sleep(1.0)
    finally:
        server.stop()


def _positive(text: str) -> float:
    val = float(text)
    if not (math.isfinite(val) and val > 0):
        raise argparse.ArgumentTypeError(f"{text}: must be a number > 0")
    return val


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m pipeline.live", description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("source", help="a drive file (.parquet), a CSV odometry table (.csv) or a ROS bag")
    p.add_argument("overrides", nargs="*", help="pipeline overrides: data.odom_topic=/odom, model=singlescale, ...")
    p.add_argument("--speed", type=_positive, default=1.0, help="replay speed-up (default 1: real time)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"WebSocket port (default {DEFAULT_PORT}; 0: any)")
    p.add_argument("--model", default=None, help="one of model.trackers (default multi when there)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--wait", action="store_true", help="hold the replay until a client subscribes")
    return p.parse_intermixed_args(argv)  # overrides before or after the options


def main(argv: Sequence[str] | None = None) -> None:
    """Exit codes: 2 a user error (one line), 130 Ctrl-C, 143 SIGTERM."""
    args = parse_args(argv)
    install_stop_handlers()
    try:
        _serve(args)
    except KeyboardInterrupt as exc:
        print("interrupted", file=sys.stderr)
        raise SystemExit(143 if isinstance(exc, Terminated) else 130) from None
    except (MCANError, StageError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
