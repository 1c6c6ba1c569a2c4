r"""The shield's ways out when the asked target does not verify.

:func:`project_target` is Algorithm 1's stages 3-4 on an unsafe target: the candidate's waypoints
projected, the whole projected plan kept if it verifies densely, else the projected segment end
rebuilt with its own stop (and slower versions of it) and verified again.

:func:`continue_committed` is what runs when no plan for the target verifies: the committed plan's
rest (its verified stop), re-verified against the current scene. If an obstacle has moved into
it, the shield dodges (:mod:`cadp_gym.safety.dodge`), projects the committed waypoints, or brakes
along its current path, each verified; if none verifies, it takes the plan whose first predicted
contact comes latest, once the brake's contact is near (:data:`EVADE_WITHIN`), and brakes
unverified until then; under the bounded-speed obstacle model it only brakes (holds at rest):
an unverified motion could drive the arm into an obstacle that may go anywhere. The reason comes
back with the plan (``Decision.fallback``).
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cadp_gym.safety import segments
from cadp_gym.safety.dodge import dodge
from cadp_gym.safety.shield_ops import ShieldOps

__all__ = ["EVADE_WITHIN", "UNAVOIDABLE", "Fallback", "continue_committed", "project_target"]

FloatArray = NDArray[np.float64]
# In the fallback reason of a decision where no stop verified (Decision.contact_unavoidable).
UNAVOIDABLE = "no stop verified"
# An unverified evasion only when the brake's predicted contact is this near (s): the predictions
# are renewed every decision, and an unverified motion taken early can lead into a corner.
EVADE_WITHIN = 0.5


def project_target(
    shield: ShieldOps,
    q0: FloatArray,
    v0: FloatArray,
    q1: FloatArray,
    v1: FloatArray,
    configuration_unsafe: NDArray[np.bool_] | None = None,
) -> tuple[tuple[FloatArray, float] | None, str]:
    """Algorithm 1 on the candidate's waypoints; the projected segment end, rebuilt with its
    own stop and verified densely (with its smallest barrier), or None.
    ``configuration_unsafe`` ``(T,)``: where the candidate's (held) waypoints, ``q0`` first,
    are known to break the collision or joint barrier (see ``BatchVerifier.enforce``)."""
    cand = shield.held(shield.candidate(q1, v1))
    coarse = np.concatenate([q0[None], cand[:, 0]], axis=0)
    known = None
    if configuration_unsafe is not None and len(configuration_unsafe) == len(coarse):
        known = np.asarray(configuration_unsafe, dtype=bool)[None]
    res = shield.verifier.enforce(coarse, shield.config.dt, qd0=v0, fallback=False, configuration_unsafe=known)
    if res.ok[0]:  # the whole projected plan, e.g. a dodge of a moving obstacle
        alt = segments.plan_from_waypoints(res.q[0], float(res.dt[0]), shield.config.dt)
        ok, b = shield.verify_plan(q0, v0, alt)
        if ok:
            return (alt, b), res.solver_status
    if not res.projected[0]:
        return None, res.solver_status
    q1p = res.q[0, 1]
    # the projected target, then slower versions of it
    alts = [shield.candidate(*shield.shape_segment(q0, v0, q0 + scale * (q1p - q0))) for scale in (1.0, *shield.SLOWER)]
    rep = shield.verify_plans(q0, v0, alts)
    i = shield.choose(rep)
    return (
        ((alts[i], float(rep.min_barrier.min(axis=1)[i])), res.solver_status)
        if i is not None
        else (
            None,
            res.solver_status,
        )
    )


class Fallback(NamedTuple):
    """What :func:`continue_committed` runs: the plan ``(K, 2, 7)``, why (``None``: the committed
    plan as it was), its smallest barrier, and whether no stop verified against the model scene
    (``unavoidable``: the plan brakes or evades unverified, ``reason`` says which)."""

    plan: FloatArray
    reason: str | None
    min_barrier: float
    unavoidable: bool = False


def continue_committed(shield: ShieldOps, q0: FloatArray, v0: FloatArray, plan: FloatArray) -> Fallback:
    """The committed plan's rest (its verified stop), re-verified now; an evasive or a bare
    stop if the scene has changed under it."""
    if len(plan) == 0:
        plan = np.stack([q0, np.zeros(7)])[None]  # at rest: hold
    committed = shield.verify_plans(q0, v0, [plan])
    if committed.safe[0]:
        return Fallback(plan, None, float(committed.min_barrier.min()))
    brake = shield.stop(q0, v0) if np.any(v0) else np.stack([q0, np.zeros(7)])[None]
    escape = None
    try:
        escape = dodge(shield, q0, v0, plan, committed.barriers["collision"][0])
        if escape is not None and escape.contact_time == math.inf:
            return Fallback(escape.plan, "the committed stop became unsafe; dodge", escape.min_barrier)
        if shield.config.project:
            coarse = np.concatenate([q0[None], shield.held(plan)[:, 0]], axis=0)
            res = shield.verifier.enforce(coarse, shield.config.dt, qd0=v0, fallback=False)
            if res.ok[0]:
                alt = segments.plan_from_waypoints(res.q[0], float(res.dt[0]), shield.config.dt)
                ok2, b2 = shield.verify_plan(q0, v0, alt)
                if ok2:
                    return Fallback(alt, "the committed stop became unsafe; evasive stop", b2)
    except Exception as e:  # a solver failure must not reach the robot
        warnings.warn(f"Shield: evasive planning failed ({e}); braking", RuntimeWarning, stacklevel=3)
    rep = shield.verify_plans(q0, v0, [brake])
    b3 = float(rep.min_barrier.min())
    if rep.safe[0]:
        return Fallback(brake, "the committed stop became unsafe; braking from here", b3)
    # Nothing verifies: an obstacle is predicted to reach the robot whatever it does within the
    # horizon. Once the brake's contact is imminent, take the plan that stays clear longest (the
    # next decision plans again from there); until then hold on.
    t_brake = float(shield.contact_scores(rep)[0])
    # Under the bounded-speed model no unverified evasion: the committed plans end at rest before
    # a bounded obstacle can reach the arm, so nothing verifies only once the arm is at rest (or
    # braking there), and an unverified motion could drive it into the obstacle; it holds instead.
    evade = not shield.config.obstacles.bounded
    if evade and escape is not None and escape.contact_time > t_brake and t_brake < EVADE_WITHIN:
        why = (
            f"the committed stop became unsafe and {UNAVOIDABLE}; evading "
            f"(first predicted contact in {escape.contact_time:.2f} s, braking: {t_brake:.2f} s)"
        )
        return Fallback(escape.plan, why, escape.min_barrier, True)
    return Fallback(brake, f"the committed stop became unsafe and {UNAVOIDABLE}; braking (unverified)", b3, True)
