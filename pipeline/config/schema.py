"""Typed schemas of the Hydra configuration (structured configs).

Each YAML group file lists its schema first in its own defaults (``- base_<group>``), so a
misspelled key or a value of the wrong type fails when the config is composed, with Hydra's
message, before any work starts. Stages convert the config once with :func:`to_object`;
:mod:`mcan` never sees a ``DictConfig``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf, open_dict
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, MissingMandatoryValue

from mcan.errors import ConfigError
from mcan.ga import PAPER_GENES, GASettings
from mcan.tracker import DEFAULT_RING, DEFAULT_SHEET

__all__ = ["Config", "register", "to_object"]


@dataclass
class ParamsConf:
    """One network's parameters (see :class:`mcan.params.NetworkParams`); the defaults are
    :data:`mcan.tracker.DEFAULT_SHEET`."""

    activation_radius: int = DEFAULT_SHEET.activation_radius
    excitation_radius: int = DEFAULT_SHEET.excitation_radius
    gamma: float = DEFAULT_SHEET.gamma
    phi: float = DEFAULT_SHEET.phi
    iterations: int = DEFAULT_SHEET.iterations


@dataclass
class NetworkConf:
    """Parameters of the 2D sheets and of the head-direction ring."""

    sheet: ParamsConf = field(default_factory=lambda: ParamsConf(**DEFAULT_SHEET.to_dict()))
    ring: ParamsConf = field(default_factory=lambda: ParamsConf(**DEFAULT_RING.to_dict()))
    source: str = "default"  # where the parameters come from (file name or "tuned in this run")
    file: str | None = None  # a parameter file (e.g. <run>/tune/tuned_network.yaml) that replaces sheet and ring


@dataclass
class TrackerSpec:
    """One tracker architecture."""

    scales: list[float] = field(default_factory=lambda: [0.25, 1.0, 4.0, 16.0])
    size: int = 100


@dataclass
class ReferenceConf:
    """Departures from the authors' update (``model.dynamics=reference``), for the ablation;
    see :class:`mcan.authors.ReferenceChanges`. All false: their code."""

    split_shift: bool = False
    bilinear_shift: bool = False
    unwrap: bool = False
    marginal_decoding: bool = False


@dataclass
class ModelConf:
    """The trackers to run, keyed by name (``single``, ``multi``, or custom names)."""

    trackers: dict[str, TrackerSpec] = field(default_factory=dict)
    compensate_gain: bool = True
    max_speed: float = 20.0  # m/step, range of the sheets' gain measurement
    max_turn: float = math.pi  # rad/step, range of the ring's gain measurement
    ring_neurons: int = 360
    dynamics: str = "mcan"  # mcan (this project's tracker) or reference (the authors' update, mcan/authors.py)
    reference: ReferenceConf = field(default_factory=ReferenceConf)


@dataclass
class CityConf:
    """Street network of the city-scale simulation."""

    name: str = "helsinki"
    source: str = MISSING  # helsinki (embedded), a preset city, or a path to .osm/.osm.pbf/.graphml
    center: list[float] | None = None  # [lat, lon] for a custom download
    radius_m: float = 5000.0
    allow_download: bool = True
    cache_dir: str | None = None


@dataclass
class VehicleConf:
    """Kinematic bicycle car (see :class:`mcan.vehicle.BicycleParams`)."""

    wheelbase: float = 2.7  # m
    max_steer: float = 0.61  # rad
    max_accel: float = 2.0  # m/s^2
    max_decel: float = 3.5  # m/s^2
    max_lateral_accel: float = 2.5  # m/s^2
    max_speed: float = 20.0  # m/s
    substep: float = 0.05  # s, physics integration step


@dataclass
class NoiseConf:
    """Odometry noise on the recorded v and w (all zero: clean odometry)."""

    scale_v: float = 0.0
    bias_v: float = 0.0
    sigma_v: float = 0.0
    sigma_v_rel: float = 0.0  # white speed noise relative to v (0.02: 2 %)
    scale_w: float = 0.0
    bias_w: float = 0.0
    sigma_w: float = 0.0


@dataclass
class CsvColumnsConf:
    """Column names of a CSV odometry table (``data=csv``)."""

    t: str = "t"  # time (data.time_unit)
    v: str = "v"  # forward speed (m/s)
    w: str = "w"  # yaw rate (rad/s, counter-clockwise)
    x: str = "x"  # position (m)
    y: str = "y"  # position (m)
    heading: str = "heading"  # yaw (rad, counter-clockwise from +x); optional


@dataclass
class DataConf:
    """What is tracked: simulated city drives, KITTI sequences and/or the paper's drives."""

    sources: list[str] = field(default_factory=lambda: ["city"])  # any of city, kitti, paper, rosbag, csv
    # city-scale simulation
    n_drives: int = 3
    length_km: float = 10.0
    dt: float = 1.0
    vehicle: VehicleConf = field(default_factory=VehicleConf)
    noise: NoiseConf = field(default_factory=NoiseConf)
    plot_map: bool = True
    # KITTI odometry (poses/XX.txt below kitti_root)
    kitti_root: str = "${project_root:}/../shared/data/kitti"
    kitti_sequences: list[int] = field(default_factory=lambda: list(range(11)))
    # the paper's drives (<paper_drives_root>/<City>/*.npz), Table I protocol
    paper_drives_root: str = "${project_root:}/../shared/data/csn-paper"
    paper_paths: dict[str, int] = field(
        default_factory=lambda: {"Berlin": 18, "Tokyo": 4, "Brisbane": 7, "NewYork": 7}
    )
    paper_seed_multipliers: dict[str, int] = field(
        default_factory=lambda: {"Berlin": 1, "Tokyo": 2, "Brisbane": 3, "NewYork": 4}
    )
    paper_max_steps: int = 1000
    paper_speed_max: float = 20.0
    max_steps: int | None = None  # cut every drive to this many steps (tests, quick looks)
    # recorded odometry: a ROS 2 bag (source rosbag) or a CSV table (source csv); pipeline/sources/
    bag: str | None = None  # rosbag2 folder (MCAP or sqlite3 storage), or a .mcap / .db3 file
    odom_topic: str = "/odom"  # nav_msgs/msg/Odometry, geometry_msgs/msg/TwistStamped (or ...WithCovariance...)
    odom_from: str = "twist"  # twist (integrated over each step) or pose (pose differences)
    truth_topic: str | None = None  # ground truth: a pose topic (Odometry, PoseStamped, ...) or sensor_msgs/NavSatFix
    truth_max_gap_s: float | None = 2.5  # rosbag/CSV truth: interpolated and scored only in intervals up to this (s)
    truth_align_m: float | None = 50.0  # rosbag GPS truth: fitted to the odometry over its first metres (null: all)
    stamps: str = "header"  # header (header.stamp) or log (the time the bag recorded the message)
    file: str | None = None  # CSV table: t, v, w (m/s, rad/s) or t, x, y[, heading] (m, rad)
    truth_file: str | None = None  # CSV ground truth: t, x, y[, heading]
    columns: CsvColumnsConf = field(default_factory=CsvColumnsConf)
    time_unit: str = "s"  # unit of the CSV time column: s, ms, us or ns
    twist_rule: str = "trapezoid"  # trapezoid, previous or next (mcan/io/stamped.py)
    max_gap_s: float | None = 1.0  # longest allowed interval between two odometry samples (s); null: no limit


@dataclass
class GeneConf:
    """One gene of the GA genome."""

    name: str = MISSING
    kind: str = "float"  # int or float
    low: float = 0.0
    high: float = 1.0
    sigma: float = 0.1


def _paper_genes() -> list[GeneConf]:
    return [GeneConf(**g.to_dict()) for g in PAPER_GENES]


@dataclass
class GAConf(GASettings):
    """Genetic algorithm (paper Algorithm 1).

    The algorithm's own settings (``population``, ``generations``, ``parent_fraction``,
    ``children_per_parent``, ``mutation_rate``, ``keep_parents``, ``max_redraws``) and their
    defaults, the paper's, are :class:`mcan.ga.GASettings`; the fields here say what it runs on.
    The seed is the run's ``seed``; the workers are the ``compute`` group's.
    """

    steps: int = 300  # steps of every fitness drive
    redraw: bool = False  # fresh fitness drives every generation (default: one drive per network, every generation)
    ring_w_max: float = math.pi  # rad/step, ring fitness: w ~ U(-ring_w_max, ring_w_max)
    sheet_v_range: list[float] = field(default_factory=lambda: [0.0, 20.0])  # m/step
    sheet_w_max: float = 0.1  # rad/step
    ring_sheet_size: int = 16  # neurons per axis of the one cheap sheet of the ring fitness
    ring_genes: list[GeneConf] = field(default_factory=_paper_genes)
    sheet_genes: list[GeneConf] = field(default_factory=_paper_genes)
    target: str = "both"  # ring, sheet or both
    resume: bool = True  # continue from <run>/tune/ga_checkpoint.json when it matches


@dataclass
class ComputeConf:
    """Where independent tasks (drives of the track stage, GA fitnesses) run; see :mod:`pipeline.compute`."""

    backend: str = "local"  # local (joblib worker processes here) or ray
    n_jobs: int = -1  # local: worker processes (-1: every core, 1: in the calling process)
    address: str = "auto"  # ray: auto (running cluster), local (private instance), host:port, ray://host:port
    cpus_per_task: float = 1.0  # ray: CPUs reserved by each task


@dataclass
class LogsConf:
    """MCAP and Rerun run logs."""

    level: str = "full"  # full, light (poses and velocities only) or off
    snapshot_every: int = 10
    viewer_every: int = 50  # steps between two MCAP records of metrics, images, ring (/tf, map fixes: every step)
    mcap: bool = True
    rerun: bool = True
    compression: str = "lz4"  # MCAP chunk compression: lz4 (fastest), zstd (smallest) or none
    rrd_float16: bool = False  # activity windows in the .rrd as float16 (the MCAP keeps float32)
    max_drives: int | None = None  # log only the first N drives of each data set (None: all)
    ros2_odometry: bool = False  # track also writes the rosbag2 ros2/<model>/<drive>/ (Odometry on /mcan/odom)
    live: bool = False  # also stream each Rerun recording to the viewer at live_url as it is written
    live_url: str = "rerun+http://127.0.0.1:9876/proxy"  # the viewer's gRPC URL (`rerun` listens on 9876)


@dataclass
class TrackingConf:
    """MLflow experiment tracking of every run and sweep job (see :mod:`pipeline.records.mlflow_store`)."""

    enabled: bool = True
    uri: str = "sqlite:///outputs/mlflow.db"  # sqlite:///<file> (relative to the working directory) or http(s)://host:port
    experiment: str = "mcan"  # MLflow experiment the runs go into
    log_files: bool = False  # upload the MCAP / Rerun run logs as artifacts too (else only their paths, logs.txt)
    wait_s: float = 0.5  # how long the end of a run waits for the record; then it is completed in the background
    timeout_s: float = 60.0  # how long a sweep waits for its parent run to open before its jobs start


@dataclass
class NoiseStudyConf:
    """Robustness study (:func:`pipeline.stages.studies.noise_study`): noise levels per kind; all empty = skip."""

    # data sets (Berlin, kitti) or drives (kitti/00) to study; `all` or [] = every drive of the run
    datasets: Any = field(default_factory=list)
    speed_scale: list[float] = field(default_factory=list)  # speed scale errors (fraction)
    speed_white: list[float] = field(default_factory=list)  # white speed noise, fraction of v
    heading_bias: list[float] = field(default_factory=list)  # rad/step
    heading_white: list[float] = field(default_factory=list)  # white heading noise, rad/step
    repeats: int = 1  # noise draws per drive and level


@dataclass
class ReportConf:
    """What the score stage draws."""

    figures: bool = True
    segment_length_m: float = 500.0
    speed_ranges: list[float] = field(default_factory=list)  # Fig. 3 (upper bounds, m/step); [] = skip
    noise_study: NoiseStudyConf = field(default_factory=NoiseStudyConf)


@dataclass
class Config:
    """The root config."""

    data: DataConf = field(default_factory=DataConf)
    city: CityConf = field(default_factory=CityConf)
    model: ModelConf = field(default_factory=ModelConf)
    network: NetworkConf = field(default_factory=NetworkConf)
    ga: GAConf = field(default_factory=GAConf)
    compute: ComputeConf = field(default_factory=ComputeConf)
    logs: LogsConf = field(default_factory=LogsConf)
    report: ReportConf = field(default_factory=ReportConf)
    tracking: TrackingConf = field(default_factory=TrackingConf)
    stages: list[str] = field(default_factory=lambda: ["generate", "track", "score"])
    input: str | None = None  # run folder of an earlier run to read drives/params/estimates from
    seed: int = 0
    progress: bool = True
    objective: str = "auto"  # model whose mean ATE/m is returned to sweeps (auto: multi if it runs, else the only one)
    experiment_name: str = "default"


_GROUPS: dict[str, Any] = {
    "data": DataConf,
    "city": CityConf,
    "model": ModelConf,
    "network": NetworkConf,
    "ga": GAConf,
    "compute": ComputeConf,
    "logs": LogsConf,
    "tracking": TrackingConf,
}


PROJECT_ROOT = Path(__file__).resolve().parents[2]


#: Folders :func:`claim_dir` created in this process, in order.
CLAIMED: list[str] = []


def claim_dir(base: str) -> str:
    """Create a new folder at ``base``, or ``base_1``, ``base_2``, ... if taken; return its path.

    ``os.mkdir`` either creates the folder or fails, so two runs started in the same second
    never share one. Used by ``hydra.run.dir`` and ``hydra.sweep.dir`` as the cached resolver
    ``${unique_dir:...}``: Hydra copies the resolver cache to every sweep job, so a run or a
    sweep claims its folder once.
    """
    path = Path(base)
    path.parent.mkdir(parents=True, exist_ok=True)
    for n in range(10_000):
        candidate = path if n == 0 else path.with_name(f"{path.name}_{n}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        CLAIMED.append(str(candidate))
        return str(candidate)
    raise ConfigError(f"cannot create a run folder next to {base}: 10,000 names are taken")


def sqlite_url(path: str) -> str:
    """``sqlite:///<absolute path>`` for a file below the project root, its folder created."""
    p = Path(path)
    p = p if p.is_absolute() else PROJECT_ROOT / p
    p.parent.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{p}"


def register() -> None:
    """Register the schemas in Hydra's ConfigStore and the resolvers the configs use.

    Resolvers: ``project_root`` (the checkout), ``unique_dir`` (:func:`claim_dir`) and
    ``sqlite_url`` (:func:`sqlite_url`).
    """
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(PROJECT_ROOT))
    if not OmegaConf.has_resolver("unique_dir"):
        OmegaConf.register_new_resolver("unique_dir", claim_dir, use_cache=True)
    if not OmegaConf.has_resolver("sqlite_url"):
        OmegaConf.register_new_resolver("sqlite_url", sqlite_url, use_cache=True)
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    for group, node in _GROUPS.items():
        cs.store(group=group, name=f"base_{group}", node=node)


def to_object(cfg: DictConfig) -> Config:
    """Convert a composed config to the typed :class:`Config` (validating it once more)."""
    cfg = cfg.copy()
    if "hydra" in cfg:
        with open_dict(cfg):
            del cfg["hydra"]
    try:
        plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    except MissingMandatoryValue as exc:
        raise ConfigError(f"config value {exc.full_key} is required but not set (pass {exc.full_key}=...)") from exc
    assert isinstance(plain, dict)
    plain.pop("hydra", None)
    schema = OmegaConf.structured(Config)
    try:
        merged = OmegaConf.merge(schema, plain)
    except (ConfigKeyError, ConfigAttributeError) as exc:  # a key the schema does not have (+netwrk.x=1)
        from pipeline.config.overrides import nearest_key

        raise ConfigError(f"{exc.full_key}: no such key{nearest_key(str(exc.full_key), schema)}") from exc
    obj = OmegaConf.to_object(merged)
    assert isinstance(obj, Config)
    return obj
