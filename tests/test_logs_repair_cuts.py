"""Log files cut at any byte, as a kill -9 leaves them wherever the last write stopped: the repair
keeps every whole record before the cut and writes a file its reader reads, or sets aside a file
with nothing to keep; it never calls a cut file complete."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from mcan.drive import Drive
from mcan.tracker import Tracker, TrackerConfig
from pipeline.logs import LogSettings, track_with_logs
from pipeline.logs.mcap_sink import McapSink
from pipeline.logs.repair import CUT_SHORT, repair_mcap, repair_rrd, rrd_complete

pytest.importorskip("rerun")
from rerun.chunk import RrdReader

#: Bytes into a record to cut at: the opcode, the length field, and the fixed-width fields
#: after it (the 8-byte timestamps of a message index among them).
INTO_RECORD = (1, 5, 9, 10, 13, 17, 20, 21, 25, 29, 33)


def _record_ends(data: bytes) -> list[int]:
    """Byte offset at which each record of a complete MCAP file ends, up to its data end."""
    ends = []
    pos = 8  # the magic
    while True:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        pos += 9 + length
        ends.append(pos)
        if opcode == Opcode.DATA_END:
            return ends


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        return [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages(log_time_order=False)]


def _track(out: Path, n: int, settings: LogSettings, **kw: Any) -> None:
    rng = np.random.default_rng(11)
    d = Drive.from_velocities(np.abs(rng.normal(1.5, 0.5, n)), rng.normal(0.0, 0.05, n), dt=0.1, name="cut/0")
    tr = Tracker(TrackerConfig.multiscale(size=32), x0=d.x[0], y0=d.y[0], heading0=d.heading[0])
    track_with_logs(tr, d, out, settings, run_meta={"model": "multi"}, **kw)


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete run.mcap of a real (small) tracked drive, every topic of the full level."""
    out = tmp_path_factory.mktemp("whole")
    _track(out, 300, LogSettings(snapshot_every=10, viewer_every=20), sinks=[McapSink(out / "run.mcap")])
    return out / "run.mcap"


def test_a_cut_anywhere_in_any_record_keeps_the_records_before_it(whole: Path, tmp_path: Path) -> None:
    data = whole.read_bytes()
    ends = _record_ends(data)
    original = _messages(whole)
    assert len(ends) > 15 and len(original) > 100  # a real file: many records, many messages
    with whole.open("rb") as f:
        kinds = {rec.__class__.__name__ for rec in StreamReader(f, emit_chunks=True).records}
    assert {"Chunk", "MessageIndex", "Schema", "Channel", "Metadata"} <= kinds
    middles = [(a + b) // 2 for a, b in zip([8, *ends], ends, strict=False)]  # e.g. inside a chunk's compressed body
    cuts = sorted({e + k for e in [8, *ends[:-1]] for k in INTO_RECORD if e + k < ends[-1]} | set(middles))
    kept_before = 0
    for cut in cuts:
        path = tmp_path / "run.mcap"
        path.write_bytes(data[:cut])
        done = repair_mcap(path)
        if cut < ends[0]:  # inside the header: nothing to keep, the bytes set aside as they were
            assert done.action == "empty" and done.path.read_bytes() == data[:cut], (cut, done)
            done.path.unlink()
            continue
        assert done.action == "repaired", (cut, done)
        whole_end = max(e for e in [8, *ends] if e <= cut)
        assert f"{cut - whole_end} bytes of the cut record dropped" in done.detail, (cut, done.detail)
        kept = _messages(path)
        assert kept == original[: len(kept)], cut  # a prefix of the run, every message byte for byte
        assert len(kept) >= kept_before, cut  # a later cut never keeps less
        kept_before = len(kept)
        with path.open("rb") as f:
            status = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["status"]
        assert status["status"] == CUT_SHORT and status["messages"] == str(len(kept))
    assert kept_before > 0.8 * len(original)  # the last cuts keep nearly all of the run


@pytest.fixture(scope="module")
def whole_rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete run.rrd of a real tracked drive (two blocks: 3000 steps)."""
    out = tmp_path_factory.mktemp("whole_rrd")
    _track(out, 3000, LogSettings(mcap=False))
    assert rrd_complete(out / "run.rrd")
    return out / "run.rrd"


@pytest.mark.parametrize("cut", [3, 12, 40, 100])
def test_an_rrd_cut_in_its_first_frame_is_set_aside_not_called_complete(whole_rrd: Path, tmp_path: Path,
                                                                         cut: int) -> None:
    path = tmp_path / "run.rrd"
    path.write_bytes(whole_rrd.read_bytes()[:cut])  # `rerun rrd verify` passes such a file ("0 files verified")
    assert not rrd_complete(path)
    done = repair_rrd(path)
    assert done.action == "empty" and "holds no recording" in done.detail, done
    assert done.path.read_bytes() == whole_rrd.read_bytes()[:cut] and not path.exists()


@pytest.mark.parametrize(("fraction", "steps_at_most"), [(0.3, 2999), (0.95, 3000)])
def test_an_rrd_cut_later_is_repaired_up_to_its_last_whole_block(whole_rrd: Path, tmp_path: Path, fraction: float,
                                                                  steps_at_most: int) -> None:
    data = whole_rrd.read_bytes()
    path = tmp_path / "run.rrd"
    path.write_bytes(data[: int(len(data) * fraction)])
    assert not rrd_complete(path)
    done = repair_rrd(path)
    assert done.action == "repaired" and done.steps is not None and 0 < done.steps <= steps_at_most, done
    assert rrd_complete(path)
    store = RrdReader(str(path)).stream().collect()
    steps = store.reader(index="step", contents="/series").to_arrow_table().column("step").to_pylist()
    assert max(steps) == done.steps
