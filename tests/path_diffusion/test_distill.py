"""The distilled student (:mod:`policies.path_diffusion.distill`): its calls on the timestep grid,
paths pinned at both ends in ``k`` network calls, a distillation that brings the student to its
teacher's samples, and a resumed run equal to an uninterrupted one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from policies.expert.dataset import BUNDLED_ROOT, load_demonstrations
from policies.path_diffusion import PathDiffusionConfig, PathDiffusionPolicy, load_checkpoint, save_checkpoint
from policies.path_diffusion.distill import (
    Distiller,
    agreement,
    collect_conditions,
    make_student,
    teacher_trajectories,
)
from policies.path_diffusion.distill import main as distill_main

from .conftest import tiny_policy


@pytest.fixture(scope="module")
def teacher() -> PathDiffusionPolicy:
    return tiny_policy(load_demonstrations("cadp/cluttered-expert-small-v0", root=BUNDLED_ROOT))


def test_the_student_calls_its_network_at_points_of_the_grid(teacher: PathDiffusionPolicy) -> None:
    assert [make_student(teacher, k).distilled_indices() for k in (1, 2, 3)] == [[0], [0, 5], [0, 3, 6]]
    assert make_student(teacher, 2).distilled_indices(start=7) == [7, 8]  # a warm start's last steps
    assert make_student(teacher, 10).distilled_indices() == list(range(10))
    for bad in (-1, 11, True, 1.5):
        with pytest.raises(ValueError):
            PathDiffusionConfig(distilled_steps=bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("k", [1, 2, 3])
def test_a_student_samples_pinned_paths_in_k_network_calls(teacher: PathDiffusionPolicy, k: int) -> None:
    student = make_student(teacher, k)
    calls = []
    hook = student.sampler.register_forward_hook(lambda *_: calls.append(1))
    rng = np.random.default_rng(0)
    qs, qg = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7)
    obstacles, mask = np.zeros((12, 17), np.float32), np.zeros(12, bool)
    paths = student.sample_paths(qs, qg, np.zeros(3), 5, np.zeros(8), obstacles, mask,
                                 generator=torch.Generator().manual_seed(0))  # fmt: skip
    hook.remove()
    assert paths.shape == (5, teacher.config.support_points, 7) and np.isfinite(paths).all()
    np.testing.assert_array_equal(paths[:, 0], np.repeat(qs[None], 5, 0))
    np.testing.assert_array_equal(paths[:, -1], np.repeat(qg[None], 5, 0))
    assert len(calls) == k
    with pytest.raises(ValueError, match="distilled student"):
        student.sample_residuals_guided(None, None, None, None, None)  # type: ignore[arg-type]


def test_distillation_brings_the_student_to_its_teachers_samples(teacher: PathDiffusionPolicy) -> None:
    torch.set_num_threads(1)
    conditions = collect_conditions(teacher, ["CADP-Cluttered-v0"], range(4), progress=False)
    assert len(conditions) >= 3 and conditions.key_sdf is not None and conditions.key_sdf.shape[1] == 8
    states, final, cond = teacher_trajectories(teacher, conditions, noises=8, seed=1, progress=False)
    assert states.shape == (len(final), 10, teacher.config.interior_dim) and np.isfinite(final).all()
    # the first state of each trajectory is its noise, the teacher's sample its end
    student = make_student(teacher, 2, ema_decay=0.9)
    before = agreement(student, final, conditions, cond, noise_seed=1)
    trainer = Distiller(student, conditions, states, final, cond, steps=300, batch_size=64, lr=2e-3, warmup=20)
    for _ in range(300):
        trainer.train_step()
    after = agreement(student, final, conditions, cond, noise_seed=1)
    # below the best prediction that ignores the noise (each condition's mean sample): the student
    # learned the teacher's map from noise to path, not only the mean path
    per_condition_mean = np.stack([final[cond == c].mean(0) for c in range(len(conditions))])[cond]
    blind = float(((final - per_condition_mean)[:256] ** 2).mean())
    assert after < 0.5 * before and after < 0.6 * blind


def test_a_resumed_distillation_equals_an_uninterrupted_one(teacher: PathDiffusionPolicy, tmp_path: Path) -> None:
    save_checkpoint(tmp_path / "teacher", teacher, {"step": 0}, inference_only=True)
    common = ["--teacher", str(tmp_path / "teacher"), "--scenarios", "CADP-Cluttered-v0", "--layouts", "3",
              "--noises", "2", "--steps", "12", "--batch-size", "16", "--threads", "1", "--no-progress"]  # fmt: skip
    assert distill_main([*common, "--out", str(tmp_path / "a")]) == 0
    assert distill_main([*common, "--out", str(tmp_path / "b"), "--max-minutes", "0"]) == 0  # stops after a step
    assert load_checkpoint(tmp_path / "b")[1]["step"] == 1
    assert distill_main([*common, "--out", str(tmp_path / "b")]) == 0  # the same command, resumed
    (a, ra, _), (b, rb, _) = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    assert ra["step"] == rb["step"] == 12 and a.config.distilled_steps == 2
    for (name, x), (_, y) in zip(a.ema.state_dict().items(), b.ema.state_dict().items(), strict=True):
        assert torch.equal(x, y), name
    assert ra["distill"]["scenarios"] == ["CADP-Cluttered-v0"] and "distill" in ra["command"]
    # a kept (inference-only) student goes on from its weights and step on a fresh folder
    save_checkpoint(tmp_path / "kept", a, ra, inference_only=True)
    more = [*common[:-7], "--steps", "16", "--batch-size", "16", "--threads", "1", "--no-progress"]
    assert distill_main([*more, "--out", str(tmp_path / "c"), "--init-from", str(tmp_path / "kept")]) == 0
    c, rc, _ = load_checkpoint(tmp_path / "c")
    assert rc["step"] == 16 and rc["init_from"]["step"] == 12 and c.config.distilled_steps == 2
    with pytest.raises(SystemExit, match="not a distilled student"):
        distill_main([*more, "--out", str(tmp_path / "d"), "--init-from", str(tmp_path / "teacher")])
