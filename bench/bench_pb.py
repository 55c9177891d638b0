"""Protobuf benchmark: the MCAP log's wire-format encoders (``pipeline/logs/pb.py``) against the
official protobuf classes, on the messages they encode.

For each case (an estimated path of 500 poses as ``foxglove.PosesInFrame``, a 361-point ring
curve as ``foxglove.LinePrimitive``, and the 512 ``/tf`` messages of one block, the shapes a
``logs=full`` run writes), both encoders build the same messages; the
script first checks that the two byte strings decode to equal messages with the official
classes, then times each (median of interleaved repeats) and reports the ratio
``protobuf_s / pb_s``. The encoders are kept only while they are much faster than protobuf on
the machine it runs on.

Writes ``outputs/bench/pb.json`` and merges ``pb_speedup_<case>`` into ``outputs/bench/bench.json``.

Usage::

    python bench/bench_pb.py [--repeat 15]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from google.protobuf.message import Message

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from pipeline.logs import pb  # noqa: E402

OUT = ROOT / "outputs" / "bench"
T0 = 1_700_000_000_123_456_789


def _path_cases(n: int = 500) -> tuple[Callable[[], bytes], Callable[[], bytes], type[Message]]:
    rng = np.random.default_rng(0)
    x, y, h = rng.normal(0, 500, n), rng.normal(0, 500, n), rng.uniform(-math.pi, math.pi, n)
    field = pb.field_number(PosesInFrame, "poses")

    def fast() -> bytes:
        return pb.timestamp(pb.field_number(PosesInFrame, "timestamp"), T0) + pb.field_bytes(
            pb.field_number(PosesInFrame, "frame_id"), b"map") + pb.poses_blob(field, x, y, h)

    def slow() -> bytes:
        msg = PosesInFrame(frame_id="map")
        msg.timestamp.FromNanoseconds(T0)
        for xi, yi, hi in zip(x.tolist(), y.tolist(), h.tolist(), strict=True):
            p = msg.poses.add()
            p.position.x, p.position.y, p.position.z = xi, yi, 0.0
            p.orientation.x, p.orientation.y = 0.0, 0.0
            p.orientation.z, p.orientation.w = math.sin(0.5 * hi), math.cos(0.5 * hi)
        return msg.SerializeToString()

    return fast, slow, PosesInFrame


def _line_cases(n: int = 361) -> tuple[Callable[[], bytes], Callable[[], bytes], type[Message]]:
    a = np.radians(np.arange(n))
    xyz = np.column_stack((np.cos(a), np.sin(a), np.zeros(n)))
    field = pb.field_number(LinePrimitive, "points")

    def fast() -> bytes:
        return pb.points_blob(field, xyz)

    def slow() -> bytes:
        msg = LinePrimitive()
        for px, py, pz in xyz.tolist():
            q = msg.points.add()
            q.x, q.y, q.z = px, py, pz
        return msg.SerializeToString()

    return fast, slow, LinePrimitive


def _tf_cases(n: int = 512) -> tuple[Callable[[], list[bytes]], Callable[[], list[bytes]], type[Message]]:
    """A block's ``/tf`` messages as the MCAP sink builds them: one per step, each with the estimate's
    and the truth's transform, the whole block encoded in one compiled pass."""
    from pipeline.logs import mcap_sink as ms

    rng = np.random.default_rng(1)
    x, y, h = (rng.normal(0, 500, (2, n)), rng.normal(0, 500, (2, n)), rng.uniform(-math.pi, math.pi, (2, n)))
    ns = T0 + np.arange(n) * 100_000_000

    def fast() -> list[bytes]:
        return ms.tf_messages(ns, (x[0], y[0], h[0]), (x[1], y[1], h[1]))

    def slow() -> list[bytes]:
        out = []
        for i, t in enumerate(ns.tolist()):
            msg = FrameTransforms()
            for k, child in enumerate(("base_link", "truth")):
                f = msg.transforms.add(parent_frame_id="map", child_frame_id=child)
                f.timestamp.FromNanoseconds(t)
                f.translation.x, f.translation.y = float(x[k, i]), float(y[k, i])
                f.rotation.z, f.rotation.w = math.sin(0.5 * h[k, i]), math.cos(0.5 * h[k, i])
            out.append(msg.SerializeToString())
        return out

    return fast, slow, FrameTransforms


CASES = {"path_500_poses": _path_cases, "ring_line_361_points": _line_cases, "tf_block_512_steps": _tf_cases}


def _decode(cls: type[Message], data: bytes | list[bytes]) -> list[Message]:
    return [cls.FromString(d) for d in (data if isinstance(data, list) else [data])]


def _time(fn: Callable[[], object], inner: int) -> float:
    t0 = time.perf_counter()
    for _ in range(inner):
        fn()
    return (time.perf_counter() - t0) / inner


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    args = parser.parse_args()
    res: dict[str, object] = {"command": " ".join(["python", "bench/bench_pb.py", *sys.argv[1:]]),
                              "machine": f"{platform.processor() or platform.machine()}, {platform.python_version()}"}
    for name, make in CASES.items():
        fast, slow, cls = make()
        if _decode(cls, fast()) != _decode(cls, slow()):
            raise SystemExit(f"{name}: the pb encoder and protobuf disagree; fix pipeline/logs/pb.py")
        fast_t, slow_t = [], []
        for _ in range(args.repeat):  # interleaved, so load hits both alike
            fast_t.append(_time(fast, 20))
            slow_t.append(_time(slow, 20))
        f, s = statistics.median(fast_t), statistics.median(slow_t)
        res[name] = {"pb_us": round(f * 1e6, 2), "protobuf_us": round(s * 1e6, 2), "speedup": round(s / f, 2)}
        print(f"{name:<24} pb {f * 1e6:9.1f} us   protobuf {s * 1e6:9.1f} us   x{s / f:6.1f}")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "pb.json").write_text(json.dumps(res, indent=2) + "\n")
    bench_path = OUT / "bench.json"
    bench = json.loads(bench_path.read_text()) if bench_path.is_file() else {}
    bench.update({f"pb_speedup_{name}": res[name]["speedup"] for name in CASES})  # type: ignore[index]
    bench_path.write_text(json.dumps(bench, indent=2))
    print(f"wrote {OUT / 'pb.json'} and merged pb_speedup_* into {bench_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
