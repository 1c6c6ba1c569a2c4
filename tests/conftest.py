"""Fixtures shared across the test packages."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def expert_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A datasets root holding ``cadp/cluttered-expert-v0``: 2 demonstrations collected by
    :func:`policies.expert.collect.collect` (command recorded as ``["pytest"]``). Read-only."""
    pytest.importorskip("minari")
    pytest.importorskip("h5py")
    from policies.expert.collect import collect

    root = tmp_path_factory.mktemp("expert_datasets")
    collect("CADP-Cluttered-v0", 2, root, progress=False, command=["pytest"])
    return root
