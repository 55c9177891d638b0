"""The attractor update against a slow reference written straight from the paper's equations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mcan.errors import ConfigError, NetworkCollapseError
from mcan.network import (
    bbox_of,
    decode_axis,
    excitation_kernel,
    init_activity,
    sheet_iterate_full,
    sheet_iterate_local,
    shift_bilinear,
)
from mcan.params import NetworkParams


def naive_iterate(x: np.ndarray, sx: float, sy: float, p: NetworkParams) -> np.ndarray:
    """Eq. 3-7 with explicit loops over neurons (obviously correct, slow)."""
    nr, nc = x.shape
    kx, ky = math.floor(sx), math.floor(sy)
    fx, fy = sx - kx, sy - ky
    # eq. 4: integer copy-and-shift with wraparound
    c = np.zeros_like(x)
    for i in range(nr):
        for j in range(nc):
            c[(i + ky) % nr, (j + kx) % nc] += x[i, j]
    # eq. 5, per axis: each cell keeps (1 - f) and hands f to its next neighbour
    cy = np.zeros_like(x)
    for i in range(nr):
        for j in range(nc):
            cy[i, j] += (1 - fy) * c[i, j]
            cy[(i + 1) % nr, j] += fy * c[i, j]
    cxy = np.zeros_like(x)
    for i in range(nr):
        for j in range(nc):
            cxy[i, j] += (1 - fx) * cy[i, j]
            cxy[i, (j + 1) % nc] += fx * cy[i, j]
    cf = p.gamma * cxy
    # eq. 6: every active neuron n excites its E-neighbourhood with a Gaussian scaled by W_n
    e_rad = p.excitation_radius
    eps = np.zeros_like(x)
    for i in range(nr):
        for j in range(nc):
            if cf[i, j] == 0:
                continue
            for di in range(-e_rad, e_rad + 1):
                for dj in range(-e_rad, e_rad + 1):
                    g = math.exp(-(di**2) / (2 * e_rad**2) - (dj**2) / (2 * e_rad**2))
                    eps[(i + di) % nr, (j + dj) % nc] += cf[i, j] * g
    total = x + cf + eps
    mu = p.phi * sum(total[i, j] for i in range(nr) for j in range(nc))  # eq. 7
    out = np.maximum(total - mu, 0.0)  # eq. 3, rectified
    return out / math.sqrt(float((out**2).sum()))


PARAMS = [
    NetworkParams(activation_radius=2, excitation_radius=1, gamma=0.5, phi=0.01, iterations=1),
    NetworkParams(activation_radius=3, excitation_radius=2, gamma=0.9, phi=0.003, iterations=2),
    NetworkParams(activation_radius=1, excitation_radius=3, gamma=0.1, phi=0.005, iterations=3),
]
SHIFTS = [(0.0, 0.0), (1.0, 0.0), (0.0, -2.0), (0.3, 0.0), (-0.45, 0.7), (2.6, -1.3), (-3.2, 4.9)]


@pytest.mark.parametrize("p", PARAMS)
@pytest.mark.parametrize(("sx", "sy"), SHIFTS)
def test_vectorised_and_local_match_naive(p: NetworkParams, sx: float, sy: float) -> None:
    x = init_activity((12, 14), (10, 1), p.activation_radius)  # near a corner: wraps both axes
    ref = naive_iterate(x, sx, sy, p)
    full = sheet_iterate_full(x, sx, sy, p)
    np.testing.assert_allclose(full, ref, rtol=0, atol=1e-12)
    loc = x.copy()
    bb = bbox_of(loc)
    k = excitation_kernel(p.excitation_radius)
    assert sheet_iterate_local(loc, bb, sx, sy, p.gamma, p.phi, k, k, np.zeros((4, 12, 14)))
    np.testing.assert_allclose(loc, ref, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(bb, bbox_of(loc))


def test_shift_conserves_mass_and_moves_integer_exactly() -> None:
    x = init_activity((20, 20), (5, 5), 3)
    np.testing.assert_allclose(shift_bilinear(x, 0.37, -1.8).sum(), x.sum(), rtol=1e-13)
    np.testing.assert_array_equal(shift_bilinear(x, 3.0, -2.0), np.roll(x, (-2, 3), axis=(0, 1)))


def test_local_update_equals_full_over_random_walks() -> None:
    """Bump-local update == full update over many random shifts, across every edge and corner."""
    rng = np.random.default_rng(1)
    for p in PARAMS:
        for n in (16, 40):
            x = init_activity((n, n), (int(rng.integers(n)), int(rng.integers(n))), p.activation_radius)
            ref = x.copy()
            bb = bbox_of(x)
            k = excitation_kernel(p.excitation_radius)
            work = np.zeros((4, n, n))
            for _ in range(150):
                sx, sy = rng.uniform(-3, 3, 2)
                ref = sheet_iterate_full(ref, sx, sy, p)
                assert sheet_iterate_local(x, bb, sx, sy, p.gamma, p.phi, k, k, work)
            np.testing.assert_allclose(x, ref, rtol=0, atol=1e-12)


def test_ring_local_matches_full() -> None:
    p = NetworkParams(activation_radius=4, excitation_radius=3, gamma=2.0, phi=0.01, iterations=2)
    x = init_activity((1, 360), (0, 358), 4)
    ref = x.copy()
    bb = bbox_of(x)
    rng = np.random.default_rng(2)
    for s in rng.uniform(-20, 20, 200):
        ref = sheet_iterate_full(ref, s, 0.0, p, ring=True)
        assert sheet_iterate_local(x, bb, s, 0.0, p.gamma, p.phi, np.ones(1), excitation_kernel(3),
                                   np.zeros((4, 1, 360)))
    np.testing.assert_allclose(x, ref, rtol=0, atol=1e-12)


def test_wide_bump_falls_back_to_full_update() -> None:
    # tiny inhibition: the bump spreads over the whole sheet; the window then wraps (full update)
    p = NetworkParams(activation_radius=3, excitation_radius=3, gamma=1.0, phi=1e-6, iterations=1)
    x = init_activity((16, 16), (8, 8), 3)
    ref = x.copy()
    bb = bbox_of(x)
    k = excitation_kernel(3)
    for _ in range(10):
        ref = sheet_iterate_full(ref, 0.4, 0.2, p)
        assert sheet_iterate_local(x, bb, 0.4, 0.2, p.gamma, p.phi, k, k, np.zeros((4, 16, 16)))
    assert bb[1] == 16 and bb[3] == 16
    np.testing.assert_allclose(x, ref, rtol=0, atol=1e-12)


def test_initialisation_follows_eq_1_2() -> None:
    x = init_activity((30, 30), (10, 20), 3)
    assert np.count_nonzero(x) == 7 * 7
    assert np.unravel_index(np.argmax(x), x.shape) == (10, 20)
    np.testing.assert_allclose(np.linalg.norm(x), 1.0)
    g = np.exp(-np.arange(-3, 4) ** 2 / 18.0)
    np.testing.assert_allclose(x[7:14, 17:24] / x[10, 20], np.outer(g, g), rtol=1e-12)


def test_decode_is_sub_neuron_and_circular() -> None:
    x = init_activity((50, 50), (0, 49), 3)  # straddles the corner
    assert decode_axis(x, 1) == pytest.approx(49.0, abs=1e-9)
    assert decode_axis(x, 0) == pytest.approx(0.0, abs=1e-9) or decode_axis(x, 0) == pytest.approx(50.0, abs=1e-9)
    y = 0.5 * x + 0.5 * np.roll(x, 1, axis=1)
    assert decode_axis(y, 1) % 50 == pytest.approx(49.5, abs=1e-9)


def test_collapse_is_an_error_not_nan() -> None:
    p = NetworkParams(activation_radius=2, excitation_radius=1, gamma=0.0, phi=0.5, iterations=1)
    x = init_activity((10, 10), (5, 5), 2)
    with pytest.raises(NetworkCollapseError):
        sheet_iterate_full(x, 0.0, 0.0, p)
    bb = bbox_of(x)
    before = x.copy()
    assert not sheet_iterate_local(x, bb, 0.0, 0.0, p.gamma, p.phi, np.ones(3), np.ones(3), np.zeros((4, 10, 10)))
    np.testing.assert_array_equal(x, before)


@pytest.mark.parametrize(
    ("field", "value"),
    [("activation_radius", 0), ("excitation_radius", 2.5), ("gamma", -0.1), ("phi", float("nan")),
     ("iterations", 0), ("gamma", "big")],
)
def test_parameter_out_of_range(field: str, value: object) -> None:
    kw = {"activation_radius": 3, "excitation_radius": 2, "gamma": 0.5, "phi": 1e-3, "iterations": 2, field: value}
    with pytest.raises(ConfigError, match=field):
        NetworkParams(**kw)  # type: ignore[arg-type]
