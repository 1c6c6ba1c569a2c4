"""Where batches of episodes run: one executor interface, this machine's processes or Ray.

::

    from cadp_gym.execution import make_executor

    with make_executor("ray", address="auto") as ex:           # or make_executor("local", workers=2)
        weights = ex.share_files("policies/path_diffusion/weights/cadp")
        for i, records in ex.map(run_chunk, [(env_id, seeds, weights) for seeds in chunks]):
            store.add(records)

The contract (:mod:`cadp_gym.execution.base`): ``map`` yields each task's result once, whichever
worker ran it and however often a worker died; the items are plain data (names, configs, seeds,
shared files), so that the env, the policy and the wrapper are built in the worker. The executors:
:class:`~cadp_gym.execution.local.LocalExecutor` (``local``, the default: this process, or a pool
of ``--workers`` processes) and :class:`~cadp_gym.execution.ray_tasks.RayExecutor` (``ray``: Ray
tasks on a local cluster sized to the machine, or on the cluster at ``--address``). The benchmarks'
command lines take :func:`add_arguments`' options.
"""

from __future__ import annotations

import argparse
from typing import Literal

from cadp_gym.exceptions import ExecutorError
from cadp_gym.execution.base import Executor, SharedFiles, run_in_worker, single_thread
from cadp_gym.execution.local import LocalExecutor
from cadp_gym.execution.progress import EpisodeBar

__all__ = [
    "EXECUTORS",
    "EpisodeBar",
    "Executor",
    "LocalExecutor",
    "SharedFiles",
    "add_arguments",
    "from_args",
    "make_executor",
    "run_in_worker",
    "single_thread",
]

ExecutorName = Literal["local", "ray"]
EXECUTORS: tuple[ExecutorName, ...] = ("local", "ray")


def make_executor(name: str = "local", workers: int = 1, address: str | None = None, max_retries: int = 3) -> Executor:
    """The executor ``name``.

    Args:
        name: ``"local"`` or ``"ray"``.
        workers: the local executor's processes (the Ray executor uses its cluster's CPUs).
        address: the Ray cluster (``"auto"``, ``"ray://host:port"``; None: a local one).
        max_retries: how often a task whose worker died is run again.

    Raises:
        ExecutorError: an unknown name, or an address for the local executor.
        ModuleNotFoundError: ``"ray"`` without Ray installed (``pip install cadp-gym[distributed]``).
    """
    if name == "local":
        if address is not None:
            raise ExecutorError("--address is the Ray cluster's: it needs --executor ray")
        return LocalExecutor(workers, max_retries)
    if name == "ray":
        from cadp_gym.execution.ray_tasks import RayExecutor

        return RayExecutor(address, max_retries)
    raise ExecutorError(f"unknown executor {name!r}; the executors: {', '.join(EXECUTORS)}")


def add_arguments(parser: argparse.ArgumentParser, workers: bool = True) -> None:
    """``--executor``, ``--address`` and (unless the command has its own) ``--workers``."""
    parser.add_argument(
        "--executor", choices=EXECUTORS, default="local",
        help="where the episodes run: local processes (default) or Ray tasks",
    )  # fmt: skip
    parser.add_argument(
        "--address", default=None, metavar="auto|ray://HOST:PORT",
        help="with --executor ray: the cluster to join (default: start a local one sized to the machine)",
    )  # fmt: skip
    if workers:
        parser.add_argument("--workers", type=int, default=1, help="local processes (--executor local)")


def from_args(args: argparse.Namespace) -> Executor:
    """The executor the options of :func:`add_arguments` ask for."""
    return make_executor(args.executor, int(getattr(args, "workers", 1) or 1), args.address)
