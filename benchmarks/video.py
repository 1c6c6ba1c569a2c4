"""``python -m benchmarks.video ID --out FILE.gif``: one episode of a shipped agent as an animated GIF.

One frame per decision (10 Hz, played in real time), each labelled with the scenario, the seed,
the agent, the decision and, under ``CADPSafetyWrapper`` (the default; ``--unwrapped``: not),
whether the wrapper intervened at that decision. The last frame says how the episode ended. The
goal is the magenta sphere. The agents are those of ``python -m benchmarks.evaluate --agent``
(:mod:`policies.catalog`); the default is the CADP path diffusion policy.

The GIFs of ``docs/images`` come from::

    python -m benchmarks.video CADP-NarrowPassage-v0 --seed 3 --out docs/images/NarrowPassage.gif
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.cli import plain
from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.registration import ENV_IDS
from cadp_gym.show import label_image
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig
from policies.catalog import AGENTS, WEIGHTS_HELP, make_agent

__all__ = ["Outcome", "main", "record_episode", "save_gif"]


@dataclass(frozen=True)
class Outcome:
    """How a recorded episode ended: ``decisions`` taken, ``success`` (the goal reached),
    ``interventions`` (decisions the wrapper changed), ``ended`` (``"terminated"``,
    ``"truncated"`` or ``"max_steps"``)."""

    decisions: int
    success: bool
    interventions: int
    ended: str


def record_episode(
    env_id: str,
    agent: str = "path_diffusion",
    seed: int = 0,
    wrapped: bool = True,
    weights: str | None = None,
    max_decisions: int | None = None,
    width: int = 480,
    height: int = 360,
    deadlock: str = "auto",
) -> tuple[list[NDArray[np.uint8]], Outcome]:
    """Roll out one episode and render it.

    Args:
        env_id: a registered scenario id.
        agent: a key of :data:`policies.catalog.AGENTS`.
        seed: the reset seed (the layout) and the agent's seed.
        wrapped: run under :class:`~cadp_gym.wrappers.CADPSafetyWrapper` (its defaults).
        weights: a learned agent's kept policy name or checkpoint (default: the agent's).
        max_decisions: stop after this many decisions (default: the episode's own end).
        width, height: the frame size (pixels).
        deadlock: the wrapper's ``WrapperConfig.deadlock``; a frame says when it side-stepped or
            was on a detour.

    Returns:
        The labelled frames, ``(height, width, 3)`` uint8 each (the reset state first, then one
        per decision), and the :class:`Outcome`.
    """
    if agent not in AGENTS:
        raise ValueError(f"unknown agent {agent!r}; the agents: {', '.join(AGENTS)}")
    env: gym.Env[Any, Any] = gym.make(
        env_id,
        action_mode=AGENTS[agent].action_mode,
        render_mode="rgb_array",
        render_width=width,
        render_height=height,
    )
    if wrapped:
        env = CADPSafetyWrapper(env, WrapperConfig(deadlock=deadlock))  # type: ignore[arg-type]
    policy = make_agent(agent, env, seed=seed, weights=weights)
    head = f"{env_id}  seed {seed}  {agent}{'' if wrapped else ' (unwrapped)'}"
    frames: list[NDArray[np.uint8]] = []
    last: list[NDArray[np.uint8]] = []  # the last picture without its label

    def frame(text: str) -> None:
        image = env.render()
        assert isinstance(image, np.ndarray)
        last[:] = [image.astype(np.uint8)]
        frames.append(label_image(last[0], text))

    try:
        obs, info = env.reset(seed=seed)
        policy.reset(obs, info)
        frame(f"{head}  t = 0.0 s")
        dt = float(env.unwrapped.config.dt)  # type: ignore[attr-defined]
        k = interventions = 0
        success = terminated = truncated = False
        while max_decisions is None or k < max_decisions:
            obs, _reward, terminated, truncated, info = env.step(policy.act(obs))
            k += 1
            success = success or bool(info.get("is_success", False))
            cadp = info.get("cadp")
            held = isinstance(cadp, dict) and bool(cadp.get("intervened", False))
            interventions += int(held)
            how = ""
            if held and cadp.get("detour") and not str(cadp["detour"]).startswith("refused"):
                how = " (detour)"
            elif held and cadp.get("solver_status") == "sidestep":
                how = " (sidestep)"
            frame(f"{head}  t = {k * dt:.1f} s" + (f"  wrapper intervened{how}" if held else ""))
            if terminated or truncated:
                break
    finally:
        env.close()
    ended = "terminated" if terminated else "truncated" if truncated else "max_steps"
    end = "goal reached" if success else f"goal not reached ({ended})"
    frames.append(label_image(last[0], f"{head}  {end} after {k * dt:.1f} s"))  # on the last picture
    return frames, Outcome(k, success, interventions, ended)


def save_gif(
    frames: Sequence[NDArray[np.uint8]], path: str | Path, dt: float = FR3EnvConfig().dt, hold: float = 1.5
) -> None:
    """Write ``frames`` (``(H, W, 3)`` uint8 each) as a looping GIF, ``dt`` s a frame and the last
    one held ``hold`` s (one palette for all the frames, so that colours do not flicker)."""
    from PIL import Image

    if not frames:
        raise ValueError("no frames to write")
    pics = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
    palette = pics[len(pics) // 2].quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    quant = [p.quantize(palette=palette, dither=Image.Dither.NONE) for p in pics]
    durations = [round(1000 * dt)] * (len(quant) - 1) + [round(1000 * hold)]
    quant[0].save(path, save_all=True, append_images=quant[1:], duration=durations, loop=0, optimize=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.video", description=plain(__doc__))
    parser.add_argument("env_id", choices=ENV_IDS, help="registered scenario id")
    parser.add_argument("--out", required=True, help="GIF file to write")
    parser.add_argument("--agent", choices=tuple(AGENTS), default="path_diffusion", help="the agent")
    parser.add_argument("--weights", default=None, help="; ".join(f"{k}: {v}" for k, v in WEIGHTS_HELP.items()))
    parser.add_argument("--seed", type=int, default=0, help="reset seed (the layout) and the agent's seed")
    parser.add_argument("--unwrapped", action="store_true", help="without CADPSafetyWrapper")
    parser.add_argument(
        "--deadlock", choices=("auto", "detour", "hold"), default="auto", help="the wrapper's WrapperConfig.deadlock"
    )
    parser.add_argument("--max-decisions", type=int, default=None, help="stop after this many decisions")
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    args = parser.parse_args(argv)
    frames, out = record_episode(
        args.env_id,
        args.agent,
        args.seed,
        not args.unwrapped,
        args.weights,
        args.max_decisions,
        args.width,
        args.height,
        args.deadlock,
    )
    save_gif(frames, args.out)
    size = Path(args.out).stat().st_size / 1e3
    print(
        f"{args.env_id} seed={args.seed} {args.agent}: {out.decisions} decisions, "
        f"{'success' if out.success else 'no success'} ({out.ended}), {out.interventions} interventions "
        f"-> {args.out} ({len(frames)} frames, {size:.0f} kB)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
