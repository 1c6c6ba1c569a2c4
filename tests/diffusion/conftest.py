"""Session fixtures of the diffusion tests: a tiny synthetic dataset and a tiny config."""

from __future__ import annotations

import pytest
import torch

from policies.diffusion.config import DiffusionConfig
from policies.diffusion.data import TrainingWindows, fingerprint
from policies.diffusion.demos import Demonstration, synthetic_demonstrations
from policies.diffusion.policy import DiffusionPolicy
from policies.diffusion.train import prepare

torch.set_num_threads(1)

TINY = DiffusionConfig(
    hidden_dims=(8, 16),
    n_groups=4,
    kernel_size=3,
    step_embed_dim=8,
    cond_embed_dim=16,
    n_key_configurations=4,
    num_train_timesteps=20,
    num_inference_steps=4,
    cbf_max_timestep=10,
    batch_size=16,
    learning_rate=3e-3,
    stage1_epochs=1,
    stage2_epochs=1,
)


@pytest.fixture(scope="session")
def demos() -> list[Demonstration]:
    return synthetic_demonstrations(6, seed=7, length=52)


@pytest.fixture(scope="session")
def dataset_id(demos: list[Demonstration]) -> str:
    return "test:" + fingerprint(demos)


@pytest.fixture(scope="session")
def prepared(demos: list[Demonstration], dataset_id: str) -> tuple[DiffusionPolicy, TrainingWindows]:
    return prepare(demos, TINY, dataset_id, seed=0)


@pytest.fixture
def policy(prepared: tuple[DiffusionPolicy, TrainingWindows]) -> DiffusionPolicy:
    return prepared[0].copy()


@pytest.fixture
def windows(prepared: tuple[DiffusionPolicy, TrainingWindows]) -> TrainingWindows:
    return prepared[1]
