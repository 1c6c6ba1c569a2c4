"""Validation and serialisation of obstacles and scenes: round trips and helpful errors."""

from __future__ import annotations

import json
import math
from typing import Any, cast

import numpy as np
import pytest
from hypothesis import given
from scene_testlib import obstacles, scenes

from cadp_gym.exceptions import InvalidObstacleError, InvalidSceneError
from cadp_gym.scene import Obstacle, Scene

GOOD: dict[str, Any] = {"type": "box", "pos": [0.1, 0.2, 0.3], "size": [0.1, 0.1, 0.2]}


def _plain(x: object) -> bool:
    """Only JSON's own types: dict with str keys, list, str, float, None."""
    if isinstance(x, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in x.items())
    if isinstance(x, list):
        return all(_plain(v) for v in x)
    return x is None or type(x) in (str, float)


@given(scenes())
def test_scene_round_trip(scene: Scene) -> None:
    d = scene.to_dict()
    assert _plain(d)
    text = json.dumps(d)
    assert Scene.from_dict(json.loads(text)) == scene
    assert Scene.from_json(scene.to_json()) == scene
    assert Scene.from_json(scene.to_json(indent=2)) == scene


@given(obstacles())
def test_obstacle_round_trip_is_exact(o: Obstacle) -> None:
    assert Obstacle.from_dict(json.loads(json.dumps(o.to_dict()))) == o
    assert Obstacle(**o.to_dict()) == o  # normalising the quaternion again changes nothing


def test_fields_are_converted_to_float_tuples() -> None:
    o = Obstacle(
        "capsule",
        np.array([1, 2, 3]),
        [0.1, 0.2, 0],
        quat=np.array([2.0, 0, 0, 0]),
        velocity=(float(np.float32(1)), 0.0, 0.0),
        appear_time=cast(float, np.int64(1)),
    )
    assert o.pos == (1.0, 2.0, 3.0) and all(type(v) is float for v in o.pos)
    assert o.quat == (1.0, 0.0, 0.0, 0.0)
    assert type(o.appear_time) is float and type(o.velocity[0]) is float
    mixed: list[Any] = [np.float32(1), np.int8(0), 0.0]
    assert Obstacle("sphere", mixed, (1, 0, 0)).pos == (1.0, 0.0, 0.0)
    assert hash(o) == hash(Obstacle(**o.to_dict()))
    s = Scene([o], table_height=np.float64(0.5))
    assert isinstance(s.obstacles, tuple) and type(s.table_height) is float


def test_unused_size_entries_are_kept_but_ignored() -> None:
    a = Obstacle("sphere", (0, 0, 0), (0.5, 3.0, 0))
    b = Obstacle("sphere", (0, 0, 0), (0.5, 0, 0))
    p = np.array([[1.0, 0, 0], [0, 0, 2]])
    assert a.size == (0.5, 3.0, 0.0)
    np.testing.assert_array_equal(a.signed_distance(p), b.signed_distance(p))


BAD_OBSTACLES = [
    ({**GOOD, "type": "cone"}, r"type must be one of \['box', 'sphere', 'cylinder', 'capsule'\]"),
    ({**GOOD, "type": 3}, "type must be one of"),
    ({**GOOD, "type": "sphere", "size": [-0.1, 0, 0]}, r"size\[0\] must be > 0 for a sphere"),
    ({**GOOD, "type": "cylinder", "size": [0.1, 0, 0]}, r"size\[1\] must be > 0 .*half-height"),
    ({**GOOD, "type": "sphere", "size": [0.1, -1, 0]}, r"size\[1\] must be >= 0 \(unused\)"),
    ({**GOOD, "size": [0.1, 0.1, math.inf]}, r"size\[2\] must be finite"),
    ({**GOOD, "size": [0.1, 0.1]}, "size must have 3 entries"),
    ({**GOOD, "pos": [0.0, math.nan, 0.0]}, r"pos\[1\] must be finite"),
    ({**GOOD, "pos": "0 0 0"}, "pos must be a sequence of 3 real numbers"),
    ({**GOOD, "pos": [0, "1", 0]}, r"pos\[1\] must be a real number"),
    ({**GOOD, "pos": [0, True, 0]}, r"pos\[1\] must be a real number"),
    ({**GOOD, "pos": np.zeros((1, 3))}, r"pos must be 3 real numbers, got an array of shape"),
    ({**GOOD, "velocity": [0, 0, math.inf]}, r"velocity\[2\] must be finite"),
    ({**GOOD, "quat": [0, 0, 0, 0]}, "quat must be a nonzero quaternion"),
    ({**GOOD, "quat": [1, 0, 0]}, "quat must have 4 entries"),
    ({**GOOD, "appear_time": -1.0}, "appear_time must be >= 0"),
    ({**GOOD, "appear_time": math.nan}, "appear_time must be finite"),
    ({**GOOD, "appear_time": "soon"}, "appear_time must be a real number"),
    ({**GOOD, "name": 7}, "name must be a str"),
    ({"type": "box", "pos": [0, 0, 0]}, r"missing key\(s\) \['size'\]"),
    ({**GOOD, "colour": "red"}, r"unknown key\(s\) \['colour'\]"),
    ([GOOD], "an obstacle must be a mapping, got list"),
]


@pytest.mark.parametrize(("data", "message"), BAD_OBSTACLES)
def test_malformed_obstacles_raise(data: Any, message: str) -> None:
    with pytest.raises(InvalidObstacleError, match=message):
        Obstacle.from_dict(data)
    # ...and from inside a scene, with the obstacle's index
    with pytest.raises(InvalidObstacleError, match=r"obstacles\[1\]: .*" + message):
        Scene.from_dict({"obstacles": [GOOD, data]})


def test_obstacle_error_names_the_obstacle() -> None:
    with pytest.raises(InvalidObstacleError, match=r"Obstacle 'shelf'\.pos\[0\]"):
        Obstacle("box", (math.nan, 0, 0), (1, 1, 1), name="shelf")


BAD_SCENES = [
    ([GOOD], "a scene must be a mapping, got list"),
    ({}, r"missing key\(s\) \['obstacles'\]"),
    ({"obstacles": [], "table": 0.0}, r"unknown key\(s\)"),
    ({"obstacles": GOOD}, "'obstacles' must be a list of obstacle mappings, got dict"),
    ({"obstacles": "box"}, "'obstacles' must be a list"),
    ({"obstacles": [], "table_height": math.nan}, "table_height must be finite"),
    ({"obstacles": [], "table_height": "low"}, "table_height must be a real number"),
    ({"obstacles": [{**GOOD, "name": "a"}, {**GOOD, "name": "a"}]}, "duplicate obstacle name 'a'"),
]


@pytest.mark.parametrize(("data", "message"), BAD_SCENES)
def test_malformed_scenes_raise(data: Any, message: str) -> None:
    with pytest.raises(InvalidSceneError, match=message):
        Scene.from_dict(data)


def test_scene_constructor_validates() -> None:
    o = Obstacle(**GOOD)
    with pytest.raises(InvalidSceneError, match=r"obstacles\[1\] must be an Obstacle, got dict"):
        Scene((o, GOOD))  # type: ignore[arg-type]
    with pytest.raises(InvalidSceneError, match="must be a sequence of Obstacle"):
        Scene(o)  # type: ignore[arg-type]
    # empty names may repeat
    assert len(Scene([o, o])) == 2


def test_from_json_errors() -> None:
    with pytest.raises(InvalidSceneError, match="could not be parsed"):
        Scene.from_json("{not json")
    with pytest.raises(InvalidSceneError, match="must be a mapping"):
        Scene.from_json("[]")


def test_errors_are_value_errors() -> None:
    with pytest.raises(ValueError):
        Obstacle.from_dict({**GOOD, "type": "cone"})
    with pytest.raises(ValueError):
        Scene.from_dict({})


def test_scene_helpers() -> None:
    a = Obstacle(**{**GOOD, "name": "a"})
    b = Obstacle("sphere", (0, 0, 1), (0.2, 0, 0), name="b")
    s = Scene((a,)).with_obstacles(b)
    assert len(s) == 2 and list(s) == [a, b]
    assert s["b"] is b and s[0] is a
    with pytest.raises(KeyError):
        s["c"]
    assert s.replace(table_height=None).table_height is None
    with pytest.raises(InvalidSceneError, match="duplicate"):
        s.with_obstacles(a)
    assert Scene.from_dict({"obstacles": []}) == Scene()  # table_height defaults to 0.0
    assert Scene.from_dict({"obstacles": [], "table_height": None}).table_height is None
