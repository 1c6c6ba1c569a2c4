"""Algorithm 1's cost: batch verification against the sequential reference, on the same inputs.

``python -m benchmarks.verification`` measures, in one run, for plans of ``T = 50`` waypoints at
10 Hz in ``CADP-Cluttered-v0`` layouts with 10 obstacles (the full sphere cover, all four barriers):

* ``verify`` of one trajectory, of 64 and of 1024 in one call (``BatchVerifier``);
* the same single-trajectory check by ``SequentialVerifier`` (exact coal distances, one waypoint at
  a time) and the speed-up, measured in alternating rounds so machine load hits both;
* re-verification of the rest of a plan (from waypoint 10) after one obstacle moved
  (``update_scene`` + ``verify(start=10)``);
* ``enforce`` (projection + time scaling) on plans with 1-15 unsafe waypoints: median, worst,
  and how often the result verified;
* a table in the form of the paper's Table VII (the sampling and control columns are filled by
  later benchmarks; here they are "-").

Plans are rest-to-rest cubics from the layout's start to random targets, so some pass through
obstacles. Figures go to stdout and, with ``--out``, to ``verification.json`` and
``verification.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from cadp_gym.cli import plain

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import cadp_gym  # noqa: F401
from cadp_gym.envs.cluttered import ClutteredConfig
from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.robot import fr3
from cadp_gym.safety import BatchVerifier
from cadp_gym.safety.sequential import SequentialVerifier
from cadp_gym.scene import Obstacle, Scene

__all__ = ["make_cases", "measure", "main"]

T, DT = 50, FR3EnvConfig().dt  # waypoints of a plan, the env's decision period


def make_cases(n_scenes: int, seed: int, plans: int = 1024) -> list[tuple[Scene, np.ndarray, float]]:
    """``n_scenes`` cluttered layouts with 10 obstacles, each with ``plans`` cubic plans (P, T, 7)
    from its start configuration, and the env time."""
    env = gym.make("CADP-Cluttered-v0", config=ClutteredConfig(n_obstacles=(10, 10))).unwrapped
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, T)[None, :, None]
    smooth = 3 * s**2 - 2 * s**3
    cases = []
    for i in range(n_scenes):
        obs, _ = env.reset(seed=seed + i)
        q0 = obs["qpos"]
        target = np.clip(q0 + rng.uniform(-1.0, 1.0, (plans, 1, 7)), fr3.Q_MIN + 0.1, fr3.Q_MAX - 0.1)
        cases.append((env.scene, q0 + (target - q0) * smooth, float(env.time)))
    env.close()
    return cases


def _time_ms(reps: int, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> list[float]:
    """Wall times (ms) of ``reps`` calls of ``fn(*args, **kwargs)``."""
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn(*args, **kwargs)
        out.append(1e3 * (time.perf_counter() - t0))
    return out


def _moved(scene: Scene, rng: np.random.Generator) -> Scene:
    """The scene with its first obstacle moved by up to 10 cm."""
    obs = list(scene.obstacles)
    o = obs[0]
    pos = np.asarray(o.pos) + rng.uniform(-0.1, 0.1, 3)
    obs[0] = Obstacle(o.type, pos, o.size, o.quat, o.velocity, o.appear_time, o.name)
    return scene.replace(obstacles=tuple(obs))


def measure(
    n_scenes: int = 5, reps: int = 50, seq_reps: int = 5, enforce_plans: int = 20, seed: int = 0, plans: int = 1024
) -> dict[str, Any]:
    """All figures of the module docstring (times in ms); ``plans`` per layout (the large batch)."""
    rng = np.random.default_rng(seed + 1)
    cases = make_cases(n_scenes, seed, plans)
    n64 = min(64, plans)
    t1, t64, t1024, tseq, treverify, tupdate = [], [], [], [], [], []
    agree = n_unsafe = missed = alarms = 0
    gaps: list[np.ndarray] = []
    for scene, qs, t_env in tqdm(cases, desc="scenes", leave=False):
        batch = BatchVerifier(scene, t0=t_env)
        seq = SequentialVerifier(scene, t0=t_env)
        one = qs[:1]
        for r in range(reps):  # alternate the two verifiers, one trajectory each
            k = r % len(qs)
            t1.extend(_time_ms(1, batch.verify, qs[k : k + 1], DT))
            if r < seq_reps:
                tseq.extend(_time_ms(1, seq.verify, qs[k : k + 1], DT))
        t64.extend(_time_ms(max(3, reps // 10), batch.verify, qs[:n64], DT))
        t1024.extend(_time_ms(2, batch.verify, qs, DT))
        rb, rs = batch.verify(qs[:n64], DT), seq.verify(qs[:n64], DT)
        agree += int(np.sum(rb.safe == rs.safe))
        n_unsafe += int(np.sum(~rs.safe))
        missed += int(np.sum(rb.safe & ~rs.safe))  # unsafe by the exact check, safe by the batch: must be 0
        alarms += int(np.sum(~rb.safe & rs.safe))  # the sphere cover's conservatism
        clear = rs.details.sdf >= 0
        gaps.append((rs.details.sdf - rb.details.sdf)[clear])  # exact minus sphere-model distance
        for _ in range(max(3, reps // 5)):
            moved = _moved(scene, rng)
            t0 = time.perf_counter()
            batch.update_scene(moved)
            tupdate.append(1e3 * (time.perf_counter() - t0))
            treverify.extend(_time_ms(1, batch.verify, one, DT, start=10))
        batch.update_scene(scene)
    # enforce on plans with a few unsafe waypoints
    tenf, ok, n_bad, scale = [], [], [], []
    for scene, qs, t_env in cases:
        batch = BatchVerifier(scene, t0=t_env)
        rep = batch.verify(qs, DT)
        few = np.flatnonzero((rep.unsafe.sum(axis=1) >= 1) & (rep.unsafe.sum(axis=1) <= 15))
        for b in few[: max(1, enforce_plans // len(cases))]:
            t0 = time.perf_counter()
            e = batch.enforce(qs[b], DT)
            tenf.append(1e3 * (time.perf_counter() - t0))
            ok.append(bool(e.ok[0]))
            n_bad.append(int(rep.unsafe[b].sum()))
            scale.append(float(e.dt[0] / DT))
    med = lambda x: float(np.median(x)) if len(x) else float("nan")  # noqa: E731
    return {
        "scenes": n_scenes,
        "T": T,
        "obstacles": 10,
        "verify_1_ms": med(t1),
        "verify_64_ms": med(t64),
        "verify_1024_ms": med(t1024),
        "large_batch": plans,
        "sequential_1_ms": med(tseq),
        "speedup_single": med(tseq) / med(t1),
        "speedup_per_trajectory_at_64": med(tseq) * n64 / med(t64),
        "update_scene_ms": med(tupdate),
        "reverify_rest_ms": med(treverify),
        "update_plus_reverify_ms": med(tupdate) + med(treverify),
        "agreement_64": agree / (n64 * n_scenes),
        "unsafe_fraction_64": n_unsafe / (n64 * n_scenes),
        "missed_violations_64": missed,
        "sdf_underestimate_median_m": float(np.median(np.concatenate(gaps))),
        "sdf_underestimate_max_m": float(np.max(np.concatenate(gaps))),
        "conservative_rejections_64": alarms / (n64 * n_scenes),
        "enforce_ms_median": med(tenf),
        "enforce_ms_worst": float(np.max(tenf)) if tenf else float("nan"),
        "enforce_ok_rate": float(np.mean(ok)) if ok else float("nan"),
        "enforce_plans": len(tenf),
        "enforce_unsafe_waypoints_median": med(n_bad),
        "enforce_time_scale_median": med(scale),
    }


def table_vii(r: dict[str, Any]) -> str:
    """The paper's Table VII with the columns this benchmark fills (ms; '-' = not measured here)."""
    rows = [
        ("Sequential CBF (SequentialVerifier)", r["sequential_1_ms"]),
        ("CADP batch (BatchVerifier)", r["verify_1_ms"]),
    ]
    lines = ["| method | sampling | verification | control | total |", "|---|---|---|---|---|"]
    lines += [f"| {name} | - | {v:.3f} | - | - |" for name, v in rows]
    return "\n".join(lines)


def report(r: dict[str, Any]) -> str:
    """Markdown of the figures."""
    return "\n".join(
        [
            f"Plans of T = {r['T']} waypoints, {r['obstacles']} obstacles, {r['scenes']} cluttered layouts.",
            "",
            "| figure | value |",
            "|---|---|",
            f"| verify, 1 trajectory (median) | {r['verify_1_ms']:.3f} ms |",
            f"| verify, 64 trajectories in one call | {r['verify_64_ms']:.2f} ms |",
            f"| verify, {r['large_batch']} trajectories in one call | {r['verify_1024_ms']:.1f} ms |",
            f"| SequentialVerifier, 1 trajectory | {r['sequential_1_ms']:.2f} ms |",
            f"| speed-up, single trajectory | {r['speedup_single']:.1f}x |",
            f"| speed-up per trajectory at 64 | {r['speedup_per_trajectory_at_64']:.1f}x |",
            f"| update_scene + re-verify from waypoint 10 | {r['update_plus_reverify_ms']:.3f} ms "
            f"({r['update_scene_ms']:.3f} + {r['reverify_rest_ms']:.3f}) |",
            f"| verdicts equal to the exact reference (64 plans a layout) | {100 * r['agreement_64']:.1f} % "
            f"({100 * r['unsafe_fraction_64']:.0f} % of plans unsafe) |",
            f"| plans the reference finds unsafe and the batch passes | {r['missed_violations_64']} |",
            f"| sphere-model distance below the exact one (clear waypoints): median / max | "
            f"{1e3 * r['sdf_underestimate_median_m']:.2f} / {1e3 * r['sdf_underestimate_max_m']:.2f} mm |",
            f"| plans the batch rejects and the reference passes (the cover's 1 cm) | "
            f"{100 * r['conservative_rejections_64']:.1f} % |",
            f"| enforce, {r['enforce_plans']} plans with 1-15 unsafe waypoints: median / worst | "
            f"{r['enforce_ms_median']:.1f} / {r['enforce_ms_worst']:.1f} ms |",
            f"| enforce: result verified | {100 * r['enforce_ok_rate']:.0f} % "
            f"(median time scale {r['enforce_time_scale_median']:.2f}) |",
            "",
            "Table VII (ms):",
            "",
            table_vii(r),
        ]
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.verification",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--scenes", type=int, default=5, help="cluttered layouts (default 5)")
    parser.add_argument("--reps", type=int, default=50, help="single-trajectory timings per layout")
    parser.add_argument("--seq-reps", type=int, default=5, help="sequential timings per layout")
    parser.add_argument("--enforce-plans", type=int, default=20)
    parser.add_argument("--plans", type=int, default=1024, help="plans per layout: the large batch")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="directory for verification.json and verification.md")
    args = parser.parse_args(argv)
    r = measure(args.scenes, args.reps, args.seq_reps, args.enforce_plans, args.seed, args.plans)
    text = report(r)
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "verification.json").write_text(json.dumps(r, indent=2))
        (args.out / "verification.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
