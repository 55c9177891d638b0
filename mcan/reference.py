"""Plain-numpy reference of the tracker: whole-array updates, a Python loop over steps.

It implements exactly the algorithm of :mod:`mcan.tracker` with :func:`mcan.network.sheet_iterate_full`
instead of the compiled bump-local kernel. It exists to check the fast tracker (tests compare
the two over whole drives) and as the plain-numpy baseline of the benchmarks; it is two
orders of magnitude slower.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from mcan.calibration import transient_xy
from mcan.network import decode_axis, sheet_iterate_full
from mcan.tracker import Tracker, TrackResult

__all__ = ["run_reference"]


def run_reference(tracker: Tracker, v: ArrayLike, w: ArrayLike) -> TrackResult:
    """Track ``(v, w)`` from ``tracker``'s current state with whole-array numpy updates.

    The tracker supplies the configuration, the measured gain tables and sheet transients (used
    when ``compensate_gain`` is set), the operating envelope and the start state; it is not advanced.
    """
    va, wa = tracker.check_input(v, w, what="reference tracker input")
    cfg = tracker.config
    ring_inv = tracker.ring_gain.inverse if cfg.compensate_gain else np.asarray
    n, n_ring = cfg.size, cfg.ring_neurons
    scales = np.asarray(cfg.scales)
    sheets = tracker.sheet_activity
    ring = tracker.ring_activity[None, :]
    dec = np.array([[decode_axis(s, 1), decode_axis(s, 0)] for s in sheets])
    dec0 = tracker._dec0.copy()
    wraps = tracker.wraps.astype(np.int64)
    built = tracker._built.copy()
    tr = tracker.sheet_transients
    x0, y0, h0, ring_pos, acc = tracker._origin
    out_x, out_y, out_h = [tracker.pose.x], [tracker.pose.y], [tracker.pose.heading]
    out_s, out_w = [], []
    for t in range(va.size):
        cmd = float(ring_inv(wa[t] * n_ring / (2 * math.pi))) / cfg.ring.iterations
        for _ in range(cfg.ring.iterations):
            ring = sheet_iterate_full(ring, cmd, 0.0, cfg.ring, ring=True)
        new_ring = decode_axis(ring, 1)
        dh = (new_ring - ring_pos + n_ring / 2) % n_ring - n_ring / 2
        acc += dh * 2 * math.pi / n_ring
        ring_pos = new_ring
        heading = h0 + acc
        speed = abs(va[t])
        k = int(np.searchsorted(scales, speed, side="left")) if speed <= scales[-1] else scales.size - 1
        d = va[t] / scales[k]
        if cfg.compensate_gain:
            dx, dy = transient_xy(d * math.cos(heading), d * math.sin(heading), dec[k, 0], dec[k, 1], built, k,
                                  tr.lag, tr.lag_step, tr.build, tr.relax, tr.drift, tr.drift_step)
            cx, cy = tracker.sheet_gain.inverse_xy(dx, dy)
        else:
            cx, cy = d * math.cos(heading), d * math.sin(heading)
        cx /= cfg.sheet.iterations
        cy /= cfg.sheet.iterations
        for _ in range(cfg.sheet.iterations):
            sheets[k] = sheet_iterate_full(sheets[k], cx, cy, cfg.sheet)
        for axis in range(2):
            new = decode_axis(sheets[k], 1 - axis)
            delta = new - dec[k, axis]
            if delta > n / 2:
                wraps[k, axis] -= 1
            elif delta < -n / 2:
                wraps[k, axis] += 1
            dec[k, axis] = new
        pos = (scales[:, None] * (dec + n * wraps - dec0)).sum(axis=0)
        out_x.append(x0 + pos[0])
        out_y.append(y0 + pos[1])
        out_h.append(heading)
        out_s.append(k)
        out_w.append(wraps.copy())
    return TrackResult(
        x=np.asarray(out_x), y=np.asarray(out_y), heading=np.asarray(out_h),
        scale_index=np.asarray(out_s, dtype=np.int8), wraps=np.asarray(out_w, dtype=np.int32),
    )
