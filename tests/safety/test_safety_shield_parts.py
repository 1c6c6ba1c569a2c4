"""The shield's parts on their own: the observed scene's comparison and prediction, the key tracker."""

from __future__ import annotations

import numpy as np
import pytest

from cadp_gym.robot import fr3
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.key_tracker import KeyTracker
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.observed import ObservedScene
from cadp_gym.scene import Obstacle, Scene


def _scene(x: float, vx: float = 0.1) -> Scene:
    return Scene([Obstacle("sphere", (x, 0.0, 0.4), (0.05, 0.0, 0.0), velocity=(vx, 0.0, 0.0), name="a")])


def test_an_observation_moved_as_predicted_or_not() -> None:
    base = ObservedScene.of(_scene(0.5))
    assert base.same(ObservedScene.of(_scene(0.5)))
    assert not base.same(ObservedScene.of(_scene(0.52)))
    assert base.moved_as_predicted(ObservedScene.of(_scene(0.52)), 0.2)  # 0.1 m/s for 0.2 s
    assert not base.moved_as_predicted(ObservedScene.of(_scene(0.53)), 0.2)  # 1 cm off
    assert not base.moved_as_predicted(ObservedScene.of(_scene(0.52, vx=0.2)), 0.2)  # a new velocity


def test_the_key_tracker_finds_the_critical_keys() -> None:
    tracker = KeyTracker()
    tracker.encode(None, 0.0)  # no keys: nothing to encode, no barriers needed
    assert tracker.critical is None and np.isnan(tracker.critical_sdf)
    keys = np.stack([np.array(fr3.Q_HOME) + 0.1 * k for k in range(3)])
    tracker.set(keys, n_critical=2)
    with pytest.raises(ValueError, match="barriers"):
        tracker.encode(None, 0.0)
    barriers = Barriers(RobotModel.fr3(), ObstacleField(_scene(0.5)), SafetyLimits())
    tracker.encode(barriers, 0.0)
    crit = tracker.critical
    assert crit is not None and len(crit) == 2
    np.testing.assert_array_equal(tracker.critical_configurations, keys[crit])
    with pytest.raises(ValueError, match="n_critical"):
        tracker.set(keys, n_critical=0)
