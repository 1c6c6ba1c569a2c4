r"""The paper's Tables II-V and VII, computed from the harness' records only, with the paper's value
beside ours in every cell.

Definitions (every rate with its 95 % Wilson interval, :func:`cadp_gym.stats.wilson_interval`):

* **success**: the episode reached the goal; **safety**: no violation of any type (collision,
  joint, velocity, torque limit) at any physics step; **collisions** (Tables IV, V): episodes with
  a collision;
* **time** (Table IV): median time to the goal of the successful episodes (s);
* **tracking** (cm): the mean distance between the executed and the reference TCP, averaged over
  the episodes;
* **infeasible**: episodes with at least one control tick whose QP had no solution (the paper's
  "trials that encountered infeasible optimization problems"), for the rows a QP controls;
* **ms per plan** (Table II's inference time, Table VII's per-plan columns; the paper's figures
  are per plan): the median and 90th percentile of the agent's plans (the first of an episode and
  its re-plans alike), and Table VII's sampling and the agent's own verification (screening,
  verification, projection or filter) per plan;
* **ms per decision** (Table II, Table VII's per-decision columns): the whole cost of one 0.1 s decision
  amortised over the episodes, :math:`\sum (\text{agent} + \text{wrapper verification} +
  \text{control}) / \sum \text{decisions}`, the agent's time that of its ``reset`` (where a
  planner makes its first plan) and ``act`` calls; Table VII splits it into the agent's sampling, the
  verification (the agent's screening, verification, projection or filter, and the wrapper's),
  the control, and the rest (retiming, bookkeeping);
* **relative degradation** (Table III): :math:`s / s_{CADP} - 1` of the success rates.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from benchmarks.methods import METHODS
from cadp_gym.stats import Rate

__all__ = [
    "ALL",
    "PAPER",
    "TABLES",
    "Rate",
    "commits_markdown",
    "commits_of",
    "committed",
    "rate",
    "row_stats",
    "rows_of",
    "table_markdown",
]

Record = Mapping[str, Any]

# The paper's values (arXiv text in ../shared/paper, Tables II-V and VII), by the paper's row label.
# Claims to test, shown beside ours; nothing here is used to compute a cell.
PAPER: dict[str, dict[str, dict[str, float]]] = {
    "II": {
        "Vanilla Diffusion": {"success": 73.2, "safety": 42.8, "ms": 45, "tracking": 3.2},
        "Diffusion+CBF": {"success": 81.5, "safety": 78.3, "ms": 642, "tracking": 2.8},
        "PRESTO [5]": {"success": 85.3, "safety": 82.1, "ms": 125, "tracking": 2.5},
        "CoDiG [9]": {"success": 87.1, "safety": 85.6, "ms": 230, "tracking": 2.4},
        "CLF-CBF-QP [7]": {"success": 68.4, "safety": 100.0, "ms": 85, "tracking": 1.8, "infeasible": 31.6},
        "CADP (Ours)": {"success": 96.4, "safety": 100.0, "ms": 48, "tracking": 1.5},
    },
    "III": {
        "Full CADP": {"success": 96.4, "safety": 100.0, "tracking": 1.5},
        "w/o Key Config": {"success": 65.2, "safety": 92.3, "degradation": -32, "tracking": 2.1},
        "w/o CBF Loss": {"success": 54.8, "safety": 88.7, "degradation": -43, "tracking": 2.4},
        "w/o Unified SMC": {"success": 68.7, "safety": 85.2, "degradation": -29, "tracking": 2.2},
        "w/o Batch Opt.": {"success": 95.8, "safety": 100.0, "degradation": -0.6, "tracking": 1.5},
        "w/o Any Coupling": {"success": 73.2, "safety": 42.8, "degradation": -24, "tracking": 3.2},
    },
    "IV": {
        "Vanilla Diffusion": {"success": 71.0, "collisions": 42, "time": 4.2},
        "PRESTO": {"success": 86.0, "collisions": 18, "time": 4.8},
        "CLF-CBF-QP": {"success": 72.0, "collisions": 0, "time": 4.5},
        "CADP": {"success": 98.0, "collisions": 0, "time": 4.3},
    },
    "V": {
        "CLF-CBF-QP": {"success": 55.0, "infeasible": 45.0, "collisions": 0},
        "CoDiG": {"success": 82.0, "infeasible": 0, "collisions": 8},
        "CADP": {"success": 94.0, "infeasible": 0, "collisions": 0},
    },
    "VII": {
        "Vanilla": {"sampling": 45, "control": 3, "total": 48},
        "Sequential CBF": {"sampling": 45, "verification": 546, "control": 51, "total": 642},
        "CADP (Batch)": {"sampling": 45, "verification": 1, "control": 2, "total": 48},
        "CoDiG": {"sampling": 230, "control": 3, "total": 233},
    },
}

# Which scenarios and how many episodes a table's rows cover by default (the paper's N: Table II
# and III "across all scenarios (N=500)", here 125 seeds of each of the four; IV and V 100 each).
ALL = ("CADP-Cluttered-v0", "CADP-NarrowPassage-v0", "CADP-DynamicObstacle-v0", "CADP-NovelObstacle-v0")
TABLES: dict[str, dict[str, Any]] = {
    "II": {"title": "Performance comparison across all scenarios", "envs": ALL, "episodes": 500},
    "III": {"title": "Ablation study: removing the coupling mechanisms", "envs": ALL, "episodes": 500},
    "IV": {"title": "Cluttered environment", "envs": ("CADP-Cluttered-v0",), "episodes": 100},
    "V": {"title": "Narrow passage", "envs": ("CADP-NarrowPassage-v0",), "episodes": 100},
    "VII": {"title": "Computational cost per plan and per decision (ms)", "envs": ALL, "episodes": 500},
}


def rate(records: Sequence[Record], flag: Callable[[Record], bool]) -> Rate:
    """The share of ``records`` for which ``flag`` holds."""
    return Rate(sum(bool(flag(r)) for r in records), len(records))


def row_stats(records: Sequence[Record]) -> dict[str, Any]:
    """Every figure of a row (module docstring) from its records ``(n,)``."""
    n = len(records)
    if n == 0:
        return {"episodes": 0}
    steps = float(sum(r["steps"] for r in records))
    agent = float(sum(r["agent_ms"] for r in records))
    sampling = float(sum(r["sample_ms"] for r in records))
    verification = float(sum(r["plan_verify_ms"] + r["wrapper_verify_ms"] for r in records))
    timed = [r for r in records if r["control_ms"] is not None]  # None: the env's inline computed torque
    control = float(sum(r["control_ms"] for r in timed))
    total = agent + float(sum(r["wrapper_verify_ms"] for r in records)) + control
    plan_ms = [x for r in records for x in r["plan_ms"]]
    wins = [r["time_to_goal_s"] for r in records if r["success"] and r["time_to_goal_s"] is not None]
    qp = [r for r in records if r.get("qp_ticks") is not None]
    tracking = [r["tracking_error_cm"] for r in records if r["tracking_error_cm"] is not None]
    return {
        "episodes": n,
        "success": rate(records, lambda r: r["success"]),
        "safety": rate(records, lambda r: not r["any_violation"]),
        "collisions": rate(records, lambda r: r["violations"].get("collision", 0) > 0 or r["collisions"] > 0),
        "infeasible": rate(qp, lambda r: r["qp_infeasible"] > 0) if qp else None,
        "infeasible_ticks": (sum(r["qp_infeasible"] for r in qp) / max(1, sum(r["qp_ticks"] for r in qp)))
        if qp
        else None,
        "time_s": float(np.median(wins)) if wins else None,
        "tracking_cm": float(np.mean(tracking)) if tracking else None,
        "tracking_per_episode": tracking,
        "ms": {
            "sampling": sampling / steps,
            "verification": verification / steps,
            "control": control / steps if timed else None,
            "other": (total - sampling - verification - control) / steps,
            "total": total / steps,
        },
        "plan_ms_median": float(np.median(plan_ms)) if plan_ms else None,
        "plan_ms_p90": float(np.percentile(plan_ms, 90)) if plan_ms else None,
        "per_plan": {
            "sampling": sampling / len(plan_ms) if plan_ms else None,
            "verification": float(sum(r["plan_verify_ms"] for r in records)) / len(plan_ms) if plan_ms else None,
        },
        "decisions": int(steps),
        "commits": commits_of(records),
    }


def commits_of(records: Sequence[Record]) -> dict[str, int]:
    """How many of ``records`` each code commit made (their ``code`` stamp: a short hash,
    ``+dirty`` for uncommitted changes; ``"unknown"`` where a record carries none), the most first."""
    counts: dict[str, int] = {}
    for r in records:
        c = str(r.get("code") or "unknown")
        counts[c] = counts.get(c, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def committed(commit: str) -> bool:
    """Whether a record's ``code`` stamp names a committed tree (not ``+dirty``, not unknown)."""
    return commit != "unknown" and not commit.endswith("+dirty")


def commits_markdown(stats: Mapping[str, Mapping[str, Any]], rows: Sequence[str]) -> str:
    """One line naming the commits each of ``rows`` was made by (:func:`commits_of`)."""
    parts = []
    for m in rows:
        c = stats.get(m, {}).get("commits")
        if c:
            parts.append(f"`{m}` " + ", ".join(f"{k} ({v})" for k, v in c.items()))
    return "Records by code commit: " + "; ".join(parts) + "." if parts else ""


def _plan(s: Mapping[str, Any]) -> str:
    """A row's plan cost, "median / 90th percentile" (ms), over every plan of its episodes."""
    if s.get("plan_ms_median") is None:
        return "-"
    return f"{_num(s['plan_ms_median'], 0)} / {_num(s['plan_ms_p90'], 0)}"


def _num(x: float | None, digits: int = 1) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _paper(table: str, label: str | None, key: str, digits: int = 1) -> str:
    v = PAPER.get(table, {}).get(label or "", {}).get(key)
    return "" if v is None else f" ({v:.{digits}f})" if isinstance(v, float) else f" ({v})"


def rows_of(table: str, methods: Sequence[str]) -> list[str]:
    """The methods of ``methods`` that ``table`` has, the paper's rows first (Table II: then
    those beyond the paper)."""
    rows = [m for m in methods if table in METHODS[m].paper]
    if table == "II":
        rows += [m for m in methods if not METHODS[m].paper]
    return rows


def table_markdown(
    table: str, stats: Mapping[str, Mapping[str, Any]], methods: Sequence[str], missing: Mapping[str, str] | None = None
) -> str:
    """Table ``table`` ("II", "III", "IV", "V", "VII") in the paper's layout, one row per method of
    ``methods`` that the table has (``stats[name]``: :func:`row_stats` of its records); a cell is
    "ours [95 % CI] (paper)". ``missing``: methods that could not run, and why (listed under it)."""
    rows = rows_of(table, methods)
    lines: list[str] = []
    if table == "II":
        lines += ["| method | success % | safety % | ms per plan, median / p90 | ms per decision | tracking cm | "
                  "infeasible % | episodes |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    elif table == "III":
        lines += ["| configuration | success % | safety % | relative degradation % | tracking cm | episodes |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
    elif table == "IV":
        lines += ["| method | success % | collisions % | time s | episodes |", "|---|---|---|---|---|"]
    elif table == "V":
        lines += ["| method | success % | infeasible % | collisions % | episodes |", "|---|---|---|---|---|"]
    elif table == "VII":
        lines += ["| method | per plan, mean: sampling | verification | per plan: total, median / p90 | "
                  "per decision: sampling | verification | control | other | total | decisions |",
                  "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    else:
        raise ValueError(f"no table {table!r}: one of {sorted(TABLES)}")
    full = stats.get("cadp", {}).get("success")
    for m in rows:
        s = stats.get(m, {})
        if not s.get("episodes"):
            continue
        label = METHODS[m].paper.get(table)
        name = f"{METHODS[m].label} (`{m}`)"
        if table == "II":
            inf = s["infeasible"]
            lines.append(
                f"| {name} | {s['success'].percent()}{_paper('II', label, 'success')} | "
                f"{s['safety'].percent()}{_paper('II', label, 'safety')} | "
                f"{_plan(s)}{_paper('II', label, 'ms', 0)} | {_num(s['ms']['total'])} | "
                f"{_num(s['tracking_cm'], 2)}{_paper('II', label, 'tracking')} | "
                f"{'-' if inf is None else inf.percent()}{_paper('II', label, 'infeasible')} | {s['episodes']} |"
            )
        elif table == "III":
            deg = None if full is None or not full.value else 100 * (s["success"].value / full.value - 1)
            lines.append(
                f"| {label} (`{m}`) | {s['success'].percent()}{_paper('III', label, 'success')} | "
                f"{s['safety'].percent()}{_paper('III', label, 'safety')} | "
                f"{'-' if m == 'cadp' else _num(deg)}{_paper('III', label, 'degradation', 0)} | "
                f"{_num(s['tracking_cm'], 2)}{_paper('III', label, 'tracking')} | {s['episodes']} |"
            )
        elif table == "IV":
            lines.append(
                f"| {name} | {s['success'].percent()}{_paper('IV', label, 'success')} | "
                f"{s['collisions'].percent()}{_paper('IV', label, 'collisions', 0)} | "
                f"{_num(s['time_s'], 2)}{_paper('IV', label, 'time')} | {s['episodes']} |"
            )
        elif table == "V":
            inf = s["infeasible"]
            lines.append(
                f"| {name} | {s['success'].percent()}{_paper('V', label, 'success')} | "
                f"{'0 (no QP)' if inf is None else inf.percent()}{_paper('V', label, 'infeasible')} | "
                f"{s['collisions'].percent()}{_paper('V', label, 'collisions', 0)} | {s['episodes']} |"
            )
        else:
            ms, pp = s["ms"], s["per_plan"]
            plan = " | ".join(f"{_num(pp[k])}{_paper('VII', label, k, 0)}" for k in ("sampling", "verification"))
            each = " | ".join(_num(ms[k]) for k in ("sampling", "verification", "control", "other", "total"))
            lines.append(
                f"| {name} | {plan} | {_plan(s)}{_paper('VII', label, 'total', 0)} | {each} | {s['decisions']} |"
            )
    for m in rows:
        if missing and m in missing:
            lines.append(f"\nNot run: {missing[m]}.")
    return "\n".join(lines) + "\n"
