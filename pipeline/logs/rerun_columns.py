"""Rerun component columns built as Arrow arrays straight from numpy.

Rerun's archetype ``columns()`` helpers validate and convert every argument in Python, which
for a block of a run costs more than the tracking it describes. The columns here carry the
same components (the descriptors and Arrow types are Rerun's own, read from the SDK once)
and go through the public :class:`rerun.ComponentColumn` API (chunks: :class:`rerun.chunk.Chunk`);
the tests read every one of them back with Rerun's reader.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr

__all__ = ["FLOAT_CHANNELS", "TimeColumn", "blobs", "column", "geo_strips", "image_formats", "latlon", "packed_blobs",
           "scalars", "strings", "strips", "time_columns", "vectors"]


def _type(batch: Any) -> pa.DataType:
    return batch.as_arrow_array().type


_VEC = {2: _type(rr.components.Position2DBatch([[0.0, 0.0]])), 3: _type(rr.components.Translation3DBatch([[0.0] * 3]))}
_BLOB = _type(rr.components.ImageBufferBatch([b"\0"]))
_STRIP = _type(rr.components.LineStrip2DBatch([[[0.0, 0.0], [1.0, 1.0]]]))
_LATLON = _type(rr.components.LatLonBatch([[0.0, 0.0]]))
_GEO_STRIP = _type(rr.components.GeoLineStringBatch([[[0.0, 0.0], [1.0, 1.0]]]))
#: Rerun's channel datatype name of each numpy float type of an image.
FLOAT_CHANNELS = {np.dtype(np.float16): "F16", np.dtype(np.float32): "F32"}


def _channel_code(name: str) -> int:
    fmt = rr.components.ImageFormat(width=1, height=1, channel_datatype=name)  # type: ignore[arg-type]
    return int(rr.components.ImageFormatBatch([fmt]).as_arrow_array().field("channel_datatype")[0].as_py())


_CHANNEL_CODES = {name: _channel_code(name) for name in FLOAT_CHANNELS.values()}
_FORMAT_TYPE = _type(rr.components.ImageFormatBatch([rr.components.ImageFormat(width=1, height=1,
                                                                             channel_datatype="F32")]))


class _Batch:
    """A ready Arrow array as Rerun's ``ComponentBatchLike``."""

    __slots__ = ("array", "descriptor")

    def __init__(self, descriptor: rr.ComponentDescriptor, array: pa.Array) -> None:
        self.descriptor, self.array = descriptor, array

    def component_descriptor(self) -> rr.ComponentDescriptor:
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _int32(values: np.ndarray) -> pa.Array:
    """An int32 numpy array as an Arrow array, without copying (a third of ``pa.array``'s cost)."""
    v = np.ascontiguousarray(values, dtype=np.int32)
    return pa.Array.from_buffers(pa.int32(), v.size, [None, pa.py_buffer(v)])


@functools.lru_cache(maxsize=64)
def _uniform_offsets(rows: int, width: int) -> pa.Array:
    return _int32(np.arange(rows + 1, dtype=np.int32) * width)


def column(descriptor: rr.ComponentDescriptor, array: pa.Array,
           lengths: int | Sequence[int] | np.ndarray | None = None) -> rr.ComponentColumn:
    """A column of ``array`` for ``descriptor`` (e.g. ``rr.Points2D.descriptor_positions()``):
    one row per element, rows of ``lengths`` elements each (an int), or of ``lengths[i]``
    elements."""
    if lengths is None or isinstance(lengths, int):
        width = 1 if lengths is None else lengths
        offsets = _uniform_offsets(len(array) // width if width else 0, width)
    else:
        at = np.zeros(len(lengths) + 1, np.int32)
        np.cumsum(lengths, out=at[1:])
        offsets = _int32(at)
    # Arrow offsets: ComponentColumn passes them on to pa.ListArray.from_arrays, which takes an
    # Arrow array as it is
    return rr.ComponentColumn(descriptor, _Batch(descriptor, array), offsets=offsets)


class TimeColumn:
    """A timeline's column (Rerun's ``TimeColumnLike``) of a ready Arrow array."""

    __slots__ = ("array", "name")

    def __init__(self, name: str, array: pa.Array) -> None:
        self.name, self.array = name, array

    def timeline_name(self) -> str:
        return self.name

    def as_arrow_array(self) -> pa.Array:
        return self.array


def time_columns(steps: np.ndarray, ns: np.ndarray) -> list[TimeColumn]:
    """The ``step`` (sequence) and ``time`` (timestamp, ns since the epoch) timelines of rows at
    ``steps`` and times ``ns``, as ``rr.TimeColumn("step", sequence=...)`` and
    ``rr.TimeColumn("time", timestamp=...)`` give them, without their conversions."""
    out = []
    for name, kind, values in (("step", pa.int64(), steps), ("time", pa.timestamp("ns"), ns)):
        v = np.ascontiguousarray(values, dtype=np.int64)
        out.append(TimeColumn(name, pa.Array.from_buffers(kind, v.size, [None, pa.py_buffer(v)])))
    return out


def vectors(values: np.ndarray) -> pa.Array:
    """``(n, 2)`` or ``(n, 3)`` values as Rerun float32 vectors (positions, translations, ...)."""
    v = np.ascontiguousarray(values, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), type=_VEC[v.shape[1]])


def scalars(values: np.ndarray) -> pa.Array:
    """Float64 scalars (``Scalars:scalars``)."""
    return pa.array(np.ascontiguousarray(values, dtype=np.float64).reshape(-1))


def strings(values: Sequence[str]) -> pa.Array:
    """UTF-8 strings (text, log levels)."""
    return pa.array(list(values), type=pa.string())


def blobs(arrays: Sequence[np.ndarray], dtype: Any) -> pa.Array:
    """Each array's bytes as ``dtype`` (an image buffer per element)."""
    flat = [np.ascontiguousarray(a, dtype=dtype).reshape(-1) for a in arrays]
    values = np.concatenate(flat) if flat else np.zeros(0, dtype)
    return packed_blobs(values, np.array([a.size for a in flat], np.int64))


def packed_blobs(values: np.ndarray, sizes: np.ndarray) -> pa.Array:
    """Image buffers of consecutive runs of ``values``: element ``i`` holds the next ``sizes[i]`` values' bytes."""
    offsets = np.zeros(len(sizes) + 1, np.int32)
    np.cumsum(np.asarray(sizes, np.int64) * values.itemsize, out=offsets[1:])
    data = np.ascontiguousarray(values).view(np.uint8)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(data), type=_BLOB)


def image_formats(shapes: Sequence[tuple[int, int]] | np.ndarray, dtype: Any) -> pa.Array:
    """``ImageFormat`` of single-channel images of ``(rows, cols)`` shapes and float ``dtype``."""
    code = _CHANNEL_CODES[FLOAT_CHANNELS[np.dtype(dtype)]]
    hw = np.asarray(shapes, dtype=np.uint32).reshape(-1, 2)
    n = hw.shape[0]
    none = pa.nulls(n, pa.uint8())
    children = [pa.array(hw[:, 1]), pa.array(hw[:, 0]), none, none, pa.array(np.full(n, code, np.uint8))]
    return pa.StructArray.from_arrays(children, fields=list(_FORMAT_TYPE))


def strips(points: Sequence[np.ndarray]) -> pa.Array:
    """2-D line strips (``LineStrips2D:strips``), one per element."""
    offsets = np.zeros(len(points) + 1, np.int32)
    np.cumsum([len(p) for p in points], out=offsets[1:])
    inner = vectors(np.concatenate(points) if points else np.zeros((0, 2), np.float32))
    return pa.ListArray.from_arrays(pa.array(offsets), inner, type=_STRIP)


def latlon(values: np.ndarray) -> pa.Array:
    """``(n, 2)`` latitude, longitude (degrees, WGS 84) as Rerun float64 ``LatLon`` positions."""
    v = np.ascontiguousarray(values, dtype=np.float64)
    return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), type=_LATLON)


def geo_strips(points: Sequence[np.ndarray]) -> pa.Array:
    """Geographic line strips (``GeoLineStrings:line_strings``) of ``(n, 2)`` latitude, longitude."""
    offsets = np.zeros(len(points) + 1, np.int32)
    np.cumsum([len(p) for p in points], out=offsets[1:])
    inner = latlon(np.concatenate(points) if points else np.zeros((0, 2)))
    return pa.ListArray.from_arrays(pa.array(offsets), inner, type=_GEO_STRIP)
