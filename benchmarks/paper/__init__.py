"""``python -m benchmarks paper``: the paper's comparison regenerated, Tables II-VII and Fig. 6.

::

    python -m benchmarks paper --workers 2                     # every table at the paper's N
    python -m benchmarks paper --executor ray --address auto   # the same on a Ray cluster
    python -m benchmarks paper --tables II --methods cadp vanilla --episodes 100
    python -m benchmarks paper --quick                         # one episode a row and scenario

Each method is a pipeline of :mod:`benchmarks.methods`. The harness runs the episodes the
requested tables need (Tables II, III and VII: ``N / 4`` seeds of each of the four scenarios, the
paper's N = 500 a row by default; Tables IV and V: N = 100 seeds of Cluttered and of the narrow
passage; seeds from 0, so a table's episodes are those of the others where they overlap), one
record per episode appended to ``OUT/records.jsonl`` as it finishes
(:mod:`benchmarks.paper.records`): run again, the same command resumes. Chunks of ``--chunk``
episodes, the rows' chunks taken in turn, are the tasks of the executor
(:mod:`cadp_gym.execution`: local processes, or Ray tasks with the weights in Ray's object store);
the records do not depend on which. The tables (:mod:`benchmarks.paper.tables`) and Fig. 6
(:mod:`benchmarks.paper.figures`) are computed from the records alone and written to
``OUT/tables.md``, ``OUT/results.json``, ``OUT/fig6.png`` and ``.svg``; ``--update-docs
docs/results.md`` writes the tables into that file's paper section.
``--rerun LABEL`` runs the requested rows again where they are recorded (e.g. their timings in one
run, after a code change), the new records labelled so and superseding the old ones.
Table VI (gradient norms of the two losses by distance to the constraint) is
:mod:`benchmarks.path_gradient_norms`' table on the kept ``cadp`` weights and the bundled
demonstrations, run once and kept in ``OUT/table6.md`` and ``OUT/table6.json``
(``--rerun-table6`` measures it again).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

from benchmarks.methods import METHODS, SharedWeights, missing_weights, share_weights
from benchmarks.paper.records import RecordStore, rerun_label, run_episodes
from benchmarks.paper.tables import ALL, TABLES, commits_markdown, committed, row_stats, rows_of, table_markdown
from benchmarks.report import update_section, write_report
from cadp_gym import execution
from cadp_gym.cli import plain
from cadp_gym.execution import EpisodeBar, Executor

__all__ = ["interleave", "main", "plan_jobs"]


def _seeds(table: str, episodes: int, scenarios: Sequence[str]) -> dict[str, list[int]]:
    """Seeds per scenario of ``table`` at ``episodes`` a row (split over its scenarios)."""
    spec = TABLES[table]
    per = episodes if len(spec["envs"]) == 1 else math.ceil(episodes / len(spec["envs"]))
    return {e: list(range(per)) for e in spec["envs"] if e in scenarios}


def episodes_of(table: str, episodes: int | None, quick: bool) -> int:
    """Episodes a row of ``table``: one a scenario with ``quick``, else ``episodes`` or the paper's N."""
    if quick:
        return len(TABLES[table]["envs"])
    return int(TABLES[table]["episodes"] if episodes is None else episodes)


def plan_jobs(
    tables: Sequence[str], methods: Sequence[str], scenarios: Sequence[str], episodes: int | None, quick: bool = False
) -> dict[str, dict[str, set[int]]]:
    """``method -> scenario -> seeds`` the requested tables need (each table's rows among ``methods``)."""
    need: dict[str, dict[str, set[int]]] = {}
    for t in tables:
        if t == "VI":
            continue
        for m in rows_of(t, methods):
            for e, seeds in _seeds(t, episodes_of(t, episodes, quick), scenarios).items():
                need.setdefault(m, {}).setdefault(e, set()).update(seeds)
    return need


def interleave(groups: Sequence[Sequence[Any]]) -> list[Any]:
    """The chunks of every (method, scenario) in turn, one of each group a round: the rows of one run
    then share the machine's load over the run alike, so that their per-decision times compare
    (Table VII), where running them one after the other would give each the load of its own minutes.

    ``[[a1, a2, a3], [b1], [c1, c2]] -> [a1, b1, c1, a2, c2, a3]``
    """
    out: list[Any] = []
    for k in range(max((len(g) for g in groups), default=0)):
        out += [g[k] for g in groups if k < len(g)]
    return out


Job = tuple[str, str, list[int], int | None, SharedWeights | None]  # method, scenario, seeds, max steps, weights


def _job(job: Job) -> list[dict[str, Any]]:
    """One task: the records of a chunk of one method's seeds in one scenario (built in the worker)."""
    method, env_id, seeds, max_steps, weights = job
    return run_episodes(method, env_id, seeds, max_steps, weights=weights)


def _run(store: RecordStore, jobs: list[Job], executor: Executor, rerun: str | None = None) -> None:
    """The jobs on ``executor``, each chunk's records appended to ``store`` as it finishes (with
    ``rerun``: labelled so, superseding the stored records of their episodes)."""
    with EpisodeBar(sum(len(j[2]) for j in jobs)) as bar:
        for _, recs in executor.map(_job, jobs):
            if rerun is not None:
                recs = [{**r, "rerun": rerun} for r in recs]
            store.add(recs)
            bar.add(recs, note=f"{recs[0]['method']} {recs[0]['env'][5:-3]}")


def _recorded(store: RecordStore, key: tuple[str, str, int], rerun: str | None) -> bool:
    """Whether the episode ``key`` needs no run: recorded (with ``rerun``: labelled at least so)."""
    if key not in store:
        return False
    return rerun is None or rerun_label(store.get(key)) >= rerun


def _table6(out: Path, rerun: bool) -> str:
    path = out / "table6.md"
    if path.exists() and not rerun:
        return path.read_text()
    from benchmarks import path_gradient_norms

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        path_gradient_norms.main(["--json", str(out / "table6.json"), "--no-progress"])
    path.write_text(buf.getvalue())
    return buf.getvalue()


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point (``--help``)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks paper", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--tables", nargs="+", default=["II", "III", "IV", "V", "VI", "VII"],
                   choices=["II", "III", "IV", "V", "VI", "VII"])  # fmt: skip
    p.add_argument("--figures", nargs="*", default=["6"], choices=["6"], help="'--figures' alone: none")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--scenarios", nargs="+", default=list(ALL), choices=list(ALL))
    p.add_argument("--episodes", type=int, help="episodes a row (default: the paper's N of each table)")
    p.add_argument("--quick", action="store_true", help="one episode a row and scenario (a smoke test of the harness)")
    p.add_argument("--max-steps", type=int, help="decisions an episode at most (default: the env's time limit)")
    p.add_argument("--chunk", type=int, default=5, help="episodes per worker task")
    execution.add_arguments(p)
    p.add_argument("--out", type=Path, default=Path("out/paper"))
    p.add_argument("--from-records", type=Path, action="append", default=[],
                   help="records (JSON lines, .gz too) to add before running, e.g. the committed ones")  # fmt: skip
    p.add_argument("--no-run", action="store_true", help="no episodes: the tables from the records there are")
    p.add_argument("--rerun", metavar="LABEL",
                   help="run the requested rows' episodes again, also those recorded, unless recorded with this "
                        "label (or a later one, in sort order; e.g. a date): the new records, labelled, supersede "
                        "the old; run again, the same command resumes")  # fmt: skip
    p.add_argument("--rerun-table6", action="store_true", help="measure Table VI again")
    p.add_argument("--update-docs", type=Path, help="write the tables into this Markdown file's paper section")
    p.add_argument("--allow-dirty", action="store_true",
                   help="let --update-docs write tables from records of uncommitted (or unknown) code; refused "
                        "otherwise, and the header then counts them")  # fmt: skip
    args = p.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        p.error("--episodes must be >= 1")
    if args.rerun is not None and not args.rerun.strip():
        p.error("--rerun needs a non-empty label")
    missing = {m: why for m in args.methods if (why := missing_weights(METHODS[m])) is not None}
    runnable = [m for m in args.methods if m not in missing]
    store = RecordStore(args.out / "records.jsonl")
    store.add_files(args.from_records)
    need = plan_jobs(args.tables, runnable, args.scenarios, args.episodes, args.quick)
    groups: list[list[tuple[str, str, list[int]]]] = []
    for m, by_env in need.items():
        for e, wanted in by_env.items():
            todo = sorted(s for s in wanted if not _recorded(store, (m, e, s), args.rerun))
            groups.append([(m, e, todo[k : k + args.chunk]) for k in range(0, len(todo), args.chunk)])
    pending = interleave(groups)
    for why in missing.values():
        print(f"skipped: {why}", file=sys.stderr)
    n_todo = 0 if args.no_run else sum(len(j[2]) for j in pending)
    print(f"{len(store)} records kept in {store.path}; {n_todo} episodes to run", file=sys.stderr)
    tic = time.perf_counter()
    if n_todo:
        with execution.from_args(args) as executor:
            weights = {m: share_weights(m, executor) for m in {j[0] for j in pending}}
            _run(store, [(m, e, seeds, args.max_steps, weights[m]) for m, e, seeds in pending], executor, args.rerun)
    sections, results = [], {}
    uncommitted: dict[tuple[str, str], int] = {}  # (row, stamp) -> its records in the largest table
    for t in [t for t in args.tables if t != "VI"]:
        seeds = _seeds(t, episodes_of(t, args.episodes, args.quick), args.scenarios)
        rows = rows_of(t, runnable)
        stats = {m: row_stats([r for e, s in seeds.items() for r in store.select([m], [e], s)]) for m in rows}
        n = sum(len(s) for s in seeds.values())
        title = f"### Table {t}: {TABLES[t]['title']} ({n} episodes a row: seeds {_seed_text(seeds)})"
        prov = commits_markdown(stats, rows)
        sections.append(f"{title}\n\n{table_markdown(t, stats, rows_of(t, args.methods), missing)}\n{prov}\n")
        for m in rows:
            for c, k in stats[m].get("commits", {}).items():
                if not committed(c):
                    uncommitted[(m, c)] = max(uncommitted.get((m, c), 0), k)
        results[t] = {m: _jsonable(s) for m, s in stats.items()}
        if t == "II" and args.figures and any(s.get("episodes") for s in stats.values()):
            from benchmarks.paper.figures import figure6

            figure6(stats, rows, args.out)
    if "VI" in args.tables:
        six = _table6(args.out, args.rerun_table6).strip()
        sections.append(f"### Table VI: gradient norms by distance to the constraint\n\n{six}\n")
    from cadp_gym.provenance import short_commit

    commit = short_commit(" (uncommitted changes)")
    head = (
        f"Generated by `python -m benchmarks paper {' '.join(argv if argv is not None else sys.argv[1:])}` "
        f"on {time.strftime('%Y-%m-%d')}, commit {commit}, {os.cpu_count()} CPU cores. "
        "Each cell: ours [95 % interval] (the paper's value)."
    )
    dirty = ", ".join(f"`{m}` {c} ({k})" for (m, c), k in sorted(uncommitted.items()))
    if dirty:
        head += f" Records of uncommitted or unknown code in these rows: {dirty}."
    text = head + "\n\n" + "\n".join(sections)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tables.md").write_text(text)
    write_report(args.out, {"tables": results, "missing": missing}, text, argv)
    if args.update_docs is not None:
        if dirty and not args.allow_dirty:
            print(f"--update-docs refused: records of uncommitted or unknown code ({dirty}); run those rows "
                  f"again from a committed tree, or pass --allow-dirty (the header then says so). The tables "
                  f"are in {args.out / 'tables.md'}", file=sys.stderr)  # fmt: skip
            return 2
        update_section(args.update_docs, text, "paper-tables")
    print(text)
    print(f"records: {store.path}; tables: {args.out / 'tables.md'}; figure: {args.out / 'fig6.png'} "
          f"({time.perf_counter() - tic:.0f} s)", file=sys.stderr)  # fmt: skip
    return 0


def _seed_text(seeds: dict[str, list[int]]) -> str:
    parts = {("0" if max(s) == 0 else f"0-{max(s)}") if s else "none" for s in seeds.values()}
    envs = ", ".join(e[5:-3] for e in seeds)
    return f"{' / '.join(sorted(parts))} of {envs}"


def _jsonable(s: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in s.items():
        if k == "tracking_per_episode":
            continue
        if hasattr(v, "k") and hasattr(v, "n"):
            out[k] = {"k": v.k, "n": v.n, "value": v.value}
        else:
            out[k] = v
    return out


if __name__ == "__main__":
    raise SystemExit(main())
