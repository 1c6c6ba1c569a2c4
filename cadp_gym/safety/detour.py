r"""Deadlock resolution: a verified detour when an agent's push makes no progress.

A filter that replaces an unsafe target by the nearest safe one has stable equilibria in front of
an obstacle met head-on (Reis et al., 2021, for CBF-QPs): the agent keeps asking to move through
the obstacle, the shield keeps slowing or projecting the step to almost nothing, and the arm stays
where it is for the rest of the episode. :class:`DetourPlanner` watches for that and takes the arm
around, without knowing the agent's goal (a user's agent may aim anywhere):

* **Intent.** What the agent keeps asking for: the tool-centre-point (TCP) displacement its joint
  targets head to, :math:`\Delta p_k = \mathrm{tcp}(q^{target}_k) - \mathrm{tcp}(q_k)`, averaged
  over the last ``window`` decisions and extrapolated ``horizon`` seconds, ``reach`` metres at most:
  :math:`p_I = p + \min(\text{reach}, \text{horizon} \cdot \lVert\bar{\Delta p}\rVert / dt)\,
  \bar{\Delta p} / \lVert\bar{\Delta p}\rVert`.
* **Stall.** The shield intervened in each of the last ``window`` decisions, the agent asked for at
  least ``min_asked`` m of TCP motion in all, and the TCP moved less than ``stall_fraction`` of it
  and less than ``stall_distance``.
* **Sidesteps** (before any stall). Where the asked step does not verify, the shield tries,
  before the slower steps, the asked target plus the collision gradient's part in the null space
  of the TCP Jacobian (:meth:`DetourPlanner.sidesteps`): the tool keeps its pace while the elbow
  or forearm moves off the obstacle it slides along.
* **Candidates.** ``M`` joint-space points :math:`q_d = q_0 + L u`: ``u`` the tool directions
  across the intent (a circle of them, with and without a forward part) mapped to the joints by
  damped least squares, the collision gradient in the null space (alone and added to each tool
  direction), and seeded random joint directions, at the lengths ``lengths`` (rad). Each gives
  two plans: shaped steps towards :math:`q_d` for at most ``max_decisions`` decisions, and the
  same followed by the free stretch of its continuation (below), each then stopped at rest.
* **Score.** From :math:`q_d`, the straight continuation towards :math:`p_I` (the damped least
  squares step, ``continuation`` rad at most) is sampled at 8 points; :math:`f` is the share of it
  before the first sample inside the collision margin. The cost is the distance to the intent
  left after that free stretch, plus a part of the distance itself,
  :math:`c = (1 - f + w)\,\lVert p_I - \mathrm{tcp}(q_d)\rVert` (``approach`` :math:`w`): a
  detour is worth taking where it opens the way, and of two that open it the nearer one. Points
  within ``tabu`` m (TCP) of an earlier stall of the episode are dropped.
* **Refusal.** The candidates that cost at least ``min_gain`` m less than staying are verified
  in one batch by the shield (dense samples, moving obstacles at their predicted positions, the
  stop held for the horizon), and the cheapest verified one is taken.
* **The planned detour** (first, by default: ``search_first``). A joint-space path to the intent
  is planned (:mod:`cadp_gym.safety.detour_search`, ``search``), timed, and verified twice in one
  batch: up to the first waypoint from which the continuation to the intent is free (the way is
  open; then a stop), and the whole path (``search_decisions`` at most, then a stop). The first
  that verifies is taken; where none does, or no path is found, the local candidates above are
  tried, and a later stall within ``tabu`` of this one, pushing the same way, is not searched
  again (an agent that keeps pushing into an obstacle costs one search, not one a window). If
  nothing is taken, the detour is refused, the shield holds as it did, and the stall is looked
  at again after another window.

A detour taken is the committed plan (verified, ending at rest); the shield continues it for
the length of its motion (the agent's targets take over during its stop), re-verified at every
decision against the current scene as any committed plan is
(:func:`cadp_gym.safety.fallback.continue_committed`), and ends it early where the scene changed
under it. The guarantees are the shield's: nothing here executes a segment that is not the head of
a verified plan ending at rest.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cadp_gym.robot.kinematics import damped_least_squares, tcp_jacobian
from cadp_gym.safety.detour_search import SearchConfig, search_available, search_detour, time_polyline
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.shield_ops import ShieldOps

__all__ = ["DetourConfig", "DetourPlanner", "DetourPlan"]

FloatArray = NDArray[np.float64]
_DAMPING = 0.05  # damped least squares, as the dodge's tool directions
_SAMPLES = 8  # points of the continuation checked from each candidate


@dataclass(frozen=True)
class DetourConfig:
    """The detour's stall test, candidates and score (module docstring).

    Attributes:
        window: decisions of intervention looked at (the stall test and the intent).
        stall_fraction: a stall is TCP motion below this share of the TCP motion asked...
        stall_distance: m; ... and below this distance (slow progress is progress).
        min_asked: m; less asked over the window is not a push (an agent at rest, at its goal).
        reach: m; the intent point at most this far ahead of the TCP.
        horizon: s; the asked TCP speed extrapolated this long (up to ``reach``).
        lengths: rad; joint-space lengths of the candidate detours.
        random_directions: seeded random joint directions among the candidates.
        max_decisions: decisions of motion in a detour before its stop.
        continuation: rad; the straight continuation checked from a candidate's end.
        tabu: m; candidates whose TCP ends this near an earlier stall point are dropped.
        min_gain: m; a detour must lower the cost by at least this.
        approach: the weight of the distance to the intent itself in the cost (at an equally
            open way, the nearer end).
        sidestep: rad; the null-space step added to an asked target that does not verify
            (:meth:`DetourPlanner.sidesteps`; 0: none).
        seed: the random directions' seed (fixed: the same state gets the same detour).
        search: the planned detour (:mod:`cadp_gym.safety.detour_search`); None: the local
            detours only.
        search_first: plan the way first and try the local candidates where no planned detour
            is taken (the default: it kept more successes of the greedy and PPO agents, seeds
            0-99, than the other order); False: the planned one only where no local one is taken.
        search_decisions: decisions of motion a planned detour may take before its stop.
    """

    window: int = 5
    stall_fraction: float = 0.25
    stall_distance: float = 0.02
    min_asked: float = 0.02
    reach: float = 0.3
    horizon: float = 0.3
    lengths: tuple[float, ...] = (0.15, 0.3, 0.5)
    random_directions: int = 32
    max_decisions: int = 5
    continuation: float = 0.6
    tabu: float = 0.03
    min_gain: float = 0.01
    approach: float = 1.0
    sidestep: float = 0.3
    seed: int = 0
    search: SearchConfig | None = field(default_factory=SearchConfig)
    search_first: bool = True
    search_decisions: int = 60

    def __post_init__(self) -> None:
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 2:
            raise ValueError(f"DetourConfig.window must be an int >= 2, got {self.window!r}")
        if not 0 < self.stall_fraction < 1:
            raise ValueError(f"DetourConfig.stall_fraction must lie in (0, 1), got {self.stall_fraction!r}")
        if not self.lengths or not all(x > 0 for x in self.lengths):
            raise ValueError(f"DetourConfig.lengths must be lengths > 0 (rad), got {self.lengths!r}")
        if self.max_decisions < 1 or self.random_directions < 0 or self.search_decisions < 1:
            raise ValueError("DetourConfig: max_decisions >= 1, search_decisions >= 1 and random_directions >= 0")
        if self.search is not None and not isinstance(self.search, SearchConfig):
            raise TypeError(f"DetourConfig.search must be a SearchConfig or None, got {type(self.search).__name__}")
        for name in (
            "min_asked",
            "stall_distance",
            "sidestep",
            "reach",
            "horizon",
            "continuation",
            "tabu",
            "min_gain",
            "approach",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"DetourConfig.{name} must be >= 0, got {getattr(self, name)!r}")


class DetourPlan(NamedTuple):
    """A verified detour: ``plan`` ``(K, 2, 7)`` (ending at rest), its smallest barrier, and what
    it was chosen for (``why``)."""

    plan: FloatArray
    min_barrier: float
    why: str


@dataclass
class _Step:
    tcp: FloatArray  # (3,) the TCP at the reference
    asked: FloatArray  # (3,) the TCP displacement the target heads to
    intervened: bool


@dataclass
class DetourPlanner:
    """The stall test and the detour search of one episode (module docstring); the shield owns one
    and calls :meth:`record` after every decision and :meth:`plan` when :meth:`stalled`."""

    config: DetourConfig = field(default_factory=DetourConfig)
    remaining: int = 0  # decisions left of the detour being executed (0: none)
    taken: int = 0  # detours taken this episode
    refused: int = 0  # stalls where no detour verified or gained
    _steps: deque[_Step] = field(default_factory=deque, repr=False)
    _stalls: list[FloatArray] = field(default_factory=list, repr=False)
    # (TCP, intent point) of the stalls whose planned search found nothing (not searched again)
    _dead_ends: list[tuple[FloatArray, FloatArray]] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self._steps = deque(maxlen=self.config.window)
        rng = np.random.default_rng(self.config.seed)
        d = rng.normal(size=(self.config.random_directions, 7))
        self._random = d / np.linalg.norm(d, axis=1, keepdims=True) if len(d) else d

    # ------------------------------------------------------------------ the stall test
    def record(self, q0: FloatArray, target: FloatArray, intervened: bool) -> None:
        """One decision from ``q0`` ``(7,)``: the agent's ``target`` ``(7,)`` (non-finite: no push)
        and whether the shield intervened."""
        p0, pt = _tcp(np.stack([q0, np.where(np.isfinite(target), target, q0)]))
        self._steps.append(_Step(p0, pt - p0, bool(intervened)))

    def forget(self) -> None:
        """Start the stall test afresh (after a detour, or after one was refused)."""
        self._steps.clear()

    def stalled(self, q0: FloatArray) -> bool:
        """Whether the last ``window`` decisions were a push that made no progress (module
        docstring), ``q0`` the reference now."""
        c, s = self.config, self._steps
        if len(s) < c.window or not all(x.intervened for x in s):
            return False
        asked = float(sum(np.linalg.norm(x.asked) for x in s))
        moved = float(np.linalg.norm(_tcp(q0[None])[0] - s[0].tcp))
        return asked >= c.min_asked and moved < min(c.stall_fraction * asked, c.stall_distance)

    def intent(self, q0: FloatArray, dt: float) -> FloatArray:
        """The intent point :math:`p_I` ``(3,)`` (module docstring) from the recorded window."""
        c = self.config
        p0 = _tcp(q0[None])[0]
        mean = np.mean([x.asked for x in self._steps], axis=0)
        n = float(np.linalg.norm(mean))
        if n < 1e-9:
            return p0
        return p0 + min(c.reach, c.horizon * n / dt) * mean / n

    # ------------------------------------------------------------------ the sidestep
    def sidesteps(self, shield: ShieldOps, q0: FloatArray, target: FloatArray) -> list[FloatArray]:
        r"""Targets ``(7,)`` that keep the asked tool motion and move the arm away from the
        nearest obstacle: ``target`` plus the collision gradient's part in the null space of the
        TCP Jacobian at ``q0``, :math:`\nu = (I - J^+ J)\,\nabla h`, scaled to ``sidestep`` rad
        (and half of it). Tried before the slower steps when the asked one does not verify: an arm
        whose elbow slides along an obstacle keeps its tool's pace."""
        if self.config.sidestep <= 0 or not np.all(np.isfinite(target)):
            return []
        g = shield.barriers.collision_gradient(q0[None], shield.verifier.t0)[1][0]
        null = _null_space_part(tcp_jacobian(q0), g)
        n = float(np.linalg.norm(null))
        if n < 1e-9:
            return []
        nu = null / n * self.config.sidestep
        return [target + nu, target + 0.5 * nu]

    # ------------------------------------------------------------------ the detour
    def directions(self, q0: FloatArray, toward: FloatArray, gradient: FloatArray | None = None) -> FloatArray:
        """Unit joint directions ``(N, 7)`` of the candidates at ``q0``: the tool moved across
        ``toward`` ``(3,)`` (8 directions on the circle, alone and with a forward part, and straight
        back), mapped by damped least squares; the collision barrier's ``gradient`` ``(7,)`` (away
        from the nearest obstacle) in the Jacobian's null space (the arm moves, the tool stays) and
        added to each tool direction; then the seeded random ones."""
        n = float(np.linalg.norm(toward))
        f = toward / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
        a = np.cross(f, [0.0, 0.0, 1.0])
        if np.linalg.norm(a) < 1e-6:
            a = np.cross(f, [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(f, a)
        ang = np.arange(8) * (np.pi / 4)
        side = np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b  # (8, 3)
        tool = np.concatenate([side, side + f, side - 0.5 * f, -f[None]], axis=0)
        J = tcp_jacobian(q0)
        dq = damped_least_squares(J, tool.T, _DAMPING).T
        dq /= np.maximum(np.linalg.norm(dq, axis=1, keepdims=True), 1e-12)
        parts = [dq]
        if gradient is not None and np.linalg.norm(gradient) > 1e-9:
            null = _null_space_part(J, gradient)
            if np.linalg.norm(null) > 1e-9:
                null /= np.linalg.norm(null)
                parts += [null[None], dq + null[None]]
        dirs = np.concatenate([*parts, self._random], axis=0)
        norm = np.linalg.norm(dirs, axis=1, keepdims=True)
        return dirs[norm[:, 0] > 1e-9] / norm[norm[:, 0] > 1e-9]

    def cost(self, shield: ShieldOps, q: FloatArray, p_intent: FloatArray) -> tuple[FloatArray, FloatArray]:
        r"""The cost ``(N,)`` of ending at configurations ``q`` ``(N, 7)`` (module docstring),
        :math:`(1 - f + w)\,\lVert p_I - \mathrm{tcp}(q)\rVert`, and the end of each free
        stretch of the continuation ``(N, 7)`` (``q`` itself where none is free)."""
        c = self.config
        p = _tcp(q)
        gap = p_intent[None] - p  # (N, 3)
        steps = np.empty_like(q)
        for i in range(len(q)):
            steps[i] = damped_least_squares(tcp_jacobian(q[i]), gap[i], _DAMPING)
        big = np.max(np.abs(steps), axis=1, keepdims=True)
        steps *= np.minimum(1.0, c.continuation / np.maximum(big, 1e-12))
        s = np.arange(1, _SAMPLES + 1) / _SAMPLES
        pts = q[:, None] + s[None, :, None] * steps[:, None]  # (N, S, 7)
        hc, hj = shield.configuration_barriers(pts.reshape(-1, 7))
        bad = ((hc < 0) | (hj < 0)).reshape(len(q), _SAMPLES)
        n_free = np.where(bad.any(axis=1), np.argmax(bad, axis=1), _SAMPLES)
        dist = np.linalg.norm(gap, axis=1)
        reach = q + (n_free / _SAMPLES)[:, None] * steps
        return (1.0 - n_free / _SAMPLES) * dist + c.approach * dist, reach

    def plan(self, shield: ShieldOps, q0: FloatArray, v0: FloatArray) -> tuple[DetourPlan | None, str]:
        """The detour from the reference state ``(q0, v0)`` ``(7,)`` each, or None, with a
        sentence on what was found: the planned one (:meth:`searched`), and where none is taken
        the best verified local one (:meth:`local`); without ``search_first`` in the other order.
        Counts and remembers the stall either way."""
        c = self.config
        p_i = self.intent(q0, shield.config.dt)
        tries = [self.local, self.searched]
        if c.search_first:
            tries.reverse()
        self._stalls.append(_tcp(q0[None])[0])  # local candidates ending here are dropped too
        whys = []
        for attempt in tries:
            found, why = attempt(shield, q0, v0, p_i)
            if found is not None:
                self.taken += 1
                return found, why
            if why:
                whys.append(why)
        self.refused += 1
        return None, "refused: " + "; ".join(whys)

    def local(
        self, shield: ShieldOps, q0: FloatArray, v0: FloatArray, p_i: FloatArray
    ) -> tuple[DetourPlan | None, str]:
        """The cheapest verified local detour towards the intent ``p_i`` ``(3,)`` (module
        docstring), or None and why.

        Each candidate end :math:`q_d` gives two plans: to :math:`q_d`, and on from there along
        the free stretch of its continuation (past what blocked the push, when it verifies),
        each costed where it ends."""
        c = self.config
        p0 = _tcp(q0[None])[0]
        stay = float(self.cost(shield, q0[None], p_i)[0][0])
        dirs = self.directions(q0, p_i - p0, shield.barriers.collision_gradient(q0[None], shield.verifier.t0)[1][0])
        lim = shield.limits
        # shortest first: at equal cost the stable sort keeps the shorter detour
        ends = (q0[None, None] + np.asarray(c.lengths)[:, None, None] * dirs[None]).reshape(-1, 7)
        ends = np.clip(ends, lim.q_min + lim.joint_margin, lim.q_max - lim.joint_margin)
        keep = np.ones(len(ends), bool)
        tcp_end = _tcp(ends)
        for s in self._stalls:
            keep &= np.linalg.norm(tcp_end - s[None], axis=1) > c.tabu
        ends = ends[keep]
        if not len(ends):
            return None, "every local candidate ends at an earlier stall"
        cost1, reach = self.cost(shield, ends, p_i)
        on = np.flatnonzero(np.max(np.abs(reach - ends), axis=1) > 1e-3)
        cost2 = self.cost(shield, reach[on], p_i)[0]
        legs = [[e] for e in ends] + [[ends[i], reach[i]] for i in on]
        costs = np.concatenate([cost1, cost2])
        order = np.argsort(costs, kind="stable")
        better = order[costs[order] <= stay - c.min_gain]
        if not better.size:
            return None, f"no local candidate opens the way ({len(legs)} looked at, staying costs {stay:.3f} m)"
        built = [self._towards(shield, q0, v0, legs[i], c.max_decisions) for i in better]
        plans = [p for p, _ in built]
        rep = shield.verify_plans(q0, v0, plans)
        safe = np.flatnonzero(rep.safe)
        if not safe.size:
            return None, f"none of the {len(plans)} local candidates that open the way verified"
        i = int(safe[0])  # the cheapest verified one (sorted by cost)
        self.remaining = built[i][1]  # the motion; the agent's targets take over during the stop
        why = (
            f"taken: stalled {c.window} decisions; {built[i][1]} decisions in {len(legs[better[i]])} leg(s) to a "
            f"point with {costs[better[i]]:.3f} m of cost left (staying: {stay:.3f} m; {safe.size} of "
            f"{len(plans)} verified)"
        )
        return DetourPlan(plans[i], float(rep.min_barrier.min(axis=1)[i]), why), why

    def searched(
        self, shield: ShieldOps, q0: FloatArray, v0: FloatArray, p_i: FloatArray
    ) -> tuple[DetourPlan | None, str]:
        """The planned detour towards the intent ``p_i`` ``(3,)``
        (:func:`~cadp_gym.safety.detour_search.search_detour`) as shaped steps along its path,
        ``search_decisions`` at most, then the stop, if the shield verifies it; or None and why
        ("" where the search is off)."""
        c = self.config
        if c.search is None:
            return None, ""
        if not search_available():
            return None, "no planned detour (OMPL does not import: pip install cadp_gym[expert])"
        p0 = _tcp(q0[None])[0]
        for s0, si in self._dead_ends:  # a search from here, for the same intent, found nothing
            if np.linalg.norm(p0 - s0) <= c.tabu and np.linalg.norm(p_i - si) <= 2 * c.tabu:
                return None, "no planned detour: a search from here for the same intent found none before"
        path, found = search_detour(shield, q0, p_i, c.search)
        if path is None:
            self._dead_ends.append((p0, p_i))
            return None, f"no planned detour: {found}"
        plans, moving = self._planned_plans(shield, q0, p_i, path)
        rep = shield.verify_plans(q0, v0, plans)
        safe = np.flatnonzero(rep.safe)
        if not safe.size:
            self._dead_ends.append((p0, p_i))
            return None, f"the planned detour ({found}) did not verify"
        i = int(safe[0])  # the way opened first, else the whole path
        self.remaining = moving[i]
        cut = "until the way opens" if i == 0 and len(plans) > 1 else "the whole way"
        why = f"taken: stalled {c.window} decisions; planned, {moving[i]} decisions ({cut}) along {found}"
        return DetourPlan(plans[i], float(rep.min_barrier.min(axis=1)[i]), why), why

    def _planned_plans(
        self, shield: ShieldOps, q0: FloatArray, p_i: FloatArray, path: FloatArray
    ) -> tuple[list[FloatArray], list[int]]:
        """The plans ``(K, 2, 7)`` of a searched ``path`` ``(P, 7)`` and their decisions of motion:
        the path timed (:func:`~cadp_gym.safety.detour_search.time_polyline`, ``search_decisions``
        at most, then a stop), preceded by its head up to the first waypoint from which the way
        to the intent is open (the continuation's free share 1, at a cost ``min_gain`` below
        staying), then a stop: the agent, pushing again from there, no longer meets what stalled
        it."""
        c = self.config
        timed = time_polyline(path, shield.limits, shield.config.dt)
        if len(timed) > c.search_decisions:  # too long: its head, then a stop
            head = timed[: c.search_decisions]
            timed = np.concatenate([head, shield.stop(head[-1, 0], head[-1, 1])], axis=0)
            n_whole = c.search_decisions
        else:
            n_whole = len(timed) - 1
        plans, moving = [timed], [n_whole]
        if n_whole > 1:
            stay = float(self.cost(shield, q0[None], p_i)[0][0])
            q = timed[:n_whole, 0]
            dist = np.linalg.norm(p_i[None] - _tcp(q), axis=1)
            cost = self.cost(shield, q, p_i)[0]
            open_ = (cost <= c.approach * dist + 1e-9) & (cost <= stay - c.min_gain)
            k = int(np.argmax(open_)) if open_.any() else -1
            if 0 <= k < n_whole - 1:
                head = timed[: k + 1]
                plans.insert(0, np.concatenate([head, shield.stop(head[-1, 0], head[-1, 1])], axis=0))
                moving.insert(0, k + 1)
        return plans, moving

    @staticmethod
    def _towards(
        shield: ShieldOps,
        q0: FloatArray,
        v0: FloatArray,
        legs: list[FloatArray],
        each: int,
    ) -> tuple[FloatArray, int]:
        """Waypoints ``(K, 2, 7)``: shaped steps from ``(q0, v0)`` towards each configuration of
        ``legs`` in turn, at most ``each`` decisions each (fewer once there), then the stop; and the
        number of steps."""
        q, v = q0, v0
        out: list[FloatArray] = []
        for end in legs:
            for _ in range(each):
                q, v = shield.shape_segment(q, v, end)
                out.append(np.stack([q, v]))
                if np.max(np.abs(q - end)) < 1e-3:
                    break
        tail = shield.stop(q, v) if np.any(v) else np.stack([q, np.zeros(7)])[None]
        return np.concatenate([np.stack(out), tail], axis=0), len(out)


def _null_space_part(J: FloatArray, g: FloatArray) -> FloatArray:
    r"""The part of the joint vector ``g`` ``(7,)`` that leaves the TCP where it is (to the damping),
    :math:`(I - J^+ J)\,g` with the damped pseudo-inverse of ``J`` ``(3, 7)``."""
    return g - damped_least_squares(J, J @ g, _DAMPING)


def _tcp(q: FloatArray) -> FloatArray:
    """TCP positions ``(N, 3)`` of configurations ``(N, 7)``."""
    return RobotModel.tcp(RobotModel.frames(np.asarray(q, dtype=np.float64)))
