r"""Key configurations (Section IV-A, Eq. 4-5): selection from demonstrations and the scene encoding.

Arrays in, arrays out: no torch, no MuJoCo.

**Selection.** Candidates are the ``M`` demonstrated configurations :math:`q_m` ``(M, 7)``, each
with its signed distance :math:`\mathrm{SDF}_m` (m) in the scene of its own demonstration and the
index of that demonstration. ``K`` of them are picked greedily; at round ``k`` (selected set
:math:`\bar Q_k`) the next one maximises

.. math::
    \mathrm{Score}(q) = \alpha_1 S_1(q) + \alpha_2 S_2(q) + \alpha_3 S_3(q),

.. math::
    S_1 = \exp\!\big(-\max(\mathrm{SDF}(q), 0) / \sigma_{prox}\big) \in (0, 1], \qquad
    S_2 = \frac{\min_{\bar q \in \bar Q_k} \lVert q - \bar q \rVert}
               {\max_{q'} \min_{\bar q \in \bar Q_k} \lVert q' - \bar q \rVert} \in [0, 1]
    \ (S_2 = 1 \text{ while } \bar Q_k = \emptyset),

.. math::
    S_3 = \frac{1}{N} \sum_{i=1}^{N} \mathbb{I}\big[\min_{q' \in \xi_i} \lVert q - q' \rVert \le r\big] \in [0, 1],

i.e. Eq. 5's proximity, diversity and frequency, each brought to ``[0, 1]`` so that the weights
:math:`\alpha_i` are comparable (the paper leaves the normalisation open; see
docs/paper-notes.md). :math:`S_3` counts the demonstrations that pass within ``r`` rad of
:math:`q` (a continuous configuration lies exactly on a demonstration only if it was taken from
it). Ties are broken by a seeded random order of the candidates, and more than
``max_candidates`` candidates are thinned by a seeded draw without replacement: the selection
is a deterministic function of its inputs and the seed.

**Encoding.** The key configurations :math:`\bar q^k` ``(K, 7)`` encode a scene by the signed
distances of the robot's sphere cover at them, :math:`e_k = \mathrm{SDF}(\bar q^k, t)` ``(K,)``
(:meth:`cadp_gym.safety.barriers.Barriers.sdf`), and its critical ones are the ``n`` with the
smallest :math:`e_k`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.safety.barriers import Barriers

__all__ = [
    "KeyConfigurations",
    "KeySelectionSettings",
    "SceneEncoding",
    "encode_scene",
    "score_terms",
    "select_key_configurations",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
_FORMAT = "cadp-key-configurations"
_VERSION = 1


@dataclass(frozen=True)
class KeySelectionSettings:
    """Weights and scales of the score (Eq. 4-5), validated on construction.

    Attributes:
        k: number of key configurations ``K`` (the paper's :math:`K_{base}` is 100).
        weights: :math:`(\\alpha_1, \\alpha_2, \\alpha_3)` of proximity, diversity, frequency (>= 0,
            not all 0).
        sigma_prox: :math:`\\sigma_{prox}` (m) of :math:`S_1`.
        frequency_radius: ``r`` (rad) of :math:`S_3`.
        max_candidates: candidates kept (a seeded draw) before the greedy loop, which costs
            ``O(K M)`` distances and ``S_3`` ``O(M N_{conf})``.
        seed: seed of the thinning and of the tie-breaking order.
    """

    k: int = 32
    weights: tuple[float, float, float] = (1.0, 1.0, 0.5)
    sigma_prox: float = 0.05
    frequency_radius: float = 0.3
    max_candidates: int = 4000
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1:
            raise ValueError(f"KeySelectionSettings.k must be an int >= 1, got {self.k!r}")
        w = tuple(float(x) for x in self.weights)
        if len(w) != 3 or not all(math.isfinite(x) and x >= 0 for x in w) or sum(w) == 0:
            raise ValueError(
                f"KeySelectionSettings.weights must be 3 finite numbers >= 0, not all 0, got {self.weights!r}"
            )
        object.__setattr__(self, "weights", w)
        for name in ("sigma_prox", "frequency_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"KeySelectionSettings.{name} must be a finite number > 0, got {v!r}")
        if isinstance(self.max_candidates, bool) or not isinstance(self.max_candidates, int) or self.max_candidates < 1:
            raise ValueError(f"KeySelectionSettings.max_candidates must be an int >= 1, got {self.max_candidates!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"KeySelectionSettings.seed must be an int, got {self.seed!r}")


@dataclass(frozen=True, eq=False)
class KeyConfigurations:
    """``K`` selected key configurations and where they came from.

    Attributes:
        q: ``(K, 7)`` the configurations, in selection order (read-only).
        scores: ``(K,)`` the score of each when it was picked.
        dataset_id: the identity of the source dataset (given by the caller, e.g. a Minari id
            with its version or a hash); checkpoints compare it.
        settings: the selection settings.
    """

    q: FloatArray
    scores: FloatArray
    dataset_id: str
    settings: KeySelectionSettings

    def __post_init__(self) -> None:
        q = np.array(self.q, dtype=np.float64)
        s = np.array(self.scores, dtype=np.float64).reshape(-1)
        if q.ndim != 2 or q.shape[1] != 7 or q.shape[0] < 1 or not np.all(np.isfinite(q)):
            raise ValueError(f"KeyConfigurations.q must be finite (K, 7) with K >= 1, got shape {q.shape}")
        if s.shape != (q.shape[0],):
            raise ValueError(f"KeyConfigurations.scores must be ({q.shape[0]},), got {s.shape}")
        if not isinstance(self.dataset_id, str) or not self.dataset_id:
            raise ValueError(f"KeyConfigurations.dataset_id must be a non-empty string, got {self.dataset_id!r}")
        if not isinstance(self.settings, KeySelectionSettings):
            raise TypeError(f"KeyConfigurations.settings must be KeySelectionSettings, got {type(self.settings)}")
        q.setflags(write=False)
        s.setflags(write=False)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "scores", s)

    def __len__(self) -> int:
        return int(self.q.shape[0])

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict[str, object]:
        """JSON-ready dict (floats written with ``repr`` precision, so a round trip is exact)."""
        st = self.settings
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "dataset_id": self.dataset_id,
            "q": self.q.tolist(),
            "scores": self.scores.tolist(),
            "settings": {
                "k": st.k,
                "weights": list(st.weights),
                "sigma_prox": st.sigma_prox,
                "frequency_radius": st.frequency_radius,
                "max_candidates": st.max_candidates,
                "seed": st.seed,
            },
        }

    @classmethod
    def from_dict(cls, d: object) -> KeyConfigurations:
        """Inverse of :meth:`to_dict`; a malformed dict raises ``ValueError``."""
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise ValueError(f"not a key-configuration record (format {_FORMAT!r} expected)")
        if d.get("version") != _VERSION:
            raise ValueError(f"key-configuration record version {d.get('version')!r}, expected {_VERSION}")
        try:
            st = dict(d["settings"])
            st["weights"] = tuple(st["weights"])
            return cls(np.asarray(d["q"]), np.asarray(d["scores"]), d["dataset_id"], KeySelectionSettings(**st))
        except (KeyError, TypeError) as e:
            raise ValueError(f"malformed key-configuration record: {e}") from e

    def save(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON to ``path``; returns the path."""
        p = Path(path)
        p.write_text(json.dumps(self.to_dict(), indent=1))
        return p

    @classmethod
    def load(cls, path: str | Path) -> KeyConfigurations:
        """Read a file written by :meth:`save` (``ValueError`` if it is not one)."""
        try:
            d = json.loads(Path(path).read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not JSON: {e}") from e
        return cls.from_dict(d)


@dataclass(frozen=True, eq=False)
class SceneEncoding:
    """The key-configuration encoding of a scene: ``sdf`` ``(K,)`` (m) and ``critical`` ``(n,)`` the
    indices of the ``n`` smallest distances, closest first."""

    sdf: FloatArray
    critical: IntArray


def _candidates(
    configurations: ArrayLike, sdf: ArrayLike, demo_index: ArrayLike
) -> tuple[FloatArray, FloatArray, IntArray]:
    q = np.asarray(configurations, dtype=np.float64)
    d = np.asarray(sdf, dtype=np.float64).reshape(-1)
    i = np.asarray(demo_index).reshape(-1)
    if q.ndim != 2 or q.shape[1] != 7 or q.shape[0] == 0:
        raise ValueError(f"configurations must be (M, 7) with M >= 1, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("configurations must be finite")
    if d.shape != (q.shape[0],) or np.any(np.isnan(d)):
        raise ValueError(f"sdf must be ({q.shape[0]},) numbers (+inf allowed), got shape {d.shape}")
    if i.shape != (q.shape[0],) or not np.issubdtype(i.dtype, np.integer):
        raise ValueError(f"demo_index must be ({q.shape[0]},) integers, got {i.dtype} {i.shape}")
    return q, d, i.astype(np.intp)


def _frequency(cand: FloatArray, q: FloatArray, demo: IntArray, radius: float) -> FloatArray:
    """S_3 of ``cand`` (C, 7) against all configurations ``q`` (M, 7) of demonstrations ``demo``."""
    demos, inverse = np.unique(demo, return_inverse=True)
    hits = np.zeros((cand.shape[0], demos.size), dtype=bool)
    chunk = max(1, 2_000_000 // max(1, q.shape[0]))
    for a in range(0, cand.shape[0], chunk):
        c = cand[a : a + chunk]
        d2 = ((c[:, None, :] - q[None, :, :]) ** 2).sum(-1)  # (c, M)
        near = d2 <= radius * radius
        rows, cols = np.nonzero(near)
        hits[a + rows, inverse[cols]] = True
    return hits.mean(axis=1)


def score_terms(
    candidates: FloatArray, sdf: FloatArray, frequency: FloatArray, selected: FloatArray, sigma_prox: float
) -> FloatArray:
    """The three normalised terms ``(C, 3)`` of Eq. 5 for candidates ``(C, 7)`` given the selected
    set ``(k, 7)`` (see the module docstring); ``frequency`` ``(C,)`` is :math:`S_3`."""
    s1 = np.exp(-np.maximum(sdf, 0.0) / sigma_prox)
    if selected.shape[0] == 0:
        s2 = np.ones(candidates.shape[0])
    else:
        dmin = np.sqrt(((candidates[:, None, :] - selected[None, :, :]) ** 2).sum(-1)).min(axis=1)
        top = float(dmin.max())
        s2 = dmin / top if top > 0 else np.zeros_like(dmin)
    return np.stack([s1, s2, frequency], axis=1)


def select_key_configurations(
    configurations: ArrayLike,
    sdf: ArrayLike,
    demo_index: ArrayLike,
    dataset_id: str,
    settings: KeySelectionSettings | None = None,
) -> KeyConfigurations:
    r"""Greedy selection of ``settings.k`` key configurations (module docstring).

    Args:
        configurations: ``(M, 7)`` demonstrated configurations (all waypoints of all demos).
        sdf: ``(M,)`` each one's signed distance (m) in its demonstration's scene (``+inf``
            allowed: nothing there), e.g. ``Barriers(model, ObstacleField(scene), limits).sdf``.
        demo_index: ``(M,)`` the demonstration each configuration belongs to.
        dataset_id: the source dataset's identity, recorded in the result.
        settings: weights, scales, ``K`` and the seed.

    Returns ``K`` distinct candidates (fewer only if there are fewer distinct candidates); a
    candidate already picked is never picked again (its :math:`S_2` is 0 and it is masked).
    """
    st = KeySelectionSettings() if settings is None else settings
    if not isinstance(st, KeySelectionSettings):
        raise TypeError(f"settings must be KeySelectionSettings, got {type(settings).__name__}")
    q, d, demo = _candidates(configurations, sdf, demo_index)
    rng = np.random.default_rng(st.seed)
    order = rng.permutation(q.shape[0])[: st.max_candidates]  # thinning and tie-breaking order
    cand, cand_sdf = q[order], d[order]
    freq = _frequency(cand, q, demo, st.frequency_radius)
    w = np.asarray(st.weights)
    available = np.ones(cand.shape[0], dtype=bool)
    picked: list[int] = []
    scores: list[float] = []
    for _ in range(min(st.k, cand.shape[0])):
        sel = cand[picked]
        total = score_terms(cand, cand_sdf, freq, sel, st.sigma_prox) @ w
        if picked:
            dup = np.all(np.isclose(cand[:, None, :], sel[None, :, :], rtol=0.0, atol=1e-12), axis=-1).any(axis=1)
            available &= ~dup
        if not available.any():
            break
        j = int(np.argmax(np.where(available, total, -np.inf)))  # first maximum in the seeded order
        picked.append(j)
        scores.append(float(total[j]))
        available[j] = False
    return KeyConfigurations(cand[picked], np.asarray(scores), dataset_id, st)


def encode_scene(
    keys: KeyConfigurations | ArrayLike, barriers: Barriers, t: float = 0.0, n_critical: int = 4
) -> SceneEncoding:
    r"""The encoding :math:`e_k = \mathrm{SDF}(\bar q^k, t)` ``(K,)`` of the scene of ``barriers``
    (``Barriers(model, ObstacleField(scene), limits)``) and the ``n_critical`` closest key
    configurations' indices (ascending distance; ties by index)."""
    q = keys.q if isinstance(keys, KeyConfigurations) else np.asarray(keys, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 7:
        raise ValueError(f"key configurations must be (K, 7), got shape {q.shape}")
    if not isinstance(barriers, Barriers):
        raise TypeError(f"barriers must be a cadp_gym.safety.barriers.Barriers, got {type(barriers).__name__}")
    if isinstance(n_critical, bool) or not isinstance(n_critical, int) or n_critical < 0:
        raise ValueError(f"n_critical must be an int >= 0, got {n_critical!r}")
    value, _, _ = barriers.sdf(q, float(t))
    critical = np.argsort(value, kind="stable")[: min(n_critical, q.shape[0])].astype(np.intp)
    return SceneEncoding(value, critical)
