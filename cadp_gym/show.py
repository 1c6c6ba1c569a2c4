"""``python -m cadp_gym.show ID --out FILE.png``: a picture of a scenario's layout.

Optionally rolls the episode out for ``--steps`` decisions with a random or zero agent first, and
``--depth`` writes the depth image instead of the colour one: near bright, far dark, normalised
over the depth range of what the camera sees (the background, at the far clipping plane, black).
The picture is labelled with the scenario id and the seed (``--no-label``: not). The goal is the
magenta sphere. A whole episode of any shipped agent as a GIF: ``python -m benchmarks.video``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import Any

from cadp_gym.cli import plain

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import mujoco
import numpy as np

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.registration import ENV_IDS

__all__ = ["depth_far", "depth_to_gray", "label_image", "main", "save_png"]


DEPTH_FLOOR = 40  # the grey of the farthest geometry in a depth picture (the background: 0)


def depth_far(model: mujoco.MjModel) -> float:
    """The far clipping distance of ``model``'s renderer (m): where a depth image has no geometry."""
    return float(model.vis.map.zfar * model.stat.extent)


def depth_to_gray(depth: np.ndarray, far: float | None = None) -> np.ndarray:
    r"""A depth image ``(H, W)`` (m) as ``(H, W)`` uint8, near bright.

    The scene's pixels (finite, nearer than ``0.999 far``; all finite ones without ``far``) are
    mapped linearly from their own nearest :math:`d_0` (255) to their farthest :math:`d_1`
    (``DEPTH_FLOOR``): :math:`g = g_1 + (255 - g_1) (d_1 - d) / (d_1 - d_0)`; the others (the
    background) are 0, darker than anything in the scene.
    """
    d = np.asarray(depth, dtype=np.float64)
    scene = np.isfinite(d)
    if far is not None:
        scene &= d < 0.999 * far
    if not scene.any():
        return np.zeros(d.shape, dtype=np.uint8)
    lo, hi = float(d[scene].min()), float(d[scene].max())
    gray = DEPTH_FLOOR + (255.0 - DEPTH_FLOOR) * (hi - d) / max(hi - lo, 1e-9)
    return np.rint(np.where(scene, gray, 0.0)).astype(np.uint8)


def label_image(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` (``(H, W, 3)`` or ``(H, W)`` uint8) with ``text`` in white on a dark band, top left."""
    from PIL import Image, ImageDraw, ImageFont

    pic = Image.fromarray(np.ascontiguousarray(image))
    draw = ImageDraw.Draw(pic)
    font = ImageFont.load_default(size=max(12, pic.height // 30))
    x0, y0, x1, y1 = draw.textbbox((8, 6), text, font=font)
    dark: int | tuple[int, int, int] = 30 if pic.mode == "L" else (30, 30, 30)
    white: int | tuple[int, int, int] = 255 if pic.mode == "L" else (255, 255, 255)
    draw.rectangle((x0 - 5, y0 - 4, x1 + 5, y1 + 4), fill=dark)
    draw.text((8, 6), text, font=font, fill=white)
    return np.asarray(pic)


def save_png(image: np.ndarray, path: str, label: str | None = None, far: float | None = None) -> None:
    """Write an ``(H, W, 3)`` uint8 image, or an ``(H, W)`` depth image (:func:`depth_to_gray`
    with ``far``), as PNG, with ``label`` on it where given."""
    from PIL import Image

    if image.ndim == 2:
        image = depth_to_gray(image, far)
    if label:
        image = label_image(image, label)
    Image.fromarray(np.ascontiguousarray(image)).save(path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cadp_gym.show", description=plain(__doc__))
    parser.add_argument("env_id", choices=ENV_IDS, help="registered scenario id")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--seed", type=int, default=0, help="reset seed (the layout)")
    parser.add_argument("--steps", type=int, default=0, help="decisions to roll out before the picture")
    parser.add_argument("--agent", choices=("zero", "random"), default="zero", help="agent of the roll-out")
    parser.add_argument("--depth", action="store_true", help="write the depth image")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--no-label", action="store_true", help="no scenario id and seed on the picture")
    args = parser.parse_args(argv)

    env = gym.make(
        args.env_id,
        render_mode="depth_array" if args.depth else "rgb_array",
        render_width=args.width,
        render_height=args.height,
    )
    obs, info = env.reset(seed=args.seed)
    env.action_space.seed(args.seed)
    for _ in range(args.steps):
        action = env.action_space.sample()
        if args.agent == "zero":
            action = np.zeros_like(action)
        obs, _reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    frame = env.render()
    assert isinstance(frame, np.ndarray)
    label = f"{args.env_id}  seed {args.seed}"
    if args.steps:
        label += f"  after {args.steps} {args.agent} decisions"
    u: Any = env.unwrapped
    far = depth_far(u.model) if args.depth else None
    save_png(frame, args.out, label=None if args.no_label else label, far=far)
    n = int(obs["obstacle_mask"].sum())
    print(f"{args.env_id} seed={args.seed}: {n} obstacles, min distance {info['min_distance']:.3f} m -> {args.out}")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
