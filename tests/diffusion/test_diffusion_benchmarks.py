"""Short versions of the diffusion benchmarks run (their main(argv))."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks import diffusion_inference, gradient_norms


def test_gradient_norms_short_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "g.json"
    args = ["--demos", "3", "--epochs", "0", "--batches", "1", "--batch-size", "4", "--no-progress", "--json", str(out)]
    assert gradient_norms.main(args) == 0
    tables = json.loads(out.read_text())["tables"]
    assert [t["barriers"] for t in tables] == [["collision", "joint", "velocity"], ["collision"]]
    rows = tables[0]["rows"]
    assert [r["bin"] for r in rows] == [b[0] for b in gradient_norms.BINS]
    assert sum(r["windows"] for r in rows) == 3 * 60
    for r in rows:
        if r["windows"]:
            assert r["standard_mean"] > 0 and r["cbf_mean"] > 0
    assert "CBF-informed" in capsys.readouterr().out


def test_bins_partition_the_distances() -> None:
    d = np.array([-0.01, 0.0, 0.049, 0.05, 0.099, 0.1, 0.5])
    bins = gradient_norms.bin_windows(d)
    assert [b.tolist() for b in bins] == [[5, 6], [3, 4], [0, 1, 2]]


def test_inference_benchmark_short_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "inference.json"
    assert diffusion_inference.main(["--calls", "2", "--warmup", "0", "--json", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("One plan of fresh default-config policy: 10 DDIM steps, traced, 1 torch thread")
    assert lines[2] == "| wall median ms | wall p95 ms | CPU median ms | CPU p95 ms |"
    assert lines[3] == "|---|---|---|---|"
    rec = json.loads(out.read_text())
    cells = [float(c) for c in lines[4].strip("| ").split(" | ")]
    assert cells == [round(rec[k], 2) for k in ("wall_median_ms", "wall_p95_ms", "cpu_median_ms", "cpu_p95_ms")]
    assert rec["steps"] == 10 and rec["wall_median_ms"] > 0
    # --json without a path: the record alone, as JSON, for scripts
    assert diffusion_inference.main(["--calls", "1", "--warmup", "0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 10


def test_gradient_norms_of_a_trained_policy_on_the_expert_data(tmp_path: Path) -> None:
    from policies.diffusion.train import main as train
    from policies.expert.dataset import BUNDLED_ROOT

    data = ["--dataset", "minari", "--minari", "cadp/narrowpassage-expert-small-v0", "--minari-root", str(BUNDLED_ROOT)]
    tiny = ["--set=hidden_dims=[8,16]", "--set=n_groups=4", "--set=n_key_configurations=4", "--set=batch_size=32"]
    ck = tmp_path / "ck"
    epochs = ["--stage1-epochs", "0", "--stage2-epochs", "0", "--no-progress"]
    assert train(["--out", str(ck), *data, "--demos", "2", *tiny, *epochs]) == 0
    out = tmp_path / "g.json"
    args = [*data, "--demos", "2", "--checkpoint", str(ck), "--barrier-sets", "collision", "--batches", "1"]
    assert gradient_norms.main([*args, "--batch-size", "4", "--no-progress", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["tables"][0]["rows"]
    assert sum(r["windows"] for r in rows) == sum(len(p) for p in _plans(2))  # every window binned once
    assert all(r["standard_mean"] > 0 for r in rows if r["windows"])


def _plans(n: int) -> list[np.ndarray]:
    from policies.expert.dataset import BUNDLED_ROOT, load_demonstrations

    return [d.plan for d in load_demonstrations("cadp/narrowpassage-expert-small-v0", root=BUNDLED_ROOT)[:n]]
