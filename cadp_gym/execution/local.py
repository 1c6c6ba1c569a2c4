"""The local executor: this machine's processes (``--executor local``, the default).

``workers == 1`` runs the tasks in the calling process, one after the other (nothing to retry:
the driver is the worker). ``workers > 1`` runs them in a pool of ``spawn``-ed processes
(:class:`concurrent.futures.ProcessPoolExecutor`, started at the first batch and kept until
:meth:`LocalExecutor.close`): a worker that dies (killed, out of memory)
breaks the pool, so the executor starts a new one and submits again the tasks that had not
finished, at most ``max_retries`` times in a batch. A task's result is yielded once, when it
finished; the results finished before the break are yielded, not run again.
"""

from __future__ import annotations

import copy
import multiprocessing
import warnings
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from cadp_gym.exceptions import WorkerDiedError
from cadp_gym.execution.base import Executor, SharedFiles, by_reference, check_exists, run_in_worker, single_thread

__all__ = ["LocalExecutor", "LocalFiles"]

T = TypeVar("T")
R = TypeVar("R")


class LocalFiles(SharedFiles):
    """A path of this machine: the workers are on it too."""

    def __init__(self, path: Path) -> None:
        self._path = path

    def path(self) -> Path:
        return self._path

    def __repr__(self) -> str:
        return f"LocalFiles({str(self._path)!r})"


class LocalExecutor(Executor):
    """The tasks in this process (``workers == 1``) or in a pool of ``workers`` processes.

    Args:
        workers: processes at once (>= 1).
        max_retries: new pools a batch may start after workers died.
        setup: run once in each worker process (module-level: it is pickled by reference).
    """

    name: ClassVar[str] = "local"

    def __init__(self, workers: int = 1, max_retries: int = 3, setup: Callable[[], None] | None = single_thread):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        self.workers, self.max_retries, self.setup = workers, max_retries, setup
        self._pool: ProcessPoolExecutor | None = None  # started at the first batch, kept for the next

    @property
    def parallelism(self) -> int:
        return self.workers

    def share_files(self, path: str | Path) -> SharedFiles:
        return LocalFiles(check_exists(path))

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Generator[tuple[int, R], None, None]:
        if self.workers == 1:
            # a copy of the item, as a pool's worker gets: a task never changes the caller's items
            return ((i, run_in_worker(self.setup, fn, copy.deepcopy(item))) for i, item in enumerate(items))
        return self._pooled(fn, items)

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))
        return self._pool

    def _drop_pool(self, terminate: bool = False) -> None:
        """Shut the pool down, its queued tasks cancelled; with ``terminate`` its running tasks too.

        ``ProcessPoolExecutor`` has no public way to stop a running task before Python 3.14
        (``terminate_workers``), so the workers are terminated through the pool's process table."""
        if self._pool is None:
            return
        pool, self._pool = self._pool, None
        if terminate:
            stop = getattr(pool, "terminate_workers", None)
            if stop is not None:
                stop()
                return
            processes = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for proc in processes:
                if proc.is_alive():
                    proc.terminate()
            for proc in processes:
                proc.join(timeout=5)
            return
        pool.shutdown(wait=False, cancel_futures=True)

    def _pooled(self, fn: Callable[[T], R], items: Sequence[T]) -> Generator[tuple[int, R], None, None]:
        fn = by_reference(fn)
        pending = dict(enumerate(items))
        breaks = 0
        while pending:
            pool = self._get_pool()
            futures: dict[Future[Any], int] = {
                pool.submit(run_in_worker, self.setup, fn, item): i for i, item in pending.items()
            }
            broken = False
            try:
                for f in as_completed(futures):
                    if isinstance(f.exception(), BrokenProcessPool):
                        broken = True
                        break
                    i = futures[f]
                    result = f.result()  # a task's own exception ends the batch here
                    del pending[i]
                    yield i, result
                if broken:  # the tasks that finished before the break count; the others run again
                    for f, i in futures.items():
                        if i in pending and f.done() and f.exception() is None:
                            del pending[i]
                            yield i, f.result()
            finally:
                for f in futures:  # a batch left early (or failed): its queued tasks do not run
                    f.cancel()
                if broken:
                    self._drop_pool()
            if broken:
                breaks += 1
                if breaks > self.max_retries:
                    raise WorkerDiedError(
                        f"the worker processes died {breaks} times in one batch; {len(pending)} of "
                        f"{len(items)} tasks did not finish"
                    )
                warnings.warn(
                    f"a worker process died; running the {len(pending)} unfinished tasks again "
                    f"(retry {breaks} of {self.max_retries})",
                    RuntimeWarning,
                    stacklevel=2,
                )

    def close(self) -> None:
        """Stop the worker processes: the tasks of a batch left early are cancelled, those running
        terminated (their results would be lost anyway)."""
        self._drop_pool(terminate=True)
