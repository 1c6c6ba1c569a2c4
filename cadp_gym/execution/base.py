"""The executor contract: one interface for every batch of episodes.

A batch is a function ``fn`` and a sequence of items; ``executor.map(fn, items)`` runs
``fn(items[i])`` for every ``i`` in worker processes and yields ``(i, result)`` as the tasks
finish (in any order), **each index exactly once**: a task whose worker died is run again, and only
its one finished result is yielded. What crosses to a worker is ``fn`` (a module-level function,
pickled by reference, so the workers need only the installed package) and the item, plain data:
names, configs, seeds and :class:`SharedFiles` handles. The worker builds the env, the policy and
the wrapper from those; nothing unpicklable (an env, a policy, a torch module) ever crosses.

Weights reach the workers through :meth:`Executor.share_files`: the handle's :meth:`SharedFiles.path`,
called on the worker, is where the files are there (the submitting process' own files for the
local executor; a copy out of Ray's object store for the Ray executor, so that the nodes of a
cluster need no copy of the driver's files).

Every worker process runs ``setup`` once before its first task (default :func:`single_thread`:
one torch thread, as the benchmarks have always timed and as makes torch's sums the same in every
process): the same seeds then give the same records whichever executor ran them.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable, Generator, Sequence
from pathlib import Path
from types import TracebackType
from typing import ClassVar, TypeVar

__all__ = ["Executor", "SharedFiles", "by_reference", "check_exists", "run_in_worker", "single_thread"]

T = TypeVar("T")
R = TypeVar("R")

_SET_UP: set[Callable[[], None]] = set()  # the setups this process has run


def single_thread() -> None:
    """One torch thread (where torch is installed) and one thread for numpy's BLAS is the
    environment's (``OMP_NUM_THREADS``) to say; called once in each worker process."""
    if importlib.util.find_spec("torch") is not None:
        import torch

        torch.set_num_threads(1)


def by_reference(fn: Callable[[T], R]) -> Callable[[T], R]:
    """``fn``, or where it was defined in the ``__main__`` of ``python -m package.module`` the
    same function of ``package.module`` imported by name: a ``__main__`` function would be
    pickled by value (with the module's globals, which Ray hands over read-only), one of an
    importable module by reference, as the workers of a cluster need."""
    if getattr(fn, "__module__", None) != "__main__":
        return fn
    spec = getattr(sys.modules["__main__"], "__spec__", None)
    if spec is None or not spec.name or spec.name == "__main__":
        return fn  # a script run by path: its functions go by value
    found = getattr(importlib.import_module(spec.name), getattr(fn, "__qualname__", ""), None)
    return found if callable(found) else fn


def run_in_worker(setup: Callable[[], None] | None, fn: Callable[[T], R], item: T) -> R:
    """``fn(item)`` after ``setup()`` (once per process): what a worker runs for one task."""
    if setup is not None and setup not in _SET_UP:
        setup()
        _SET_UP.add(setup)
    return fn(item)


class SharedFiles(ABC):
    """A file or a directory (a policy's weights) shared by the driver with the workers."""

    @abstractmethod
    def path(self) -> Path:
        """Where the file or directory is on the worker that calls this (read it, do not write)."""


class Executor(ABC):
    """Runs batches of tasks (module docstring); a context manager (``close`` at its end).

    Attributes:
        name: ``"local"`` or ``"ray"``, what ``--executor`` says.
    """

    name: ClassVar[str]

    @property
    @abstractmethod
    def parallelism(self) -> int:
        """How many tasks run at once (the local workers, or the Ray cluster's CPUs)."""

    @abstractmethod
    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Generator[tuple[int, R], None, None]:
        """``(i, fn(items[i]))`` for every ``i``, as the tasks finish, each ``i`` once.

        Args:
            fn: a module-level function (pickled by reference).
            items: its arguments, plain picklable data.

        Returns:
            An iterator; closing it early (``break``) cancels the tasks not finished.

        Raises:
            Whatever ``fn`` raised in a worker (the first such task ends the batch);
            :class:`~cadp_gym.exceptions.WorkerDiedError` where workers kept dying beyond the
            executor's retries.
        """

    @abstractmethod
    def share_files(self, path: str | Path) -> SharedFiles:
        """A handle on the file or directory ``path`` of this (the driver's) machine, for the tasks.

        Raises:
            FileNotFoundError: ``path`` does not exist.
        """

    def close(self) -> None:  # noqa: B027  (an executor without resources has nothing to do)
        """Release what the executor started (its Ray cluster, where it started one)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(parallelism={self.parallelism})"


def check_exists(path: str | Path) -> Path:
    """``path`` resolved; ``FileNotFoundError`` where it does not exist (what ``share_files`` checks)."""
    p = Path(path).resolve()
    if not p.exists():
        raise FileNotFoundError(f"cannot share {p}: no such file or directory")
    return p
