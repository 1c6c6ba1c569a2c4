"""``python -m cadp_gym.show ID --out FILE.png``: a picture of a scenario's layout.

Optionally rolls the episode out for ``--steps`` decisions with a random or zero agent first, and
``--depth`` writes the depth image (normalised to 0-255) instead of the colour one.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from cadp_gym.cli import plain

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.registration import ENV_IDS

__all__ = ["main", "save_png"]


def save_png(image: np.ndarray, path: str) -> None:
    """Write an (H, W, 3) uint8 image, or an (H, W) depth image (near = bright), as PNG."""
    from PIL import Image

    if image.ndim == 2:
        depth = image.astype(np.float64)
        finite = np.isfinite(depth)
        lo, hi = (depth[finite].min(), depth[finite].max()) if finite.any() else (0.0, 1.0)
        scaled = np.where(finite, (depth - lo) / max(hi - lo, 1e-9), 1.0)
        image = (255 * (1.0 - scaled)).astype(np.uint8)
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
    save_png(frame, args.out)
    n = int(obs["obstacle_mask"].sum())
    print(f"{args.env_id} seed={args.seed}: {n} obstacles, min distance {info['min_distance']:.3f} m -> {args.out}")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
