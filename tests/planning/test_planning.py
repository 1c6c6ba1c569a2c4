"""The planning module both planners share: its configs, the retiming's TOPP-RA evaluation, and
that it stands without either planner."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from cadp_gym.planning import GoalConfig, RetimeConfig, retime
from cadp_gym.safety.limits import SafetyLimits


def test_the_vectorised_trajectory_evaluation_equals_toppras_own() -> None:
    """``_evaluate`` reads TOPP-RA's constant-acceleration parametrisation with numpy: the same
    positions and velocities, bit for bit, at the grid's own times, between them, at the end
    and past it (a TOPP-RA release that changes its internals fails here, not in a table);
    ``_densify`` cuts each segment as the per-segment loop did."""
    rng = np.random.default_rng(3)
    lim = SafetyLimits()
    for _ in range(5):
        path = np.cumsum(rng.normal(scale=0.2, size=(6, 7)), axis=0)
        traj, duration, why = retime._retime(path, lim, RetimeConfig())
        assert why == "ok"
        ts = np.concatenate([traj._ts, rng.uniform(0.0, duration, 300), [duration, duration + 0.1]])
        for order in (0, 1):
            np.testing.assert_array_equal(retime._evaluate(traj, ts, order), traj(ts, order))
        dense = retime._densify(path, 0.05)
        step = np.linalg.norm(np.diff(dense, axis=0), axis=1)
        assert step.max() <= 0.05 + 1e-12 and np.all(step > 0)
        np.testing.assert_array_equal(dense[0], path[0])
        np.testing.assert_allclose(dense[-1], path[-1], atol=1e-12)


def test_the_configs_defaults_are_the_expert_planners() -> None:
    """The goal IK and the retiming keep the expert's settings by default: the path agent's goal
    configuration is the one that labelled the datasets."""
    from cadp_gym.envs.config import FR3EnvConfig
    from policies.expert import PlannerConfig

    expert = PlannerConfig()
    for cfg in (GoalConfig(), RetimeConfig()):
        for f in dataclasses.fields(cfg):
            assert getattr(cfg, f.name) == getattr(expert, f.name), f.name
    assert RetimeConfig().dt == FR3EnvConfig().dt


@pytest.mark.parametrize(
    "cls, bad",
    [
        (RetimeConfig, {"dt": 0.0}),
        (RetimeConfig, {"velocity_scale": 1.5}),
        (RetimeConfig, {"topp_grid_step": float("nan")}),
        (RetimeConfig, {"path_step": True}),
        (GoalConfig, {"strategy": "bridge"}),
        (GoalConfig, {"max_ik_seeds": 0}),
        (GoalConfig, {"ik_tolerance": 0.0}),
        (GoalConfig, {"joint_margin": -0.1}),
        (GoalConfig, {"clearance": float("inf")}),
        (GoalConfig, {"insertion_tilts": [8.0]}),
        (GoalConfig, {"seed": -1}),
    ],
)
def test_bad_settings_are_refused(cls: type, bad: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=cls.__name__):
        cls(**bad)


def test_the_planning_module_stands_without_the_planners() -> None:
    """The path agent's goal IK and retiming come from here, not from the OMPL expert: importing
    and using them loads neither ``policies`` nor OMPL."""
    code = (
        "import sys, numpy as np\n"
        "from cadp_gym.planning import goal_configuration, retime_path\n"
        "from cadp_gym.safety.limits import SafetyLimits\n"
        "from cadp_gym.scene import Scene\n"
        "q0 = np.array([0.0, 0.0, 0.0, -2.0, 0.0, 2.0, 0.8])\n"
        "q = goal_configuration(Scene([], 0.0), SafetyLimits(), q0, [0.5, 0.0, 0.4])\n"
        "plan, d = retime_path(np.stack([q0, q]), SafetyLimits())\n"
        "assert plan is not None and d > 0\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('policies', 'ompl', 'benchmarks')]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_path_agent_and_its_baselines_load_without_the_expert() -> None:
    """The CADP planner's inference path (agent, policy, baselines, PRESTO) imports nothing of
    the OMPL expert: it reads the goal IK and the retiming from ``cadp_gym.planning``."""
    code = (
        "import sys\n"
        "from policies.path_diffusion import PathDiffusionAgent, load_pretrained\n"
        "from policies.path_diffusion.baselines import BaselinePathAgent\n"
        "from policies.path_diffusion.presto import PrestoOptimiser\n"
        "bad = [m for m in sys.modules if m.startswith(('policies.expert', 'ompl'))]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
