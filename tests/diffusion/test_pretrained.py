"""The kept diffusion policies: they load by name, and sample exactly the pinned golden outputs.

Regenerate the golden files after re-exporting the weights with
``python -m policies.diffusion.pretrained golden --out tests/diffusion/golden``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from policies.diffusion import DiffusionPolicy, load_pretrained, pretrained_names
from policies.diffusion.pretrained import WEIGHTS, card, golden_outputs, load_policy

GOLDEN = Path(__file__).parent / "golden"
KEPT = ("cadp", "vanilla")


def test_the_kept_policies_are_vanilla_and_cadp_within_20_mb() -> None:
    assert tuple(pretrained_names()) == KEPT
    assert sorted(p.stem for p in GOLDEN.glob("*.npz")) == list(KEPT)
    size = sum(f.stat().st_size for f in WEIGHTS.rglob("*") if f.is_file())
    assert size <= 20 * 2**20
    for name in KEPT:
        c = card(name)
        assert c["commands"] and c["dataset_id"].startswith("cadp/cluttered-expert-v0")
        assert c["training_wall_s"] <= 30 * 60  # the budget per checkpoint, 2-core CPU
    assert card("vanilla")["epochs"]["stage2"] == 0 and card("cadp")["epochs"]["stage2"] > 0
    # a name or a directory: the same policy
    by_name, by_dir = load_policy("cadp"), load_policy(WEIGHTS / "cadp")
    assert by_name.config == by_dir.config and by_name.dataset_id == by_dir.dataset_id


@pytest.mark.parametrize("name", KEPT)
def test_golden_outputs(name: str) -> None:
    policy = load_pretrained(name)
    assert isinstance(policy, DiffusionPolicy)
    g = np.load(GOLDEN / f"{name}.npz")
    for j in range(len(g["plans"])):
        obs = {
            "qpos": g["obs_qpos"][j],
            "qvel": g["obs_qvel"][j],
            "goal": g["obs_goal"][j],
            "key_sdf": g["obs_key_sdf"][j] if g["obs_key_sdf"].size else None,
        }
        plan = policy.predict_action_chunk(obs, torch.as_tensor(g["noise"][j]))
        # float32 network: a different CPU's kernels may round differently; 1e-4 rad is far below
        # anything a change of weights, config or sampler would produce.
        np.testing.assert_allclose(plan, g["plans"][j], atol=1e-4, rtol=0)
    # and the generator reproduces the file (observations built from the bundled datasets)
    again = golden_outputs(policy)
    np.testing.assert_allclose(again["obs_key_sdf"], g["obs_key_sdf"], atol=1e-9)
    np.testing.assert_allclose(again["plans"], g["plans"], atol=1e-4, rtol=0)
