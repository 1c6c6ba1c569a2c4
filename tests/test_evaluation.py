"""cadp_gym.evaluation: the Wilson interval, the roll-out records and aggregates, JSON, table; the
command line over it (benchmarks.evaluate)."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from numpy.typing import NDArray

import cadp_gym  # noqa: F401  (registers the ids)
from benchmarks.evaluate import evaluate_agent, main
from cadp_gym.evaluation import (
    CONSTRAINTS,
    EpisodeRecord,
    EvaluationResult,
    evaluate,
    table,
    wilson_interval,
)
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig
from policies.agents import GreedyAgent

ENV = "CADP-Cluttered-v0"
TIMINGS = {"inference_ms_mean", "inference_ms_max", "inference_ms_median", "reset_ms"}


class StubPolicy:
    """A fixed small joint step; counts its calls."""

    def __init__(self) -> None:
        self.resets = 0
        self.acts = 0

    def reset(self, obs: dict[str, NDArray[Any]], info: dict[str, Any]) -> None:
        self.resets += 1

    def act(self, obs: dict[str, NDArray[Any]]) -> NDArray[np.float32]:
        self.acts += 1
        return np.full(7, 0.3, dtype=np.float32)


def _untimed(rec: EpisodeRecord) -> dict[str, Any]:
    return {k: v for k, v in dataclasses.asdict(rec).items() if k not in TIMINGS}


# ---------------------------------------------------------------------------------------------- Wilson
@pytest.mark.parametrize(
    ("k", "n", "lo", "hi"),
    [
        # the roots p of (k/n - p)^2 = z^2 p (1 - p) / n, z = 1.96, solved by hand (quadratic formula):
        # (1 + z^2/n) p^2 - (2 k/n + z^2/n) p + (k/n)^2 = 0
        (5, 10, 0.236590, 0.763410),  # 1.38416 p^2 - 1.38416 p + 0.25 = 0
        (0, 10, 0.0, 0.277540),  # p = 0.38416 / 1.38416
        (10, 10, 0.722460, 1.0),  # 1 - the above
        (1, 1, 0.206543, 1.0),  # 4.8416 p^2 - 5.8416 p + 1 = 0
        (3, 20, 0.052368, 0.360423),  # 1.19208 p^2 - 0.49208 p + 0.0225 = 0
    ],
)
def test_wilson_values(k: int, n: int, lo: float, hi: float) -> None:
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-6)


def test_wilson_edges() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert wilson_interval(0, 7)[0] == 0.0
    assert wilson_interval(7, 7)[1] == 1.0
    lo90, hi90 = wilson_interval(5, 10, z=1.645)
    lo95, hi95 = wilson_interval(5, 10)
    assert lo95 < lo90 < 0.5 < hi90 < hi95
    for k in range(0, 31):
        lo, hi = wilson_interval(k, 30)
        assert 0.0 <= lo <= k / 30 <= hi <= 1.0
    for bad in [(-1, 5), (6, 5), (0, -1)]:
        with pytest.raises(ValueError):
            wilson_interval(*bad)
    with pytest.raises(ValueError):
        wilson_interval(1, 2, z=0.0)


# ---------------------------------------------------------------------------------------------- evaluate
def test_stub_policy_records_and_determinism() -> None:
    policy = StubPolicy()
    res = evaluate(ENV, policy, 2, seed=3, max_steps=5)
    assert isinstance(res, EvaluationResult)
    assert (res.env_id, res.policy, res.wrapper, res.n_episodes) == (ENV, "StubPolicy", None, 2)
    assert policy.resets == 2 and policy.acts == 10
    assert [e.seed for e in res.episodes] == [3, 4]
    for e in res.episodes:
        assert e.steps == 5 and e.ended == "max_steps"
        assert set(e.violations) == set(CONSTRAINTS)
        assert e.any_violation == any(e.violations.values())
        assert e.interventions == 0 and e.fallbacks == 0 and not e.stopped_short
        assert not e.success and e.success_step is None and e.time_to_goal_s is None
        assert math.isfinite(e.min_distance) and e.min_distance > 0
        assert 0 <= e.inference_ms_mean <= e.inference_ms_max
        assert math.isfinite(e.tracking_error_cm) and 0 <= e.tracking_error_cm < 10
    assert res.decisions == 10 and res.intervention_rate == 0.0
    assert res.success.k == 0 and res.success.interval == wilson_interval(0, 2)
    assert math.isnan(res.time_to_goal_median_s)
    # layouts differ between seeds; the same seed gives the same records (but the timings)
    assert res.episodes[0].min_distance != res.episodes[1].min_distance
    again = evaluate(ENV, StubPolicy(), 2, seed=3, max_steps=5)
    assert [_untimed(e) for e in res.episodes] == [_untimed(e) for e in again.episodes]


def test_the_wrapper_is_named_however_the_env_was_wrapped() -> None:
    """An env that comes wrapped is named like one that ``evaluate`` wraps (the benchmarks wrap
    their envs themselves)."""
    from cadp_gym.evaluation import wrapper_name
    from cadp_gym.wrappers import CLFCBFQPFilter

    env = CADPSafetyWrapper(gym.make(ENV), WrapperConfig(controller="clf_cbf_qp"))
    res = evaluate(env, StubPolicy(), 1, max_steps=1)
    assert res.wrapper == "CADPSafetyWrapper(clf_cbf_qp)"
    assert "| CADPSafetyWrapper(clf_cbf_qp) |" in table([res])
    assert wrapper_name(gym.wrappers.TimeLimit(env, 5)) == "CADPSafetyWrapper(clf_cbf_qp)"  # through other wrappers
    assert wrapper_name(CLFCBFQPFilter(gym.make(ENV))) == "CLFCBFQPFilter"
    assert wrapper_name(gym.make(ENV)) is None
    assert evaluate(gym.make(ENV), StubPolicy(), 1, max_steps=1).wrapper is None


def test_wrapped_greedy_fills_cadp_counters() -> None:
    res = evaluate(
        ENV,
        GreedyAgent(),
        1,
        seed=0,
        wrapper=CADPSafetyWrapper,
        wrapper_kwargs={"config": WrapperConfig(controller="smc")},
        max_steps=10,
    )
    (e,) = res.episodes
    assert res.wrapper == "CADPSafetyWrapper(smc)" and res.policy == "GreedyAgent"
    assert e.steps == 10
    # seed 0: the greedy path runs at an obstacle; the wrapper steps in (checked against a hand roll-out)
    env = CADPSafetyWrapper(gym.make(ENV), WrapperConfig(controller="smc"))
    obs, info = env.reset(seed=0)
    agent = GreedyAgent()
    interventions = fallbacks = 0
    for _ in range(10):
        obs, _r, term, trunc, info = env.step(agent.act(obs))
        interventions += info["cadp"]["intervened"]
        fallbacks += info["cadp"]["fallback"] is not None
        if term or trunc:
            break
    env.close()
    assert (e.interventions, e.fallbacks) == (interventions, fallbacks)
    assert e.interventions >= 1
    assert res.intervention_rate == pytest.approx(e.interventions / 10)
    assert not e.any_violation and res.safety.k == 1


def test_greedy_episode_matches_a_hand_roll_out() -> None:
    """Every per-episode field against the same roll-out done by hand (seed 4: the greedy agent
    reaches the goal within 40 decisions, through contact)."""
    res = evaluate(ENV, GreedyAgent(), 1, seed=4, max_steps=40)
    (e,) = res.episodes
    env = gym.make(ENV)
    u: Any = env.unwrapped
    obs, info = env.reset(seed=4)
    agent = GreedyAgent()
    min_d = info["min_distance"]
    first = None
    counts = dict.fromkeys(CONSTRAINTS, 0)
    contact = 0
    track = []
    for t in range(40):
        obs, _r, term, trunc, info = env.step(agent.act(obs))
        for c, key in CONSTRAINTS.items():
            counts[c] += info[key] > 0
        contact += info["collision_steps"]
        min_d = min(min_d, info["min_distance"])
        if first is None and info["is_success"]:
            first = t
        track.append(np.linalg.norm(obs["ee_pos"] - tcp_position(u.reference_state[0])))
        if term or trunc:
            break
    env.close()
    assert e.steps == t + 1 and e.success_step == first
    assert e.success == (first is not None)
    if first is not None:
        assert e.time_to_goal_s == pytest.approx((first + 1) * 0.1)
        assert e.ended == "terminated" and res.time_to_goal_median_s == e.time_to_goal_s
    assert e.violations == counts and e.collisions == contact and e.min_distance == min_d
    assert e.tracking_error_cm == pytest.approx(100 * np.mean(track))
    assert e.interventions == 0 and e.fallbacks == 0


def test_env_instance_and_kwargs_error() -> None:
    env = gym.make(ENV)
    res = evaluate(env, StubPolicy(), 1, seed=1, max_steps=2)
    assert res.env_id == ENV and res.episodes[0].steps == 2
    env.step(np.zeros(7, np.float32))  # left open: still usable
    with pytest.raises(ValueError, match="env_kwargs"):
        evaluate(env, StubPolicy(), 1, env_kwargs={"delta_safe": 0.02})
    env.close()
    with pytest.raises(ValueError):
        evaluate(ENV, StubPolicy(), 0)
    with pytest.raises(ValueError):
        evaluate(ENV, StubPolicy(), 1, max_steps=0)


def test_env_kwargs_reach_the_env() -> None:
    res = evaluate(ENV, StubPolicy(), 1, env_kwargs={"policy_freq": 25}, max_steps=1)
    assert res.episodes[0].steps == 1
    with pytest.raises(TypeError, match="no_such_field"):
        evaluate(ENV, StubPolicy(), 1, env_kwargs={"no_such_field": 1}, max_steps=1)


def _fake(**kw: Any) -> EpisodeRecord:
    base: dict[str, Any] = {
        "seed": 0,
        "steps": 10,
        "success": False,
        "success_step": None,
        "time_to_goal_s": None,
        "violations": dict.fromkeys(CONSTRAINTS, 0),
        "collisions": 0,
        "any_violation": False,
        "min_distance": math.inf,
        "inference_ms_mean": 1.0,
        "inference_ms_max": 2.0,
        "tracking_error_cm": 0.5,
        "interventions": 0,
        "fallbacks": 0,
        "stopped_short": False,
        "truncation_reason": None,
        "ended": "truncated",
    }
    base.update(kw)
    return EpisodeRecord(**base)


def test_aggregates_of_known_records() -> None:
    eps = (
        _fake(success=True, success_step=4, time_to_goal_s=0.5, ended="terminated", min_distance=0.1),
        _fake(
            violations={**dict.fromkeys(CONSTRAINTS, 0), "collision": 2},
            any_violation=True,
            collisions=30,
            steps=30,
            inference_ms_mean=3.0,
            inference_ms_median=0.5,
            interventions=6,
        ),
        _fake(success=True, success_step=9, time_to_goal_s=1.0, ended="terminated", min_distance=0.3),
        _fake(stopped_short=True, fallbacks=10),
    )
    r = EvaluationResult("X", "P", None, 0, eps)
    assert r.success.k == 2 and r.success_rate == 0.5
    assert r.safety.k == 3 and r.violation["collision"].k == 1 and r.violation["torque"].k == 0
    assert r.stopped_short.k == 1
    assert r.collisions_mean == 7.5
    assert r.time_to_goal_median_s == pytest.approx(0.75)
    assert r.inference_ms_mean == pytest.approx((10 + 90 + 10 + 10) / 60)
    assert r.inference_ms_median == pytest.approx(0.5)  # the only episode with a median
    assert r.intervention_rate == pytest.approx(6 / 60)
    assert r.min_distance_mean == pytest.approx(0.2)  # the episodes without an obstacle (inf) left out
    d = json.loads(r.to_json())
    assert d["episodes"][1]["min_distance"] is None
    assert d["success"] == {"k": 2, "n": 4, "rate": 0.5, "lo": wilson_interval(2, 4)[0], "hi": wilson_interval(2, 4)[1]}


# ---------------------------------------------------------------------------------------------- output
def test_json_round_trip_and_table(tmp_path: Any) -> None:
    a = evaluate(ENV, StubPolicy(), 2, seed=0, max_steps=3)
    b = evaluate(ENV, StubPolicy(), 1, seed=5, max_steps=2)
    text = a.to_json(tmp_path / "a.json")
    d = json.loads(text)
    assert d == json.loads((tmp_path / "a.json").read_text())
    assert d == a.to_dict()
    assert d["n_episodes"] == 2 and len(d["episodes"]) == 2
    assert d["episodes"][0]["steps"] == 3 and d["episodes"][1]["seed"] == 1
    assert set(d["violation"]) == set(CONSTRAINTS)
    md = table([a, b])
    lines = md.splitlines()
    assert len(lines) == 2 + 2  # header, separator, one row per result
    assert lines[1].startswith("|---|")
    ncol = lines[0].count("|")
    assert all(line.count("|") == ncol for line in lines)
    assert "success %" in lines[0] and "tracking cm" in lines[0]
    assert lines[2].split("|")[1].strip() == ENV and lines[3].split("|")[4].strip() == "1"
    assert "0.0 [0.0-" in lines[2]


class _SlowFirstPlan(StubPolicy):
    """A planner whose first plan (its ``reset``) takes 30 ms and whose decisions are quick."""

    def reset(self, obs: dict[str, NDArray[Any]], info: dict[str, Any]) -> None:
        super().reset(obs, info)
        time.sleep(0.03)


def test_the_first_plan_is_timed_apart_from_the_decisions() -> None:
    """A planner's ``reset`` (its first plan) is in ``reset_ms`` and the table's "reset ms (median)"
    column; the per-decision inference figures leave it out."""
    r = evaluate(ENV, _SlowFirstPlan(), 2, seed=0, max_steps=2)
    assert all(e.reset_ms >= 30.0 for e in r.episodes) and r.reset_ms_median >= 30.0
    assert r.inference_ms_median < 30.0
    md = table([r]).splitlines()
    col = [c.strip() for c in md[0].split("|")].index("reset ms (median)")
    assert float(md[2].split("|")[col]) >= 30.0
    assert r.to_dict()["reset_ms_median"] == pytest.approx(r.reset_ms_median)


def test_cli(tmp_path: Any, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "--wrapped" in capsys.readouterr().out
    out = tmp_path / "out.json"
    assert main(["--env", ENV, "--agent", "greedy", "--episodes", "1", "--max-steps", "3", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    rows = [line for line in printed.splitlines() if line.startswith("| CADP-")]
    assert len(rows) == 1 and "GreedyAgent" in rows[0]
    d = json.loads(out.read_text())
    assert d["episodes"][0]["steps"] == 3 and d["wrapper"] is None
    wrapped = ["--agent", "random", "--episodes", "1", "--max-steps", "3", "--wrapped", "--controller", "nominal"]
    assert main(wrapped) == 0
    assert "CADPSafetyWrapper(nominal)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--controller", "smc"])  # needs --wrapped


@pytest.mark.parametrize("agent", ["greedy", "ppo"])
def test_evaluate_agent_in_chunks_gives_the_records_of_evaluate(agent: str) -> None:
    from cadp_gym.execution import LocalExecutor
    from policies.catalog import make_agent

    got = evaluate_agent(ENV, agent, 3, seed=4, controller="smc", max_steps=3, executor=LocalExecutor(), chunk=2)
    env = gym.make(ENV)
    ref = evaluate(env, make_agent(agent, env), 3, seed=4, wrapper=CADPSafetyWrapper, max_steps=3)
    env.close()
    assert [_untimed(e) for e in got.episodes] == [_untimed(e) for e in ref.episodes]
    assert [e.seed for e in got.episodes] == [4, 5, 6]
    assert got.wrapper == ref.wrapper == "CADPSafetyWrapper(smc)" and got.policy == ref.policy


@pytest.mark.parametrize(
    ("agent", "policy"),
    [
        (["--agent", "ppo"], "ppo:ppo_cluttered"),
        (["--agent", "expert"], "ExpertPlanner"),
        (["--agent", "path_diffusion"], "path_diffusion:cadp"),
        (["--agent", "path_diffusion", "--weights", "policies/path_diffusion/weights/cadp"], "path_diffusion:"),
        (["--agent", "diffusion", "--weights", "vanilla"], "diffusion:vanilla"),
    ],
)
def test_cli_offers_every_shipped_agent(
    agent: list[str], policy: str, tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out.json"
    assert main([*agent, "--episodes", "1", "--max-steps", "2", "--wrapped", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["policy"].startswith(policy) and d["wrapper"] == "CADPSafetyWrapper(smc)"
    assert d["episodes"][0]["steps"] == 2
    assert f"| {d['policy']} | CADPSafetyWrapper(smc) |" in capsys.readouterr().out


def test_cli_offers_every_controller(capsys: pytest.CaptureFixture[str]) -> None:
    from cadp_gym.wrappers import CONTROLLERS

    assert "unified_smc" in CONTROLLERS
    assert (
        main(["--agent", "greedy", "--episodes", "1", "--max-steps", "2", "--wrapped", "--controller", "unified_smc"])
        == 0
    )
    assert "CADPSafetyWrapper(unified_smc)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--agent", "greedy", "--weights", "cadp"])  # the greedy agent has no weights


def test_catalog_builds_agents_for_their_action_mode() -> None:
    from policies.catalog import AGENTS, make_agent

    assert set(AGENTS) == {"greedy", "random", "adversarial", "ppo", "expert", "path_diffusion", "diffusion"}
    with pytest.raises(ValueError, match="unknown agent 'sac'"):
        make_agent("sac", gym.make(ENV))
    with pytest.raises(ValueError, match="action_mode='chunk'"):
        make_agent("expert", gym.make(ENV))  # a joint_delta env
    with pytest.raises(ValueError, match="takes no weights"):
        make_agent("random", gym.make(ENV), weights="cadp")
    a, b = make_agent("random", gym.make(ENV), seed=3), make_agent("random", gym.make(ENV), seed=3)
    obs = {}
    np.testing.assert_array_equal(a.act(obs), b.act(obs))


def test_evaluation_imports_no_policy_package() -> None:
    import subprocess
    import sys

    code = "import sys, cadp_gym.evaluation, cadp_gym.wrappers\n"
    code += "print(sorted(m for m in sys.modules if m.startswith('policies')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_library_command_points_at_the_application() -> None:
    import subprocess
    import sys
    from pathlib import Path

    done = subprocess.run([sys.executable, "-m", "cadp_gym.evaluation", "--help"], capture_output=True, text=True)
    assert done.returncode == 2 and "python -m benchmarks.evaluate" in done.stderr  # a pointer, not a forward
    assert done.stdout == ""
    import cadp_gym.evaluation

    src = Path(cadp_gym.evaluation.__file__).read_text().splitlines()
    imports = [line for line in src if line.lstrip().startswith(("import ", "from "))]
    assert not [line for line in imports if "benchmarks" in line]  # no import of the application, even as a script
    assert not hasattr(cadp_gym.evaluation, "main")
