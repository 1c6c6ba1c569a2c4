"""The executor contract (cadp_gym.execution): each task's result once, whichever executor ran it;
a killed worker's task retried; the same records from the local and the Ray executor; the
driver's resume. The Ray tests share one local cluster of 2 CPUs (no dashboard)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cadp_gym.exceptions import ExecutorError
from cadp_gym.execution import Executor, LocalExecutor, make_executor

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- task functions
# module-level: the workers import them by reference (this module imports nothing heavy)
def square(x: int) -> int:
    return x * x


def die_once(item: tuple[str, int, int]) -> dict[str, Any]:
    """A record; the first attempt at ``victim`` kills its own worker process (as the OOM killer would)."""
    marker, i, victim = item
    if i == victim and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return {"method": "m", "env": "e", "seed": i, "pid": os.getpid()}


def bump(item: dict[str, Any]) -> dict[str, Any]:
    item["q"] += 1.0  # in place: a task owns its item
    return item


def fail(x: int) -> int:
    raise KeyError(f"bad item {x}")


def sleep_long(item: tuple[str, int]) -> int:
    """Writes its pid to a file (whole: written aside, then renamed, so that a reader never sees it
    empty), then sleeps far longer than a test runs."""
    folder, i = item
    aside = Path(folder, f"{i}.pid.part")
    aside.write_text(str(os.getpid()))
    aside.replace(Path(folder, f"{i}.pid"))
    time.sleep(0.05 if i == 0 else 600)
    return i


def read_shared(handle: Any) -> tuple[str, str]:
    p = handle.path()
    return p.name, (p / "a.txt").read_text() + (p / "sub" / "b.txt").read_text()


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[Any]:
    """One local Ray cluster for the module's Ray tests; its workers import this checkout."""
    ray = pytest.importorskip("ray")
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), old) if p)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


def _executor(kind: str, request: pytest.FixtureRequest) -> Executor:
    """No worker setup: these tasks need no torch."""
    if kind == "ray":
        request.getfixturevalue("ray_cluster")
        from cadp_gym.execution.ray_tasks import RayExecutor

        return RayExecutor(setup=None)  # joins the fixture's cluster, leaves it running at close
    return LocalExecutor(workers=1 if kind == "inline" else 2, setup=None)


# ---------------------------------------------------------------------------------------------- the contract
@pytest.mark.parametrize("kind", ["inline", "pool", "ray"])
def test_each_task_result_comes_once_and_files_are_shared(kind: str, request, tmp_path) -> None:
    (tmp_path / "w" / "sub").mkdir(parents=True)
    (tmp_path / "w" / "a.txt").write_text("weights ")
    (tmp_path / "w" / "sub" / "b.txt").write_text("and more")
    with _executor(kind, request) as ex:
        out = list(ex.map(square, list(range(7))))
        assert sorted(i for i, _ in out) == list(range(7)) and all(r == i * i for i, r in out)
        import numpy as np

        items = [{"q": np.zeros(3)}, {"q": np.ones(3)}]
        got = dict(ex.map(bump, items))
        got[0]["q"] *= 2.0  # the driver's result is its own too
        assert got[0]["q"].tolist() == [2.0] * 3 and got[1]["q"].tolist() == [2.0] * 3
        assert items[0]["q"].tolist() == [0.0] * 3  # and the caller's items are not the task's
        handle = ex.share_files(tmp_path / "w")
        assert [r for _, r in ex.map(read_shared, [handle, handle])] == [("w", "weights and more")] * 2
        with pytest.raises(KeyError, match="bad item"):  # a task's own exception, as raised
            list(ex.map(fail, [1]))
        with pytest.raises(FileNotFoundError):
            ex.share_files(tmp_path / "absent")


@pytest.mark.parametrize("kind", ["pool", "ray"])
def test_a_killed_workers_task_is_retried_and_recorded_once(kind: str, request, tmp_path) -> None:
    from benchmarks.paper.records import RecordStore

    store = RecordStore(tmp_path / "records.jsonl")
    marker = str(tmp_path / "killed")
    with pytest.warns(RuntimeWarning) if kind == "pool" else contextlib.nullcontext(), _executor(kind, request) as ex:
        for _, rec in ex.map(die_once, [(marker, i, 2) for i in range(5)]):
            store.add([rec])
    assert Path(marker).exists()  # the worker was killed once
    lines = (tmp_path / "records.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["seed"] for x in lines) == [0, 1, 2, 3, 4]  # every record, each once
    assert int(Path(marker).read_text()) != store.get(("m", "e", 2))["pid"]  # retried in another process


def test_closing_a_pool_left_early_stops_its_running_tasks(tmp_path) -> None:
    ex = LocalExecutor(workers=2)
    with ex:
        for i, _ in ex.map(sleep_long, [(str(tmp_path), i) for i in range(4)]):
            assert i == 0
            break  # the caller stops reading; the task still sleeping must not outlive the executor
        deadline = time.monotonic() + 60
        while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    pids = [int(p.read_text()) for p in tmp_path.glob("*.pid")]
    assert len(pids) >= 2
    for pid in pids:
        with pytest.raises(ProcessLookupError):  # terminated and reaped, not left sleeping
            os.kill(pid, 0)


def test_a_function_of_a_python_m_main_goes_by_reference(monkeypatch) -> None:
    import importlib.machinery
    import sys
    import types

    from cadp_gym.execution.base import by_reference

    main = types.ModuleType("__main__")
    main.__spec__ = importlib.machinery.ModuleSpec("tests.test_execution", None)
    monkeypatch.setitem(sys.modules, "__main__", main)

    def twin(x: int) -> int:
        return x

    twin.__module__, twin.__qualname__ = "__main__", "square"  # as `python -m tests.test_execution` defines it
    assert by_reference(twin) is square
    assert by_reference(fail) is fail  # an importable module's function as it is


def test_make_executor_refuses_what_it_does_not_know() -> None:
    with pytest.raises(ExecutorError, match="unknown executor"):
        make_executor("spark")
    with pytest.raises(ExecutorError, match="--address"):
        make_executor("local", address="auto")
    with pytest.raises(ValueError):
        LocalExecutor(workers=0)


# ---------------------------------------------------------------------------------------------- records
_SHORT = ["--agents", "greedy", "--other-episodes", "6", "--fault-share", "0.34", "--max-steps", "2", "--chunk", "2",
          "--no-progress"]  # fmt: skip


def _outcomes(path: Path) -> dict[tuple[Any, ...], str]:
    from benchmarks.paper.records import outcome, read_records

    return {
        (r["pipeline"], r["fault"], r["env"], r["seed"]): json.dumps(outcome(r), sort_keys=True)
        for r in read_records(path)
    }


def test_the_cadp_pipeline_gives_the_same_records_on_ray_as_locally(ray_cluster, tmp_path) -> None:
    from benchmarks.methods import share_weights
    from benchmarks.paper.records import outcome
    from benchmarks.soak import run_task, seed_of

    seeds = [seed_of("none", "CADP-Cluttered-v0", j) for j in (0, 1)]
    runs = {}
    for kind in ("local", "ray"):
        with make_executor(kind) as ex:
            task = ("cadp", "none", "CADP-Cluttered-v0", seeds, 2, share_weights("cadp", ex))
            runs[kind] = [json.dumps(outcome(r), sort_keys=True) for _, recs in ex.map(run_task, [task]) for r in recs]
    assert runs["ray"] == runs["local"] and len(runs["ray"]) == 2  # byte-equal, timings aside


def test_the_soak_resumes_after_its_driver_died_on_another_executor(ray_cluster, tmp_path) -> None:
    from benchmarks.soak import main

    main([*_SHORT, "--out", str(tmp_path / "full")])
    full = _outcomes(tmp_path / "full" / "records.jsonl")
    assert len(full) == 6 and {k[1] for k in full} >= {"none", "torque disturbance +-3 N m"}
    # a driver killed while writing: three records and a torn fourth line
    lines = (tmp_path / "full" / "records.jsonl").read_text().splitlines()
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "records.jsonl").write_text("\n".join(lines[:3]) + "\n" + lines[3][:40])
    main([*_SHORT, "--out", str(tmp_path / "cut"), "--executor", "ray"])  # the same command, resumed on Ray
    cut = _outcomes(tmp_path / "cut" / "records.jsonl")
    assert cut == full  # nothing lost, nothing twice, the same records
    assert len((tmp_path / "cut" / "records.jsonl").read_text().splitlines()) == 7  # 6 and the torn line
    md = (tmp_path / "cut" / "results.md").read_text()
    assert "| greedy / none | 4 |" in md and "6 of 6 episodes recorded (3 run now" in md


def test_the_evaluation_cli_runs_on_ray_as_in_one_process(ray_cluster, tmp_path, capsys) -> None:
    from benchmarks.evaluate import main

    args = ["--agent", "ppo", "--wrapped", "--episodes", "3", "--max-steps", "2", "--seed", "7"]
    assert main([*args, "--json", str(tmp_path / "one.json")]) == 0
    assert main([*args, "--executor", "ray", "--chunk", "2", "--json", str(tmp_path / "ray.json")]) == 0
    one, on_ray = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("one", "ray"))
    timings = ("inference_ms_mean", "inference_ms_max", "inference_ms_median", "reset_ms")
    assert [{k: v for k, v in e.items() if k not in timings} for e in on_ray["episodes"]] == [
        {k: v for k, v in e.items() if k not in timings} for e in one["episodes"]
    ]
    assert (
        on_ray["policy"] == one["policy"] == "ppo:ppo_cluttered" and "| ppo:ppo_cluttered |" in capsys.readouterr().out
    )
