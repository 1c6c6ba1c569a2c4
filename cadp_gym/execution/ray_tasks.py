"""The Ray executor: each task a Ray task (``--executor ray [--address auto | ray://host:port]``).

Without an address (and without a Ray already initialised in this process) the executor starts a
local Ray cluster sized to the machine and shuts it down at :meth:`RayExecutor.close`; with one it
connects to that cluster (``auto``: the one this machine belongs to, ``ray start --head``;
``ray://host:port``: a remote head through Ray Client) and leaves it running. A task asks for one
CPU. A task whose worker process dies (killed, out of memory, its node lost) is retried by Ray,
``max_retries`` times; its exception (a bug, a bad config) is not retried but raised on the
driver as the original exception. A task gets its own (writable) copy of its item and the
driver its own copy of the result, as with a process pool (Ray itself hands numpy arrays over
read-only).

:meth:`RayExecutor.share_files` puts the bytes of a file or directory into Ray's object store
once; the first task on each node that asks writes them to a directory named by their hash under
the node's temporary directory and every later task there finds them: the workers load weights
from the driver's bytes, not from their own copy of the package's files.
"""

from __future__ import annotations

import copy
import hashlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Generator, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from cadp_gym.exceptions import WorkerDiedError
from cadp_gym.execution.base import Executor, SharedFiles, by_reference, check_exists, run_in_worker, single_thread

__all__ = ["RayExecutor", "RayFiles"]

T = TypeVar("T")
R = TypeVar("R")


def _read_tree(root: Path) -> dict[str, bytes]:
    """``relative path -> bytes`` of a directory's files (a file alone: its name)."""
    if root.is_file():
        return {root.name: root.read_bytes()}
    return {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()}


def _digest(files: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(name.encode() + b"\0" + hashlib.sha256(files[name]).digest())
    return h.hexdigest()


def _run_copied(setup: Callable[[], None] | None, fn: Callable[[T], R], item: T) -> R:
    """The Ray task: :func:`run_in_worker` on a copy of ``item``. Ray hands a task the numpy
    arrays of its arguments read-only, straight from the object store; a copy makes them the
    task's own, as a process pool's pickled arguments are."""
    return run_in_worker(setup, fn, copy.deepcopy(item))


class RayFiles(SharedFiles):
    """A file or directory in Ray's object store (``ref``: its ``{relative path: bytes}``).

    Attributes:
        name: the file's or directory's name (kept: a loader may read it, e.g. a ``.zip`` suffix).
        digest: SHA-256 over the relative paths and the contents.
        is_dir: a directory (else one file).
    """

    def __init__(self, name: str, digest: str, is_dir: bool, ref: Any) -> None:
        self.name, self.digest, self.is_dir, self.ref = name, digest, is_dir, ref

    def path(self) -> Path:
        root = Path(tempfile.gettempdir()) / "cadp_gym_shared" / self.digest[:32]
        target = root / self.name
        if not target.exists():
            import ray

            files: dict[str, bytes] = ray.get(self.ref)
            staging = root.parent / f".{self.digest[:32]}.{uuid.uuid4().hex}"
            for rel, data in files.items():
                dest = staging / self.name / rel if self.is_dir else staging / rel
                dest.parent.mkdir(parents=True, exist_ok=True)
                dest.write_bytes(data)
            try:  # a rename is atomic: a task beside this one that wrote the same bytes first wins
                os.rename(staging, root)
            except OSError:
                shutil.rmtree(staging, ignore_errors=True)
        return target

    def __deepcopy__(self, memo: dict[int, Any]) -> RayFiles:
        return self  # a handle: the object store holds the bytes

    def __repr__(self) -> str:
        return f"RayFiles({self.name!r}, {self.digest[:12]})"


class RayExecutor(Executor):
    """Tasks on a Ray cluster (module docstring).

    Args:
        address: ``None`` (a local cluster, or the Ray this process already initialised),
            ``"auto"`` or ``"ray://host:port"``.
        max_retries: Ray's retries of a task whose worker died.
        setup: run once in each worker process before its first task.
        num_cpus: the CPUs of a local cluster this executor starts (default: the machine's).
    """

    name: ClassVar[str] = "ray"

    def __init__(
        self,
        address: str | None = None,
        max_retries: int = 3,
        setup: Callable[[], None] | None = single_thread,
        num_cpus: int | None = None,
    ) -> None:
        import ray

        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        self._owns = False
        if not ray.is_initialized():
            if address is None:
                ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
            self._owns = True
        self.setup, self.max_retries = setup, max_retries
        self._task: Any = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_run_copied)

    @property
    def parallelism(self) -> int:
        import ray

        return max(1, int(ray.cluster_resources().get("CPU", 1)))

    def share_files(self, path: str | Path) -> SharedFiles:
        import ray

        p = check_exists(path)
        files = _read_tree(p)
        return RayFiles(p.name, _digest(files), p.is_dir(), ray.put(files))

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Generator[tuple[int, R], None, None]:
        import ray
        from ray.exceptions import RayError, RayTaskError

        fn = by_reference(fn)
        refs = {self._task.remote(self.setup, fn, item): i for i, item in enumerate(items)}
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                for ref in done:
                    i = refs.pop(ref)
                    try:
                        result = copy.deepcopy(ray.get(ref))  # writable arrays, as from a pool
                    except RayTaskError as e:  # fn raised: the original exception, on the driver
                        raise e.as_instanceof_cause() from None
                    except RayError as e:  # its worker or node died, retries spent
                        raise WorkerDiedError(
                            f"task {i} failed {self.max_retries + 1} times (Ray's retries spent): {e}"
                        ) from e
                    yield i, result
        finally:
            for ref in refs:
                ray.cancel(ref, force=True)

    def close(self) -> None:
        import ray

        if self._owns and ray.is_initialized():
            ray.shutdown()
        self._owns = False
