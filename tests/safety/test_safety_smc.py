"""The sliding-mode controllers in closed loop with MuJoCo (benchmarks.smc_claims' simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.smc_claims import check_claims, simulate
from cadp_gym.safety.smc import SlidingModeController, SMCConfig
from cadp_gym.safety.unified_smc import UnifiedSlidingMode


@pytest.mark.parametrize("faults", [False, True])
def test_vector_smc_claims_hold(faults: bool) -> None:
    """Reaching within the bound, the barrier non-negative after reaching, exponential tracking to
    the boundary layer, with and without a bounded disturbance and a +20 % mass mismatch."""
    r = check_claims("smc", SlidingModeController(), faults)
    assert r["reaching_holds"] and r["safety_holds"] and r["tracking_holds"], r


def test_smc_output_respects_the_torque_limits() -> None:
    ctrl = SlidingModeController(SMCConfig(K=500.0))  # a gain that would ask for too much
    r = simulate(ctrl, duration=0.2, offset=0.3)
    from cadp_gym.robot import fr3

    assert np.all(np.abs(r["tau"]) <= fr3.TAU_MAX + 1e-9) and ctrl.saturated > 0


def test_smc_config_is_validated() -> None:
    with pytest.raises(ValueError):
        SMCConfig(Phi=0.0)


def test_unified_smc_runs_and_reports_its_sliding_variable() -> None:
    ctrl = UnifiedSlidingMode()
    r = simulate(ctrl, duration=0.2)
    assert np.all(np.isfinite(r["s"])) and np.all(np.isfinite(r["tau"]))
