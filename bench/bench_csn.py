"""Benchmark: generate a 10 km City Scale Navigation drive on the embedded Helsinki network.

Times loading the network (once) and generating the drive, prints the drive statistics and
writes them to ``outputs/bench/csn.json``. Run: ``python bench/bench_csn.py``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.csn.generate import generate_drive, summarize_drive  # noqa: E402
from pipeline.csn.network import load_street_network  # noqa: E402


def main() -> dict[str, object]:
    t0 = time.perf_counter()
    net = load_street_network("helsinki")
    t_load = time.perf_counter() - t0
    t1 = time.perf_counter()
    drive, extra = generate_drive(net, index=0, length_m=10_000.0, dt=1.0, seed=0)
    t_first = time.perf_counter() - t1
    t2 = time.perf_counter()
    generate_drive(net, index=1, length_m=10_000.0, dt=1.0, seed=0)
    t_second = time.perf_counter() - t2
    stats = summarize_drive(drive, extra)
    result: dict[str, object] = {
        "network": {"nodes": net.n_nodes, "edges": net.n_edges, "km": net.total_length_m / 1e3},
        "load_network_s": round(t_load, 3),
        "generate_10km_first_s": round(t_first, 3),
        "generate_10km_warm_s": round(t_second, 3),
        "total_s": round(t_load + t_first, 3),
        "drive": stats,
        "max_speed_excess_mps": float((extra["speed_mps"] - extra["speed_limit_mps"]).max()),
    }
    print(json.dumps(result, indent=2))
    out = ROOT / "outputs" / "bench" / "csn.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
