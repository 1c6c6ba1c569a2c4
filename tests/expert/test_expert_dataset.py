"""Expert datasets: collection (kept episodes, resume, determinism, the split) and validated loading."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym
from cadp_gym.exceptions import DatasetError, DatasetFormatError, DatasetMismatchError, DatasetNotFoundError
from cadp_gym.robot.kinematics import tcp_position
from policies.expert import collect as collect_mod
from policies.expert.collect import TRAINING_SEED, collect, default_dataset_id, main
from policies.expert.dataset import FORMAT, load_demonstrations

pytest.importorskip("minari")
pytest.importorskip("h5py")

ENV = "CADP-Cluttered-v0"


@pytest.fixture
def collected(expert_root: Path) -> Path:
    return expert_root


def _copy(collected: Path, tmp_path: Path) -> Path:
    src = collected / default_dataset_id(ENV)
    dst = tmp_path / "ds"
    shutil.copytree(src, dst)
    return dst


def test_kept_demonstrations_are_the_executed_verified_plans(collected: Path) -> None:
    demos = load_demonstrations(default_dataset_id(ENV), root=collected, env_id=ENV)
    assert len(demos) == 2 and demos.env_id == ENV
    assert demos.metadata["format"] == FORMAT and demos.metadata["command"] == ["pytest"]
    assert demos.metadata["code_version"]["cadp_gym"] == cadp_gym.__version__
    assert demos.metadata["kept"] == 2 and demos.metadata["attempted"] >= 2
    env = gym.make(ENV)
    for d in demos:
        obs, _ = env.reset(seed=d.seed)  # the seed redraws the layout
        assert d.scene == env.unwrapped.scene
        np.testing.assert_allclose(d.goal, obs["goal"])
        np.testing.assert_allclose(d.start, obs["qpos"])
        np.testing.assert_allclose(d.observations["qpos"][0], obs["qpos"])
        T = d.steps
        assert d.actions.shape == (T, 50, 7) and d.observations["qpos"].shape == (T + 1, 7)
        assert d.plan.shape[0] >= 50 and np.all(np.isfinite(d.plan))
        # the plan ends at the goal configuration, whose TCP is the goal
        np.testing.assert_allclose(d.plan[-1], d.goal_q, atol=1e-9)
        assert np.linalg.norm(tcp_position(d.goal_q) - d.goal) < 2e-3
        # the executed episode reached the goal: the last TCP within the env's tolerance
        assert np.linalg.norm(d.observations["ee_pos"][-1] - d.goal) <= env.unwrapped.config.goal_tolerance
    env.close()


def test_identity_depends_on_the_content(collected: Path, tmp_path: Path) -> None:
    a = load_demonstrations(default_dataset_id(ENV), root=collected)
    b = load_demonstrations(_copy(collected, tmp_path))
    assert a.identity == b.identity and a.identity.startswith(default_dataset_id(ENV) + "@")


def test_resume_reuses_the_shards_and_gives_the_same_dataset(
    collected: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "root"
    shutil.copytree(collected / ".collect", root / ".collect")  # an interrupted run's shards
    calls: list[int] = []
    real = collect_mod._attempt_in_worker

    def counting(seed: int) -> collect_mod.Attempt:
        calls.append(seed)
        return real(seed)

    monkeypatch.setattr(collect_mod, "_attempt_in_worker", counting)
    s = collect(ENV, 2, root, progress=False, command=["pytest"])
    assert calls == [] and s.kept == 2  # nothing re-planned
    first = load_demonstrations(default_dataset_id(ENV), root=collected)
    again = load_demonstrations(default_dataset_id(ENV), root=root)
    assert again.identity == first.identity
    s3 = collect(ENV, 3, root, progress=False, overwrite=True)
    assert s3.kept == 3 and calls and min(calls) > max(d.seed for d in first)
    three = load_demonstrations(default_dataset_id(ENV), root=root)
    assert [d.seed for d in three][:2] == [d.seed for d in first]


def test_two_workers_collect_the_same_episodes(collected: Path, tmp_path: Path) -> None:
    collect(ENV, 2, tmp_path, workers=2, progress=False)
    a = load_demonstrations(default_dataset_id(ENV), root=collected)
    b = load_demonstrations(default_dataset_id(ENV), root=tmp_path)
    assert a.identity == b.identity


def test_refusals(collected: Path, tmp_path: Path) -> None:
    for env_id in ("CADP-NovelObstacle-v0", "CADP-DynamicObstacle-v0"):
        with pytest.raises(DatasetMismatchError, match="not a training scenario"):
            collect(env_id, 1, tmp_path, progress=False)
    with pytest.raises(DatasetError, match="exists"):
        collect(ENV, 2, collected, progress=False)
    shutil.copytree(collected / ".collect", tmp_path / ".collect")
    with pytest.raises(DatasetError, match="other settings"):
        collect(ENV, 2, tmp_path, seed=TRAINING_SEED + 5, progress=False)
    with pytest.raises(DatasetMismatchError, match="evaluate on those layouts"):
        collect(ENV, 2, tmp_path / "eval", seed=0, progress=False)
    with pytest.raises(ValueError):
        collect(ENV, 0, tmp_path, progress=False)


def test_loading_validates(collected: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetNotFoundError):
        load_demonstrations("cadp/nothing-v0", root=tmp_path)
    with pytest.raises(DatasetMismatchError, match="not 'CADP-NarrowPassage-v0'"):
        load_demonstrations(default_dataset_id(ENV), root=collected, env_id="CADP-NarrowPassage-v0")
    with pytest.raises(ValueError, match="split"):
        load_demonstrations(default_dataset_id(ENV), root=collected, split="test")  # type: ignore[arg-type]

    ds = _copy(collected, tmp_path)
    meta_file = ds / "data" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    held = dict(meta, cadp=dict(meta["cadp"], env_id="CADP-NovelObstacle-v0"))
    meta_file.write_text(json.dumps(held))
    with pytest.raises(DatasetMismatchError, match="evaluation-only"):
        load_demonstrations(ds)
    assert len(load_demonstrations(ds, split="any")) == 2
    meta_file.write_text(json.dumps({k: v for k, v in meta.items() if k != "cadp"}))
    with pytest.raises(DatasetFormatError, match="not a cadp_gym expert dataset"):
        load_demonstrations(ds)
    meta_file.write_text(json.dumps(meta))

    import h5py

    h5 = ds / "data" / "main_data.hdf5"
    with h5py.File(h5, "a") as f:
        del f["episode_1"].attrs["cadp_plan"]
    with pytest.raises(DatasetFormatError, match=r"episode 1: missing episode fields \['cadp_plan'\]"):
        load_demonstrations(ds)
    with h5py.File(h5, "a") as f:
        f["episode_1"].attrs["cadp_plan"] = np.full((50, 6), 0.0)
    with pytest.raises(DatasetFormatError, match="cadp_plan must be a finite array"):
        load_demonstrations(ds)
    with h5py.File(h5, "a") as f:
        f["episode_1"].attrs["cadp_plan"] = np.asarray(f["episode_0"].attrs["cadp_plan"])
    with pytest.raises(DatasetFormatError, match="does not start"):
        load_demonstrations(ds)  # another episode's plan
    with h5py.File(h5, "a") as f:
        del f["episode_1"].attrs["cadp_plan"]
        for k, v in f["episode_0"].attrs.items():
            f["episode_1"].attrs[k] = v  # a copied episode header
    with pytest.raises(DatasetFormatError):
        load_demonstrations(ds)
    data = h5.read_bytes()
    h5.write_bytes(data[: len(data) // 3])  # a torn copy
    with pytest.raises(DatasetFormatError, match="cannot be read"):
        load_demonstrations(ds)


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    with pytest.raises(SystemExit):
        main(["--env", "CADP-NovelObstacle-v0", "--episodes", "1", "--out", str(tmp_path)])
    assert main(["--env", ENV, "--episodes", "1", "--out", str(tmp_path), "--quiet"]) == 0
    assert "1 kept of" in capsys.readouterr().out
    assert main(["--env", ENV, "--episodes", "1", "--out", str(tmp_path), "--quiet"]) == 2  # exists
    assert "exists" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("dataset_id", "env_id", "n"),
    [("cadp/cluttered-expert-small-v0", ENV, 40), ("cadp/narrowpassage-expert-small-v0", "CADP-NarrowPassage-v0", 10)],
)
def test_the_bundled_datasets_load_and_replay(dataset_id: str, env_id: str, n: int) -> None:
    from policies.expert.collect import TRAINING_SEED
    from policies.expert.dataset import BUNDLED_ROOT

    demos = load_demonstrations(dataset_id, root=BUNDLED_ROOT, env_id=env_id)
    assert len(demos) == n and demos.metadata["command"][:3] == ["python", "-m", "policies.expert.collect"]
    assert min(d.seed for d in demos) >= TRAINING_SEED  # never an evaluation layout
    env = gym.make(env_id)
    d = demos[0]
    obs, _ = env.reset(seed=d.seed)
    assert d.scene == env.unwrapped.scene
    np.testing.assert_allclose(d.start, obs["qpos"])
    env.close()


def test_a_corrupted_array_is_refused(collected: Path, tmp_path: Path) -> None:
    import h5py

    ds = _copy(collected, tmp_path)
    with h5py.File(ds / "data" / "main_data.hdf5", "a") as f:
        a = f["episode_0"]["actions"]
        x = a[()]
        x[0, 0, 0] = np.nan
        del f["episode_0"]["actions"]
        f["episode_0"].create_dataset("actions", data=x)
    with pytest.raises(DatasetFormatError, match="non-finite"):
        load_demonstrations(ds)


def test_torn_shards_and_worker_errors_are_attempts_again_or_recorded(
    collected: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "root"
    shutil.copytree(collected / ".collect", root / ".collect")
    shards = sorted((root / ".collect").glob("*/seed_*.npz"))
    data = shards[0].read_bytes()
    shards[0].write_bytes(data[: len(data) // 2])  # torn by a crash: made again, not a crash
    shards[1].write_bytes(b"")
    calls: list[int] = []
    real = collect_mod.run_attempt

    def flaky(seed: int, *a: object, **k: object) -> collect_mod.Attempt:
        calls.append(seed)
        if seed == TRAINING_SEED + 1:
            raise RuntimeError("planner blew up")
        return real(seed)

    monkeypatch.setattr(collect_mod, "run_attempt", flaky)
    s = collect(ENV, 2, root, progress=False)
    assert calls[:2] == [TRAINING_SEED, TRAINING_SEED + 1]
    assert s.kept == 2 and s.reasons.get("error: RuntimeError: planner blew up") == 1


def test_an_evaluation_seed_dataset_is_never_training_data(tmp_path: Path) -> None:
    collect(ENV, 1, tmp_path, seed=0, allow_evaluation_seeds=True, progress=False)
    with pytest.raises(DatasetMismatchError, match="evaluation seeds"):
        load_demonstrations(default_dataset_id(ENV), root=tmp_path)
    demos = load_demonstrations(default_dataset_id(ENV), root=tmp_path, split="any")
    assert demos.metadata["split"] == "evaluation" and demos[0].seed == 0
    collect(ENV, 1, tmp_path, seed=0, allow_evaluation_seeds=True, progress=False, overwrite=True)
    assert not (tmp_path / ".collect" / "_staging").exists()  # replaced in place, staging removed
