"""Complete the log files of a run that was killed (``kill -9``, power loss) before they were finished.

A killed MCAP writer leaves no summary or footer; a killed Rerun recording has no RRD footer.
Every record written before the kill is intact (the sinks write each block as it completes),
so the repair re-reads them and writes a complete file in place:

* ``.mcap`` - every complete record is read with :class:`mcap.stream_reader.StreamReader`
  and written again with a fresh summary; a ``status`` metadata record says ``cut short``
  and how far the file goes (``steps_in_file``).
* ``.rrd`` - the recording is merged (``rerun rrd merge``) with a small recording of the same
  id that sets ``/run`` to ``cut short`` and logs the cut in ``/events``.

When both files of a drive need a repair, each is cut at the last step both hold, so that the
two end at the same step. Files that are already complete are left alone. A file with nothing to keep (0 bytes, or no
MCAP header: the process was killed before its first record) is reported and renamed to
``<name>.empty``, so readers of the folder do not stop at it; every other file is still
repaired. A run folder whose ``status.json`` still says ``running`` while its process is gone
is taken to ``killed`` (with the time of the repair); the files of a run whose process still
runs are not touched.
"""

from __future__ import annotations

import io
import json
import shutil
import struct
import subprocess
import sys
import tempfile
import warnings
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from pipeline.errors import StageError
from pipeline.records.files import write_text_atomic
from pipeline.records.status import STATUS, process_alive, read_status

__all__ = ["Repaired", "mcap_complete", "repair_mcap", "repair_rrd", "repair_run", "rerun_cli", "rrd_complete"]

CUT_SHORT = "cut short"


@dataclass(frozen=True)
class Repaired:
    """What :func:`repair_run` did to one file (``action``: ``complete``, ``repaired``, ``empty`` or,
    for a ``status.json``, ``killed``)."""

    path: Path
    action: str
    steps: int | None
    detail: str


def mcap_complete(path: Path) -> bool:
    """Whether the MCAP file has its summary (``make_reader(...).get_summary()`` works)."""
    try:
        with path.open("rb") as f:
            return make_reader(f).get_summary() is not None
    except (McapError, EOFError, ValueError, OSError, AssertionError, struct.error):
        return False


_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length of the record's content in bytes


def _whole_records_end(data: bytes) -> int:
    """Byte offset where the last record that ``data`` holds whole ends (0: no MCAP magic).

    A cut file ends inside a record; walking the records' length fields finds where, so that
    the reader is handed only whole records, whatever field the cut fell in.
    """
    if not data.startswith(MCAP0_MAGIC):
        return 0
    end = pos = len(MCAP0_MAGIC)
    while pos + _RECORD_HEAD.size <= len(data):
        _, length = _RECORD_HEAD.unpack_from(data, pos)
        pos += _RECORD_HEAD.size + length
        if pos > len(data):
            break
        end = pos
    return end


def _records(path: Path) -> tuple[list[object], str, int]:
    """The complete records of a (possibly truncated) MCAP file, its chunk compression and
    the number of bytes after the last whole record (those a repair drops)."""
    data = path.read_bytes()
    end = _whole_records_end(data)
    out: list[object] = []
    compression = ""
    for chunk_like in _safe(StreamReader(io.BytesIO(data[:end]), emit_chunks=True, validate_crcs=True)):
        if isinstance(chunk_like, Chunk):
            compression = compression or chunk_like.compression
            try:
                out.extend(breakup_chunk(chunk_like, validate_crc=True))
            except (McapError, ValueError, EOFError, IndexError, struct.error) as exc:  # a damaged chunk
                del exc
                break
        else:
            out.append(chunk_like)
    return out, compression, len(data) - end


def _safe(reader: StreamReader) -> list[object]:
    """The records ``reader`` reads before the end of its data or the first damaged record."""
    records: list[object] = []
    try:
        for rec in reader.records:
            records.append(rec)
    except (McapError, EOFError, ValueError, IndexError, struct.error) as exc:  # the end, or damage
        del exc
    return records


def _last_step(msgs: list[Message], steps_channel: int | None) -> int | None:
    if steps_channel is None:
        return None
    from pipeline.logs.pb import StepBlockMsg

    last = None
    for m in msgs:
        if m.channel_id == steps_channel:
            blk = StepBlockMsg.FromString(m.data)
            if len(blk.step):
                last = int(blk.step[-1])
    return last


def _time_of(meta: list[Metadata], step: int) -> int | None:
    """Unix time (ns) of ``step`` from the ``run`` metadata (``time_origin_ns + step * dt``)."""
    run = next((dict(m.metadata) for m in meta if m.name == "run"), {})
    try:
        return int(run["time_origin_ns"]) + round(step * float(run["dt_s"]) * 1e9)
    except (KeyError, ValueError):
        return None


def _cut(msgs: list[Message], steps_channel: int | None, meta: list[Metadata], until: int) -> list[Message]:
    """The messages up to step ``until``: a step block only if it ends there or before, any other
    message only if it was logged at that step's time or before."""
    from pipeline.logs.pb import StepBlockMsg

    limit = _time_of(meta, until)
    if limit is None:
        return msgs
    kept = []
    for m in msgs:
        if m.channel_id == steps_channel:
            blk = StepBlockMsg.FromString(m.data)
            if len(blk.step) and int(blk.step[-1]) > until:
                continue
        elif m.log_time > limit:
            continue
        kept.append(m)
    return kept


def _readable(path: Path) -> tuple[list[object], str, int] | None:
    """The records of a truncated MCAP file (``None``: no MCAP header, nothing to keep)."""
    records, compression, lost = _records(path)
    if not records or not isinstance(records[0], Header):
        return None
    return records, compression, lost


@dataclass(frozen=True)
class _McapScan:
    """An MCAP file read once: whether it is complete and, if not, what :func:`_readable` keeps."""

    complete: bool
    found: tuple[list[object], str, int] | None

    def last_step(self) -> int | None:
        """The last step of the step blocks the file holds whole (``None``: none, or complete)."""
        if self.found is None:
            return None
        records = self.found[0]
        channels = {r.id: r for r in records if isinstance(r, Channel)}
        steps_ch = next((c.id for c in channels.values() if c.topic == "/steps"), None)
        return _last_step([r for r in records if isinstance(r, Message)], steps_ch)


def _scan_mcap(path: Path) -> _McapScan:
    if mcap_complete(path):
        return _McapScan(True, None)
    return _McapScan(False, _readable(path))


def repair_mcap(path: Path, until: int | None = None, *, scan: _McapScan | None = None) -> Repaired:
    """Rewrite a truncated MCAP file with a summary and a ``cut short`` status.

    ``until``: keep nothing after this step (the step the drive's ``.rrd`` ends at, so that both
    files of a drive end at the same step). ``scan``: the file as :func:`_scan_mcap` read it
    (read here when not given).
    """
    if scan is None:
        scan = _scan_mcap(path)
    if scan.complete:
        return Repaired(path, "complete", None, "has its summary")
    found = scan.found
    if found is None:
        return _set_aside(path, "no MCAP header" if path.stat().st_size else "0 bytes")
    records, compression, lost = found
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    msgs = [r for r in records if isinstance(r, Message) and r.channel_id in channels]
    meta = [r for r in records if isinstance(r, Metadata)]
    steps_ch = next((c.id for c in channels.values() if c.topic == "/steps"), None)
    read_to = _last_step(msgs, steps_ch)
    if until is not None and read_to is not None and until < read_to:
        msgs = _cut(msgs, steps_ch, meta, until)
    last = _last_step(msgs, steps_ch)
    codec = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}.get(compression, CompressionType.NONE)
    tmp = path.with_name(path.name + ".repair")
    header = records[0]
    assert isinstance(header, Header)
    with tmp.open("wb") as f:
        w = Writer(f, compression=codec)
        w.start(profile=header.profile, library=header.library)
        sid = {old: w.register_schema(s.name, s.encoding, s.data) for old, s in schemas.items()}
        cid = {old: w.register_channel(c.topic, c.message_encoding, sid.get(c.schema_id, 0), dict(c.metadata))
               for old, c in channels.items()}
        for m in msgs:
            w.add_message(cid[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        for md in meta:
            if md.name != "status":
                w.add_metadata(md.name, dict(md.metadata))
        w.add_metadata("status", {"status": CUT_SHORT, "steps_in_file": "" if last is None else str(last),
                                  "messages": str(len(msgs)), "bytes_lost": str(lost),
                                  "repaired_by": "python -m pipeline.logs repair"})
        w.finish()  # type: ignore[no-untyped-call]
    tmp.replace(path)
    cut = f", cut from step {read_to} to end with the drive's .rrd" if last != read_to else ""
    return Repaired(path, "repaired", last, f"{len(msgs)} messages kept, {lost} bytes of the cut record "
                                            f"dropped{cut}")


def rerun_cli() -> str:
    """Path of the ``rerun`` command of this environment."""
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.is_file() else shutil.which("rerun")
    if not found:
        raise StageError("logs repair: the `rerun` command (rerun-sdk) is not installed")
    return found


def rrd_complete(path: Path) -> bool:
    """Whether ``rerun rrd verify`` accepts the file and it holds a recording (verify also passes
    a file cut inside its first frame, as "0 files verified")."""
    from rerun.chunk import RrdReader

    res = subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        return False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "RRD file has no footer": such a file is not complete
        try:
            return bool(RrdReader(str(path)).recordings())
        except RuntimeError:  # rerun's reader: "file too small to be an RRD", a bad first frame
            return False


#: The Rerun sink logs each block's path segment under this entity last: the last one a file
#: holds marks the end of its last whole block.
BLOCK_END = "/world/view/estimate/path/"


def _rrd_contents(path: Path) -> tuple[str, str, int | None, int | None, str]:
    """Application id, recording id, the last step of its last whole block, the last step of any
    row and the ``/run`` text of a recording."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "RRD file has no footer": expected here
        reader = RrdReader(str(path))
        entries = reader.recordings()
        if not entries:
            raise RuntimeError("the file holds no recording")
        entry = entries[0]
        last: int | None = None
        block_end: int | None = None
        text = ""
        for chunk in reader.stream(store=entry):
            batch = chunk.to_record_batch()
            if "step" in batch.schema.names and batch.num_rows:
                col = [v for v in batch.column("step").to_pylist() if v is not None]
                if col:
                    last = max(last or 0, int(max(col)))
                    if str(chunk.entity_path).startswith(BLOCK_END):
                        block_end = max(block_end or 0, int(max(col)))
            if str(chunk.entity_path) == "/run":
                names = [n for n in batch.schema.names if n.endswith(":text")]
                if names:
                    text = str(batch.column(names[0]).to_pylist()[-1][0])
    return entry.application_id, entry.recording_id, last if block_end is None else block_end, last, text


def _cut_rrd(path: Path, until: int, tmp_dir: Path) -> list[Path]:
    """``path`` cut after step ``until``, as two files to merge: its layout (blueprint) and its
    recording with every row after ``until`` dropped."""
    import pyarrow.compute as pc
    import rerun as rr
    from rerun.chunk import Chunk, RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "RRD file has no footer": expected here
        reader = RrdReader(str(path))
        entry = reader.recordings()[0]
        chunks, entities = [], set()
        for chunk in reader.stream(store=entry):
            entities.add(str(chunk.entity_path))
            batch = chunk.to_record_batch()
            if "step" in batch.schema.names and batch.num_rows:
                keep = pc.fill_null(pc.less_equal(batch.column("step"), until), True)
                if not pc.all(keep).as_py():
                    chunks += list(Chunk.from_record_batch(batch.filter(keep))) if pc.any(keep).as_py() else []
                    continue
            chunks.append(chunk)
    layout, recording = tmp_dir / "layout.rrd", tmp_dir / "recording.rrd"
    res = subprocess.run([rerun_cli(), "rrd", "filter", *(f"--drop-entity={e}" for e in sorted(entities)),
                          str(path), "-o", str(layout)], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise StageError(f"logs repair: could not cut {path}: rerun rrd filter said "
                         f"{((res.stderr or res.stdout).strip().splitlines() or ['no output'])[-1]}")
    with rr.RecordingStream(entry.application_id, recording_id=entry.recording_id) as rec:
        rec.save(recording)
        rec.send_chunks(chunks)
    return [layout, recording]


def _salvage_rrd(path: Path, tmp_dir: Path) -> Path:
    """A readable copy of a ``.rrd`` whose last frame was cut half-way (``rerun rrd filter
    --continue-on-error`` keeps every whole frame); ``path`` itself when nothing comes out."""
    salvaged = tmp_dir / f"{path.stem}.salvaged.rrd"
    subprocess.run([rerun_cli(), "rrd", "filter", "--continue-on-error", str(path), "-o", str(salvaged)],
                   capture_output=True, text=True, check=False)
    return salvaged if salvaged.is_file() and salvaged.stat().st_size else path


@dataclass(frozen=True)
class _RrdScan:
    """A ``.rrd`` read once: complete, or the readable copy (:func:`_salvage_rrd`, in the scan's
    folder) with its :func:`_rrd_contents`, or why nothing can be read."""

    complete: bool
    source: Path | None = None
    contents: tuple[str, str, int | None, int | None, str] | None = None
    unreadable: str = ""

    def last_step(self) -> int | None:
        """The last step of the last whole block (``None``: none, complete or unreadable)."""
        return self.contents[2] if self.contents is not None else None


def _scan_rrd(path: Path, tmp_dir: Path) -> _RrdScan:
    """Read ``path`` once; a salvaged copy is written into ``tmp_dir`` (it must outlive the scan's use)."""
    if not path.stat().st_size:
        return _RrdScan(False, unreadable="0 bytes")
    if rrd_complete(path):
        return _RrdScan(True)
    try:
        contents = _rrd_contents(path)
        return _RrdScan(False, path, contents)
    except RuntimeError:
        source = _salvage_rrd(path, tmp_dir)
    try:
        return _RrdScan(False, source, _rrd_contents(source))
    except RuntimeError as exc:  # rerun's reader: "file too small to be an RRD", a bad first frame
        return _RrdScan(False, source, unreadable=f"no recording can be read ({exc})")


def repair_rrd(path: Path, until: int | None = None, *, scan: _RrdScan | None = None) -> Repaired:
    """Complete a truncated ``.rrd`` and mark it ``cut short``.

    ``until``: keep nothing after this step (the step the drive's ``.mcap`` ends at). ``scan``:
    the file as :func:`_scan_rrd` read it (read here when not given).
    """
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp_dir:
        if scan is None:
            scan = _scan_rrd(path, Path(tmp_dir))
        if scan.complete:
            return Repaired(path, "complete", None, "passes rerun rrd verify")
        source = scan.source or path
        if scan.contents is None:
            reason = scan.unreadable
        else:
            app, rec_id, read_to, any_row, text = scan.contents
            last = until if until is not None and read_to is not None and until < read_to else read_to
            parts = [source] if last == any_row else _cut_rrd(source, last or 0, Path(tmp_dir))
            status = _status_rrd(app, rec_id, last or 0, text, Path(tmp_dir))
            merged = Path(tmp_dir) / "merged.rrd"
            res = subprocess.run([rerun_cli(), "rrd", "merge", *map(str, parts), str(status), "-o", str(merged)],
                                 capture_output=True, text=True, check=False)
            if res.returncode != 0 or not rrd_complete(merged):
                tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
                raise StageError(f"logs repair: could not complete {path}: rerun rrd merge said {tail[0]}")
            merged.replace(path)
            cut = f", cut from step {read_to} to end with the drive's .mcap" if last != read_to else (
                f", the part of the block after step {last} dropped" if last != any_row else "")
            salvaged = ", its cut last frame dropped" if source != path else ""
            return Repaired(path, "repaired", last,
                            f"merged with a '{CUT_SHORT}' status, recording {rec_id}{salvaged}{cut}")
    return _set_aside(path, reason)


def _status_rrd(app: str, rec_id: str, step: int, text: str, tmp_dir: Path) -> Path:
    """A small recording of the same id that sets ``/run`` to ``cut short`` and logs the cut."""
    import rerun as rr

    status = tmp_dir / "status.rrd"
    with rr.RecordingStream(app, recording_id=rec_id) as rec:
        rec.save(status)
        rec.set_log_time_enabled(False)
        note = f"run {CUT_SHORT}: the file ends at step {step} (repaired by python -m pipeline.logs repair)"
        body = text.replace("**status**: running", f"**status**: {CUT_SHORT}") if text else f"# MCAN run\n\n{note}"
        if "**status**: " + CUT_SHORT not in body:
            body += f"\n\n- **status**: {CUT_SHORT}"
        body += f"\n- **steps_in_file**: {step}"
        rec.log("/run", rr.TextDocument(body, media_type=rr.MediaType.MARKDOWN), static=True)
        rec.set_time("step", sequence=step)
        rec.log("/events", rr.TextLog(note, level="ERROR"))
    return status


def _set_aside(path: Path, why: str) -> Repaired:
    """Rename a log file with nothing to keep to ``<name>.empty``."""
    empty = path.with_name(path.name + ".empty")
    path.replace(empty)
    return Repaired(empty, "empty", None, f"{why}: nothing to keep, renamed from {path.name}")


def _killed_runs(folder: Path) -> list[tuple[Path, dict[str, object]]]:
    """The run folders under ``folder`` whose status says ``running`` while their process is gone.

    Raises
    ------
    StageError
        For a run whose process still runs (or may, on another host): its files are not touched.
    """
    killed = []
    for run in sorted({p.parent for p in folder.rglob(STATUS)}):
        status = read_status(run)
        if status is None or status.get("status") != "running":
            continue
        alive = process_alive(status)
        if alive is not False:
            where = "runs" if alive else f"may still run on host {status.get('host')}"
            raise StageError(f"logs repair: {run}: its run {where} (pid {status.get('pid')}); repair the files "
                             "once it has ended")
        killed.append((run, status))
    return killed


def _close_status(run: Path, status: dict[str, object]) -> Repaired:
    """Take the ``running`` status of a killed run to ``killed``, with the time of the repair."""
    when = datetime.now(UTC).isoformat(timespec="milliseconds")
    status.update(status="killed", repaired=when, error=status.get("error") or {
        "type": "Killed", "message": "the process ended without finishing its record (kill -9, power loss); "
                                     f"logs repaired at {when}"})
    write_text_atomic(run / STATUS, json.dumps(status, indent=2, default=str) + "\n")
    return Repaired(run / STATUS, "killed", None, f"status running -> killed (pid {status.get('pid')} is gone)")


def repair_run(folder: Path) -> list[Repaired]:
    """Repair every ``.mcap`` and ``.rrd`` under ``folder`` and close the status of a killed run in it."""
    if not folder.is_dir():
        raise StageError(f"logs repair: {folder} is not a folder")
    killed = _killed_runs(folder)  # before touching a file: a run that still runs is refused
    done = []
    for mcap_files, rrd_files in _by_drive(folder):  # each file is read once
        with tempfile.TemporaryDirectory(dir=(mcap_files or rrd_files)[0].parent) as tmp_dir:
            mcaps = {p: _scan_mcap(p) for p in mcap_files}
            rrds = {p: _scan_rrd(p, Path(tmp_dir)) for p in rrd_files}
            until = _common_end(mcaps, rrds)
            done += [repair_mcap(p, until, scan=scan) for p, scan in mcaps.items()]
            done += [repair_rrd(p, until, scan=scan) for p, scan in rrds.items()]
    done.sort(key=lambda r: (r.path.suffix != ".mcap", r.path))  # every .mcap, then every .rrd
    return done + [_close_status(run, status) for run, status in killed]


def _by_drive(folder: Path) -> list[tuple[list[Path], list[Path]]]:
    """The ``.mcap`` and ``.rrd`` files under ``folder``, grouped by the folder that holds them."""
    groups: dict[Path, tuple[list[Path], list[Path]]] = {}
    for path in sorted([*folder.rglob("*.mcap"), *folder.rglob("*.rrd")]):
        groups.setdefault(path.parent, ([], []))[path.suffix == ".rrd"].append(path)
    return list(groups.values())


def _common_end(mcaps: dict[Path, _McapScan], rrds: dict[Path, _RrdScan]) -> int | None:
    """When a drive's ``.mcap`` and ``.rrd`` (``run.mcap``, ``run.rrd``) both need a repair: the
    last step both hold (each is cut there, so the two files of a drive end at the same step)."""
    for path, mcap in mcaps.items():
        rrd = rrds.get(path.with_suffix(".rrd"))
        if rrd is None or mcap.complete or rrd.complete:
            continue
        a, b = mcap.last_step(), rrd.last_step()
        if a is not None and b is not None:
            return min(a, b)
    return None
