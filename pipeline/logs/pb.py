"""Protobuf pieces of the MCAP log: two project messages and fast encoders for the bulky ones.

The pure-Python protobuf API builds one object per element, which for a 361-point line or a
500-pose path costs far more than the tracker step it describes. The encoders here write the
standard wire format directly (field numbers are read from the official descriptors, so they
cannot drift, except those of ``foxglove.Vector3``/``Point3``/``Quaternion`` and
``google.protobuf.Timestamp``, fixed for good); the tests decode every message with the official
classes. ``python bench/bench_pb.py`` (part of ``make bench``) checks that both give
equal messages and times them: a 500-pose path 10-14x, a block's 512 ``/tf`` messages
22-26x (:func:`stamped_messages`, one compiled pass) and a 361-point ring line 10-17x faster
than protobuf's classes (two runs on a shared 2-core machine; the ratios go to ``bench.json``
as ``pb_speedup_*``).

Project messages (schemas embedded in the MCAP, so Foxglove, Rerun and ``mcap_protobuf``
decode them without any generated code):

``mcan.StepBlock``
    Every per-step record of a segment of the run, as parallel packed arrays (one entry per
    pose): ``step``, ``log_time_ns``, ``v``, ``w`` (m/step, rad/step; NaN for the start pose),
    ``est_x``, ``est_y``, ``true_x``, ``true_y`` (m, local frame ``map``), ``est_heading``,
    ``true_heading`` (rad, counter-clockwise from east), ``error_m``, ``heading_error_rad``,
    ``scale_index`` (-1 for the start pose), ``wraps`` (per pose, per sheet: x then y).
``mcan.ActivityBlock``
    Every activity snapshot of a segment of the run, as parallel arrays: ``step`` (one entry
    per snapshot); per snapshot and sheet (snapshot-major: ``i * n_sheets + k``) a window that
    contains every non-zero cell, ``row0``, ``col0``, ``rows``, ``cols`` (sheet coordinates:
    rows = y, columns = x; the activity is exactly zero outside it). A window is cut on the
    torus: its cell ``(i, j)`` is the sheet's cell ``((row0 + i) mod N, (col0 + j) mod N)``, so
    a bump across an edge keeps a small window. ``data``: the windows' float32 values in that
    order, each row-major; ``ring``: ``ring_neurons`` float32 values per snapshot.
    :func:`pipeline.logs.mcap_sink.decode_activity_block` unpacks it.
"""

from __future__ import annotations

import functools
import itertools
import math
import struct
from collections.abc import Sequence
from typing import Any

import numba
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp

__all__ = [
    "ACTIVITY_FIELDS",
    "STEP_DTYPES",
    "STEP_FIELDS",
    "ActivityBlock",
    "StepBlockMsg",
    "field_bytes",
    "field_number",
    "packed",
    "planar_pose",
    "planar_poses",
    "points_blob",
    "poses_blob",
    "split_rows",
    "stamped_messages",
    "timestamp",
    "varint",
]

_F = descriptor_pb2.FieldDescriptorProto
STEP_FIELDS: tuple[tuple[str, int], ...] = (
    ("step", _F.TYPE_SFIXED64),
    ("log_time_ns", _F.TYPE_SFIXED64),
    ("v", _F.TYPE_DOUBLE),
    ("w", _F.TYPE_DOUBLE),
    ("est_x", _F.TYPE_DOUBLE),
    ("est_y", _F.TYPE_DOUBLE),
    ("est_heading", _F.TYPE_DOUBLE),
    ("true_x", _F.TYPE_DOUBLE),
    ("true_y", _F.TYPE_DOUBLE),
    ("true_heading", _F.TYPE_DOUBLE),
    ("error_m", _F.TYPE_DOUBLE),
    ("heading_error_rad", _F.TYPE_DOUBLE),
    ("scale_index", _F.TYPE_SFIXED32),
    ("wraps", _F.TYPE_SFIXED32),
)
#: Packed per-snapshot (``step``) and per-window fields of ``mcan.ActivityBlock``.
ACTIVITY_FIELDS: tuple[tuple[str, int], ...] = (
    ("step", _F.TYPE_SFIXED64),
    ("row0", _F.TYPE_SFIXED32),
    ("col0", _F.TYPE_SFIXED32),
    ("rows", _F.TYPE_SFIXED32),
    ("cols", _F.TYPE_SFIXED32),
)
#: numpy dtype of each packed field type (``mcan.StepBlock``, ``mcan.ActivityBlock``).
STEP_DTYPES = {
    _F.TYPE_SFIXED64: "<i8",
    _F.TYPE_DOUBLE: "<f8",
    _F.TYPE_SFIXED32: "<i4",
}


def _build_messages() -> tuple[type[Message], type[Message]]:
    fdp = descriptor_pb2.FileDescriptorProto(name="mcan/logs.proto", package="mcan", syntax="proto3")
    blk = fdp.message_type.add(name="StepBlock")
    blk.field.add(name="frame_id", number=1, type=_F.TYPE_STRING, label=_F.LABEL_OPTIONAL)
    blk.field.add(name="n_scales", number=2, type=_F.TYPE_INT32, label=_F.LABEL_OPTIONAL)
    for i, (name, typ) in enumerate(STEP_FIELDS):
        f = blk.field.add(name=name, number=10 + i, type=typ, label=_F.LABEL_REPEATED)
        f.options.packed = True
    act = fdp.message_type.add(name="ActivityBlock")
    act.field.add(name="n_sheets", number=1, type=_F.TYPE_INT32, label=_F.LABEL_OPTIONAL)
    act.field.add(name="ring_neurons", number=2, type=_F.TYPE_INT32, label=_F.LABEL_OPTIONAL)
    for i, (name, typ) in enumerate(ACTIVITY_FIELDS):
        f = act.field.add(name=name, number=10 + i, type=typ, label=_F.LABEL_REPEATED)
        f.options.packed = True
    act.field.add(name="data", number=20, type=_F.TYPE_BYTES, label=_F.LABEL_OPTIONAL)
    act.field.add(name="ring", number=21, type=_F.TYPE_BYTES, label=_F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    get = message_factory.GetMessageClass
    return get(pool.FindMessageTypeByName("mcan.StepBlock")), get(pool.FindMessageTypeByName("mcan.ActivityBlock"))


StepBlockMsg, ActivityBlock = _build_messages()


def field_number(msg: type[Message] | Message, name: str) -> int:
    """Field number of ``name`` in a protobuf message class."""
    return int(msg.DESCRIPTOR.fields_by_name[name].number)


def varint(n: int) -> bytes:
    """Protobuf base-128 varint of a non-negative integer."""
    if n < _SMALL:
        return _VARINTS[n]
    return _varint(n)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


_SMALL = 1 << 14
_VARINTS = [_varint(i) for i in range(_SMALL)]


def field_bytes(number: int, payload: bytes | memoryview) -> bytes:
    """A length-delimited field (wire type 2): sub-message, bytes or packed array (``payload``
    bytes or a 1-D byte ``memoryview``)."""
    return varint(number << 3 | 2) + varint(len(payload)) + payload


def packed(number: int, arr: np.ndarray, dtype: str) -> bytes:
    """A packed repeated fixed-width field (double, sfixed32/64) from a numpy array."""
    if arr.size == 0:
        return b""
    return field_bytes(number, np.ascontiguousarray(arr, dtype=dtype).tobytes())


@functools.lru_cache(maxsize=8)
def _record_dtype(k: int) -> np.dtype[Any]:
    """Packed layout of one sub-message of ``k`` double fields: tag, length, (tag, value) * k."""
    names, formats = ["tag", "len"], ["u1", "u1"]
    for i in range(k):
        names += [f"t{i}", f"v{i}"]
        formats += ["u1", "<f8"]
    return np.dtype({"names": names, "formats": formats})


@functools.lru_cache(maxsize=32)
def _record_template(field: int, tags: tuple[int, ...], n: int) -> np.ndarray:
    """``n`` records of :func:`_fixed_records` with their tags and lengths set (values zero)."""
    k = len(tags)
    assert field < 16 and 9 * k < 128
    rec = np.zeros(n, dtype=_record_dtype(k))
    rec["tag"] = field << 3 | 2
    rec["len"] = 9 * k
    for i, t in enumerate(tags):
        rec[f"t{i}"] = t << 3 | 1
    rec.flags.writeable = False
    return rec


def _fixed_records(field: int, tags: list[int], values: np.ndarray) -> bytes:
    """``len(values)`` sub-messages of ``len(tags)`` doubles each, as repeated field ``field``."""
    n, k = values.shape
    assert k == len(tags)
    rec = _record_template(field, tuple(tags), n).copy()
    for i in range(k):
        rec[f"v{i}"] = values[:, i]
    return rec.tobytes()


def points_blob(field: int, xyz: np.ndarray) -> bytes:
    """Repeated ``foxglove.Point3`` (x, y, z doubles) as field ``field`` of the enclosing message."""
    return _fixed_records(field, [1, 2, 3], np.asarray(xyz, dtype=np.float64))


_POSE = struct.Struct("<BB")


def poses_blob(field: int, x: np.ndarray, y: np.ndarray, heading: np.ndarray) -> bytes:
    """Repeated planar ``foxglove.Pose`` (position z = 0, yaw quaternion) as field ``field``."""
    n = x.size
    pos = np.column_stack((x, y, np.zeros(n)))
    half = 0.5 * np.asarray(heading, dtype=np.float64)
    ori = np.column_stack((np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)))
    p = 2 + 9 * 3
    pos_rec = np.frombuffer(_fixed_records(1, [1, 2, 3], pos), np.uint8).reshape(n, p)
    q = 2 + 9 * 4
    ori_rec = np.frombuffer(_fixed_records(2, [1, 2, 3, 4], ori), np.uint8).reshape(n, q)
    body = p + q
    assert body < 128
    head = np.frombuffer(_POSE.pack(field << 3 | 2, body), np.uint8)
    out = np.empty((n, 2 + body), np.uint8)
    out[:, :2] = head
    out[:, 2 : 2 + p] = pos_rec
    out[:, 2 + p :] = ori_rec
    return out.tobytes()


@functools.lru_cache(maxsize=4096)
def _seconds(sec: int) -> bytes:
    return b"\x08" + _varint(sec) if sec else b""  # google.protobuf.Timestamp.seconds = 1 (varint)


@functools.lru_cache(maxsize=4096)
def _nanos(nanos: int) -> bytes:
    return b"\x10" + _varint(nanos) if nanos else b""  # google.protobuf.Timestamp.nanos = 2 (varint)


def timestamp(number: int, ns: int) -> bytes:
    """Field ``number``: a ``google.protobuf.Timestamp`` of ``ns`` ns since the Unix epoch
    (``seconds`` = 1, ``nanos`` = 2; zero parts left out, as protobuf writes them)."""
    sec, nanos = divmod(int(ns), 1_000_000_000)
    if sec < 0:  # before 1970: a 10-byte varint, left to protobuf
        stamp = Timestamp()
        stamp.FromNanoseconds(int(ns))
        return field_bytes(number, stamp.SerializeToString())
    body = _seconds(sec) + _nanos(nanos)
    if number >= 16:
        return field_bytes(number, body)
    return bytes((number << 3 | 2, len(body))) + body  # a one-byte tag and length (body <= 12 bytes)


_PLANAR = struct.Struct("<BBBdBdBBBdBd")


def planar_pose(translation: int, rotation: int, x: float, y: float, heading: float) -> bytes:
    """A planar pose as two sub-message fields: ``translation`` (``foxglove.Vector3`` x, y; z = 0
    left out) and ``rotation`` (``foxglove.Quaternion`` about z: z = sin(h / 2), w = cos(h / 2);
    x = y = 0 left out). ``heading`` in rad, counter-clockwise from east."""
    half = 0.5 * heading
    return _PLANAR.pack(translation << 3 | 2, 18, 1 << 3 | 1, x, 2 << 3 | 1, y,
                        rotation << 3 | 2, 18, 3 << 3 | 1, math.sin(half), 4 << 3 | 1, math.cos(half))


#: One :func:`planar_pose` record (translation then rotation), as numpy lays it out.
_PLANAR_DTYPE = np.dtype({"names": ["tt", "tl", "xt", "x", "yt", "y", "rt", "rl", "zt", "z", "wt", "w"],
                          "formats": ["u1", "u1", "u1", "<f8", "u1", "<f8", "u1", "u1", "u1", "<f8", "u1", "<f8"]})
assert _PLANAR_DTYPE.itemsize == _PLANAR.size


def planar_poses(translation: int, rotation: int, x: np.ndarray, y: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """:func:`planar_pose` of every element, as an ``(n, 40)`` byte matrix (one row per pose)."""
    rec = np.empty(np.size(x), _PLANAR_DTYPE)
    rec["tt"], rec["tl"], rec["xt"], rec["yt"] = translation << 3 | 2, 18, 1 << 3 | 1, 2 << 3 | 1
    rec["rt"], rec["rl"], rec["zt"], rec["wt"] = rotation << 3 | 2, 18, 3 << 3 | 1, 4 << 3 | 1
    half = 0.5 * np.asarray(heading, dtype=np.float64)
    rec["x"], rec["y"], rec["z"], rec["w"] = x, y, np.sin(half), np.cos(half)
    return rec.view(np.uint8).reshape(-1, _PLANAR.size)


@numba.njit(cache=True, nogil=True)
def _put_varint(out: np.ndarray, p: int, tag: int, value: int) -> int:
    """Write field ``tag`` (one byte) and the varint of ``value`` (int64, two's complement as
    protobuf writes a negative int64) at ``out[p]``; the position after it."""
    out[p] = tag
    p += 1
    u = np.uint64(value)
    while u >= np.uint64(0x80):
        out[p] = np.uint8((u & np.uint64(0x7F)) | np.uint64(0x80))
        u >>= np.uint64(7)
        p += 1
    out[p] = np.uint8(u)
    return p + 1


@numba.njit(cache=True, nogil=True)
def _stamped(number: int, ns: np.ndarray, parts: Any, groups: np.ndarray, wrap: int,
             ) -> tuple[np.ndarray, np.ndarray]:
    """The bytes of :func:`stamped_messages`, one after the other, and where each message starts
    (``n + 1`` offsets)."""
    n, k = ns.size, groups.size - 1
    width = 0
    for q in range(len(parts)):
        width += parts[q].shape[1]
    out = np.empty(n * (width + k * 21), np.uint8)  # a stamp field is at most 19 bytes, a wrap 2
    offsets = np.empty(n + 1, np.int64)
    stamp = np.empty(24, np.uint8)
    p = 0
    for i in range(n):
        offsets[i] = p
        sec = ns[i] // 1_000_000_000  # floor: nanos >= 0 before 1970 too
        nanos = ns[i] - sec * 1_000_000_000
        m = 2
        if sec != 0:
            m = _put_varint(stamp, m, 0x08, sec)
        if nanos != 0:
            m = _put_varint(stamp, m, 0x10, nanos)
        stamp[0], stamp[1] = number << 3 | 2, m - 2
        for j in range(k):
            if wrap > 0:
                size = m
                for q in range(groups[j], groups[j + 1]):
                    size += parts[q].shape[1]
                if size >= 128:
                    raise ValueError("stamped_messages: a wrapped part of 128 bytes or more")
                out[p], out[p + 1] = wrap << 3 | 2, size
                p += 2
            for c in range(m):
                out[p + c] = stamp[c]
            p += m
            for q in range(groups[j], groups[j + 1]):
                part = parts[q]
                r = i if part.shape[0] > 1 else 0
                for c in range(part.shape[1]):
                    out[p + c] = part[r, c]
                p += part.shape[1]
    offsets[n] = p
    return out[:p], offsets


def stamped_messages(number: int, ns: np.ndarray, parts: Sequence[np.ndarray | bytes],
                     groups: Sequence[int] | None = None, wrap: int = 0) -> list[bytes]:
    """One message per element of ``ns`` (ns since the Unix epoch), encoded in one compiled pass.

    ``parts`` are byte matrices with a row per message, or ``bytes`` that every message holds.
    Message ``i`` is, for each group ``j`` of parts (``parts[groups[j]:groups[j + 1]]``; one
    group of all of them without ``groups``): the :func:`timestamp` field ``number`` of
    ``ns[i]``, then row ``i`` of each part of the group; with ``wrap`` > 0 each group is itself
    a sub-message field ``wrap`` (e.g. the ``transforms`` of a ``FrameTransforms``, a
    ``FrameTransform`` each). Field numbers < 16; a wrapped group is shorter than 128 bytes.
    """
    if not 0 < number < 16 or not 0 <= wrap < 16:
        raise ValueError(f"stamped_messages: field numbers must be below 16, got {number} and {wrap}")
    ns = np.asarray(ns, np.int64).reshape(-1)
    if ns.size == 0:  # a block whose steps hold no message time (e.g. thinned motion)
        return []
    mats = tuple(np.frombuffer(p, np.uint8).reshape(1, -1).copy() if isinstance(p, bytes)
                 else np.ascontiguousarray(p, dtype=np.uint8).reshape(ns.size, -1) for p in parts)
    cuts = np.array([0, len(mats)] if groups is None else groups, np.int64)
    buf, offsets = _stamped(number, ns, mats, cuts, wrap)
    data, at = buf.tobytes(), offsets.tolist()
    return [data[a:b] for a, b in itertools.pairwise(at)]


def split_rows(rows: np.ndarray) -> list[bytes]:
    """The rows of a byte matrix as separate ``bytes``."""
    buf, w = rows.tobytes(), rows.shape[1]
    return [buf[i : i + w] for i in range(0, len(buf), w)]
