"""benchmarks.video: an episode as labelled frames and a GIF that plays them at 10 Hz."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from benchmarks.video import record_episode, save_gif

GL = pytest.mark.skipif(os.environ.get("MUJOCO_GL") not in ("egl", "osmesa", "glfw"), reason="no GL backend")


@GL
def test_an_episode_gives_one_labelled_frame_per_decision_and_a_closing_one(tmp_path: Path) -> None:
    from PIL import Image

    # wide enough that the labels differ within the picture (a narrow one cuts both to the same prefix)
    frames, out = record_episode("CADP-Cluttered-v0", agent="greedy", seed=1, max_decisions=3, width=320, height=240)
    assert out.decisions == 3 and out.ended == "max_steps" and not out.success
    assert len(frames) == 3 + 2  # the reset, one per decision, the closing picture
    assert all(f.shape == (240, 320, 3) and f.dtype == np.uint8 for f in frames)
    assert np.any(frames[-1] != frames[-2])  # the closing label is drawn on the last picture
    path = tmp_path / "episode.gif"
    save_gif(frames, path)
    gif = Image.open(path)
    assert gif.n_frames == len(frames) and gif.size == (320, 240)
    assert gif.info["duration"] == 100  # the first frame: one decision


def test_bad_input_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown agent"):
        record_episode("CADP-Cluttered-v0", agent="nobody")
    with pytest.raises(ValueError, match="no frames"):
        save_gif([], tmp_path / "x.gif")
