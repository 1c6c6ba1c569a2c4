"""Fixtures shared across the test packages.

Headless rendering: ``MUJOCO_GL`` (and PyOpenGL's platform) default to EGL here, before any test
module imports MuJoCo, as ``.ci/run`` and the benchmark modules set them. Otherwise a benchmark
module imported while the tests are collected sets it half-way, after MuJoCo picked its GL
backend, and the first rendering test crashes the interpreter.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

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
