r"""The shield: every executed segment is the head of a verified plan that ends at rest.

Arrays in, arrays out (no MuJoCo, no gymnasium): the shield is told the observed scene
(:meth:`Shield.observe`) and, once a decision, the reference state and the target an agent asks
for (:meth:`Shield.decide`); it answers with the plan to execute (:class:`Decision`).

The invariant. After every decision the shield holds a *committed plan*: waypoints
:math:`(q_k, \dot q_k)` a decision period apart, starting at the reference state and ending at
rest, every dense sample of which (the cubic segments the env will execute, ``substeps`` per
period) passed the verifier with the shield's limits. Each decision:

1. the target becomes *candidates* (:meth:`Shield.candidates`): one shaped segment towards it,
   followed by a stop at ``a_max`` (:mod:`cadp_gym.safety.segments`), and the same direction
   at half and a quarter of the step; an agent that hands a whole plan (``ahead``) has its own
   plan tried before them, whole and then cut short and stopped (:meth:`Shield.agent_plans`),
   so that a verified plan runs as it was planned;
2. the first candidate is verified (Algorithm 1, stages 1-2) against the observed obstacles,
   moving ones at their predicted positions, then the slower ones; :meth:`Shield.choose` picks
   the first safe one. If none is, the first one's target is projected (stages 3-4) and the
   candidate rebuilt and verified again;
3. a verified candidate becomes the committed plan; otherwise the shield keeps the previous
   committed plan, whose next segment is the start of its verified stop, after re-verifying its
   rest against the current scene (if an obstacle has moved into it, the shield dodges
   (:mod:`cadp_gym.safety.dodge`), projects its waypoints, or brakes along its current path, each
   verified; if none verifies, it takes the plan whose first predicted contact comes latest:
   ``Decision.fallback`` says so). The projection and these ways out are
   :mod:`cadp_gym.safety.fallback`'s; the scene cache's comparison and prediction
   :mod:`cadp_gym.safety.observed`'s; the key configurations :mod:`cadp_gym.safety.key_tracker`'s.

A state inside a margin but not past the hard constraint (a start within ``joint_margin`` of a
limit, an obstacle nearer than ``delta_safe`` but not touching the sphere cover) sets the
verifier's floors (:attr:`~cadp_gym.safety.verify.Verifier.floors`) to its barrier values, so
that every plan that goes no deeper verifies and the arm can leave the margin; outside the
margins the floors are 0. With ``deadlock="detour"`` the shield also watches for an agent that
keeps pushing without progress and, where one verifies, takes a detour around what blocks it
(:mod:`cadp_gym.safety.detour`; ``Decision.detour`` says what it did).

By induction from the rest state at reset, the executed reference is always the head of a
verified plan that ends at rest. The guarantee is as strong as the verifier's model: the sphere
cover (sound while clear), the dense sampling of the segments (``substeps``), and obstacles that
move as observed. A non-finite target or a failing solver never reaches the robot: the
committed plan continues, with a ``RuntimeWarning`` and the reason in ``Decision.fallback``.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.safety import segments
from cadp_gym.safety.barriers import BARRIER_NAMES, Barriers, joint_barrier
from cadp_gym.safety.detour import DetourPlanner
from cadp_gym.safety.fallback import continue_committed, project_target
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.key_tracker import KeyTracker, check_keys
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.observed import ObservedScene
from cadp_gym.safety.obstacle_model import ObstacleMemory
from cadp_gym.safety.projection import ProjectionSettings
from cadp_gym.safety.shield_config import DeadlockMode, ShieldConfig
from cadp_gym.safety.verify import BatchVerifier, VerificationReport, Verifier
from cadp_gym.scene import Scene

__all__ = ["PROJECTION", "DeadlockMode", "Decision", "Shield", "ShieldConfig"]

FloatArray = NDArray[np.float64]
# The projection QPs of a shield's verifier (pass them to it): velocity and acceleration rows
# (dynamics=True) keep the timing that moving obstacles were checked at; a looser OSQP tolerance,
# a stiffer initial rho and fewer scaling iterations, without polishing, since every projected
# plan is verified densely before it is used (what this saves and costs: docs/performance.md).
# The slack QPs go to PIQP's interior point (see ProjectionSettings.slack_solver).
PROJECTION = ProjectionSettings(
    dynamics=True, osqp_eps=1e-4, osqp_rho=1.0, osqp_scaling=3, osqp_polishing=False, slack_solver="piqp"
)


@dataclass(frozen=True)
class Decision:
    """What the shield decided for one target.

    Attributes:
        plan: ``(K, 2, 7)`` the plan to execute: ``plan[0]`` the end ``(q1, v1)`` of the next
            segment, the rest committed (it ends at rest).
        intervened: the target was not executed as asked (slowed, projected, or replaced by the
            committed plan), or an agent's own plan (``ahead``) did not verify and only its first
            waypoint ran, shaped.
        fallback: None, or why the committed plan (or a stop) runs instead of the target.
        solver_status: ``"not needed"``, ``"slowed"``, ``"sidestep"`` (:mod:`cadp_gym.safety.detour`),
            ``"detour"``, ``"shaped"`` (the agent's plan refused, its first waypoint shaped) or the
            projection solver's status.
        min_barrier: the smallest barrier value of the plan (as verified).
        elapsed_ms: wall time of the decision.
        detour: None, or what the deadlock resolution did this decision: ``"taken: ..."`` (a
            detour began), ``"continuing: ..."``, ``"ended: ..."`` (the scene changed under it)
            or ``"refused: ..."`` (a stall, and no detour verified or opened the way).
        contact_unavoidable: the shield judged contact unavoidable: no stop verified against the
            model scene, and it brakes or evades unverified (``fallback`` says which).
    """

    plan: FloatArray
    intervened: bool
    fallback: str | None
    solver_status: str
    min_barrier: float
    elapsed_ms: float
    detour: str | None = None
    contact_unavoidable: bool = False

    @property
    def segment(self) -> tuple[FloatArray, FloatArray]:
        """The next segment's end ``(q1, v1)``, ``(7,)`` each."""
        return self.plan[0, 0], self.plan[0, 1]


class Shield:
    """The committed-plan shield over a verifier (module docstring).

    Args:
        verifier: verifies the dense plans; its scene is the one observed at env time ``t``
            (``t0 = 0``), and the shield updates it (:meth:`observe`).
        limits: the limits the plans are shaped and stopped within (the verifier's).
        config: the decision period and resolution.
        t: the env time at which the verifier's scene was observed.
    """

    SLOWER: ClassVar[tuple[float, ...]] = (0.5, 0.25)  # the slower candidates: fractions of the shaped step
    FOLLOW: ClassVar[tuple[int, ...]] = (10, 3)  # an agent's plan followed for this many waypoints, then stopped

    def __init__(self, verifier: Verifier, limits: SafetyLimits, config: ShieldConfig, t: float = 0.0) -> None:
        if not isinstance(verifier, Verifier):
            raise TypeError(f"verifier must be a cadp_gym.safety.verify.Verifier, got {type(verifier).__name__}")
        if not isinstance(limits, SafetyLimits):
            raise TypeError(f"limits must be SafetyLimits, got {type(limits).__name__}")
        if not isinstance(config, ShieldConfig):
            raise TypeError(f"config must be a ShieldConfig, got {type(config).__name__}")
        self.verifier = verifier
        self.limits = limits
        self.config = config
        self._dt, self._n = float(config.dt), int(config.substeps)
        self._plan = np.zeros((0, 2, 7))  # committed waypoints after the reference state: (q, qd)
        self._field: Barriers | None = None  # the sequential verifier's scene as a sphere-cover field
        self._observed = ObservedScene.of(verifier.scene)  # the last observed scene
        self._base = self._observed  # the scene the verifier holds, observed at _scene_time
        self._scene_time = float(t)
        self._keys = KeyTracker()
        self._detour = DetourPlanner(config.detour) if config.deadlock == "detour" else None
        self._memory = ObstacleMemory(config.obstacles)
        if not config.obstacles.trivial:  # the verifier's scene as the obstacle model sees it
            self._install(verifier.scene, float(t))

    # ------------------------------------------------------------------ the scene
    @property
    def scene_time(self) -> float:
        """The env time (s) at which the verifier's scene was observed (its ``t = 0``)."""
        return self._scene_time

    @property
    def barriers(self) -> Barriers:
        """The sphere-cover barriers of the verifier's scene: the batch verifier's own, or a field
        made (once per scene) beside a sequential one, for the controllers and the key encoding."""
        v = self.verifier
        if isinstance(v, BatchVerifier):
            return v.barriers
        if self._field is None or self._field.field.scene is not v.scene:
            self._field = Barriers(v.model, ObstacleField(v.scene), v.limits)
        return self._field

    @property
    def committed(self) -> FloatArray:
        """The committed plan after the reference state, ``(K, 2, 7)`` (a copy; empty at rest)."""
        return self._plan.copy()

    def commit(self, plan: FloatArray) -> None:
        """Make ``plan`` ``(K, 2, 7)`` (after the reference state, ending at rest) the committed
        plan: a state restored from elsewhere. :meth:`decide` commits its own plans."""
        p = np.array(plan, dtype=np.float64).reshape(-1, 2, 7)
        if not np.all(np.isfinite(p)) or (len(p) and np.any(p[-1, 1] != 0.0)):
            raise ValueError("a committed plan must be finite (K, 2, 7) and end at rest")
        self._plan = p

    def observe(self, scene: Scene, t: float) -> bool:
        r"""The scene observed at env time ``t`` (its ``t = 0``: obstacles posed then, moving at
        their observed velocities).

        A scene equal to the last observed one changes nothing. One whose obstacles are those of
        the verifier's scene, each where its constant velocity has taken it,
        :math:`p = p_s + v (t - t_s)` within ``1e-9`` m, with the same type, pose, size and
        velocity otherwise, keeps the verifier's scene, evaluated from ``t0 = t - t_s`` (a moving
        scene is not rebuilt at every decision); any other (a new, gone or turned obstacle)
        replaces it.

        Returns:
            Whether the key-configuration encoding was renewed (hand
            :attr:`critical_key_configurations` on).
        """
        now = ObservedScene.of(scene)
        if now.same(self._observed):
            return False
        # a bounded obstacle is grown from its last observation: every new one is installed
        if not self.config.obstacles.bounded and self._base.moved_as_predicted(now, t - self._scene_time):
            self.verifier.t0 = t - self._scene_time
            self._observed = now
            if self._keys.keys is None:
                return False
            self._encode_keys()
            return True
        if self.config.obstacles.trivial:
            self.verifier.update_scene(scene, t0=0.0)
        else:
            self._install(scene, float(t))
        self._observed = self._base = now
        self._scene_time = float(t)
        self._encode_keys()
        return True

    def _install(self, scene: Scene, t: float) -> None:
        """The verifier's scene from ``scene``, observed at env time ``t``, as the obstacle model
        sees it (:meth:`ObstacleMemory.model_scene`; ``t0 = 0``)."""
        ms = self._memory.model_scene(scene, t)
        self.verifier.update_scene(ms.scene, t0=0.0, inflation=ms.inflation, rate=ms.rate)

    # ------------------------------------------------------------------ key configurations
    def set_key_configurations(self, keys: ArrayLike | None, n_critical: int = 4) -> None:
        r"""Key configurations :math:`\bar q^k` ``(K, 7)`` (None: none). The scene is encoded at
        them now and whenever it changes (:func:`~cadp_gym.safety.keyconfig.encode_scene`), and
        the ``n_critical`` closest are :attr:`critical_key_configurations`. The decisions do not
        depend on them: every plan is checked against the whole scene.

        Raises:
            ValueError: keys not finite ``(K, 7)`` with ``K >= 1``, or ``n_critical < 1``.
        """
        self._keys.set(keys, n_critical)
        self._encode_keys()

    check_keys = staticmethod(check_keys)

    @property
    def critical_keys(self) -> NDArray[np.intp] | None:
        """Indices of the critical key configurations, closest first (None without keys)."""
        return self._keys.critical

    @property
    def critical_key_sdf(self) -> float:
        """The smallest signed distance (m) of a key configuration in the scene (NaN without keys)."""
        return self._keys.critical_sdf

    @property
    def critical_key_configurations(self) -> FloatArray | None:
        """The critical key configurations ``(n, 7)``, closest first (None without keys)."""
        return self._keys.critical_configurations

    def _encode_keys(self) -> None:
        keys = self._keys
        keys.encode(None if keys.keys is None else self.barriers, self.verifier.t0)

    # ------------------------------------------------------------------ one decision
    def decide(self, q: FloatArray, qd: FloatArray, target: FloatArray, ahead: ArrayLike | None = None) -> Decision:
        """The plan to execute from the reference state ``(q, qd)`` towards the joint target
        ``target`` (all ``(7,)``); it becomes the committed plan (module docstring). An agent that
        hands a whole plan (the ``chunk`` action mode) passes the waypoints after ``target`` as
        ``ahead`` ``(H - 1, 7)``: its own plan is then the first candidate (:meth:`agent_plan`).

        A non-finite target, or a verification that fails with an exception, continues the
        committed plan, re-verified (a ``RuntimeWarning``; the reason in ``Decision.fallback``);
        where the re-verification fails with an exception too, the committed plan is executed as
        it was verified when it was committed (a verified plan ending at rest; an empty one holds
        the arm).

        With ``deadlock="detour"``: during a detour the target waits and the detour's committed
        plan runs on, re-verified (a non-finite target ends the detour and is handled as above);
        after the decision the stall test runs, and a verified detour may replace the plan
        (``Decision.detour``)."""
        tic = time.perf_counter()
        q0, v0 = np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        self._set_floors(q0)
        if self._detour is not None and self._detour.remaining > 0:
            if np.all(np.isfinite(target)):
                return self._continue_detour(q0, v0, tic)
            self._detour.remaining = 0  # a non-finite target ends the detour: reported as any other
        fallback: str | None = None
        status = "not needed"
        min_b = float("nan")
        intervened, unavoidable = False, False
        chosen: FloatArray | None = None
        if not np.all(np.isfinite(target)):
            fallback = "non-finite target"
        else:
            try:
                chosen, intervened, status, fallback, min_b = self._plan_for(q0, v0, target, ahead)
            except Exception as e:  # a verification or solver failure must not reach the robot
                chosen, intervened, fallback = None, True, f"verification error: {type(e).__name__}: {e}"
                warnings.warn(f"Shield: {fallback}", RuntimeWarning, stacklevel=2)
        if chosen is None:
            intervened = True
            try:
                chosen, why, min_b, unavoidable = continue_committed(self, q0, v0, self._plan)
            except Exception as e:  # the verifier itself fails: the committed plan, verified when committed
                chosen = self._plan if len(self._plan) else np.stack([q0, np.zeros(7)])[None]
                why, min_b = (
                    f"re-verification failed ({type(e).__name__}: {e}); the committed plan unverified",
                    math.nan,
                )
                warnings.warn(f"Shield: {why}", RuntimeWarning, stacklevel=2)
            if why:
                fallback = f"{fallback}; {why}" if fallback else why
            if fallback and "non-finite" in fallback:
                warnings.warn(f"Shield: {fallback}; continuing the verified plan", RuntimeWarning, stacklevel=2)
        note = None
        if self._detour is not None and np.all(np.isfinite(target)):
            chosen, note, min_b, status = self._resolve_deadlock(q0, v0, target, intervened, chosen, min_b, status)
            intervened = intervened or (note is not None and note.startswith("taken"))
        self._plan = chosen[1:]
        return Decision(
            chosen, bool(intervened), fallback, status, float(min_b), 1e3 * (time.perf_counter() - tic), note,
            unavoidable,
        )  # fmt: skip

    # ------------------------------------------------------------------ deadlocks
    @property
    def detours(self) -> DetourPlanner | None:
        """The deadlock resolution of this shield (None with ``deadlock="hold"``)."""
        return self._detour

    def _resolve_deadlock(
        self,
        q0: FloatArray,
        v0: FloatArray,
        target: FloatArray,
        intervened: bool,
        chosen: FloatArray,
        min_b: float,
        status: str,
    ) -> tuple[FloatArray, str | None, float, str]:
        """After a decision: the stall test, and where it stalls the detour in place of ``chosen``."""
        det = self._detour
        assert det is not None
        det.record(q0, target, intervened)
        if not det.stalled(q0):
            return chosen, None, min_b, status
        try:
            found, why = det.plan(self, q0, v0)
        except Exception as e:  # the search must not reach the robot: keep the decision as it was
            warnings.warn(f"Shield: detour search failed ({type(e).__name__}: {e})", RuntimeWarning, stacklevel=3)
            found, why = None, f"refused: the search failed ({type(e).__name__})"
        det.forget()
        if found is None:
            return chosen, why, min_b, status
        det.remaining = max(det.remaining - 1, 0)  # this decision executes its first segment
        return found.plan, why, found.min_barrier, "detour"

    def _continue_detour(self, q0: FloatArray, v0: FloatArray, tic: float) -> Decision:
        """A decision inside a detour: its committed plan, re-verified (the agent's target waits)."""
        det = self._detour
        assert det is not None
        chosen, why, min_b, unavoidable = continue_committed(self, q0, v0, self._plan)
        if why:
            det.remaining, note = 0, f"ended: {why}"
        else:
            det.remaining -= 1
            note = f"continuing: {det.remaining} decision(s) left"
        self._plan = chosen[1:]
        ms = 1e3 * (time.perf_counter() - tic)
        return Decision(chosen, True, why, "detour", float(min_b), ms, note, unavoidable)

    def configuration_barriers(self, q: FloatArray, dt: float = 0.0) -> tuple[FloatArray, FloatArray]:
        """The collision and joint barriers ``(N,)`` each of configurations ``(N, 7)``, the ``k``-th
        at ``dt * (k + 1)`` s after the verifier's scene time ``t0`` (a plan's waypoints; ``dt = 0``:
        all at ``t0``)."""
        v = self.verifier
        q = np.asarray(q, dtype=np.float64).reshape(-1, 7)
        sdf = self.barriers.sdf(q, v.t0 + dt * np.arange(1, len(q) + 1))[0]
        return sdf - v.limits.delta_safe, joint_barrier(q, v.limits)

    def _set_floors(self, q0: FloatArray) -> None:
        """The verifier's :attr:`~cadp_gym.safety.verify.Verifier.floors` for a decision from
        ``q0``: a barrier that is negative at ``q0`` but not past its hard constraint (no contact of
        the sphere cover, inside the joint limits) is kept no lower than it is now, and no lower
        than the committed plan's waypoints go (so that the committed plan still verifies); every
        other barrier at 0. Outside the margins (the usual case) both are 0 and nothing changes."""
        v = self.verifier
        lim = v.limits
        hc, hj = (float(x[0]) for x in self.configuration_barriers(q0))
        floors = [hc if -lim.delta_safe < hc < 0 else 0.0, hj if -lim.joint_margin <= hj < 0 else 0.0]
        if any(f < 0 for f in (*floors, *v.floors)) and len(self._plan):  # recovering: keep the committed plan's
            pc, pj = self.configuration_barriers(self._plan[:, 0], self._dt)
            floors = [
                min(floors[0], float(pc.min())) if pc.min() > -lim.delta_safe else floors[0],
                min(floors[1], float(pj.min())) if pj.min() >= -lim.joint_margin else floors[1],
            ]
        v.floors = (min(floors[0], 0.0), min(floors[1], 0.0))

    def candidates(
        self, q: FloatArray, qd: FloatArray, target: FloatArray, ahead: ArrayLike | None = None
    ) -> list[FloatArray]:
        """The plans ``(K_i, 2, 7)`` for ``target`` in order of preference: with ``ahead``, the
        agent's own plan (:meth:`agent_plan`); the segment shaped towards ``target``
        (:func:`~cadp_gym.safety.segments.shape`), then the same direction at half and a quarter
        of that step, each followed by its stop."""
        q1, v1 = self.shape_segment(q, qd, target)
        asked = self.candidate(q1, v1)
        own = [] if ahead is None else self.agent_plans(q, target, ahead)
        return [*own, asked, *(self.candidate(*self.shape_segment(q, qd, q + s * (q1 - q))) for s in self.SLOWER)]

    def agent_plans(self, q: FloatArray, target: FloatArray, ahead: ArrayLike) -> list[FloatArray]:
        """The candidates from an agent's own plan, in order of preference: the whole plan, then
        its first :attr:`FOLLOW` waypoints each followed by a stop along the plan's tangent there
        (the arm stays on the agent's path while a later part of it does not verify)."""
        whole = self.agent_plan(q, target, ahead)
        moving = int(np.sum(np.any(whole[:, 1] != 0.0, axis=1)))
        return [whole, *(self.agent_plan(q, target, ahead, keep=m) for m in self.FOLLOW if m < moving)]

    def agent_plan(self, q: FloatArray, target: FloatArray, ahead: ArrayLike, keep: int | None = None) -> FloatArray:
        r"""An agent's own plan as waypoints ``(K, 2, 7)`` from the reference position ``q``:
        ``target`` then the ``ahead`` waypoints ``(H - 1, 7)``, a period apart, with the velocities
        the env gives a chunk, central differences :math:`\dot q_k = (q_{k+1} - q_{k-1}) / 2 dt`
        (:math:`q_{-1} = q`); the plan ends at rest where its last two waypoints coincide (a plan
        padded with its goal) and is otherwise stopped at ``a_max`` from the backward difference
        there. Trailing repeats of the rest waypoint are dropped (:meth:`held` holds the rest).
        ``keep``: only the first ``keep`` waypoints (the plan's velocities there), then the stop.

        Verified as any candidate, it lets a planner's curved path be executed as planned: the
        shaped step's stop brakes along the segment's tangent, which near an obstacle the path
        bends around is often unsafe where the plan itself is not.

        Raises:
            ValueError: ``ahead`` not finite ``(H - 1, 7)``.
        """
        a = np.asarray(ahead, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 7 or not np.all(np.isfinite(a)):
            raise ValueError(f"ahead must be finite waypoints (H - 1, 7), got shape {a.shape}")
        wp = np.concatenate([np.asarray(target, dtype=np.float64)[None], a])  # (H, 7)
        still = np.max(np.abs(np.diff(wp, axis=0)), axis=1) < 1e-9 if len(wp) > 1 else np.zeros(0, bool)
        n = len(wp)
        while n > 1 and still[n - 2]:
            n -= 1  # wp[n - 1] equals wp[n - 2]: the repeats after the first one go
        at_rest = n < len(wp)
        wp = wp[: n + 1] if at_rest else wp  # the first repeat stays: the velocity there is 0
        prev = np.concatenate([np.asarray(q, dtype=np.float64)[None], wp[:-1]])
        v = np.empty_like(wp)
        v[:-1] = (wp[1:] - prev[:-1]) / (2 * self._dt)
        v[-1] = 0.0 if at_rest else (wp[-1] - wp[-2] if len(wp) > 1 else wp[-1] - q) / self._dt
        plan = np.stack([wp, v], axis=1)
        if keep is not None and 1 <= keep < len(plan):
            plan, at_rest = plan[:keep], not np.any(plan[keep - 1, 1])
        if at_rest:
            return plan
        return np.concatenate([plan, self.stop(plan[-1, 0], plan[-1, 1])], axis=0)

    @staticmethod
    def choose(report: VerificationReport) -> int | None:
        """The first verified plan of ``report`` (its index), or None."""
        safe = np.flatnonzero(report.safe)
        return int(safe[0]) if safe.size else None

    def _plan_for(
        self, q0: FloatArray, v0: FloatArray, target: FloatArray, ahead: ArrayLike | None = None
    ) -> tuple[FloatArray | None, bool, str, str | None, float]:
        """The plan for ``target`` (and the agent's own plan, with ``ahead``): verified as asked,
        slower, or projected; or None with the reason. Returns ``(plan, intervened, solver
        status, fallback reason, min barrier)``."""
        intervened, status, fallback = False, "not needed", None
        chosen: FloatArray | None = None
        cands = self.candidates(q0, v0, target, ahead)
        k = len(cands) - 1 - len(self.SLOWER)  # the shaped step's index; before it the agent's own plans
        q1, v1 = cands[k][0]
        first = self.verify_plans(q0, v0, cands[: k + 1])
        min_b = float(first.min_barrier[k].min())
        i0 = self.choose(first)
        if i0 is not None:
            chosen = cands[i0]
            min_b = float(first.min_barrier[i0].min())
            if 0 < k == i0:  # the agent's own plan did not verify: only its first waypoint runs, shaped
                intervened, status = True, "shaped"
        else:  # the same direction, slower: cheap, and often enough next to an obstacle
            intervened = True
            det = self._detour  # with it, the sidesteps first: the tool keeps its pace
            steps = det.sidesteps(self, q0, target) if det is not None else []
            side = [self.candidate(*self.shape_segment(q0, v0, t)) for t in steps]
            alts = side + cands[k + 1 :]
            slow = self.verify_plans(q0, v0, alts)
            i = self.choose(slow)
            min_b = float(slow.min_barrier.min(axis=1)[-1 if i is None else i])
            if i is not None:
                chosen, status = alts[i], "sidestep" if i < len(side) else "slowed"
        if chosen is None and self.config.project:
            intervened = True
            try:
                # the candidate's waypoints are every n-th of its dense samples: their configuration
                # barriers are known, and the projection need not verify them again
                fc, fj = self.verifier.floors
                hc, hj = first.barriers["collision"][k], first.barriers["joint"][k]
                m = 1 + self.held_length(len(cands[k]))  # q0 and its held waypoints (a longer own
                at_waypoints = hc[:: self._n][:m] < fc  # plan in the batch pads the report's rows)
                at_waypoints |= hj[:: self._n][:m] < fj
                proj, status = project_target(self, q0, v0, q1, v1, at_waypoints)
            except Exception as e:  # a solver failure must not reach the robot
                proj, status = None, f"projection error: {type(e).__name__}: {e}"
                warnings.warn(f"Shield: {status}", RuntimeWarning, stacklevel=3)
            if proj is not None:
                chosen, min_b = proj
            else:
                fallback = f"unsafe action, projection failed ({status})"
        elif chosen is None:
            fallback = "unsafe action"
        return chosen, intervened, status, fallback, min_b

    # ------------------------------------------------------------------ plans
    def shape_segment(self, q0: FloatArray, v0: FloatArray, q1: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The segment from ``(q0, v0)`` towards ``q1`` (all ``(7,)``) shaped within the limits
        (:func:`~cadp_gym.safety.segments.shape`): its end ``(q1, v1)``."""
        q, v = segments.shape(q0[None], v0[None], q1[None], self.limits, self._dt)
        return q[0], v[0]

    def candidate(self, q1: FloatArray, v1: FloatArray) -> FloatArray:
        """Waypoints ``(K, 2, 7)``: the segment end ``(q1, v1)``, then its stop."""
        return np.concatenate([np.stack([q1, v1])[None], self.stop(q1, v1)], axis=0)

    def stop(self, q: FloatArray, v: FloatArray) -> FloatArray:
        """The waypoints ``(K, 2, 7)`` after ``(q, v)`` ``(7,)`` of a stop at ``a_max`` along the
        current path (:func:`~cadp_gym.safety.segments.stop`), the last one at rest."""
        stops, n = segments.stop(q[None], v[None], self.limits, self._dt)
        return stops[0, : n[0]]

    def held_length(self, n: int) -> int:
        """The waypoints of a plan of ``n`` once :meth:`held`: at least ``horizon`` seconds of them
        when an obstacle moves (nothing can come at a static robot), else ``n``. Obstacles bounded
        in speed (``"bounded_speed"``) do not move in the model scene, they grow: no rest can be
        held clear of them, and a plan is verified until it is at rest
        (:mod:`cadp_gym.safety.obstacle_model`)."""
        if not self.barriers.field.moving:
            return n
        return max(n, math.ceil(self.config.horizon / self._dt - 1e-9))

    def held(self, plan: FloatArray) -> FloatArray:
        """``plan`` ``(K, 2, 7)`` with its last waypoint held at rest up to :meth:`held_length`."""
        need = self.held_length(len(plan)) - len(plan)
        if need == 0:
            return plan
        rest = np.stack([plan[-1, 0], np.zeros(7)])[None].repeat(need, axis=0)
        return np.concatenate([plan, rest], axis=0)

    def verify_plans(self, q0: FloatArray, v0: FloatArray, plans: list[FloatArray]) -> VerificationReport:
        """The verifier's report on ``plans`` (each ``(K_i, 2, 7)``, held by :meth:`held`) from the
        reference state ``(q0, v0)``, sampled ``substeps`` times a period, in one padded batch
        (:func:`~cadp_gym.safety.segments.dense_plans`): barriers ``(B, 1 + K n)``."""
        lengths = np.array([self.held_length(len(p)) for p in plans])  # at rest after each plan
        batch = segments.dense_plans(q0, v0, plans, lengths, self._dt, self._n)
        return self.verifier.verify(batch, self._dt / self._n, qd0=np.broadcast_to(v0, (len(plans), 7)))

    def verify_plan(self, q0: FloatArray, v0: FloatArray, plan: FloatArray) -> tuple[bool, float]:
        """Whether ``plan`` ``(K, 2, 7)`` verifies from ``(q0, v0)``, and its smallest barrier."""
        rep = self.verify_plans(q0, v0, [plan])
        return bool(rep.safe[0]), float(rep.min_barrier.min())

    def contact_scores(self, rep: VerificationReport) -> FloatArray:
        """Per verified plan ``(B,)``, how long it stays clear of contact: the time (s) of its
        first sample whose sphere cover touches an obstacle (``sdf < 0``; the collision margin
        ``delta_safe`` already broken, which every best effort is, says nothing about how close
        contact is), or deeper than the start sample if that is in contact already; the plan's
        whole span if none. ``-inf`` if it breaks a joint, velocity or torque barrier anywhere
        (such a plan is never a best effort)."""
        sdf = rep.details.sdf  # (B, T), the cover's signed distance, before the margin
        other = np.min(np.stack([rep.barriers[n] for n in BARRIER_NAMES if n != "collision"]), axis=(0, 2))
        hit = sdf < np.minimum(sdf[:, :1], 0.0)
        span = (sdf.shape[1] - 1) * self._dt / self._n
        first = np.where(hit.any(axis=1), np.argmax(hit, axis=1) * self._dt / self._n, span)
        return np.where(other >= 0, first, -np.inf)
