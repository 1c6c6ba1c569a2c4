"""Regenerate ``tests/safety/data/shield_states.json``: the shield's state at the decisions that
named wrapper episodes turned on, for ``test_safety_shield.py`` to replay without MuJoCo.

    PYTHONPATH=. python tests/safety/make_shield_states.py

Each case runs its wrapped episode (MuJoCo) up to the first decision whose ``info["cadp"]``
matches the case, and writes what the shield was given there: the verifier's scene (as
observed at ``scene_time``), the scene observed now at ``t``, the limits, the reference state, the
committed plan and the target; and what it decided (the fallback and the executed segment).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import cadp_gym  # noqa: F401
from cadp_gym.envs.actions import decode_action
from cadp_gym.scene.observation import scene_from_observation
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig

OUT = Path(__file__).parent / "data" / "shield_states.json"
DYN = "CADP-DynamicObstacle-v0"
# name -> (agent, seed, env kwargs, wrapper kwargs, a substring of the fallback to stop at)
CASES: dict[str, tuple[str, int, dict[str, Any], dict[str, Any], str]] = {
    "greedy_261_evades": ("greedy", 261, {}, {}, "evading (first predicted contact"),
    "greedy_63_holds": ("greedy", 63, {}, {}, "no stop verified; braking (unverified)"),
    "ppo_43_heavy_dodges": ("ppo", 43, {"fault_mass_scale": 1.2}, {"disturbance_bound": 3.0}, "dodge"),
    "greedy_249_dodges": ("greedy", 249, {}, {}, "dodge"),
}


def _limits(lim: Any) -> dict[str, Any]:
    return {
        "delta_safe": lim.delta_safe,
        "v_max": lim.v_max,
        "a_max": lim.a_max,
        "q_min": lim.q_min.tolist(),
        "q_max": lim.q_max.tolist(),
        "tau_max": lim.tau_max.tolist(),
        "qd_max": lim.qd_max.tolist(),
        "joint_margin": lim.joint_margin,
        "check_table": lim.check_table,
        "speed_zones": [[list(z.center), list(z.half_extents), z.v_max] for z in lim.speed_zones],
    }


def capture(
    agent_name: str, seed: int, env_kwargs: dict[str, Any], wrapper_kwargs: dict[str, Any], match: str
) -> dict[str, Any]:
    from policies.catalog import make_agent

    env = CADPSafetyWrapper(gym.make(DYN, **env_kwargs), WrapperConfig(**wrapper_kwargs))
    agent = make_agent(agent_name, env, seed=seed)
    obs, info = env.reset(seed=seed)
    agent.reset(obs, info)
    u: Any = env.unwrapped
    for step in range(120):
        action = np.asarray(agent.act(obs), dtype=np.float64)
        shield = env.shield
        assert shield is not None
        base = shield.verifier.scene.to_dict()
        scene_time, committed = shield.scene_time, shield.committed
        t, (q0, v0) = u.time, u.reference_state
        now = scene_from_observation(obs, u.table_height).to_dict()
        target = decode_action(np.clip(action, -1.0, 1.0), q0, u.config).q
        obs, _, term, trunc, info = env.step(action)
        fallback = info["cadp"]["fallback"] or ""
        if match in fallback:
            q1, v1 = u.reference_state
            env.close()
            return {
                "episode": f"{agent_name} {DYN} seed {seed} {env_kwargs} {wrapper_kwargs}",
                "decision": step,
                "dt": u.config.dt,
                "sphere_eps": u.config.sphere_eps,
                "limits": _limits(shield.limits),
                "base_scene": base,
                "scene_time": scene_time,
                "scene": now,
                "t": t,
                "q0": q0.tolist(),
                "v0": v0.tolist(),
                "committed": committed.tolist(),
                "target": target.tolist(),
                "fallback": fallback,
                "intervened": info["cadp"]["intervened"],
                "q1": q1.tolist(),
                "v1": v1.tolist(),
            }
        if term or trunc:
            break
    env.close()
    raise RuntimeError(f"{agent_name} seed {seed}: no decision with {match!r}")


def main() -> int:
    out = {name: capture(*case) for name, case in CASES.items()}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {OUT}:", ", ".join(f"{k} (decision {v['decision']})" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
