"""Compiled kernels against the numpy code they replaced: the same bits, not just close.

The wrapper's decisions must not depend on which of the two ran (the 8,000-episode safety rows
were made with one of them), so these compare with ``array_equal``.
"""

from __future__ import annotations

import numpy as np
import pytest

from cadp_gym.safety._jit import position_estimate
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.segments import shape_segments, stop_segments

LIM = SafetyLimits()


def _shape_numpy(q0: np.ndarray, v0: np.ndarray, q1: np.ndarray, v_lim: np.ndarray, dt: float) -> tuple:
    v_des = (q1 - q0) / dt
    v_lim = v_lim * (1.0 - 1e-6)
    k_joint = np.max(np.abs(v_des) / (LIM.qd_max * (1.0 - 1e-6)), axis=1)
    k = np.maximum(np.maximum(np.linalg.norm(v_des, axis=1) / v_lim, k_joint), 1.0)
    dv = v_des / k[:, None] - v0
    k_a = np.maximum(np.max(np.abs(dv), axis=1) / (LIM.a_max * (1.0 - 1e-6) * dt), 1.0)
    v1 = v0 + dv / k_a[:, None]
    return q0 + 0.5 * (v0 + v1) * dt, v1


def _stop_numpy(q: np.ndarray, v: np.ndarray, dt: float) -> tuple:
    t_stop = np.max(np.abs(v), axis=1) / LIM.a_max
    n = np.maximum(1, np.ceil(t_stop / dt).astype(np.intp)) + 1
    t = dt * np.arange(1, int(n.max()) + 1)
    moving = t_stop > 0
    ts = np.where(moving, t_stop, 1.0)[:, None, None]
    tc = np.minimum(t[None, :, None], np.where(moving, t_stop, 0.0)[:, None, None])
    qs = np.clip(q[:, None] + v[:, None] * (tc - tc**2 / (2 * ts)), LIM.q_min, LIM.q_max)
    vs = v[:, None] * np.clip(1.0 - t[None, :, None] / ts, 0.0, 1.0)
    vs[~moving] = 0.0
    return np.stack([qs, vs], axis=2), n


@pytest.mark.parametrize("dt", [0.04, 0.1])
def test_segment_shaping_and_stops_equal_the_numpy_formulas(dt: float) -> None:
    rng = np.random.default_rng(int(dt * 100))
    for trial in range(200):
        B = int(rng.integers(1, 40))
        q0 = rng.uniform(LIM.q_min, LIM.q_max, (B, 7))
        v0 = rng.normal(0.0, rng.uniform(0.01, 3.0), (B, 7))
        v0[0] = 0.0 if trial % 3 == 0 else v0[0]  # at rest: a stop of one waypoint
        q1 = q0 + rng.normal(0.0, rng.uniform(1e-3, 0.5), (B, 7))
        v_lim = rng.uniform(0.05, 2.0, B)
        for got, want in zip(
            shape_segments(q0, v0, q1, v_lim, LIM.qd_max, LIM.a_max, dt),
            _shape_numpy(q0, v0, q1, v_lim, dt),
            strict=True,
        ):
            np.testing.assert_array_equal(got, want)
        stops, n = stop_segments(q0, v0, LIM.a_max, dt, LIM.q_min, LIM.q_max)
        ref_stops, ref_n = _stop_numpy(q0, v0, dt)
        np.testing.assert_array_equal(n, ref_n)
        np.testing.assert_array_equal(stops, ref_stops)
        assert np.all(stops[:, :, 0] >= LIM.q_min) and np.all(stops[:, :, 0] <= LIM.q_max)


def test_position_estimate_equals_the_numpy_formula() -> None:
    rng = np.random.default_rng(9)
    for _ in range(100):
        q_hat, qd_prev, qd, q = rng.normal(size=(4, 7))
        a, dt = float(rng.uniform(0, 1)), 0.004
        want = a * (q_hat + 0.5 * dt * (qd_prev + qd)) + (1.0 - a) * q
        np.testing.assert_array_equal(position_estimate(q_hat, qd_prev, qd, q, a, dt), want)


def test_report_reductions_equal_the_numpy_formulas_with_nan_and_inf() -> None:
    from cadp_gym.safety._jit import report_reductions

    rng = np.random.default_rng(5)
    for trial in range(200):
        B, T, k = int(rng.integers(0, 5)), int(rng.integers(1, 30)), 0
        k = int(rng.integers(0, T))
        bars = [rng.normal(0.5, 1.0, (B, T)) for _ in range(4)]
        qdd = rng.normal(0, 5, (B, T, 7))
        finite = rng.random((B, T)) > 0.1
        if B and trial % 4 == 0:  # NaN and infinities where a barrier or an acceleration is undefined
            bars[trial % 3][0, T // 2] = np.nan
            bars[3][-1, 0] = -np.inf
            qdd[0, -1, 3] = np.nan
        mb = np.where(finite, np.minimum.reduce(bars), -np.inf)
        checked = np.zeros((B, T), bool)
        checked[:, k:] = True
        unsafe = checked & ~(mb >= 0)
        safe = ~unsafe.any(axis=1)
        first = np.where(safe, -1, np.argmax(unsafe, axis=1))
        acc = np.abs(qdd[:, k:]).max(axis=(1, 2), initial=0.0)
        got = report_reductions(*bars, finite, qdd, k)
        for g, w in zip(got, (mb, unsafe, safe, first, acc), strict=True):
            np.testing.assert_array_equal(g, w)
