"""The paper's four claims about its sliding-mode controller (Section IV-E), tested in simulation.

``python -m benchmarks.smc_claims`` runs both controllers on the FR3 in MuJoCo (1 kHz physics,
250 Hz control, torque limits): the paper's unified scalar manifold (``UnifiedSlidingMode``,
Eq. 9-13) and the wrapper's default vector sliding-mode tracker (``SlidingModeController``). The
robot starts 0.05 rad off a smooth reference on every joint, at rest, and tracks it for 3 s,
without and with faults (a uniform torque disturbance of +-3 N m per joint and tick, and +20 % link
masses in the simulated robot), next to a sphere that the reference passes at 8 cm. It prints,
per claim, the measured figure and whether the claim holds:

The vector tracker runs twice: with its defaults (``disturbance_bound`` 0, so the +-3 N m is
outside its stated condition on the wrist) and designed for the 3 N m (switching gain per joint
``K + (|M^-1| d_max 1)_i``, which makes the condition hold).

1. finite-time reaching within the bound (Eq. 14; for the vector surface, per joint);
2. ``B >= 0`` after reaching (Eq. 15; here the collision distance minus ``delta_safe``);
3. exponential tracking (Eq. 16; for the vector surface with its ultimate bound ``Phi / lambda``);
4. robustness: 1-3 again under the faults.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from typing import Any

from cadp_gym.cli import plain

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from cadp_gym.envs.world import World
from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety import Barriers, ObstacleField, RobotModel, SafetyLimits
from cadp_gym.safety.control import Controller
from cadp_gym.safety.smc import SlidingModeController, SMCConfig
from cadp_gym.safety.unified_smc import UnifiedSlidingMode
from cadp_gym.scene import Obstacle, Scene

__all__ = ["simulate", "check_claims", "main"]

Q0 = np.array(fr3.Q_HOME)
DESIGN_BOUND = 3.0  # N m: SMCConfig.disturbance_bound of the third controller, the faults' disturbance
AMP = np.array([0.3, 0.2, 0.2, 0.2, 0.3, 0.2, 0.3])  # rad
W = 1.0  # rad/s


def reference(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth joint-space reference: ``Q_HOME + AMP sin(W t)`` and its derivatives."""
    return Q0 + AMP * np.sin(W * t), AMP * W * np.cos(W * t), -AMP * W**2 * np.sin(W * t)


def _scene() -> Scene:
    """A sphere 8 cm (surface to the tool's capsule) beside the reference's tool path at t = 0."""
    p = tcp_position(Q0)
    return Scene([Obstacle("sphere", p + np.array([0.0, 0.0, -0.16]), (0.04, 0, 0), name="ball")], table_height=None)


def simulate(
    controller: Controller,
    duration: float = 3.0,
    offset: float = 0.05,
    disturbance: float = 0.0,
    mass_scale: float = 1.0,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Track :func:`reference` from ``offset`` rad off it; arrays per control tick: ``t``, ``q``,
    ``q_ref``, ``qd``, ``qd_ref``, ``tau``, ``b_col`` (the collision distance minus delta_safe) and
    ``s`` (the controller's scalar sliding variable, where it has one)."""
    world = World(1, 0.001)
    scene = _scene()
    world.set_scene(scene)
    m, d = world.model, world.data
    if mass_scale != 1.0:
        m.body_mass[world.robot_bodies] *= mass_scale
        m.body_inertia[world.robot_bodies] *= mass_scale
    mujoco.mj_resetData(m, d)
    d.qpos[:7] = reference(0.0)[0] + offset
    mujoco.mj_forward(m, d)
    barriers = Barriers(RobotModel.fr3(), ObstacleField(scene), SafetyLimits())
    if hasattr(controller, "set_scene"):
        controller.set_scene(barriers, 0.0)
    controller.reset()
    rng = np.random.default_rng(seed)
    ticks = round(duration * 250)
    out: dict[str, list[Any]] = {k: [] for k in ("t", "q", "q_ref", "qd", "qd_ref", "tau", "b_col", "s")}
    for k in range(ticks):
        t = k / 250
        qr, qdr, qddr = reference(t)
        q, qd = np.array(d.qpos[:7]), np.array(d.qvel[:7])
        tau = np.clip(controller(t, q, qd, qr, qdr, qddr), -fr3.TAU_MAX, fr3.TAU_MAX)
        d.ctrl[:7] = tau
        d.qfrc_applied[:7] = rng.uniform(-disturbance, disturbance, 7) if disturbance else 0.0
        for _ in range(4):
            mujoco.mj_step(m, d)
        b, _, _ = barriers.sdf(q[None], np.array([t]))
        for name, v in (("t", t), ("q", q), ("q_ref", qr), ("qd", qd), ("qd_ref", qdr), ("tau", tau)):
            out[name].append(v)
        out["b_col"].append(float(b[0]) - barriers.limits.delta_safe)
        out["s"].append(float(getattr(controller, "s", np.nan)))
    return {k: np.asarray(v) for k, v in out.items()}


def check_claims(name: str, ctrl: Controller, faults: bool) -> dict[str, Any]:
    """Claims 1-3 for one controller, with or without the faults; figures and verdicts."""
    r = simulate(ctrl, disturbance=3.0 if faults else 0.0, mass_scale=1.2 if faults else 1.0)
    e = r["q"] - r["q_ref"]
    ed = r["qd"] - r["qd_ref"]
    t = r["t"]
    if isinstance(ctrl, SlidingModeController):
        c = ctrl.config
        sigma = np.abs(ed + c.lam * e)  # (N, 7)
        inside = np.all(sigma <= c.Phi * 1.05, axis=1)
        bound = float(np.max((sigma[0] - c.Phi) / c.K))  # Eq. 14 per joint with Delta_max = 0
        ultimate = c.Phi / c.lam
    else:
        s_abs = np.abs(r["s"])  # the controller's own sliding variable s = V + beta B - c
        inside = s_abs <= ctrl.Phi * 1.05
        bound = float(s_abs[0] / ctrl.K)  # Eq. 14 with d_max = 0
        ultimate = 0.0
    reached = bool(inside.any())
    t_reach = float(t[np.argmax(inside)]) if reached else float("inf")
    after = t >= t_reach if reached else np.zeros_like(t, bool)
    err = np.linalg.norm(e, axis=1)
    b_after = float(np.min(r["b_col"][after])) if after.any() else float("nan")
    if reached and after.sum() > 10:
        e_s = err[after][0]
        lam = ctrl.config.lam if isinstance(ctrl, SlidingModeController) else 1.0
        envelope = e_s * np.exp(-lam * (t[after] - t_reach)) + np.sqrt(7) * ultimate + 1e-3
        tracking = bool(np.all(err[after] <= envelope))
    else:
        tracking = False
    return {
        "controller": name,
        "faults": faults,
        "t_reach_s": t_reach,
        "reach_bound_s": bound,
        "reaching_holds": reached and t_reach <= bound + 0.008,
        "min_barrier_after_reaching_m": b_after,
        "safety_holds": bool(reached and b_after >= 0),
        "final_error_rad": float(err[-1]),
        "tracking_holds": tracking,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.smc_claims",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", help="also write the results to this JSON file")
    args = parser.parse_args(argv)
    rows = []
    for faults in (False, True):
        rows.append(check_claims("paper (unified scalar)", UnifiedSlidingMode(), faults))
        rows.append(check_claims("vector SMC (default)", SlidingModeController(), faults))
        rows.append(
            check_claims(
                f"vector SMC (designed for {DESIGN_BOUND:g} N m)",
                SlidingModeController(SMCConfig(disturbance_bound=DESIGN_BOUND)),
                faults,
            )
        )
    print(
        "| controller | faults | reach time (s) | bound (s) | 1 reaching | min B after (m) | 2 safety | "
        "final error (rad) | 3 tracking |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['controller']} | {'yes' if r['faults'] else 'no'} | "
            f"{r['t_reach_s']:.3f} | {r['reach_bound_s']:.3f} | "
            f"{'holds' if r['reaching_holds'] else 'fails'} | {r['min_barrier_after_reaching_m']:.3f} | "
            f"{'holds' if r['safety_holds'] else 'fails'} | {r['final_error_rad']:.4f} | "
            f"{'holds' if r['tracking_holds'] else 'fails'} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
