"""cadp_gym.show: depth pictures normalised over the scene, labelled pictures."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401
from cadp_gym.show import DEPTH_FLOOR, depth_far, depth_to_gray, label_image

GL = pytest.mark.skipif(os.environ.get("MUJOCO_GL") not in ("egl", "osmesa", "glfw"), reason="no GL backend")


def test_depth_is_normalised_over_the_scene_not_the_far_plane() -> None:
    far = 500.0
    d = np.array([[1.0, 2.0], [1.5, far]])  # the background at the far plane
    np.testing.assert_array_equal(depth_to_gray(d, far), [[255, DEPTH_FLOOR], [148, 0]])
    # without far the farthest pixel is geometry too; non-finite pixels are background
    np.testing.assert_array_equal(depth_to_gray(np.array([[1.0, 3.0, np.inf]])), [[255, DEPTH_FLOOR, 0]])
    assert not depth_to_gray(np.full((2, 2), far), far).any()  # nothing but background


def test_a_label_changes_only_its_corner() -> None:
    image = np.zeros((120, 400, 3), np.uint8)
    out = label_image(image, "CADP-Cluttered-v0  seed 3")
    changed = np.argwhere(np.any(out != image, axis=-1))
    assert changed.size and changed[:, 0].max() < 40 and changed[:, 1].max() < 300
    assert (out == 255).all(axis=-1).any()  # white text
    gray = label_image(np.zeros((120, 400), np.uint8), "seed 3")  # a depth picture's
    assert gray.shape == (120, 400) and gray.max() > 200


@GL
def test_depth_picture_of_a_scenario_has_many_grey_levels() -> None:
    env = gym.make("CADP-Cluttered-v0", render_mode="depth_array", render_width=160, render_height=120)
    env.reset(seed=0)
    gray = depth_to_gray(env.render(), depth_far(env.unwrapped.model))
    env.close()
    assert len(np.unique(gray)) > 50  # the far plane's normalisation left 4
    assert (gray == 0).any() and gray.max() == 255  # the sky, the nearest geometry


@GL
def test_show_writes_a_labelled_png(tmp_path) -> None:
    from PIL import Image

    from cadp_gym.show import main

    args = ["CADP-NovelObstacle-v0", "--seed", "2", "--width", "240", "--height", "160"]
    assert main([*args, "--out", str(tmp_path / "a.png")]) == 0
    assert main([*args, "--out", str(tmp_path / "b.png"), "--no-label"]) == 0
    assert main([*args, "--out", str(tmp_path / "d.png"), "--depth"]) == 0
    a, b = (np.asarray(Image.open(tmp_path / f)) for f in ("a.png", "b.png"))
    differ = np.argwhere(np.any(a != b, axis=-1))
    assert differ.size and differ[:, 0].max() < 30  # only the label's band
    assert np.asarray(Image.open(tmp_path / "d.png")).ndim == 2
