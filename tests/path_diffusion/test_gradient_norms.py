"""Table VI on the path backbone (benchmarks.path_gradient_norms): the bins partition the samples,
the two losses' gradient norms are measured on the same draws, and the weights stay as they were."""

from __future__ import annotations

import pytest
import torch

from benchmarks.path_gradient_norms import measure, table
from policies.expert.dataset import BUNDLED_ROOT, load_demonstrations
from policies.path_diffusion import PathDiffusionPolicy


@pytest.fixture(scope="module")
def demos() -> list:
    return list(load_demonstrations("cadp/narrowpassage-expert-small-v0", root=BUNDLED_ROOT))[:6]


def test_the_bins_partition_the_samples_and_the_norms_are_positive(cadp: PathDiffusionPolicy, demos: list) -> None:
    before = [p.detach().clone() for p in cadp.net.parameters()]
    rows = measure(cadp, demos, batches=2, batch_size=8)
    assert [r["bin"][:6] for r in rows] == ["> 0.1 ", "0.05-0", "< 0.05"]
    from policies.path_diffusion.data import build_samples

    n = len(build_samples(demos, cadp.config.support_points, cadp.keys, "x", progress=False))
    assert sum(r["samples"] for r in rows) == n
    danger = rows[-1]  # the narrow passage's demonstrations run within 5 cm of the slot
    assert danger["samples"] > 0 and danger["standard"]["mean"] > 0 and danger["cadp"]["mean"] > 0
    for r in rows:
        assert (r["standard"] is None) == (r["samples"] == 0) == ("ratio" not in r)
    assert all(torch.equal(a, b) for a, b in zip(before, cadp.net.parameters(), strict=True))
    assert "| < 0.05 m (danger) |" in table(rows)


def test_the_same_draws_give_the_same_norms(cadp: PathDiffusionPolicy, demos: list) -> None:
    a = measure(cadp, demos[:3], batches=1, batch_size=4, seed=3)
    b = measure(cadp, demos[:3], batches=1, batch_size=4, seed=3)
    assert a == b


def test_a_step_range_outside_the_schedule_is_refused(cadp: PathDiffusionPolicy, demos: list) -> None:
    with pytest.raises(ValueError, match="t_max"):
        measure(cadp, demos[:1], t_max=0)
