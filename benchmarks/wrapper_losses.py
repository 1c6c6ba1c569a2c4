"""Where the CADP path policy's success goes through the wrapper: nominal against wrapped, seed by seed.

``python -m benchmarks.wrapper_losses out/path_policy/RUN`` reads the episode records of a
``benchmarks.path_policy`` run that holds both modes for the same seeds (``OUT/episodes.jsonl``)
and, per scenario, pairs each seed's nominal and wrapped episode. Of the seeds the nominal run
wins and the wrapped run loses it says how the wrapped episode ended:

* ``timed out, never intervened``: the wrapper executed every plan as asked and the time ran out
  (the wrapped plans are slower: the agent plans within the wrapper's tighter limits);
* ``timed out, intervened``: the wrapper slowed, projected or replaced some of the plan, and the
  time ran out;
* ``stopped short``: held for the last 10 decisions (the evaluation's definition);
* ``terminated otherwise``: any other ending (e.g. the env's own truncation).

Also the seeds the wrapped run wins and the nominal run loses, and the nominal losses that
violated a constraint. Writes ``OUT/wrapper_losses.md`` (and prints it).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cadp_gym.cli import plain

__all__ = ["KINDS", "kind_of_loss", "compare", "main"]

KINDS = ("timed out, never intervened", "timed out, intervened", "stopped short", "terminated otherwise")


def kind_of_loss(wrapped: dict[str, Any]) -> str:
    """How a lost wrapped episode (its evaluation record) ended: one of :data:`KINDS`."""
    if wrapped["stopped_short"]:
        return KINDS[2]
    if wrapped["ended"] in ("truncated", "max_steps") and wrapped.get("truncation_reason") is None:
        return KINDS[0] if wrapped["interventions"] == 0 else KINDS[1]
    return KINDS[3]


def compare(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per scenario: seeds paired, the wrapped-only losses by kind, the wrapped-only wins."""
    by: dict[tuple[str, str, int], dict[str, Any]] = {}
    for r in records:
        by[(r["env"], r["mode"], int(r["seed"]))] = r  # a later record of a key replaces an earlier one
    rows = []
    for env in sorted({k[0] for k in by}):
        seeds = sorted(
            {k[2] for k in by if k[0] == env and (env, "nominal", k[2]) in by and (env, "wrapped", k[2]) in by}
        )
        lost = [
            by[(env, "wrapped", s)]
            for s in seeds
            if by[(env, "nominal", s)]["success"] and not by[(env, "wrapped", s)]["success"]
        ]
        won = [s for s in seeds if by[(env, "wrapped", s)]["success"] and not by[(env, "nominal", s)]["success"]]
        nominal_lost_violating = sum(
            1 for s in seeds if not by[(env, "nominal", s)]["success"] and by[(env, "nominal", s)]["any_violation"]
        )
        kinds = Counter(kind_of_loss(r) for r in lost)
        rows.append(
            {
                "env": env,
                "paired": len(seeds),
                "nominal": sum(by[(env, "nominal", s)]["success"] for s in seeds),
                "wrapped": sum(by[(env, "wrapped", s)]["success"] for s in seeds),
                "lost_wrapped_only": len(lost),
                "kinds": {k: kinds[k] for k in KINDS},
                "lost_seeds": [int(r["seed"]) for r in lost],
                "won_wrapped_only": len(won),
                "nominal_losses_violating": nominal_lost_violating,
            }
        )
    return rows


def render(rows: Sequence[dict[str, Any]]) -> str:
    head = "| scenario | seeds | nominal wins | wrapped wins | lost only wrapped | " + " | ".join(KINDS)
    head += " | won only wrapped | nominal losses with a violation |"
    lines = [head, "|" + "---|" * (len(KINDS) + 7)]
    for r in rows:
        cells = " | ".join(str(r["kinds"][k]) for k in KINDS)
        lines.append(
            f"| {r['env']} | {r['paired']} | {r['nominal']} | {r['wrapped']} | {r['lost_wrapped_only']} | {cells} | "
            f"{r['won_wrapped_only']} | {r['nominal_losses_violating']} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.wrapper_losses",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("out", type=Path, help="a benchmarks.path_policy --out directory with both modes")
    args = parser.parse_args(argv)
    records = [json.loads(line) for line in (args.out / "episodes.jsonl").read_text().splitlines() if line.strip()]
    rows = compare(records)
    md = render(rows)
    (args.out / "wrapper_losses.md").write_text(md + "\n")
    (args.out / "wrapper_losses.json").write_text(json.dumps(rows, indent=1))
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
