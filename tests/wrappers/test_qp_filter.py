"""CLFCBFQPFilter: the baseline's QP runs as the env's controller and its infeasibility is reported."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401
from cadp_gym.safety.clf_cbf_qp import CLFCBFQP
from cadp_gym.wrappers import CLFCBFQPFilter
from policies.agents import GreedyAgent


def test_the_qp_controls_the_env_and_reports_per_episode() -> None:
    env = CLFCBFQPFilter(gym.make("CADP-Cluttered-v0"), max_pairs=6)
    assert isinstance(env.unwrapped.controller, CLFCBFQP) and env.qp.m == 6
    agent = GreedyAgent()
    obs, info = env.reset(seed=3)
    agent.reset(obs, info)
    assert info["qp"]["ticks"] == 0
    ticks = env.unwrapped.config.ticks
    for k in range(1, 6):
        obs, *_, info = env.step(agent.act(obs))
        assert info["qp"]["ticks"] == k * ticks  # every control tick went through the QP
        assert 0 <= info["qp"]["infeasible"] <= info["qp"]["ticks"]
        assert (
            info["qp"]["status"] in ("solved", "primal infeasible", "dual infeasible", "maximum iterations reached")
            or info["qp"]["infeasible"] > 0
        )
    n_bad = info["qp"]["infeasible"]
    env.reset(seed=4)  # the unfinished episode is recorded at the next reset
    assert env.episodes == [(5 * ticks, n_bad)]
    env.close()


def test_the_qp_sees_the_scene() -> None:
    env = CLFCBFQPFilter(gym.make("CADP-Cluttered-v0"))
    env.reset(seed=0)
    bar = env.qp.barriers
    assert bar is not None and bar.field.n == len(env.unwrapped.scene.obstacles)
    np.testing.assert_array_equal(bar.limits.tau_max, env.unwrapped.safety_limits.tau_max)


def test_needs_a_cadp_env() -> None:
    with pytest.raises(TypeError, match="cadp_gym FR3 env"):
        CLFCBFQPFilter(gym.make("CartPole-v1"))


def test_qp_baseline_benchmark_short_run(tmp_path) -> None:
    import json

    from benchmarks.qp_baseline import main

    out = tmp_path / "qp"
    assert (
        main(
            [
                "--env",
                "CADP-Cluttered-v0",
                "--agents",
                "greedy",
                "--episodes",
                "1",
                "--max-steps",
                "5",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    rows = json.loads((out / "results.json").read_text())
    assert len(rows) == 1 and rows[0]["episodes"] == 1
    assert 0.0 <= rows[0]["infeasible_tick_rate"] <= 1.0
    assert "CADP-Cluttered-v0 | greedy" in (out / "results.md").read_text()
    prov = json.loads((out / "provenance.json").read_text())  # what made these rows
    assert "--max-steps" in prov["argv"] and set(prov["code"]) == {"cadp_gym", "git", "dirty"}
