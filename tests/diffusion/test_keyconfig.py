"""Key configurations (Eq. 4-5): deterministic greedy selection, the score's properties, the
record's round trip, and the scene encoding = the batched SDF."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cadp_gym.robot import fr3
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import (
    KeyConfigurations,
    KeySelectionSettings,
    encode_scene,
    score_terms,
    select_key_configurations,
)
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene import Obstacle, Scene
from policies.diffusion.data import key_candidates
from policies.diffusion.demos import Demonstration


def _random_candidates(seed: int = 0, m: int = 300) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = fr3.Q_HOME + rng.uniform(-1, 1, size=(m, 7))
    sdf = rng.uniform(-0.02, 0.4, size=m)
    demo = rng.integers(0, 10, size=m)
    return q, sdf, demo


def test_selection_is_deterministic_for_a_seed() -> None:
    q, sdf, demo = _random_candidates()
    st = KeySelectionSettings(k=12, seed=3)
    a = select_key_configurations(q, sdf, demo, "d", st)
    b = select_key_configurations(q.copy(), sdf.copy(), demo.copy(), "d", st)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.scores, b.scores)
    assert len(a) == 12 and len(np.unique(a.q, axis=0)) == 12
    # every key configuration is one of the candidates
    assert all(np.any(np.all(q == k, axis=1)) for k in a.q)


def test_proximity_only_picks_the_closest_configurations() -> None:
    q, sdf, demo = _random_candidates(1)
    keys = select_key_configurations(q, sdf, demo, "d", KeySelectionSettings(k=5, weights=(1.0, 0.0, 0.0)))
    chosen = np.array([sdf[np.all(q == k, axis=1)][0] for k in keys.q])
    order = np.sort(np.maximum(sdf, 0.0))[:5]  # S1 saturates at SDF <= 0
    np.testing.assert_allclose(np.maximum(chosen, 0.0), order)
    assert np.all(np.diff(keys.scores) <= 1e-12)  # greedy on a fixed score: non-increasing


def test_diversity_only_is_farthest_point_sampling() -> None:
    q, sdf, demo = _random_candidates(2)
    keys = select_key_configurations(q, sdf, demo, "d", KeySelectionSettings(k=6, weights=(0.0, 1.0, 0.0)))
    for k in range(1, 6):
        dmin = np.linalg.norm(q[:, None] - keys.q[None, :k], axis=-1).min(axis=1)
        got = np.linalg.norm(keys.q[k] - keys.q[:k], axis=-1).min()
        assert got == pytest.approx(dmin.max())


def test_score_terms_are_normalised() -> None:
    q, sdf, _ = _random_candidates(3)
    freq = np.linspace(0, 1, q.shape[0])
    terms = score_terms(q, sdf, freq, q[:4], sigma_prox=0.05)
    assert terms.shape == (q.shape[0], 3)
    assert np.all((terms >= 0) & (terms <= 1))
    np.testing.assert_array_equal(terms[:4, 1], 0.0)  # already selected: no diversity
    assert terms[:, 1].max() == pytest.approx(1.0)
    s1 = terms[np.argsort(sdf), 0]
    assert np.all(np.diff(s1) <= 0)  # proximity falls with the distance
    np.testing.assert_array_equal(score_terms(q, sdf, freq, q[:0], 0.05)[:, 1], 1.0)  # empty set


def test_frequency_counts_demonstrations() -> None:
    # Configuration A lies on all three demonstrations, B on one: A's S3 is 1, B's 1/3.
    a, b = fr3.Q_HOME, fr3.Q_HOME + 1.0
    q = np.stack([a, a + 0.01, a - 0.01, b])
    demo = np.array([0, 1, 2, 2])
    keys = select_key_configurations(
        q, np.full(4, 1.0), demo, "d", KeySelectionSettings(k=1, weights=(0.0, 0.0, 1.0), frequency_radius=0.1)
    )
    assert np.linalg.norm(keys.q[0] - a) <= 0.03
    assert keys.scores[0] == pytest.approx(1.0)


def test_record_round_trip(tmp_path: Path) -> None:
    q, sdf, demo = _random_candidates(4)
    keys = select_key_configurations(q, sdf, demo, "minari:cadp/cluttered-v0", KeySelectionSettings(k=7, seed=9))
    back = KeyConfigurations.load(keys.save(tmp_path / "keys.json"))
    np.testing.assert_array_equal(back.q, keys.q)
    np.testing.assert_array_equal(back.scores, keys.scores)
    assert back.dataset_id == keys.dataset_id and back.settings == keys.settings
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not JSON"):
        KeyConfigurations.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="format"):
        KeyConfigurations.from_dict({"format": "other"})


@pytest.mark.parametrize(
    "kwargs",
    [dict(k=0), dict(weights=(0.0, 0.0, 0.0)), dict(weights=(1.0, -1.0, 0.0)), dict(sigma_prox=0.0), dict(seed=1.5)],
)
def test_bad_settings_raise(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        KeySelectionSettings(**kwargs)


def test_bad_candidates_raise() -> None:
    q, sdf, demo = _random_candidates()
    with pytest.raises(ValueError, match="configurations"):
        select_key_configurations(q[:, :6], sdf, demo, "d")
    with pytest.raises(ValueError, match="sdf"):
        select_key_configurations(q, sdf[:-1], demo, "d")
    with pytest.raises(ValueError, match="demo_index"):
        select_key_configurations(q, sdf, demo.astype(float), "d")
    with pytest.raises(ValueError, match="dataset_id"):
        select_key_configurations(q, sdf, demo, "")


def test_encoding_is_the_sdf_and_critical_are_the_closest() -> None:
    model, limits = RobotModel.fr3(), SafetyLimits()
    scene = Scene(
        [Obstacle("box", [0.45, 0.0, 0.35], [0.05, 0.2, 0.05]), Obstacle("sphere", [0.3, 0.4, 0.3], [0.07, 0, 0])]
    )
    bar = Barriers(model, ObstacleField(scene), limits)
    q, sdf, demo = _random_candidates(5)
    keys = select_key_configurations(q, sdf, demo, "d", KeySelectionSettings(k=10))
    enc = encode_scene(keys, bar, n_critical=3)
    np.testing.assert_array_equal(enc.sdf, bar.sdf(keys.q)[0])
    assert enc.sdf.shape == (10,) and enc.critical.shape == (3,)
    np.testing.assert_array_equal(np.sort(enc.sdf)[:3], enc.sdf[enc.critical])


def test_candidates_from_demonstrations(demos: list[Demonstration]) -> None:
    q, sdf, idx = key_candidates(demos, stride=5)
    assert q.shape[0] == sdf.shape[0] == idx.shape[0] == sum(len(range(0, len(d.plan), 5)) for d in demos)
    d0 = demos[0]
    bar = Barriers(RobotModel.fr3(), ObstacleField(d0.scene), SafetyLimits())
    np.testing.assert_allclose(sdf[idx == 0], bar.sdf(d0.plan[::5], np.arange(0, len(d0.plan), 5) * 0.1)[0])
    assert np.all(sdf >= SafetyLimits().delta_safe - 1e-9)  # the synthetic demonstrations are safe
