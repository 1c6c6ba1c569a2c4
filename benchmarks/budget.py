r"""Success and safety against the candidate budget: the CADP pipeline at N candidates a plan.

``python -m benchmarks.budget cadp vanilla --budgets 1 4 16 --episodes 25 --workers 2 --out out/budget``

The paper's CADP executes one sample a plan; this project's agent samples batches of 16 and screens
them (:class:`~policies.path_diffusion.PathDiffusionAgent`). This runs
:mod:`benchmarks.path_policy` once per budget :math:`N` (``n_samples`` :math:`= N`, one batch a
plan, so :math:`N` is the whole budget of a plan; the agent's other defaults as they are) for each
policy, wrapped and nominal, on seeds ``--seed`` .. ``--seed + --episodes - 1`` of each scenario,
and writes ``OUT/budget.md`` (one row per policy, execution and :math:`N`: success and safety with
their 95 % intervals, the share of plans with a valid candidate, the plan cost) and
``OUT/budget.png`` (success and safety against :math:`N`). Each budget's episodes are in
``OUT/n<N>/`` and resume as :mod:`benchmarks.path_policy`'s do: the same command goes on.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks import path_policy
from benchmarks.report import write_report
from cadp_gym import execution
from cadp_gym.cli import plain

__all__ = ["figure", "main", "table"]


def _pooled(rows: list[dict[str, Any]], key: str) -> tuple[int, int]:
    """``rows``' share ``key`` (a rate per scenario row) as episodes over all of them: ``(k, n)``."""
    n = sum(r["episodes"] for r in rows)
    return round(sum(r[key] * r["episodes"] for r in rows)), n


def _cell(rows: list[dict[str, Any]], policy: str, mode: str, n: int) -> list[dict[str, Any]]:
    return [r for r in rows if (r["policy"], r["mode"], r["budget"]) == (policy, mode, n)]


def table(rows: list[dict[str, Any]]) -> str:
    """The Markdown table of ``rows`` (path_policy's rows, each with its ``budget``), one line per
    policy, execution and budget, averaged over the scenarios."""
    from cadp_gym.stats import Rate

    lines = [
        "| policy | execution | N | episodes | success % [95 %] | safety % [95 %] | plans with a valid candidate % | "
        "plan ms median (mean of the scenarios') |",
        "|---|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(r["policy"], r["mode"], r["budget"]) for r in rows}, key=lambda k: (k[0], k[1], k[2]))
    for policy, mode, n in keys:
        rs = _cell(rows, policy, mode, n)
        ok, safe = Rate(*_pooled(rs, "success")), Rate(*_pooled(rs, "safety"))
        eps = ok.n
        valid = sum(r["plans_with_valid"] * r["episodes"] for r in rs) / eps
        ms = sum(r["plan_ms_median"]["total"] for r in rs) / len(rs)
        lines.append(
            f"| {Path(policy).name} | {mode} | {n} | {eps} | {ok.percent()} | {safe.percent()} | {100 * valid:.1f} | "
            f"{ms:.0f} |"
        )
    return "\n".join(lines) + "\n"


def figure(rows: list[dict[str, Any]], out: Path) -> Path:
    """``out/budget.png``: success and safety (% of the episodes of all scenarios) against the
    budget :math:`N` (log scale), one line per policy and execution."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for policy, mode in sorted({(r["policy"], r["mode"]) for r in rows}):
        budgets = sorted({r["budget"] for r in rows if (r["policy"], r["mode"]) == (policy, mode)})
        for k, key in enumerate(("success", "safety")):
            ys = [100 * k / m for k, m in (_pooled(_cell(rows, policy, mode, n), key) for n in budgets)]
            ax[k].plot(budgets, ys, "o-" if mode == "wrapped" else "s--", label=f"{Path(policy).name}, {mode}")
    every = sorted({r["budget"] for r in rows})
    for k, key in enumerate(("success", "safety")):
        ax[k].set_xscale("log", base=2)
        ax[k].set_xticks(every, [str(n) for n in every])
        ax[k].set_xlabel("candidates a plan, N")
        ax[k].set_ylabel(f"{key} %")
        ax[k].set_ylim(0, 103)
        ax[k].set_title(f"{key} against the budget")
        ax[k].grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    path = out / "budget.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point (``--help``)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.budget", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("policies", nargs="+", help="kept policy names or checkpoint directories (path_policy's)")
    p.add_argument("--budgets", nargs="+", type=int, default=[1, 4, 16], help="candidates a plan, N")
    p.add_argument("--episodes", type=int, default=25, help="seeds of each scenario")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env", nargs="+", default=list(path_policy.ENVS), choices=path_policy.ENVS)
    p.add_argument("--modes", nargs="+", default=list(path_policy.MODES), choices=path_policy.MODES)
    execution.add_arguments(p)
    p.add_argument("--out", type=Path, default=Path("out/budget"))
    args = p.parse_args(argv)
    if any(n < 1 for n in args.budgets) or args.episodes < 1:
        p.error("--budgets and --episodes must be >= 1")
    rows: list[dict[str, Any]] = []
    for n in sorted(set(args.budgets)):
        sub = args.out / f"n{n}"
        run = [*args.policies, "--n-samples", str(n), "--batches", "1", "--episodes", str(args.episodes),
               "--seed", str(args.seed), "--env", *args.env, "--modes", *args.modes, "--out", str(sub),
               "--executor", args.executor, "--workers", str(args.workers),
               *(["--address", args.address] if args.address else [])]  # fmt: skip
        path_policy.main(run)
        rows += [r | {"budget": n} for r in json.loads((sub / "results.json").read_text())["rows"]]
    md = table(rows)
    figure(rows, args.out)
    write_report(args.out, {"rows": rows}, md, argv)
    (args.out / "budget.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
