"""The multiscale trajectory tracker (paper section III-B, III-C) and the single-scale baseline.

Per time step, with odometry ``v`` (m/step) and ``w`` (rad/step):

1. **Head direction** (III-C): the 360-neuron ring is shifted by ``w`` (in neurons,
   ``w * n / 2 pi``) and its heading decoded by circular mean.
2. **Scale selection** (III-B): the step goes to the sheet with the smallest scale ``s`` (m per
   neuron) such that ``|v| <= s``, or the largest sheet if ``|v|`` exceeds every scale. Only that
   sheet moves, by ``v / s`` neurons along the decoded heading; the others hold still. A
   reversing vehicle (``v < 0``, signed odometry) moves the bump backwards along the heading:
   the paper's velocity input (eq. 3) is a signed shift, so reversing needs no half turn, and
   the decoded heading stays the body's heading.
3. **Decoding and wraparound buffers**: the moved sheet's bump position is decoded per axis by
   circular mean (eq. 8). The wraparound buffer of each sheet and axis counts edge crossings by
   unwrapping the decoded motion (a jump of more than ``N / 2`` neurons is a wrap), so the
   position never resets when a bump crosses an edge.
4. **Position**: ``p = p0 + sum_k s_k (decoded_k + N wraps_k - decoded_k(0))``.

With ``compensate_gain`` the commanded shifts of ring and sheets are passed through the inverse
of each network's measured motion gain (:mod:`mcan.calibration`), so the bump moves by the
desired amount, and a sheet's displacement is first corrected for its measured start lag and
cross-axis drift (:func:`mcan.calibration.transient_xy`, state per sheet); the network dynamics
are those of the paper either way.

The single-scale baseline is the same tracker with one 200 x 200 sheet at 1 m per neuron.

:class:`Tracker` offers a streaming API (:meth:`Tracker.step`, one ``(v, w)`` at a time) and a
batch runner (:meth:`Tracker.run`); both execute the same compiled step function.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mcan.calibration import (
    GainTable,
    Transients,
    check_network,
    compensate,
    compensate_xy,
    measure_cross,
    measure_gain,
    measure_transients,
    settled_bump,
    transient_xy,
)
from mcan.drive import validate_velocities
from mcan.errors import ConfigError, NetworkCollapseError, TrajectoryError
from mcan.network import _decode_axis_window, bbox_of, excitation_kernel, sheet_iterate_local
from mcan.params import NetworkParams

FloatArray = NDArray[np.float64]


class InputRangeError(TrajectoryError):
    """Odometry outside the tracker's operating envelope (speed or turn per step too large)."""


__all__ = ["ActivityRecord", "InputRangeError", "Pose", "RecordedRun", "TrackResult", "Tracker", "TrackerBase",
           "TrackerConfig"]

#: Default parameters of the 2-D sheets and the head-direction ring (see conf/network/ for the
#: tuned sets and how they were produced).
DEFAULT_SHEET = NetworkParams(activation_radius=4, excitation_radius=2, gamma=0.5, phi=2e-3, iterations=2)
DEFAULT_RING = NetworkParams(activation_radius=4, excitation_radius=3, gamma=3.0, phi=5e-3, iterations=2)
#: Shifts (neurons/step) up to which the sheets' and the ring's gain tables are measured finely
#: (every 0.02 neurons/step, :func:`mcan.calibration.measure_gain`).
FINE_SHEET_SHIFT = 2.0
FINE_RING_SHIFT = 4.0


@dataclass(frozen=True)
class TrackerConfig:
    """Architecture of a tracker.

    Attributes
    ----------
    scales:
        Metres per neuron of each sheet, increasing (paper: 0.25, 1, 4, 16).
    size:
        Neurons per axis of each (square) sheet (paper: 100; single-scale baseline: 200).
    sheet, ring:
        Parameters of the sheets and of the head-direction ring.
    ring_neurons:
        Neurons of the head-direction ring (paper: 360, one per degree).
    compensate_gain:
        Invert each network's measured motion gain and make up for the sheets' start lag and
        cross-axis drift (see :mod:`mcan.calibration`).
    compensate_transients:
        With ``compensate_gain``, also make up for the start lag and the drift (their
        measurement costs about 0.4 s per new sheet parameter set; the tuner's genomes go
        without it, the tuned set is tracked with it).
    max_speed:
        Largest speed the tracker accepts (m/step); the sheets' gain is measured up to it
        (with a margin). Faster input is refused (:meth:`Tracker.check_input`), and so is
        input faster than :attr:`representable_speed` (the paper's single-scale baseline:
        99 m/step; the multiscale tracker: 784 m/step).
    max_turn:
        Largest heading change the tracker accepts (rad/step, at most pi); the ring's gain is
        measured up to it. Odometry derived from poses has heading spikes of up to pi while
        the vehicle stands nearly still, so the default covers the whole range.
    settle_iterations:
        Most updates at rest applied to the initial bumps before the first step (they stop
        earlier once the bump no longer changes).
    """

    scales: tuple[float, ...] = (0.25, 1.0, 4.0, 16.0)
    size: int = 100
    sheet: NetworkParams = field(default_factory=lambda: DEFAULT_SHEET)
    ring: NetworkParams = field(default_factory=lambda: DEFAULT_RING)
    ring_neurons: int = 360
    compensate_gain: bool = True
    compensate_transients: bool = True
    max_speed: float = 20.0
    max_turn: float = math.pi
    settle_iterations: int = 2000

    def __post_init__(self) -> None:
        scales = tuple(float(s) for s in self.scales)
        if not scales:
            raise ConfigError("tracker: scales must hold at least one scale (m per neuron)")
        if any(not math.isfinite(s) or s <= 0 for s in scales):
            raise ConfigError(f"tracker: every scale must be a positive number of metres per neuron, got {scales}")
        if any(b <= a for a, b in itertools.pairwise(scales)):
            raise ConfigError(f"tracker: scales must be strictly increasing, got {scales}")
        object.__setattr__(self, "scales", scales)
        for name, lo, hi in (("size", 8, 4096), ("ring_neurons", 16, 36000), ("settle_iterations", 0, 10000)):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or not lo <= val <= hi:
                raise ConfigError(f"tracker: {name} must be an integer in [{lo}, {hi}], got {val!r}")
        for name in ("sheet", "ring"):
            if not isinstance(getattr(self, name), NetworkParams):
                raise ConfigError(f"tracker: {name} must be NetworkParams, got {type(getattr(self, name)).__name__}")
        if 2 * self.sheet.excitation_radius + 1 > self.size:
            raise ConfigError(
                f"tracker: excitation radius {self.sheet.excitation_radius} too large for size {self.size}"
            )
        for name in ("max_speed", "max_turn"):
            val = getattr(self, name)
            if not (isinstance(val, int | float) and math.isfinite(val) and val > 0):
                raise ConfigError(f"tracker: {name} must be a positive number, got {val!r}")
        if self.max_turn > math.pi:
            raise ConfigError(f"tracker: max_turn must be at most pi rad/step (a half turn), got {self.max_turn!r}")

    @classmethod
    def multiscale(cls, **kw: Any) -> TrackerConfig:
        """The paper's MCAN: four 100 x 100 sheets at 0.25, 1, 4 and 16 m per neuron."""
        return cls(**{"scales": (0.25, 1.0, 4.0, 16.0), "size": 100, **kw})

    @classmethod
    def single_scale(cls, **kw: Any) -> TrackerConfig:
        """The paper's baseline: one 200 x 200 sheet at 1 m per neuron."""
        return cls(**{"scales": (1.0,), "size": 200, **kw})

    def with_params(self, *, sheet: NetworkParams | None = None, ring: NetworkParams | None = None) -> TrackerConfig:
        """A copy with other network parameters."""
        return replace(self, sheet=sheet or self.sheet, ring=ring or self.ring)

    @property
    def representable_speed(self) -> float:
        """Fastest speed (m/step) the largest sheet can represent: a shift of ``size / 2 - 1`` neurons.

        The wraparound decoding reads a jump of more than half the sheet as a move the other way
        (section III-B), so a shift of ``size / 2`` neurons per step is ambiguous; one neuron of
        margin keeps the decoded bump on the right side of it. A tracker that compensates the
        gain caps the *commanded* shift there, so its own limit (:attr:`Tracker.speed_limit`)
        is the displacement that command gives, somewhat lower.
        """
        return (self.size / 2 - 1) * self.scales[-1]

    @property
    def max_sheet_shift(self) -> float:
        """Largest shift (neurons/step) a sheet receives for speeds up to ``max_speed``.

        A sheet that is not the largest only moves while ``v <= s`` (at most 1 neuron/step);
        the largest takes every faster step, up to ``max_speed / s_max``.
        """
        largest = self.max_speed / self.scales[-1]
        return largest if len(self.scales) == 1 else max(largest, 1.0)


@dataclass(frozen=True)
class Pose:
    """Estimate after one step: position (m), heading (rad) and the sheet that moved."""

    x: float
    y: float
    heading: float
    scale_index: int


@dataclass(frozen=True)
class TrackResult:
    """Per-step estimates of a whole drive.

    Attributes
    ----------
    x, y, heading:
        Estimated pose, shape ``(T + 1,)``; index 0 is the start pose.
    scale_index:
        Index of the sheet that moved at each step, shape ``(T,)``.
    wraps:
        Wraparound buffers after each step, shape ``(T, n_scales, 2)`` (columns = x, rows = y).
    """

    x: FloatArray
    y: FloatArray
    heading: FloatArray
    scale_index: NDArray[np.int8]
    wraps: NDArray[np.int32]

    @property
    def xy(self) -> FloatArray:
        """Estimated positions, shape ``(T + 1, 2)``."""
        return np.column_stack((self.x, self.y))


@dataclass(frozen=True)
class ActivityRecord:
    """Activity of every network at snapshot steps, recorded inside the compiled loop.

    Attributes
    ----------
    steps:
        Steps completed (since the last reset) at each snapshot, shape ``(S,)``.
    ring:
        Ring activity per neuron, float32, shape ``(S, ring_neurons)``.
    windows:
        Per sheet a ``W x W`` window around its bump, float32, shape ``(S, n_scales, W, W)``
        (rows = y, columns = x; cut with wraparound where the bump crosses the sheet's edge).
    corners:
        Top-left cell ``(row, col)`` of each window in ``[0, N)``, shape ``(S, n_scales, 2)``;
        the window covers rows ``(row + i) mod N`` and columns ``(col + j) mod N``.
    boxes:
        Support box ``[row0, n_rows, col0, n_cols]`` of each sheet (neurons; activity is
        exactly zero outside it, circularly), shape ``(S, n_scales, 4)``.
    whole:
        For snapshots (by index) where some support box is larger than the window: every
        sheet whole, float32, shape ``(n_scales, N, N)``.
    """

    steps: NDArray[np.int64]
    ring: NDArray[np.float32]
    windows: NDArray[np.float32]
    corners: NDArray[np.int64]
    boxes: NDArray[np.int64]
    whole: dict[int, NDArray[np.float32]] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.steps.size)

    @staticmethod
    def empty(count: int, n_scales: int, ring_neurons: int, window: int, first_step: int, every: int) -> ActivityRecord:
        """Buffers for ``count`` snapshots at steps ``first_step, first_step + every, ...``."""
        return ActivityRecord(
            steps=first_step + every * np.arange(count, dtype=np.int64),
            ring=np.empty((count, ring_neurons), np.float32),
            windows=np.empty((count, n_scales, window, window), np.float32),
            corners=np.empty((count, n_scales, 2), np.int64),
            boxes=np.empty((count, n_scales, 4), np.int64),
        )

    def head(self, count: int) -> ActivityRecord:
        """The first ``count`` snapshots."""
        return ActivityRecord(self.steps[:count], self.ring[:count], self.windows[:count], self.corners[:count],
                              self.boxes[:count], {i: a for i, a in self.whole.items() if i < count})


@dataclass(frozen=True)
class RecordedRun:
    """Result of :meth:`Tracker.run_recorded`.

    Attributes
    ----------
    result:
        Estimates of the steps completed (all of them unless ``error`` is set).
    activity:
        The snapshots among those steps.
    error:
        The collapse that stopped the run early (``result`` then holds every step before the
        failed one), else ``None``.
    """

    result: TrackResult
    activity: ActivityRecord
    error: NetworkCollapseError | None = None


# --------------------------------------------------------------------------------------------
# compiled step
# --------------------------------------------------------------------------------------------
#: One-axis gain compensation (:func:`mcan.calibration.compensate`), used by the ring.
_compensate = compensate


@numba.njit(cache=True)
def _cut_window(sheet: FloatArray, bb: NDArray[np.int64], out: NDArray[np.float32],
                corner: NDArray[np.int64]) -> bool:
    """Copy the ``W x W`` window of ``sheet`` around its support box ``bb`` into ``out`` (float32).

    Per axis (rows, then columns; neurons), a support that does not cross the edge gets the
    window centred on it and clamped inside the sheet; one that crosses the edge gets the
    window centred on it, cut with wraparound on the torus. ``corner`` receives the window's
    top-left cell ``(row, col)`` in ``[0, N)``. Returns whether the support fits in the window
    (otherwise the window misses some active cells).
    """
    n = sheet.shape[0]
    win = out.shape[0]
    for axis in range(2):
        s0 = bb[2 * axis]
        ln = bb[2 * axis + 1]
        if s0 + ln <= n:
            corner[axis] = min(max(s0 - (win - ln) // 2, 0), n - win)
        else:
            corner[axis] = (s0 - (win - ln) // 2) % n
    r0 = corner[0]
    c0 = corner[1]
    if r0 + win <= n and c0 + win <= n:
        for i in range(win):
            for j in range(win):
                out[i, j] = sheet[r0 + i, c0 + j]
    else:
        for i in range(win):
            r = (r0 + i) % n
            for j in range(win):
                out[i, j] = sheet[r, (c0 + j) % n]
    return bool(bb[1] <= win and bb[3] <= win)


@numba.njit(cache=True, nogil=True)
def _run_steps(
    v: FloatArray, w: FloatArray, t0: int,
    ring_x: FloatArray, ring_bb: NDArray[np.int64], ring_kr: FloatArray, ring_kc: FloatArray,
    ring_gamma: float, ring_phi: float, ring_iters: int, ring_work: FloatArray,
    ring_tab_d: FloatArray, ring_tab_c: FloatArray,
    sheets: FloatArray, bbs: NDArray[np.int64], kern: FloatArray,
    gamma: float, phi: float, iters: int, work: FloatArray,
    tab_d: FloatArray, tab_c: FloatArray, cross: FloatArray, cross_step: float,
    lag: FloatArray, lag_step: float, build: float, relax: float, drift: FloatArray, drift_step: float,
    built: FloatArray,
    scales: FloatArray, dec: FloatArray, dec0: FloatArray, wraps: NDArray[np.int64],
    origin: FloatArray,
    out_x: FloatArray, out_y: FloatArray, out_h: FloatArray,
    out_scale: NDArray[np.int8], out_wraps: NDArray[np.int32],
    every: int, snap_ring: NDArray[np.float32], snap_win: NDArray[np.float32],
    snap_corner: NDArray[np.int64], snap_box: NDArray[np.int64],
) -> tuple[int, int]:
    """Run ``len(v)`` tracker steps; returns ``(status, step)``: status 0 = ok (step -1),
    1 = ring collapsed, 2 + k = sheet k collapsed (at 0-based ``step``), -1 = paused after
    ``step`` because a snapshot's bump outgrew its window (the caller reads the whole sheets).

    The moved sheet's displacement goes through its transients (:func:`mcan.calibration.transient_xy`,
    with ``built[k]`` its start lag built so far), then through the gain inverse.

    If ``every > 0``, a snapshot is recorded after each step that completes a multiple of
    ``every`` steps (counted from reset; slot 0 = the first after ``t0``): the ring activity,
    and per sheet a ``W x W`` window around its bump (:func:`_cut_window`), its corner and the
    support box, all read from the state after the step."""
    n_ring = ring_x.shape[1]
    n = sheets.shape[1]
    m = scales.size
    for t in range(v.size):
        # 1. head direction ring
        cmd = _compensate(w[t] * n_ring / (2.0 * math.pi), ring_tab_d, ring_tab_c) / ring_iters
        for _ in range(ring_iters):
            if not sheet_iterate_local(ring_x, ring_bb, cmd, 0.0, ring_gamma, ring_phi, ring_kr, ring_kc, ring_work):
                return 1, t0 + t
        ring_pos = _decode_axis_window(ring_x, ring_bb, 1)
        dh = (ring_pos - origin[3] + n_ring / 2.0) % n_ring - n_ring / 2.0
        heading = origin[2] + origin[4] + dh * 2.0 * math.pi / n_ring
        origin[4] += dh * 2.0 * math.pi / n_ring
        origin[3] = ring_pos
        # 2. scale selection
        k = m - 1
        for j in range(m):
            if abs(v[t]) <= scales[j]:
                k = j
                break
        # 3. move the selected sheet along the decoded heading (backwards when v < 0)
        d = v[t] / scales[k]
        dx, dy = transient_xy(d * math.cos(heading), d * math.sin(heading), dec[k, 0], dec[k, 1], built, k,
                              lag, lag_step, build, relax, drift, drift_step)
        cx, cy = compensate_xy(dx, dy, tab_d, tab_c, cross, cross_step)
        cx /= iters
        cy /= iters
        sheet = sheets[k]
        bb = bbs[k]
        for _ in range(iters):
            if not sheet_iterate_local(sheet, bb, cx, cy, gamma, phi, kern, kern, work):
                return 2 + k, t0 + t
        # 4. decode + wraparound buffers
        for axis in range(2):
            new = _decode_axis_window(sheet, bb, 1 - axis)  # axis 0 -> x (columns), 1 -> y (rows)
            delta = new - dec[k, axis]
            if delta > n / 2.0:
                wraps[k, axis] -= 1
            elif delta < -n / 2.0:
                wraps[k, axis] += 1
            dec[k, axis] = new
        px = origin[0]
        py = origin[1]
        for j in range(m):
            px += scales[j] * (dec[j, 0] + n * wraps[j, 0] - dec0[j, 0])
            py += scales[j] * (dec[j, 1] + n * wraps[j, 1] - dec0[j, 1])
        out_x[t] = px
        out_y[t] = py
        out_h[t] = heading
        out_scale[t] = k
        for j in range(m):
            out_wraps[t, j, 0] = wraps[j, 0]
            out_wraps[t, j, 1] = wraps[j, 1]
        # 5. snapshot (activity after the step)
        if every > 0 and (t0 + t + 1) % every == 0:
            slot = (t0 + t + 1) // every - t0 // every - 1
            for j in range(n_ring):
                snap_ring[slot, j] = ring_x[0, j]
            fits = True
            for j in range(m):
                for a in range(4):
                    snap_box[slot, j, a] = bbs[j, a]
                if not _cut_window(sheets[j], bbs[j], snap_win[slot, j], snap_corner[slot, j]):
                    fits = False
            if not fits:
                return -1, t0 + t
    return 0, -1


class TrackerBase:
    """State accessors and the streaming / batch drivers shared by :class:`Tracker` and
    :class:`mcan.authors.AuthorsTracker`.

    A subclass holds its state in ``_sheets`` (``(n_scales, N, N)``), ``_ring`` (the ring's
    activity, any shape holding ``ring_neurons`` values), ``_wraps`` (``(n_scales, 2)``), ``_t``
    (steps since the last reset), ``_pose`` and ``_m`` (number of sheets), and implements
    :meth:`check_input` (odometry in) and :meth:`_advance` (the compiled steps).
    """

    config: TrackerConfig
    _sheets: FloatArray
    _ring: FloatArray
    _wraps: NDArray[np.int64]
    _t: int
    _pose: Pose
    _m: int
    #: Name of the tracker in input errors.
    _what = "tracker"

    @property
    def steps_done(self) -> int:
        """Number of steps fed since the last reset."""
        return self._t

    @property
    def pose(self) -> Pose:
        """The current estimate."""
        return self._pose

    @property
    def sheet_activity(self) -> FloatArray:
        """Copy of the sheets' activity, shape ``(n_scales, N, N)`` (rows = y, columns = x)."""
        return self._sheets.copy()

    @property
    def ring_activity(self) -> FloatArray:
        """Copy of the head-direction ring's activity, shape ``(ring_neurons,)``."""
        return np.array(self._ring, dtype=np.float64).reshape(-1)

    @property
    def wraps(self) -> NDArray[np.int64]:
        """Wraparound buffers, shape ``(n_scales, 2)`` (x = columns, y = rows)."""
        return self._wraps.copy()

    def check_input(self, v: ArrayLike, w: ArrayLike, *, what: str = "tracker input",
                    first_step: int = 0) -> tuple[FloatArray, FloatArray]:
        """Check odometry (``v`` m/step, ``w`` rad/step); returns them as float64 arrays."""
        return validate_velocities(v, w, what=what)

    def _advance(self, v: FloatArray, w: FloatArray, out: dict[str, NDArray[Any]], offset: int) -> None:
        """Run the compiled steps on ``v, w``, writing outputs from ``offset`` (raises on a collapse)."""
        raise NotImplementedError

    @staticmethod
    def _buffers(t: int, m: int) -> dict[str, NDArray[Any]]:
        return {
            "x": np.empty(t), "y": np.empty(t), "h": np.empty(t),
            "scale": np.empty(t, dtype=np.int8), "wraps": np.empty((t, m, 2), dtype=np.int32),
        }

    @staticmethod
    def _pose_at(out: dict[str, NDArray[Any]], i: int) -> Pose:
        return Pose(float(out["x"][i]), float(out["y"][i]), float(out["h"][i]), int(out["scale"][i]))

    def step(self, v: float, w: float) -> Pose:
        """Feed one odometry sample (``v`` m/step, negative while reversing; ``w`` rad/step) and return
        the new estimate."""
        va, wa = self.check_input([v], [w], what=f"{self._what} step", first_step=self._t)
        out = self._buffers(1, self._m)
        self._advance(va, wa, out, 0)
        self._pose = self._pose_at(out, 0)
        return self._pose

    def run(
        self,
        v: ArrayLike,
        w: ArrayLike,
        *,
        snapshot_every: int = 0,
        on_snapshot: Callable[[int, Any], None] | None = None,
    ) -> TrackResult:
        """Track a whole drive from the current state.

        Parameters
        ----------
        v, w:
            Per-step speed (m/step, negative while reversing) and heading change (rad/step).
        snapshot_every:
            If > 0 and ``on_snapshot`` is given, call ``on_snapshot(t, tracker)`` after steps
            ``t = 0, k, 2k, ...`` (the tracker's activity properties then hold the state after
            step ``t``).

        Returns
        -------
        TrackResult
            Estimates with the pose before the first step at index 0.
        """
        va, wa = self.check_input(v, w, what=f"{self._what} input", first_step=self._t)
        t_total = va.size
        out = self._buffers(t_total, self._m)
        start = self._pose
        if snapshot_every > 0 and on_snapshot is not None:
            pos = 0
            for end in range(1, t_total + 1, int(snapshot_every)):  # snapshots after steps 0, k, 2k, ...
                self._advance(va[pos:end], wa[pos:end], out, pos)
                self._pose = self._pose_at(out, end - 1)
                on_snapshot(end - 1, self)
                pos = end
            if pos < t_total:
                self._advance(va[pos:], wa[pos:], out, pos)
        else:
            self._advance(va, wa, out, 0)
        self._pose = self._pose_at(out, t_total - 1)
        return self._result(start, out, t_total)

    @staticmethod
    def _result(start: Pose, out: dict[str, NDArray[Any]], count: int) -> TrackResult:
        """The first ``count`` steps of ``out`` after the start pose."""
        return TrackResult(
            x=np.concatenate(([start.x], out["x"][:count])),
            y=np.concatenate(([start.y], out["y"][:count])),
            heading=np.concatenate(([start.heading], out["h"][:count])),
            scale_index=out["scale"][:count],
            wraps=out["wraps"][:count],
        )


class Tracker(TrackerBase):
    """Streaming and batch trajectory tracker built from a :class:`TrackerConfig`.

    Parameters
    ----------
    config:
        Architecture and parameters.
    x0, y0, heading0:
        Start pose (m, m, rad), known to the tracker as in the paper's experiments.

    Operating envelope
    ------------------
    The tracker accepts signed speeds ``|v| <= speed_limit`` and turns ``|w| <= turn_limit``
    (:meth:`check_input`; :meth:`step` and :meth:`run` refuse anything else). ``turn_limit``
    is ``max_turn``: a ring that cannot follow it is refused when built. ``speed_limit`` is
    ``max_speed`` unless the measured motion gain shows that the largest sheet follows less
    (a sheet too small for the speed range); then it is that speed, and :attr:`envelope_note`
    says so. Within the envelope every commanded shift lies inside the measured gain table.

    Raises
    ------
    ConfigError
        When built, if a network cannot track: its bump collapses while settling, does not
        come to rest (oscillates, drifts, spreads), does not move with the commanded shift
        (gain below :data:`mcan.calibration.MIN_GAIN`, e.g. ``gamma = 0``), the ring cannot
        follow turns up to ``max_turn``, or a multiscale sheet cannot follow the one neuron per
        step the scale selection gives it.
    NetworkCollapseError
        If a network's activity dies out during :meth:`step`/:meth:`run` (the error carries
        the step index).
    """

    def __init__(self, config: TrackerConfig | None = None, *, x0: float = 0.0, y0: float = 0.0,
                 heading0: float = 0.0) -> None:
        self.config = config or TrackerConfig()
        cfg = self.config
        n, m = cfg.size, len(cfg.scales)
        self._scales = np.asarray(cfg.scales, dtype=np.float64)
        self._kern = excitation_kernel(cfg.sheet.excitation_radius)
        self._ring_kc = excitation_kernel(cfg.ring.excitation_radius)
        self._ring_kr = np.ones(1)
        self._work = np.zeros((4, n, n))
        self._ring_work = np.zeros((4, 1, cfg.ring_neurons))
        self.sheet_gain, self.ring_gain = self._measure_networks()
        #: The sheets' start lag and cross-axis drift, made up for with the gain (none without it).
        self.sheet_transients = (
            measure_transients(cfg.sheet, size=cfg.size, max_command=3.0 * cfg.max_sheet_shift,
                               fine_to=min(cfg.max_sheet_shift, FINE_SHEET_SHIFT))
            if cfg.compensate_gain and cfg.compensate_transients else Transients())
        self.speed_limit, self.turn_limit, self.envelope_note = self._envelope()
        # (displacement, command) tables handed to the compiled step, and the sheets' cross-axis
        # correction (cross, cross_step); size 1 means no compensation
        no = (np.zeros(1), np.zeros(1))
        sg = self.sheet_gain
        self._ring_table: tuple[FloatArray, FloatArray] = (
            (self.ring_gain.displacement, self.ring_gain.command) if cfg.compensate_gain else no)
        self._sheet_table: tuple[FloatArray, FloatArray, FloatArray, float] = (
            (sg.displacement, sg.command, sg.cross, sg.cross_step) if cfg.compensate_gain
            else (*no, np.ones((1, 1)), 0.0))
        self._sheet_base = settled_bump(cfg.sheet, (n, n), iterations=cfg.settle_iterations)
        self._sheet_base_bb = bbox_of(self._sheet_base)
        self._sheet_base_dec = np.array([_decode_axis_window(self._sheet_base, self._sheet_base_bb, 1),
                                         _decode_axis_window(self._sheet_base, self._sheet_base_bb, 0)])
        self._ring_base = settled_bump(cfg.ring, (1, cfg.ring_neurons), ring=True, iterations=cfg.settle_iterations)
        self._m = m
        # zero-size snapshot buffers of the compiled loop when no snapshots are recorded
        self._no_snaps = (np.zeros((0, cfg.ring_neurons), np.float32), np.zeros((0, m, 1, 1), np.float32),
                          np.zeros((0, m, 2), np.int64), np.zeros((0, m, 4), np.int64))
        self.reset(x0=x0, y0=y0, heading0=heading0)

    # ----------------------------------------------------------------------------------------
    def _measure_networks(self) -> tuple[GainTable, GainTable]:
        """Check both networks (:func:`~mcan.calibration.check_network`) and measure their gain."""
        cfg = self.config
        n_ring = cfg.ring_neurons
        # measured every 0.02 neurons/step where nearly all steps land, with the cross-axis
        # correction there (a sheet that is not the largest moves at most one neuron per step)
        sheet_gain = measure_cross(cfg.sheet, size=cfg.size, max_command=3.0 * cfg.max_sheet_shift,
                                   fine_to=min(cfg.max_sheet_shift, FINE_SHEET_SHIFT))
        # each iteration's share of the command stays below half the ring (no aliasing)
        ring_cap = cfg.ring.iterations * (n_ring / 2 - 1e-6)
        ring_gain = measure_gain(cfg.ring, ring=True, size=n_ring, n_commands=97,
                                 max_command=min(3.0 * cfg.max_turn * n_ring / (2 * math.pi), ring_cap),
                                 fine_to=FINE_RING_SHIFT)
        check_network(cfg.sheet, ring=False, size=cfg.size, gain=sheet_gain)
        check_network(cfg.ring, ring=True, size=n_ring, gain=ring_gain)
        return sheet_gain, ring_gain

    def _envelope(self) -> tuple[float, float, tuple[str, str]]:
        """``(speed_limit m/step, turn_limit rad/step, (speed note, turn note))`` from the config and the gain tables.

        A network follows shifts up to the end of its table: the largest measured displacement
        when the gain is compensated, the largest measured command otherwise. A ring that
        follows to within 0.01 neurons of half the ring follows every turn up to pi (a half
        turn either way is the same heading).

        Raises
        ------
        ConfigError
            If the ring follows less than ``max_turn``, or a multiscale sheet less than one
            neuron per step.
        """
        cfg = self.config
        comp = cfg.compensate_gain
        sheet_max = float(self.sheet_gain.displacement[-1] if comp else self.sheet_gain.command[-1])
        if len(cfg.scales) > 1 and sheet_max < 1.0:
            raise ConfigError(
                f"sheet network ({', '.join(f'{k}={v:g}' for k, v in cfg.sheet.to_dict().items())}): it follows at "
                f"most {sheet_max:.3g} neurons per step, but the scale selection moves the smaller sheets by up to 1"
            )
        n_ring = cfg.ring_neurons
        ring_max = float(self.ring_gain.displacement[-1] if comp else self.ring_gain.command[-1])
        ring_turn = math.pi if ring_max >= n_ring / 2 - 0.01 else ring_max * 2 * math.pi / n_ring
        if ring_turn < cfg.max_turn:
            raise ConfigError(
                f"ring network ({', '.join(f'{k}={v:g}' for k, v in cfg.ring.to_dict().items())}): it follows turns "
                f"of at most {ring_turn:.4g} rad/step, less than max_turn = {cfg.max_turn:.4g} rad/step"
            )
        # a command of half the sheet or more reads as a move the other way: cap it (with its displacement)
        cap = min(cfg.size / 2 - 1, float(self.sheet_gain.command[-1]))
        rep = float(np.interp(cap, self.sheet_gain.command, self.sheet_gain.displacement)) if comp else cap
        speed = min(cfg.max_speed, rep * cfg.scales[-1])
        if speed == cfg.max_speed:
            speed_note = f"max_speed = {cfg.max_speed:g}"
        elif rep < sheet_max or (not comp and rep == cfg.size / 2 - 1):
            speed_note = (f"the largest sheet, {cfg.size} neurons at {cfg.scales[-1]:g} m, represents at most "
                          f"{speed:.6g} m/step: a shift of half the sheet decodes as a move the other way; "
                          f"max_speed = {cfg.max_speed:g}")
        else:
            speed_note = f"the sheets follow at most {speed:.6g} m/step; max_speed = {cfg.max_speed:g}"
        return speed, cfg.max_turn, (speed_note, f"max_turn = {cfg.max_turn:.6g}")

    def check_input(self, v: ArrayLike, w: ArrayLike, *, what: str = "tracker input",
                    first_step: int = 0) -> tuple[FloatArray, FloatArray]:
        """Check odometry against the operating envelope; returns ``(v, w)`` as float64 arrays.

        Pure: the tracker's state is not touched.

        Parameters
        ----------
        v, w:
            Per-step speed (m/step) and heading change (rad/step).
        what:
            Name of the input (e.g. the drive), used in the message.
        first_step:
            Index of ``v[0]`` in the drive (for the step named in the message).

        Raises
        ------
        TrajectoryError
            For malformed input (see :func:`mcan.drive.validate_velocities`).
        InputRangeError
            At the first step with ``|v| > speed_limit`` or ``|w| > turn_limit``, naming the
            step, the value and the range.
        """
        va, wa = validate_velocities(v, w, what=what)
        fast = np.flatnonzero(np.abs(va) > self.speed_limit)
        if fast.size:
            i = int(fast[0])
            raise InputRangeError(
                f"{what}: step {first_step + i}: v = {va[i]:.6g} m/step is outside the tracker's speed range "
                f"[-{self.speed_limit:.6g}, {self.speed_limit:.6g}] m/step ({self.envelope_note[0]})"
            )
        sharp = np.flatnonzero(np.abs(wa) > self.turn_limit)
        if sharp.size:
            i = int(sharp[0])
            raise InputRangeError(
                f"{what}: step {first_step + i}: w = {wa[i]:.6g} rad/step is outside the tracker's turn range "
                f"[-{self.turn_limit:.6g}, {self.turn_limit:.6g}] rad/step ({self.envelope_note[1]})"
            )
        return va, wa

    def reset(self, *, x0: float = 0.0, y0: float = 0.0, heading0: float = 0.0) -> None:
        """Put every bump back at its start cell and the estimate at the given start pose."""
        cfg = self.config
        for name, val in (("x0", x0), ("y0", y0), ("heading0", heading0)):
            if not math.isfinite(val):
                raise TrajectoryError(f"tracker: start pose {name} = {val} is not finite")
        n_ring = cfg.ring_neurons
        # the ring bump starts at the neuron nearest to heading0; the offset is kept exactly
        shift = round(heading0 * n_ring / (2 * math.pi)) - n_ring // 2
        self._ring = np.roll(self._ring_base, shift, axis=1)
        self._ring_bb = bbox_of(self._ring)
        self._sheets = np.stack([self._sheet_base] * self._m)
        self._bbs = np.tile(self._sheet_base_bb, (self._m, 1))
        self._dec = np.tile(self._sheet_base_dec, (self._m, 1))
        self._dec0 = self._dec.copy()
        self._built = np.zeros(self._m)  # start lag built up per sheet (0: the shape at rest)
        self._wraps = np.zeros((self._m, 2), dtype=np.int64)
        ring_pos = _decode_axis_window(self._ring, self._ring_bb, 1)
        # origin = [x0, y0, heading0, last ring position, accumulated heading change]
        self._origin = np.array([x0, y0, heading0, ring_pos, 0.0])
        self._t = 0
        self._pose = Pose(float(x0), float(y0), float(heading0), 0)

    # ----------------------------------------------------------------------------------------
    def _call(self, v: FloatArray, w: FloatArray, out: dict[str, NDArray[Any]], offset: int,
              every: int = 0, rec: ActivityRecord | None = None, slot: int = 0) -> tuple[int, int]:
        """Run the compiled loop on ``v, w`` (outputs from ``offset``, snapshots into ``rec``
        from ``slot``); returns its ``(status, step)`` after counting the steps it completed."""
        cfg = self.config
        sl = slice(offset, offset + v.size)
        ring, win, corner, box = self._no_snaps if rec is None else (
            rec.ring[slot:], rec.windows[slot:], rec.corners[slot:], rec.boxes[slot:])
        sheet_d, sheet_c, cross, cross_step = self._sheet_table
        tr = self.sheet_transients
        status, step = _run_steps(
            v, w, self._t,
            self._ring, self._ring_bb, self._ring_kr, self._ring_kc,
            cfg.ring.gamma, cfg.ring.phi, cfg.ring.iterations, self._ring_work,
            *self._ring_table,
            self._sheets, self._bbs, self._kern, cfg.sheet.gamma, cfg.sheet.phi, cfg.sheet.iterations, self._work,
            sheet_d, sheet_c, cross, cross_step,
            tr.lag, tr.lag_step, tr.build, tr.relax, tr.drift, tr.drift_step, self._built,
            self._scales, self._dec, self._dec0, self._wraps, self._origin,
            out["x"][sl], out["y"][sl], out["h"][sl], out["scale"][sl], out["wraps"][sl],
            every, ring, win, corner, box,
        )
        self._t = step + 1 if status == -1 else self._t + v.size if status == 0 else step
        return int(status), int(step)

    def _collapse(self, status: int, step: int) -> NetworkCollapseError:
        cfg = self.config
        net = "ring" if status == 1 else f"sheet[{status - 2}] (scale {cfg.scales[status - 2]} m)"
        return NetworkCollapseError(
            f"the {net} activity collapsed (all zero or not finite) at step {step}", step=step, network=net
        )

    def _advance(self, v: FloatArray, w: FloatArray, out: dict[str, NDArray[Any]], offset: int) -> None:
        status, step = self._call(v, w, out, offset)
        if status != 0:
            raise self._collapse(status, step)

    def run_recorded(self, v: ArrayLike, w: ArrayLike, *, every: int, window: int) -> RecordedRun:
        """Track like :meth:`run` and record the activity inside the compiled loop.

        A snapshot is recorded after each step that completes a multiple of ``every`` steps
        since the last reset (the state before this call is not included: see
        :meth:`record_activity`). The estimates are bit-identical to :meth:`run`'s.

        Parameters
        ----------
        v, w:
            Per-step speed (m/step) and heading change (rad/step).
        every:
            Steps between two snapshots (>= 1).
        window:
            Side of the window cut around each bump (neurons, 1 to ``size``).

        Returns
        -------
        RecordedRun
            Estimates and snapshots. A network collapse does not raise here: it is returned
            as ``error`` with the steps before it (the tracker must then be reset).
        """
        cfg = self.config
        if not (isinstance(every, int) and every >= 1 and isinstance(window, int) and 1 <= window <= cfg.size):
            raise ConfigError(f"tracker: run_recorded needs every >= 1 and 1 <= window <= {cfg.size}, "
                              f"got every={every!r}, window={window!r}")
        va, wa = self.check_input(v, w, what="tracker input", first_step=self._t)
        t_start, t_total = self._t, va.size
        first = t_start // every
        rec = ActivityRecord.empty((t_start + t_total) // every - first, self._m, cfg.ring_neurons, window,
                                   (first + 1) * every, every)
        out = self._buffers(t_total, self._m)
        start = self._pose
        error: NetworkCollapseError | None = None
        done = 0
        while done < t_total:
            status, step = self._call(va[done:], wa[done:], out, done, every, rec, self._t // every - first)
            done = self._t - t_start
            if status == -1:  # a bump outgrew its window: keep this snapshot's sheets whole
                rec.whole[(step + 1) // every - first - 1] = self._sheets.astype(np.float32)
            elif status != 0:
                error = self._collapse(status, step)
                break
        if done:
            self._pose = self._pose_at(out, done - 1)
        count = (t_start + done) // every - first
        return RecordedRun(self._result(start, out, done), rec if count == len(rec) else rec.head(count), error)

    def record_activity(self, window: int) -> ActivityRecord:
        """One snapshot of the current state (as :meth:`run_recorded` records them)."""
        rec = ActivityRecord.empty(1, self._m, self.config.ring_neurons, window, self._t, 1)
        rec.ring[0] = self._ring[0]
        rec.boxes[0] = self._bbs
        fits = [_cut_window(self._sheets[k], self._bbs[k], rec.windows[0, k], rec.corners[0, k])
                for k in range(self._m)]
        if not all(fits):
            rec.whole[0] = self._sheets.astype(np.float32)
        return rec
