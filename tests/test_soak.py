"""The soak (benchmarks.soak): its plan of fresh seeds, the upper bound, the tables from fixed records."""

from __future__ import annotations

import math

import pytest

from benchmarks.soak import FAULTS, SOAK_SEED, markdown, plan, seed_of, summary, upper_bound
from cadp_gym.evaluation import CONSTRAINTS
from cadp_gym.registration import ENV_IDS
from policies.expert.collect import TRAINING_SEED


def test_the_plan_splits_the_episodes_and_its_seeds_are_fresh() -> None:
    keys = plan("cadp", 10_000, 0.2)
    assert len(keys) == len(set(keys)) == 10_000
    assert sum(k[1] == "none" for k in keys) == 8000 and {k[1] for k in keys} == set(FAULTS)
    per_cell = {(f, e): sum(k[1] == f and k[2] == e for k in keys) for f in FAULTS for e in ENV_IDS}
    assert all(n == 2000 for (f, _), n in per_cell.items() if f == "none")
    assert all(n == 125 for (f, _), n in per_cell.items() if f != "none")
    seeds = [k[3] for k in keys]
    assert len(set(seeds)) == len(seeds) and min(seeds) == SOAK_SEED
    # none of the benchmarks' (0-9,999), the demonstrations' (100,000+) or RL training's (200,000 + 10^6 i)
    assert min(seeds) > 6 * 1_000_000 + 200_000 > TRAINING_SEED
    # a larger soak keeps the episodes of a smaller one
    assert set(plan("cadp", 400, 0.2)) <= set(plan("cadp", 800, 0.2))
    assert seed_of("none", ENV_IDS[1], 3) == SOAK_SEED + 100_000 + 3
    with pytest.raises(ValueError):
        plan("cadp", 0, 0.2)


def test_upper_bound_is_clopper_pearson() -> None:
    assert upper_bound(0, 10_000) == pytest.approx(1 - 0.05**1e-4)
    assert 2.995e-4 < upper_bound(0, 10_000) < 2.996e-4  # 0.030 %, about 3 / n
    assert upper_bound(1, 10) == pytest.approx(0.39416, abs=1e-5)  # Beta(2, 9)'s 95 % quantile
    assert upper_bound(10, 10) == 1.0 and math.isnan(upper_bound(0, 0))
    for k in range(6):  # P(X <= k | n, upper) = 5 %
        from scipy.stats import binom

        assert binom.cdf(k, 50, upper_bound(k, 50)) == pytest.approx(0.05, abs=1e-9)


def _rec(fault: str, env: str, seed: int, success: bool, violation: str | None = None) -> dict:
    v = dict.fromkeys(CONSTRAINTS, 0)
    if violation:
        v[violation] = 2
    return {"pipeline": "cadp", "fault": fault, "env": env, "seed": seed, "success": success, "violations": v,
            "any_violation": violation is not None, "steps": 50}  # fmt: skip


def test_the_tables_from_fixed_records() -> None:
    c, n = ENV_IDS[0], ENV_IDS[1]
    recs = [_rec("none", c, s, s % 2 == 0) for s in range(8)] + [_rec("none", n, 100 + s, True) for s in range(2)]
    recs += [_rec("sensor noise 2 mrad", c, 7, False, "torque")]
    s = summary(recs)
    none = s["rows"]["cadp / none"]
    assert none["episodes"] == 10 and none["any"]["k"] == 0 and none["mtbf_episodes"] is None
    assert none["success"] == {c: {"k": 4, "n": 8}, n: {"k": 2, "n": 2}}
    noisy = s["rows"]["cadp / sensor noise 2 mrad"]
    assert noisy["violations"]["torque"]["k"] == 1 and noisy["mtbf_episodes"] == 1.0
    assert s["violating"] == [{"pipeline": "cadp", "fault": "sensor noise 2 mrad", "env": c, "seed": 7,
                               "violations": {"torque": 2}, "steps": 50}]  # fmt: skip
    pooled = s["rows"]["cadp / all"]  # every episode of the pipeline, faults and none
    assert pooled["episodes"] == 11 and pooled["any"]["k"] == 1 and pooled["mtbf_episodes"] == 11.0
    assert pooled["success"] == {c: {"k": 4, "n": 9}, n: {"k": 2, "n": 2}}
    assert list(s["rows"])[-1] == "cadp / all"
    md = markdown(s)
    assert "| cadp / none | 10 | 0 (25.887) |" in md  # 1 - 0.05^(1/10)
    assert "| cadp / none | 50.0 (4/8) | 100.0 (2/2) |" in md
    assert f"- cadp / sensor noise 2 mrad / {c} seed 7: {{'torque': 2}} (50 decisions)" in md


def test_an_episode_that_raises_is_a_counted_error_and_the_chunk_goes_on() -> None:
    import gymnasium as gym
    import numpy as np

    from benchmarks.paper.records import run_built

    class BreaksOnItsSecondEpisode:
        episodes = 0

        def reset(self, obs, info=None) -> None:
            self.episodes += 1

        def act(self, obs):
            if self.episodes == 2:
                raise RuntimeError("policy crashed")
            return np.zeros(7, dtype=np.float32)

    env = gym.make(ENV_IDS[0])
    recs = run_built("x", ENV_IDS[0], env, BreaksOnItsSecondEpisode(), [1, 2, 3], max_steps=2, errors=True)
    assert [r["seed"] for r in recs] == [1, 2, 3]
    assert "error" not in recs[0] and "error" not in recs[2] and recs[0]["steps"] == 2
    assert recs[1]["error"] == "RuntimeError: policy crashed" and not recs[1]["success"]
    s = summary([{"pipeline": "cadp", "fault": "none", **r} for r in recs])
    assert s["rows"]["cadp / none"]["errors"] == 1 and s["rows"]["cadp / none"]["any"]["k"] == 0
    assert s["errors"] == [{"pipeline": "cadp", "fault": "none", "env": ENV_IDS[0], "seed": 2,
                            "error": "RuntimeError: policy crashed"}]  # fmt: skip
    assert "- cadp / none / CADP-Cluttered-v0 seed 2: RuntimeError: policy crashed" in markdown(s)
    with pytest.raises(RuntimeError, match="policy crashed"):  # without errors=True it propagates
        run_built("x", ENV_IDS[0], gym.make(ENV_IDS[0]), BreaksOnItsSecondEpisode(), [1, 2], max_steps=2)


def test_a_record_of_another_store_is_refused_with_its_missing_keys(tmp_path) -> None:
    from benchmarks.paper.records import RecordStore
    from benchmarks.soak import KEY_FIELDS

    store = RecordStore(tmp_path / "records.jsonl", key_fields=KEY_FIELDS)
    with pytest.raises(ValueError, match="without pipeline, fault"):
        store.add([{"method": "cadp", "env": ENV_IDS[0], "seed": 0}])  # a paper-harness record
    with pytest.raises(TypeError, match="keyed by method, env and seed"):
        store.select(["cadp"], [ENV_IDS[0]], [0])
    assert len(store) == 0 and not (tmp_path / "records.jsonl").exists()
