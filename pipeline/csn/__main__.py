"""Command line: generate City Scale Navigation drives for a city into a folder.

Example::

    python -m pipeline.csn --city helsinki --n 3 --length-km 10 --seed 0 --out outputs/csn
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from mcan.errors import MCANError
from mcan.vehicle import BicycleParams
from pipeline.csn.generate import write_city_drives
from pipeline.csn.network import CITY_PRESETS, load_street_network
from pipeline.csn.noise import OdometryNoise


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m pipeline.csn``."""
    p = argparse.ArgumentParser(
        prog="python -m pipeline.csn",
        description="Generate drives on a real street network (City Scale Navigation).",
    )
    p.add_argument(
        "--city",
        default="helsinki",
        help=f"'helsinki' (embedded, offline), one of {sorted(CITY_PRESETS)} (downloaded once, "
        "then cached), another name with --center, or a .osm/.osm.pbf/.graphml file",
    )
    p.add_argument("--n", type=int, default=3, help="number of drives (default 3)")
    p.add_argument("--length-km", type=float, default=10.0, help="length of each drive (km)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--dt", type=float, default=1.0, help="output step in seconds (default 1)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--center", type=float, nargs=2, metavar=("LAT", "LON"), default=None)
    p.add_argument("--radius-km", type=float, default=5.0, help="download radius (km)")
    p.add_argument("--cache-dir", type=Path, default=None, help="map cache (default ~/.cache/mcan)")
    p.add_argument("--offline", action="store_true", help="never download; use caches only")
    p.add_argument("--no-plot", action="store_true", help="do not write map.png")
    noise = p.add_argument_group("odometry noise (per step)")
    for key, unit in (
        ("scale_v", "relative"),
        ("bias_v", "m/step"),
        ("sigma_v", "m/step"),
        ("scale_w", "relative"),
        ("bias_w", "rad/step"),
        ("sigma_w", "rad/step"),
    ):
        noise.add_argument(f"--{key.replace('_', '-')}", type=float, default=0.0, help=unit)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; returns the exit status (0 ok, 2 on a clear input/map error)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        net = load_street_network(
            args.city,
            center=tuple(args.center) if args.center else None,
            radius_m=args.radius_km * 1000.0,
            cache_dir=args.cache_dir,
            allow_download=not args.offline,
        )
        noise = OdometryNoise(
            scale_v=args.scale_v,
            bias_v=args.bias_v,
            sigma_v=args.sigma_v,
            scale_w=args.scale_w,
            bias_w=args.bias_w,
            sigma_w=args.sigma_w,
        )
        rows = write_city_drives(
            net,
            args.out,
            n=args.n,
            length_m=args.length_km * 1000.0,
            dt=args.dt,
            seed=args.seed,
            vehicle=BicycleParams(),
            noise=None if noise.is_zero else noise,
            plot=not args.no_plot,
        )
    except MCANError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for row in rows:
        print(
            f"{row['drive']}: {row['length_m'] / 1000:.2f} km, {row['duration_s']:.0f} s, "
            f"mean {row['mean_speed_mps']:.1f} m/s, max {row['max_speed_mps']:.1f} m/s, "
            f"{row['turns']} turns, max cross-track {row['max_cross_track_m']:.2f} m"
        )
    print(f"wrote {len(rows)} drive(s) to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
