"""Compiled kernels against the numpy code they replaced: the same bits, not just close.

The wrapper's decisions must not depend on which of the two ran (the 8,000-episode safety rows
were made with one of them), so these compare with ``array_equal``.
"""

from __future__ import annotations

import numpy as np
import pytest

from cadp_gym.safety._jit import position_estimate
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.segments import (
    shape_segments,
    shape_segments_reference,
    stop_segments,
    stop_segments_reference,
)

LIM = SafetyLimits()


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
            shape_segments_reference(q0, v0, q1, v_lim, LIM.qd_max, LIM.a_max, dt),
            strict=True,
        ):
            np.testing.assert_array_equal(got, want)
        stops, n = stop_segments(q0, v0, LIM.a_max, dt, LIM.q_min, LIM.q_max)
        ref_stops, ref_n = stop_segments_reference(q0, v0, LIM.a_max, dt, LIM.q_min, LIM.q_max)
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
